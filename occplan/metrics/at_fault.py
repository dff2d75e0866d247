"""At-fault rule for a collision of the ego with an agent at one step (nuPlan's rule, refined).

Both boxes are given in one common planar frame (for instance the current lidar
frame): centre x, y [m], heading yaw [rad] of the box's length axis, length and
width [m], speed [m/s] along the heading (negative: reversing). The collision
type follows nuPlan's ``no_ego_at_fault_collisions`` classification, checked in
this order:

* ``STOPPED_EGO``: the ego stands (speed <= ``STOPPED_SPEED``): never at fault;
* ``STOPPED_AGENT``: the agent stands: at fault (the ego moved into it);
* ``ACTIVE_REAR``: the agent's centre lies behind the ego's rear axle line
  (more than 90 deg off the ego heading): not at fault while the ego keeps its
  lane and is not faster than the agent along the ego's heading (it was
  rear-ended); at fault while the ego changes lanes (it cut in) or drives
  backwards into the agent;
* ``ACTIVE_FRONT``: the ego's front edge touches the agent: at fault;
* ``ACTIVE_LATERAL``: any other contact (a side swipe): at fault while the ego
  changes lanes or is off the drivable area, otherwise not (the agent swiped it).

nuPlan never blames an ``ACTIVE_REAR`` collision, so an ego cutting in just in
front of a faster car goes unblamed there; here it is at fault. ``in_multiple_lanes``
gives nuPlan's "changing lanes" test from lane polygons.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import shapely

from occplan.geometry import wrap_angle

STOPPED_SPEED = 0.05  # [m/s] nuPlan's threshold below which a vehicle counts as standing
SPEED_TOLERANCE = 0.1  # [m/s] margin of the "ego not faster than the agent behind" test


class CollisionType(IntEnum):
    """How two boxes came to overlap (nuPlan's ``CollisionType`` names)."""

    STOPPED_EGO = 0
    STOPPED_AGENT = 1
    ACTIVE_FRONT = 2
    ACTIVE_REAR = 3
    ACTIVE_LATERAL = 4


@dataclass(frozen=True)
class BoxState:
    """An oriented box and its speed in a common planar frame ([m], [rad], [m/s])."""

    x: float
    y: float
    yaw: float  # heading of the length axis
    length: float
    width: float
    speed: float = 0.0  # along the heading; negative when reversing
    rear_axle_offset: float = 0.0  # [m] rear axle behind the centre (ego only; 0: the centre)

    def __post_init__(self) -> None:
        values = (self.x, self.y, self.yaw, self.length, self.width, self.speed)
        if not all(np.isfinite(v) for v in values):
            raise ValueError(f"BoxState needs finite values, got {values}")
        if self.length <= 0 or self.width <= 0:
            raise ValueError(f"BoxState needs a positive size, got {self.length} x {self.width}")

    def corners(self) -> np.ndarray:
        """(4, 2) corners [m]: front-left, rear-left, rear-right, front-right."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return np.array([self.x, self.y]) + local @ np.array([[c, s], [-s, c]])

    def polygon(self) -> shapely.Polygon:
        return shapely.Polygon(self.corners())


def collision_type(ego: BoxState, agent: BoxState) -> CollisionType | None:
    """The type of the ego / agent contact, or None when the boxes do not overlap."""
    ego_poly, agent_poly = ego.polygon(), agent.polygon()
    if not ego_poly.intersects(agent_poly):
        return None
    if abs(ego.speed) <= STOPPED_SPEED:
        return CollisionType.STOPPED_EGO
    if abs(agent.speed) <= STOPPED_SPEED:
        return CollisionType.STOPPED_AGENT
    rear_x = ego.x - ego.rear_axle_offset * np.cos(ego.yaw)
    rear_y = ego.y - ego.rear_axle_offset * np.sin(ego.yaw)
    bearing = np.arctan2(agent.y - rear_y, agent.x - rear_x)
    if abs(float(wrap_angle(bearing - ego.yaw))) > np.pi / 2:
        return CollisionType.ACTIVE_REAR
    front = shapely.LineString(ego.corners()[[0, 3]])
    if front.intersects(agent_poly):
        return CollisionType.ACTIVE_FRONT
    return CollisionType.ACTIVE_LATERAL


def is_at_fault(
    ego: BoxState,
    agent: BoxState,
    changing_lanes: bool = False,
    on_drivable: bool = True,
) -> bool:
    """Whether the ego is at fault for a contact with ``agent`` at this step (False: none).

    ``changing_lanes``: the ego is between lanes (see :func:`in_multiple_lanes`);
    ``on_drivable``: its footprint lies inside the drivable area.
    """
    kind = collision_type(ego, agent)
    if kind is None or kind == CollisionType.STOPPED_EGO:
        return False
    if kind in (CollisionType.STOPPED_AGENT, CollisionType.ACTIVE_FRONT):
        return True
    if kind == CollisionType.ACTIVE_REAR:
        agent_along = agent.speed * float(np.cos(wrap_angle(agent.yaw - ego.yaw)))
        return changing_lanes or ego.speed < 0 or ego.speed > agent_along + SPEED_TOLERANCE
    return changing_lanes or not on_drivable  # ACTIVE_LATERAL


def in_multiple_lanes(ego: BoxState, lanes: list[shapely.Polygon]) -> bool:
    """Whether the ego footprint overlaps more than one lane polygon (nuPlan's lane-change test)."""
    poly = ego.polygon()
    return sum(bool(poly.intersects(lane)) for lane in lanes) > 1


__all__ = [
    "STOPPED_SPEED",
    "BoxState",
    "CollisionType",
    "collision_type",
    "in_multiple_lanes",
    "is_at_fault",
]
