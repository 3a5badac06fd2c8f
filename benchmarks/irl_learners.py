"""Reward learners on FiM's grid MDP, scored on held-out scenes (issue 32, part 2).

Learners, each fitted on the training scenes' demonstrations (the target's 3 s future rasterised to a cell path,
``FiM-Grid-v0``'s ``demo_cells``) over the map features of :data:`fim_env.rewards.FEATURE_NAMES`:

- ``linear MaxEnt``: :func:`fim_irl.fit_linear_maxent` (full batch, Adam; convex and deterministic, so its seeds
  differ only in the sampled rollouts and the PPO runs);
- ``deep MaxEnt``: :func:`fim_irl.fit_deep_maxent`, the default :class:`fim_irl.RewardCNN` (linear skip + a 3x3 conv
  stack), initialised and shuffled from the seed;
- ``QIRL (FiM)``: the reward map of a trained FiM checkpoint's QIRL head (``model.reward_map(scene, target)``, what
  ``FiM-Grid-v0`` reads when given the model), not fitted here: ``highway`` on highway-env (trained on generator
  seeds 21000+, disjoint from the seeds here), ``real`` on the real datasets (fine-tuned on the training windows of
  ``benchmarks/real_pooled.py``, whose held-out windows are the ones scored here);
- ``BC``: behaviour cloning of the demos' moves (:func:`fim_irl.fit_behaviour_cloning`, a policy network over the
  same features and the agent's cell), the non-IRL reference.

Every learner works on the checkpoints' grid (32 x 20 cells of 4 m, the agent in row 4, 8 moves, horizon 28 moves),
so all four score the same MDPs. Scores on the held-out scenes, per seed (0, 1, 2), then mean +- std over seeds:

- ``NLL``: the mean negative log-likelihood of the held-out demo paths (nats per demo, 28 moves), under each reward's
  MaxEnt policy (:func:`fim_irl.maxent_irl_loss`), for BC under its own policy (``-sum_t log pi(a_t | s_t)``);
- rollouts: 6 paths sampled per held-out demo from the MaxEnt policy of the reward (BC: its policy); ADE / FDE in
  metres against the ground-truth future (``fim_env.wrappers.path_errors``: cell centres, arc-length resampled);
  ``best-of-6`` = the sample of lowest FDE (its ADE and FDE), ``mean`` = the average over the 6;
- ``PPO``: stable-baselines3 PPO (``benchmarks/sb3_learned_reward.py``'s settings) trained on each learned reward
  map in ``FiM-Grid-v0`` of each of the first ``--ppo-scenes`` held-out demos alone, for ``--ppo-steps`` steps;
  ADE / FDE of its deterministic (greedy) path. BC has no reward to train on (``-``).

Scene sets: highway-env ``highway-v0`` scenes generated with seed 31000 (training) and 33000 (held out): split by
seed; the real datasets as ``benchmarks/real_pooled.py`` splits them (Waymo and NGSIM by scene, INTERACTION and AV2
by time), training windows for fitting and its evaluation windows held out.

    .venv/bin/python benchmarks/irl_learners.py                  # the default run (17 min on one core, 2026-12)
    .venv/bin/python benchmarks/irl_learners.py --quick          # a smoke run (under a minute)

It writes ``<out>/results.json`` and ``results.md`` (default ``runs/irl_learners``).
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks._common import ROOT, command_line, describe_machine, load_average, machine_info, write_report

__all__ = [
    "LEARNERS",
    "DemoSet",
    "Unit",
    "build_demo_set",
    "check_disjoint",
    "highway_units",
    "main",
    "real_units",
    "rollout_errors",
    "score_nll",
    "verdicts",
]

GRID_KW = {"height": 32, "width": 20, "resolution": 4.0, "agent_cell": (4, 10)}
"""The shipped checkpoints' grid (``preset: highway``)."""
HORIZON = 28
"""Moves per path (the checkpoints' ``plan_horizon``)."""
DEMO_STEPS = 30
"""Future steps (3 s at 10 Hz) a demonstration is rasterised from."""
ROLLOUTS = 6
HIGHWAY_SEEDS = {"train": 31000, "held_out": 33000}
REAL_DATASETS = ("waymo", "interaction", "ngsim")
LEARNERS = ("linear MaxEnt", "deep MaxEnt", "QIRL (FiM)", "BC")
REWARD_LEARNERS = LEARNERS[:3]


@dataclass(frozen=True)
class Unit:
    """One demonstration: a target of a scene (window), and where the scene came from (what a split keeps apart).

    Attributes:
        scene: The scene (its current step is the last history step).
        target: Agent index of the target.
        recording: The recording (real data) or ``"highway seed <s>"`` (generated).
        span: ``(start, stop)`` steps of the window in its recording (generated scenes: ``(0, 0)``).
    """

    scene: Any
    target: int
    recording: str
    span: tuple[int, int] = (0, 0)

    @property
    def group(self) -> str:
        """``"<recording>[start,stop)"``."""
        return f"{self.recording}[{self.span[0]},{self.span[1]})"


@dataclass
class DemoSet:
    """Demonstrations on the grid, stacked (``N`` rows, one per usable unit).

    Attributes:
        features: ``[N, F, H, W]`` float32 map features.
        demo: ``[N, T + 1, 2]`` long demo cells (stay padded).
        length: ``[N]`` long real moves + 1 of each demo (the cells before the padding).
        start: ``[N, 2]`` long start cells.
        future: ``N`` ground-truth futures ``[Tf, 2]`` in grid metres.
        units: The ``N`` units.
        skipped: Units left out, by reason.
    """

    features: torch.Tensor
    demo: torch.Tensor
    length: torch.Tensor
    start: torch.Tensor
    future: list[np.ndarray]
    units: list[Unit]
    skipped: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.units)


def grid_spec():
    """The benchmark's :class:`fim_env.grid.GridSpec`."""
    from fim_env.grid import GridSpec

    return GridSpec(**GRID_KW)


def make_env(unit: Unit, *, reward: Any = None, observation: str = "cell"):
    """``FiM-Grid-v0`` of one unit on the benchmark's grid and horizon."""
    from fim_env.envs.grid_env import FiMGridEnv

    return FiMGridEnv(
        unit.scene,
        target=int(unit.target),
        grid=grid_spec(),
        horizon=HORIZON,
        reward=reward,
        observation=observation,
        window_size=7,
        demo_future_steps=DEMO_STEPS,
    )


def build_demo_set(units: Iterable[Unit], *, limit: int | None = None) -> DemoSet:
    """Stack the demonstrations of ``units`` (at most ``limit``, evenly along them); unusable targets are counted.

    A unit is left out when its env cannot be built (e.g. a scene without lanes) or its target has no future move
    on the grid (a standing target's demo is all stay).
    """
    feats, demos, lengths, starts, futures, kept = [], [], [], [], [], []
    skipped: dict[str, int] = {}
    for unit in units:
        try:
            env = make_env(unit)
        except Exception as error:  # noqa: BLE001 - a benchmark counts what it cannot use
            key = f"env: {type(error).__name__}"
            skipped[key] = skipped.get(key, 0) + 1
            continue
        if env.demo_cells is None or env.demo_length < 1:
            skipped["no move on the grid"] = skipped.get("no move on the grid", 0) + 1
            continue
        feats.append(env.features)
        demos.append(env.demo_cells)
        lengths.append(env.demo_length + 1)
        starts.append(env.start_cell)
        futures.append(env.future)
        kept.append(unit)
    if not kept:
        raise ValueError(f"no usable demonstration among the units (skipped: {skipped})")
    rows = np.arange(len(kept))
    if limit is not None and len(kept) > limit:
        rows = np.linspace(0, len(kept) - 1, limit).round().astype(int)  # evenly along the units, in order
        skipped[f"over the limit of {limit}"] = len(kept) - limit
    feats, demos, lengths, starts = (np.stack([x[r] for r in rows]) for x in (feats, demos, lengths, starts))
    futures, kept = [futures[r] for r in rows], [kept[r] for r in rows]
    return DemoSet(
        features=torch.as_tensor(feats, dtype=torch.float32),
        demo=torch.as_tensor(demos, dtype=torch.long),
        length=torch.as_tensor(np.asarray(lengths), dtype=torch.long),
        start=torch.as_tensor(starts, dtype=torch.long),
        future=futures,
        units=kept,
        skipped=skipped,
    )


# ------------------------------------------------------------------------------------------------ scene sets
def highway_units(seed: int, episodes: int, *, per_scene: int, episode_seconds: float) -> list[Unit]:
    """Targets of ``highway-v0`` scenes from generator seed ``seed`` (the focal first, up to ``per_scene``)."""
    from fim_env.scenes import HighwayConfig, generate_scenes

    cfg = HighwayConfig(env_id="highway-v0", episode_seconds=episode_seconds, window_stride_seconds=2.0)
    out = []
    for scene in generate_scenes(cfg, seed=seed, num_episodes=episodes):
        targets = [int(scene.focal_index)] + [int(t) for t in scene.target_indices if int(t) != scene.focal_index]
        out += [Unit(scene, t, f"highway seed {seed}") for t in targets[:per_scene]]
    return out


def real_units(name: str, root: Path) -> tuple[list[Unit], list[Unit], str]:
    """``(training units, held-out units, how it was split)`` of a real dataset, every target of every window.

    ``real_pooled``'s split: its training and validation windows train here (no learner selects on them), its
    evaluation windows are held out.
    """
    from benchmarks import real_pooled

    split = real_pooled.PLANS[name](root)

    def units(windows) -> list[Unit]:
        return [
            Unit(w.scene, int(t), str(w.recording), (int(w.start), int(w.stop))) for w in windows for t in w.targets
        ]

    return units(split.train + split.val), units(split.eval), f"{split.description} (validation windows train here)"


def check_disjoint(train: Sequence[Unit], held: Sequence[Unit]) -> None:
    """Raise unless no held-out unit shares a recording's steps with a training unit (whole generated scenes).

    Raises:
        ValueError: Naming the first held-out unit that overlaps a training one.
    """
    spans: dict[str, list[tuple[int, int]]] = {}
    for u in train:
        spans.setdefault(u.recording, []).append(u.span)
    for u in held:
        for start, stop in spans.get(u.recording, []):
            whole = (start, stop) == (0, 0) or u.span == (0, 0)
            if whole or (u.span[0] < stop and start < u.span[1]):
                raise ValueError(f"held-out {u.group} overlaps training {u.recording}[{start},{stop})")


def spread(units: Sequence[Unit], count: int) -> list[Unit]:
    """``count`` units taken evenly along ``units`` (all of them when there are fewer)."""
    if len(units) <= count:
        return list(units)
    return [units[int(k)] for k in np.linspace(0, len(units) - 1, count).round().astype(int)]


# --------------------------------------------------------------------------------------------------- scoring
def score_nll(reward: torch.Tensor, data: DemoSet) -> float:
    """Mean MaxEnt NLL (nats per demo) of the demos of ``data`` under ``reward [N, H, W]``."""
    from fim_irl import maxent_irl_loss

    return float(
        maxent_irl_loss(
            reward.detach().float(),
            demo_path=data.demo,
            start=data.start,
            horizon=HORIZON,
            demo_length=data.length,
            reduction="none",
        ).mean()
    )


def rollout_errors(cells: torch.Tensor, data: DemoSet) -> dict[str, float]:
    """Best-of-L (lowest FDE) and mean ADE / FDE [m] of sampled paths ``cells [N, L, T + 1, 2]``."""
    from fim_env.wrappers import path_errors

    grid = grid_spec()
    errs = np.asarray(
        [[path_errors(c, data.future[n], grid) for c in cells[n].numpy()] for n in range(len(data))]
    )  # [N, L, 2]
    best = errs[np.arange(len(data)), errs[:, :, 1].argmin(axis=1)]  # [N, 2]
    return {
        "ade_best": float(best[:, 0].mean()),
        "fde_best": float(best[:, 1].mean()),
        "ade_mean": float(errs[:, :, 0].mean()),
        "fde_mean": float(errs[:, :, 1].mean()),
    }


def maxent_rollouts(reward: torch.Tensor, data: DemoSet, seed: int) -> torch.Tensor:
    """``[N, L, T + 1, 2]`` paths sampled from the MaxEnt policy of ``reward``."""
    from fim_irl import sample_rollouts, soft_value_iteration

    res = soft_value_iteration(reward.detach().float(), horizon=HORIZON, start=data.start)
    return sample_rollouts(res, num_samples=ROLLOUTS, generator=torch.Generator().manual_seed(seed)).cells


def ppo_path_errors(reward_map: np.ndarray, unit: Unit, *, steps: int, seed: int) -> tuple[float, float]:
    """PPO trained for ``steps`` on one unit's env with ``reward_map``; ADE / FDE of its greedy path."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from benchmarks.sb3_learned_reward import make_model
    from fim_env.wrappers import path_errors

    reward = np.asarray(reward_map, np.float32)
    venv = DummyVecEnv([lambda: make_env(unit, reward=reward, observation="dict") for _ in range(4)])
    venv.seed(seed)
    model = make_model("ppo", venv, seed, quick=steps < 1024)
    model.learn(total_timesteps=steps)
    venv.close()
    env = make_env(unit, reward=reward, observation="dict")
    obs, _ = env.reset(seed=seed)
    done = False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, term, trunc, _ = env.step(int(action))
        done = term or trunc
    return path_errors(env.path, env.future, env.grid)


# -------------------------------------------------------------------------------------------------- learners
@dataclass
class Fitted:
    """One learner's fit on one dataset at one seed: held-out rewards (or BC's policy) and its wall time."""

    reward: torch.Tensor | None
    bc: Any
    wall: float


def fit_learner(
    learner: str, train: DemoSet, held: DemoSet, seed: int, args: argparse.Namespace, qirl: Callable
) -> Fitted:
    """Fit ``learner`` on ``train`` (QIRL: read the checkpoint) and give its held-out reward maps."""
    from fim_irl import fit_behaviour_cloning, fit_deep_maxent, fit_linear_maxent

    t0 = time.perf_counter()
    epochs = max(1, math.ceil(args.min_steps / math.ceil(len(train) / 32)))  # at least min_steps Adam steps
    common = {"demo_path": train.demo, "start": train.start, "horizon": HORIZON, "demo_length": train.length}
    if learner == "linear MaxEnt":
        fit = fit_linear_maxent(train.features, steps=args.linear_steps, lr=0.1, **common)
        reward = torch.einsum("bfhw,f->bhw", held.features, fit.weights.float())
        return Fitted(reward, None, time.perf_counter() - t0)
    if learner == "deep MaxEnt":
        fit = fit_deep_maxent(
            features=train.features, epochs=max(args.deep_epochs, epochs), batch_size=32, lr=3e-3, seed=seed, **common
        )
        return Fitted(fit.reward(held.features), None, time.perf_counter() - t0)
    if learner == "QIRL (FiM)":
        return Fitted(qirl(held), None, time.perf_counter() - t0)
    if learner == "BC":
        fit = fit_behaviour_cloning(
            features=train.features, epochs=max(args.bc_epochs, epochs), batch_size=32, lr=3e-3, seed=seed, **common
        )
        return Fitted(None, fit, time.perf_counter() - t0)
    raise ValueError(f"unknown learner {learner!r}; expected one of {LEARNERS}")


def score(learner: str, fitted: Fitted, held: DemoSet, seed: int, args: argparse.Namespace) -> dict[str, float]:
    """NLL, rollout ADE / FDE and PPO ADE / FDE of one fitted learner on the held-out demos."""
    out: dict[str, float] = {"fit_s": fitted.wall}
    if fitted.bc is not None:
        bc = fitted.bc
        nll = bc.nll(held.features, demo_path=held.demo, start=held.start, horizon=HORIZON, demo_length=held.length)
        out["nll"] = float(nll.mean())
        gen = torch.Generator().manual_seed(seed)
        cells = bc.sample(held.features, start=held.start, horizon=HORIZON, num_samples=ROLLOUTS, generator=gen)
        out.update(rollout_errors(cells, held))
        out["ppo_ade"] = out["ppo_fde"] = float("nan")
        return out
    assert fitted.reward is not None
    out["nll"] = score_nll(fitted.reward, held)
    out.update(rollout_errors(maxent_rollouts(fitted.reward, held, seed), held))
    t0 = time.perf_counter()
    ppo = [
        ppo_path_errors(fitted.reward[n].numpy(), held.units[n], steps=args.ppo_steps, seed=seed)
        for n in range(min(args.ppo_scenes, len(held)))
    ]
    out["ppo_ade"] = float(np.mean([p[0] for p in ppo])) if ppo else float("nan")
    out["ppo_fde"] = float(np.mean([p[1] for p in ppo])) if ppo else float("nan")
    out["ppo_s"] = time.perf_counter() - t0
    return out


def qirl_source(name: str) -> Callable[[DemoSet], torch.Tensor]:
    """Held-out reward maps ``[N, H, W]`` from the shipped checkpoint ``name`` (read once, cached per set)."""
    from fim_predictor.inference import load_predictor

    model, _ = load_predictor(name)
    cache: dict[int, torch.Tensor] = {}

    def maps(data: DemoSet) -> torch.Tensor:
        if id(data) not in cache:
            cache[id(data)] = torch.as_tensor(
                np.stack([model.reward_map(u.scene, u.target) for u in data.units]), dtype=torch.float32
            )
        return cache[id(data)]

    return maps


# ---------------------------------------------------------------------------------------------------- report
METRICS = (
    ("nll", "NLL"),
    ("ade_best", "ADE6 best"),
    ("fde_best", "FDE6 best"),
    ("ade_mean", "ADE mean"),
    ("fde_mean", "FDE mean"),
    ("ppo_ade", "PPO ADE"),
    ("ppo_fde", "PPO FDE"),
)


def summarise(per_seed: list[dict[str, float]], key: str) -> tuple[float, float]:
    """Mean and (population) std over seeds of one metric (nan when missing)."""
    values = np.asarray([s.get(key, float("nan")) for s in per_seed], float)
    if np.all(np.isnan(values)):
        return float("nan"), float("nan")
    return float(np.nanmean(values)), float(np.nanstd(values))


def cell(mean: float, std: float) -> str:
    return "-" if np.isnan(mean) else f"{mean:.2f} ± {std:.2f}"


def table(results: dict[str, Any]) -> str:
    header = ["dataset", "learner", *(label for _, label in METRICS), "fit s"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for ds, block in results["datasets"].items():
        for learner in LEARNERS:
            runs = block["learners"][learner]
            cells = [cell(*summarise(runs, key)) for key, _ in METRICS]
            lines.append(f"| {ds} | {learner} | " + " | ".join(cells) + f" | {summarise(runs, 'fit_s')[0]:.1f} |")
    return "\n".join(lines)


def verdicts(results: dict[str, Any]) -> list[str]:
    """Where deep MaxEnt or QIRL do not beat linear MaxEnt or BC (lower is better; a tie does not beat)."""
    lines = []
    checks = (("nll", "NLL"), ("ade_best", "best-of-6 ADE"), ("ppo_ade", "PPO ADE"))
    for ds, block in results["datasets"].items():
        runs = block["learners"]
        for learner in ("deep MaxEnt", "QIRL (FiM)"):
            for other in ("linear MaxEnt", "BC"):
                for key, label in checks:
                    m, s = summarise(runs[learner], key)
                    mo, so = summarise(runs[other], key)
                    if np.isnan(m) or np.isnan(mo):
                        continue
                    close = abs(m - mo) <= max(s, so)
                    if m >= mo:
                        lines.append(
                            f"- {ds}: {learner} does not beat {other} on {label} ({m:.2f} vs {mo:.2f}"
                            f"{', within the seed spread' if close else ''})."
                        )
                    elif close:
                        lines.append(
                            f"- {ds}: {learner} is lower than {other} on {label} ({m:.2f} vs {mo:.2f}) but within "
                            "the seed spread."
                        )
    return lines or ["- deep MaxEnt and QIRL beat linear MaxEnt and BC on every dataset and score."]


# ------------------------------------------------------------------------------------------------------ main
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: few demos, few steps, one real dataset")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "irl_learners")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--datasets", nargs="+", default=None, help=f"highway and any of {REAL_DATASETS} / av2")
    parser.add_argument("--train-demos", type=int, default=None, help="training demos per dataset (at most)")
    parser.add_argument("--held-demos", type=int, default=None, help="held-out demos per dataset (at most)")
    parser.add_argument("--highway-episodes", type=int, default=None, help="highway-v0 episodes per split")
    parser.add_argument("--linear-steps", type=int, default=None)
    parser.add_argument("--deep-epochs", type=int, default=None)
    parser.add_argument("--bc-epochs", type=int, default=None)
    parser.add_argument("--min-steps", type=int, default=None, help="deep MaxEnt / BC: at least this many steps")
    parser.add_argument("--ppo-scenes", type=int, default=None, help="held-out demos PPO trains on, per learner")
    parser.add_argument("--ppo-steps", type=int, default=None, help="PPO timesteps per run")
    args = parser.parse_args(argv)
    q = args.quick
    defaults = {
        "datasets": ["highway", "waymo"] if q else ["highway", *REAL_DATASETS],
        "train_demos": 24 if q else 400,
        "held_demos": 8 if q else 100,
        "highway_episodes": 2 if q else 16,
        "linear_steps": 10 if q else 150,
        "deep_epochs": 2 if q else 30,
        "bc_epochs": 2 if q else 30,
        "min_steps": 0 if q else 300,
        "ppo_scenes": 1 if q else 3,
        "ppo_steps": 256 if q else 8192,
    }
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    return args


def load_dataset(name: str, args: argparse.Namespace) -> tuple[DemoSet, DemoSet, str]:
    """Training and held-out demos of one dataset, and how it was split."""
    from benchmarks._common import shared_data_root

    if name == "highway":
        seconds = 10.0 if args.quick else 20.0
        train = highway_units(HIGHWAY_SEEDS["train"], args.highway_episodes, per_scene=4, episode_seconds=seconds)
        held = highway_units(HIGHWAY_SEEDS["held_out"], args.highway_episodes, per_scene=1, episode_seconds=seconds)
        how = (
            f"by seed: highway-v0, {args.highway_episodes} episodes of {seconds:g} s from generator seed "
            f"{HIGHWAY_SEEDS['train']} train (up to 4 targets per window), {args.highway_episodes} from seed "
            f"{HIGHWAY_SEEDS['held_out']} are held out (the focal target of each window)"
        )
    else:
        train, held, how = real_units(name, shared_data_root())
    check_disjoint(train, held)
    return (
        build_demo_set(spread(train, 3 * args.train_demos), limit=args.train_demos),
        build_demo_set(spread(held, 3 * args.held_demos), limit=args.held_demos),
        how,
    )


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    info = machine_info(git=True)
    results: dict[str, Any] = {
        "command": command_line(__file__, argv),
        "machine": info,
        "seeds": list(args.seeds),
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
        "grid": {**GRID_KW, "horizon": HORIZON, "demo_future_steps": DEMO_STEPS, "rollouts": ROLLOUTS},
        "datasets": {},
    }
    for name in args.datasets:
        t0 = time.perf_counter()
        train, held, how = load_dataset(name, args)
        qirl = qirl_source("highway" if name == "highway" else "real")
        block: dict[str, Any] = {
            "split": how,
            "train_demos": len(train),
            "held_demos": len(held),
            "skipped": {"train": train.skipped, "held_out": held.skipped},
            "groups": {
                "train": sorted({u.group for u in train.units}),
                "held_out": sorted({u.group for u in held.units}),
            },
            "learners": {learner: [] for learner in LEARNERS},
        }
        print(
            f"{name}: {len(train)} training / {len(held)} held-out demos ({time.perf_counter() - t0:.0f} s)", flush=True
        )
        for seed, learner in itertools.product(args.seeds, LEARNERS):
            fitted = fit_learner(learner, train, held, seed, args, qirl)
            scores = {"seed": seed, **score(learner, fitted, held, seed, args)}
            block["learners"][learner].append(scores)
            print(f"  seed {seed} {learner}: " + ", ".join(f"{k} {v:.2f}" for k, v in scores.items()), flush=True)
        block["wall_s"] = time.perf_counter() - t0
        results["datasets"][name] = block
    info["load_average_end"] = load_average()
    results["wall_s"] = time.perf_counter() - t_start
    results["verdicts"] = verdicts(results)
    write_report(args.out, results, report(results, args))
    return results


def report(results: dict[str, Any], args: argparse.Namespace) -> str:
    splits = "\n".join(
        f"- {ds}: {b['train_demos']} training / {b['held_demos']} held-out demos; {b['split']}."
        for ds, b in results["datasets"].items()
    )
    return "\n".join(
        [
            f"## Reward learners on held-out scenes (benchmarks/irl_learners.py){' (--quick)' if args.quick else ''}",
            "",
            f"`{results['command']}`; {results['machine']['date']}, {describe_machine(results['machine'])}; total "
            f"wall time {results['wall_s'] / 60:.1f} min. Seeds {', '.join(map(str, results['seeds']))}: mean ± std "
            "over seeds. Grid 32 x 20 cells of 4 m (the checkpoints'), 8 moves, horizon 28 moves, demos from 3 s of "
            f"future. NLL: nats per held-out demo under each reward's MaxEnt policy (BC: its own policy). "
            f"ADE6 best / FDE6 best: the lowest-FDE of {ROLLOUTS} sampled paths; ADE / FDE mean: over the "
            f"{ROLLOUTS}; metres. PPO: {args.ppo_steps} steps on each of the first {args.ppo_scenes} held-out "
            "demos' env with the learned reward map, its greedy path (BC: no reward). Linear MaxEnt: "
            f"{args.linear_steps} full-batch Adam steps (deterministic: its seeds differ only in rollouts and PPO); "
            f"deep MaxEnt: {args.deep_epochs} epochs of RewardCNN, BC: {args.bc_epochs} epochs (both batches of 32, "
            f"Adam 3e-3, at least {args.min_steps} steps on a small training set); QIRL: the shipped "
            "`highway` checkpoint on highway-env, `real` on the real datasets (not fitted here).",
            "",
            splits,
            "",
            table(results),
            "",
            "Verdicts (lower is better):",
            "",
            *results["verdicts"],
            "",
        ]
    )


if __name__ == "__main__":
    main()
