"""MaxEnt IRL loss (negative log-likelihood of demonstration paths) with an exact analytic gradient.

:func:`maxent_nll` is the one place the NLL ``log Z - sum_s R(s) counts(s)`` and its gradient ``SVF - counts``
are written: :func:`maxent_irl_loss`, the learners of :mod:`fim_irl.learners` and the FiM QIRL head (which shares
its solve with the rollouts) all take it from a finished :func:`~fim_irl.soft_value_iteration`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import torch

from ._checks import check_horizon, check_reward, check_start, check_valid
from .moves import MOVES_8, moves_tensor
from .soft_vi import SoftVIResult, soft_value_iteration, visitation_frequency

__all__ = ["DemoPath", "demo_visitation", "maxent_irl_loss", "maxent_nll", "prepare_demo"]


class DemoPath(NamedTuple):
    """A demonstration normalised to exactly ``T + 1`` cells.

    Attributes:
        cells: ``[B, T + 1, 2]`` long cells ``(i, j)``; ``cells[:, 0]`` is the start.
        length: ``[B]`` long, the number of demo cells actually used (before stay-padding), ``1 .. T + 1``.
        counts: ``[B, H, W]`` visitation counts of ``cells`` (each scene sums to ``T + 1``), in the reward dtype.
    """

    cells: torch.Tensor
    length: torch.Tensor
    counts: torch.Tensor


def prepare_demo(
    demo_path: torch.Tensor,
    *,
    start: torch.Tensor,
    horizon: int,
    shape: tuple[int, int, int],
    valid: torch.Tensor | None = None,
    demo_length: torch.Tensor | None = None,
    moves: Sequence[Sequence[int]] | torch.Tensor = MOVES_8,
    dtype: torch.dtype = torch.float32,
) -> DemoPath:
    """Validate a demo path and normalise it to ``T + 1`` cells.

    Conventions: ``demo_path[b, 0]`` must equal ``start[b]``. The demo is the prefix of ``demo_path[b]`` up to
    (not including) its first off-grid cell, and at most ``demo_length[b]`` cells when given, and at most
    ``T + 1`` cells; rows of ``-1`` are therefore padding. Consecutive used cells must differ by a move of the
    move set (stay included); the prefix is then padded with stay (its last cell repeated) to ``T + 1`` cells.

    Args:
        demo_path: ``[B, Ld, 2]`` integer cells ``(i, j)``, ``Ld >= 1``.
        start: ``[B, 2]`` long start cells.
        horizon: ``T >= 1``.
        shape: ``(B, H, W)``.
        valid: Optional ``[B, H, W]`` bool; a demo that enters a blocked cell is rejected.
        demo_length: Optional ``[B]`` integer number of valid leading cells (``>= 1``).
        moves: Move set; must contain stay ``(0, 0)`` when padding is needed.
        dtype: dtype of the returned counts.

    Returns:
        :class:`DemoPath`.

    Raises:
        ValueError: On a wrong shape/dtype, a first cell that is not ``start``, a step that is not a move of the
            move set, a demo through a blocked cell, or padding needed without a stay move.
    """
    B, H, W = shape
    T = check_horizon(horizon)
    if not isinstance(demo_path, torch.Tensor):
        raise ValueError(f"demo_path must be a torch.Tensor [B, Ld, 2], got {type(demo_path).__name__}")
    if demo_path.ndim != 3 or demo_path.shape[0] != B or demo_path.shape[2] != 2 or demo_path.shape[1] < 1:
        raise ValueError(f"demo_path must have shape [{B}, Ld, 2] with Ld >= 1, got {tuple(demo_path.shape)}")
    if demo_path.is_floating_point() or demo_path.dtype == torch.bool:
        raise ValueError(f"demo_path must hold integer (i, j) cells, got dtype {demo_path.dtype}")
    dev = start.device
    d = demo_path.to(device=dev, dtype=torch.long)[:, : T + 1]
    Ld = d.shape[1]
    on = (d[..., 0] >= 0) & (d[..., 0] < H) & (d[..., 1] >= 0) & (d[..., 1] < W)  # [B, Ld]
    length = torch.cumprod(on.long(), dim=1).sum(dim=1)  # prefix before the first off-grid cell
    if demo_length is not None:
        dl = torch.as_tensor(demo_length, device=dev)
        if dl.shape != (B,) or dl.is_floating_point():
            raise ValueError(f"demo_length must be an integer tensor of shape [{B}], got {tuple(dl.shape)}")
        if bool((dl < 1).any()):
            raise ValueError("demo_length must be >= 1 (the demo holds at least its start cell)")
        length = torch.minimum(length, dl.long())
    if not bool((d[:, 0] == start).all(dim=1).all()):
        b = int((~(d[:, 0] == start).all(dim=1)).nonzero()[0, 0])
        raise ValueError(
            f"demo_path[:, 0] must equal start; scene {b} has demo_path[{b}, 0] = {d[b, 0].tolist()} "
            f"but start = {start[b].tolist()}"
        )
    used = torch.arange(Ld, device=dev)[None] < length[:, None]  # [B, Ld]
    # stay-pad: repeat the last used cell up to T + 1
    last = d[torch.arange(B, device=dev), length - 1]  # [B, 2]
    cells = torch.where(used[..., None], d, last[:, None])
    if Ld < T + 1:
        cells = torch.cat([cells, last[:, None].expand(B, T + 1 - Ld, 2)], dim=1)
    mv = moves_tensor(moves, device=dev)
    step = cells[:, 1:] - cells[:, :-1]  # [B, T, 2]
    is_move = (step[:, :, None, :] == mv[None, None]).all(-1).any(-1)  # [B, T]
    if not bool(is_move.all()):
        b, t = (~is_move).nonzero()[0].tolist()
        if bool((step[b, t] == 0).all()):
            raise ValueError(
                "demo_path is shorter than horizon + 1 and must be padded with stay, but moves has no (0, 0)"
            )
        raise ValueError(
            f"demo_path must step between neighbouring cells (a move of the move set); scene {b} goes from "
            f"{cells[b, t].tolist()} to {cells[b, t + 1].tolist()} at step {t}"
        )
    if valid is not None:
        ok = valid[torch.arange(B, device=dev)[:, None], cells[..., 0], cells[..., 1]]
        if not bool(ok.all()):
            b, t = (~ok).nonzero()[0].tolist()
            raise ValueError(f"demo_path must not enter blocked cells; scene {b} is on {cells[b, t].tolist()} at {t}")
    counts = torch.zeros((B, H * W), dtype=dtype, device=dev)
    counts.scatter_add_(1, cells[..., 0] * W + cells[..., 1], torch.ones((B, T + 1), dtype=dtype, device=dev))
    return DemoPath(cells=cells, length=length, counts=counts.view(B, H, W))


def demo_visitation(demo_path: torch.Tensor, *, start: torch.Tensor, horizon: int, shape, **kwargs) -> torch.Tensor:
    """``[B, H, W]`` visitation counts of a demo path (see :func:`prepare_demo`; sums to ``T + 1``)."""
    return prepare_demo(demo_path, start=start, horizon=horizon, shape=shape, **kwargs).counts


def _demo_reward(reward: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """``[B]`` ``sum_s R(s) counts(s)``; cells the demo never visits add 0 even where ``R = -inf`` (not NaN)."""
    return torch.where(counts > 0, reward * counts, torch.zeros_like(counts)).sum(dim=(1, 2))  # [B]


class _MaxEntNLL(torch.autograd.Function):
    """``log Z - sum_s R(s) counts(s)`` per scene; backward injects the saved ``SVF - counts`` (exact)."""

    @staticmethod
    def forward(ctx, reward, log_z, counts, svf):  # noqa: D102
        ctx.save_for_backward(None if svf is None else svf - counts)
        return log_z - _demo_reward(reward.detach(), counts)

    @staticmethod
    def backward(ctx, grad_out):  # noqa: D102
        (g,) = ctx.saved_tensors  # None only when no gradient was asked for, and then backward never runs
        return grad_out[:, None, None] * g, None, None, None


def maxent_nll(reward: torch.Tensor, *, solved: SoftVIResult, counts: torch.Tensor) -> torch.Tensor:
    """``[B]`` MaxEnt negative log-likelihood of demonstrations from a finished soft value iteration.

    Per scene ``b``: ``nll_b = log Z_b - sum_s R_b(s) counts_b(s)`` with ``log Z_b = solved.log_z[b]``
    (``V_0(s_0)``); for the counts of one demo path this is ``-log P(path)``. Its gradient w.r.t. ``reward`` is
    exactly ``SVF_b - counts_b`` (the expected visitation from ``solved.start`` minus the demo's).

    Args:
        reward: ``[B, H, W]`` the reward ``solved`` was computed from (gradients flow to it).
        solved: ``soft_value_iteration(reward.detach(), ..., start=start)``: the visitation of its policy is
            computed (only when ``reward`` requires a gradient and gradients are enabled) and the gradient is
            injected by one autograd Function, without a graph through the recursion. A solve with
            ``differentiable=True`` of ``reward`` itself is differentiated by autograd instead (for checks and
            higher-order use).
        counts: ``[B, H, W]`` demo visitation counts in the reward's dtype (:func:`prepare_demo`'s ``counts``;
            one demo of ``T`` moves sums to ``T + 1``, several demos of a scene may be summed or averaged).

    Returns:
        ``[B]`` NLL; ``+inf`` for a scene whose demo enters a cell of reward ``-inf``.

    Raises:
        ValueError: If ``solved`` was solved without a start (it holds no ``log Z``) or ``counts`` does not have
            the reward's shape.
    """
    if solved.log_z is None:
        raise ValueError("solved must be a soft_value_iteration result with a start (it holds log Z)")
    if counts.shape != reward.shape:
        raise ValueError(f"counts must have the reward's shape {tuple(reward.shape)}, got {tuple(counts.shape)}")
    if solved.solver == "autograd":
        return solved.log_z - _demo_reward(reward, counts)
    svf = None
    if torch.is_grad_enabled() and reward.requires_grad:
        with torch.no_grad():
            svf = visitation_frequency(solved)  # [B, H, W]
    return _MaxEntNLL.apply(reward, solved.log_z, counts, svf)


def maxent_irl_loss(
    reward: torch.Tensor,
    *,
    demo_path: torch.Tensor,
    start: torch.Tensor,
    horizon: int,
    valid: torch.Tensor | None = None,
    demo_length: torch.Tensor | None = None,
    moves: Sequence[Sequence[int]] | torch.Tensor = MOVES_8,
    reduction: Literal["mean", "sum", "none"] = "mean",
    gradient: Literal["analytic", "autograd"] = "analytic",
) -> torch.Tensor:
    """MaxEnt IRL loss: the negative log-likelihood of demonstration paths under the soft-optimal policy.

    Per scene ``b``: ``loss_b = log Z_b - sum_{t=0..T} R_b(demo_t) = V_0(s_0) - sum_t R(demo_t)`` over the
    ``T + 1`` cells of the (stay-padded) demo, consistent with ``V_T = R`` (the ``T`` moves visit ``T + 1``
    cells, the start included, each earning its reward). Its gradient w.r.t. ``reward`` is exactly
    ``SVF - demo visitation counts`` (:func:`maxent_nll` of the solve and the demo's counts).

    Demo conventions (see :func:`prepare_demo`): ``demo_path [B, Ld, 2]`` long cells ``(i, j)`` starting at
    ``start``; used up to ``demo_length`` (optional ``[B]``), up to its first off-grid cell (so ``-1`` rows pad),
    and up to ``T + 1`` cells; a shorter demo is padded with stay. A demo through a blocked cell is rejected.

    Args:
        reward: ``[B, H, W]`` float32/float64 reward (``-inf`` forbids a cell).
        demo_path: ``[B, Ld, 2]`` integer demo cells.
        start: ``[B, 2]`` (or ``[2]``) long start cells (on the grid, valid).
        horizon: ``T >= 1``.
        valid: Optional ``[B, H, W]`` bool mask of enterable cells.
        demo_length: Optional ``[B]`` number of leading demo cells to use.
        moves: Move set (default :data:`MOVES_8`).
        reduction: ``"mean"`` (over scenes), ``"sum"`` or ``"none"`` (``[B]``).
        gradient: ``"analytic"`` (default: lean solver, gradient injected as ``SVF - counts``, no autograd graph)
            or ``"autograd"`` (autograd through the recursion; for checks and higher-order use).

    Returns:
        Scalar loss (or ``[B]`` for ``reduction="none"``); ``+inf`` for a scene whose demo has probability 0.

    Raises:
        ValueError: On bad shapes/dtypes, a start off the grid or blocked, ``horizon < 1``, a demo that does not
            start at ``start``, takes a non-neighbouring step or enters a blocked cell, or a bad ``reduction`` /
            ``gradient``.
    """
    check_reward(reward)
    T = check_horizon(horizon)
    B, H, W = reward.shape
    vmask = check_valid(valid, (B, H, W))
    st = check_start(start, B, H, W, vmask, reward.device)
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
    if gradient not in ("analytic", "autograd"):
        raise ValueError(f"gradient must be 'analytic' or 'autograd', got {gradient!r}")
    demo = prepare_demo(
        demo_path,
        start=st,
        horizon=T,
        shape=(B, H, W),
        valid=vmask,
        demo_length=demo_length,
        moves=moves,
        dtype=reward.dtype,
    )
    analytic = gradient == "analytic"
    solve_for = reward.detach() if analytic else reward
    res = soft_value_iteration(solve_for, horizon=T, valid=vmask, moves=moves, start=st, differentiable=not analytic)
    per_scene = maxent_nll(reward, solved=res, counts=demo.counts)  # [B]
    if reduction == "mean":
        return per_scene.mean()
    if reduction == "sum":
        return per_scene.sum()
    return per_scene
