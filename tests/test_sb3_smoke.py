import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scene_factory import straight_scene

from fim_env.envs.grid_env import FiMGridEnv
from fim_env.grid import GridSpec

pytest.importorskip("stable_baselines3")
from stable_baselines3 import DQN, PPO  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

GRID = GridSpec(12, 10, 2.0)
BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "sb3_learned_reward.py"


def load_benchmark():
    """benchmarks/sb3_learned_reward.py as a module (benchmarks/ is not a package)."""
    if "sb3_learned_reward" in sys.modules:
        return sys.modules["sb3_learned_reward"]
    spec = importlib.util.spec_from_file_location("sb3_learned_reward", BENCH)
    bench = importlib.util.module_from_spec(spec)
    sys.modules["sb3_learned_reward"] = bench  # dataclasses look their module up there
    spec.loader.exec_module(bench)
    return bench


def make(observation="dict"):
    return FiMGridEnv(straight_scene(), grid=GRID, horizon=8, observation=observation, window_size=5)


def rollout(model, env):
    obs, _ = env.reset(seed=0)
    actions, done = [], False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        actions.append(int(action))
        obs, _, term, trunc, _ = env.step(int(action))
        done = term or trunc
    return actions


@pytest.mark.parametrize("observation", ["dict", "cell"])
def test_ppo_and_dqn_learn_without_error(observation):
    torch.set_num_threads(1)
    policy = "MultiInputPolicy" if observation == "dict" else "MlpPolicy"
    venv = DummyVecEnv([lambda: make(observation) for _ in range(2)])
    ppo = PPO(policy, venv, n_steps=64, batch_size=64, n_epochs=2, policy_kwargs={"net_arch": [16]}, seed=0)
    ppo.learn(256)
    dqn = DQN(policy, make(observation), learning_starts=50, buffer_size=1000, policy_kwargs={"net_arch": [16]}, seed=0)
    dqn.learn(300)
    for model in (ppo, dqn):
        actions = rollout(model, make(observation))
        assert len(actions) == 8 and all(0 <= a < 9 for a in actions)


def test_seeded_ppo_run_is_deterministic():
    torch.set_num_threads(1)

    def train():
        venv = DummyVecEnv([make, make])
        venv.seed(3)
        model = PPO("MultiInputPolicy", venv, n_steps=32, batch_size=32, n_epochs=2,
                    policy_kwargs={"net_arch": [16]}, seed=3)  # fmt: skip
        model.learn(128)
        return model

    a, b = train(), train()
    for pa, pb in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert torch.equal(pa, pb)
    assert rollout(a, make()) == rollout(b, make())
    obs, _ = make().reset(seed=0)

    def probs(model):
        return model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0]).distribution.probs

    assert torch.equal(probs(a), probs(b))


def test_benchmark_quick_path_runs(tmp_path):
    bench = load_benchmark()
    text = bench.main(["--quick", "--no-append", "--cache", str(tmp_path / "scenes")])
    assert bench.SECTION in text
    for name in ("single/builtin", "multi/learned", "| PPO |", "| DQN |", "MaxEnt best-of-6"):
        assert name in text
    assert len(list((tmp_path / "scenes").glob("*.npz"))) == 6


def test_random_return_is_the_uniform_policy_value():
    bench = load_benchmark()
    env = FiMGridEnv(straight_scene(), grid=GridSpec(5, 4, 2.0), horizon=3, observation="cell")
    mdp = env.tabular()
    rng = np.random.default_rng(0)
    total = 0.0
    n = 1500
    for _ in range(n):
        env.reset()
        total += sum(env.step(int(rng.integers(9)))[1] for _ in range(3))
    assert bench.random_return(mdp) == pytest.approx(total / n, rel=0.05)
    assert bench.random_return(mdp) < mdp.optimal_return()
