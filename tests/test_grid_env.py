import subprocess
import sys
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from scene_factory import straight_scene

import fim_env  # noqa: F401  (registers FiM-Grid-v0)
import fim_irl
from fim_env.envs.grid_env import FiMGridEnv
from fim_env.errors import FiMDataError
from fim_env.grid import GridSpec
from fim_env.scenes import SceneMap
from fim_irl import MOVES_4, MOVES_8

SMALL = GridSpec(height=10, width=8, resolution=2.0)


def small_env(**kwargs):
    kwargs.setdefault("grid", SMALL)
    kwargs.setdefault("horizon", 8)
    return FiMGridEnv(straight_scene(), **kwargs)


def actions_between(cells, moves=MOVES_8):
    """Action indices that move along consecutive cells of a path."""
    index = {tuple(m): a for a, m in enumerate(moves)}
    return [index[tuple(int(v) for v in d)] for d in np.diff(np.asarray(cells), axis=0)]


# ---------------------------------------------------------------------- registration
def test_registered_and_made_by_id():
    env = gym.make("FiM-Grid-v0", grid=SMALL, horizon=5)
    assert env.spec.id == "FiM-Grid-v0" and env.spec.max_episode_steps is None
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    fim_env.register_envs()  # a second registration is a no-op
    env.close()
    env.close()


def test_fresh_interpreter_makes_env_without_importing_fim_env():
    code = (
        "import sys\n"
        "assert 'fim_env' not in sys.modules\n"
        "import gymnasium as gym\n"
        "env = gym.make('fim_env:FiM-Grid-v0', horizon=3)\n"
        "obs, info = env.reset(seed=1)\n"
        "print(type(env.unwrapped).__name__, info['cell'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert out.returncode == 0, out.stderr
    assert "FiMGridEnv" in out.stdout


def test_entry_point_group_is_installed():
    from importlib.metadata import entry_points

    eps = {ep.name: ep.value for ep in entry_points(group="gymnasium.envs")}
    assert eps.get("fim_env") == "fim_env.envs:register_envs"


def test_plain_id_in_fresh_interpreter():
    """After the README install, the plain id works without importing fim_env (the fim_gym_hook start-up hook)."""
    code = "import gymnasium as gym; env = gym.make('FiM-Grid-v0'); env.reset(seed=0); print(env.unwrapped)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert out.returncode == 0, out.stderr
    assert "FiMGridEnv" in out.stdout


def test_gym_hook_is_lazy():
    """The start-up hook imports neither gymnasium nor fim_env until gymnasium is imported."""
    code = "import sys; print('gymnasium' in sys.modules, 'fim_env' in sys.modules, 'fim_gym_hook' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert out.stdout.split() == ["False", "False", "True"], out.stdout + out.stderr


# ---------------------------------------------------------------------- checkers
@pytest.mark.parametrize("observation", ["dict", "window", "cell"])
def test_gymnasium_check_env_every_observation_mode(observation):
    env = gym.make("FiM-Grid-v0", observation=observation, render_mode="rgb_array")
    check_env(env.unwrapped)
    check_env(FiMGridEnv(observation=observation, flatten_window=True), skip_render_check=True)


@pytest.mark.filterwarnings("ignore:It seems that your observation")
@pytest.mark.filterwarnings("ignore:The minimal resolution")
@pytest.mark.parametrize("observation", ["dict", "window", "cell"])
def test_sb3_check_env_every_observation_mode(observation):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    sb3_check_env(FiMGridEnv(observation=observation), warn=True)
    sb3_check_env(FiMGridEnv(observation=observation, flatten_window=True), warn=True)


def test_sb3_flat_window_is_warning_free(recwarn):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    sb3_check_env(FiMGridEnv(observation="dict", flatten_window=True), warn=True)
    assert not [w for w in recwarn if "stable_baselines3" in str(w.filename)]


def test_observation_contents():
    env = small_env(observation="dict", window_size=5)
    obs, info = env.reset(seed=0)
    i0, j0 = SMALL.agent_cell
    assert obs["cell"] == i0 * SMALL.width + j0 and obs["step"][0] == 0.0
    win = obs["window"]
    assert win.shape == (5, 5, 5) and win.dtype == np.float32
    assert win[4, 2, 2] == 1.0 and win[4].sum() == 1.0  # visited: the current cell only
    assert np.isclose(win[0, 2, 2], (env.reward_map[i0, j0] - env.reward_map.min()) / np.ptp(env.reward_map))
    obs, *_ = env.step(7)  # (+1, 0)
    assert obs["window"][4, 1, 2] == 1.0 and obs["window"][4, 2, 2] == 1.0 and obs["step"][0] == 1 / 8
    corner = FiMGridEnv(straight_scene(), grid=GridSpec(8, 8, 2.0, agent_cell=(0, 0)), observation="window")
    w, _ = corner.reset(seed=0)
    assert np.all(w[:, :5, :] == -1.0) and np.all(w[:, :, :5] == -1.0) and w[:, 5:, 5:].min() >= 0.0


# ---------------------------------------------------------------------- readers
def av2_scene(shared_data):

    paths = sorted((shared_data / "argoverse2" / "forecasting_scenarios").glob("*/scenario_*.parquet"))
    if not paths:
        pytest.skip("no AV2 sample")
    return paths[0]


def nuscenes_scene(shared_data):
    from fim_env.scenes.scenarionet import load_scenarionet

    paths = sorted((shared_data / "nuscenes_scenarionet").glob("*/*.pkl"))
    if not paths:
        pytest.skip("no nuScenes sample")
    return load_scenarionet(paths[0])


@pytest.mark.filterwarnings("ignore:It seems that your observation")
@pytest.mark.filterwarnings("ignore:The minimal resolution")
@pytest.mark.parametrize("source", ["av2", "nuscenes", "highway"])
def test_check_env_on_every_reader(source, shared_data):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    if source == "av2":
        scene = av2_scene(shared_data)  # a path: loaded by the env
    elif source == "nuscenes":
        scene = nuscenes_scene(shared_data)
    else:
        scene = None  # the bundled scene, generated with highway-env
    for observation in ("dict", "window", "cell"):
        env = gym.make("FiM-Grid-v0", scene=scene, observation=observation, render_mode="rgb_array")
        check_env(env.unwrapped)
        sb3_check_env(FiMGridEnv(scene, observation=observation))
    env = FiMGridEnv(scene)
    assert env.demo_cells is not None and env.demo_length > 0
    assert env.reward_map.shape == (32, 32) and np.isfinite(env.reward_map).all()


def test_env_frame_equals_build_sample_frame(shared_data):
    from fim_env.sample import SampleConfig, build_sample
    from fim_env.scenes.loader import load_scene

    scene = load_scene(av2_scene(shared_data))
    env = FiMGridEnv(scene, horizon=30, demo_future_steps=30)
    assert len(env.future) == 30 and len(FiMGridEnv(scene).future) == scene.future_steps
    sample = build_sample(scene, scene.focal_index, SampleConfig())
    assert np.allclose(env.future, sample.future, atol=1e-4)
    assert np.array_equal(env.demo_cells, sample.demo_path.astype(np.int64))
    assert env.demo_length == int(sample.demo_length)


# ---------------------------------------------------------------------- dynamics = fim_irl
@pytest.mark.parametrize("moves", [MOVES_8, MOVES_4])
def test_step_paths_equal_fim_irl_rollouts(moves):
    blocked = np.zeros(SMALL.shape, bool)
    blocked[4:6, 2:5] = True
    env = small_env(moves=moves, blocked=blocked, observation="cell")
    env.reset(seed=0)
    res = env.soft_policy()
    ro = fim_irl.sample_rollouts(res, num_samples=24, generator=torch.Generator().manual_seed(3))
    for cells, actions in zip(ro.cells[0].numpy(), ro.actions[0].numpy(), strict=True):
        env.reset()
        total = 0.0
        for a in actions:
            _, r, _, _, info = env.step(int(a))
            assert not info["invalid_move"]  # the solver never takes an invalid move
            total += r
        assert np.array_equal(env.path, cells)
        assert np.isclose(total, env.path_return(cells))


def test_tabular_agrees_with_step_for_every_state_and_action():
    blocked = np.zeros(SMALL.shape, bool)
    blocked[3, 1:6] = True
    env = small_env(blocked=blocked, observation="cell")
    env.reset(seed=0)
    mdp = env.tabular()
    assert mdp.next_state.shape == (SMALL.height * SMALL.width, 9) and mdp.start == env.start_cell[0] * 8 + 4
    for s in range(mdp.num_states):
        if mdp.blocked[s]:
            continue
        for a in range(mdp.num_actions):
            env.reset()
            env._cell = mdp.cell_of(s)  # place the agent (test only)
            _, r, _, _, info = env.step(a)
            assert mdp.state_of(info["cell"]) == mdp.next_state[s, a]
            assert info["invalid_move"] == (not mdp.valid_action[s, a])
            assert np.isclose(r, mdp.step_reward()[s, a])
    dense = mdp.transition_matrix()
    assert dense.shape == (80, 9, 80) and np.allclose(dense.sum(-1), 1)
    assert np.array_equal(dense.argmax(-1), mdp.next_state)


def test_tabular_soft_vi_matches_fim_irl():
    env = small_env()
    env.reset(seed=0)
    mdp = env.tabular()
    r = mdp.reward.astype(np.float64)
    v = r.copy()
    for _ in range(mdp.horizon):
        q = np.where(mdp.valid_action, v[mdp.next_state], -np.inf)
        v = r + np.logaddexp.reduce(q, axis=1)
    assert np.isclose(v[mdp.start], float(env.soft_policy().log_z[0]))


def test_optimal_return_and_the_return_convention():
    env = small_env(horizon=10)
    env.reset(seed=0)
    R = env.reward_map
    best = fim_irl.most_likely_path(
        torch.as_tensor(R, dtype=torch.float64)[None], horizon=10, start=torch.tensor([env.start_cell])
    )
    # env return = fim_irl's path score minus the start cell's reward
    assert np.isclose(env.optimal_return(), float(best.score[0]) - R[env.start_cell], atol=1e-5)
    cells, actions = env.tabular().optimal_path()
    total = sum(env.step(int(a))[1] for a in actions)
    assert np.isclose(total, env.optimal_return(), atol=1e-5) and np.array_equal(env.path, cells)


# ---------------------------------------------------------------------- episodes
def test_seeded_reset_is_deterministic_over_a_dataset():
    scenes = [straight_scene(seed=k) for k in range(6)]
    picks = []
    for seed in range(8):
        env = FiMGridEnv(dataset=scenes, grid=SMALL, horizon=4)
        a = [env.reset(seed=seed)[1]["scene_index"]] + [env.reset()[1]["scene_index"] for _ in range(3)]
        b = [env.reset(seed=seed)[1]["scene_index"]] + [env.reset()[1]["scene_index"] for _ in range(3)]
        assert a == b
        picks += a
    assert len(set(picks)) > 2
    check_env(FiMGridEnv(dataset=scenes, grid=SMALL, horizon=4), skip_render_check=True)
    env = FiMGridEnv(dataset=scenes, grid=SMALL)
    _, info = env.reset(seed=0, options={"scene_index": 4, "target": "a1"})
    assert info["scene_index"] == 4 and info["track_id"] == "a1" and env.scene is scenes[4]
    _, info = env.reset(options={"scene": straight_scene(seed=9)})
    assert info["scene_index"] is None


def test_dataset_from_a_folder(tmp_path):
    from fim_env.scenes.scene_io import save_scene_npz

    for k in range(3):
        save_scene_npz(replace(straight_scene(seed=k), scenario_id=f"s{k}"), tmp_path / f"s{k}.npz")
    env = FiMGridEnv(dataset=tmp_path, grid=SMALL)
    ids = {env.reset(seed=s, options={"scene_index": s % 3})[1]["scene_id"] for s in range(3)}
    assert ids == {"s0", "s1", "s2"}


def test_invalid_moves_are_flagged_and_stay():
    env = FiMGridEnv(straight_scene(), grid=GridSpec(6, 6, 2.0, agent_cell=(0, 0)), horizon=5)
    env.reset(seed=0)
    _, r, _, _, info = env.step(1)  # (-1, -1): off the grid
    assert info["invalid_move"] and info["cell"] == (0, 0) and np.isclose(r, env.reward_map[0, 0])
    blocked = np.zeros(SMALL.shape, bool)
    i0, j0 = SMALL.agent_cell
    blocked[i0 + 1, j0] = True
    env = small_env(blocked=blocked)
    env.reset(seed=0)
    _, _, _, _, info = env.step(7)  # (+1, 0): blocked
    assert info["invalid_move"] and info["cell"] == (i0, j0)
    _, _, _, _, info = env.step(8)
    assert not info["invalid_move"] and info["cell"] == (i0 + 1, j0 + 1)


def test_truncation_at_horizon():
    env = small_env(horizon=5)
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_goal_termination():
    env = small_env(horizon=30, terminate_at_goal=True)
    env.reset(seed=0)
    demo, n = env.demo_cells, env.demo_length
    assert n > 0
    for t, a in enumerate(actions_between(demo[: n + 1])):
        _, _, terminated, truncated, _ = env.step(a)
        assert terminated == (t == n - 1) and not truncated
    i0, j0 = SMALL.agent_cell
    env = small_env(goal_cells=[(i0 + 1, j0)])
    env.reset(seed=0)
    assert env.step(7)[2]
    assert env.tabular().terminal.sum() == 1


def test_optimal_return_with_a_goal_equals_brute_force():
    import itertools

    i0, j0 = SMALL.agent_cell
    reward = np.zeros(SMALL.shape, np.float32)
    reward[i0 + 1, j0] = 5.0  # the goal: worth entering, but it ends the episode
    reward[i0, j0 + 1] = 2.0  # worth visiting repeatedly
    env = small_env(horizon=3, reward=reward, goal_cells=[(i0 + 1, j0)], observation="cell")
    best = -np.inf
    for actions in itertools.product(range(9), repeat=3):
        env.reset()
        total = 0.0
        for a in actions:
            _, r, terminated, truncated, _ = env.step(a)
            total += r
            if terminated or truncated:
                break
        best = max(best, total)
    # best: step onto the 2-cell, stay on it, then end on the goal (2 + 2 + 5); never the goal first (5)
    assert np.isclose(env.optimal_return(), best) and np.isclose(best, 9.0)


def test_block_offroad_blocks_offroad_cells_but_not_the_start():
    env = FiMGridEnv(straight_scene(), block_offroad=True)
    off = env.features[env.feature_names.index("offroad")] > 0.5
    off[env.start_cell] = False
    assert np.array_equal(~env.valid, off) and env.valid[env.start_cell]


# ---------------------------------------------------------------------- rendering
def test_render_rgb_array():
    env = small_env(render_mode="rgb_array", cell_pixels=6)
    env.reset(seed=0)
    env.step(7)
    ro = fim_irl.sample_rollouts(env.soft_policy(), num_samples=4, generator=torch.Generator().manual_seed(0))
    env.set_overlay(grts=ro.cells[0])
    frame = env.render()
    assert frame.shape == (60, 48, 3) and frame.dtype == np.uint8
    # the current cell (i0 + 1, j0) is drawn magenta at row (H - 1 - i) and column (W - 1 - j)
    i, j = env.cell
    block = frame[(10 - 1 - i) * 6 : (10 - i) * 6, (8 - 1 - j) * 6 : (8 - j) * 6]
    assert (block == [255, 0, 255]).all(axis=-1).any()


def test_render_human_headless_is_graceful(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = small_env(render_mode="human")
    env.reset(seed=0)
    env.step(0)
    assert env.render() is None
    env.close()


# ---------------------------------------------------------------------- bad input
def test_action_outside_the_space():
    env = small_env()
    env.reset(seed=0)
    for bad in (9, -1, 1.5, True, "a"):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    env.step(np.int64(3))
    env.step(np.array(2))
    wrapped = gym.make("FiM-Grid-v0", grid=SMALL)
    wrapped.reset(seed=0)
    with pytest.raises((ValueError, AssertionError)):
        wrapped.step(42)


def test_unknown_target():
    with pytest.raises(FiMDataError, match="nobody"):
        small_env(target="nobody")
    env = small_env()
    with pytest.raises(FiMDataError):
        env.reset(options={"target": "nobody"})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"bogus": 1})


@pytest.mark.parametrize(
    "reward",
    [
        np.zeros((3, 3)),
        np.full(SMALL.shape, np.nan),
        lambda scene, target: np.zeros((4, 4)),
        lambda scene, target: np.full(SMALL.shape, np.inf),
        np.full(SMALL.shape, 1e39),  # finite, but inf as the float32 map the env steps on
        lambda scene, target: np.full(SMALL.shape, -1e39),
    ],
)
def test_bad_reward_maps(reward):
    with pytest.raises(ValueError, match="reward"):
        small_env(reward=reward)


def test_reward_sources():
    r = np.random.default_rng(0).normal(size=SMALL.shape).astype(np.float32)

    class Model:
        def reward_map(self, scene, target):
            return torch.as_tensor(r)[None]  # [1, H, W] tensors are accepted too

    for source in (r, lambda scene, target: r, Model()):
        assert np.array_equal(small_env(reward=source).reward_map, r)


def test_scene_without_lanes():
    scene = replace(straight_scene(), map=SceneMap())
    with pytest.raises(FiMDataError, match="map.lanes"):
        FiMGridEnv(scene, grid=SMALL)
    env = FiMGridEnv(scene, grid=SMALL, reward=np.zeros(SMALL.shape, np.float32))  # an array reward needs no map
    obs, _ = env.reset(seed=0)
    assert np.isfinite(obs["window"]).all()


def test_other_bad_arguments():
    with pytest.raises(ValueError, match="observation"):
        small_env(observation="pixels")
    with pytest.raises(ValueError, match="window_size"):
        small_env(window_size=4)
    with pytest.raises(ValueError, match="horizon"):
        small_env(horizon=0)
    with pytest.raises(ValueError, match="blocked"):
        small_env(blocked=np.zeros((2, 2), bool))
    with pytest.raises(ValueError, match="goal_cells"):
        small_env(goal_cells=[(99, 0)])
    with pytest.raises(ValueError, match="render_mode"):
        small_env(render_mode="ansi")
    with pytest.raises(ValueError, match="scene_index"):
        small_env().reset(options={"scene_index": 0})


def test_demo_equals_build_sample_demo_for_a_moving_target():
    from fim_env.sample import SampleConfig, build_sample

    scene = straight_scene(heading=0.4, speed=12.0)
    env = FiMGridEnv(scene, target=1, horizon=30, demo_future_steps=30)
    sample = build_sample(scene, 1, SampleConfig())
    assert env.demo_length > 10
    assert np.array_equal(env.demo_cells, sample.demo_path.astype(np.int64))
    assert env.demo_length == int(sample.demo_length)
