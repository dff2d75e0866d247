"""At-fault rule on hand-built contacts (rear-ended, rear-ending, side swipes, cut-ins)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely

from occplan.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from occplan.metrics.at_fault import (
    BoxState,
    CollisionType,
    collision_type,
    in_multiple_lanes,
    is_at_fault,
)


def ego(speed: float, y: float = 0.0, yaw: float = 0.0) -> BoxState:
    return BoxState(0.0, y, yaw, EGO_LENGTH, EGO_WIDTH, speed, EGO_REAR_AXLE_TO_CENTER)


def car(x: float, y: float, speed: float, yaw: float = 0.0) -> BoxState:
    return BoxState(x, y, yaw, 4.6, 1.9, speed)


CASES = {
    # name: (ego, agent, changing_lanes, expected type, expected at fault)
    "rear-ended while stopped": (
        ego(0.0),
        car(-4.2, 0.0, 6.0),
        False,
        CollisionType.STOPPED_EGO,
        False,
    ),
    "rear-ended while slower in lane": (
        ego(3.0),
        car(-4.2, 0.1, 8.0),
        False,
        CollisionType.ACTIVE_REAR,
        False,
    ),
    "ego rear-ends a slower leader": (
        ego(12.0),
        car(4.2, 0.0, 5.0),
        False,
        CollisionType.ACTIVE_FRONT,
        True,
    ),
    "ego rear-ends a stopped leader": (
        ego(12.0),
        car(4.2, 0.3, 0.0),
        False,
        CollisionType.STOPPED_AGENT,
        True,
    ),
    "side swipe while changing lanes": (
        ego(15.0, yaw=0.08),
        car(-0.5, 1.7, 15.0),
        True,
        CollisionType.ACTIVE_LATERAL,
        True,
    ),
    "front corner clips a neighbour": (
        ego(15.0, yaw=0.08),
        car(0.5, 1.7, 15.0),
        True,
        CollisionType.ACTIVE_FRONT,
        True,
    ),
    "swiped by a neighbour in lane": (
        ego(15.0),
        car(-0.5, 1.7, 15.0, yaw=-0.08),
        False,
        CollisionType.ACTIVE_LATERAL,
        False,
    ),
    "cutting in front of a faster car": (
        ego(15.0, yaw=0.05),
        car(-4.0, 0.4, 20.0),
        True,
        CollisionType.ACTIVE_REAR,
        True,
    ),
    "reversing into a car behind": (
        ego(-1.0),
        car(-4.2, 0.0, 1.0),
        False,
        CollisionType.ACTIVE_REAR,
        True,
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_hand_built_contacts(name):
    e, a, lc, kind, fault = CASES[name]
    assert collision_type(e, a) == kind
    assert is_at_fault(e, a, changing_lanes=lc) is fault


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("dx, dy, rot", [(30.0, -12.0, 0.7), (-5.0, 40.0, -2.9)])
def test_rule_does_not_depend_on_the_frame(name, dx, dy, rot):
    e, a, lc, kind, fault = CASES[name]

    def move(b: BoxState) -> BoxState:
        c, s = np.cos(rot), np.sin(rot)
        return dataclasses.replace(
            b, x=c * b.x - s * b.y + dx, y=s * b.x + c * b.y + dy, yaw=b.yaw + rot
        )

    assert collision_type(move(e), move(a)) == kind
    assert is_at_fault(move(e), move(a), changing_lanes=lc) is fault


def test_no_contact_and_off_road_swipe():
    assert collision_type(ego(10.0), car(8.0, 0.0, 10.0)) is None
    assert is_at_fault(ego(10.0), car(8.0, 0.0, 10.0), changing_lanes=True) is False
    e, a, _, _, _ = CASES["swiped by a neighbour in lane"]
    assert is_at_fault(e, a, on_drivable=False) is True


def test_in_multiple_lanes():
    lanes = [shapely.box(-50, -1.75, 50, 1.75), shapely.box(-50, 1.75, 50, 5.25)]
    assert not in_multiple_lanes(ego(10.0), lanes)
    assert in_multiple_lanes(ego(10.0, y=1.5), lanes)


def test_box_state_rejects_bad_values():
    with pytest.raises(ValueError):
        BoxState(0.0, 0.0, 0.0, 4.0, 0.0)
    with pytest.raises(ValueError):
        BoxState(np.nan, 0.0, 0.0, 4.0, 2.0)
