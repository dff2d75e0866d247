"""Frame conventions, warps and the validated containers of ``occplan.data.types``."""

from __future__ import annotations

import numpy as np
import pytest

from occplan.constants import CAR, FREE, GRID_SHAPE, LIDAR2EGO_TRANSLATION
from occplan.data.types import (
    AgentSet,
    EgoPose,
    OccupancySequence,
    Trajectory,
    ego_to_lidar,
    ego_xy_to_lidar_xy,
    lidar_to_ego,
    lidar_xy_to_ego_xy,
    relative_pose,
    warp_occupancy,
    warp_points,
)
from occplan.errors import DataError
from occplan.geometry import lidar2ego_matrix, points_to_voxel, se3, yaw_to_quat


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return se3(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([x, y, 0.0]))


def test_lidar_to_ego_follows_the_spec_axis_rule():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, size=(50, 3))
    ego = lidar_to_ego(pts, lidar2ego_matrix())
    tx, ty, tz = LIDAR2EGO_TRANSLATION
    # spec: ego_x = lidar_y + t_x, ego_y = -lidar_x + t_y, z up in both
    np.testing.assert_allclose(ego[:, 0], pts[:, 1] + tx, atol=1e-9)
    np.testing.assert_allclose(ego[:, 1], -pts[:, 0] + ty, atol=1e-9)
    np.testing.assert_allclose(ego[:, 2], pts[:, 2] + tz, atol=1e-9)
    np.testing.assert_allclose(ego_to_lidar(ego, lidar2ego_matrix()), pts, atol=1e-9)
    xy = rng.uniform(-20, 20, size=(7, 2))
    np.testing.assert_allclose(
        ego_xy_to_lidar_xy(lidar_xy_to_ego_xy(xy, lidar2ego_matrix()), lidar2ego_matrix()),
        xy,
        atol=1e-9,
    )


def test_lidar_point_lands_at_expected_ego_voxel():
    # 10 m ahead of the lidar (lidar +y), 4 m to its left (lidar -x), 0.1 m above the ground
    p_lidar = np.array([-4.0, 10.0, 0.1 - LIDAR2EGO_TRANSLATION[2]])
    p_ego = lidar_to_ego(p_lidar, lidar2ego_matrix())
    np.testing.assert_allclose(p_ego, [10.0 + LIDAR2EGO_TRANSLATION[0], 4.0, 0.1], atol=1e-9)
    idx, inside = points_to_voxel(p_ego)
    # by hand: floor((10.943713 + 40) / 0.4) = 127, floor(44 / 0.4) = 110, floor(1.1 / 0.4) = 2
    assert inside and tuple(idx) == (127, 110, 2)


def test_relative_pose_and_warp_points_agree():
    a, b = _pose(100.0, 50.0, 0.3), _pose(104.0, 53.0, 0.5)
    T_b_a = relative_pose(a, b)
    p_a = np.array([[1.0, 2.0, 0.5], [-3.0, 0.0, 1.0]])
    p_global = p_a @ a[:3, :3].T + a[:3, 3]
    expect = (p_global - b[:3, 3]) @ b[:3, :3]  # independent: global -> b by hand
    np.testing.assert_allclose(warp_points(p_a, a, b), expect, atol=1e-9)
    np.testing.assert_allclose((T_b_a @ np.append(p_a[0], 1.0))[:3], expect[0], atol=1e-9)
    pose = EgoPose(b)
    assert pose.yaw == pytest.approx(0.5) and np.allclose(pose.xy, [104.0, 53.0])
    np.testing.assert_allclose(EgoPose(a).relative_to(pose), T_b_a)
    c, si = np.cos(0.5), np.sin(0.5)
    np.testing.assert_allclose(pose.se2(), [[c, -si, 104.0], [si, c, 53.0], [0, 0, 1]], atol=1e-12)


def test_warp_occupancy_moves_a_voxel_by_the_ego_motion():
    sem = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    sem[120, 100, 4] = CAR  # centre x = -40 + 0.4 * 120.5 = 8.2 m ahead
    src2global, dst2global = _pose(0.0, 0.0, 0.0), _pose(4.0, 0.0, 0.0)  # dst is 4 m further on
    out = warp_occupancy(sem, relative_pose(dst2global, src2global))
    assert np.argwhere(out == CAR).tolist() == [[110, 100, 4]]  # 8.2 - 4 = 4.2 m -> index 110
    # a 90 deg turn to the left: the object ahead ends up on the right (-y)
    out = warp_occupancy(sem, relative_pose(_pose(0.0, 0.0, np.pi / 2), src2global))
    ((i, j, k),) = np.argwhere(out == CAR).tolist()
    assert (i, k) == (100, 4) and j in (79, 80)


def test_ego_pose_from_info_and_validation():
    pose = EgoPose.from_info(
        {
            "ego2global_translation": [1.0, 2.0, 0.0],
            "ego2global_rotation": yaw_to_quat(0.7).tolist(),
        }
    )
    assert pose.yaw == pytest.approx(0.7)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(DataError, match="orthonormal"):
        EgoPose(bad)
    with pytest.raises(DataError, match="shape"):
        EgoPose(np.eye(3))


def test_trajectory_round_trip_and_validation():
    disp = np.array([[0.0, 1.0], [0.5, 1.0], [0.5, 1.5]])
    traj = Trajectory.from_displacements(disp)
    np.testing.assert_allclose(traj.xy, [[0, 1], [0.5, 2], [1.0, 3.5]])
    np.testing.assert_allclose(traj.displacements(), disp)
    with pytest.raises(DataError, match="non-finite"):
        Trajectory(np.array([[np.nan, 0.0]]))
    with pytest.raises(DataError, match="frame"):
        Trajectory(np.zeros((2, 2)), frame="camera")
    with pytest.raises(DataError, match="dt"):
        Trajectory(np.zeros((2, 2)), dt=0.0)


def test_occupancy_sequence_validation():
    seq = OccupancySequence(np.full((2, *GRID_SHAPE), FREE, dtype=np.uint8))
    assert len(seq) == 2 and seq.frame == "ego"
    bad = np.full((1, *GRID_SHAPE), FREE, dtype=np.uint8)
    bad[0, 0, 0, 0] = 18
    with pytest.raises(DataError, match="class id 18"):
        OccupancySequence(bad)
    with pytest.raises(DataError, match="shape"):
        OccupancySequence(np.zeros((2, 200, 200, 8), dtype=np.uint8))


def test_agent_set_conventions():
    yaw_lidar = np.array([0.3, np.pi / 2])
    boxes = np.zeros((2, 7))
    boxes[:, :2] = [[1.0, 5.0], [-2.0, 10.0]]
    boxes[:, 6] = -yaw_lidar - np.pi / 2  # the spec's yaw_s
    fut = np.tile(np.array([[0.0, 1.0]]), (2, 6, 1))
    sample = {
        "gt_boxes": boxes,
        "gt_names": np.array(["car", "pedestrian"]),
        "valid_flag": np.array([True, False]),
        "gt_agent_fut_trajs": fut.reshape(2, 12),
        "gt_agent_fut_masks": np.ones((2, 6)),
        "gt_agent_fut_yaw": np.full((2, 6), 0.1),
        "gt_agent_lcf_feat": np.column_stack([np.zeros((2, 8)), [17, 2]]),
    }
    agents = AgentSet.from_info(sample)
    np.testing.assert_allclose(agents.yaw_lidar, yaw_lidar)
    np.testing.assert_allclose(agents.future_centers()[:, -1], boxes[:, :2] + [0.0, 6.0])
    np.testing.assert_allclose(agents.future_yaw_lidar()[:, 2], yaw_lidar + 0.3)
    assert agents.lidarseg_type.tolist() == [17, 2] and agents.obstacle_mask().all()
    with pytest.raises(DataError, match="fut_trajs"):
        AgentSet(
            boxes,
            agents.lidarseg_type,
            agents.names,
            agents.valid,
            np.zeros((2, 5, 2)),
            agents.fut_masks,
            agents.fut_yaw,
        )
