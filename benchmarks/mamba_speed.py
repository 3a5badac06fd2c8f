"""Speed of fim_predictor's Mamba (chunked selective scan) against mambapy, forward + backward, on CPU.

The configuration of FiM's decoder at training size: a 4-layer stack, d_model 128, d_state 16, expand 2, batch
64 scenes x 6 modes = 384 sequences of 62 tokens (60 future steps + 2 CLS), float32. One "step" = forward, a
mean-square loss and backward through every parameter. mambapy (alxndrTL/mamba.py) runs with pscan=True (its
default, a Blelloch parallel scan) and pscan=False (its sequential loop); ours has the same weights, copied with
``load_mambapy_state_dict``, and the outputs and gradients are checked to agree before anything is timed.

The implementations run interleaved, round by round, in one process (the order rotates each round), so that
load from other processes hits all of them alike; the table gives the median, and the ratio of medians.
A second table times the selective scan alone (one layer's shapes) per method and chunk size.

Usage::

    .venv/bin/python benchmarks/mamba_speed.py                  # print the tables
    .venv/bin/python benchmarks/mamba_speed.py --threads 1      # pin torch's intra-op threads
    .venv/bin/python benchmarks/mamba_speed.py --write          # also append them to benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
import torch.nn.functional as F
from mambapy.mamba import Mamba as PyMamba
from mambapy.mamba import MambaConfig as PyMambaConfig
from mambapy.pscan import pscan

from benchmarks._common import append_results, machine_line, utc_stamp
from fim_predictor.model import Mamba, MambaConfig, load_mambapy_state_dict, selective_scan

D_MODEL, N_LAYERS, D_STATE, EXPAND = 128, 4, 16, 2
BATCH, SEQ = 64 * 6, 62


def build_models(seed: int = 0):
    torch.manual_seed(seed)
    py_pscan = PyMamba(PyMambaConfig(d_model=D_MODEL, n_layers=N_LAYERS, d_state=D_STATE, expand_factor=EXPAND))
    py_seq = copy.deepcopy(py_pscan)
    py_seq.layers[0].mixer.config.pscan = False  # the config object is shared by all layers of the copy
    assert all(not layer.mixer.config.pscan for layer in py_seq.layers)
    ours = Mamba(MambaConfig(d_model=D_MODEL, n_layers=N_LAYERS, d_state=D_STATE, expand_factor=EXPAND))
    load_mambapy_state_dict(ours, py_pscan)
    return py_pscan, py_seq, ours


def step(model, x, post=None):
    """One forward + backward; returns (forward s, backward s, output, input gradient)."""
    model.zero_grad(set_to_none=True)
    x = x.detach().requires_grad_()
    t0 = time.perf_counter()
    y = model(x)  # y: (B, L, D)
    if post is not None:
        y = post(y)
    loss = y.square().mean()
    t1 = time.perf_counter()
    loss.backward()
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, y.detach(), x.grad


def check_equal(py_pscan, py_seq, ours, x) -> str:
    """Outputs and input gradients of all three agree (float32, batch 384)."""
    _, _, y_ours, g_ours = step(ours, x)
    lines = []
    for name, model in (("mambapy pscan", py_pscan), ("mambapy sequential", py_seq)):
        # mambapy's Mamba has no final norm: apply ours (unit gain) to its output
        _, _, y, g = step(model, x, post=ours.norm_f)
        dy, dg = (y - y_ours).abs().max().item(), (g - g_ours).abs().max().item()
        torch.testing.assert_close(y_ours, y, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(g_ours, g, rtol=1e-3, atol=1e-9)
        lines.append(f"{name}: max |dy| {dy:.1e}, max |dx.grad| {dg:.1e}")
    return "; ".join(lines)


def model_table(rounds: int) -> tuple[str, dict]:
    py_pscan, py_seq, ours = build_models()
    x = torch.randn(BATCH, SEQ, D_MODEL, generator=torch.Generator().manual_seed(1))
    equal = check_equal(py_pscan, py_seq, ours, x)
    impls = {
        "mambapy, pscan=True (default)": (py_pscan, ours.norm_f),
        "mambapy, pscan=False": (py_seq, ours.norm_f),
        "fim_predictor Mamba, scan='chunked'": (ours, None),
    }
    names = list(impls)
    times = {n: [] for n in names}
    fwd = {n: [] for n in names}
    for r in range(rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        for n in order:
            model, post = impls[n]
            tf, tb, _, _ = step(model, x, post)
            times[n].append(tf + tb)
            fwd[n].append(tf)
            print(f"  round {r + 1}: {n}: {tf + tb:.2f} s (forward {tf:.2f})", flush=True)
    ours_name = names[-1]
    med = {n: statistics.median(v) for n, v in times.items()}
    rows = [
        "| implementation | s / step (median) | min | forward (median) | speed-up of ours |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for n in names:
        ratio = med[n] / med[ours_name]
        rows.append(f"| {n} | {med[n]:.2f} | {min(times[n]):.2f} | {statistics.median(fwd[n]):.2f} | {ratio:.1f}x |")
    per_round = [p / o for p, o in zip(times[names[0]], times[ours_name], strict=True)]
    text = "\n".join(rows) + (
        f"\n\nPer-round ratio mambapy-pscan / ours: {', '.join(f'{v:.1f}' for v in per_round)}. "
        f"Equality check before timing: {equal}."
    )
    return text, med


def scan_inputs(Bn: int, seed: int = 2):
    g = torch.Generator().manual_seed(seed)
    ED = EXPAND * D_MODEL
    x = torch.randn(Bn, SEQ, ED, generator=g)
    delta = F.softplus(torch.randn(Bn, SEQ, ED, generator=g) - 4.0)
    A = -torch.arange(1.0, D_STATE + 1).repeat(ED, 1)
    B = torch.randn(Bn, SEQ, D_STATE, generator=g)
    C = torch.randn(Bn, SEQ, D_STATE, generator=g)
    D = torch.ones(ED)
    return [t.requires_grad_() for t in (x, delta, A, B, C, D)]


def mambapy_scan(x, delta, A, B, C, D):
    """mambapy's MambaBlock.selective_scan (pscan=True path), as a free function."""
    deltaA = torch.exp(delta.unsqueeze(-1) * A)  # (B, L, ED, N)
    BX = (delta.unsqueeze(-1) * B.unsqueeze(2)) * x.unsqueeze(-1)  # (B, L, ED, N)
    hs = pscan(deltaA, BX)  # (B, L, ED, N)
    return (hs @ C.unsqueeze(-1)).squeeze(3) + D * x  # (B, L, ED)


def scan_table(rounds: int) -> str:
    """One layer's selective scan alone (x, delta (384, 62, 256), N 16), forward + backward."""
    ins = scan_inputs(BATCH)
    small = scan_inputs(BATCH // 8)
    gy = torch.randn(BATCH, SEQ, EXPAND * D_MODEL, generator=torch.Generator().manual_seed(3))
    variants = {"mambapy pscan (its selective_scan)": (lambda a: mambapy_scan(*a), ins, 1)}
    for c in (1, 2, 4, 8, 16, 48):
        variants[f"chunked, {c} sequences per chunk" + (" (default)" if c == 8 else "")] = (
            lambda a, c=c: selective_scan(*a, chunk_size=c),
            ins,
            1,
        )
    variants["sequential reference (autograd loop), 48 sequences x 8"] = (
        lambda a: selective_scan(*a, method="sequential"),
        small,
        8,
    )
    times = {n: [] for n in variants}
    for _ in range(rounds):
        for n, (fn, args, scale) in variants.items():
            t0 = time.perf_counter()
            y = fn(args)
            torch.autograd.grad(y, args, gy[: y.shape[0]])
            times[n].append((time.perf_counter() - t0) * scale)
    base = statistics.median(times["chunked, 8 sequences per chunk (default)"])
    rows = ["| scan (one layer, fwd + bwd) | s (median) | relative to default |", "| --- | ---: | ---: |"]
    for n, v in times.items():
        m = statistics.median(v)
        rows.append(f"| {n} | {m:.3f} | {m / base:.1f}x |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the model table")
    ap.add_argument("--scan-rounds", type=int, default=3, help="rounds of the scan-only table (0: skip)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--write", action="store_true", help="append the tables to benchmarks/RESULTS.md")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    head = (
        f"{utc_stamp()}, {machine_line()} at start (other processes were running: "
        f"ratios from interleaved runs are the figures to read). 4-layer stack, d_model {D_MODEL}, d_state "
        f"{D_STATE}, expand {EXPAND}, batch {BATCH} (64 scenes x 6 modes), sequence {SEQ}, float32; one step = "
        f"forward + mean-square loss + backward."
    )
    print(head, flush=True)
    table, _ = model_table(args.rounds)
    print(table, flush=True)
    parts = [head, "", table]
    if args.scan_rounds > 0:
        st = scan_table(args.scan_rounds)
        print(st, flush=True)
        parts += ["", st]
    if args.write:
        text = f"### {threads} thread(s)\n\n" + "\n".join(parts)
        append_results(text, title="## Mamba selective scan (benchmarks/mamba_speed.py)")


if __name__ == "__main__":
    main()
