"""occplan's planning-quality metrics: what the published collision metric does not see.

``docs/metrics.md``. Per plan (six waypoints at 0.5 s in the
current LIDAR frame, x right, y forward [m], tracking the LIDAR_TOP origin):

* **Footprint collision** (per step): the heading-aware ego rectangle
  (``EGO_LENGTH x EGO_WIDTH``, centred ``EGO_REAR_AXLE_TO_CENTER`` ahead of the
  rear axle) against a GT obstacle BEV mask of that step, in the current EGO
  frame (x forward, y left; the future frames already warped with the GT
  poses). A cell belongs to the footprint when its centre lies inside the
  rectangle (boundary included); the step collides if any such cell is an
  obstacle. Footprint cells outside the grid are not judged; a step with no
  footprint cell on the grid is left out of that step's denominator.
* **Off-road share** (per step): the fraction of footprint cells (on the grid)
  that are not drivable; a step is *off-road* when the share exceeds
  ``QualityConfig.offroad_threshold``.
* **Kinematic feasibility** (per plan) under a kinematic bicycle model
  (rear-axle reference, wheelbase ``EGO_WHEELBASE``): steering
  ``atan(L * yaw_rate / v)`` (judged where ``|v| >= min_speed_for_steer``),
  its rate, longitudinal acceleration and lateral acceleration ``v * yaw_rate``
  within :class:`FeasibilityLimits`; reported as the share of feasible plans and
  the worst violation (excess over a limit, in multiples of that limit).
* **Comfort** (per plan): nuPlan's six comfort checks (:class:`ComfortLimits`).
* **Progress**: arc length along the GT route (the polyline origin -> GT
  waypoints) of the plan's last waypoint projected onto it, over the route's
  length.

Kinematics. Waypoints are converted to the ego frame with ``lidar2ego``; the
heading is the plan's own (``heading_ego``, e.g. the MPC state) or, by
default, the heading of a kinematic bicycle whose lidar point follows the
waypoints (:func:`tractrix_heading`, starting at 0, the heading of the current
frame by definition): the rear axle trails the lidar point without sliding
sideways. (The direction of the lidar-point path, used before, also turns with
the point's own sideslip and flips when a stopping plan's last step is a few
centimetres: it rejected GT expert trajectories.) Rear-axle positions are the
lidar points minus the lidar mounting offset rotated by the heading. Derivatives are Savitzky-Golay
derivatives (``scipy.signal.savgol_filter``, polynomial order 2, as nuPlan
computes them) of the series current state + plan, prefixed by the history
rear-axle poses when given, so that the first segment is judged against the
actual current speed. Values are judged from the current time (index of t=0)
to the last waypoint but one: the last waypoint has no successor, so its
derivatives are one-sided extrapolations of the fitted quadratic, which
overshoot at 0.5 s spacing (an MPC plan whose own lateral acceleration peaked
at 3.97 m/s^2 read 7.3 m/s^2 there); the segment into the last waypoint still
enters the centred estimates of the one before.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from scipy.signal import savgol_filter

from occplan.constants import (
    EGO_LENGTH,
    EGO_MAX_ACCEL,
    EGO_MAX_STEER,
    EGO_MAX_STEER_RATE,
    EGO_MIN_ACCEL,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WHEELBASE,
    EGO_WIDTH,
    KEYFRAME_DT,
    NUM_FUTURE,
)
from occplan.errors import DataError
from occplan.geometry import lidar2ego_matrix
from occplan.metrics.planning import validate_trajectory
from occplan.metrics.results import at_t, avg_up_to_t, expand

MIN_STEP_M = 1e-3  # [m] displacement below which the path heading is held (standing still)


@dataclasses.dataclass(frozen=True)
class FeasibilityLimits:
    """Kinematic bicycle-model bounds: the vehicle's (``occplan.constants``, the same the
    MPC's :class:`controllers.VehicleLimits` default to), the lateral bound nuPlan's."""

    wheelbase_m: float = EGO_WHEELBASE  # [m]
    max_abs_steer_rad: float = EGO_MAX_STEER  # [rad] front-wheel angle
    max_abs_steer_rate_radps: float = EGO_MAX_STEER_RATE  # [rad/s]
    min_accel_mps2: float = EGO_MIN_ACCEL  # [m/s^2] longitudinal (braking)
    max_accel_mps2: float = EGO_MAX_ACCEL  # [m/s^2] longitudinal
    max_abs_lat_accel_mps2: float = 4.89  # [m/s^2]
    min_speed_for_steer_mps: float = 1.0  # [m/s] below: curvature undefined, steer not judged

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if f.name != "min_accel_mps2" and not getattr(self, f.name) > 0:
                raise ValueError(f"{f.name} must be > 0")
        if not self.min_accel_mps2 < 0:
            raise ValueError("min_accel_mps2 must be < 0")


@dataclasses.dataclass(frozen=True)
class ComfortLimits:
    """nuPlan comfort thresholds (``ego_is_comfortable``)."""

    min_lon_accel_mps2: float = -4.05  # [m/s^2]
    max_lon_accel_mps2: float = 2.40  # [m/s^2]
    max_abs_lat_accel_mps2: float = 4.89  # [m/s^2]
    max_abs_jerk_mps3: float = 8.37  # [m/s^3] derivative of the acceleration magnitude
    max_abs_lon_jerk_mps3: float = 4.13  # [m/s^3]
    max_abs_yaw_rate_radps: float = 0.95  # [rad/s]
    max_abs_yaw_accel_radps2: float = 1.93  # [rad/s^2]


@dataclasses.dataclass(frozen=True)
class QualityConfig:
    """Footprint, off-road and derivative settings of the quality metrics."""

    feasibility: FeasibilityLimits = FeasibilityLimits()
    comfort: ComfortLimits = ComfortLimits()
    dt_s: float = KEYFRAME_DT  # [s] waypoint spacing
    savgol_window: int = 3  # samples: 1 s at 2 Hz (nuPlan: 8 samples at 10 Hz, 0.7 s)
    savgol_polyorder: int = 2  # as nuPlan
    footprint_length_m: float = EGO_LENGTH  # [m]
    footprint_width_m: float = EGO_WIDTH  # [m]
    rear_axle_to_center_m: float = EGO_REAR_AXLE_TO_CENTER  # [m] footprint centre ahead of axle
    offroad_threshold: float = 0.5  # off-road step: share of footprint off drivable > this
    min_route_length_m: float = 1.0  # [m] shorter GT routes: progress ratio not defined
    use_history: bool = True  # prefix history rear-axle poses to the derivative series

    def __post_init__(self):
        if self.savgol_polyorder >= self.savgol_window or self.savgol_window < 3:
            raise ValueError("need 3 <= savgol_window and savgol_polyorder < savgol_window")
        if not (self.dt_s > 0 and self.footprint_length_m > 0 and self.footprint_width_m > 0):
            raise ValueError("dt_s and the footprint sides must be > 0")
        if not 0.0 <= self.offroad_threshold < 1.0:
            raise ValueError("offroad_threshold must lie in [0, 1)")


# --------------------------------------------------------------------------------------
# Frames and kinematics
# --------------------------------------------------------------------------------------


def lidar_to_ego_xy(points_lidar: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """(..., 2) lidar-frame ground points [m] -> ego frame (x forward, y left) [m]."""
    rot = lidar2ego[:2, :2]
    return points_lidar @ rot.T + lidar2ego[:2, 3]


def path_heading(points: np.ndarray, initial_heading: float = 0.0) -> np.ndarray:
    """Heading [rad] (N,) of a path (N, 2) [m]: direction of ``np.gradient`` (second order,
    also at the ends); point 0 keeps ``initial_heading``; where the path stands still
    (step below ``MIN_STEP_M``) the previous heading is held."""
    n = len(points)
    grad = np.gradient(points, axis=0, edge_order=2) if n >= 3 else np.diff(points, axis=0,
                                                                          prepend=points[:1])
    out = np.empty(n)
    out[0] = initial_heading
    for k in range(1, n):
        d = grad[k]
        moving = np.hypot(*(points[k] - points[k - 1])) >= MIN_STEP_M
        out[k] = np.arctan2(d[1], d[0]) if moving and np.hypot(*d) > 0 else out[k - 1]
    return np.unwrap(out)


TRACTRIX_SUBSTEPS = 16  # integration steps per waypoint segment of :func:`tractrix_heading`
MIN_MOUNT_AHEAD_M = 0.1  # [m] below: the tracked point is too near the axle to steer by


def tractrix_heading(points: np.ndarray, mount: np.ndarray, initial_heading: float = 0.0,
                     lead_in: np.ndarray | None = None,
                     substeps: int = TRACTRIX_SUBSTEPS) -> np.ndarray:
    """Heading [rad] (N,) of a rear-axle-referenced car whose point at body offset
    ``mount`` (mx, my) [m] (the lidar origin, mx > 0 ahead of the axle) passes through
    ``points`` (N, 2) [m] (ego frame, equal time steps), starting at ``initial_heading``.

    The rear axle cannot slide sideways (the kinematic bicycle), so a motion dp of the
    tracked point turns the car by ``dθ = dp_body_y / mx`` (dp_body: dp in the car's
    frame): the rear axle trails the point as a tractrix. The point's path between the
    samples is the cubic spline through ``lead_in`` (M, 2) (earlier positions, e.g. the
    history; shape only) and ``points``; the heading is integrated along it with the
    midpoint rule, ``substeps`` steps per segment. Unlike the direction of the point's
    path this stays defined while the car crawls, stops or reverses (a 2 cm last step of
    a stop read as a half turn), and it has no sideslip bias (atan(mx / R) on a circle of
    radius R).
    """
    from scipy.interpolate import CubicSpline

    pts = np.asarray(points, dtype=np.float64)
    lead = np.zeros((0, 2)) if lead_in is None else np.asarray(lead_in, dtype=np.float64)
    knots = np.vstack([lead, pts])
    n0 = len(lead)
    mx = float(mount[0])
    out = np.empty(len(pts))
    th = float(initial_heading)
    out[0] = th
    if len(pts) < 2:
        return out
    x = np.arange(len(knots), dtype=np.float64)
    path = CubicSpline(x, knots) if len(knots) >= 3 else None
    for k in range(1, len(pts)):
        u = np.linspace(n0 + k - 1, n0 + k, substeps + 1)
        if path is None:
            seg = pts[k - 1] + (u - u[0])[:, None] * (pts[k] - pts[k - 1])
        else:
            seg = path(u)
        for dp in np.diff(seg, axis=0):
            half = th + 0.5 * (-np.sin(th) * dp[0] + np.cos(th) * dp[1]) / mx
            th += (-np.sin(half) * dp[0] + np.cos(half) * dp[1]) / mx
        out[k] = th
    return out


@dataclasses.dataclass(frozen=True)
class Kinematics:
    """Rear-axle kinematics of a plan, ego frame, at times t (N,) [s] (t = 0: now)."""

    t: np.ndarray  # (N,) [s]
    rear_xy: np.ndarray  # (N, 2) [m]
    heading: np.ndarray  # (N,) [rad], unwrapped
    speed: np.ndarray  # (N,) [m/s] signed, along the heading
    lon_accel: np.ndarray  # (N,) [m/s^2]
    lat_accel: np.ndarray  # (N,) [m/s^2] speed * yaw rate
    jerk: np.ndarray  # (N,) [m/s^3] derivative of the acceleration magnitude
    lon_jerk: np.ndarray  # (N,) [m/s^3]
    yaw_rate: np.ndarray  # (N,) [rad/s]
    yaw_accel: np.ndarray  # (N,) [rad/s^2]
    steer: np.ndarray  # (N,) [rad], NaN where |speed| < min_speed_for_steer
    steer_rate: np.ndarray  # (N,) [rad/s], NaN where steer is undefined nearby

    def judged(self) -> np.ndarray:
        """Mask (N,) of the samples judged: now and the plan (t >= 0), except the last
        waypoint, whose derivatives are extrapolated (module docstring)."""
        return (self.t >= -1e-9) & (self.t < self.t[-1] - 1e-9)


def plan_kinematics(
    traj_lidar: np.ndarray,
    config: QualityConfig = QualityConfig(),
    heading_ego: np.ndarray | None = None,
    history_poses: np.ndarray | None = None,
    lidar2ego: np.ndarray | None = None,
) -> Kinematics:
    """Kinematics of a plan (T, 2) lidar waypoints [m] (module docstring for the method).

    heading_ego (T,) [rad] optional plan headings in the current ego frame;
    history_poses (H, 4, 4) optional ``T_ego_t <- ego_{t-H+1+i}`` (the last is now).
    """
    l2e = lidar2ego_matrix() if lidar2ego is None else np.asarray(lidar2ego, dtype=np.float64)
    if l2e.shape != (4, 4) or not np.all(np.isfinite(l2e)):
        raise DataError(f"lidar2ego: expected a finite (4, 4) matrix, got {l2e.shape}")
    t_steps = traj_lidar.shape[0]
    pts = lidar_to_ego_xy(np.vstack([np.zeros((1, 2)), traj_lidar]), l2e)  # (T+1, 2) lidar pt
    if heading_ego is not None:
        h = np.asarray(heading_ego, dtype=np.float64)
        if h.shape != (t_steps,) or not np.all(np.isfinite(h)):
            raise DataError(f"heading_ego: expected finite ({t_steps},), got {h.shape}")
        heading = np.unwrap(np.concatenate([[0.0], h]))
    mount = l2e[:2, 3]  # lidar origin in the ego (rear-axle) frame at heading 0
    past = np.zeros((0, 4, 4))
    if history_poses is not None and config.use_history:
        hp = np.asarray(history_poses, dtype=np.float64)
        if hp.ndim != 3 or hp.shape[1:] != (4, 4) or not np.all(np.isfinite(hp)):
            raise DataError(f"history_poses: expected finite (H, 4, 4), got {hp.shape}")
        past = hp[:-1]  # the last history pose is the current frame itself
    past_yaw = np.arctan2(past[:, 1, 0], past[:, 0, 0])
    if heading_ego is None:
        if mount[0] >= MIN_MOUNT_AHEAD_M:
            pc, ps = np.cos(past_yaw), np.sin(past_yaw)
            past_lidar = past[:, :2, 3] + np.stack([pc * mount[0] - ps * mount[1],
                                                    ps * mount[0] + pc * mount[1]], axis=-1)
            heading = tractrix_heading(pts, mount, 0.0, lead_in=past_lidar)
        else:
            heading = path_heading(pts, 0.0)
    c, s = np.cos(heading), np.sin(heading)
    rear = pts - np.stack([c * mount[0] - s * mount[1], s * mount[0] + c * mount[1]], axis=-1)
    rear[0] = 0.0  # exactly the ego origin now
    t = config.dt_s * np.arange(t_steps + 1)
    if len(past):
        rear = np.vstack([past[:, :2, 3], rear])
        heading = np.unwrap(np.concatenate([past_yaw, heading]))
        t = config.dt_s * np.arange(-len(past), t_steps + 1)
    return _derivatives(t, rear, heading, config)


def _derivatives(t, rear, heading, config: QualityConfig) -> Kinematics:
    n = len(t)
    w = min(config.savgol_window, n if n % 2 else n - 1)
    order = min(config.savgol_polyorder, w - 1)

    def d(y):
        return savgol_filter(y, w, order, deriv=1, delta=config.dt_s, mode="interp")

    vx, vy = d(rear[:, 0]), d(rear[:, 1])
    speed = vx * np.cos(heading) + vy * np.sin(heading)
    yaw_rate = d(heading)
    yaw_accel = d(yaw_rate)
    lon_accel = d(speed)
    lat_accel = speed * yaw_rate
    jerk = d(np.hypot(lon_accel, lat_accel))
    lon_jerk = d(lon_accel)
    fl = config.feasibility
    moving = np.abs(speed) >= fl.min_speed_for_steer_mps
    with np.errstate(divide="ignore", invalid="ignore"):
        steer = np.where(moving, np.arctan(fl.wheelbase_m * yaw_rate / speed), np.nan)
    steer_rate = np.full(n, np.nan)
    if n >= 2:  # central differences where both neighbours are defined
        g = np.gradient(np.where(moving, steer, 0.0), config.dt_s)
        ok = moving.copy()
        ok[1:] &= moving[:-1]
        ok[:-1] &= moving[1:]
        steer_rate = np.where(ok, g, np.nan)
    return Kinematics(t, rear, heading, speed, lon_accel, lat_accel, jerk, lon_jerk,
                      yaw_rate, yaw_accel, steer, steer_rate)  # fmt: skip


def _excess(values: np.ndarray, lo: float, hi: float) -> float:
    """Largest excess of ``values`` beyond [lo, hi] in multiples of the violated bound."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return 0.0
    over = (v.max() - hi) / abs(hi) if v.max() > hi else 0.0
    under = (lo - v.min()) / abs(lo) if v.min() < lo else 0.0
    return float(max(over, under, 0.0))


def feasibility_violations(kin: Kinematics, limits: FeasibilityLimits) -> dict[str, float]:
    """Per-constraint worst excess (0 = satisfied) over the judged samples."""
    m = kin.judged()
    return {
        "steer": _excess(kin.steer[m], -limits.max_abs_steer_rad, limits.max_abs_steer_rad),
        "steer_rate": _excess(
            kin.steer_rate[m], -limits.max_abs_steer_rate_radps, limits.max_abs_steer_rate_radps
        ),
        "accel": _excess(kin.lon_accel[m], limits.min_accel_mps2, limits.max_accel_mps2),
        "lat_accel": _excess(
            kin.lat_accel[m], -limits.max_abs_lat_accel_mps2, limits.max_abs_lat_accel_mps2
        ),
    }


def comfort_violations(kin: Kinematics, limits: ComfortLimits) -> dict[str, float]:
    """nuPlan's six comfort checks: per-check worst excess (0 = comfortable)."""
    m = kin.judged()
    sym = {
        "lat_accel": (kin.lat_accel, limits.max_abs_lat_accel_mps2),
        "jerk": (kin.jerk, limits.max_abs_jerk_mps3),
        "lon_jerk": (kin.lon_jerk, limits.max_abs_lon_jerk_mps3),
        "yaw_rate": (kin.yaw_rate, limits.max_abs_yaw_rate_radps),
        "yaw_accel": (kin.yaw_accel, limits.max_abs_yaw_accel_radps2),
    }
    out = {"lon_accel": _excess(kin.lon_accel[m], limits.min_lon_accel_mps2,
                                limits.max_lon_accel_mps2)}  # fmt: skip
    out |= {k: _excess(v[m], -b, b) for k, (v, b) in sym.items()}
    return out


# --------------------------------------------------------------------------------------
# Footprint against BEV masks
# --------------------------------------------------------------------------------------


def footprint_cells(
    center_xy: np.ndarray,
    heading: float,
    length: float,
    width: float,
    origin: tuple[float, float],
    resolution: float,
    shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray, int]:
    """Grid cells (i, j) whose centres lie in a rotated rectangle (ego frame, [m]).

    Returns (i, j) int arrays of the cells on the grid and the number of cells of
    the rectangle that fall off the grid.
    """
    c, s = np.cos(heading), np.sin(heading)
    hx = 0.5 * (abs(c) * length + abs(s) * width)  # half extents of the bounding box
    hy = 0.5 * (abs(s) * length + abs(c) * width)
    i_lo = int(np.ceil((center_xy[0] - hx - origin[0]) / resolution - 0.5))
    i_hi = int(np.floor((center_xy[0] + hx - origin[0]) / resolution - 0.5))
    j_lo = int(np.ceil((center_xy[1] - hy - origin[1]) / resolution - 0.5))
    j_hi = int(np.floor((center_xy[1] + hy - origin[1]) / resolution - 0.5))
    ii, jj = np.meshgrid(np.arange(i_lo, i_hi + 1), np.arange(j_lo, j_hi + 1), indexing="ij")
    dx = origin[0] + (ii + 0.5) * resolution - center_xy[0]
    dy = origin[1] + (jj + 0.5) * resolution - center_xy[1]
    eps = 1e-9
    inside = (np.abs(dx * c + dy * s) <= length / 2 + eps) & (
        np.abs(-dx * s + dy * c) <= width / 2 + eps
    )
    on_grid = (ii >= 0) & (ii < shape[0]) & (jj >= 0) & (jj < shape[1])
    keep = inside & on_grid
    return ii[keep], jj[keep], int((inside & ~on_grid).sum())


def _validate_masks(obstacle, drivable, num_steps: int):
    obs = np.asarray(obstacle)
    drv = np.asarray(drivable)
    if obs.ndim != 3 or obs.shape[0] != num_steps:
        raise DataError(f"obstacle: expected ({num_steps}, H, W) bool, got {obs.shape}")
    if drv.shape != obs.shape:
        raise DataError(f"drivable: expected shape {obs.shape}, got {drv.shape}")
    if obs.dtype != np.bool_ or drv.dtype != np.bool_:
        raise DataError(f"obstacle / drivable: expected bool masks, got {obs.dtype}, {drv.dtype}")
    return obs, drv


# --------------------------------------------------------------------------------------
# Per-sample metrics and accumulator
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class QualitySampleMetrics:
    """Per-sample quality metrics (per-step arrays are (T,), NaN where not judged)."""

    collision: np.ndarray  # (T,) float 1/0, NaN: footprint off the grid or no masks
    offroad_share: np.ndarray  # (T,) [0, 1], NaN likewise
    feasible: bool
    feasibility: dict[str, float]  # per-constraint worst excess, in multiples of the limit
    comfortable: bool
    comfort: dict[str, float]
    progress_ratio: float  # [0, 1], NaN when the GT route is too short
    kinematics: Kinematics


def quality_metrics(
    traj_lidar: Any,
    gt_traj: Any,
    gt_traj_mask: Any,
    obstacle: Any = None,
    drivable: Any = None,
    origin: tuple[float, float] | None = None,
    resolution: float | None = None,
    heading_ego: Any = None,
    history_poses: Any = None,
    lidar2ego: Any = None,
    config: QualityConfig = QualityConfig(),
) -> QualitySampleMetrics:
    """All quality metrics of one plan.

    traj_lidar, gt_traj (T, 2) [m] cumulative lidar-frame waypoints; gt_traj_mask (T,);
    obstacle, drivable (T, H, W) bool masks in the current ego frame (axis 0 = x
    forward, axis 1 = y left), grid lower corner ``origin`` [m] and ``resolution`` [m]
    (masks None: footprint metrics not judged); heading_ego (T,) [rad] optional;
    history_poses (H, 4, 4) optional; lidar2ego (4, 4) optional (default: nuScenes).
    """
    traj = validate_trajectory("traj_lidar", traj_lidar)
    t_steps = traj.shape[0]
    gt = validate_trajectory("gt_traj", gt_traj, t_steps)
    mask = np.asarray(gt_traj_mask, dtype=np.float64)
    if mask.shape != (t_steps,):
        raise DataError(f"gt_traj_mask: expected shape ({t_steps},), got {mask.shape}")
    kin = plan_kinematics(traj, config, heading_ego, history_poses, lidar2ego)
    # --- footprint collision and off-road, per future step ---
    collision = np.full(t_steps, np.nan)
    offroad = np.full(t_steps, np.nan)
    if obstacle is not None:
        if origin is None or resolution is None or not resolution > 0:
            raise DataError("masks given without a valid origin / resolution")
        obs, drv = _validate_masks(obstacle, drivable, t_steps)
        now = int(np.argmin(np.abs(kin.t)))  # index of t = 0
        for k in range(t_steps):
            idx = now + 1 + k
            h = kin.heading[idx]
            centre = kin.rear_xy[idx] + config.rear_axle_to_center_m * np.array(
                [np.cos(h), np.sin(h)]
            )
            ii, jj, _ = footprint_cells(centre, h, config.footprint_length_m,
                                        config.footprint_width_m, origin, resolution,
                                        obs.shape[1:])  # fmt: skip
            if ii.size:
                collision[k] = float(obs[k, ii, jj].any())
                offroad[k] = float((~drv[k, ii, jj]).mean())
    fviol = feasibility_violations(kin, config.feasibility)
    cviol = comfort_violations(kin, config.comfort)
    progress = progress_ratio(traj, gt, mask, config.min_route_length_m)
    return QualitySampleMetrics(
        collision, offroad, all(v == 0 for v in fviol.values()), fviol,
        all(v == 0 for v in cviol.values()), cviol, progress, kin,
    )  # fmt: skip


def progress_ratio(traj: np.ndarray, gt: np.ndarray, gt_mask: np.ndarray, min_len: float):
    """Arc length along the GT route (origin + valid GT waypoints) reached by the plan's
    last waypoint (its projection), over the route length; NaN if shorter than min_len."""
    valid = np.cumprod(gt_mask == 1).astype(bool)  # the valid prefix
    route = np.vstack([np.zeros((1, 2)), gt[valid]])
    seg = np.diff(route, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    total = float(seg_len.sum())
    if total < min_len:
        return float("nan")
    p = traj[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.clip(np.einsum("ij,ij->i", p - route[:-1], seg) / seg_len**2, 0.0, 1.0)
    u = np.where(seg_len > 0, u, 0.0)
    foot = route[:-1] + u[:, None] * seg
    dist = np.hypot(*(foot - p).T)
    best = int(np.argmin(dist))
    s = float(seg_len[:best].sum() + u[best] * seg_len[best])
    return s / total


class QualityAccumulator:
    """Streaming quality metrics over a split; ``merge`` combines shards exactly."""

    def __init__(self, config: QualityConfig = QualityConfig()):
        self.config = config
        t = NUM_FUTURE
        self.num_plans = 0
        self.num_without_maps = 0
        self.col_count = np.zeros(t, dtype=np.int64)
        self.col_scored = np.zeros(t, dtype=np.int64)
        self.offroad_share_sum = np.zeros(t)
        self.offroad_count = np.zeros(t, dtype=np.int64)
        self.feasible_count = 0
        self.comfort_count = 0
        self.worst_violation = 0.0
        self.infeasible_by = {k: 0 for k in ("steer", "steer_rate", "accel", "lat_accel")}
        self.uncomfortable_by = {
            k: 0 for k in ("lon_accel", "lat_accel", "jerk", "lon_jerk", "yaw_rate", "yaw_accel")
        }
        self.progress_sum = 0.0
        self.progress_count = 0

    def add(self, traj_lidar, gt_traj, gt_traj_mask, obstacle=None, drivable=None, origin=None,
            resolution=None, heading_ego=None, history_poses=None,
            lidar2ego=None) -> QualitySampleMetrics:  # fmt: skip
        """Score one plan (arguments as :func:`quality_metrics`) and accumulate it."""
        m = quality_metrics(traj_lidar, gt_traj, gt_traj_mask, obstacle, drivable, origin,
                            resolution, heading_ego, history_poses, lidar2ego,
                            self.config)  # fmt: skip
        scored = np.isfinite(m.collision)
        self.num_plans += 1
        self.num_without_maps += int(obstacle is None)
        self.col_count += np.where(scored, m.collision, 0).astype(np.int64)
        self.col_scored += scored
        self.offroad_share_sum += np.where(scored, m.offroad_share, 0.0)
        off = np.nan_to_num(m.offroad_share) > self.config.offroad_threshold
        self.offroad_count += scored & off
        self.feasible_count += int(m.feasible)
        self.comfort_count += int(m.comfortable)
        self.worst_violation = max(self.worst_violation, max(m.feasibility.values()))
        for k, v in m.feasibility.items():
            self.infeasible_by[k] += int(v > 0)
        for k, v in m.comfort.items():
            self.uncomfortable_by[k] += int(v > 0)
        if np.isfinite(m.progress_ratio):
            self.progress_sum += m.progress_ratio
            self.progress_count += 1
        return m

    def add_sample(self, traj_lidar, sample: Any, gt_maps: Any = None,
                   heading_ego=None) -> QualitySampleMetrics:  # fmt: skip
        """``add`` with GT from a PlanningSample-like ``sample`` and masks from a CostMaps-like
        ``gt_maps`` (``obstacle``, ``drivable``, ``origin``, ``resolution``), or None."""
        try:
            gt, gt_mask = sample.gt_traj, sample.gt_traj_mask
            hist = getattr(sample, "history_poses", None)
            l2e = getattr(sample, "lidar2ego", None)
            if gt_maps is None:
                return self.add(traj_lidar, gt, gt_mask, heading_ego=heading_ego,
                                history_poses=hist, lidar2ego=l2e)  # fmt: skip
            return self.add(traj_lidar, gt, gt_mask, gt_maps.obstacle, gt_maps.drivable,
                            tuple(gt_maps.origin), float(gt_maps.resolution), heading_ego,
                            hist, l2e)  # fmt: skip
        except AttributeError as err:
            raise DataError(f"quality: missing sample / map field ({err})") from None

    def merge(self, other: QualityAccumulator) -> QualityAccumulator:
        if not isinstance(other, QualityAccumulator) or other.config != self.config:
            raise DataError("merge: expected a QualityAccumulator with the same config")
        for name in ("num_plans", "num_without_maps", "feasible_count", "comfort_count",
                     "progress_sum", "progress_count"):  # fmt: skip
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.col_count += other.col_count
        self.col_scored += other.col_scored
        self.offroad_share_sum += other.offroad_share_sum
        self.offroad_count += other.offroad_count
        self.worst_violation = max(self.worst_violation, other.worst_violation)
        for k in self.infeasible_by:
            self.infeasible_by[k] += other.infeasible_by[k]
        for k in self.uncomfortable_by:
            self.uncomfortable_by[k] += other.uncomfortable_by[k]
        return self

    def per_step(self) -> dict[str, np.ndarray]:
        """Per-step footprint collision, off-road share and off-road rate [%] (NaN: none)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            n = np.where(self.col_scored > 0, self.col_scored, np.nan)
            return {
                "collision": 100.0 * self.col_count / n,
                "offroad_share": 100.0 * self.offroad_share_sum / n,
                "offroad": 100.0 * self.offroad_count / n,
            }

    def summary(self) -> dict[str, float]:
        s = self.per_step()
        out: dict[str, float] = {}
        out |= expand("quality.col_footprint_at_t", at_t(s["collision"]))
        out |= expand("quality.col_footprint_avg_up_to_t", avg_up_to_t(s["collision"]))
        out |= expand("quality.offroad_share_at_t", at_t(s["offroad_share"]))
        out |= expand("quality.offroad_share_avg_up_to_t", avg_up_to_t(s["offroad_share"]))
        out |= expand("quality.offroad_at_t", at_t(s["offroad"]))
        out |= expand("quality.offroad_avg_up_to_t", avg_up_to_t(s["offroad"]))
        n = self.num_plans
        out["quality.feasible_rate"] = 100.0 * self.feasible_count / n if n else float("nan")
        out["quality.worst_violation"] = self.worst_violation if n else float("nan")
        out["quality.comfort_rate"] = 100.0 * self.comfort_count / n if n else float("nan")
        out["quality.progress_ratio"] = (
            100.0 * self.progress_sum / self.progress_count if self.progress_count else float("nan")
        )
        return out

    def counts(self) -> dict[str, int]:
        out = {"quality.num_plans": self.num_plans,
               "quality.num_without_maps": self.num_without_maps,
               "quality.num_progress_scored": self.progress_count}  # fmt: skip
        out |= {f"quality.infeasible.{k}": v for k, v in self.infeasible_by.items()}
        out |= {f"quality.uncomfortable.{k}": v for k, v in self.uncomfortable_by.items()}
        return out
