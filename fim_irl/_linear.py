"""The linear-space fast path of soft value iteration and its state visitation (internal).

See :mod:`fim_irl.soft_vi` for the recursion. Here ``y_t = exp(V_t - c_t)`` obeys ``y_t = X * N[y_{t+1}]`` with
``X = exp(R - r0)`` (``r0`` the scene's largest reward) and ``c_t = c_{t+1} + r0``; every 16 steps (float32) a
scene is divided by its maximum ``m_t`` and ``log m_t`` joins ``c``. Everything is time-major and flat in the
:class:`~fim_irl._grid_ops.GutterGrid` layout.

At 32x32 a time step is ~5 ops of ~4-5 us each, and building the loops' ~200 strided views took ~0.1 ms per
pass: :class:`LinearWorkspace` holds the buffers together with their prebuilt views and goes back to the
:mod:`~fim_irl._workspace` pool when the result that owns it dies.
"""

from __future__ import annotations

import math
import threading

import torch

from . import _workspace
from ._grid_ops import GutterGrid, StepNeighbourSums

NEG_INF = float("-inf")


def underflow_threshold(dtype: torch.dtype) -> float:
    """``-log`` of the smallest neighbour sum the log-space path's fast cells trust."""
    return 60.0 if dtype == torch.float32 else 600.0


def flush_threshold(dtype: torch.dtype) -> float:
    """Exponents below this are flushed to exactly 0 (``exp`` would give subnormals, which are ~100x slower)."""
    return -85.0 if dtype == torch.float32 else -700.0


def renorm_every(num_moves: int, dtype: torch.dtype) -> int:
    """Steps between renormalisations for ``A = num_moves`` moves.

    ``y`` grows at most ``A``-fold per step, so ``A^every`` stays below ``2e15`` (float32; ``2e61`` float64): far
    from overflow, and the forward pass's flush bound holds. 16 (float32) / 64 (float64) for :data:`MOVES_8`;
    fewer for large custom move sets (e.g. 8 for a 9x9 box).
    """
    limit, cap = (35.2, 16) if dtype == torch.float32 else (141.4, 64)  # log(2e15), log(2e61)
    return max(1, min(cap, int(limit / math.log(max(num_moves, 2)))))


class LinearWorkspace:
    """Buffers and prebuilt time-loop views of the fast path for one ``(B, H, W, T, moves, dtype, device)``.

    Only ``y`` is stored per step: the neighbour sums ``N_t`` of the backward pass and the forward pass's
    ``G_t = D_t / N_t`` live in rows that are reused every step (and so stay in cache).

    Attributes:
        geom: The gutter layout; ``n = geom.n`` flat cells per time step.
        R: ``[n]`` padded reward; gutters hold ``-inf`` from construction on, only the interior is rewritten.
        pen: ``[n]`` 1.0 where ``R = -inf`` (gutters, blocked and forbidden cells), else 0: added before the
            underflow minima so that only enterable cells count.
        Y: ``[T + 1, n]`` ``y_t`` (0 on ``-inf`` cells).
        N: ``[2, n]`` backward neighbour sums: row 0 ends up holding ``N_0``, row 1 every later step's.
        G: ``[2, n]`` the forward pass's ``G_t`` (ping-pong).
        K: ``[1, n]`` the forward pass's ``N^T[G_t]``.
        tmp, chk: ``[n]`` scratch (the neighbour sums' first pass; the underflow checks).
        lock: Held by a forward pass (it writes ``G``, ``K`` and ``tmp``).

    The neighbour sums only write their written range, so ``N`` and ``K`` are zero outside it forever.
    """

    _BUFFERS = ("R", "pen", "Y", "N", "G", "K", "tmp", "chk")

    def __init__(self, B: int, H: int, W: int, T: int, moves: list[tuple[int, int]], dtype, device) -> None:
        self.shape = (B, H, W, T, list(moves))
        n = GutterGrid(B, H, W, moves).n
        self.R = torch.full((n,), NEG_INF, dtype=dtype, device=device)
        self.pen = torch.empty((n,), dtype=dtype, device=device)
        self.Y = torch.empty((T + 1, n), dtype=dtype, device=device)
        self.Y[T].zero_()
        self.N = torch.zeros((2, n), dtype=dtype, device=device)
        self.G = torch.zeros((2, n), dtype=dtype, device=device)
        self.K = torch.zeros((1, n), dtype=dtype, device=device)
        self.tmp = torch.empty((n,), dtype=dtype, device=device)
        self.chk = torch.empty((n,), dtype=dtype, device=device)
        self._build_views()

    def _build_views(self) -> None:
        B, H, W, T, moves = self.shape
        g = self.geom = GutterGrid(B, H, W, moves)
        self.R_interior = g.interior(self.R)  # [B, H, W] view
        self.backward = StepNeighbourSums(g, self.Y, self.N, self.tmp)
        self.forward = StepNeighbourSums(g, self.G, self.K, self.tmp, sign=-1)
        self.Yr, self.Nr, self.Gr = self.Y.unbind(0), self.N.unbind(0), self.G.unbind(0)
        self.lock = threading.Lock()
        self.nbytes = sum(getattr(self, b).numel() for b in self._BUFFERS) * self.Y.element_size()

    def __getstate__(self) -> dict:
        """Pickle / deepcopy the buffers only (views and the lock are rebuilt)."""
        return {"shape": self.shape, **{b: getattr(self, b) for b in self._BUFFERS}}

    def __setstate__(self, state: dict) -> None:  # noqa: D105
        self.__dict__.update(state)
        self._build_views()

    @staticmethod
    def key(B: int, H: int, W: int, T: int, moves: list[tuple[int, int]], dtype, device) -> tuple:
        """Pool key of a workspace."""
        return ("linear", B, H, W, T, tuple(moves), dtype, str(device))


class LinearSolution:
    """A successful fast-path solve: the workspace it lives in plus the per-scene scales (internal).

    The workspace's buffers must never be handed out: everything public is computed from them into new tensors.
    """

    __slots__ = ("ws", "r0", "rescale", "horizon", "__weakref__")

    def __init__(self, ws: LinearWorkspace, key: tuple | None, r0: torch.Tensor, rescale: dict, horizon: int) -> None:
        self.ws = ws
        self.r0 = r0  # [B, 1]: the scenes' largest rewards
        self.rescale = rescale  # {t: [B, 1] m_t}: y_t = X * N_t / m_t at renormalised steps
        self.horizon = horizon
        if key is not None:
            _workspace.put_when_dead(self, key, ws)

    @property
    def geom(self) -> GutterGrid:
        """The gutter layout."""
        return self.ws.geom

    @property
    def y(self) -> torch.Tensor:
        """``[T + 1, n]`` ``y_t = exp(V_t - c_t)`` (read-only use)."""
        return self.ws.Y

    @property
    def logc(self) -> torch.Tensor:
        """``[T + 1, B, 1]`` scales ``c_t = (T - t + 1) r0 + sum_{u >= t} log m_u`` (a new tensor)."""
        T = self.horizon
        r0 = self.r0
        steps = torch.arange(T + 1, 0, -1, dtype=r0.dtype, device=r0.device)[:, None, None]
        c = steps * r0  # [T + 1, B, 1]
        for u, m in self.rescale.items():
            c[: u + 1] += m.log()
        return c

    def logc0(self) -> torch.Tensor:
        """``[B]`` ``c_0`` (what ``log Z`` adds to ``log y_0``)."""
        c = self.r0[:, 0] * (self.horizon + 1)
        for m in self.rescale.values():
            c = c + m[:, 0].log()
        return c


def _release(key: tuple | None, ws: LinearWorkspace) -> None:
    if key is not None:
        _workspace.put(key, ws)


def linear_solve(Rm: torch.Tensor, T: int, moves: list[tuple[int, int]]) -> LinearSolution | None:
    """Backward pass of the fast path on ``Rm`` (``[B, H, W]``, ``-inf`` = blocked / forbidden). No autograd.

    Returns None (and the caller uses the log-space solver) when a value of an enterable cell falls below
    ``exp(-85)`` (float32; ``exp(-700)`` float64) at any step: one minimum over all steps at the end, plus one
    after 8 steps and one at each renormalisation so that wide reward ranges give up early.
    """
    B, H, W = Rm.shape
    dt, dev = Rm.dtype, Rm.device
    # pooled on the CPU only: there fresh buffers cost page faults; on a GPU torch's caching allocator has them
    key = LinearWorkspace.key(B, H, W, T, moves, dt, dev) if dev.type == "cpu" else None
    ws = None if key is None else _workspace.take(key)
    if ws is None:
        ws = LinearWorkspace(B, H, W, T, moves, dt, dev)
    g = ws.geom
    R, pen, chk = ws.R, ws.pen, ws.chk
    ws.R_interior.copy_(Rm)
    torch.eq(R, NEG_INF, out=pen)
    r0 = g.scenes(R).amax(dim=1, keepdim=True).nan_to_num_(neginf=0.0)  # [B, 1]
    flush = flush_threshold(dt)
    floor = math.exp(flush)
    X = ws.Yr[T]  # y_T = exp(R - r0)
    Xs = g.scenes(X)  # X's rows before the first scene stay 0 from the workspace's construction on
    torch.sub(g.scenes(R), r0, out=Xs)
    torch.nn.functional.threshold_(Xs, flush, NEG_INF)
    Xs.exp_()
    every = renorm_every(len(moves), dt)
    rescale = {}
    step, Yr, Nr = ws.backward, ws.Yr, ws.Nr

    def underflowed(y: torch.Tensor) -> bool:  # some enterable cell below the floor (pen lifts the others)
        return float(torch.add(y, pen, out=chk).amin()) < floor

    # No per-step flush: values below `floor` (subnormals included) are found by the minima.
    for t in range(T - 1, -1, -1):
        r = 1 if t else 0
        step(t + 1, r)
        Yt = Yr[t]
        torch.mul(Nr[r], X, out=Yt)
        if t > 0 and (T - t) % every == 0:
            Yv = g.scenes(Yt)
            mx = Yv.amax(dim=1, keepdim=True).clamp_min_(floor)  # a scene below the floor fails the check
            Yv.div_(mx)
            rescale[t] = mx
            if underflowed(Yt):
                _release(key, ws)
                return None
        elif t > 0 and T - t == 8 and underflowed(Yt):  # wide reward ranges underflow within a few steps
            _release(key, ws)
            return None
    torch.amin(ws.Y, dim=0, out=chk)
    if not float(chk.add_(pen).amin()) >= floor:  # an enterable cell underflowed at some step (or NaN)
        _release(key, ws)
        return None
    return LinearSolution(ws, key, r0, rescale, T)


def linear_forward(sol: LinearSolution, start: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Forward pass of the fast path: ``D`` ``[T + 1, n]``, flat and time-major (``out`` or a new tensor).

    ``D_{t+1} = y_{t+1} * N^T[D_t / N_t]``. Since ``y_t = X * N_t / m_t`` (``m_t`` the renormalisation, 1 on
    most steps), ``G_t = D_t / N_t`` obeys ``G_{t+1} = X * K_{t+1} / m_{t+1}`` with ``K_{t+1} = N^T[G_t]``, and
    ``D_{t+1} = G_{t+1} * N_{t+1} = K_{t+1} * y_{t+1}``: one neighbour sum and two multiplies per step, no
    division, and no ``N_t`` but ``N_0`` (for ``G_0``). ``G_t <= 1 / N_t <= exp(85)`` on reachable cells
    (float32), so it cannot overflow. ``G`` is flushed below ``1e-30`` every 4th step (no subnormals at its
    frontier): a flushed cell held ``D = G * N < 1e-30 * A * 2e15 ~ 2e-14 A`` (float32; ``N <= A * 2e15`` between
    renormalisations, see :func:`renorm_every`), far below float32 rounding of the visitation. A start with
    ``log Z = -inf`` gets ``D_t = 0`` for ``t >= 1``.
    """
    ws = sol.ws
    g = ws.geom
    T = sol.horizon
    n = g.n
    dt, dev = ws.Y.dtype, ws.Y.device
    dmin = 1e-30 if dt == torch.float32 else 1e-300
    k0 = g.start_index(start)
    X, Yr, Gr, K = ws.Yr[T], ws.Yr, ws.Gr, ws.K[0]
    D = torch.empty((T + 1, n), dtype=dt, device=dev) if out is None else out
    Dr = D.unbind(0)  # rows 1..T are written whole by the loop
    Dr[0].zero_()
    Dr[0][k0] = 1.0
    with ws.lock:
        Gr[0].zero_()
        # G_0 = D_0 / N_0; a start with y_0 = 0 (log Z = -inf) sends nothing on (and no inf * 0 = NaN)
        n0 = ws.Nr[0][k0]
        Gr[0][k0] = torch.where(ws.Yr[0][k0] > 0, n0.reciprocal(), 0.0)
        step = ws.forward
        for t in range(T):
            step(t % 2, 0)
            Gn = Gr[(t + 1) % 2]
            torch.mul(K, X, out=Gn)
            m = sol.rescale.get(t + 1)
            if m is not None:
                g.scenes(Gn).div_(m)
            if t % 4 == 3:  # flush values < 1e-30: no subnormals piling up at the frontier
                torch.nn.functional.threshold_(Gn, dmin, 0.0)
            torch.mul(K, Yr[t + 1], out=Dr[t + 1])
    return D


def linear_sample(
    sol: LinearSolution, start: torch.Tensor, num_samples: int, generator: torch.Generator | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rollouts on the fast path: ``(cells [B, L, T + 1, 2], actions [B, L, T], log_prob [B, L] float64)``.

    ``pi_t(a | s) = y_{t+1}(s + a) / N_t(s)`` with ``N_t(s) = sum_a y_{t+1}(s + a)``, so the walkers sample from
    the CDF of the gathered ``y_{t+1}`` directly (scaled by ``N_t``, the same draw as the normalised CDF up to
    rounding), and move as flat gutter positions (a flat offset per move); cells are formed once at the end.
    One uniform draw per path and step, in the same order as the generic sampler. The caller checked ``start``.
    """
    ws = sol.ws
    g = ws.geom
    T, B, L = sol.horizon, g.B, num_samples
    Y = ws.Yr
    dev, dt = ws.Y.device, ws.Y.dtype
    offs = torch.tensor(g.offsets, device=dev)  # [A]
    arange_a = torch.arange(len(g.offsets), device=dev)
    ks = torch.empty((T + 1, B, L), dtype=torch.long, device=dev)  # flat positions, time-major
    acts = torch.empty((T, B, L), dtype=torch.long, device=dev)
    k0 = g.start_index(start)
    dead = Y[0][k0] <= 0  # [B]: log Z = -inf
    if bool(dead.any()):
        b = int(dead.nonzero()[0, 0])
        raise ValueError(f"start of scene {b} has log Z = -inf: no path of positive probability to sample")
    k = ks[0]
    k.copy_(k0[:, None].expand(B, L))
    log_prob = torch.zeros((B, L), dtype=torch.float64, device=dev)
    for t in range(T):
        yn = Y[t + 1][k[..., None] + offs]  # [B, L, A]: unnormalised pi; gutters and blocked cells hold 0
        cdf = yn.cumsum(dim=-1)
        total = cdf[..., -1:]  # N_t(s) > 0: walkers only reach cells with y_t > 0
        u = torch.rand((B, L, 1), generator=generator, device=dev, dtype=dt) * total
        # first action whose CDF exceeds u; never past the last action of positive probability (rounding guard)
        last_pos = torch.where(yn > 0, arange_a, -1).amax(dim=-1)
        a = torch.minimum((cdf <= u).sum(dim=-1), last_pos, out=acts[t])
        log_prob += (yn.gather(-1, a[..., None]) / total).log_()[..., 0]
        k = torch.add(k, offs[a], out=ks[t + 1])
    rel = ks - (torch.arange(B, device=dev) * g.L + g.pre)[:, None]  # [T + 1, B, L] position within its scene
    cells = torch.stack((rel // g.Wp, rel % g.Wp), dim=-1).permute(1, 2, 0, 3).contiguous()
    return cells, acts.permute(1, 2, 0).contiguous(), log_prob
