"""Scenes: the common data model and the readers/generators that produce it.

Readers: :func:`load_av2` (Argoverse 2), :func:`load_av1` (Argoverse 1), :func:`load_scenarionet` (nuScenes,
Waymo, nuPlan, ... converted by ScenarioNet), :func:`load_womd` (Waymo Open Motion scenario TFRecords),
:func:`load_interaction` (INTERACTION tracks + Lanelet2 map, cut into prediction windows),
:func:`load_commonroad` (CommonRoad XML), :func:`load_scene_npz` (saved scenes), and :func:`load_scene` /
:func:`load_scenes`, which pick one by file suffix. Generator: :func:`generate_scenes` over highway-env
(:class:`HighwayConfig`).
"""

from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.av1 import load_av1
from fim_env.scenes.av2 import load_av2, load_av2_map
from fim_env.scenes.commonroad import load_commonroad
from fim_env.scenes.highway import generate_many, generate_scene_list, generate_scenes
from fim_env.scenes.highway_config import DriverProfile, HighwayConfig
from fim_env.scenes.interaction import load_interaction, load_lanelet2_map
from fim_env.scenes.loader import load_scene, load_scenes
from fim_env.scenes.scenarionet import load_scenarionet, nuscenes_prediction_targets, nuscenes_windows
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap
from fim_env.scenes.scene_io import load_scene_npz, save_scene_npz
from fim_env.scenes.womd import iter_womd, load_womd

__all__ = [
    "AgentType",
    "DriverProfile",
    "HighwayConfig",
    "LaneSegment",
    "Scene",
    "SceneMap",
    "generate_many",
    "generate_scene_list",
    "generate_scenes",
    "iter_womd",
    "load_av1",
    "load_av2",
    "load_av2_map",
    "load_commonroad",
    "load_interaction",
    "load_lanelet2_map",
    "load_scenarionet",
    "load_scene",
    "load_scene_npz",
    "load_scenes",
    "load_womd",
    "nuscenes_prediction_targets",
    "nuscenes_windows",
    "save_scene_npz",
]
