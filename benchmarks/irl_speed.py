"""Speed of the fim_irl engine vs a dense tabular numpy reference (MCE IRL as usually written).

One "pass" = backward (soft value iteration) + forward (state visitation) + loss (NLL of a demo and its gradient
SVF - demo counts) on the same MDPs: batch 32 scenes, horizon 30, 9 actions (8 neighbours + stay), grids
16x16, 32x32, 64x64. The reference builds the dense transition tensor P[S, A, S] (float64, like imitation's
``mce_partition_fh`` / ``mce_occupancy_measures``), then per step ``Q = R + P @ V`` (one dense mat-vec),
``V = logsumexp_a Q``, ``pi = exp(Q - V)``; forward ``D_{t+1} = (D_t pi_t) @ P`` (one dense vec-mat). Building P
is not timed. At 64x64 P is 1.2 GB per scene: the reference runs on 2 scenes and is scaled to 32.

Usage::

    .venv/bin/python benchmarks/irl_speed.py            # print the tables
    .venv/bin/python benchmarks/irl_speed.py --write    # also append them to benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

if "--threads" in sys.argv:  # must be set before numpy / torch start their thread pools
    _n = sys.argv[sys.argv.index("--threads") + 1]
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = _n

import numpy as np
import torch

from benchmarks._common import ROOT, append_results, machine_line, utc_stamp
from fim_irl import (
    MOVES_8,
    maxent_irl_loss,
    sample_rollouts,
    soft_value_iteration,
    state_visitation,
)

B, T, A = 32, 30, 9


# ----------------------------------------------------------------------------------------------------------------
# dense tabular reference (numpy, float64)
# ----------------------------------------------------------------------------------------------------------------
def dense_transitions(H: int, W: int, moves=MOVES_8) -> tuple[np.ndarray, np.ndarray]:
    """P [S, A, S] (1 where move a from s lands on s'), allowed [S, A]."""
    S = H * W
    P = np.zeros((S, len(moves), S))
    allowed = np.zeros((S, len(moves)), dtype=bool)
    for i in range(H):
        for j in range(W):
            for a, (di, dj) in enumerate(moves):
                ni, nj = i + di, j + dj
                if 0 <= ni < H and 0 <= nj < W:
                    P[i * W + j, a, ni * W + nj] = 1.0
                    allowed[i * W + j, a] = True
    return P, allowed


def ref_backward(r: np.ndarray, P: np.ndarray, mask: np.ndarray, T: int):
    """Finite-horizon soft VI, V_T = R; returns V [T+1, S], pi [T, S, A]."""
    S, A_, _ = P.shape
    V = np.empty((T + 1, S))
    pi = np.empty((T, S, A_))
    V[T] = r
    for t in range(T - 1, -1, -1):
        Q = r[:, None] + (P.reshape(S * A_, S) @ V[t + 1]).reshape(S, A_) + mask
        m = Q.max(axis=1, keepdims=True)
        V[t] = m[:, 0] + np.log(np.exp(Q - m).sum(axis=1))
        pi[t] = np.exp(Q - V[t][:, None])
    return V, pi


def ref_forward(pi: np.ndarray, P: np.ndarray, s0: int):
    T_, S, A_ = pi.shape
    D = np.zeros((T_ + 1, S))
    D[0, s0] = 1.0
    Pf = P.reshape(S * A_, S)
    for t in range(T_):
        D[t + 1] = (D[t][:, None] * pi[t]).reshape(-1) @ Pf
    return D


def ref_pass(r, P, mask, s0, demo_idx, T):
    t0 = time.perf_counter()
    V, pi = ref_backward(r, P, mask, T)
    t1 = time.perf_counter()
    D = ref_forward(pi, P, s0)
    t2 = time.perf_counter()
    svf = D.sum(0)
    counts = np.bincount(demo_idx, minlength=r.size).astype(float)
    loss = V[0, s0] - r[demo_idx].sum()
    grad = svf - counts
    t3 = time.perf_counter()
    return (t1 - t0, t2 - t1, t3 - t2), V[0, s0], svf, loss, grad


# ----------------------------------------------------------------------------------------------------------------
# MDPs shared by both
# ----------------------------------------------------------------------------------------------------------------
def make_mdps(H: int, W: int, seed: int = 0, scale: float = 1.0):
    g = torch.Generator().manual_seed(seed)
    R = torch.randn(B, H, W, generator=g) * scale
    start = torch.tensor([[H // 4, W // 2]] * B)
    # demo: straight along +i (first axis), then stay
    L = min(T + 1, H - H // 4)
    demo = torch.stack([torch.arange(L) + H // 4, torch.full((L,), W // 2)], dim=1)[None].expand(B, L, 2).contiguous()
    return R, start, demo


def median_time(fn, repeats: int) -> float:
    """Fastest of ``repeats`` runs: the machine is shared, so the minimum is the least-disturbed estimate."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def torch_times(R, start, demo, repeats: int, L: int = 64):
    res = soft_value_iteration(R, horizon=T, start=start)
    state_visitation(res)
    t_b = median_time(lambda: soft_value_iteration(R, horizon=T, start=start), repeats)
    t_f = median_time(lambda: state_visitation(res), repeats)

    def loss_pass():
        Rg = R.clone().requires_grad_(True)
        maxent_irl_loss(Rg, demo_path=demo, start=start, horizon=T).backward()

    t_l = median_time(loss_pass, repeats)
    gen = torch.Generator().manual_seed(0)
    t_s = median_time(lambda: sample_rollouts(res, num_samples=L, generator=gen), max(3, repeats // 2))
    return t_b, t_f, t_l, t_s, res


def speed_table(sizes, repeats: int) -> tuple[str, list[dict]]:
    rows = []
    for H in sizes:
        R, start, demo = make_mdps(H, H)
        t_b, t_f, t_l, t_s, res = torch_times(R, start, demo, repeats)
        # reference: its cost does not depend on the reward values, so time a few scenes (fastest of a few runs
        # each, as for ours) and scale to the batch; it also checks that both agree on those scenes
        P, allowed = dense_transitions(H, H)
        mask = np.where(allowed, 0.0, -np.inf)
        n_ref, reps = {16: (8, 3), 32: (4, 3), 64: (2, 1)}.get(H, (1, 1))
        s0 = int(start[0, 0] * H + start[0, 1])
        demo_idx = (demo[0, :, 0] * H + demo[0, :, 1]).numpy()
        demo_idx = np.concatenate([demo_idx, np.full(T + 1 - len(demo_idx), demo_idx[-1])])
        tb = tf = tl = 0.0
        max_dlogz = max_dsvf = 0.0
        vis = state_visitation(res)
        for b in range(n_ref):
            r = R[b].double().numpy().reshape(-1)
            runs = [ref_pass(r, P, mask, s0, demo_idx, T) for _ in range(reps)]
            (b_, f_, l_), lz, svf, _, _ = min(runs, key=lambda x: sum(x[0]))  # fastest run, like ours
            tb, tf, tl = tb + b_, tf + f_, tl + l_
            max_dlogz = max(max_dlogz, abs(lz - float(res.log_z[b])))
            max_dsvf = max(max_dsvf, float(np.abs(svf - vis.svf[b].double().numpy().reshape(-1)).max()))
        scale = B / n_ref
        tb, tf, tl = tb * scale, tf * scale, tl * scale
        del P
        ref_bf = tb + tf
        ours_bf = t_b + t_f
        rows.append(
            dict(
                grid=f"{H}x{H}",
                ref_scenes_s=B / ref_bf,
                ours_scenes_s=B / ours_bf,
                speedup=ref_bf / ours_bf,
                ref_pass_s=B / (tb + tf + tl),
                ours_loss_s=B / t_l,
                speedup_pass=(tb + tf + tl) / t_l,
                t_b=t_b * 1e3,
                t_f=t_f * 1e3,
                t_l=t_l * 1e3,
                t_s=t_s * 1e3,
                ref_b=tb * 1e3,
                ref_f=tf * 1e3,
                n_ref=n_ref,
                dlogz=max_dlogz,
                dsvf=max_dsvf,
            )
        )
        print(f"  {H}x{H} done", file=sys.stderr)
    lines = [
        "| grid | reference bwd+fwd (scenes/s) | fim_irl bwd+fwd (scenes/s) | speed-up | reference bwd+fwd+loss "
        "(scenes/s) | fim_irl loss pass (scenes/s) | speed-up | fim_irl bwd / fwd / loss / sample L=64 (ms per "
        "batch) | reference bwd / fwd (ms per batch) | max abs diff log Z / SVF |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | --- |",
    ]
    for r in rows:
        note = f" (ref: {r['n_ref']} scenes timed, scaled to {B})"
        lines.append(
            f"| {r['grid']}{note} | {r['ref_scenes_s']:.2f} | {r['ours_scenes_s']:.0f} | {r['speedup']:.0f}x | "
            f"{r['ref_pass_s']:.2f} | {r['ours_loss_s']:.0f} | {r['speedup_pass']:.0f}x | "
            f"{r['t_b']:.1f} / {r['t_f']:.1f} / {r['t_l']:.1f} / {r['t_s']:.1f} | "
            f"{r['ref_b']:.0f} / {r['ref_f']:.0f} | "
            f"{r['dlogz']:.1e} / {r['dsvf']:.1e} |"
        )
    return "\n".join(lines), rows


def head_to_head(H: int, rounds: int) -> str:
    """Reference and fim_irl timed alternately (same load conditions), fastest round of each."""
    R, start, demo = make_mdps(H, H)
    P, allowed = dense_transitions(H, H)
    mask = np.where(allowed, 0.0, -np.inf)
    s0 = int(start[0, 0] * H + start[0, 1])
    demo_idx = (demo[0, :, 0] * H + demo[0, :, 1]).numpy()
    demo_idx = np.concatenate([demo_idx, np.full(T + 1 - len(demo_idx), demo_idx[-1])])
    r = R[0].double().numpy().reshape(-1)

    def ours():
        state_visitation(soft_value_iteration(R, horizon=T, start=start))

    ours()
    best_ref = best_ours = float("inf")
    for _ in range(rounds):
        (tb, tf, _), *_ = ref_pass(r, P, mask, s0, demo_idx, T)
        best_ref = min(best_ref, (tb + tf) * B)  # one scene, scaled to the batch
        best_ours = min(best_ours, median_time(ours, 10))
    return (
        f"| {H}x{H} | {B / best_ref:.2f} | {B / best_ours:.0f} | {best_ref / best_ours:.0f}x | "
        f"{best_ref * 1e3:.0f} | {best_ours * 1e3:.2f} |"
    )


def scaling_table(repeats: int) -> str:
    """Backward + forward time per B*H*W*T cell-step over grid sizes and horizons (flat = linear scaling)."""
    lines = [
        "| grid | T | solver (auto) | bwd+fwd (ms per batch of 32) | ns per cell-step (B*H*W*T) |",
        "| --- | ---: | --- | ---: | ---: |",
    ]
    for H in (16, 32, 64, 128):
        for horizon in (15, 30, 60):
            if H == 128 and horizon == 60:
                continue
            R, start, _ = make_mdps(H, H)

            def run(R=R, start=start, horizon=horizon):
                state_visitation(soft_value_iteration(R, horizon=horizon, start=start))

            run()
            solver = soft_value_iteration(R, horizon=horizon, start=start).solver
            t = median_time(run, max(3, repeats // (1 + H // 32)))
            per = t / (B * H * H * horizon) * 1e9
            lines.append(f"| {H}x{H} | {horizon} | {solver} | {t * 1e3:.1f} | {per:.2f} |")
    return "\n".join(lines)


def conditioning_table(repeats: int) -> str:
    """How the reward scale changes the solver path (fast global-scale path vs exact per-cell fallback)."""
    lines = [
        "| 32x32, reward = scale * N(0, 1) | solver used by auto | bwd (ms) | fwd (ms) | cell-steps re-solved "
        "exactly (log path) | log path forced: bwd / fwd (ms) |",
        "| --- | --- | ---: | ---: | ---: | --- |",
    ]
    for scale in (0.1, 1.0, 3.0, 10.0):
        R, start, _ = make_mdps(32, 32, scale=scale)
        res = soft_value_iteration(R, horizon=T, start=start)
        t_b = median_time(lambda R=R, start=start: soft_value_iteration(R, horizon=T, start=start), repeats)
        t_f = median_time(lambda res=res: state_visitation(res), repeats)
        rlog = soft_value_iteration(R, horizon=T, start=start, solver="log")
        n_exact = 0
        for f in rlog._lean.flagged:
            if f is not None:
                n_exact += B * 32 * 32 if len(f) == 3 else len(f[0])
        tl_b = median_time(
            lambda R=R, start=start: soft_value_iteration(R, horizon=T, start=start, solver="log"), repeats
        )
        tl_f = median_time(lambda rlog=rlog: state_visitation(rlog), repeats)
        frac = n_exact / (B * 32 * 32 * T)
        lines.append(
            f"| scale {scale:g} | {res.solver} | {t_b * 1e3:.1f} | {t_f * 1e3:.1f} | {100 * frac:.1f}% | "
            f"{tl_b * 1e3:.1f} / {tl_f * 1e3:.1f} |"
        )
    return "\n".join(lines)


MEMORY_CHILD = r"""
import resource, torch
from fim_irl import soft_value_iteration, state_visitation, maxent_irl_loss, sample_rollouts
def hwm():  # peak RSS in kB: VmHWM (reset by exec, unlike ru_maxrss, which a child inherits)
    try:
        return float(next(l.split()[1] for l in open("/proc/self/status") if l.startswith("VmHWM")))
    except (OSError, StopIteration):
        return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
base = hwm()
B, H, T = 32, 128, 30
R = torch.randn(B, H, H)
start = torch.tensor([[H // 4, H // 2]] * B)
res = soft_value_iteration(R, horizon=T, start=start)
vis = state_visitation(res)
ro = sample_rollouts(res, num_samples=64, generator=torch.Generator().manual_seed(0))
Rg = R.clone().requires_grad_(True)
demo = start[:, None, :]
maxent_irl_loss(Rg, demo_path=demo, start=start, horizon=T).backward()
peak = hwm()
print(base / 1024, peak / 1024, res.solver)
"""


def memory_128() -> tuple[float, float, str]:
    out = subprocess.run(  # in the repository root: `python -c` imports this checkout's fim_irl from there
        [sys.executable, "-c", MEMORY_CHILD],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return float(out[0]), float(out[1]), out[2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="append the tables to benchmarks/RESULTS.md")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--h2h", action="store_true", help="only the interleaved head-to-head at 16x16 and 32x32")
    ap.add_argument(
        "--threads", type=int, default=None, help="threads for both torch and numpy's BLAS (default: library defaults)"
    )
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    header = (
        f"{utc_stamp()}, {machine_line()} at start (other jobs shared the cores), numpy {np.__version__} (BLAS "
        f"threads: {os.environ.get('OPENBLAS_NUM_THREADS', 'default')}); batch {B}, horizon {T}, {A} actions, "
        "float32 (fim_irl) vs float64 (reference); fastest of repeated runs (shared machine)."
    )
    print(header, file=sys.stderr)
    h2h = "\n".join(
        [
            "| grid | reference bwd+fwd (scenes/s) | fim_irl bwd+fwd (scenes/s) | speed-up | reference (ms per 32) | "
            "fim_irl (ms per 32) |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        + [head_to_head(H, 6) for H in (16, 32)]
    )
    if args.h2h:
        print(header + "\n\nInterleaved head-to-head:\n\n" + h2h)
        return
    base_mb, peak_mb, mem_solver = memory_128()  # first: a fresh child before this process grows
    speed, rows = speed_table((16, 32, 64), args.repeats)
    scaling = scaling_table(args.repeats)
    cond = conditioning_table(args.repeats)
    text = "\n".join(
        [
            "## fim_irl speed (benchmarks/irl_speed.py)",
            "",
            header,
            "",
            "Rewards N(0, 1) per cell, no blocked cells, start at (H/4, W/2), a straight demo. bwd = soft value "
            "iteration, fwd = state visitation, loss = `maxent_irl_loss` forward + backward (analytic gradient), "
            "sample = 64 rollouts per scene. The reference is dense numpy (P[S, A, S] float64, one mat-vec per step "
            "each way; building P not timed).",
            "",
            speed,
            "",
            "Interleaved head-to-head (reference on one scene, scaled to 32, and fim_irl timed alternately so both "
            "see the same load; fastest of 6 rounds):",
            "",
            h2h,
            "",
            "Scaling (fim_irl backward + forward):",
            "",
            scaling,
            "",
            "Reward conditioning (the fast path keeps one scale per scene and step; cells that would underflow "
            "relative to it are re-solved exactly, per cell or, when many, with a per-cell maximum over the whole "
            "step):",
            "",
            cond,
            "",
            f"128x128, batch 32, T = 30 (soft VI + visitation + loss + 64 rollouts; {mem_solver} path) in a fresh "
            f"subprocess: peak RSS {peak_mb:.0f} MB (after imports: {base_mb:.0f} MB). The explicit policy tensor "
            "is never built (it alone would be 566 MB).",
            "",
        ]
    )
    print(text)
    if args.write:
        print(f"appended to {append_results(text)}", file=sys.stderr)


if __name__ == "__main__":
    main()
