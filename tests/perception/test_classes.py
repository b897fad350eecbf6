"""The 10 detector classes and the agent-type map (tests may import scene; perception may not)."""

import numpy as np
import pytest

from boxplan.perception import classes
from boxplan.perception.classes import (
    AGENT_TYPE_TO_CLASS,
    CLASS_NAMES,
    NO_CLASS,
    DetClass,
    agent_type_to_class,
)
from boxplan.scene.scenario import AgentType


def test_ten_classes_with_fixed_ids_in_the_papers_order():
    assert [(c.name, c.value) for c in DetClass] == [
        ("BARRIER", 0), ("BICYCLE", 1), ("BUS", 2), ("CAR", 3), ("CONSTRUCTION_VEHICLE", 4),
        ("MOTORCYCLE", 5), ("PEDESTRIAN", 6), ("TRAFFIC_CONE", 7), ("TRAILER", 8), ("TRUCK", 9),
    ]
    assert CLASS_NAMES[DetClass.TRAFFIC_CONE] == "traffic_cone"


def test_copied_agent_type_ids_match_scene():
    for t in AgentType:
        assert getattr(classes, f"AGENT_{t.name}") == t.value
    assert classes.NUM_AGENT_TYPES == len(AgentType)


def test_every_agent_type_with_a_detector_class_maps_to_the_class_of_the_same_name():
    for t in AgentType:
        got = int(agent_type_to_class(np.array(t.value)))
        if t.name in DetClass.__members__:
            assert got == DetClass[t.name]
        else:
            assert t in (AgentType.UNKNOWN, AgentType.STATIC_OBJECT)
            assert got == NO_CLASS


def test_map_is_vectorised_accepts_float_ids_and_rejects_bad_ones():
    got = agent_type_to_class(np.array([[1.0, 6.0], [11.0, 2.0]]))
    np.testing.assert_array_equal(got, [[DetClass.CAR, DetClass.PEDESTRIAN], [NO_CLASS, DetClass.TRUCK]])
    with pytest.raises(ValueError, match=r"\[0, 12\)"):
        agent_type_to_class(np.array([12]))
    with pytest.raises(ValueError, match="integer"):
        agent_type_to_class(np.array([1.5]))
    with pytest.raises(ValueError):
        AGENT_TYPE_TO_CLASS[0] = 3  # read-only table

