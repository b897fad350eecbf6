"""The paper's 10 detector classes (nuImages' detection classes) and the map from our agent types.

The YOLOv8 detector of the paper is trained on nuImages with 10 classes; their ids here follow the
alphabetical order the paper lists them in (the order nuScenes' detection benchmark uses too), so a
user's weights trained with that class order need no remapping.

Perception must not import `boxplan.scene`, so the agent-type ids are copied here as plain ints. They are
the values of `boxplan.scene.scenario.AgentType`:

    UNKNOWN=0, CAR=1, TRUCK=2, BUS=3, TRAILER=4, CONSTRUCTION_VEHICLE=5, PEDESTRIAN=6, BICYCLE=7,
    MOTORCYCLE=8, TRAFFIC_CONE=9, BARRIER=10, STATIC_OBJECT=11

`tests/perception/test_classes.py` checks the copy against `AgentType` (tests may import scene).

UNKNOWN and STATIC_OBJECT have no nuImages class: a detector trained on the 10 classes would not report
them, so they map to `NO_CLASS` (-1) and the projection drops them (never visible).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class DetClass(IntEnum):
    """The 10 detector classes, ids fixed (the feature's `class` number)."""

    BARRIER = 0
    BICYCLE = 1
    BUS = 2
    CAR = 3
    CONSTRUCTION_VEHICLE = 4
    MOTORCYCLE = 5
    PEDESTRIAN = 6
    TRAFFIC_CONE = 7
    TRAILER = 8
    TRUCK = 9


NUM_CLASSES = len(DetClass)
NO_CLASS = -1
"""Class id of agent types with no detector class (dropped by the projection)."""

CLASS_NAMES: tuple[str, ...] = tuple(c.name.lower() for c in DetClass)
"""Lower-case class names by id: CLASS_NAMES[DetClass.CAR] == 'car'."""

# Agent type ids as in boxplan.scene.scenario.AgentType (copied, see the module docstring).
AGENT_UNKNOWN = 0
AGENT_CAR = 1
AGENT_TRUCK = 2
AGENT_BUS = 3
AGENT_TRAILER = 4
AGENT_CONSTRUCTION_VEHICLE = 5
AGENT_PEDESTRIAN = 6
AGENT_BICYCLE = 7
AGENT_MOTORCYCLE = 8
AGENT_TRAFFIC_CONE = 9
AGENT_BARRIER = 10
AGENT_STATIC_OBJECT = 11
NUM_AGENT_TYPES = 12

AGENT_TYPE_TO_CLASS = np.array(
    [
        NO_CLASS,  # UNKNOWN: no detector class
        DetClass.CAR,
        DetClass.TRUCK,
        DetClass.BUS,
        DetClass.TRAILER,
        DetClass.CONSTRUCTION_VEHICLE,
        DetClass.PEDESTRIAN,
        DetClass.BICYCLE,
        DetClass.MOTORCYCLE,
        DetClass.TRAFFIC_CONE,
        DetClass.BARRIER,
        NO_CLASS,  # STATIC_OBJECT: generic debris/objects, no detector class
    ],
    dtype=np.int64,
)
"""[12] int64: detector class id (or NO_CLASS) indexed by agent type id."""
AGENT_TYPE_TO_CLASS.setflags(write=False)

CLASS_TO_AGENT_TYPE = np.array(
    [int(np.flatnonzero(AGENT_TYPE_TO_CLASS == c)[0]) for c in DetClass], dtype=np.int64
)
"""[10] int64: the agent type id of each detector class (a track's type comes from what was detected)."""
CLASS_TO_AGENT_TYPE.setflags(write=False)


def agent_type_to_class(agent_type: np.ndarray) -> np.ndarray:
    """Map agent type ids to detector class ids.

    agent_type: [...] integer-valued (int or float array) agent type ids in [0, 12).
    Returns [...] int64 DetClass ids, NO_CLASS (-1) for UNKNOWN and STATIC_OBJECT.
    Raises ValueError for ids outside [0, 12) or non-integer values.
    """
    a = np.asarray(agent_type)
    ids = a.astype(np.int64)
    if a.dtype.kind == "f" and not np.all(ids == a):
        raise ValueError("agent_type must hold integer type ids, got non-integer values")
    if ids.size and (ids.min() < 0 or ids.max() >= NUM_AGENT_TYPES):
        raise ValueError(
            f"agent_type ids must be in [0, {NUM_AGENT_TYPES}), got range [{ids.min()}, {ids.max()}]"
        )
    return AGENT_TYPE_TO_CLASS[ids]
