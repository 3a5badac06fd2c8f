"""Observation spaces of ``FiM-Grid-v0`` and the egocentric window.

Modes:

- ``"cell"``: ``Discrete(H * W)``, the agent's cell ``(i, j)`` as ``i * W + j``.
- ``"window"``: ``Box(-1, 1, (C, k, k), float32)``, channels :data:`WINDOW_CHANNELS` around the agent's cell.
- ``"dict"`` (default): ``{"cell": Discrete(H * W), "window": Box as above, "step": Box(0, 1, (1,), float32)}``,
  ``step`` = moves taken / horizon. Cell plus step is the full state of the finite-horizon MDP on one scene;
  the window lets a policy generalise across scenes. SB3's ``MultiInputPolicy`` one-hot encodes the Discrete.

Window: ``k x k`` cells (``k`` odd) centred on the agent's cell, with the grid's axes (the target-centric frame
of the scene's current step: first axis = forward ``i``, second = left ``j``), ``window[c, u, v]`` is cell
``(i - k//2 + u, j - k//2 + v)``. Cells outside the grid hold :data:`OUTSIDE` (-1) in every channel; on the
grid every channel lies in ``[0, 1]``. With ``flatten_window`` the window is ``[C * k * k]`` (C-order of
``[C, k, k]``): SB3's ``check_env`` takes a 3-D float Box for a non-uint8 image and warns, although its
``MlpPolicy`` / ``MultiInputPolicy`` flatten it all the same.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from fim_env.grid import GridSpec

__all__ = ["OBSERVATION_MODES", "OUTSIDE", "WINDOW_CHANNELS", "WindowBuilder", "make_observation_space"]

OBSERVATION_MODES = ("cell", "window", "dict")

WINDOW_CHANNELS: tuple[str, ...] = ("reward", "lane", "offroad", "occupancy", "visited")
"""Window channels: reward min-max normalised over the grid to ``[0, 1]`` (0 for a constant map), lane
proximity ``exp(-d^2 / 2 sigma^2)``, off-road indicator, occupancy by other agents at the scene's current step,
and cells the agent has visited this episode (its current cell included)."""

OUTSIDE = -1.0
"""Value of every window channel on cells outside the grid."""


def make_observation_space(mode: str, grid: GridSpec, window_size: int, *, flatten: bool = False) -> spaces.Space:
    """The observation space of ``mode`` (see the module docstring); ``flatten``: the window as ``[C * k * k]``.

    Raises:
        ValueError: For an unknown mode or an even / non-positive ``window_size``.
    """
    if mode not in OBSERVATION_MODES:
        raise ValueError(f"observation must be one of {OBSERVATION_MODES}, got {mode!r}")
    if not isinstance(window_size, int) or window_size < 1 or window_size % 2 == 0:
        raise ValueError(f"window_size must be an odd integer >= 1, got {window_size!r}")
    cell = spaces.Discrete(grid.height * grid.width)
    shape = (len(WINDOW_CHANNELS), window_size, window_size)
    window = spaces.Box(OUTSIDE, 1.0, shape=(int(np.prod(shape)),) if flatten else shape, dtype=np.float32)
    if mode == "cell":
        return cell
    if mode == "window":
        return window
    return spaces.Dict({"cell": cell, "window": window, "step": spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)})


def normalise_reward(reward: np.ndarray) -> np.ndarray:
    """``[H, W]`` float32 min-max normalised reward in ``[0, 1]`` (zeros for a constant map)."""
    lo, hi = float(reward.min()), float(reward.max())
    if not hi > lo:
        return np.zeros(reward.shape, np.float32)
    return ((reward - lo) / (hi - lo)).astype(np.float32)


class WindowBuilder:
    """Cuts egocentric windows out of padded per-episode maps.

    Args:
        static: ``[C - 1, H, W]`` float32 maps in ``[0, 1]`` (every channel but ``visited``).
        window_size: ``k``, odd.
    """

    def __init__(self, static: np.ndarray, window_size: int) -> None:
        self.k = int(window_size)
        r = self.k // 2
        c, h, w = static.shape
        self._static = np.full((c, h + 2 * r, w + 2 * r), OUTSIDE, np.float32)
        self._static[:, r : r + h, r : r + w] = static
        self._visited = np.full((h + 2 * r, w + 2 * r), OUTSIDE, np.float32)
        self._r = r
        self.clear_visited()

    def clear_visited(self) -> None:
        """Forget the visited cells (start of an episode)."""
        r = self._r
        self._visited[r : -r or None, r : -r or None] = 0.0

    def visit(self, cell: tuple[int, int]) -> None:
        """Mark ``cell`` visited."""
        self._visited[cell[0] + self._r, cell[1] + self._r] = 1.0

    def window(self, cell: tuple[int, int]) -> np.ndarray:
        """``[C, k, k]`` float32 window centred on ``cell``."""
        i, j = cell
        k = self.k
        out = np.empty((self._static.shape[0] + 1, k, k), np.float32)
        out[:-1] = self._static[:, i : i + k, j : j + k]
        out[-1] = self._visited[i : i + k, j : j + k]
        return out
