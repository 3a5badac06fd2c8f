import gymnasium as gym
import numpy as np
import pytest
from scene_factory import straight_scene

from fim_env.envs.grid_env import FiMGridEnv
from fim_env.grid import GridSpec
from fim_env.wrappers import PathScoreWrapper, RandomSceneWrapper, make_env_fns, path_errors
from fim_irl import MOVES_8

GRID = GridSpec(height=20, width=12, resolution=2.0)


def actions_between(cells):
    index = {tuple(m): a for a, m in enumerate(MOVES_8)}
    return [index[tuple(int(v) for v in d)] for d in np.diff(np.asarray(cells), axis=0)]


def test_path_errors():
    grid = GridSpec(10, 10, 1.0, agent_cell=(0, 5))
    future = np.stack([np.arange(1, 6, dtype=float), np.zeros(5)], axis=1)  # 5 m straight ahead
    straight = np.array([[0, 5], [1, 5], [2, 5], [3, 5], [4, 5], [5, 5]])
    assert path_errors(straight, future, grid) == pytest.approx((0.0, 0.0), abs=1e-9)
    # the same shape at a different pace still scores 0: a grid path carries no timing
    slow = np.array([[0, 5], [1, 5], [1, 5], [2, 5], [3, 5], [5, 5]])
    assert path_errors(slow, future, grid)[1] == pytest.approx(0.0, abs=1e-9)
    stay = np.array([[0, 5]])
    ade, fde = path_errors(stay, future, grid)
    assert fde == pytest.approx(5.0) and ade == pytest.approx(2.5)
    shifted = straight + [0, 1]
    assert path_errors(shifted, future, grid)[0] == pytest.approx(1.0, abs=1e-9)
    assert np.isnan(path_errors(straight, np.zeros((0, 2)), grid)[0])


def test_path_score_wrapper_reports_at_episode_end():
    env = PathScoreWrapper(FiMGridEnv(straight_scene(), grid=GRID, horizon=20), with_optimal=True)
    env.reset(seed=0)
    base = env.unwrapped
    demo = base.demo_cells
    actions = actions_between(demo)
    for t, a in enumerate(actions):
        _, _, terminated, truncated, info = env.step(a)
        assert ("ade" in info) == (terminated or truncated) == (t == len(actions) - 1)
    assert info["ade"] < GRID.resolution and info["fde"] < GRID.resolution  # the demo follows the future
    assert info["path_return"] == pytest.approx(base.path_return(demo))
    assert info["optimal_return"] >= info["path_return"] - 1e-6


def test_random_scene_wrapper_is_deterministic_per_seed():
    scenes = [straight_scene(seed=k, num_agents=4) for k in range(5)]

    def picks(seed):
        env = RandomSceneWrapper(FiMGridEnv(dataset=scenes, grid=GRID, horizon=3))
        first = env.reset(seed=seed)[1]
        out = [(first["scene_index"], first["track_id"])]
        out += [(i["scene_index"], i["track_id"]) for i in (env.reset()[1] for _ in range(5))]
        return out

    assert picks(3) == picks(3)
    assert picks(3) != picks(4)
    everything = set(sum((picks(s) for s in range(6)), []))
    assert len({k for k, _ in everything}) > 2 and len({t for _, t in everything}) > 1
    env = RandomSceneWrapper(FiMGridEnv(dataset=scenes, grid=GRID), indices=[2], random_target=False)
    assert {env.reset(seed=s)[1]["scene_index"] for s in range(4)} == {2}
    with pytest.raises(ValueError, match="dataset"):
        RandomSceneWrapper(FiMGridEnv(straight_scene(), grid=GRID))


def test_vector_envs_with_per_env_seeds():
    scenes = [straight_scene(seed=k) for k in range(4)]
    fns = make_env_fns(3, dataset=scenes, grid=GRID, horizon=4, observation="dict")
    envs = gym.vector.SyncVectorEnv(fns)
    obs, info = envs.reset(seed=11)
    assert obs["window"].shape == (3, 5, 11, 11)
    again = gym.vector.SyncVectorEnv(fns)
    _, info2 = again.reset(seed=11)
    assert np.array_equal(info["scene_index"], info2["scene_index"])
    for _ in range(4):
        obs, reward, terminated, truncated, info = envs.step(np.zeros(3, np.int64))
    assert truncated.all() and np.isfinite(info["ade"]).all()
    envs.close()
    again.close()


def test_sb3_dummy_vec_env():
    from stable_baselines3.common.vec_env import DummyVecEnv

    scenes = [straight_scene(seed=k) for k in range(3)]
    vec = DummyVecEnv(make_env_fns(2, dataset=scenes, grid=GRID, horizon=3, observation="cell"))
    vec.seed(5)
    obs = vec.reset()
    assert obs.shape == (2,)
    for _ in range(3):
        obs, reward, done, infos = vec.step(np.array([7, 8]))
    assert done.all() and all("ade" in i for i in infos)
    vec.close()
