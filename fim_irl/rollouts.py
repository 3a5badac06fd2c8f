"""Policy rollouts (GRTs), the most likely path (Viterbi / greedy) and cell -> metre conversion."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import numpy as np
import torch

from ._checks import check_horizon, check_reward, check_start, check_valid
from ._grid_ops import stack_neighbours
from ._linear import linear_sample
from .moves import MOVES_4, MOVES_8, moves_tensor
from .soft_vi import SoftVIResult, _moves_list, soft_value_iteration

__all__ = ["MostLikelyPath", "Rollouts", "cells_to_metres", "most_likely_path", "sample_rollouts"]

NEG_INF = float("-inf")


class Rollouts(NamedTuple):
    """Sampled paths (GRTs).

    Attributes:
        cells: ``[B, L, T + 1, 2]`` long cells ``(i, j)``; ``cells[:, :, 0]`` is the start.
        actions: ``[B, L, T]`` long actions (indices into the move set); ``cells[:, :, t + 1]`` is
            ``step_cells(cells[:, :, t], actions[:, :, t])``.
        log_prob: ``[B, L]`` ``sum_t log pi_t(a_t | s_t)`` of each path.
        positions: ``[B, L, T + 1, 2]`` metric positions from ``to_metres``, or None.
    """

    cells: torch.Tensor
    actions: torch.Tensor
    log_prob: torch.Tensor
    positions: torch.Tensor | None = None


class MostLikelyPath(NamedTuple):
    """A deterministic path through the MDP.

    Attributes:
        cells: ``[B, T + 1, 2]`` long cells ``(i, j)``.
        actions: ``[B, T]`` long actions.
        score: ``[B]`` reward sum ``sum_t R(s_t)`` along the path (None when only a policy tensor was given).
        log_prob: ``[B]`` log-probability of the path under the soft policy (None for Viterbi on a bare reward).
    """

    cells: torch.Tensor
    actions: torch.Tensor
    score: torch.Tensor | None
    log_prob: torch.Tensor | None


def cells_to_metres(
    cells: torch.Tensor,
    *,
    resolution: float | Sequence[float],
    origin_cell: Sequence[float] | torch.Tensor,
    origin_metres: Sequence[float] | torch.Tensor = (0.0, 0.0),
) -> torch.Tensor:
    """Centre of cells in metres, for an axis-aligned grid: ``x = origin_metres + (cell - origin_cell) * d``.

    Args:
        cells: ``[..., 2]`` integer cells ``(i, j)``.
        resolution: Cell size ``d`` in metres (a scalar, or ``(d_i, d_j)``).
        origin_cell: The (possibly fractional) cell ``(i0, j0)`` whose centre is at ``origin_metres``.
        origin_metres: Metric coordinates of ``origin_cell``, along the grid's first and second axes.

    Returns:
        ``[..., 2]`` float32 metres along the grid's ``(first, second)`` axes.
    """
    c = cells.to(torch.float32)
    d = torch.as_tensor(resolution, dtype=torch.float32, device=c.device)
    o = torch.as_tensor(origin_cell, dtype=torch.float32, device=c.device)
    om = torch.as_tensor(origin_metres, dtype=torch.float32, device=c.device)
    return om + (c - o) * d


def _apply_to_metres(to_metres: Callable, cells: torch.Tensor) -> torch.Tensor:
    fn = getattr(to_metres, "cells_to_metres", to_metres)
    out = fn(cells)
    if isinstance(out, np.ndarray):
        out = torch.from_numpy(out)
    elif not isinstance(out, torch.Tensor):
        out = torch.as_tensor(np.asarray(out))
    out = out.to(cells.device)
    if tuple(out.shape) != tuple(cells.shape):
        raise ValueError(f"to_metres must map cells {tuple(cells.shape)} to the same shape, got {tuple(out.shape)}")
    return out


def _policy_source(policy, moves):
    """(B, T, H, W, moves, step_log_pi(t, cells [B, L, 2]) -> [B, L, A], valid or None)."""
    if isinstance(policy, SoftVIResult):
        B, H, W = policy.shape
        return B, policy.horizon, H, W, list(policy.moves), policy.log_policy_at, policy.valid
    if isinstance(policy, torch.Tensor):
        if policy.ndim != 5 or policy.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"policy must be a float tensor [B, T, A, H, W], got {tuple(policy.shape)} {policy.dtype}")
        B, T, A, H, W = policy.shape
        if moves is None:
            if A not in (len(MOVES_8), len(MOVES_4)):
                raise ValueError(f"moves must be given for a policy with A={A} actions (only 9 and 5 are inferred)")
            moves = MOVES_8 if A == len(MOVES_8) else MOVES_4
        mv = _moves_list(moves)
        if len(mv) != A:
            raise ValueError(f"moves has {len(mv)} actions but policy has A={A}")
        flat = policy.reshape(B, T, A, H * W)

        def step(t: int, cells: torch.Tensor) -> torch.Tensor:
            k = cells[..., 0] * W + cells[..., 1]  # [B, L]
            p = flat[:, t].gather(2, k[:, None, :].expand(B, A, k.shape[1]))  # [B, A, L]
            return p.transpose(1, 2).log()

        return B, T, H, W, mv, step, None
    raise ValueError(f"policy must be a SoftVIResult or a [B, T, A, H, W] tensor, got {type(policy).__name__}")


def sample_rollouts(
    policy: SoftVIResult | torch.Tensor,
    *,
    start: torch.Tensor | None = None,
    num_samples: int,
    generator: torch.Generator | None = None,
    moves: Sequence[Sequence[int]] | torch.Tensor | None = None,
    to_metres: Callable | None = None,
) -> Rollouts:
    """Sample ``L`` paths per scene from the time-indexed policy (vectorised over scenes and samples).

    Each step draws one uniform number per path from ``generator`` and inverts the CDF of ``pi_t(. | s_t)``,
    so a given generator state gives the same paths. Actions of probability 0 (off-grid, blocked) are never drawn.

    Args:
        policy: A :class:`SoftVIResult` (exact ``log pi`` from the values, no policy tensor is built) or an
            explicit policy ``[B, T, A, H, W]``.
        start: ``[B, 2]`` long start cells; defaults to the result's ``start``.
        num_samples: ``L >= 1`` paths per scene.
        generator: ``torch.Generator`` seeding the draws (None: torch's global generator).
        moves: Move set of an explicit policy tensor (inferred for ``A`` = 9 or 5).
        to_metres: Optional callable mapping integer cells ``[..., 2]`` to metres ``[..., 2]``, or an object with
            a ``cells_to_metres`` method (e.g. ``fim_env``'s grid spec); fills ``positions``.

    Returns:
        :class:`Rollouts` with ``cells [B, L, T + 1, 2]``, ``actions [B, L, T]``, ``log_prob [B, L]``.

    Raises:
        ValueError: On a bad policy, start, ``num_samples`` or a start with ``log Z = -inf`` (no path has
            positive probability).
    """
    B, T, H, W, mv, step_log_pi, valid = _policy_source(policy, moves)
    if start is None and isinstance(policy, SoftVIResult):
        start = policy.start
    if start is None:
        raise ValueError("start must be given as [B, 2] long cells")
    dev = policy.device if isinstance(policy, torch.Tensor) else policy.reward.device
    st = check_start(start, B, H, W, valid, dev)
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"num_samples must be an integer >= 1, got {num_samples!r}")
    L = num_samples
    dt = policy.dtype if isinstance(policy, torch.Tensor) else policy.reward.dtype
    if isinstance(policy, SoftVIResult) and policy._linear is not None:  # ~2x fewer ops per step
        cells, actions, log_prob = linear_sample(policy._linear, st, L, generator)
        positions = None if to_metres is None else _apply_to_metres(to_metres, cells)
        return Rollouts(cells=cells, actions=actions, log_prob=log_prob.to(dt), positions=positions)
    mvt = torch.tensor(mv, device=dev)
    arange_a = torch.arange(len(mv), device=dev)
    cells = torch.empty((B, L, T + 1, 2), dtype=torch.long, device=dev)
    actions = torch.empty((B, L, T), dtype=torch.long, device=dev)
    cur = st[:, None, :].expand(B, L, 2).contiguous()
    cells[:, :, 0] = cur
    log_prob = torch.zeros((B, L), dtype=torch.float64, device=dev)
    for t in range(T):
        lp = step_log_pi(t, cur)  # [B, L, A]
        p = lp.exp()
        cdf = p.cumsum(dim=-1)
        total = cdf[..., -1:]
        if t == 0 and bool((total <= 0).any()):
            b = int((total[..., 0] <= 0).any(dim=1).nonzero()[0, 0])
            raise ValueError(f"start of scene {b} has log Z = -inf: no path of positive probability to sample")
        u = torch.rand((B, L, 1), generator=generator, device=dev, dtype=cdf.dtype) * total
        # first action whose CDF exceeds u; never past the last action of positive probability (rounding guard)
        last_pos = torch.where(p > 0, arange_a, -1).amax(dim=-1)
        a = torch.minimum((cdf <= u).sum(dim=-1), last_pos)
        actions[:, :, t] = a
        log_prob += lp.gather(-1, a[..., None])[..., 0].to(torch.float64)
        cur = cur + mvt[a]
        cells[:, :, t + 1] = cur
    positions = None if to_metres is None else _apply_to_metres(to_metres, cells)
    return Rollouts(cells=cells, actions=actions, log_prob=log_prob.to(dt), positions=positions)


def _trace(
    cur: torch.Tensor, T: int, mvt: torch.Tensor, choose: Callable[[int, torch.Tensor], torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    B = cur.shape[0]
    cells = torch.empty((B, T + 1, 2), dtype=torch.long, device=cur.device)
    actions = torch.empty((B, T), dtype=torch.long, device=cur.device)
    cells[:, 0] = cur
    for t in range(T):
        a = choose(t, cur)
        actions[:, t] = a
        cur = cur + mvt[a]
        cells[:, t + 1] = cur
    return cells, actions


def most_likely_path(
    source: torch.Tensor | SoftVIResult,
    *,
    start: torch.Tensor | None = None,
    horizon: int | None = None,
    valid: torch.Tensor | None = None,
    moves: Sequence[Sequence[int]] | torch.Tensor | None = None,
    method: Literal["viterbi", "greedy"] = "viterbi",
) -> MostLikelyPath:
    """The best path through the MDP: Viterbi (max-sum) or greedy argmax of the soft policy.

    ``"viterbi"``: the hard-max version of soft VI on the same MDP, ``U_T = R``,
    ``U_t(s) = R(s) + max_{allowed a} U_{t+1}(s + a)``; the path from ``start`` following the argmax maximises
    ``sum_t R(s_t)`` over all paths (``score = U_0(start)``). ``"greedy"``: at each step the most probable action of
    ``pi_t(. | s_t)``. Ties go to the lowest action index (stay first).

    Args:
        source: A reward ``[B, H, W]`` (needs ``horizon``), a :class:`SoftVIResult`, or (greedy only) a policy
            tensor ``[B, T, A, H, W]``.
        start: ``[B, 2]`` long start cells (defaults to the result's start).
        horizon: ``T`` for a bare reward.
        valid: ``[B, H, W]`` bool mask for a bare reward.
        moves: Move set for a bare reward / policy tensor (default :data:`MOVES_8`; inferred from ``A``).
        method: ``"viterbi"`` or ``"greedy"``.

    Returns:
        :class:`MostLikelyPath` with ``cells [B, T + 1, 2]``, ``actions [B, T]``, ``score [B]`` (reward sum,
        when a reward is known) and ``log_prob [B]`` (under the soft policy, when one is known).

    Raises:
        ValueError: On bad inputs or an unknown ``method``.
    """
    if method not in ("viterbi", "greedy"):
        raise ValueError(f"method must be 'viterbi' or 'greedy', got {method!r}")
    res: SoftVIResult | None = None
    if isinstance(source, SoftVIResult):
        res = source
        reward, vmask, mv, T = res.reward.detach(), res.valid, list(res.moves), res.horizon
        if start is None:
            start = res.start
    elif isinstance(source, torch.Tensor) and source.ndim == 5:
        if method != "greedy":
            raise ValueError("method='viterbi' needs a reward [B, H, W] or a SoftVIResult, not a policy tensor")
        B, T, H, W, mv, step_log_pi, _ = _policy_source(source, moves)
        if start is None:
            raise ValueError("start must be given as [B, 2] long cells")
        st = check_start(start, B, H, W, None, source.device)
        mvt = torch.tensor(mv, device=source.device)
        cells, actions = _trace(st, T, mvt, lambda t, c: step_log_pi(t, c[:, None])[:, 0].argmax(-1))
        lp = _path_log_prob(step_log_pi, cells, actions)
        return MostLikelyPath(cells=cells, actions=actions, score=None, log_prob=lp)
    else:
        reward = check_reward(source, "source")
        if horizon is None:
            raise ValueError("horizon must be given (an integer >= 1) with a reward map")
        T = check_horizon(horizon)
        vmask = check_valid(valid, tuple(reward.shape))
        if vmask is None:
            vmask = torch.ones(reward.shape, dtype=torch.bool, device=reward.device)
        mv = _moves_list(MOVES_8 if moves is None else moves_tensor(moves))
        reward = reward.detach()
    B, H, W = reward.shape
    if start is None:
        raise ValueError("start must be given as [B, 2] long cells")
    st = check_start(start, B, H, W, vmask, reward.device)
    mvt = torch.tensor(mv, device=reward.device)
    Rm = torch.where(vmask, reward, torch.full_like(reward, NEG_INF))
    if method == "greedy":
        if res is None:
            res = soft_value_iteration(reward, horizon=T, valid=vmask, moves=mv, start=st)
        cells, actions = _trace(st, T, mvt, lambda t, c: res.log_policy_at(t, c[:, None])[:, 0].argmax(-1))
    else:
        U = [Rm]
        for _ in range(T):
            U.append(Rm + stack_neighbours(U[-1], mv, NEG_INF).amax(dim=1))
        U = U[::-1]  # U[t], t = 0..T
        Uflat = [u.reshape(B, -1) for u in U]

        def choose(t: int, c: torch.Tensor) -> torch.Tensor:
            ni, nj = c[:, None, 0] + mvt[:, 0], c[:, None, 1] + mvt[:, 1]  # [B, A]
            inb = (ni >= 0) & (ni < H) & (nj >= 0) & (nj < W)
            vals = Uflat[t + 1].gather(1, ni.clamp(0, H - 1) * W + nj.clamp(0, W - 1))
            return torch.where(inb, vals, torch.full_like(vals, NEG_INF)).argmax(-1)

        cells, actions = _trace(st, T, mvt, choose)
    score = Rm.reshape(B, -1).gather(1, cells[..., 0] * W + cells[..., 1]).sum(dim=1)
    lp = None
    if res is not None:
        lp = _path_log_prob(res.log_policy_at, cells, actions)
    return MostLikelyPath(cells=cells, actions=actions, score=score, log_prob=lp)


def _path_log_prob(step_log_pi, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    T = actions.shape[1]
    total = None
    for t in range(T):
        lp = step_log_pi(t, cells[:, None, t])[:, 0].gather(-1, actions[:, t, None])[:, 0]
        total = lp if total is None else total + lp
    return total
