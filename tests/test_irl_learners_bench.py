"""benchmarks/irl_learners.py: disjoint splits, the NLL of a uniform reward, reproducible seeds, the --quick run."""

import argparse
import json
import math

import numpy as np
import pytest
import torch

from benchmarks import irl_learners as bench
from benchmarks._common import shared_data_root
from fim_irl import MOVES_8

H, W = bench.GRID_KW["height"], bench.GRID_KW["width"]
T = bench.HORIZON
START = bench.GRID_KW["agent_cell"]


def synthetic_set(num: int, seed: int) -> bench.DemoSet:
    """A DemoSet of ``num`` straight-ahead-and-drift demos over random features (no env, no scene)."""
    g = torch.Generator().manual_seed(seed)
    features = torch.rand((num, 5, H, W), generator=g)
    demos, futures = [], []
    for _ in range(num):
        drift = int(torch.randint(-1, 2, (1,), generator=g))
        cells = [(START[0] + t, START[1] + (drift * t) // 4) for t in range(T + 1)]
        cells = [(min(i, H - 1), j) for i, j in cells]
        demos.append(cells)
        futures.append(np.asarray([[4.0 * t, 1.0 * drift * t] for t in range(1, 31)], float))
    units = [bench.Unit(None, 0, "synthetic", (n, n + 1)) for n in range(num)]
    return bench.DemoSet(
        features=features,
        demo=torch.as_tensor(demos, dtype=torch.long),
        length=torch.full((num,), T + 1, dtype=torch.long),
        start=torch.tensor([START]).expand(num, 2).clone(),
        future=futures,
        units=units,
    )


def path_count(start: tuple[int, int], moves: int) -> float:
    """Paths of ``moves`` 8-connected moves (stay included) from ``start`` on the H x W grid, by dynamic programming."""
    count = np.ones((H, W))
    for _ in range(moves):
        nxt = np.zeros((H, W))
        for di, dj in MOVES_8:
            shifted = np.zeros((H, W))
            src = count[max(di, 0) : H + min(di, 0), max(dj, 0) : W + min(dj, 0)]
            shifted[max(-di, 0) : H + min(-di, 0), max(-dj, 0) : W + min(-dj, 0)] = src
            nxt += shifted
        count = nxt
    return float(count[start])


def test_nll_of_a_uniform_reward_is_log_of_the_path_count():
    data = synthetic_set(3, seed=0)
    nll = bench.score_nll(torch.zeros(3, H, W), data)
    assert nll == pytest.approx(math.log(path_count(START, T)), rel=1e-5)


def test_check_disjoint():
    a = [bench.Unit(None, 0, "rec", (0, 40)), bench.Unit(None, 0, "other", (0, 40))]
    bench.check_disjoint(a, [bench.Unit(None, 0, "rec", (40, 80))])  # by time: touching spans are disjoint
    with pytest.raises(ValueError, match=r"held-out rec\[30,70\) overlaps training rec\[0,40\)"):
        bench.check_disjoint(a, [bench.Unit(None, 0, "rec", (30, 70))])
    with pytest.raises(ValueError, match="overlaps"):
        bench.check_disjoint([bench.Unit(None, 0, "highway seed 1")], [bench.Unit(None, 0, "highway seed 1")])
    assert len(set(bench.HIGHWAY_SEEDS.values())) == 2


@pytest.mark.parametrize("name", ["ngsim", "interaction"])
def test_real_splits_are_disjoint(name):
    root = shared_data_root()
    if not root.is_dir():
        pytest.skip(f"no shared data at {root}")
    train, held, how = bench.real_units(name, root)
    assert train and held and how
    bench.check_disjoint(train, held)
    if name == "ngsim":  # by scene: no recording on both sides
        assert not {u.recording for u in train} & {u.recording for u in held}


def test_seeds_reproduce_and_differ():
    args = bench.parse_args(["--quick"])
    train, held = synthetic_set(12, seed=1), synthetic_set(4, seed=2)
    for learner in ("deep MaxEnt", "BC"):
        a = bench.fit_learner(learner, train, held, 0, args, qirl=None)
        b = bench.fit_learner(learner, train, held, 0, args, qirl=None)
        c = bench.fit_learner(learner, train, held, 1, args, qirl=None)
        if learner == "BC":
            lp = [x.bc.log_policy(held.features, start=held.start) for x in (a, b, c)]
        else:
            lp = [x.reward for x in (a, b, c)]
        assert torch.equal(lp[0], lp[1]) and not torch.equal(lp[0], lp[2])
    args.ppo_scenes = 0
    fitted = bench.fit_learner("linear MaxEnt", train, held, 0, args, qirl=None)
    s0, s0b = (bench.score("linear MaxEnt", fitted, held, 0, args) for _ in range(2))
    assert {k: v for k, v in s0.items() if k != "ppo_s"} == pytest.approx(
        {k: v for k, v in s0b.items() if k != "ppo_s"}, nan_ok=True
    )


def test_rollout_errors_best_is_at_most_mean():
    data = synthetic_set(2, seed=3)
    cells = data.demo[:, None].expand(2, 6, T + 1, 2).clone()
    cells[:, 1:, :, 1] += 1  # five paths one cell to the side of the demo
    errs = bench.rollout_errors(cells, data)
    assert errs["fde_best"] <= errs["fde_mean"] and errs["ade_best"] <= errs["ade_mean"]


def test_verdicts_say_where_deep_or_qirl_do_not_beat():
    runs = lambda v: [{"nll": v + s, "ade_best": v, "ppo_ade": float("nan")} for s in (0.0, 0.1)]  # noqa: E731
    results = {
        "datasets": {
            "d": {
                "learners": {
                    "linear MaxEnt": runs(10.0),
                    "deep MaxEnt": runs(12.0),
                    "QIRL (FiM)": runs(5.0),
                    "BC": runs(11.0),
                }
            }
        }
    }
    lines = bench.verdicts(results)
    assert any("d: deep MaxEnt does not beat linear MaxEnt on NLL" in line for line in lines)
    assert any("d: deep MaxEnt does not beat BC on best-of-6 ADE" in line for line in lines)
    assert not any("QIRL" in line for line in lines)


@pytest.mark.slow
def test_quick_run(tmp_path):
    results = bench.main(["--quick", "--out", str(tmp_path), "--seeds", "0", "1"])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["datasets"]) == {"highway", "waymo"}
    for block in saved["datasets"].values():
        assert set(block["learners"]) == set(bench.LEARNERS)
        for runs in block["learners"].values():
            assert [r["seed"] for r in runs] == [0, 1]
            assert all(np.isfinite(r["nll"]) and r["ade_best"] <= r["ade_mean"] + 50 for r in runs)
    text = (tmp_path / "results.md").read_text()
    assert "| highway | deep MaxEnt |" in text and "Verdicts" in text
    assert results["verdicts"] == saved["verdicts"]
    assert isinstance(argparse.Namespace, type)
