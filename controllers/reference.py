"""Conversions between the learned plan's frame and the MPC's, in one place.

* The learned plan, the GT trajectory and every published metric use the
  LIDAR_TOP origin in the current LIDAR frame (x right, y forward), 6
  waypoints at 0.5 s: ``traj_lidar`` (6, 2) [m].
* The MPC uses REAR-AXLE poses in the current EGO frame (x forward, y left):
  ``poses_ego`` (T, 3) ``(x [m], y [m], yaw [rad])``.

The lidar origin sits at a fixed body offset from the rear axle (the
translation of lidar2ego, about 0.94 m ahead), so converting a point needs the
heading at that point. The heading is estimated from the path itself
(:func:`path_headings`); the vehicle's yaw differs from the lidar origin's
path tangent by the side-slip ``atan(l * curvature)`` in a turn (under 0.03 rad
for curvatures below 0.03 1/m): a documented approximation.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.vehicle import VehicleLimits, VehicleState
from occplan.constants import KEYFRAME_DT, NUM_FUTURE
from occplan.errors import DataError
from occplan.geometry import invert_se3, lidar2ego_matrix, transform_points
from occplan.validate import float_array

# Path segments shorter than this carry no usable heading: the previous heading is kept.
MIN_HEADING_DISPLACEMENT = 0.1  # [m]


def _check_xy(name: str, arr: np.ndarray, cols: int) -> np.ndarray:
    arr = float_array(name, arr, (None, cols))
    if arr.shape[0] < 1:
        raise DataError(f"{name}: expected at least one row of shape (N, {cols}), got none")
    return arr


def _lidar_offset_body(lidar2ego: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) lidar2ego, and the lidar origin (2,) [m] in the ego body frame (x fwd, y left)."""
    T = lidar2ego_matrix() if lidar2ego is None else np.asarray(lidar2ego, dtype=np.float64)
    if T.shape != (4, 4):
        raise DataError(f"lidar2ego: expected a (4, 4) matrix, got {T.shape}")
    return T, T[:2, 3].copy()


def path_headings(points: np.ndarray, start_heading: float = 0.0) -> np.ndarray:
    """Heading [rad] at each of points (T, 2) of a path starting at points[0] with start_heading.

    Interior points use the central chord ``p[i+1] - p[i-1]``, the last point the
    backward chord; chords shorter than ``MIN_HEADING_DISPLACEMENT`` keep the
    previous heading (a car standing still keeps its yaw). Returns (T,) with
    ``headings[0] = start_heading``; the result is unwrapped (continuous).
    """
    points = np.asarray(points, dtype=np.float64)
    n = points.shape[0]
    fwd = np.empty(n)
    fwd[0] = start_heading
    for i in range(1, n):
        j = min(i + 1, n - 1)
        chord = points[j] - points[i - 1]
        if np.hypot(*chord) < MIN_HEADING_DISPLACEMENT:
            chord = points[i] - points[i - 1]
        if np.hypot(*chord) < MIN_HEADING_DISPLACEMENT:
            fwd[i] = fwd[i - 1]
        else:
            ang = math.atan2(chord[1], chord[0])
            fwd[i] = fwd[i - 1] + (ang - fwd[i - 1] + math.pi) % (2 * math.pi) - math.pi
    return fwd


def lidar_waypoints_to_rear_axle(traj_lidar: np.ndarray, lidar2ego: np.ndarray | None = None
                                 ) -> np.ndarray:  # fmt: skip
    """Lidar-origin waypoints (T, 2) in the current lidar frame -> rear-axle poses (T, 3), ego.

    The path starts at the current lidar origin (heading 0 in the ego frame);
    headings come from :func:`path_headings` on the lidar-origin path; the rear
    axle is the lidar point minus the body offset rotated by that heading.
    """
    traj_lidar = _check_xy("traj_lidar", traj_lidar, 2)
    T, off = _lidar_offset_body(lidar2ego)
    pts3 = np.concatenate([traj_lidar, np.zeros((traj_lidar.shape[0], 1))], axis=1)
    p_ego = transform_points(T, pts3)[:, :2]  # (T, 2) lidar origin in the ego frame
    path = np.concatenate([off[None], p_ego], axis=0)
    yaw = path_headings(path, 0.0)[1:]
    c, s = np.cos(yaw), np.sin(yaw)
    rear_x = p_ego[:, 0] - (c * off[0] - s * off[1])
    rear_y = p_ego[:, 1] - (s * off[0] + c * off[1])
    return np.stack([rear_x, rear_y, yaw], axis=-1)


def rear_axle_to_lidar_waypoints(poses_ego: np.ndarray, lidar2ego: np.ndarray | None = None
                                 ) -> np.ndarray:  # fmt: skip
    """Rear-axle poses (T, 3) in the ego frame -> lidar-origin waypoints (T, 2), lidar frame.

    Exact inverse of :func:`lidar_waypoints_to_rear_axle` when the poses' yaw is
    the one that function estimated; uses the poses' own yaw (e.g. the MPC state).
    """
    poses_ego = _check_xy("poses_ego", poses_ego, 3)
    T, off = _lidar_offset_body(lidar2ego)
    c, s = np.cos(poses_ego[:, 2]), np.sin(poses_ego[:, 2])
    px = poses_ego[:, 0] + c * off[0] - s * off[1]
    py = poses_ego[:, 1] + s * off[0] + c * off[1]
    pts3 = np.stack([px, py, np.full_like(px, T[2, 3])], axis=-1)
    return transform_points(invert_se3(T), pts3)[:, :2]


def estimate_initial_state(history_disp_lidar: np.ndarray, limits: VehicleLimits | None = None,
                           yaw_change: float | None = None, dt: float = KEYFRAME_DT,
                           lidar2ego: np.ndarray | None = None) -> VehicleState:  # fmt: skip
    """Current rear-axle state from the history ego displacements.

    history_disp_lidar (T, 2) [m]: displacement INTO each history frame, expressed
    in that frame's lidar frame (the world model's ego input); the last row is
    the displacement into the current frame. Rules:

    * pose: the origin of the ego frame, yaw 0 (the planning frame is the current ego frame);
    * speed at the current frame, not half a step before it: a displacement's length / dt
      is the mean speed over its step, i.e. (at constant acceleration) the speed at the
      step's midpoint, dt / 2 ago. With two or more rows the last two give the
      acceleration a = (v_last - v_prev) / dt, clipped to [min_accel, max_accel], and
      speed = v_last + a * dt / 2 (at 6 m/s^2 braking the mean speed is 1.5 m/s too high);
      with one row speed = v_last. Clipped to the speed limits;
    * steering: with ``yaw_change`` [rad] (the heading change over the last step,
      from the ego poses) the curvature ``yaw_change / arc`` gives
      ``steer = atan(wheelbase * curvature)``, clipped to +-max_steer; without it
      (displacements alone do not determine the turn) ``steer = 0``.
    """
    limits = limits or VehicleLimits()
    hist = _check_xy("history_disp_lidar", history_disp_lidar, 2)
    T, _ = _lidar_offset_body(lidar2ego)
    d_ego = T[:2, :2] @ hist[-1]  # rotation only: a displacement
    arc = float(np.hypot(*d_ego))
    v = arc / dt
    if hist.shape[0] >= 2:
        accel = (v - float(np.hypot(*hist[-2])) / dt) / dt  # lengths: frames do not matter
        v += 0.5 * dt * min(max(accel, limits.min_accel), limits.max_accel)
    v = min(max(v, limits.min_speed), limits.max_speed)
    steer = 0.0
    if yaw_change is not None:
        if not math.isfinite(yaw_change):
            raise DataError(f"estimate_initial_state: yaw_change must be finite, got {yaw_change}")
        if arc > MIN_HEADING_DISPLACEMENT:
            steer = math.atan(limits.wheelbase * yaw_change / arc)
            steer = min(max(steer, -limits.max_steer), limits.max_steer)
    return VehicleState(0.0, 0.0, 0.0, v, steer)


def waypoint_times(num: int = NUM_FUTURE, dt: float = KEYFRAME_DT) -> np.ndarray:
    """Times (num,) [s] of the learned waypoints: 0.5, 1.0, ..., 3.0."""
    return dt * np.arange(1, num + 1)


def interpolate_reference(initial_state: VehicleState, reference: np.ndarray, times: np.ndarray,
                          ref_times: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Reference at MPC step times: (x, y, yaw, v) rows (len(times), 4), planning ego frame.

    reference (6, 3) rear-axle poses at ``ref_times`` (default 0.5 .. 3.0 s); the
    path starts at the initial state's pose at t = 0. Positions and unwrapped
    yaw are interpolated linearly in time; the reference speed of each 0.5 s
    segment is its chord length / 0.5 s (the initial speed at t = 0),
    interpolated linearly between segment midpoints. Times beyond the last
    waypoint hold the last pose.
    """
    ref_times = waypoint_times(reference.shape[0]) if ref_times is None else ref_times
    t = np.concatenate([[0.0], ref_times])
    x0 = initial_state.as_array()
    xy = np.concatenate([x0[None, :2], reference[:, :2]], axis=0)
    yaw = np.concatenate([[x0[2]], reference[:, 2]])
    yaw = x0[2] + np.concatenate([[0.0], np.cumsum((np.diff(yaw) + np.pi) % (2 * np.pi) - np.pi)])
    seg_v = np.hypot(*np.diff(xy, axis=0).T) / np.diff(t)
    v_t = np.concatenate([[0.0], 0.5 * (t[:-1] + t[1:]), [t[-1]]])
    v_v = np.concatenate([[x0[3]], seg_v, [seg_v[-1]]])
    return np.stack(
        [np.interp(times, t, xy[:, 0]), np.interp(times, t, xy[:, 1]), np.interp(times, t, yaw),
         np.interp(times, v_t, v_v)],
        axis=-1,
    )  # fmt: skip
