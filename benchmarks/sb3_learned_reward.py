"""SB3 agents (PPO, DQN, optionally QR-DQN) on FiM-Grid-v0 with a built-in and a MaxEnt-learned reward.

Scenes: highway-env scenes from :func:`fim_env.scenes.generate_scenes` (saved as ``.npz`` so subprocess envs load
them by path), split into training scenes and held-out evaluation scenes. Rewards:

- ``builtin``: ``FeatureReward()`` (lane proximity, off-road, heading alignment, progress, occupancy).
- ``learned``: ``fim_irl.fit_linear_maxent`` on the training scenes' features (``FeatureReward.features``) and
  the focal agents' demonstrations (``env.demo_cells``); the learned weights make a ``FeatureReward`` again.

Tasks: ``single`` trains and evaluates on one held-out scene (``DummyVecEnv``); ``multi`` trains across the
training scenes with ``SubprocVecEnv`` (``fim_env.wrappers.make_env_fns``, a scene drawn per reset) and evaluates
on the held-out scenes. Every policy is run deterministically for one episode per evaluation scene.

Scores, per evaluation scene and then averaged over scenes: ``optimal`` = the best return (hard value iteration on
``env.unwrapped.tabular()``, the same MDP), ``random`` = the exact expected return of the uniform random policy
(the same recursion with a mean over actions), ``raw % = 100 * return / optimal`` (only meaningful when the
optimal return is positive), ``norm % = 100 * (return - random) / (optimal - random)`` (100 = optimal, 0 = no
better than random; well defined whatever the signs, as long as optimal > random). ADE / FDE [m]: the agent's
cell path against the ground-truth future (``fim_env.wrappers.path_errors``). MaxEnt rows: 64 paths sampled
(``fim_irl.sample_rollouts``) from soft value iteration on the same reward map; ``mean`` averages over samples,
``best-of-6`` takes the best ADE of each of 10 groups of 6 samples.

    .venv/bin/python benchmarks/sb3_learned_reward.py            # the full run (about 15 minutes on 2 cores)
    .venv/bin/python benchmarks/sb3_learned_reward.py --quick    # a smoke test (< 60 s)
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from benchmarks._common import append_results, machine_line, utc_stamp

SECTION = "## SB3 agents on FiM-Grid-v0 (benchmarks/sb3_learned_reward.py)"
WINDOW = 7


@dataclass
class Row:
    """One line of the results table (scores averaged over the evaluation scenes)."""

    task: str
    agent: str
    timesteps: int = 0
    wall: float = 0.0
    ret: list[float] = field(default_factory=list)
    opt: list[float] = field(default_factory=list)
    rnd: list[float] = field(default_factory=list)
    ade: list[float] = field(default_factory=list)
    fde: list[float] = field(default_factory=list)

    def cells(self) -> list[str]:
        ret, opt, rnd = (np.asarray(v, float) for v in (self.ret, self.opt, self.rnd))
        raw = np.mean(100 * ret / opt) if len(ret) else np.nan
        norm = np.mean(100 * (ret - rnd) / np.maximum(opt - rnd, 1e-9)) if len(ret) else np.nan
        f = lambda v: "-" if not len(v) or np.isnan(np.mean(v)) else f"{np.mean(v):.2f}"  # noqa: E731
        return [
            self.task,
            self.agent,
            str(self.timesteps) if self.timesteps else "-",
            f"{self.wall:.0f}" if self.wall else "-",
            f(ret),
            f(opt),
            f(rnd),
            "-" if np.isnan(raw) else f"{raw:.1f}",
            "-" if np.isnan(norm) else f"{norm:.1f}",
            f(self.ade),
            f(self.fde),
        ]


HEADER = ["task", "agent", "timesteps", "wall s", "return", "optimal", "random", "raw %", "norm %", "ADE m", "FDE m"]


# ---------------------------------------------------------------------- scenes and rewards
def make_scenes(num: int, seed: int, folder: Path, *, quick: bool) -> list[Path]:
    """``num`` highway-env scenes saved as ``.npz`` in ``folder`` (generated once per seed and count)."""
    from fim_env.scenes import HighwayConfig, generate_scenes, save_scene_npz

    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"scene_{k:04d}.npz" for k in range(num)]
    if all(p.exists() for p in paths):
        return paths
    if quick:
        cfg = HighwayConfig(episode_seconds=10.0, env_ranges={"vehicles_count": (8, 10), "lanes_count": (3, 3)})
    else:
        cfg = HighwayConfig()
    scenes = list(itertools.islice(generate_scenes(cfg, seed=seed, num_episodes=10_000), num))
    for scene, path in zip(scenes, paths, strict=False):
        save_scene_npz(scene, path)
    return paths[: len(scenes)]


def learn_reward(paths: list[Path], horizon: int, steps: int):
    """Fit ``fim_irl.fit_linear_maxent`` to the focal demos of ``paths``; returns (FeatureReward, result, wall)."""
    from fim_env.envs.grid_env import FiMGridEnv
    from fim_env.rewards import FEATURE_NAMES, FeatureReward
    from fim_irl import fit_linear_maxent

    t0 = time.perf_counter()
    feats, demos, lengths, starts = [], [], [], []
    for p in paths:
        env = FiMGridEnv(str(p), horizon=horizon)
        if env.demo_cells is None or env.demo_length == 0:
            continue
        feats.append(env.features)
        demos.append(env.demo_cells)
        lengths.append(env.demo_length)
        starts.append(env.start_cell)
    res = fit_linear_maxent(
        torch.as_tensor(np.stack(feats), dtype=torch.float64),
        demo_path=torch.as_tensor(np.stack(demos)),
        start=torch.as_tensor(np.asarray(starts)),
        demo_length=torch.as_tensor(np.asarray(lengths)),
        horizon=horizon,
        steps=steps,
        lr=0.1,
    )
    weights = dict(zip(FEATURE_NAMES, (float(w) for w in res.weights), strict=True))
    return FeatureReward(**weights), res, time.perf_counter() - t0


def random_return(mdp) -> float:
    """Exact expected return of the uniform random policy on a :class:`TabularMDP`."""
    r = mdp.step_reward().astype(np.float64)
    cont = ~mdp.terminal[mdp.next_state]
    v = np.zeros(mdp.num_states)
    for _ in range(mdp.horizon):
        v = np.mean(r + np.where(cont, v[mdp.next_state], 0.0), axis=1)
    return float(v[mdp.start])


# ---------------------------------------------------------------------- evaluation
def env_kwargs(reward, horizon: int) -> dict:
    return {"reward": reward, "horizon": horizon, "observation": "dict", "window_size": WINDOW}


def reference_rows(task: str, paths: list[Path], kw: dict, seed: int) -> list[Row]:
    """Optimal (VI) path, random policy and MaxEnt rollouts on every evaluation scene."""
    from fim_env.envs.grid_env import FiMGridEnv
    from fim_env.wrappers import path_errors
    from fim_irl import sample_rollouts

    opt_row, rnd_row = Row(task, "optimal path (VI)"), Row(task, "uniform random")
    me_row, b6_row = Row(task, "MaxEnt 64 samples (mean)"), Row(task, "MaxEnt best-of-6")
    gen = torch.Generator().manual_seed(seed)
    for p in paths:
        env = FiMGridEnv(str(p), **kw)
        mdp = env.tabular()
        opt, rnd = mdp.optimal_return(), random_return(mdp)
        cells, _ = mdp.optimal_path()
        for row in (opt_row, rnd_row, me_row, b6_row):
            row.opt.append(opt)
            row.rnd.append(rnd)
        opt_row.ret.append(opt)
        rnd_row.ret.append(rnd)
        opt_row.ade.append(path_errors(cells, env.future, env.grid)[0])
        opt_row.fde.append(path_errors(cells, env.future, env.grid)[1])
        ro = sample_rollouts(env.soft_policy(), num_samples=64, generator=gen).cells[0].numpy()
        errs = np.asarray([path_errors(c, env.future, env.grid) for c in ro])
        me_row.ret.append(float(np.mean([env.path_return(c) for c in ro])))
        me_row.ade.append(float(errs[:, 0].mean()))
        me_row.fde.append(float(errs[:, 1].mean()))
        groups = errs[:60, 0].reshape(10, 6)
        b6_row.ade.append(float(groups.min(axis=1).mean()))
        b6_row.fde.append(float(errs[:60, 1].reshape(10, 6)[np.arange(10), groups.argmin(axis=1)].mean()))
    b6_row.opt, b6_row.rnd = [], []  # best-of-6 is an ADE figure only
    return [opt_row, rnd_row, me_row, b6_row]


def evaluate(model, row: Row, paths: list[Path], kw: dict) -> Row:
    """Run ``model`` deterministically for one episode on every scene of ``paths``."""
    from fim_env.envs.grid_env import FiMGridEnv
    from fim_env.wrappers import PathScoreWrapper

    for p in paths:
        env = PathScoreWrapper(FiMGridEnv(str(p), **kw))
        obs, _ = env.reset(seed=0)
        done, total, info = False, 0.0, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, info = env.step(int(action))
            total += r
            done = term or trunc
        mdp = env.unwrapped.tabular()
        row.ret.append(total)
        row.opt.append(mdp.optimal_return())
        row.rnd.append(random_return(mdp))
        row.ade.append(info["ade"])
        row.fde.append(info["fde"])
    return row


# ---------------------------------------------------------------------- training
def make_model(algo: str, venv, seed: int, quick: bool):
    """A small-net SB3 model with the settings tuned for this benchmark."""
    from stable_baselines3 import DQN, PPO

    net = [32] if quick else [64, 64]
    if algo == "ppo":
        return PPO(
            "MultiInputPolicy",
            venv,
            n_steps=64 if quick else 256,
            batch_size=64 if quick else 256,
            n_epochs=10,
            learning_rate=lambda progress: 1e-3 * progress,
            ent_coef=0.0,
            gamma=1.0,
            gae_lambda=0.95,
            policy_kwargs={"net_arch": net},
            seed=seed,
            device="cpu",
        )
    common = {
        "learning_rate": 5e-4,
        "buffer_size": 50_000,
        "learning_starts": 100 if quick else 1000,
        "batch_size": 64,
        "gamma": 0.99,
        "train_freq": 4,
        "target_update_interval": 500,
        "exploration_fraction": 0.5,
        "exploration_final_eps": 0.02,
        "policy_kwargs": {"net_arch": net},
        "seed": seed,
        "device": "cpu",
    }
    if algo == "dqn":
        return DQN("MultiInputPolicy", venv, **common)
    if algo == "qrdqn":
        from sb3_contrib import QRDQN

        return QRDQN("MultiInputPolicy", venv, **common)
    raise ValueError(f"unknown algorithm {algo!r}")


def train(algo: str, venv, timesteps: int, seed: int, quick: bool):
    model = make_model(algo, venv, seed, quick)
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    return model, time.perf_counter() - t0


def run_task(task, algos, train_paths, eval_paths, kw, args, rows):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from fim_env.envs.grid_env import FiMGridEnv
    from fim_env.wrappers import make_env_fns

    rows.extend(reference_rows(task, eval_paths, kw, args.seed))
    single = task.startswith("single")
    for algo in algos:
        steps = int(args.timesteps if single else args.timesteps * args.multi_factor)
        if algo != "ppo":
            steps = int(steps * args.dqn_factor)
        if single:
            venv = DummyVecEnv([lambda: FiMGridEnv(str(eval_paths[0]), **kw) for _ in range(4)])
        else:
            fns = make_env_fns(args.envs, dataset=[str(p) for p in train_paths], random_target=False, **kw)
            venv = SubprocVecEnv(fns) if not args.quick else DummyVecEnv(fns)
        venv.seed(args.seed)
        model, wall = train(algo, venv, steps, args.seed, args.quick)
        venv.close()
        rows.append(evaluate(model, Row(task, algo.upper().replace("QRDQN", "QR-DQN"), steps, wall), eval_paths, kw))
        print(" | ".join(rows[-1].cells()), flush=True)


def table(rows: list[Row]) -> str:
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r.cells()) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny configuration for a smoke test (< 60 s)")
    parser.add_argument("--timesteps", type=int, default=None, help="PPO timesteps of a single-scene task")
    parser.add_argument("--scenes", type=int, default=None, help="highway-env scenes (training + evaluation)")
    parser.add_argument("--eval-scenes", type=int, default=None, help="held-out evaluation scenes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--irl-steps", type=int, default=None)
    parser.add_argument("--envs", type=int, default=4, help="SubprocVecEnv workers of the multi-scene tasks")
    parser.add_argument("--multi-factor", type=float, default=4.0, help="multi-scene timesteps / single-scene")
    parser.add_argument("--dqn-factor", type=float, default=1.0, help="DQN timesteps / PPO timesteps")
    parser.add_argument("--qrdqn", action="store_true", help="also train QR-DQN (sb3-contrib)")
    parser.add_argument("--tasks", nargs="+", default=["single", "multi"], choices=["single", "multi"])
    parser.add_argument("--cache", type=Path, default=None, help="scene folder (default: a temp folder)")
    parser.add_argument("--no-append", action="store_true", help="do not append to benchmarks/RESULTS.md")
    args = parser.parse_args(argv)
    q = args.quick
    args.timesteps = args.timesteps or (256 if q else 30_000)
    args.multi_factor = 1.0 if q else args.multi_factor
    n_scenes = args.scenes or (6 if q else 200)
    n_eval = args.eval_scenes or (2 if q else 20)
    irl_steps = args.irl_steps or (5 if q else 150)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    folder = args.cache or Path(tempfile.gettempdir()) / f"fim_sb3_scenes_{'quick' if q else 'full'}_{args.seed}"
    paths = make_scenes(n_scenes, args.seed, folder, quick=q)
    train_paths, eval_paths = paths[:-n_eval], paths[-n_eval:]
    learned, fit, fit_wall = learn_reward(train_paths, args.horizon, irl_steps)
    print(f"learned weights {np.round(fit.weights.numpy(), 3).tolist()} in {fit_wall:.1f} s", flush=True)
    from fim_env.rewards import FeatureReward

    algos = ["ppo", "dqn"] + (["qrdqn"] if args.qrdqn else [])
    rows: list[Row] = []
    for name, reward in (("builtin", FeatureReward()), ("learned", learned)):
        kw = env_kwargs(reward, args.horizon)
        if "single" in args.tasks:
            run_task(f"single/{name}", algos, train_paths, eval_paths[:1], kw, args, rows)
        if "multi" in args.tasks:
            run_task(f"multi/{name}", algos, train_paths, eval_paths, kw, args, rows)
    wall = time.perf_counter() - t_start
    weights = ", ".join(f"{k}={v:.3f}" for k, v in zip(("lane", "offroad", "heading", "progress", "occupancy"),
                                                        fit.weights.tolist(), strict=True))  # fmt: skip
    text = "\n".join(
        [
            f"{SECTION}{' (--quick)' if q else ''}",
            "",
            f"{utc_stamp()}, {machine_line()} (cores shared with other jobs); {len(train_paths)} training / "
            f"{len(eval_paths)} held-out "
            f"highway-v0 scenes (seed {args.seed}), 32 x 32 cells of 2 m, horizon {args.horizon}, observation "
            f"'dict' (window {WINDOW}); single = one held-out scene, multi = trained over the training scenes "
            f"({args.envs} SubprocVecEnv workers, one scene per reset), scored on the held-out ones. Learned reward: "
            f"fit_linear_maxent, {fit.steps} Adam steps ({fit_wall:.0f} s): {weights}. raw % = return / optimal, "
            f"norm % = (return - random) / (optimal - random), both averaged over scenes; random = the exact "
            f"expected return of the uniform policy. Total wall time {wall / 60:.1f} min.",
            "",
            table(rows),
            "",
        ]
    )
    print(text)
    if not args.no_append:
        append_results(text)
    return text


if __name__ == "__main__":
    main()
