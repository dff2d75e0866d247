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
gives nuPlan's "changing lanes" test from lane polygons; where no lane polygons exist
(logs, open-loop plans) :func:`off_corridor` stands in for it: the ego counts as
changing lanes while its centre is more than ``(LANE_WIDTH - ego width) / 2`` from a
reference path (the route, or the logged ego path), i.e. while its box reaches into the
next lane of a ``LANE_WIDTH`` lane centred on that path.

:func:`box_corners` and :func:`boxes_overlap` are the batched (numpy) forms of
:meth:`BoxState.corners` and the overlap test, for screening many box pairs at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import shapely

from occplan.geometry import wrap_angle

STOPPED_SPEED = 0.05  # [m/s] nuPlan's threshold below which a vehicle counts as standing
SPEED_TOLERANCE = 0.1  # [m/s] margin of the "ego not faster than the agent behind" test
LANE_WIDTH = 3.5  # [m] the lane assumed by :func:`off_corridor` where no lane polygons exist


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


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """(..., 4, 2) corners [m] of boxes given by broadcastable centre x, y [m], heading
    yaw [rad], length and width [m]; order as :meth:`BoxState.corners`."""
    x, y, yaw, length, width = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                                     for v in (x, y, yaw, length, width)))
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    fwd = np.array([0.5, -0.5, -0.5, 0.5]) * length[..., None]  # (..., 4) along the heading
    left = np.array([0.5, 0.5, -0.5, -0.5]) * width[..., None]
    return np.stack([x[..., None] + c * fwd - s * left, y[..., None] + s * fwd + c * left], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether oriented boxes overlap or touch (separating-axis test): corners a, b
    (..., 4, 2) [m] as :func:`box_corners` gives them, broadcast against each other."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    out = np.ones(a.shape[:-2], dtype=bool)
    for box in (a, b):
        for e in (0, 1):  # the two edge directions of a rectangle
            axis = box[..., e + 1, :] - box[..., e, :]  # (..., 2)
            pa = np.einsum("...kc,...c->...k", a, axis)  # (..., 4) projections
            pb = np.einsum("...kc,...c->...k", b, axis)
            out &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return out


def off_corridor(xy: np.ndarray, path: np.ndarray, ego_width: float,
                 lane_width: float = LANE_WIDTH) -> np.ndarray:
    """(T,) bool: the centres xy (T, 2) [m] lie more than ``(lane_width - ego_width) / 2``
    from the polyline ``path`` (M, 2) [m], i.e. the ego box reaches into a neighbouring lane
    of a ``lane_width`` lane centred on the path (the lane-change test where no lane
    polygons exist; module docstring)."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    line = shapely.LineString(np.asarray(path, dtype=np.float64))
    dist = shapely.distance(line, shapely.points(pts))
    return np.asarray(dist > 0.5 * (lane_width - ego_width))


def in_multiple_lanes(ego: BoxState, lanes: list[shapely.Polygon]) -> bool:
    """Whether the ego footprint overlaps more than one lane polygon (nuPlan's lane-change test)."""
    poly = ego.polygon()
    return sum(bool(poly.intersects(lane)) for lane in lanes) > 1


__all__ = [
    "LANE_WIDTH",
    "STOPPED_SPEED",
    "BoxState",
    "CollisionType",
    "box_corners",
    "boxes_overlap",
    "collision_type",
    "in_multiple_lanes",
    "is_at_fault",
    "off_corridor",
]
