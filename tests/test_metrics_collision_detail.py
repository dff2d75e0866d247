"""At-fault box collision and raster-edge share of open-loop plans, on hand-built samples.

Current lidar frame: x right, y forward [m]; six waypoints at 0.5 s. Agents drive
forward (+y) unless stated; their futures are per-step displacements.
"""

from __future__ import annotations

import numpy as np
import pytest

from occplan.metrics.collision_detail import (
    CollisionDetailAccumulator,
    agent_states,
    at_fault_steps,
    plan_states,
)
from occplan.metrics.planning import (
    AgentsLidar,
    PlanningMetricAccumulator,
    ego_box_cells,
    ego_box_clipped,
)

K = np.arange(1, 7)
FORWARD_YAW_S = -np.pi  # info-pickle yaw of an agent heading along lidar +y
CAR = 17


def agents(*cars) -> AgentsLidar:
    """cars: (x, y, vx, vy) at t = 0 [m, m/s], constant velocity, heading along +y."""
    n = len(cars)
    boxes = np.array([[x, y, 0.0, 1.9, 4.6, 1.6, FORWARD_YAW_S] for x, y, _, _ in cars])
    fut = np.array([np.tile([vx * 0.5, vy * 0.5], (6, 1)) for _, _, vx, vy in cars])
    return AgentsLidar.from_arrays(boxes.reshape(n, 7), np.full(n, CAR), np.ones(n, bool),
                                   fut.reshape(n, 6, 2), np.ones((n, 6)), np.zeros((n, 6)))


def forward(v: float, x: np.ndarray | float = 0.0) -> np.ndarray:
    """(6, 2) waypoints at v m/s along +y, at lateral x."""
    return np.column_stack([np.broadcast_to(x, (6,)), v * 0.5 * K]).astype(np.float64)


def gt_path(gt: np.ndarray) -> np.ndarray:
    return np.vstack([np.zeros((1, 2)), gt])


def test_plan_states_from_waypoint_differences():
    s = plan_states(np.array([[0, 5], [0, 10], [0, 10], [5, 10], [5, 10], [5, 10]], float))
    assert s[:, 3] == pytest.approx([10, 10, 0, 10, 0, 0])
    assert s[:, 2] == pytest.approx([np.pi / 2] * 3 + [0.0] * 3)  # held while standing
    assert s[0, :2] == pytest.approx([0.0, 5.5])  # box centre 0.5 m ahead


def test_agent_states_follow_the_logged_future():
    st, present, size = agent_states(agents((2.0, 10.0, 0.0, 6.0)))
    assert st[:, 0, 1] == pytest.approx(10.0 + 3.0 * K)
    assert st[:, 0, 2] == pytest.approx(np.full(6, np.pi / 2))
    assert st[:, 0, 3] == pytest.approx(np.full(6, 6.0))
    assert present.all() and size[0] == pytest.approx([4.6, 1.9])


def test_rear_ended_while_stopped_is_not_at_fault():
    follower = agents((0.0, -12.0, 0.0, 6.0))
    stopped = np.zeros((6, 2))
    fault, touch = at_fault_steps(stopped, gt_path(forward(8.0)), follower)
    assert touch.any() and not fault.any()


def test_rear_ended_while_slower_in_lane_is_not_at_fault():
    follower = agents((0.0, -10.0, 0.0, 12.0))
    fault, touch = at_fault_steps(forward(4.0), gt_path(forward(4.0)), follower)
    assert touch.any() and not fault.any()


def test_ego_rear_ending_a_leader_is_at_fault():
    leader = agents((0.0, 12.0, 0.0, 2.0))
    fault, touch = at_fault_steps(forward(10.0), gt_path(forward(2.0)), leader)
    assert touch[1] and fault[1] and not touch[0]  # contact from 1 s on
    assert (fault == touch).all()


def _lane_change() -> np.ndarray:
    return forward(10.0, x=np.minimum(1.2 * 0.5 * K, 3.5))


def test_side_swipe_while_changing_lanes_is_at_fault():
    neighbour = agents((3.5, -0.3, 0.0, 10.0))  # alongside in the next lane, same speed
    fault, touch = at_fault_steps(_lane_change(), gt_path(forward(10.0)), neighbour)
    assert touch.any() and (fault == touch).all()


def test_swiped_by_a_neighbour_while_keeping_the_lane_is_not_at_fault():
    plan = forward(10.0)
    neighbour = agents((3.5, -0.3, -1.2, 10.0))  # drifts into the ego's lane
    st, _, _ = agent_states(neighbour)
    assert st[0, 0, 0] < 3.5
    fault, touch = at_fault_steps(plan, gt_path(plan), neighbour)
    assert touch.any() and not fault.any()


def test_off_road_makes_a_side_swipe_at_fault():
    plan = forward(10.0)
    neighbour = agents((3.5, -0.3, -1.2, 10.0))
    fault, touch = at_fault_steps(plan, gt_path(plan), neighbour, offroad=np.ones(6, bool))
    assert touch.any() and (fault == touch).all()


def test_ego_box_clipped_beyond_the_grid_edge():
    cells = ego_box_cells()
    plan = forward(19.4)  # 58.2 m at 3 s: beyond the +-50 m grid from 2.5 s on
    assert ego_box_clipped(plan, cells).tolist() == [False] * 4 + [True, True]
    assert not ego_box_clipped(forward(10.0), cells).any()


def _score(plan, gt, ags, acc=None, det=None):
    acc = acc or PlanningMetricAccumulator()
    det = det or CollisionDetailAccumulator()
    args = (plan, gt, np.ones(6), ags.boxes, ags.lidarseg_type, ags.valid, ags.fut_trajs,
            ags.fut_masks, ags.fut_yaw)
    published = acc.add(*args)
    det.add(plan, gt, np.ones(6), ags, published)
    return acc, det, published


def test_a_waypoint_beyond_the_edge_collides_only_in_the_published_metric():
    """The 3 s box at 58 m is tested on the edge row, where a car 10 m behind it sits."""
    plan = forward(19.4)
    car = agents((0.0, 45.0, 0.0, 1.0))  # 48 m at 3 s, its front on the edge row
    acc, det, published = _score(plan, forward(5.0), car)
    assert published.collision[5]  # the published metric calls it a collision ...
    s = det.summary()
    assert s["plan.col_box_edge_share_at_t.3s"] == pytest.approx(100.0)  # ... at the edge
    assert s["quality.col_at_fault_at_t.3s"] == 0.0  # no real contact
    assert np.isnan(s["plan.col_box_edge_share_at_t.1s"])  # nothing collided at 1 s


def test_accumulator_counts_and_merges():
    leader = agents((0.0, 12.0, 0.0, 2.0))
    acc, det, published = _score(forward(10.0), forward(2.0), leader)
    s = det.summary()
    assert s["quality.col_at_fault_at_t.1s"] == pytest.approx(100.0)
    assert s["plan.col_box_edge_share_avg_up_to_t.avg"] == 0.0
    a2, d2, _ = _score(forward(2.0), forward(2.0), leader)  # the GT itself: no contact
    det.merge(d2)
    assert det.summary()["quality.col_at_fault_at_t.1s"] == pytest.approx(50.0)
    _, touch = at_fault_steps(forward(10.0), gt_path(forward(2.0)), leader)
    assert det.counts()["quality.at_fault_steps"] == int(touch.sum()) > 0


def test_gt_contact_steps_add_nothing():
    leader = agents((0.0, 12.0, 0.0, 2.0))
    plan = forward(10.0)
    _, det, _ = _score(plan, plan, leader)  # the GT drives into the leader as well
    assert det.summary()["quality.col_at_fault_avg_up_to_t.3s"] == 0.0
    _, touch = at_fault_steps(plan, gt_path(plan), leader)
    assert det.counts()["quality.gt_oriented_contact_steps"] == int(touch.sum()) > 0
