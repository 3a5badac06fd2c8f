from dataclasses import replace

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test
from scene_factory import straight_scene

from fim_env.envs.grid_env import FiMGridEnv
from fim_env.envs.multi_agent import FiMMultiAgentEnv, env, parallel_env
from fim_env.envs.shared_frame import resample_map
from fim_env.errors import FiMDataError
from fim_env.grid import GridSpec
from fim_env.rewards import GridFrame
from fim_irl import MOVES_8, step_cells

AGENT = GridSpec(12, 10, 2.0)
SHARED = GridSpec(24, 24, 2.0, agent_cell=(12, 12))
pytestmark = pytest.mark.filterwarnings("ignore:Observation is not a NumPy array", "ignore:Observation space for")


def small(scene=None, **kwargs):
    kwargs.setdefault("agent_grid", AGENT)
    kwargs.setdefault("grid", SHARED)
    kwargs.setdefault("horizon", 6)
    return parallel_env(straight_scene(num_agents=4) if scene is None else scene, **kwargs)


def lined_up(offsets, *, heading=0.0):
    """Agents on one lane at ``offsets`` metres ahead of agent 0 (all with the same heading)."""
    scene = straight_scene(num_agents=len(offsets), heading=heading)
    c, s = np.cos(heading), np.sin(heading)
    pos = scene.positions[:1] + np.asarray(offsets, float)[:, None, None] * np.array([c, s])
    return replace(scene, positions=pos)


def random_actions(par, rng):
    return {a: int(rng.integers(par.action_space(a).n)) for a in par.agents}


# ---------------------------------------------------------------------- PettingZoo checks
@pytest.mark.parametrize("observation", ["dict", "window", "cell"])
def test_parallel_api(observation):
    parallel_api_test(small(observation=observation), num_cycles=10)


def test_aec_api():
    aec = env(straight_scene(num_agents=3), agent_grid=AGENT, grid=SHARED, horizon=5)
    api_test(aec, num_cycles=20)
    assert aec.unwrapped.metadata["name"] == "fim_multi_agent_v0"


def test_dataset_api_and_spaces_are_cached():
    scenes = [straight_scene(num_agents=n, seed=n) for n in (2, 3, 4)]
    par = parallel_env(dataset=scenes, agent_grid=AGENT, grid=SHARED, horizon=4, max_agents=4)
    assert par.possible_agents == [f"agent_{k}" for k in range(4)]
    for a in par.possible_agents:
        assert par.observation_space(a) is par.observation_space(a)
        assert par.action_space(a) is par.action_space(a)
    with pytest.warns(UserWarning):  # fewer agents than slots: PettingZoo warns, nothing else
        parallel_api_test(par, num_cycles=6)


# ---------------------------------------------------------------------- determinism
def run(seed, steps=40):
    scenes = [straight_scene(num_agents=5, seed=k) for k in range(6)]
    par = parallel_env(dataset=scenes, agent_grid=AGENT, grid=SHARED, horizon=5, max_agents=3, pick="random")
    rng = np.random.default_rng(123)
    log = []
    obs, infos = par.reset(seed=seed)
    log.append((obs, infos))
    for _ in range(steps):
        if not par.agents:
            obs, infos = par.reset()
            log.append((obs, infos))
        log.append(par.step(random_actions(par, rng)))
    return log


def same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b, equal_nan=True)
    if isinstance(a, float) and np.isnan(a):
        return isinstance(b, float) and np.isnan(b)
    return a == b


def test_multi_step_same_seed_determinism():
    a, b = run(7), run(7)
    assert len(a) > 40 and same(a, b)
    assert not same(a, run(8))
    starts = {tuple((i["scene_index"], i["track_id"]) for i in run(s)[0][1].values()) for s in range(6)}
    assert len(starts) > 2  # the scene and the random agent subset follow the seed


# ---------------------------------------------------------------------- dynamics
def test_step_dynamics_equal_step_cells():
    blocked = np.zeros(SHARED.shape, bool)
    blocked[10:14, 8:10] = True
    par = small(blocked=blocked, collision_penalty=0.0, horizon=12)
    par.reset(seed=0)
    rng = np.random.default_rng(0)
    lay = par.layout
    for _ in range(12):
        live = list(par.agents)
        idx = [par.slot(a) for a in live]
        before = np.stack([par.path(a)[-1] for a in live])
        actions = random_actions(par, rng)
        _, rewards, _, _, infos = par.step(actions)
        want, bad = step_cells(
            before, np.array([actions[a] for a in live]), shape=SHARED.shape, valid=lay.valid[idx], moves=MOVES_8
        )
        got = np.array([infos[a]["cell"] for a in live])
        assert np.array_equal(got, want)
        assert [infos[a]["invalid_move"] for a in live] == bad.tolist()
        for m, a in enumerate(live):
            assert rewards[a] == pytest.approx(float(lay.reward[idx[m]][tuple(want[m])]))
    assert not par.agents  # all truncated at the horizon


def collide(offsets, actions, **kwargs):
    reward = np.zeros(AGENT.shape, np.float32)
    par = parallel_env(lined_up(offsets), agents="all_valid", frame="focal", grid=SHARED, agent_grid=AGENT,
                       reward=reward, **kwargs)  # fmt: skip
    par.reset(seed=0)
    _, rewards, _, _, infos = par.step(dict(zip(par.agents, actions, strict=True)))
    return rewards, infos


def test_collision_penalty_exactly_when_two_agents_enter_one_cell():
    up, down, stay, left = 7, 2, 0, 5  # (+1, 0), (-1, 0), (0, 0), (0, +1)
    rewards, infos = collide([0.0, 4.0], [up, down], collision_penalty=2.5)  # both enter the cell between them
    assert rewards == {"agent_0": -2.5, "agent_1": -2.5}
    assert infos["agent_0"]["collided_with"] == ["agent_1"] and infos["agent_1"]["collision"]
    rewards, _ = collide([0.0, 4.0], [up, stay], collision_penalty=2.5)  # different cells
    assert rewards == {"agent_0": 0.0, "agent_1": 0.0}
    rewards, _ = collide([0.0, 2.0], [up, stay], collision_penalty=2.5)  # agent 0 enters agent 1's cell
    assert rewards == {"agent_0": -2.5, "agent_1": -2.5}
    rewards, _ = collide([0.0, 2.0], [up, down], collision_penalty=1.0)  # a swap
    assert rewards == {"agent_0": -1.0, "agent_1": -1.0}
    rewards, _ = collide([0.0, 2.0], [up, down], collision_penalty=1.0, swap_collisions=False)
    assert rewards == {"agent_0": 0.0, "agent_1": 0.0}
    rewards, _ = collide([0.0, 2.0, 8.0], [left, left, up], collision_penalty=1.0)  # parallel moves: none
    assert set(rewards.values()) == {0.0}
    rewards, _ = collide([0.0, 4.0, 8.0], [up, down, down], collision_penalty=1.0)  # once per step each
    assert rewards == {"agent_0": -1.0, "agent_1": -1.0, "agent_2": 0.0}


def test_goal_terminates_one_agent_and_it_leaves():
    i0, j0 = AGENT.agent_cell
    par = parallel_env(lined_up([0.0, 8.0]), agents="all_valid", frame="focal", grid=AGENT, agent_grid=AGENT,
                       goal_cells=[(i0 + 1, j0)], horizon=4)  # fmt: skip
    par.reset(seed=0)
    _, _, terms, truncs, infos = par.step({"agent_0": 7, "agent_1": 0})
    assert terms == {"agent_0": True, "agent_1": False} and not any(truncs.values())
    assert par.agents == ["agent_1"] and np.isfinite(infos["agent_0"]["ade"])
    with pytest.raises(ValueError, match="finished"):
        par.step({"agent_0": 0, "agent_1": 0})


# ---------------------------------------------------------------------- reward maps in the shared frame
def test_focal_frame_map_equals_single_agent_map():
    scene = straight_scene(num_agents=3, heading=0.7)
    par = parallel_env(scene, frame="focal", agent_grid=AGENT, horizon=5)
    single = FiMGridEnv(scene, grid=AGENT, horizon=5)
    assert par.grid == AGENT
    assert np.array_equal(par.reward_maps["agent_0"], single.reward_map)
    assert np.array_equal(par.layout.start[0], single.start_cell)
    assert par.tabular("agent_0").optimal_return() == pytest.approx(single.optimal_return())


@pytest.mark.parametrize("interpolation", ["bilinear", "nearest"])
def test_shifted_agent_map_agrees_with_its_single_agent_map(interpolation):
    scene = lined_up([0.0, 6.0], heading=-0.4)  # agent 1 three cells ahead of agent 0, same heading
    par = parallel_env(scene, agents="all_valid", frame="focal", grid=AGENT, agent_grid=AGENT,
                       interpolation=interpolation, horizon=5)  # fmt: skip
    own = FiMGridEnv(scene, target=1, grid=AGENT).reward_map
    shared = par.reward_maps["agent_1"]
    assert np.array_equal(shared[3:], own[:-3])  # shared cell (i, j) is agent 1's cell (i - 3, j)
    assert np.all(shared[:3] == own.min())  # outside agent 1's grid: the fill value
    assert tuple(par.layout.start[1]) == (AGENT.agent_cell[0] + 3, AGENT.agent_cell[1])


def test_rotated_shared_frame_is_a_cell_permutation():
    grid = GridSpec(16, 16, 2.0, agent_cell=(8, 8))
    scene = straight_scene(num_agents=1, heading=0.3)
    f = GridFrame(scene.positions[0, scene.current_index], 0.3 + np.pi / 2)
    par = parallel_env(scene, frame=f, grid=grid, agent_grid=grid, outside_reward=-7.0)
    own = FiMGridEnv(scene, grid=grid).reward_map
    shared = par.reward_maps["agent_0"]
    for i in range(16):
        for j in range(16):
            a, b = 8 - (j - 8), 8 + (i - 8)  # shared +x is the agent's +y
            want = own[a, b] if 0 <= a < 16 and 0 <= b < 16 else -7.0
            assert shared[i, j] == want


def test_resample_bilinear_half_cell_shift():
    grid = GridSpec(4, 3, 1.0, agent_cell=(0, 0))
    values = np.arange(12, dtype=float).reshape(4, 3)
    src = GridFrame(np.zeros(2), 0.0)
    dst = GridFrame(np.array([0.5, 0.0]), 0.0)
    out = resample_map(values, src_grid=grid, src_frame=src, dst_grid=grid, dst_frame=dst, fill=-1.0)
    assert np.allclose(out[:3], (values[:3] + values[1:]) / 2) and np.all(out[3] == -1.0)
    near = resample_map(values, src_grid=grid, src_frame=src, dst_grid=grid, dst_frame=dst, method="nearest")
    assert np.array_equal(near[:3], values[1:])


def test_maxent_batch_and_render():
    par = small(render_mode="rgb_array", cell_pixels=4)
    par.reset(seed=0)
    res = par.soft_policy()
    assert res.log_z.shape == (4,)
    assert par.state_space.contains(par.state()) and par.state()[:, 2].tolist() == [1, 1, 1, 1]
    par.step(random_actions(par, np.random.default_rng(0)))
    frame = par.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
    i, j = par.path("agent_1")[-1]
    block = frame[(24 - 1 - i) * 4 : (24 - i) * 4, (24 - 1 - j) * 4 : (24 - j) * 4]
    assert (block == [255, 0, 255]).all(axis=-1).any()  # agent_1's colour on its current cell


def test_observation_window_sees_other_agents():
    par = parallel_env(lined_up([0.0, 4.0]), agents="all_valid", frame="focal", grid=SHARED, agent_grid=AGENT,
                       observation="window", window_size=5)  # fmt: skip
    obs, _ = par.reset(seed=0)
    assert obs["agent_0"][3, 4, 2] == 1.0 and obs["agent_1"][3, 0, 2] == 1.0  # two cells ahead / behind
    assert par.observation_space("agent_0").contains(obs["agent_0"])


# ---------------------------------------------------------------------- real scenes
def test_shared_av2_scene(shared_data):
    paths = sorted((shared_data / "argoverse2" / "forecasting_scenarios").glob("*/scenario_*.parquet"))
    if not paths:
        pytest.skip("no AV2 sample")
    par = parallel_env(paths[0], agents="all_valid", max_agents=5, horizon=8, render_mode="rgb_array")
    assert len(par.possible_agents) == 5
    parallel_api_test(par, num_cycles=8)
    par.reset(seed=0)
    assert all(np.isfinite(m).all() for m in par.reward_maps.values())
    assert len({par.track_id(a) for a in par.agents}) == 5 and par.render().ndim == 3


def test_nuscenes_window_with_several_agents(shared_data):
    from fim_env.scenes import load_scenarionet, nuscenes_prediction_targets, nuscenes_windows

    paths = sorted((shared_data / "nuscenes_scenarionet").glob("*/*.pkl"))
    if not paths:
        pytest.skip("no nuScenes sample")
    window = nuscenes_windows(load_scenarionet(paths[0]))[0]
    targets = [str(window.track_ids[i]) for i in nuscenes_prediction_targets(window)[:4]]
    assert len(targets) >= 2
    par = parallel_env(window, agents=targets, max_agents=4, grid=GridSpec(64, 64, 2.0, (32, 32)), horizon=6)
    obs, infos = par.reset(seed=0)
    assert [infos[a]["track_id"] for a in par.agents] == targets
    while par.agents:
        *_, infos = par.step(random_actions(par, np.random.default_rng(1)))
    assert all(np.isfinite(i["ade"]) for i in infos.values())


# ---------------------------------------------------------------------- bad input
def test_bad_input_errors():
    with pytest.raises(FiMDataError, match="nobody"):
        small(agents=["a0", "nobody"])
    with pytest.raises(ValueError, match="twice"):
        small(agents=["a0", "a0"])
    with pytest.raises(ValueError, match="reward"):
        small(reward=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="reward"):
        small(reward=lambda scene, target: np.full(AGENT.shape, np.nan))
    with pytest.raises(ValueError, match="outside the shared"):
        small(agents=["a0", "a1"], grid=GridSpec(2, 2, 2.0))
    with pytest.raises(ValueError, match="frame"):
        small(frame="sideways")
    with pytest.raises(ValueError, match="agents"):
        small(agents="everyone")
    par = small()
    par.reset(seed=0)
    acts = dict.fromkeys(par.agents, 0)
    for bad in (9, -1, 1.5, True):
        with pytest.raises(ValueError, match="action"):
            par.step({**acts, "agent_1": bad})
    with pytest.raises(ValueError, match="unknown agents"):
        par.step({**acts, "agent_9": 0})
    with pytest.raises(ValueError, match="no action"):
        par.step({"agent_0": 0})
    with pytest.raises(ValueError, match="unknown agent"):
        par.observation_space("agent_9")
    assert isinstance(par, FiMMultiAgentEnv)
