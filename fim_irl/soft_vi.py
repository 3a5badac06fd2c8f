"""Finite-horizon soft value iteration and state visitation on batched grid MDPs.

The MDP (see ``docs/design.md``, "The grid MDP"): ``B`` independent scenes, each an ``H x W`` grid; a state is a cell
``(i, j)`` (row, col; see :mod:`fim_irl.moves`); the actions are a move set (default :data:`MOVES_8`, 9 actions
with stay = 0); a move is allowed iff its target is on the grid and enterable (``valid``). A path of ``T`` moves
visits ``T + 1`` cells ``s_0 .. s_T`` and earns ``sum_t R(s_t)``; its MaxEnt probability is
``exp(sum_t R(s_t) - log Z)``.

Recursion (log space), ``t = T-1 .. 0``::

    V_T(s)     = R(s)
    Q_t(s, a)  = R(s) + V_{t+1}(s + a)        (allowed a; -inf otherwise)
    V_t(s)     = logsumexp_a Q_t(s, a)
    pi_t(a|s)  = exp(Q_t(s, a) - V_t(s))      (0 where V_t(s) = -inf)
    log Z      = V_0(s_0)

Blocked cells get ``V = -inf`` at every step (so they are never entered). ``R = -inf`` marks forbidden cells.

Implementation. ``Q_t(s, a) - R(s)`` only depends on the target cell, so
``V_t = R + log N[exp(V_{t+1})]`` where ``N`` is the neighbour sum over the move set (a separable 3x3 box for
:data:`MOVES_8`), computed on a flat "gutter" layout (:class:`~fim_irl._grid_ops.GutterGrid`) as a few contiguous
slice additions over the whole batch. No dense transition matrix and no ``[B, A, H, W]`` temporary is formed.

- ``solver="linear"`` (fast path, tried first by ``"auto"``): ``y_t = exp(R - r0) * N[y_{t+1}]`` in linear
  space with one scale per scene (renormalised every 16 steps): per step 4 slice additions, 1 multiply, no
  ``exp``/``log`` (:mod:`fim_irl._linear`). ``V`` is only formed (one ``log``) when :attr:`SoftVIResult.values`
  is read; rollouts and the visitation use ``pi_t(a|s) = y_{t+1}(s+a) / N_t(s)`` directly. It is exact (to
  rounding) as long as no enterable cell's ``y`` falls below ``exp(-85)`` (float32; ``exp(-700)`` float64); this
  is checked, and otherwise ``"auto"`` falls back to
- ``solver="log"`` (robust): per step ``V_t = R + m_t + log N[exp(V_{t+1} - m_t)]`` with ``m_t`` the scene's
  maximum; cells whose neighbourhood underflows relative to ``m_t`` are re-solved exactly with a per-cell
  log-sum-exp (a whole step at once when they are many), so it is exact for rewards of any magnitude
  (``|R| = 1e4``, ``-inf`` cells), at 2-6x the cost of the fast path.

The forward pass uses the same factorisation: ``D_{t+1} = y_{t+1} * N^T[D_t / N_t]``.

Memory (lean by design): the fast path stores one ``[T + 1, B, H, W]`` array (``y``) plus a few per-step rows,
e.g. 128x128, B=32, T=30, float32: ~85 MB (66 MB of it ``y``); the log path stores three such arrays. The
visitation adds its output ``D``. The full policy ``pi [B, T, A, H, W]`` (~570 MB there) is only built when
:attr:`SoftVIResult.policy` is read; rollouts and visitation never need it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from . import _workspace
from ._checks import check_horizon, check_reward, check_start, check_valid
from ._grid_ops import GutterGrid, gather_shifted, stack_neighbours
from ._linear import LinearSolution, flush_threshold, linear_forward, linear_solve, underflow_threshold
from .moves import MOVES_4, MOVES_8, moves_tensor

__all__ = ["SoftVIResult", "Visitation", "soft_value_iteration", "state_visitation"]

NEG_INF = float("-inf")


_KNOWN_MOVES = {MOVES_8: list(MOVES_8), MOVES_4: list(MOVES_4)}


def _moves_list(moves) -> list[tuple[int, int]]:
    if isinstance(moves, tuple) and moves in _KNOWN_MOVES:  # the validated defaults: skip re-validation
        return list(_KNOWN_MOVES[moves])
    return [tuple(int(v) for v in row) for row in moves_tensor(moves).tolist()]


class _Lean(NamedTuple):
    """Internals of the log-space solver, time-major, flat in the :class:`GutterGrid` layout (internal)."""

    values: torch.Tensor  # [T+1, n]: V_t, -inf in gutters
    exp_next: torch.Tensor  # [T, n]: exp(V_{t+1} - m_t), 0 on blocked / -inf / gutter cells
    norm: torch.Tensor  # [T, n]: N_t on fast-path cells, +inf on exactly solved cells, N_t + 1 where R = -inf
    flagged: list  # per t: None, ("dense", M, acc) (whole step exact) or (k [K] flat cells, pi [K, A]) solved exactly
    geom: GutterGrid


@dataclass(eq=False)
class SoftVIResult:
    """Result of :func:`soft_value_iteration`.

    Attributes:
        reward: ``[B, H, W]`` the reward as given.
        reward_masked: ``[B, H, W]`` reward with ``-inf`` on blocked cells (what the recursion uses).
        valid: ``[B, H, W]`` bool, enterable cells (all True when none were given).
        moves: The move set, a tuple of ``(di, dj)``; action ``a`` is ``moves[a]``.
        horizon: ``T``, the number of moves.
        start: ``[B, 2]`` start cells, or None.
        log_z: ``[B]`` ``log Z = V_0(start)``, or None without a start.
    """

    reward: torch.Tensor
    reward_masked: torch.Tensor
    valid: torch.Tensor
    moves: tuple[tuple[int, int], ...]
    horizon: int
    start: torch.Tensor | None = None
    log_z: torch.Tensor | None = None
    _values_tm: torch.Tensor | None = field(default=None, repr=False)
    _lean: _Lean | None = field(default=None, repr=False)
    _linear: LinearSolution | None = field(default=None, repr=False)
    _policy: torch.Tensor | None = field(default=None, repr=False)

    @property
    def solver(self) -> str:
        """Which path solved it: ``"linear"`` (fast), ``"log"`` (robust, exact fallback) or ``"autograd"``."""
        return "linear" if self._linear is not None else "log" if self._lean is not None else "autograd"

    @property
    def values_tm(self) -> torch.Tensor:
        """``[T + 1, B, H, W]`` values ``V_t`` (time-major; built on first access for the linear path)."""
        if self._values_tm is None:
            lin = self._linear
            V = lin.y.log()
            lin.geom.scenes(V).add_(lin.logc)
            self._values_tm = lin.geom.interior(V)
        return self._values_tm

    @property
    def values(self) -> torch.Tensor:
        """``[B, T + 1, H, W]`` soft values ``V_t(s)`` (a view of the time-major storage)."""
        return self.values_tm.transpose(0, 1)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(B, H, W)``."""
        return tuple(self.reward.shape)  # type: ignore[return-value]

    def log_policy_step(self, t: int) -> torch.Tensor:
        """``[B, A, H, W]`` ``log pi_t(a | s)`` for one step ``0 <= t < T`` (``-inf`` for disallowed actions)."""
        return _log_policy_step(self.reward_masked, self.values_tm[t], self.values_tm[t + 1], list(self.moves))

    @property
    def policy(self) -> torch.Tensor:
        """``[B, T, A, H, W]`` ``pi_t(a | s)``: rows sum to 1 over allowed actions where ``V_t(s) > -inf``, else 0.

        Built on first access (``B*T*A*H*W`` floats) and cached.
        """
        if self._policy is None:
            self._policy = torch.stack([self.log_policy_step(t).exp() for t in range(self.horizon)], dim=1)
        return self._policy

    def log_policy_at(self, t: int, cells: torch.Tensor) -> torch.Tensor:
        """``log pi_t(. | cell)`` at given cells, exactly, without building the policy.

        Args:
            t: Step, ``0 <= t < T``.
            cells: ``[B, L, 2]`` long cells ``(i, j)`` on the grid.

        Returns:
            ``[B, L, A]`` log-probabilities (``-inf`` for disallowed actions and where ``V_t = -inf``).
        """
        B, H, W = self.shape
        i, j = cells[..., 0], cells[..., 1]
        if self._linear is not None:  # pi_t(a|s) = y_{t+1}(s + a) / N_t(s), exactly normalised
            lin = self._linear
            g = lin.geom
            k = g.flat_index(torch.arange(B, device=cells.device)[:, None], i, j)  # [B, L]
            offs = torch.tensor(g.offsets, device=cells.device)
            yn = lin.y[t + 1][k[..., None] + offs]  # [B, L, A]; gutters are 0 = off-grid
            alive = (lin.y[t][k] > 0)[..., None]
            return torch.where(alive, (yn / yn.sum(dim=-1, keepdim=True)).log(), NEG_INF)
        if self._lean is not None:  # flat gutter layout: neighbours are flat offsets, off-grid reads -inf
            g = self._lean.geom
            k = g.flat_index(torch.arange(B, device=cells.device)[:, None], i, j)  # [B, L]
            offs = torch.tensor(g.offsets, device=cells.device)
            Vt_all, Vn_all = self._lean.values[t], self._lean.values[t + 1]
            vt = Vt_all[k]
            rs = self._lean.values[self.horizon][k]  # V_T = R (masked)
            vn = Vn_all[k[..., None] + offs]
            fin = torch.isfinite(vt)
            out = rs[..., None] + vn - torch.where(fin, vt, torch.zeros_like(vt))[..., None]
            return torch.where(fin[..., None], out, torch.full_like(out, NEG_INF))
        mv = torch.tensor(self.moves, device=cells.device)
        Vt, Vn = self.values_tm[t].reshape(B, -1), self.values_tm[t + 1].reshape(B, -1)
        flat = i * W + j  # [B, L]
        vt = Vt.gather(1, flat)
        rs = self.reward_masked.reshape(B, -1).gather(1, flat)
        ni = i[..., None] + mv[:, 0]
        nj = j[..., None] + mv[:, 1]  # [B, L, A]
        inb = (ni >= 0) & (ni < H) & (nj >= 0) & (nj < W)
        nflat = (ni.clamp(0, H - 1) * W + nj.clamp(0, W - 1)).reshape(B, -1)
        vn = Vn.gather(1, nflat).reshape(ni.shape)
        vn = torch.where(inb, vn, torch.full_like(vn, NEG_INF))
        out = rs[..., None] + vn - torch.where(torch.isfinite(vt), vt, torch.zeros_like(vt))[..., None]
        return torch.where(torch.isfinite(vt)[..., None], out, torch.full_like(out, NEG_INF))


class Visitation(NamedTuple):
    """Result of :func:`state_visitation`.

    Attributes:
        per_step: ``D [B, T + 1, H, W]``: ``D[b, t, i, j]`` = probability of being at ``(i, j)`` after ``t``
            moves; each ``D[b, t]`` sums to 1 (when ``log Z > -inf``).
        svf: ``[B, H, W]`` state-visitation frequencies ``sum_t D_t`` (sums to ``T + 1``).
    """

    per_step: torch.Tensor
    svf: torch.Tensor


def _log_policy_step(Rm: torch.Tensor, Vt: torch.Tensor, Vn: torch.Tensor, moves) -> torch.Tensor:
    neigh = stack_neighbours(Vn, moves, NEG_INF)  # [B, A, H, W]
    fin = torch.isfinite(Vt)[:, None]
    logpi = Rm[:, None] + neigh - torch.where(fin[:, 0], Vt, torch.zeros_like(Vt))[:, None]
    return torch.where(fin, logpi, torch.full_like(logpi, NEG_INF))


def _gather_neighbours(x: torch.Tensor, b, i, j, moves) -> torch.Tensor:
    """``[K, A]`` values of ``x[b, (i, j) + move]`` (``-inf`` off the grid)."""
    H, W = x.shape[-2:]
    mv = torch.tensor(moves, device=x.device)
    ni, nj = i[:, None] + mv[:, 0], j[:, None] + mv[:, 1]
    inb = (ni >= 0) & (ni < H) & (nj >= 0) & (nj < W)
    vals = x[b[:, None].expand_as(ni), ni.clamp(0, H - 1), nj.clamp(0, W - 1)]
    return torch.where(inb, vals, torch.full_like(vals, NEG_INF))


def _dense_backward_step(
    Vn: torch.Tensor, R: torch.Tensor, Vt: torch.Tensor, g: GutterGrid
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact step ``Vt = R + logsumexp_a Vn[. + a]`` with a per-cell maximum (flat gutter layout).

    Returns ``(M, acc)``: the per-cell shift and ``sum_a exp(Vn[. + a] - M)``, so that
    ``pi(a|s) = exp(Vn[s + a] - M[s]) / acc[s]`` is normalised exactly in the forward pass.
    """
    n = g.n
    q = g.p * g.Wp + g.p
    lo, hi = q, n - q
    M = torch.full_like(Vn, NEG_INF)
    Mi = M[lo:hi]
    for d in g.offsets:
        torch.maximum(Mi, Vn[lo + d : hi + d], out=Mi)
    M.nan_to_num_(neginf=0.0)
    acc = torch.zeros_like(Vn)
    ai = acc[lo:hi]
    tmp = torch.empty_like(Mi)
    for d in g.offsets:
        torch.sub(Vn[lo + d : hi + d], Mi, out=tmp)
        ai.add_(tmp.exp_())
    torch.log(acc, out=Vt)
    Vt.add_(R).add_(M)
    return M, acc


def _dense_forward_step(D: torch.Tensor, Dn: torch.Tensor, Vn: torch.Tensor, M: torch.Tensor, acc: torch.Tensor, g):
    """Exact step ``Dn[s + a] += D[s] * exp(Vn[s + a] - M[s]) / acc[s]`` (flat gutter layout)."""
    n = g.n
    q = g.p * g.Wp + g.p
    lo, hi = q, n - q
    scale = torch.where((D > 0) & (acc > 0), D / acc, 0.0)[lo:hi]
    Ml = M[lo:hi]
    Dn.zero_()
    tmp = torch.empty_like(Ml)
    for d in g.offsets:
        torch.sub(Vn[lo + d : hi + d], Ml, out=tmp)
        Dn[lo + d : hi + d].addcmul_(tmp.exp_(), scale)


def _lean_solve(Rm: torch.Tensor, T: int, moves: list[tuple[int, int]]) -> _Lean:
    """Backward pass of the lean solver on ``Rm`` (``-inf`` = blocked / forbidden). No autograd."""
    B, H, W = Rm.shape
    dt, dev = Rm.dtype, Rm.device
    g = GutterGrid(B, H, W, moves)
    n = g.n
    R = g.pad(Rm, NEG_INF)  # [n]
    V = torch.empty((T + 1, n), dtype=dt, device=dev)
    E = torch.empty((T, n), dtype=dt, device=dev)
    norm = torch.empty((T, n), dtype=dt, device=dev)
    S = torch.zeros(n, dtype=dt, device=dev)
    tmp = torch.zeros(n, dtype=dt, device=dev)
    V[T] = R
    E[:, : g.pre] = NEG_INF  # exp'd to 0 in place below; the loop only writes the scenes' part of E
    E[:, g.end :] = NEG_INF
    ok = torch.isfinite(R)
    okpen = (~ok).to(dt)  # +1 where a cell is never occupied with positive probability: keeps D / N finite
    tiny = math.exp(-underflow_threshold(dt))
    flush = flush_threshold(dt)
    offs = torch.tensor(g.offsets, device=dev)
    flagged: list = [None] * T
    for t in range(T - 1, -1, -1):
        Vn, Vt, Et, Nt = V[t + 1], V[t], E[t], norm[t]
        m = g.scenes(Vn).amax(dim=1, keepdim=True).nan_to_num_(neginf=0.0)  # [B, 1]
        torch.sub(g.scenes(Vn), m, out=g.scenes(Et))
        torch.nn.functional.threshold_(Et, flush, NEG_INF)  # no subnormals; dropped terms < e^-25 relative
        Et.exp_()
        g.neighbour_sum(Et, S, tmp)
        torch.log(S, out=Vt)
        Vt.add_(R)
        g.scenes(Vt).add_(m)
        torch.add(S, okpen, out=Nt)
        if float(Nt.amin()) < tiny:  # some cells underflowed relative to m_t: solve them exactly
            (k,) = ((Nt < tiny) & ok).nonzero(as_tuple=True)
            if k.numel() * 16 > n:  # many: exact per-cell log-sum-exp over the whole grid for this step
                M, acc = _dense_backward_step(Vn, R, Vt, g)
                Nt.fill_(float("inf"))
                flagged[t] = ("dense", M, acc)
                continue
            vals = Vn[k[:, None] + offs]  # [K, A]; gutter neighbours are -inf = off-grid
            lse = torch.logsumexp(vals, dim=1)
            fin = torch.isfinite(lse)
            Vt[k] = R[k] + lse
            pi = torch.where(fin[:, None], (vals - torch.where(fin, lse, 0.0)[:, None]).exp(), 0.0)
            Nt[k] = float("inf")
            flagged[t] = (k, pi)
    return _Lean(V, E, norm, flagged, g)


def _autograd_solve(Rm: torch.Tensor, T: int, moves: list[tuple[int, int]]) -> torch.Tensor:
    """Plain differentiable recursion (stacked log-sum-exp per step); ``[T + 1, B, H, W]``."""
    Vs = [Rm]
    Vn = Rm
    for _ in range(T):
        neigh = stack_neighbours(Vn, moves, NEG_INF)  # [B, A, H, W]
        anyfin = torch.isfinite(neigh).any(dim=1)
        safe = torch.where(anyfin[:, None], neigh, torch.zeros_like(neigh))
        lse = torch.logsumexp(safe, dim=1)
        Vn = Rm + torch.where(anyfin, lse, torch.full_like(lse, NEG_INF))
        Vs.append(Vn)
    return torch.stack(Vs[::-1], dim=0)


def soft_value_iteration(
    reward: torch.Tensor,
    *,
    horizon: int,
    valid: torch.Tensor | None = None,
    moves: Sequence[Sequence[int]] | torch.Tensor = MOVES_8,
    start: torch.Tensor | None = None,
    differentiable: bool = False,
    solver: str = "auto",
) -> SoftVIResult:
    """Finite-horizon soft (MaxEnt) value iteration, batched over scenes.

    Args:
        reward: ``[B, H, W]`` float32/float64 per-cell reward ``R``; ``-inf`` forbids a cell, NaN/+inf rejected.
        horizon: ``T >= 1``, the number of moves (paths visit ``T + 1`` cells).
        valid: Optional ``[B, H, W]`` (or ``[H, W]``) bool mask of enterable cells; None = all.
        moves: Move set ``[A, 2]`` of ``(di, dj)``: :data:`MOVES_8` (default, 9 actions), :data:`MOVES_4`
            (5) or any distinct offsets. Action ``a`` of the policy is ``moves[a]``.
        start: Optional ``[B, 2]`` (or ``[2]``) long start cells ``(i, j)``; they must be on the grid and valid.
            Fills :attr:`SoftVIResult.log_z` and is the default start of :func:`state_visitation`.
        differentiable: False (default): the lean, fast, exact solver under ``torch.no_grad`` (use
            :func:`maxent_irl_loss` for gradients). True: a plain recursion that autograd can differentiate
            (``values``, ``log_z`` and ``policy`` carry gradients to ``reward``).
        solver: Non-differentiable solver: ``"auto"`` (default: the linear-space fast path, falling back to the
            log-space path when the rewards' range is too wide for it), ``"linear"`` (fast path or ValueError)
            or ``"log"`` (always the log-space path). All give the same result up to rounding.

    Returns:
        :class:`SoftVIResult` with ``values [B, T + 1, H, W]``, ``log_z [B]`` (with ``start``) and a lazily
        built ``policy [B, T, A, H, W]``.

    Raises:
        ValueError: On a wrong shape/dtype of ``reward``, ``valid`` or ``start``, a start off the grid or on a
            blocked cell, ``horizon < 1`` or an invalid move set.
    """
    check_reward(reward)
    T = check_horizon(horizon)
    B, H, W = reward.shape
    vmask = check_valid(valid, (B, H, W))
    if vmask is None:
        vmask = torch.ones((B, H, W), dtype=torch.bool, device=reward.device)
    mv = _moves_list(moves)
    # without a mask every on-grid start is valid: skip the lookup
    st = None if start is None else check_start(start, B, H, W, None if valid is None else vmask, reward.device)
    if solver not in ("auto", "linear", "log"):
        raise ValueError(f"solver must be 'auto', 'linear' or 'log', got {solver!r}")
    V = lean = linear = None
    log_z = None
    if differentiable:
        Rm = torch.where(vmask, reward, torch.full_like(reward, NEG_INF))
        V = _autograd_solve(Rm, T, mv)
    else:
        with torch.no_grad():
            Rm = reward.detach() if valid is None else torch.where(vmask, reward.detach(), NEG_INF)
            if solver != "log":
                linear = linear_solve(Rm, T, mv)
                if linear is None and solver == "linear":
                    raise ValueError("solver='linear' cannot represent these rewards (range too wide); use 'auto'")
            if linear is None:
                lean = _lean_solve(Rm, T, mv)
                V = lean.geom.interior(lean.values)
            elif st is not None:
                log_z = linear.y[0][linear.geom.start_index(st)].log() + linear.logc0()
    if st is not None and log_z is None:
        log_z = V[0][torch.arange(B, device=reward.device), st[:, 0], st[:, 1]]
    result = SoftVIResult(
        reward=reward,
        reward_masked=Rm,
        valid=vmask,
        moves=tuple(mv),
        horizon=T,
        start=st,
        log_z=log_z,
        _values_tm=V,
        _lean=lean,
        _linear=linear,
    )
    return result


def _lean_forward(res: SoftVIResult, start: torch.Tensor) -> torch.Tensor:
    """Forward pass of the lean solver: ``D`` ``[T + 1, n]``, flat and time-major (a new tensor). No autograd.

    ``D_{t+1}(s') = E_t(s') * sum_a (D_t / N_t)(s' - a)`` plus the outflow of the exactly solved cells.
    """
    B, H, W = res.shape
    T = res.horizon
    lean = res._lean
    g = lean.geom
    E, norm = lean.exp_next, lean.norm
    dt, dev = norm.dtype, norm.device
    n = g.n
    D = torch.empty((T + 1, n), dtype=dt, device=dev)
    D[0].zero_()
    ar = torch.arange(B, device=dev)
    D[0][g.flat_index(ar, start[:, 0], start[:, 1])] = 1.0
    G = torch.empty(n, dtype=dt, device=dev)
    out = torch.zeros(n, dtype=dt, device=dev)
    tmp = torch.zeros(n, dtype=dt, device=dev)
    offs = torch.tensor(g.offsets, device=dev)
    dmin = 1e-30 if dt == torch.float32 else 1e-300
    for t in range(T):
        torch.div(D[t], norm[t], out=G)
        g.neighbour_sum(G, out, tmp, sign=-1)
        Dn = D[t + 1]
        torch.mul(out, E[t], out=Dn)
        torch.nn.functional.threshold_(Dn, dmin, 0.0)  # flush probabilities < 1e-30 (no subnormals)
        f = lean.flagged[t]
        if f is not None and len(f) == 3:  # ("dense", M, acc): this step was solved with per-cell maxima
            _dense_forward_step(D[t], Dn, lean.values[t + 1], f[1], f[2], g)
            torch.nn.functional.threshold_(Dn, dmin, 0.0)
        elif f is not None:
            k, pi = f
            contrib = D[t][k][:, None] * pi  # [K, A]; lands on k + offset (pi = 0 on gutter targets)
            Dn.index_add_(0, (k[:, None] + offs).reshape(-1), contrib.reshape(-1))
    return D


def _generic_forward(pi: torch.Tensor, start: torch.Tensor, moves: list[tuple[int, int]]) -> torch.Tensor:
    """Forward pass from an explicit policy ``[B, T, A, H, W]`` (autograd-friendly); ``[T + 1, B, H, W]``."""
    B, T, A, H, W = pi.shape
    D0 = torch.zeros((B, H, W), dtype=pi.dtype, device=pi.device)
    D0[torch.arange(B, device=pi.device), start[:, 0], start[:, 1]] = 1.0
    Ds = [D0]
    for t in range(T):
        X = Ds[-1][:, None] * pi[:, t]  # [B, A, H, W]: mass leaving s by action a
        # mass lands on s + a: out[s'] = X[s' - a]
        Ds.append(sum(gather_shifted(X[:, a], -di, -dj, 0.0) for a, (di, dj) in enumerate(moves)))
    return torch.stack(Ds, dim=0)


def visitation_frequency(result: SoftVIResult) -> torch.Tensor:
    """``[B, H, W]`` SVF of a result from its own start, without keeping ``D`` (for the losses; internal).

    The fast path's per-step ``D`` then lives in a pooled buffer: at 128x128 a fresh one costs more page faults
    than the pass itself.
    """
    lin = result._linear
    if lin is None or result.start is None or result.reward.device.type != "cpu":
        return state_visitation(result).svf
    D = _workspace.empty((result.horizon + 1, lin.geom.n), result.reward.dtype, result.reward.device)
    svf = lin.geom.interior(linear_forward(lin, result.start, out=D).sum(dim=0)).contiguous()
    _workspace.give_back(D)
    return svf


def _flat_visitation(D: torch.Tensor, g: GutterGrid) -> Visitation:
    """:class:`Visitation` of a flat ``[T + 1, n]`` gutter-layout ``D`` (the sum runs over contiguous rows)."""
    return Visitation(per_step=g.interior(D).transpose(0, 1), svf=g.interior(D.sum(dim=0)).contiguous())


def state_visitation(
    policy: SoftVIResult | torch.Tensor,
    *,
    start: torch.Tensor | None = None,
    moves: Sequence[Sequence[int]] | torch.Tensor | None = None,
) -> Visitation:
    """State-visitation distribution of the policy from a start cell.

    Args:
        policy: A :class:`SoftVIResult` (fast, memory-lean path; differentiable when it was solved with
            ``differentiable=True``) or an explicit policy tensor ``[B, T, A, H, W]`` (``pi[b, t, a, i, j]``).
        start: ``[B, 2]`` long start cells ``(i, j)``; defaults to the result's ``start``.
        moves: Move set of an explicit policy tensor; inferred from ``A`` (9: :data:`MOVES_8`, 5:
            :data:`MOVES_4`) when omitted. Ignored for a :class:`SoftVIResult`.

    Returns:
        :class:`Visitation` with ``per_step [B, T + 1, H, W]`` and ``svf [B, H, W]`` (sums to ``T + 1``).

    Raises:
        ValueError: On a wrong policy shape, a missing/invalid ``start`` or an unknown move set.
    """
    if isinstance(policy, SoftVIResult):
        B, H, W = policy.shape
        if start is None:
            start = policy.start
        if start is None:
            raise ValueError("start must be given ([B, 2] long cells) when the SoftVIResult was solved without one")
        # the result's own start was checked when it was solved
        st = start if start is policy.start else check_start(start, B, H, W, policy.valid, policy.reward.device)
        if policy._linear is not None:  # flat [T + 1, n] in the gutter layout
            return _flat_visitation(linear_forward(policy._linear, st), policy._linear.geom)
        if policy._lean is not None:
            return _flat_visitation(_lean_forward(policy, st), policy._lean.geom)
        D = _generic_forward(policy.policy, st, list(policy.moves))
    elif isinstance(policy, torch.Tensor):
        if policy.ndim != 5 or policy.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"policy must be a float tensor [B, T, A, H, W], got {tuple(policy.shape)} {policy.dtype}")
        B, T, A, H, W = policy.shape
        if moves is None:
            if A == len(MOVES_8):
                moves = MOVES_8
            elif A == len(MOVES_4):
                moves = MOVES_4
            else:
                raise ValueError(f"moves must be given for a policy with A={A} actions (only 9 and 5 are inferred)")
        mv = _moves_list(moves)
        if len(mv) != A:
            raise ValueError(f"moves has {len(mv)} actions but policy has A={A}")
        if start is None:
            raise ValueError("start must be given as [B, 2] long cells for a policy tensor")
        st = check_start(start, B, H, W, None, policy.device)
        D = _generic_forward(policy, st, mv)
    else:
        raise ValueError(f"policy must be a SoftVIResult or a [B, T, A, H, W] tensor, got {type(policy).__name__}")
    per_step = D.transpose(0, 1)
    return Visitation(per_step=per_step, svf=D.sum(dim=0))
