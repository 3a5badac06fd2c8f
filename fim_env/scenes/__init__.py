"""Scenes: the common data model and the readers/generators that produce it."""

from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap

__all__ = ["AgentType", "LaneSegment", "Scene", "SceneMap"]
