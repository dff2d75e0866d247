"""Pose helpers of the simulator: rear-axle world poses, the lidar frame, the ego box.

World frame: planar, x east, y north [m], headings [rad] from +x counter-clockwise. The
ego's state is its REAR AXLE ``(x, y, yaw, v, steer)`` (the MPC's convention); the ego
frame has its origin there (x forward, y left); the lidar frame is the info pickle's
(x right, y forward, origin at LIDAR_TOP), ``lidar2ego_matrix()`` from the ego frame.
"""

from __future__ import annotations

import numpy as np

from occplan.constants import EGO_REAR_AXLE_TO_CENTER
from occplan.geometry import invert_se3, lidar2ego_matrix

LIDAR2EGO = lidar2ego_matrix()
EGO2LIDAR = invert_se3(LIDAR2EGO)


def world_ego(x: float, y: float, yaw: float) -> np.ndarray:
    """(4, 4) T_world <- ego of a rear-axle pose."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def world_lidar(x: float, y: float, yaw: float) -> np.ndarray:
    """(4, 4) T_world <- lidar of a rear-axle pose."""
    return world_ego(x, y, yaw) @ LIDAR2EGO


def to_frame(T_world_frame: np.ndarray, xy_world: np.ndarray) -> np.ndarray:
    """World points (..., 2) [m] expressed in the frame ``T_world_frame`` (4, 4)."""
    T = invert_se3(T_world_frame)
    xy = np.asarray(xy_world, dtype=np.float64)
    return xy @ T[:2, :2].T + T[:2, 3]


def from_frame(T_world_frame: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points (..., 2) [m] of the frame ``T_world_frame`` in the world frame."""
    xy = np.asarray(xy, dtype=np.float64)
    return xy @ T_world_frame[:2, :2].T + T_world_frame[:2, 3]


def box_centre(state: np.ndarray) -> np.ndarray:
    """(..., 4) box-centre x, y, yaw, speed of rear-axle states (..., >= 4)."""
    s = np.asarray(state, dtype=np.float64)
    out = s[..., :4].copy()
    out[..., 0] += EGO_REAR_AXLE_TO_CENTER * np.cos(s[..., 2])
    out[..., 1] += EGO_REAR_AXLE_TO_CENTER * np.sin(s[..., 2])
    return out


def disp_into(prev_pose: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(2,) [m] lidar-origin displacement from rear-axle pose ``prev_pose`` (x, y, yaw) into
    ``pose``, in ``pose``'s lidar frame (the dataset's ``history_disp`` convention)."""
    T = invert_se3(world_lidar(*pose[:3])) @ world_lidar(*prev_pose[:3])
    return -T[:2, 3]
