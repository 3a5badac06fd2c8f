"""Scenes: the common data model and the readers/generators that produce it.

Readers: :func:`load_av2` (Argoverse 2), :func:`load_av1` (Argoverse 1), :func:`load_scenarionet` (nuScenes,
Waymo, nuPlan, ... converted by ScenarioNet), :func:`load_scene_npz` (saved scenes) and :func:`load_scene`,
which picks one by file suffix. Generator: :func:`generate_scenes` over highway-env (:class:`HighwayConfig`).
"""

from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.av1 import load_av1
from fim_env.scenes.av2 import load_av2, load_av2_map
from fim_env.scenes.highway import generate_many, generate_scene_list, generate_scenes
from fim_env.scenes.highway_config import DriverProfile, HighwayConfig
from fim_env.scenes.loader import load_scene
from fim_env.scenes.scenarionet import load_scenarionet, nuscenes_prediction_targets, nuscenes_windows
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap
from fim_env.scenes.scene_io import load_scene_npz, save_scene_npz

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
    "load_av1",
    "load_av2",
    "load_av2_map",
    "load_scenarionet",
    "load_scene",
    "load_scene_npz",
    "nuscenes_prediction_targets",
    "nuscenes_windows",
    "save_scene_npz",
]
