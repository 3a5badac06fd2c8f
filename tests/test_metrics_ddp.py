"""DDP reduction of the metric accumulators: 2 CPU processes, gloo, file:// rendezvous."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from fim_predictor.metrics import (
    ArgoverseAccumulator,
    CalibrationAccumulator,
    NuScenesAccumulator,
    OffroadAccumulator,
)

WORLD = 2
SQUARE = np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])


def _data(B: int = 30) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(7)
    target = torch.cumsum(torch.randn(B, 12, 2, generator=g), dim=1)
    pred = target[:, None] + torch.randn(B, 6, 12, 2, generator=g) * 1.5
    prob = torch.rand(B, 6, generator=g)
    mask = torch.rand(B, 12, generator=g) > 0.2
    mask[0] = False
    return pred, prob, target, mask


def _accs() -> list:
    return [
        ArgoverseAccumulator(k=6),
        NuScenesAccumulator(ks=(1, 5)),
        CalibrationAccumulator(k=6),
        OffroadAccumulator(),
    ]


def _update(accs: list, s: slice) -> None:
    pred, prob, target, mask = _data()
    drivable = [[SQUARE] if i % 3 else None for i in range(pred.shape[0])][s]
    for a in accs[:3]:
        a.update(pred[s], prob[s], target[s], mask[s])
    accs[3].update(pred[s], prob[s], drivable)


def _worker(rank: int, init_file: str, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        accs = _accs()
        _update(accs, slice(0, 11) if rank == 0 else slice(11, 30))  # uneven shards
        for a in accs:
            a.all_reduce()
        with open(Path(out_dir) / f"rank{rank}.pkl", "wb") as f:
            pickle.dump([a.state for a in accs], f)
    finally:
        dist.destroy_process_group()


def test_all_reduce_two_gloo_ranks(tmp_path: Path) -> None:
    mp.spawn(_worker, args=(str(tmp_path / "rendezvous"), str(tmp_path)), nprocs=WORLD, join=True)
    full = _accs()
    _update(full, slice(0, 30))
    for rank in range(WORLD):
        with open(tmp_path / f"rank{rank}.pkl", "rb") as f:
            states = pickle.load(f)
        for st, a in zip(states, full, strict=True):
            torch.testing.assert_close(st, a.state, rtol=1e-12, atol=1e-12)
    r = full[0].compute()
    assert r.count == 29 and r.excluded == 1
