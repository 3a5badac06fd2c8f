"""Closed-loop sanity of a FiM checkpoint in highway-env's own scenarios (issue 8).

1. Online prediction: episodes of highway-v0, merge-v0, roundabout-v0 and intersection-v0 run as the scene
   generator runs them; every second every vehicle within 50 m of the ego vehicle is predicted by the checkpoint
   and by constant velocity from the live scene (history only), and each prediction is scored once its 3 s future
   has happened (Argoverse minADE_6 / minFDE_6 / MR_6 / brier-minFDE_6; CV has one mode).
2. Prediction-driven traffic: the 3 vehicles nearest the ego vehicle are replaced, once 2 s of history exist, by
   vehicles that track the checkpoint's most probable trajectory (re-planned every second); the paired run with
   the same seed keeps them IDM, and a third run gives the same tracker the paired run's true future (a check of
   the controller). Collision, off-road and map-exit rates, mean speed and progress (metres travelled) of the
   chosen vehicles in the three runs and of the other vehicles of the FiM run.
3. SB3 PPO on highway-fast-v0 (10 Hz simulation, 1 Hz decisions) with (a) the default reward and (b) the default
   reward plus the reward-map bonus of :class:`fim_env.closed_loop.SceneRewardWrapper` (weight 0.1 on the
   standardised FiM reward of the cell reached, clipped to +-3); both evaluated with the default reward on the
   same held-out seeds, deterministic policy.

    .venv/bin/python benchmarks/closed_loop.py                  # the study (about 20 min on 2 busy cores)
    .venv/bin/python benchmarks/closed_loop.py --quick          # a smoke test (about 1 min)
    .venv/bin/python benchmarks/closed_loop.py --parts 1,2      # some parts only
    .venv/bin/python benchmarks/closed_loop.py --parts 2 --envs roundabout-v0 --traffic-seeds 10-39  # more seeds

It prints a markdown report (budgets included) and writes the raw figures as JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks._common import HIGHWAY_ENVS, machine_line, utc_stamp

TRAFFIC_GROUPS = (
    "fim (chosen)",
    "idm (same chosen, paired run)",
    "replay (same chosen, true future)",
    "idm (others, fim run)",
)


@dataclass(frozen=True)
class Budget:
    """Everything that sets the study's size (printed with the results)."""

    env_ids: tuple[str, ...] = HIGHWAY_ENVS
    online_seed: int = 0
    online_episodes: int = 3  # episodes 0.. of online_seed, per scenario type, generator-default lengths
    online_episode_seconds: float | None = None  # None: the generator's per-family default
    online_radius: float = 50.0
    traffic_seeds: tuple[int, ...] = tuple(range(10))
    traffic_episode_seconds: float = 20.0
    traffic_replaced: int = 3
    ppo_env_id: str = "highway-fast-v0"
    ppo_env_config: dict[str, Any] = field(
        default_factory=lambda: {
            "simulation_frequency": 10,
            "policy_frequency": 1,
            "duration": 20,
            "vehicles_count": 12,
        }
    )
    ppo_timesteps: int = 8192
    ppo_n_steps: int = 256
    ppo_seed: int = 0
    ppo_eval_seeds: tuple[int, ...] = tuple(range(1000, 1020))
    bonus_weight: float = 0.1
    bonus_clip: float = 3.0


QUICK = Budget(
    env_ids=("merge-v0", "roundabout-v0"),
    online_episodes=1,
    online_episode_seconds=8.0,
    traffic_seeds=(0,),
    traffic_episode_seconds=8.0,
    ppo_env_config={"simulation_frequency": 10, "policy_frequency": 1, "duration": 8, "vehicles_count": 6},
    ppo_timesteps=64,
    ppo_n_steps=32,
    ppo_eval_seeds=(1000, 1001),
)


def highway_config(env_id: str, episode_seconds: float | None, history_steps: int, future_steps: int) -> Any:
    """The simulation of a part: generator defaults, with the predictor's history and future."""
    from fim_env.scenes import HighwayConfig

    return HighwayConfig(
        env_id=env_id,
        episode_seconds=episode_seconds,
        history_seconds=history_steps / 10.0,
        future_seconds=future_steps / 10.0,
    )


def log(message: str) -> None:
    """Progress on stderr (the report goes to stdout)."""
    print(message, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------------- part 1
def part_online(fim: Any, cv: Any, budget: Budget) -> dict[str, Any]:
    """Online prediction scores per scenario type, FiM and CV on the same moments."""
    from fim_env.closed_loop import OnlineConfig, run_online_prediction
    from fim_predictor.online import summarise_online

    out: dict[str, Any] = {}
    for env_id in budget.env_ids:
        config = highway_config(env_id, budget.online_episode_seconds, fim.history_steps, fim.future_steps)
        start = time.perf_counter()
        records, moments, dropped, steps = [], 0, 0, 0
        for episode in range(budget.online_episodes):
            ep = run_online_prediction(
                config,
                {"fim": fim, "cv": cv},
                seed=budget.online_seed,
                episode=episode,
                online=OnlineConfig(radius=budget.online_radius),
            )
            records += ep.records
            moments, dropped, steps = moments + ep.moments, dropped + ep.dropped, steps + ep.steps
        scores = summarise_online(records, k=6).get(env_id, {})
        log(f"part 1 {env_id}: {len(records) // 2} predictions in {time.perf_counter() - start:.0f} s")
        out[env_id] = {
            "episodes": budget.online_episodes,
            "simulated_seconds": steps / config.record_hz,
            "moments": moments,
            "dropped_per_predictor": dropped // 2,
            "wall_s": time.perf_counter() - start,
            **{name: result.to_dict() for name, result in scores.items()},
        }
    return out


# ---------------------------------------------------------------------------------------------------- part 2
def part_traffic(fim: Any, budget: Budget) -> dict[str, Any]:
    """Chosen vehicles driven by FiM vs the same vehicles under IDM (paired seeds), and the other vehicles."""
    from fim_env.closed_loop import ReplayPredictor, TrafficConfig, run_traffic, summarise_traffic

    out: dict[str, Any] = {}
    traffic = TrafficConfig(num_replaced=budget.traffic_replaced)
    for env_id in budget.env_ids:
        config = highway_config(env_id, budget.traffic_episode_seconds, fim.history_steps, fim.future_steps)
        start = time.perf_counter()
        groups: dict[str, list[Any]] = {name: [] for name in TRAFFIC_GROUPS}
        plans = []
        for seed in budget.traffic_seeds:
            driven = run_traffic(config, fim, seed=seed, traffic=traffic)
            paired = run_traffic(config, None, seed=seed, traffic=traffic)
            replayed = run_traffic(config, ReplayPredictor.record(config, seed=seed), seed=seed, traffic=traffic)
            groups["fim (chosen)"] += [v for v in driven.vehicles if v.chosen]
            groups["idm (same chosen, paired run)"] += [v for v in paired.vehicles if v.chosen]
            groups["replay (same chosen, true future)"] += [v for v in replayed.vehicles if v.chosen]
            groups["idm (others, fim run)"] += [v for v in driven.vehicles if not v.chosen]
            plans += [v.plans for v in driven.vehicles if v.chosen]
        log(f"part 2 {env_id}: {len(budget.traffic_seeds)} seeds in {time.perf_counter() - start:.0f} s")
        out[env_id] = {
            "seeds": list(budget.traffic_seeds),
            "wall_s": time.perf_counter() - start,
            "mean_plans_per_fim_vehicle": float(np.mean(plans)) if plans else 0.0,
            **{name: summarise_traffic(vs)._asdict() for name, vs in groups.items()},
        }
    return out


# ---------------------------------------------------------------------------------------------------- part 3
def make_task(budget: Budget, source: Any | None, history_steps: int, future_steps: int) -> Any:
    """The PPO task: ``budget.ppo_env_id`` wrapped in :class:`SceneRewardWrapper` (``source=None``: arm a)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    from fim_env.closed_loop import SceneRewardConfig, SceneRewardWrapper

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(budget.ppo_env_id, config=dict(budget.ppo_env_config))
    config = SceneRewardConfig(
        weight=budget.bonus_weight if source is not None else 0.0,
        clip=budget.bonus_clip,
        history_seconds=history_steps / 10.0,
        future_seconds=future_steps / 10.0,
    )
    return SceneRewardWrapper(env, source, config)


def train_and_evaluate(
    budget: Budget, source: Any | None, evaluation_source: Any, history_steps: int, future_steps: int
) -> dict[str, Any]:
    """Train PPO on the task (bonus from ``source``) for ``budget.ppo_timesteps``; evaluate on the eval seeds."""
    from stable_baselines3 import PPO

    from fim_env.closed_loop import run_driving_episode, summarise_driving

    env = make_task(budget, source, history_steps, future_steps)
    env.reset(seed=budget.ppo_seed)
    start = time.perf_counter()
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=budget.ppo_n_steps,
        batch_size=min(64, budget.ppo_n_steps),
        n_epochs=10,
        learning_rate=5e-4,
        gamma=0.8,  # highway-env's own PPO example on highway-fast
        policy_kwargs={"net_arch": [64, 64]},
        seed=budget.ppo_seed,
        device="cpu",
        verbose=0,
    )
    model.learn(total_timesteps=budget.ppo_timesteps)
    train_s = time.perf_counter() - start
    # Both arms are evaluated on the task with the FiM source: the dynamics are the same, the return reported is
    # the default reward's, and the bonus each policy would collect is measured for both.
    eval_env = make_task(budget, evaluation_source, history_steps, future_steps)

    def policy(obs: Any) -> int:
        return int(model.predict(obs, deterministic=True)[0])

    arm = "bonus" if source is not None else "default"
    log(f"part 3 {arm}: trained {budget.ppo_timesteps} steps in {train_s:.0f} s")
    episodes = [run_driving_episode(eval_env, policy, seed=s) for s in budget.ppo_eval_seeds]
    env.close()
    eval_env.close()
    return {
        "timesteps": budget.ppo_timesteps,
        "train_s": train_s,
        "summary": summarise_driving(episodes)._asdict(),
        "episodes": [e._asdict() for e in episodes],
    }


def part_ppo(fim: Any, budget: Budget) -> dict[str, Any]:
    """PPO with (a) the default reward and (b) the default reward plus the FiM reward-map bonus."""
    h, f = fim.history_steps, fim.future_steps
    return {
        "default reward": train_and_evaluate(budget, None, fim, h, f),
        "default + FiM bonus": train_and_evaluate(budget, fim, fim, h, f),
    }


# ---------------------------------------------------------------------------------------------------- report
def _f(value: float, digits: int = 2) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def report(results: dict[str, Any], budget: Budget, meta: dict[str, Any]) -> str:
    """The markdown report."""
    lines = [
        f"Checkpoint `{meta['checkpoint']}`; {meta['machine']}; {meta['date']}; wall time {meta['wall_s']:.0f} s.",
        "",
    ]
    if "online" in results:
        lengths = (
            "generator-default episode lengths (highway 40 s, merge 16 s, roundabout 20 s, intersection 30 s)"
            if budget.online_episode_seconds is None
            else f"{budget.online_episode_seconds:g} s episodes"
        )
        lines += [
            f"**1. Online prediction** ({budget.online_episodes} episode(s) per scenario type, seed "
            f"{budget.online_seed}, {lengths}, a prediction moment every 1 s, every vehicle "
            f"with 2 s of history within {budget.online_radius:g} m of the ego vehicle; scored when its 3 s future "
            "had happened; FiM and constant velocity on the same moments and vehicles)",
            "",
            "| scenario | predictions | FiM minADE_6 | FiM minFDE_6 | FiM MR_6 | FiM brier-minFDE_6 "
            "| CV ADE | CV FDE | CV MR |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for env_id, r in results["online"].items():
            fim, cv = r.get("fim"), r.get("cv")
            if fim is None or cv is None:
                lines.append(f"| {env_id} | 0 | | | | | | | |")
                continue
            lines.append(
                f"| {env_id} | {fim['count']} | {_f(fim['min_ade'])} | {_f(fim['min_fde'])} "
                f"| {_f(fim['miss_rate'], 3)} | {_f(fim['brier_min_fde'])} | {_f(cv['min_ade'])} | {_f(cv['min_fde'])} "
                f"| {_f(cv['miss_rate'], 3)} |"
            )
        lines.append("")
    if "traffic" in results:
        lines += [
            f"**2. Prediction-driven traffic** ({budget.traffic_replaced} vehicles nearest the ego replaced after 2 s, "
            f"seeds {list(budget.traffic_seeds)}, {budget.traffic_episode_seconds:g} s episodes, FiM most probable "
            "trajectory re-planned every 1 s, pure-pursuit + speed tracking; paired run = same seed, all IDM; "
            "replay = the same tracker given the paired run's true future, a check of the controller)",
            "",
            "| scenario | vehicles | group | collision rate | off-road rate | map-exit rate | mean speed [m/s] "
            "| progress [m] |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for env_id, r in results["traffic"].items():
            for group in TRAFFIC_GROUPS:
                s = r[group]
                lines.append(
                    f"| {env_id} | {s['vehicles']} | {group} | {_f(s['collision_rate'])} | {_f(s['offroad_rate'])} "
                    f"| {_f(s['exit_rate'])} | {_f(s['mean_speed'], 1)} | {_f(s['progress'], 0)} |"
                )
        lines.append("")
    if "ppo" in results:
        cfg = budget.ppo_env_config
        lines += [
            f"**3. SB3 PPO on {budget.ppo_env_id}** ({cfg}; PPO MlpPolicy [64, 64], {budget.ppo_timesteps} "
            f"timesteps per arm, n_steps {budget.ppo_n_steps}, gamma 0.8, seed {budget.ppo_seed}; evaluated "
            f"deterministically on seeds {budget.ppo_eval_seeds[0]}..{budget.ppo_eval_seeds[-1]}; return = sum of "
            f"the default reward; bonus weight {budget.bonus_weight:g}, clip {budget.bonus_clip:g}; the bonus is "
            "measured for both policies on the same evaluation episodes)",
            "",
            "| trained on | train [s] | return (default reward) | FiM bonus collected (per-step std) | collision rate "
            "| mean speed [m/s] | steps |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for arm, r in results["ppo"].items():
            s = r["summary"]
            lines.append(
                f"| {arm} | {r['train_s']:.0f} | {_f(s['default_return'])} | {_f(s['bonus_return'])} "
                f"({_f(s['bonus_std'], 3)}) "
                f"| {_f(s['collision_rate'])} | {_f(s['mean_speed'], 1)} | {_f(s['steps'], 1)} |"
            )
        lines.append("")
    return "\n".join(lines)


def make_budget(*, quick: bool = False, envs: str | None = None, traffic_seeds: str | None = None) -> Budget:
    """The study's budget (or the quick one), with its scenario types and part 2's seeds replaced if given.

    Args:
        quick: Start from :data:`QUICK` instead of :class:`Budget`'s defaults.
        envs: Comma-separated highway-env ids, e.g. ``"roundabout-v0"``.
        traffic_seeds: Part 2's seeds: ``"A-B"`` (inclusive) or comma-separated, e.g. ``"10-39"`` or ``"0,3"``.

    Raises:
        ValueError: On an empty list, an unknown env id or a seed that is not a non-negative integer.
    """
    budget = QUICK if quick else Budget()
    if envs is not None:
        ids = tuple(e.strip() for e in envs.split(",") if e.strip())
        unknown = [e for e in ids if e not in HIGHWAY_ENVS]
        if not ids or unknown:
            raise ValueError(f"--envs must name env ids among {list(HIGHWAY_ENVS)}, got {envs!r}")
        budget = replace(budget, env_ids=ids)
    if traffic_seeds is not None:
        text = traffic_seeds.strip()
        try:
            if "-" in text:
                first, last = (int(x) for x in text.split("-", 1))
                seeds = tuple(range(first, last + 1))
            else:
                seeds = tuple(int(x) for x in text.split(",") if x.strip())
        except ValueError:
            seeds = ()
        if not seeds or min(seeds) < 0:
            raise ValueError(f"--traffic-seeds must be 'A-B' or comma-separated seeds >= 0, got {traffic_seeds!r}")
        budget = replace(budget, traffic_seeds=seeds)
    return budget


def load_predictors(checkpoint: str) -> tuple[Any, Any]:
    """The FiM predictor of a checkpoint and the constant-velocity baseline on its samples."""
    from fim_predictor.online import ConstantVelocityPredictor, FiMPredictor

    fim = FiMPredictor.from_checkpoint(checkpoint)
    return fim, ConstantVelocityPredictor.like(fim)


def run(parts: Sequence[int], budget: Budget, fim: Any, cv: Any) -> dict[str, Any]:
    """Run the chosen parts; ``{"online" | "traffic" | "ppo": figures}``."""
    results: dict[str, Any] = {}
    if 1 in parts:
        results["online"] = part_online(fim, cv, budget)
    if 2 in parts:
        results["traffic"] = part_traffic(fim, budget)
    if 3 in parts:
        results["ppo"] = part_ppo(fim, budget)
    return results


def main(argv: list[str] | None = None) -> int:
    """The CLI."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="default", help="FiM checkpoint (default: the shipped one)")
    p.add_argument("--quick", action="store_true", help="tiny budgets (smoke test)")
    p.add_argument("--parts", default="1,2,3", help="comma-separated parts to run (1 online, 2 traffic, 3 PPO)")
    p.add_argument("--out", default="runs/closed_loop/results.json", help="JSON of the raw figures")
    p.add_argument("--envs", help=f"comma-separated env ids (default: {','.join(HIGHWAY_ENVS)})")
    p.add_argument("--traffic-seeds", help="part 2's seeds: 'A-B' (inclusive) or comma-separated (default: 0-9)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    parts = sorted({int(x) for x in args.parts.split(",") if x.strip()})
    if not parts or any(x not in (1, 2, 3) for x in parts):
        p.error(f"--parts must name parts among 1, 2, 3, got {args.parts!r}")
    try:
        budget = make_budget(quick=args.quick, envs=args.envs, traffic_seeds=args.traffic_seeds)
    except ValueError as error:
        p.error(str(error))
    start = time.perf_counter()
    fim, cv = load_predictors(args.checkpoint)
    results = run(parts, budget, fim, cv)
    meta = {
        "checkpoint": fim.source.removeprefix("checkpoint "),
        "machine": machine_line() + " (cores shared)",
        "date": utc_stamp(),
        "wall_s": time.perf_counter() - start,
        "budget": asdict(budget),
    }
    print(report(results, budget, meta))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=1, default=float))
    print(f"raw figures written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
