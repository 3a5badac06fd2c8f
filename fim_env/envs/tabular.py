"""The grid MDP of an episode as arrays (sparse next-state form), for tabular algorithms and checks.

States are flat cells ``s = i * W + j``. ``next_state[s, a]`` is :func:`fim_irl.moves.step_cells`' rule
applied to every state and action (an off-grid or blocked move stays), which is exactly what ``env.step`` does.
Entering state ``s'`` earns ``reward[s']`` (the env's per-step reward); the start cell earns nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fim_irl.moves import step_cells

__all__ = ["TabularMDP", "build_tabular"]

DENSE_LIMIT = 4096
"""Largest state count :meth:`TabularMDP.transition_matrix` builds without ``max_states``."""


@dataclass(frozen=True)
class TabularMDP:
    """A finite-horizon deterministic grid MDP.

    Attributes:
        next_state: ``[S, A]`` int64 successor of each state under each action (invalid moves: the same state).
        valid_action: ``[S, A]`` bool, the move is on the grid and into an enterable cell (fim_irl's allowed
            actions; the soft solvers mask the others, ``env.step`` treats them as stay).
        reward: ``[S]`` float32 ``R(s)``; a step into ``s'`` earns ``reward[s']``.
        start: The start state.
        horizon: ``T``, moves per episode (truncation).
        shape: ``(H, W)``.
        moves: The move set, ``(di, dj)`` per action.
        terminal: ``[S]`` bool, goal states: entering one ends the episode.
        blocked: ``[S]`` bool, cells that cannot be entered.
    """

    next_state: np.ndarray
    valid_action: np.ndarray
    reward: np.ndarray
    start: int
    horizon: int
    shape: tuple[int, int]
    moves: tuple[tuple[int, int], ...]
    terminal: np.ndarray
    blocked: np.ndarray

    @property
    def num_states(self) -> int:
        """``S = H * W``."""
        return int(self.next_state.shape[0])

    @property
    def num_actions(self) -> int:
        """``A``."""
        return int(self.next_state.shape[1])

    def state_of(self, cell: tuple[int, int] | np.ndarray) -> int:
        """Flat state of cell ``(i, j)``."""
        return int(cell[0]) * self.shape[1] + int(cell[1])

    def cell_of(self, state: int) -> tuple[int, int]:
        """Cell ``(i, j)`` of a flat state."""
        return divmod(int(state), self.shape[1])

    def step_reward(self) -> np.ndarray:
        """``[S, A]`` float32 reward of taking ``a`` in ``s``: ``reward[next_state[s, a]]``."""
        return self.reward[self.next_state]

    def transition_matrix(self, *, max_states: int = DENSE_LIMIT) -> np.ndarray:
        """Dense ``[S, A, S]`` float64 transition probabilities (one-hot rows), for small grids only.

        Raises:
            ValueError: If ``S > max_states`` (the tensor has ``S^2 A`` entries).
        """
        s, a = self.next_state.shape
        if s > max_states:
            raise ValueError(f"{s} states exceed max_states={max_states}; a dense [S, A, S] tensor would be too big")
        out = np.zeros((s, a, s))
        out[np.arange(s)[:, None], np.arange(a)[None], self.next_state] = 1.0
        return out

    def optimal_values(self) -> np.ndarray:
        """``[T + 1, S]`` float64 optimal values by finite-horizon hard value iteration.

        ``V_T = 0``, ``V_t(s) = max_a [reward(s') + (0 if terminal(s') else V_{t+1}(s'))]`` with
        ``s' = next_state[s, a]``: the best return of the remaining ``T - t`` moves.
        """
        r = self.step_reward().astype(np.float64)
        cont = ~self.terminal[self.next_state]
        values = np.zeros((self.horizon + 1, self.num_states))
        for t in range(self.horizon - 1, -1, -1):
            values[t] = np.max(r + np.where(cont, values[t + 1][self.next_state], 0.0), axis=1)
        return values

    def optimal_return(self) -> float:
        """The best episode return from :attr:`start` (``V_0(start)``)."""
        return float(self.optimal_values()[0, self.start])

    def optimal_path(self) -> tuple[np.ndarray, np.ndarray]:
        """A return-maximising path from the start (ties: lowest action index).

        Returns:
            ``(cells [P + 1, 2], actions [P])``; ``P = T`` unless a terminal state ends it earlier.
        """
        values = self.optimal_values()
        r = self.step_reward().astype(np.float64)
        cont = ~self.terminal[self.next_state]
        s, cells, actions = self.start, [self.cell_of(self.start)], []
        for t in range(self.horizon):
            q = r[s] + np.where(cont[s], values[t + 1][self.next_state[s]], 0.0)
            a = int(np.argmax(q))
            s = int(self.next_state[s, a])
            actions.append(a)
            cells.append(self.cell_of(s))
            if self.terminal[s]:
                break
        return np.asarray(cells, np.int64), np.asarray(actions, np.int64)


def build_tabular(
    *,
    reward: np.ndarray,
    valid: np.ndarray,
    moves: tuple[tuple[int, int], ...],
    start: tuple[int, int],
    horizon: int,
    terminal: np.ndarray,
) -> TabularMDP:
    """The :class:`TabularMDP` of a grid: ``reward [H, W]``, enterable ``valid [H, W]``, ``terminal [H, W]``."""
    h, w = reward.shape
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    cells = np.stack([ii.ravel(), jj.ravel()], axis=-1)[:, None, :]  # [S, 1, 2]
    actions = np.arange(len(moves))[None, :]  # [1, A]
    cells = np.ascontiguousarray(np.broadcast_to(cells, (h * w, len(moves), 2)))
    actions = np.ascontiguousarray(np.broadcast_to(actions, cells.shape[:2]))
    nxt, invalid = step_cells(cells, actions, shape=(h, w), valid=valid, moves=moves)
    return TabularMDP(
        next_state=(nxt[..., 0] * w + nxt[..., 1]).astype(np.int64),
        valid_action=~np.asarray(invalid, bool),
        reward=np.asarray(reward, np.float32).ravel(),
        start=int(start[0]) * w + int(start[1]),
        horizon=int(horizon),
        shape=(h, w),
        moves=tuple(tuple(int(v) for v in m) for m in moves),
        terminal=np.asarray(terminal, bool).ravel(),
        blocked=~np.asarray(valid, bool).ravel(),
    )
