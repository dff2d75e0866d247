"""Driving a plan through the kinematic bicycle model (:mod:`controllers.vehicle`).

Plans with controls (the MPC's) are applied as they are, held per control step; plans
without (the learned plan, rule planners, a plans file) are tracked by pure pursuit for
the steering and a speed P-controller with a position term for the acceleration, both
saturated to the vehicle's limits (:func:`controllers.vehicle.saturate_controls`).
All poses here are rear-axle world poses (:mod:`occplan.sim.frames`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.vehicle import VehicleLimits, saturate_controls
from occplan.constants import KEYFRAME_DT


@dataclass(frozen=True)
class TrackerConfig:
    """Pure pursuit + speed control of a waypoint plan."""

    lookahead_time: float = 0.8  # [s] pure-pursuit look-ahead distance per m/s of speed
    min_lookahead: float = 3.0  # [m] look-ahead at low speed
    speed_gain: float = 1.5  # [1/s] acceleration per m/s of speed error
    position_gain: float = 0.5  # [1/s^2] acceleration per m of along-path position error
    preview: float = 0.2  # [s] the speed reference is read this far ahead


def plan_reference(ego: np.ndarray, waypoints_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tracked reference of a plan: points (7, 2) [m] (the ego's rear axle at 0 s,
    then the 6 rear-axle waypoints) and their arc lengths (7,) [m] at 0, 0.5 .. 3.0 s."""
    pts = np.concatenate([np.asarray(ego[:2], dtype=np.float64)[None], waypoints_world])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return pts, s


def track_step(ego: np.ndarray, ref_pts: np.ndarray, ref_s: np.ndarray, t: float,
               travelled: float, limits: VehicleLimits, config: TrackerConfig,
               dt: float) -> np.ndarray:  # fmt: skip
    """(2,) control (accel [m/s^2], steer rate [rad/s]) that tracks the reference ``t``
    seconds after it was made, the ego having travelled ``travelled`` [m] along it."""
    x, y, yaw, v, steer = (float(e) for e in ego)
    times = KEYFRAME_DT * np.arange(len(ref_s))
    s_ref = float(np.interp(t + dt, times, ref_s))
    t_p = t + config.preview
    k = min(int(t_p / KEYFRAME_DT), len(ref_s) - 2)
    v_ref = (ref_s[k + 1] - ref_s[k]) / KEYFRAME_DT
    accel = config.speed_gain * (v_ref - v) + config.position_gain * (s_ref - travelled)
    if ref_s[-1] < 0.2:  # a standstill plan
        accel = limits.min_accel if v > 0.05 else min(accel, 0.0)
    # pure pursuit on the reference polyline, extended along its last segment
    ld = max(config.min_lookahead, config.lookahead_time * v)
    goal_s = travelled + ld
    if goal_s <= ref_s[-1]:
        gx = np.interp(goal_s, ref_s, ref_pts[:, 0])
        gy = np.interp(goal_s, ref_s, ref_pts[:, 1])
    else:
        seg = ref_pts[-1] - ref_pts[-2]
        n = np.linalg.norm(seg)
        d = np.array([math.cos(yaw), math.sin(yaw)]) if n < 1e-6 else seg / n
        gx, gy = ref_pts[-1] + d * (goal_s - ref_s[-1])
    dx, dy = gx - x, gy - y
    alpha = math.atan2(dy, dx) - yaw
    dist = max(math.hypot(dx, dy), 1e-3)
    target = math.atan(2.0 * limits.wheelbase * math.sin(alpha) / dist)
    if ref_s[-1] < 0.2:
        target = steer
    target = float(np.clip(target, -limits.max_steer, limits.max_steer))
    rate = (target - steer) / dt
    return np.array([accel, rate])


def drive(ego: np.ndarray, control: np.ndarray, limits: VehicleLimits, dt: float) -> np.ndarray:
    """(5,) the next rear-axle state after one step of ``control`` (2,), saturated to the
    vehicle's limits (the bicycle model of the MPC)."""
    _, states = saturate_controls(np.asarray(ego, dtype=np.float64),
                                  np.asarray(control, dtype=np.float64)[None], dt, limits)
    return states[1]
