"""The part both grid envs share (fim_env.envs.base): reset options, scene picking, the episode cache."""

import re

import numpy as np
import pytest
from scene_factory import straight_scene

from fim_env.envs.base import EPISODE_CACHE_SIZE, EpisodeCache, check_reset_options
from fim_env.envs.grid_env import FiMGridEnv
from fim_env.envs.multi_agent import FiMMultiAgentEnv
from fim_env.grid import GridSpec

AGENT = GridSpec(12, 10, 2.0)
SHARED = GridSpec(24, 24, 2.0, agent_cell=(12, 12))


def both_envs(**kwargs):
    """The single-agent and the multi-agent env on the same scene(s)."""
    scene = None if "dataset" in kwargs else straight_scene(num_agents=3)
    return (
        FiMGridEnv(scene, grid=AGENT, horizon=4, **kwargs),
        FiMMultiAgentEnv(scene, agent_grid=AGENT, grid=SHARED, horizon=4, **kwargs),
    )


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"bogus": 1}, "unknown reset options ['bogus']; allowed: ['scene', 'scene_index', "),
        ({"bogus": 1, "seed": 2}, "unknown reset options ['bogus', 'seed']; allowed: ['scene', 'scene_index', "),
        ({"scene_index": 0}, "options['scene_index'] needs a dataset"),
        ({"scene": straight_scene(), "scene_index": 0}, "give either options['scene'] or options['scene_index']"),
    ],
)
def test_both_envs_reject_the_same_bad_reset_options_the_same_way(options, message):
    for env in both_envs():
        env.reset(seed=0)
        with pytest.raises(ValueError, match=re.escape(message)):
            env.reset(seed=0, options=options)
    with pytest.raises(ValueError, match=r"allowed: \['scene', 'scene_index', 'target'\]"):
        both_envs()[0].reset(options={"agents": "targets"})  # each env's own option is unknown to the other
    with pytest.raises(ValueError, match=r"allowed: \['scene', 'scene_index', 'agents'\]"):
        both_envs()[1].reset(options={"target": 0})


def test_both_envs_pick_scenes_alike():
    scenes = [straight_scene(num_agents=3, seed=k) for k in range(5)]
    single, multi = both_envs(dataset=scenes)
    for seed in range(4):  # the same seed draws the same scene in both
        _, info = single.reset(seed=seed)
        _, infos = multi.reset(seed=seed)
        assert {i["scene_index"] for i in infos.values()} == {info["scene_index"]}
    for env in (single, multi):
        env.reset(options={"options": 1})  # PettingZoo's API-test probe is ignored by both
        with pytest.raises(ValueError, match=re.escape("options['scene_index'] must be an integer in [0, 5)")):
            env.reset(options={"scene_index": 5})
        env.reset(options={"scene_index": 3})
        assert env.scene is scenes[3]


def test_check_reset_options_copies_and_drops_the_probe():
    given = {"scene_index": 1, "options": 1}
    assert check_reset_options(given, ("scene_index",)) == {"scene_index": 1}
    assert given == {"scene_index": 1, "options": 1}
    assert check_reset_options(None, ()) == {}


def test_episode_cache_builds_once_and_drops_the_least_recent():
    built = []

    def build(scene, index):
        built.append((scene.scenario_id, index))
        return type("Episode", (), {"scene": scene})()

    scenes = [straight_scene(seed=k) for k in range(3)]
    cache = EpisodeCache(build, size=2)
    first = cache(scenes[0], 0)
    assert cache(scenes[0], np.int64(0)) is first and len(built) == 1
    cache(scenes[1], 0)
    cache(scenes[0], 0)  # now the most recent
    cache(scenes[2], 0)  # drops scenes[1]
    assert len(cache) == 2 and len(built) == 3
    cache(scenes[1], 0)
    assert len(built) == 4
    assert EpisodeCache(build).size == EPISODE_CACHE_SIZE
