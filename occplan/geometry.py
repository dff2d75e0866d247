"""Frames and rigid transforms: small pure functions, batch-first, SI units.

Conventions (``docs/data.md``):
* ego frame: x forward, y left, z up; origin at the rear axle.
* lidar frame (LIDAR_TOP): x right, y forward, z up; with the nuScenes -90 deg
  yaw, ego_x = lidar_y + t_x, ego_y = -lidar_x + t_y.
* Quaternions are (w, x, y, z) as nuScenes stores them.
* A pose ``T_a_b`` is a 4x4 (or 3x3 for SE(2)) matrix mapping points in frame b
  to frame a: ``p_a = T_a_b @ p_b``.
"""

from __future__ import annotations

import numpy as np

from occplan.constants import GRID_MIN, GRID_SHAPE, LIDAR2EGO_TRANSLATION, LIDAR2EGO_YAW, VOXEL_SIZE


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices from unit quaternions (w, x, y, z). (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rot = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )  # fmt: skip
    return rot.reshape(q.shape[:-1] + (3, 3))


def yaw_to_quat(yaw: np.ndarray | float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation about +z by ``yaw`` [rad]. (...) -> (..., 4)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zeros, zeros, np.sin(yaw / 2)], axis=-1)


def quat_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw [rad] about +z of quaternions (w, x, y, z). (..., 4) -> (...)."""
    rot = quat_to_matrix(q)
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def se3(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transforms from (..., 3, 3) rotations and (..., 3) translations."""
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def pose_matrix(translation, rotation_quat) -> np.ndarray:
    """4x4 pose from a nuScenes (translation list(3), rotation quaternion list(4))."""
    return se3(quat_to_matrix(np.asarray(rotation_quat)), np.asarray(translation))


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    rot = T[..., :3, :3]
    rot_t = np.swapaxes(rot, -1, -2)
    trans = -np.einsum("...ij,...j->...i", rot_t, T[..., :3, 3])
    return se3(rot_t, trans)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (..., 3) points, or a (3, 3) SE(2) to (..., 2) points."""
    points = np.asarray(points, dtype=np.float64)
    d = T.shape[-1] - 1
    if points.shape[-1] != d:
        raise ValueError(f"points last dim {points.shape[-1]} does not match a {T.shape} transform")
    return points @ T[:d, :d].T + T[:d, d]


def se2(x: np.ndarray | float, y: np.ndarray | float, yaw: np.ndarray | float) -> np.ndarray:
    """(..., 3, 3) SE(2) matrices from position [m] and yaw [rad]."""
    x, y, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, yaw)))
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(x.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = c, -s, x
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = s, c, y
    out[..., 2, 2] = 1.0
    return out


def se3_to_se2(T: np.ndarray) -> np.ndarray:
    """Project (..., 4, 4) transforms onto the ground plane: (..., 3, 3) SE(2)."""
    yaw = np.arctan2(T[..., 1, 0], T[..., 0, 0])
    return se2(T[..., 0, 3], T[..., 1, 3], yaw)


def lidar2ego_matrix(
    translation=LIDAR2EGO_TRANSLATION, rotation_quat=None
) -> np.ndarray:
    """4x4 LIDAR_TOP -> ego transform (defaults: the real nuScenes -90 deg yaw)."""
    if rotation_quat is None:
        rotation_quat = yaw_to_quat(LIDAR2EGO_YAW)
    return pose_matrix(translation, rotation_quat)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles [rad] to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# --- ego trajectories from per-step displacements ------------------------------------

TRAJECTORY_RULES = ("arc", "sum")
"""How per-step ego displacements become waypoints (:func:`chain_displacements`)."""
ARC_REGULARIZATION = 0.5
"""[m] sigma of the "arc" rule's turn estimate; fitted on the synthetic train split's
constant-velocity extrapolations (0, 0.1, 0.25, 0.5, 1.0 m tried: 0.5 gave the lowest L2)."""
ARC_MAX_TURN = 0.5
"""[rad] largest heading change one step may add (1 rad/s at 0.5 s)."""


def step_heading_change(disp: np.ndarray, lidar_ahead: float = LIDAR2EGO_TRANSLATION[0],
                        sigma: float = ARC_REGULARIZATION) -> np.ndarray:  # fmt: skip
    """Heading change [rad] (left positive) of each step whose lidar-origin displacement
    INTO its frame, expressed in that frame, is ``disp`` (..., 2) [m] (lidar frame).

    The rear axle moves on an arc: chord c, heading change 2h, so in the arrival frame it
    moved ``c (cos h, -sin h)`` (ego frame, x forward, y left); the lidar origin,
    ``lidar_ahead`` = a [m] ahead of it, moved that plus ``a (1 - cos 2h, sin 2h)``. Hence
    ``e_x - 2a = cos h (c - 2a cos h)`` and ``e_y = -sin h (c - 2a cos h)`` for the ego-frame
    displacement e: ``tan h = -e_y / (e_x - 2a)``, exact at any speed. Near ``e_x = 2a``
    (chord 2a cos h: about 3.8 m/s at 0.5 s) the displacement does not depend on the turn,
    so the estimate is regularised, ``h = -atan(e_y q / (q^2 + sigma^2))`` with
    ``q = e_x - 2a``, and clipped to ``ARC_MAX_TURN``.
    """
    d = np.asarray(disp, dtype=np.float64)
    e_x, e_y = d[..., 1], -d[..., 0]  # lidar (x right, y forward) -> ego (x forward, y left)
    q = e_x - 2.0 * lidar_ahead
    turn = -2.0 * np.arctan(e_y * q / (q * q + sigma * sigma))
    return np.clip(turn, -ARC_MAX_TURN, ARC_MAX_TURN)


def chain_displacements(disp: np.ndarray, rule: str = "arc",
                        sigma: float = ARC_REGULARIZATION) -> np.ndarray:  # fmt: skip
    """Per-step lidar-origin displacements (..., S, 2) [m] -> waypoints (..., S, 2) [m] in
    the lidar frame of the step before the first (x right, y forward).

    ``"sum"``: the cumulative sum without rotation (OccWorld's and VAD's rule; exact only
    for displacements already expressed in that first frame, as ``gt_ego_fut_trajs``).

    ``"arc"``: each displacement is the one INTO its frame, expressed in that frame (the
    clean protocol's ego input and the world model's output in it); step k turns the frame
    by :func:`step_heading_change`, psi_k is the sum of those up to k, and the waypoints
    are ``sum_j R(psi_j) d_j``. Exact when the rear axle moves on arcs (piecewise constant
    curvature), the lidar sits on the ego's centre line (nuScenes: 0.94 m ahead of the
    rear axle) and ``sigma`` [m] (the turn estimate's regularisation) is 0.
    """
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim < 2 or d.shape[-1] != 2:
        raise ValueError(f"chain_displacements: expected (..., S, 2), got {d.shape}")
    if rule == "sum":
        return np.cumsum(d, axis=-2)
    if rule != "arc":
        raise ValueError(f"chain_displacements: rule {rule!r} is not one of {TRAJECTORY_RULES}")
    psi = np.cumsum(step_heading_change(d, sigma=sigma), axis=-1)  # (..., S) heading of frame k
    c, s = np.cos(psi), np.sin(psi)
    x, y = d[..., 0], d[..., 1]
    rotated = np.stack([c * x - s * y, s * x + c * y], axis=-1)  # (..., S, 2) first frame
    return np.cumsum(rotated, axis=-2)


def protocol_trajectory_rule(protocol: str) -> str:
    """The rule whose displacements a data protocol feeds: "sum" for "occworld" (the
    reference's out-of-frame displacements, its published rule), "arc" for "clean"."""
    return "sum" if protocol == "occworld" else "arc"


# --- Occ3D grid ---------------------------------------------------------------------


def voxel_centers(axis: int) -> np.ndarray:
    """Centres [m] of the Occ3D voxels along grid axis 0 (x), 1 (y) or 2 (z)."""
    return GRID_MIN[axis] + VOXEL_SIZE * (np.arange(GRID_SHAPE[axis]) + 0.5)


def points_to_voxel(points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Voxel indices (..., 3) int of ego-frame points (..., 3) [m], and an in-grid mask (...)."""
    idx = np.floor((np.asarray(points_ego) - np.asarray(GRID_MIN)) / VOXEL_SIZE).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(GRID_SHAPE)), axis=-1)
    return idx, inside
