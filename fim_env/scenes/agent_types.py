"""Canonical agent categories shared by every reader."""

from __future__ import annotations

from enum import IntEnum


class AgentType(IntEnum):
    """Agent category, stored as ``int8`` in :attr:`Scene.agent_types`.

    Readers map their source vocabulary onto these values and raise :class:`FiMDataError` on a name that
    their source does not define.
    """

    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    MOTORCYCLIST = 3
    BUS = 4
    STATIC = 5
    BACKGROUND = 6
    CONSTRUCTION = 7
    RIDERLESS_BICYCLE = 8
    UNKNOWN = 9


NUM_AGENT_TYPES = len(AgentType)
