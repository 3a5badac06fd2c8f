"""Closed-loop sanity in highway-env (fim_env.closed_loop, fim_predictor.online, benchmarks/closed_loop.py)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from test_model_support import tiny_config

from fim_env.closed_loop import (
    Forecast,
    LiveSimulation,
    OnlineConfig,
    ReplayPredictor,
    SceneRewardConfig,
    SceneRewardWrapper,
    TrackerConfig,
    TrafficConfig,
    check_timing,
    follower_class,
    reached_cell_bonus,
    run_online_prediction,
    run_traffic,
    summarise_traffic,
)
from fim_env.grid import GridSpec
from fim_env.scenes import HighwayConfig, generate_scenes
from fim_predictor.checkpoint import Checkpoint, save_checkpoint
from fim_predictor.model.fim import FiMModel
from fim_predictor.online import ConstantVelocityPredictor, FiMPredictor, summarise_online

pytest.importorskip("highway_env")

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "closed_loop.py"
# A tiny model predicts 10 steps of history / 8 of future at 10 Hz; the simulation matches it.
SIM = HighwayConfig(env_id="merge-v0", episode_seconds=4.0, history_seconds=1.0, future_seconds=0.8)
TASK_CONFIG = {"simulation_frequency": 10, "policy_frequency": 1, "duration": 3, "vehicles_count": 5}


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def tiny_fim() -> FiMPredictor:
    torch.manual_seed(0)
    return FiMPredictor(FiMModel(tiny_config()), source="tiny test model", seed=0)


def tiny_checkpoint(path: Path, **changes: object) -> Path:
    torch.manual_seed(0)
    model = FiMModel(tiny_config(**changes))
    return save_checkpoint(path, Checkpoint(config=model.config, model_state=model.state_dict()))


def make_task(source, weight: float = 0.1):
    import gymnasium as gym
    import highway_env  # noqa: F401

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("highway-fast-v0", config=dict(TASK_CONFIG))
    return SceneRewardWrapper(env, source, SceneRewardConfig(weight=weight, history_seconds=1.0, future_seconds=0.8))


class Spy:
    """Wraps a predictor and remembers what it was shown."""

    def __init__(self, inner):
        self.inner = inner
        self.name, self.source, self.frame_rate = inner.name, inner.source, inner.frame_rate
        self.frame_rate_from, self.history_steps, self.future_steps = "test", inner.history_steps, inner.future_steps
        self.calls: list[tuple[int, int, int]] = []

    def predict(self, scene, targets):
        self.calls.append((scene.metadata["record_step"], scene.num_steps, scene.current_index))
        return self.inner.predict(scene, targets)


class Stop:
    """Predicts that every vehicle stops where it is now."""

    name, source, frame_rate, frame_rate_from, history_steps, future_steps = "stop", "stop", 10.0, "test", 10, 8

    def predict(self, scene, targets):
        here = scene.positions[list(targets), scene.current_index]  # [N, 2]
        traj = np.repeat(here[:, None, None], self.future_steps, axis=2)  # [N, 1, Tf, 2]
        return Forecast(traj, np.ones((len(targets), 1)))


# ------------------------------------------------------------------------------------------- live recording
def test_live_recording_is_the_generators_recording():
    config = HighwayConfig(env_id="merge-v0", episode_seconds=4.0, history_seconds=1.0, future_seconds=1.0)
    scene = next(iter(generate_scenes(config, seed=3, num_episodes=1)))
    start, stop = scene.metadata["episode_steps"]
    with LiveSimulation(config, seed=3, episode=0) as sim:
        while sim.step < stop - 1:
            sim.advance()
        tracks = scene.track_ids.astype(int)
        valid = sim.recorder.valid(tracks, slice(start, stop))
        np.testing.assert_array_equal(valid, scene.valid)
        np.testing.assert_allclose(sim.recorder.positions(tracks, slice(start, stop))[valid], scene.positions[valid])
        live, live_tracks = sim.recorder.scene(config.history_steps, [int(tracks[scene.focal_index])])
    assert live.num_steps == config.history_steps and live.current_index == config.history_steps - 1
    assert live.map.lanes and live.frame_rate == 10.0


# ------------------------------------------------------------------------------------------- part 1
def test_online_predictions_are_scored_only_after_their_future_happened(tiny_fim):
    spy_fim, spy_cv = Spy(tiny_fim), Spy(ConstantVelocityPredictor.like(tiny_fim))
    ep = run_online_prediction(SIM, {"fim": spy_fim, "cv": spy_cv}, seed=1, online=OnlineConfig(radius=80.0))
    assert ep.moments == 3 and len(ep.records) > 0
    # the predictors were shown history only, at the same moments
    assert spy_fim.calls == spy_cv.calls
    assert all(n == SIM.history_steps and cur == n - 1 for _, n, cur in spy_fim.calls)
    made = {c[0] for c in spy_fim.calls}
    by_name = {name: [r for r in ep.records if r.predictor == name] for name in ("fim", "cv")}
    assert [(r.track, r.made_step) for r in by_name["fim"]] == [(r.track, r.made_step) for r in by_name["cv"]]
    with LiveSimulation(SIM, seed=1) as replay:  # the same seed replays the same episode
        while replay.step < replay.last_step:
            replay.advance()
        for r in ep.records:
            assert r.made_step in made and r.scored_step == r.made_step + SIM.future_steps
            truth = replay.recorder.positions([r.track], slice(r.made_step + 1, r.scored_step + 1))[0]
            np.testing.assert_allclose(r.truth, truth)
            assert r.trajectories.shape[-2:] == (SIM.future_steps, 2)
    scores = summarise_online(ep.records)["merge-v0"]
    assert scores["fim"].count == scores["cv"].count == len(by_name["fim"])
    assert np.isfinite(scores["fim"].brier_min_fde) and scores["cv"].brier == 0.0


def test_online_prediction_is_deterministic_per_seed(tiny_fim):
    a = run_online_prediction(SIM, {"fim": tiny_fim}, seed=2)
    b = run_online_prediction(SIM, {"fim": tiny_fim}, seed=2)
    assert len(a.records) == len(b.records) > 0
    for x, y in zip(a.records, b.records, strict=True):
        assert (x.track, x.made_step) == (y.track, y.made_step)
        np.testing.assert_array_equal(x.trajectories, y.trajectories)
        np.testing.assert_array_equal(x.truth, y.truth)


# ------------------------------------------------------------------------------------------- timing errors
def test_checkpoint_for_another_horizon_is_refused_naming_file_and_field(tmp_path):
    fim = FiMPredictor.from_checkpoint(tiny_checkpoint(tmp_path / "tiny_h10_f8.pt"))
    default = HighwayConfig(env_id="merge-v0")  # 2 s history, 3 s future
    with pytest.raises(ValueError, match=r"tiny_h10_f8\.pt.*history_steps.*expects 20.*has 10"):
        run_online_prediction(default, {"fim": fim}, seed=0)
    longer = HighwayConfig(env_id="merge-v0", history_seconds=1.0, future_seconds=3.0)
    with pytest.raises(ValueError, match=r"tiny_h10_f8\.pt.*future_steps.*expects 30.*has 8"):
        run_traffic(longer, fim, seed=0)


def test_checkpoint_for_another_frame_rate_is_refused(tmp_path):
    fim = FiMPredictor.from_checkpoint(tiny_checkpoint(tmp_path / "tiny_2hz.pt", data_preset="nuscenes"))
    assert fim.frame_rate == 2.0
    with pytest.raises(ValueError, match=r"tiny_2hz\.pt.*frame_rate.*data_preset 'nuscenes'.*10 Hz.*2 Hz"):
        run_online_prediction(SIM, {"fim": fim}, seed=0)
    with pytest.raises(ValueError, match=r"tiny_2hz\.pt.*frame_rate"):
        make_task(fim)
    explicit = FiMPredictor(FiMModel(tiny_config()), source="x.pt", frame_rate=5.0)
    with pytest.raises(ValueError, match=r"x\.pt.*frame_rate.*frame_rate argument.*5 Hz"):
        check_timing(explicit, frame_rate=10.0, history_steps=10, future_steps=8)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: OnlineConfig(radius=-1.0), "radius"),
        (lambda: OnlineConfig(every_seconds=0.0), "every_seconds"),
        (lambda: TrafficConfig(num_replaced=0), "num_replaced"),
        (lambda: TrackerConfig(min_lookahead=0.0), "min_lookahead"),
        (lambda: SceneRewardConfig(weight=-0.1), "weight"),
        (lambda: LiveSimulation(SIM, seed=-1), "seed"),
        (lambda: run_online_prediction(SIM, {}, seed=0), "predictors"),
        (lambda: run_online_prediction(SIM, {"x": object()}, seed=0), "predictors"),
        (lambda: FiMPredictor(FiMModel(tiny_config()), frame_rate=-1.0), "frame_rate"),
    ],
)
def test_bad_arguments_raise_value_errors_naming_them(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_task_with_a_simulation_rate_that_is_not_a_multiple_is_refused():
    import gymnasium as gym
    import highway_env  # noqa: F401

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("highway-fast-v0", config={**TASK_CONFIG, "simulation_frequency": 15})
    with pytest.raises(ValueError, match="simulation_frequency"):
        SceneRewardWrapper(env, None)


# ------------------------------------------------------------------------------------------- part 2
def test_replaced_vehicles_are_driven_by_the_predictor():
    config = HighwayConfig(env_id="merge-v0", episode_seconds=5.0, history_seconds=1.0, future_seconds=0.8)
    driven = run_traffic(config, Stop(), seed=0, traffic=TrafficConfig(num_replaced=2))
    paired = run_traffic(config, None, seed=0, traffic=TrafficConfig(num_replaced=2))
    chosen = [v for v in driven.vehicles if v.chosen]
    same = [v for v in paired.vehicles if v.chosen]
    assert [v.track for v in chosen] == [v.track for v in same] and len(chosen) == 2
    assert all(v.driver == "predictor" and v.plans >= 3 for v in chosen)
    assert all(v.driver == "idm" and v.plans == 0 for v in same + [v for v in driven.vehicles if not v.chosen])
    # told to stop, they brake: far slower and shorter than the same vehicles under IDM
    for a, b in zip(chosen, same, strict=True):
        assert a.distance < 0.7 * b.distance and a.mean_speed < 0.7 * b.mean_speed


def test_tracker_reproduces_the_idm_run_when_given_its_future():
    config = HighwayConfig(env_id="merge-v0", episode_seconds=5.0, history_seconds=1.0, future_seconds=0.8)
    driven = run_traffic(config, ReplayPredictor.record(config, seed=0), seed=0)
    paired = run_traffic(config, None, seed=0)
    assert any(v.driver == "predictor" for v in driven.vehicles)
    for a, b in zip(driven.vehicles, paired.vehicles, strict=True):
        assert a.track == b.track and not (a.crashed or a.offroad)
        assert a.distance == pytest.approx(b.distance, rel=0.03)


def test_traffic_with_a_fim_model_is_deterministic(tiny_fim):
    a = run_traffic(SIM, tiny_fim, seed=4)
    b = run_traffic(SIM, tiny_fim, seed=4)
    assert a == b
    assert any(v.driver == "predictor" for v in a.vehicles)
    assert isinstance(follower_class()(None, np.zeros(2)), follower_class())
    s = summarise_traffic([v for v in a.vehicles if v.chosen])
    assert s.vehicles == 3 and 0.0 <= s.collision_rate <= 1.0 and s.progress > 0


# ------------------------------------------------------------------------------------------- part 3
def test_reached_cell_bonus():
    grid = GridSpec(8, 8, 2.0, agent_cell=(2, 4))
    rmap = np.tile(np.arange(8.0)[:, None], (1, 8))  # rises forward
    z = (6.0 - rmap.mean()) / rmap.std()
    assert reached_cell_bonus(rmap, grid, np.zeros(2), 0.0, np.array([8.0, 0.0]), 3.0) == pytest.approx(z)
    # the same point seen from a pose rotated by 90 degrees lies to the agent's right
    right = reached_cell_bonus(rmap, grid, np.zeros(2), np.pi / 2, np.array([2.0, 0.0]), 3.0)
    assert right == pytest.approx((2.0 - rmap.mean()) / rmap.std())
    assert reached_cell_bonus(rmap, grid, np.zeros(2), 0.0, np.array([100.0, 0.0]), 3.0) == -3.0
    assert reached_cell_bonus(np.ones((8, 8)), grid, np.zeros(2), 0.0, np.array([4.0, 0.0]), 3.0) == 0.0


class ForwardMap:
    """A reward source whose map rises (or falls) along +x."""

    source, frame_rate, frame_rate_from, history_steps, future_steps = "forward", 10.0, "test", 10, 8
    grid = GridSpec(32, 32, 2.0)

    def __init__(self, sign: float):
        self.sign = sign

    def reward_map(self, scene, target):
        return self.sign * np.tile(np.arange(32.0)[:, None], (1, 32))


def episode_rewards(env, seed: int = 0, action: int = 1):
    env.reset(seed=seed)
    rewards, defaults, bonuses, done = [], [], [], False
    while not done:
        _, r, te, tr, info = env.step(action)
        rewards.append(r)
        defaults.append(info["default_reward"])
        bonuses.append(info["fim_bonus"])
        done = te or tr
    return np.array(rewards), np.array(defaults), np.array(bonuses)


def test_reward_bonus_changes_the_reward_and_nothing_else(tiny_fim):
    plain = episode_rewards(make_task(None))
    up = episode_rewards(make_task(ForwardMap(1.0)))
    down = episode_rewards(make_task(ForwardMap(-1.0)))
    fim = episode_rewards(make_task(tiny_fim))
    np.testing.assert_array_equal(plain[2], 0.0)
    for rewards, defaults, bonuses in (up, down, fim):
        np.testing.assert_allclose(defaults, plain[1])  # the same traffic and ego motion in every arm
        np.testing.assert_allclose(rewards, defaults + bonuses)
    assert (up[2] > 0).all() and np.allclose(down[2], -up[2])  # driving forward gains on a forward-rising map
    assert np.abs(up[2]).max() <= 0.1 * 3.0 + 1e-12
    assert np.abs(fim[2]).max() > 0 and not np.allclose(fim[0], plain[0])
    again = episode_rewards(make_task(tiny_fim))
    np.testing.assert_array_equal(again[0], fim[0])


# ------------------------------------------------------------------------------------------- the study
def load_benchmark():
    if "closed_loop_bench" in sys.modules:
        return sys.modules["closed_loop_bench"]
    spec = importlib.util.spec_from_file_location("closed_loop_bench", BENCH)
    bench = importlib.util.module_from_spec(spec)
    sys.modules["closed_loop_bench"] = bench
    spec.loader.exec_module(bench)
    return bench


def test_study_runs_one_short_episode_of_each_part(tiny_fim):
    pytest.importorskip("stable_baselines3")
    bench = load_benchmark()
    budget = bench.Budget(
        env_ids=("merge-v0",),
        online_episodes=1,
        online_episode_seconds=4.0,
        traffic_seeds=(0,),
        traffic_episode_seconds=4.0,
        ppo_env_config=dict(TASK_CONFIG),
        ppo_timesteps=16,
        ppo_n_steps=16,
        ppo_eval_seeds=(7,),
    )
    results = bench.run([1, 2, 3], budget, tiny_fim, ConstantVelocityPredictor.like(tiny_fim))
    assert results["online"]["merge-v0"]["fim"]["count"] == results["online"]["merge-v0"]["cv"]["count"] > 0
    assert results["traffic"]["merge-v0"]["fim (chosen)"]["vehicles"] == 3
    assert results["traffic"]["merge-v0"]["replay (same chosen, true future)"]["vehicles"] == 3
    arms = results["ppo"]
    assert arms["default reward"]["timesteps"] == arms["default + FiM bonus"]["timesteps"] == 16
    assert arms["default + FiM bonus"]["summary"]["bonus_return"] != 0.0
    meta = {"checkpoint": "tiny", "machine": "test", "date": "today", "wall_s": 1.0}
    text = bench.report(results, budget, meta)
    assert "| merge-v0 |" in text and "16 timesteps per arm" in text


def test_closed_loop_does_not_import_the_predictor():
    code = "import sys, fim_env.closed_loop; print(any(m.startswith('fim_predictor') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_replay_holds_a_vehicle_that_left_the_recording():
    from types import SimpleNamespace

    t = np.arange(20.0)
    positions = np.stack([np.stack([t, 0 * t], -1), np.stack([2 * t, 1 + 0 * t], -1)])  # [2, 20, 2]
    valid = np.ones((2, 20), bool)
    valid[1, 6:] = False  # track 1 left the recording after step 5
    replay = ReplayPredictor(positions, valid, frame_rate=10.0, history_steps=3, future_steps=4)
    scene = SimpleNamespace(metadata={"record_step": 8}, track_ids=np.array(["0", "1"]))
    forecast = replay.predict(scene, [0, 1])
    np.testing.assert_array_equal(forecast.trajectories[0, 0, :, 0], [9.0, 10.0, 11.0, 12.0])
    np.testing.assert_array_equal(forecast.trajectories[1, 0], np.tile([10.0, 1.0], (4, 1)))
    scene.metadata["record_step"] = 4  # recorded until step 5, then held
    np.testing.assert_array_equal(replay.predict(scene, [1]).trajectories[0, 0, :, 0], [10.0, 10.0, 10.0, 10.0])
    with pytest.raises(ValueError, match="recording ends"):
        replay.predict(SimpleNamespace(metadata={"record_step": 18}, track_ids=scene.track_ids), [0])


def test_budget_takes_envs_and_traffic_seeds():
    bench = load_benchmark()
    default = bench.make_budget()
    assert default == bench.Budget() and default.traffic_seeds == tuple(range(10))
    budget = bench.make_budget(envs="roundabout-v0", traffic_seeds="10-39")
    assert budget.env_ids == ("roundabout-v0",) and budget.traffic_seeds == tuple(range(10, 40))
    assert budget.online_episodes == default.online_episodes  # nothing else changes
    quick = bench.make_budget(quick=True, traffic_seeds="3, 5")
    assert quick.traffic_seeds == (3, 5) and quick.env_ids == bench.QUICK.env_ids
    for bad in ({"envs": "racetrack-v0"}, {"envs": " , "}, {"traffic_seeds": "a-b"}, {"traffic_seeds": "5-4"}):
        with pytest.raises(ValueError, match="--envs|--traffic-seeds"):
            bench.make_budget(**bad)
    with pytest.raises(SystemExit):
        bench.main(["--traffic-seeds", "x", "--parts", "2"])
