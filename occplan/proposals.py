"""Proposals and their scoring in the manner of PDM-Closed: the machinery the rule-based
planners (:mod:`occplan.rule_planners`) and the MPC's candidate-set reference
(:mod:`occplan.planner`, ``PlannerConfig.reference: candidates``) share.

PDM-Closed's planning step (tuplan_garage, ``abstract_pdm_closed_planner``) in stages, each
a small component:

1. **Path** (:class:`Path`): the route's centreline ahead of the ego, or, without a map
   (open-loop logs), the constant-velocity path (:func:`constant_velocity_path`: the last
   step's heading and turn held), or a given plan's path (:func:`plan_path`).
2. **Proposals** (:func:`generate_proposals`): the path shifted sideways by each lateral
   offset (reached smoothly), times each target speed (fractions of a target: the speed
   limit, or the current speed where none is known; 0 brakes to a stop), each
   forward-simulated at 0.1 s with IDM along its path behind the nearest leader a
   :class:`Leaders` component reports (:class:`ObjectLeaders`: objects' constant-velocity
   forecast; :class:`CostMapLeaders`: the cost maps' first blocked point on the path).
3. **Scoring** (:func:`score_trajectories`): multiplicative penalties (at-fault collision,
   off the drivable area where known) times a weighted mean of progress (relative to the
   best collision-free trajectory), time-to-collision and comfort (nuPlan's thresholds).
   Collision is judged by a :class:`Judge`: :class:`ObjectJudge` on object boxes,
   :class:`CostMapJudge` on a forecast's cost maps. A colliding trajectory never outscores
   a collision-free one.
4. The best trajectory's waypoints at 0.5 .. 3.0 s are the plan.

Frames: everything here is in the current LIDAR frame (x right, y forward) [m]; headings
are lidar-frame yaws [rad] (forward is pi/2); the ego reference point is the lidar origin
(the plan's waypoints), its box centre lies ``EGO_LIDAR_TO_CENTER`` ahead of it. The cost
maps are in the current EGO frame (:func:`lidar_to_rear_axle` converts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from occplan.constants import (
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    KEYFRAME_DT,
    LIDAR2EGO_TRANSLATION,
    LIDAR2EGO_YAW,
    NUM_FUTURE,
)
from occplan.data.types import TrackedObjects
from occplan.errors import ConfigError
from occplan.metrics.at_fault import BoxState, is_at_fault

EGO_LIDAR_TO_CENTER = EGO_REAR_AXLE_TO_CENTER - LIDAR2EGO_TRANSLATION[0]
"""[m] the ego box centre ahead of the lidar origin along the heading (0.44 m)."""
FORWARD = math.pi / 2
"""[rad] the ego's heading in its own lidar frame (y forward)."""
SIM_DT = 0.1  # [s] forward-simulation step of the proposals
PATH_LENGTH = 200.0  # [m] every path is extended straight to at least this length
PATH_STEP = 0.5  # [m] resampling step of a path


# --- 1. paths ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Path:
    """A polyline with arc length, current lidar frame: points (M, 2) [m], s (M,) [m]
    (arc length, s[0] = 0), heading (M,) [rad] lidar-frame yaw of each segment's tangent."""

    points: np.ndarray
    s: np.ndarray
    heading: np.ndarray

    @classmethod
    def from_points(cls, points: np.ndarray, start: np.ndarray | None = None) -> Path:
        """The path through ``points`` (M, 2), from its point nearest ``start`` (2,) on (the
        route behind the ego is dropped), extended straight to ``PATH_LENGTH``, resampled
        every ``PATH_STEP``. Repeated points are dropped; a path of one point runs forward."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        keep = np.concatenate([[True], np.hypot(*np.diff(p, axis=0).T) > 1e-6])
        p = p[keep]
        if len(p) < 2:
            p = np.stack([p[0], p[0] + [0.0, 1.0]])
        if start is not None:
            s0, _ = _project(p, np.asarray(start, dtype=np.float64)[None])
            seg_s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
            head = np.array([np.interp(s0[0], seg_s, p[:, 0]), np.interp(s0[0], seg_s, p[:, 1])])
            last = (p[-1] - p[-2]) / np.hypot(*(p[-1] - p[-2]))  # direction at the end
            p = np.concatenate([head[None], p[seg_s > s0[0] + 1e-6]])
            if len(p) < 2:  # the ego is past the route's end: straight on from there
                p = np.stack([head, head + last])
        seg = np.diff(p, axis=0)
        length = np.hypot(*seg.T)
        total = float(length.sum())
        if total < PATH_LENGTH:
            p = np.concatenate([p, p[-1:] + seg[-1] / length[-1] * (PATH_LENGTH - total + 1.0)])
        s_raw = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        s = np.arange(0.0, s_raw[-1], PATH_STEP)
        pts = np.stack([np.interp(s, s_raw, p[:, 0]), np.interp(s, s_raw, p[:, 1])], -1)
        d = np.diff(pts, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        return cls(pts, s, np.concatenate([heading, heading[-1:]]))

    def at(self, s: np.ndarray, offset: np.ndarray | float = 0.0
           ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Points (..., 2) [m] at arc lengths s (...) shifted left by ``offset`` [m], and the
        path heading (...) [rad] there."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        h = np.interp(s, self.s, self.heading)
        off = np.asarray(offset, dtype=np.float64)
        return np.stack([x - off * np.sin(h), y + off * np.cos(h)], -1), h

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length (N,) [m] and signed lateral offset (N,) [m] (left > 0) of points
        (N, 2) on this path."""
        return _project(self.points, np.asarray(xy, dtype=np.float64).reshape(-1, 2), self.s)


def _project(points: np.ndarray, xy: np.ndarray, s: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(arc length, left offset) of xy (N, 2) on the polyline points (M, 2)."""
    a, b = points[:-1], points[1:]  # (S, 2)
    seg = b - a
    ln2 = np.maximum((seg**2).sum(-1), 1e-12)
    rel = xy[:, None, :] - a[None]  # (N, S, 2)
    f = np.clip((rel * seg[None]).sum(-1) / ln2[None], 0.0, 1.0)
    foot = a[None] + f[..., None] * seg[None]
    d2 = ((xy[:, None, :] - foot) ** 2).sum(-1)
    j = np.argmin(d2, axis=1)
    n = np.arange(len(xy))
    s = np.concatenate([[0.0], np.cumsum(np.sqrt(ln2))]) if s is None else s
    along = s[j] + f[n, j] * np.sqrt(ln2[j])
    cross = seg[j, 0] * rel[n, j, 1] - seg[j, 1] * rel[n, j, 0]
    return along, np.sign(cross) * np.sqrt(d2[n, j])


def constant_velocity_path(history_disp: np.ndarray, yaw_change: float = 0.0) -> Path:
    """The path the ego drives holding its last step's heading change per metre (a
    constant-curvature arc from the lidar origin), lidar frame; straight ahead when the
    last step was shorter than 0.1 m."""
    last = np.asarray(history_disp, dtype=np.float64)[-1]
    arc = float(np.hypot(*last))
    if arc < 0.1:
        heading, curvature = FORWARD, 0.0
    else:
        heading = math.atan2(last[1], last[0]) + 0.5 * float(yaw_change)
        curvature = float(yaw_change) / arc
    curvature = float(np.clip(curvature, -0.2, 0.2))
    s = np.arange(0.0, PATH_LENGTH + PATH_STEP, PATH_STEP)
    h = heading + curvature * np.minimum(s, 40.0)  # the turn held for 40 m at most
    pts = np.concatenate([[[0.0, 0.0]], np.cumsum(
        PATH_STEP * np.stack([np.cos(h[:-1]), np.sin(h[:-1])], -1), axis=0)])  # fmt: skip
    return Path.from_points(pts)


def plan_path(traj_lidar: np.ndarray) -> Path:
    """The path of a plan (6, 2) [m] from the lidar origin through its waypoints."""
    return Path.from_points(np.concatenate([[[0.0, 0.0]], np.asarray(traj_lidar, np.float64)]))


# --- 2. proposals -----------------------------------------------------------------------


@dataclass(frozen=True)
class IDMConfig:
    """Intelligent driver model along a path (PDM-Closed's values where it has them)."""

    max_accel: float = 1.5  # [m/s^2] IDM a
    comfort_decel: float = 3.0  # [m/s^2] IDM b, and the braking of a target speed of 0
    max_decel: float = 5.0  # [m/s^2] strongest braking the model may command
    headway: float = 1.5  # [s] IDM T
    min_gap: float = 2.0  # [m] IDM s0, bumper to bumper
    exponent: float = 4.0  # IDM delta

    def __post_init__(self):
        for name in ("max_accel", "comfort_decel", "max_decel", "headway", "exponent"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"IDMConfig.{name}: expected > 0, got {getattr(self, name)}")
        if not self.min_gap >= 0:
            raise ConfigError(f"IDMConfig.min_gap: expected >= 0, got {self.min_gap}")


def idm_accel(v: np.ndarray, v_des: np.ndarray, gap: np.ndarray, v_lead: np.ndarray,
              cfg: IDMConfig) -> np.ndarray:  # fmt: skip
    """IDM acceleration [m/s^2] at speed v [m/s] toward v_des [m/s] behind a leader gap [m]
    ahead (bumper to bumper; inf: none) driving at v_lead [m/s]. The free-road term brakes
    toward a lower target (a target of 0: to a stop) at ``comfort_decel`` at most; with the
    leader's term the result is clipped to [-max_decel, max_accel]. Arrays broadcast."""
    v, v_des = np.asarray(v, np.float64), np.asarray(v_des, np.float64)
    free = np.where(v_des > 0.1, 1.0 - (v / np.maximum(v_des, 0.1)) ** cfg.exponent, -np.inf)
    a_free = np.where(np.isfinite(free), np.maximum(cfg.max_accel * free, -cfg.comfort_decel),
                      np.where(v > 0, -cfg.comfort_decel, 0.0))  # fmt: skip
    s_star = cfg.min_gap + np.maximum(0.0, v * cfg.headway + v * (v - v_lead) / (
        2.0 * math.sqrt(cfg.max_accel * cfg.comfort_decel)))  # fmt: skip
    gap = np.maximum(np.asarray(gap, np.float64), 0.1)
    interaction = np.where(np.isfinite(gap), (s_star / gap) ** 2, 0.0)
    return np.clip(a_free - cfg.max_accel * interaction, -cfg.max_decel, cfg.max_accel)


@dataclass(frozen=True)
class ProposalConfig:
    """The proposal set: every lateral offset times every target speed."""

    lateral_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """[m] sideways shifts of the path (left > 0); PDM-Closed's +-1 m."""
    speed_scales: tuple[float, ...] = (0.0, 0.4, 0.7, 1.0)
    """[1] target speeds as fractions of the speed limit (of the current speed where no
    limit is known); 0 brakes to a stop."""
    offset_time: float = 2.0
    """[s] time over which an offset is reached (at the current speed, 8 m at least)."""
    corridor_margin: float = 0.3
    """[m] lateral slack of the corridor in which a leader counts (beside both widths)."""
    idm: IDMConfig = IDMConfig()

    def __post_init__(self):
        if not self.lateral_offsets or not self.speed_scales:
            raise ConfigError("ProposalConfig: lateral_offsets and speed_scales must not be empty")
        if min(self.speed_scales) < 0 or not all(map(math.isfinite, self.lateral_offsets)):
            raise ConfigError(f"ProposalConfig: speed scales must be >= 0 and offsets finite, "
                              f"got {self.speed_scales}, {self.lateral_offsets}")  # fmt: skip
        if not self.offset_time > 0:
            raise ConfigError(f"ProposalConfig.offset_time: expected > 0, got {self.offset_time}")


@dataclass(frozen=True)
class Trajectories:
    """P ego trajectories at times (T,) [s] (0 .. 3.0 s at 0.1 s), current lidar frame:
    xy (P, T, 2) [m] lidar origin, heading (P, T) [rad] lidar-frame yaw, speed (P, T)
    [m/s], accel (P, T) [m/s^2], lateral (P,) [m] the sideways move each one makes (more
    than 0.5 m counts as changing lanes), names (P,) what each one is."""

    times: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    lateral: np.ndarray
    names: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def waypoints(self) -> np.ndarray:
        """(P, 6, 2) [m] the lidar-origin positions at 0.5 .. 3.0 s (the plan format)."""
        idx = [int(np.argmin(np.abs(self.times - KEYFRAME_DT * k))) for k in
               range(1, NUM_FUTURE + 1)]  # fmt: skip
        return self.xy[:, idx]

    def centers(self) -> np.ndarray:
        """(P, T, 2) [m] ego box centres."""
        return self.xy + EGO_LIDAR_TO_CENTER * np.stack([np.cos(self.heading),
                                                         np.sin(self.heading)], -1)

    @staticmethod
    def concat(parts: list[Trajectories]) -> Trajectories:
        return Trajectories(parts[0].times, *(np.concatenate([getattr(p, f) for p in parts])
                                              for f in ("xy", "heading", "speed", "accel",
                                                        "lateral")),
                            tuple(n for p in parts for n in p.names))  # fmt: skip


def sim_times(horizon: float = KEYFRAME_DT * NUM_FUTURE) -> np.ndarray:
    """(T,) [s] the proposals' time grid 0, 0.1, .., horizon."""
    return SIM_DT * np.arange(int(round(horizon / SIM_DT)) + 1)


def trajectories_from_waypoints(plans: np.ndarray, speed0: float,
                                names: tuple[str, ...]) -> Trajectories:  # fmt: skip
    """Plans (P, 6, 2) [m] at 0.5 .. 3.0 s (from the lidar origin at 0 s, speed0 [m/s]) on
    the 0.1 s grid: positions interpolated linearly, headings from the chords (forward
    while standing), speeds from the 0.5 s chords."""
    plans = np.asarray(plans, dtype=np.float64)
    t = sim_times()
    tk = KEYFRAME_DT * np.arange(NUM_FUTURE + 1)
    pts = np.concatenate([np.zeros((len(plans), 1, 2)), plans], axis=1)  # (P, 7, 2)
    xy = np.stack([np.stack([np.interp(t, tk, p[:, i]) for i in range(2)], -1) for p in pts])
    d = np.diff(pts, axis=1)  # (P, 6, 2)
    ln = np.hypot(d[..., 0], d[..., 1])
    head = np.arctan2(d[..., 1], d[..., 0])
    head = np.where(ln > 0.1, head, np.nan)
    for k in range(head.shape[1]):  # a standing segment keeps the previous heading
        prev = FORWARD if k == 0 else head[:, k - 1]
        head[:, k] = np.where(np.isnan(head[:, k]), prev, head[:, k])
    head = np.unwrap(head, axis=1)
    seg = np.minimum((t[None, :] / KEYFRAME_DT).astype(int), NUM_FUTURE - 1)
    heading = head[:, seg[0]]
    v_seg = ln / KEYFRAME_DT
    mid = KEYFRAME_DT * (np.arange(NUM_FUTURE) + 0.5)
    speed = np.stack([np.interp(t, np.concatenate([[0.0], mid]), np.concatenate([[speed0], v]))
                      for v in v_seg])  # fmt: skip
    accel = np.gradient(speed, SIM_DT, axis=1)
    lateral = np.zeros(len(plans))
    return Trajectories(t, xy, heading, speed, accel, lateral, tuple(names))


class Leaders:
    """Who the ego follows: ``leaders(t, path, s_ego, offsets) -> (gap, v_lead)`` at time t
    [s] for P trajectories on ``path`` at arc lengths s_ego (P,) [m] of their lidar
    origins, ``offsets[i]`` mapping arc length to trajectory i's lateral offset [m]; gap
    (P,) [m] from the ego's front bumper to the leader's rear (inf: none), v_lead (P,)
    [m/s] the leader's speed along the path."""

    def __call__(self, t, path, s_ego, offsets):  # pragma: no cover - interface
        raise NotImplementedError


EGO_FRONT = EGO_LIDAR_TO_CENTER + EGO_LENGTH / 2
"""[m] the ego's front bumper ahead of the lidar origin."""


class NoLeaders(Leaders):
    """Free road."""

    def __call__(self, t, path, s_ego, offsets):
        n = len(s_ego)
        return np.full(n, np.inf), np.zeros(n)


class ObjectLeaders(Leaders):
    """Leaders from the objects' constant-velocity forecast (vehicles and people): the
    nearest object ahead whose box reaches into the ego's corridor (both half widths +
    ``margin``) along each trajectory's offset path, at that time."""

    def __init__(self, objects: TrackedObjects | None, margin: float = 0.3,
                 reach: float = 120.0):  # fmt: skip
        self.margin, self.reach = margin, reach
        self.n = 0
        if objects is not None and len(objects):
            keep = objects.obstacle_mask()
            self.xy0, self.vel = objects.boxes[keep, :2], objects.velocity[keep]
            self.yaw = objects.yaw_lidar[keep]
            self.length, self.width = objects.boxes[keep, 4], objects.boxes[keep, 3]
            self.n = int(keep.sum())

    def __call__(self, t, path, s_ego, offsets):
        p = len(s_ego)
        gap, v_lead = np.full(p, np.inf), np.zeros(p)
        if not self.n:
            return gap, v_lead
        pos = self.xy0 + t * self.vel  # (N, 2)
        s_obj, lat = path.project(pos)
        _, h_obj = path.at(s_obj)
        rel = self.yaw - h_obj
        half_len = 0.5 * (np.abs(self.length * np.cos(rel)) + np.abs(self.width * np.sin(rel)))
        half_wid = 0.5 * (np.abs(self.length * np.sin(rel)) + np.abs(self.width * np.cos(rel)))
        along = self.vel[:, 0] * np.cos(h_obj) + self.vel[:, 1] * np.sin(h_obj)
        for i in range(p):
            side = np.abs(lat - offsets[i](s_obj))
            ahead = s_obj - s_ego[i]
            inside = ((side < EGO_WIDTH / 2 + half_wid + self.margin) & (ahead > 0)
                      & (ahead < self.reach))  # fmt: skip
            if inside.any():
                g = np.where(inside, ahead - EGO_FRONT - half_len, np.inf)
                j = int(np.argmin(g))
                gap[i], v_lead[i] = g[j], along[j]
        return gap, v_lead


class CostMapLeaders(Leaders):
    """Leaders from cost maps (current ego frame): the first point ahead of the front
    bumper on each trajectory's offset path where the SDF falls below the ego's half width
    + ``margin``, at that time; its speed along the path from where that point lies on the
    map 0.5 s later (>= 0)."""

    def __init__(self, costmaps, margin: float = 0.3, reach: float = 60.0, step: float = 0.5):
        self.costmaps, self.margin = costmaps, margin
        self.ds = np.arange(0.0, reach, step)  # (S,) [m] probe points ahead of the bumper

    def _first_blocked(self, t, path, s_ego, offsets) -> np.ndarray:
        s = s_ego[:, None] + EGO_FRONT + self.ds[None]  # (P, S)
        off = np.stack([offsets[i](s[i]) for i in range(len(s_ego))])
        xy, h = path.at(s, off)
        rear = lidar_to_rear_axle(xy, h)
        sdf, _ = self.costmaps.lookup(np.full(s.size, float(t)), rear[..., :2].reshape(-1, 2))
        blocked = sdf.reshape(s.shape) < EGO_WIDTH / 2 + self.margin
        first = np.where(blocked.any(1), self.ds[np.argmax(blocked, axis=1)], np.inf)
        return first

    def __call__(self, t, path, s_ego, offsets):
        gap = self._first_blocked(t, path, s_ego, offsets)
        later = self._first_blocked(t + KEYFRAME_DT, path, s_ego, offsets)
        seen = np.isfinite(gap) & np.isfinite(later)
        v_lead = np.zeros(len(gap))
        v_lead[seen] = np.maximum(0.0, (later[seen] - gap[seen]) / KEYFRAME_DT)
        return gap, v_lead


def _offset_profile(d0: float, target: float, ramp: float, s_start: float):
    """s -> lateral offset [m]: from d0 at s_start to target after ``ramp`` metres
    (smoothstep), then held."""

    def offset(s):
        u = np.clip((np.asarray(s, np.float64) - s_start) / ramp, 0.0, 1.0)
        return d0 + (target - d0) * u * u * (3.0 - 2.0 * u)

    return offset


def generate_proposals(path: Path, speed0: float, target_speed: float, leaders: Leaders,
                       cfg: ProposalConfig | None = None, prefix: str = "path"
                       ) -> Trajectories:  # fmt: skip
    """Stage 2: every lateral offset x every target speed on ``path``, forward-simulated
    with IDM (:func:`idm_accel`) behind ``leaders`` at ``SIM_DT`` from the ego's place on
    the path at speed0 [m/s]; target speeds are ``target_speed * speed_scales``. Names read
    ``"{prefix} v{scale} y{offset}"``; ``lateral`` is each one's sideways move [m]."""
    cfg = cfg or ProposalConfig()
    t = sim_times()
    s0, d0 = path.project(np.zeros((1, 2)))
    s0, d0 = float(s0[0]), float(d0[0])
    ramp = max(8.0, cfg.offset_time * speed0)
    # the centre first: among equal scores the first wins (best_trajectory)
    combos = [(o, k) for o in sorted(cfg.lateral_offsets, key=abs) for k in cfg.speed_scales]
    p = len(combos)
    offsets = [_offset_profile(d0, o, ramp, s0) for o, _ in combos]
    v_des = np.array([k * target_speed for _, k in combos])
    s_hist = np.empty((p, len(t)))
    speed = np.empty((p, len(t)))
    accel = np.zeros((p, len(t)))
    s = np.full(p, s0)
    v = np.full(p, max(float(speed0), 0.0))
    s_hist[:, 0], speed[:, 0] = s, v
    for k in range(1, len(t)):
        gap, v_lead = leaders(t[k - 1], path, s, offsets)
        a = idm_accel(v, v_des, gap, v_lead, cfg.idm)
        a = np.maximum(a, -v / SIM_DT)  # no reversing: stop within the step
        s = s + SIM_DT * v + 0.5 * SIM_DT**2 * a
        v = np.maximum(v + SIM_DT * a, 0.0)
        accel[:, k - 1] = a
        s_hist[:, k], speed[:, k] = s, v
    accel[:, -1] = accel[:, -2]
    off = np.stack([offsets[i](s_hist[i]) for i in range(p)])  # (P, T)
    xy, _ = path.at(s_hist, off)
    ahead, _ = path.at(s_hist + 0.5, np.stack([offsets[i](s_hist[i] + 0.5) for i in range(p)]))
    d = ahead - xy
    heading = np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=1)
    names = tuple(f"{prefix} v{k:g} y{o:+g}" for o, k in combos)
    lateral = np.array([o - d0 for o, _ in combos], dtype=np.float64)
    return Trajectories(t, xy, heading, speed, accel, lateral, names)


# --- 3. scoring ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ScoreConfig:
    """PDM-Closed's scoring, thresholds of nuPlan's metrics."""

    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0
    ttc_horizon: float = 0.95  # [s] time-to-collision below which a step counts
    min_accel: float = -4.05  # [m/s^2] nuPlan comfort: longitudinal acceleration bounds
    max_accel: float = 2.40
    max_lateral_accel: float = 4.89  # [m/s^2]
    max_yaw_rate: float = 0.95  # [rad/s]
    offroad_tolerance: float = 0.5  # [m] disc centres this far off the drivable area count

    def __post_init__(self):
        if min(self.progress_weight, self.ttc_weight, self.comfort_weight) < 0:
            raise ConfigError("ScoreConfig: weights must be >= 0")


@dataclass(frozen=True)
class Verdict:
    """A judge's findings per trajectory (P,): at-fault collision, time-to-collision below
    the horizon, off the drivable area (False where unknown)."""

    collision: np.ndarray
    ttc: np.ndarray
    offroad: np.ndarray
    first_hit: np.ndarray | None = None
    """(P,) [s] time of each trajectory's first collision (inf: none), where the judge
    knows it (:class:`CostMapJudge`); what ``CandidateConfig.when_blocked: latest`` ranks."""


class Judge:
    """Collision / TTC / drivable judge of trajectories: ``judge(Trajectories) -> Verdict``."""

    def __call__(self, traj: Trajectories, cfg: ScoreConfig) -> Verdict:  # pragma: no cover
        raise NotImplementedError


def _rect_overlap(c1, yaw1, l1, w1, c2, yaw2, l2, w2) -> np.ndarray:
    """Whether oriented rectangles overlap (separating axis test), broadcast over leading
    axes: centres (..., 2) [m], headings (...) [rad], lengths / widths (...) [m]."""
    axes = []
    for yaw in (yaw1, yaw2):
        c, sn = np.cos(yaw), np.sin(yaw)
        axes += [np.stack([c, sn], -1), np.stack([-sn, c], -1)]
    d = c2 - c1
    sep = np.zeros(np.broadcast_shapes(d.shape[:-1], np.shape(yaw1), np.shape(yaw2)), bool)
    for ax in axes:
        def radius(yaw, ln, wd, ax=ax):
            return (np.abs(ln / 2 * (np.cos(yaw) * ax[..., 0] + np.sin(yaw) * ax[..., 1]))
                    + np.abs(wd / 2 * (-np.sin(yaw) * ax[..., 0] + np.cos(yaw) * ax[..., 1])))
        proj = np.abs(d[..., 0] * ax[..., 0] + d[..., 1] * ax[..., 1])
        sep |= proj > radius(yaw1, l1, w1) + radius(yaw2, l2, w2)
    return ~sep


class ObjectJudge(Judge):
    """Judges on the objects' boxes moved at constant velocity (the rule planners):
    at-fault collision by :func:`occplan.metrics.at_fault.is_at_fault` (an ego standing, or
    rear-ended in its lane, is not at fault), TTC by holding each step's ego and object
    motion for up to ``ttc_horizon``; the drivable area is unknown (never off-road)."""

    def __init__(self, objects: TrackedObjects | None):
        self.objects = objects if objects is not None and len(objects) else None

    def __call__(self, traj: Trajectories, cfg: ScoreConfig) -> Verdict:
        p = len(traj)
        collision, ttc = np.zeros(p, bool), np.zeros(p, bool)
        if self.objects is None:
            return Verdict(collision, ttc, np.zeros(p, bool))
        o = self.objects
        keep = o.obstacle_mask()
        boxes, vel, yaw = o.boxes[keep], o.velocity[keep], o.yaw_lidar[keep]
        if not len(boxes):
            return Verdict(collision, ttc, np.zeros(p, bool))
        t = traj.times
        obj_xy = boxes[None, :, :2] + t[:, None, None] * vel[None]  # (T, N, 2)
        centre = traj.centers()  # (P, T, 2)
        over = _rect_overlap(centre[:, :, None], traj.heading[:, :, None], EGO_LENGTH, EGO_WIDTH,
                             obj_xy[None], yaw[None, None], boxes[None, None, :, 4],
                             boxes[None, None, :, 3])  # (P, T, N)
        obj_speed = np.hypot(vel[:, 0], vel[:, 1])
        for i, k, j in zip(*np.nonzero(over), strict=True):
            if collision[i] or k == 0:
                continue
            ego = BoxState(*centre[i, k], traj.heading[i, k], EGO_LENGTH, EGO_WIDTH,
                           traj.speed[i, k], EGO_REAR_AXLE_TO_CENTER)  # fmt: skip
            agent = BoxState(*obj_xy[k, j], yaw[j], boxes[j, 4], boxes[j, 3], obj_speed[j])
            collision[i] = is_at_fault(ego, agent, changing_lanes=bool(abs(traj.lateral[i]) > 0.5))
        ego_vel = traj.speed[..., None] * np.stack([np.cos(traj.heading),
                                                    np.sin(traj.heading)], -1)  # (P, T, 2)
        moving = traj.speed > 0.05  # a standing ego has no time to collision
        for dt in (0.3, 0.6, cfg.ttc_horizon):
            ahead = _rect_overlap((centre + dt * ego_vel)[:, :, None], traj.heading[:, :, None],
                                  EGO_LENGTH, EGO_WIDTH, (obj_xy + dt * vel[None])[None],
                                  yaw[None, None], boxes[None, None, :, 4],
                                  boxes[None, None, :, 3])  # fmt: skip
            front = _ahead_of(centre, traj.heading, obj_xy + dt * vel[None])  # (P, T, N)
            ttc |= np.any(ahead & ~over & front & moving[..., None], axis=(1, 2))
        return Verdict(collision, ttc, np.zeros(p, bool))


def _ahead_of(centre, heading, obj_xy) -> np.ndarray:
    """(P, T, N) whether each object lies ahead of the ego centre along its heading."""
    d = obj_xy[None] - centre[:, :, None]
    return (d[..., 0] * np.cos(heading)[..., None] + d[..., 1] * np.sin(heading)[..., None]) > 0


def lidar_to_rear_axle(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Rear-axle poses (..., 3) (x, y, yaw) in the current EGO frame of lidar-origin
    positions (..., 2) [m] and lidar-frame headings (...) [rad] (nuScenes' extrinsics:
    ego_x = lidar_y, ego_y = -lidar_x, the lidar 0.944 m ahead of the rear axle)."""
    yaw = heading + LIDAR2EGO_YAW
    x = xy[..., 1] + LIDAR2EGO_TRANSLATION[0]
    y = -xy[..., 0]
    off = LIDAR2EGO_TRANSLATION[0]
    return np.stack([x - off * np.cos(yaw), y - off * np.sin(yaw), yaw], -1)


class CostMapJudge(Judge):
    """Judges on cost maps (:class:`occplan.costmap.CostMaps`, planning = current ego frame)
    with the MPC's disc footprint: a collision where a disc's SDF falls below its radius
    at a step (after 0 s), TTC where it does at the position the step's motion reaches
    within ``ttc_horizon``, off-road where a disc centre lies beyond
    ``offroad_tolerance`` of the drivable area."""

    def __init__(self, costmaps, footprint):
        self.costmaps, self.footprint = costmaps, footprint

    def _blocked(self, times: np.ndarray, rear: np.ndarray) -> np.ndarray:
        centers = self.footprint.centers(rear)  # (P, T, D, 2)
        tt = np.broadcast_to(times[None, :, None], centers.shape[:3])
        sdf, _ = self.costmaps.lookup(tt.reshape(-1), centers.reshape(-1, 2))
        return (sdf.reshape(centers.shape[:3]) < self.footprint.radius).any(-1)  # (P, T)

    def __call__(self, traj: Trajectories, cfg: ScoreConfig) -> Verdict:
        t = traj.times
        rear = lidar_to_rear_axle(traj.xy, traj.heading)  # (P, T, 3)
        hit = self._blocked(t, rear)
        hit[:, 0] = False  # a disc blocked at 0 s is where the ego stands: not a collision
        collision = hit.any(1)
        first_hit = np.where(collision, t[np.argmax(hit, axis=1)], np.inf)
        vel = traj.speed[..., None] * np.stack([np.cos(rear[..., 2]), np.sin(rear[..., 2])], -1)
        moving = traj.speed > 0.05
        ttc = np.zeros(len(traj), bool)
        for dt in (0.5, cfg.ttc_horizon):
            ahead = rear.copy()
            ahead[..., :2] += dt * vel
            ttc |= (self._blocked(np.minimum(t + dt, t[-1]), ahead) & ~hit & moving)[:, 1:].any(1)
        centers = self.footprint.centers(rear)
        tt = np.broadcast_to(t[None, :, None], centers.shape[:3])
        off, _ = self.costmaps.offroad_lookup(tt.reshape(-1), centers.reshape(-1, 2))
        offroad = (off.reshape(centers.shape[:3])[:, 1:] > cfg.offroad_tolerance).any((1, 2))
        return Verdict(collision, ttc, offroad, first_hit)


def comfort_ok(traj: Trajectories, cfg: ScoreConfig) -> np.ndarray:
    """(P,) whether every step keeps nuPlan's comfort bounds (longitudinal acceleration,
    lateral acceleration v * yaw rate, yaw rate)."""
    yaw_rate = np.gradient(traj.heading, SIM_DT, axis=1)
    lat = traj.speed * yaw_rate
    return ((traj.accel >= cfg.min_accel) & (traj.accel <= cfg.max_accel)
            & (np.abs(lat) <= cfg.max_lateral_accel)
            & (np.abs(yaw_rate) <= cfg.max_yaw_rate)).all(1)  # fmt: skip


def score_trajectories(traj: Trajectories, verdict: Verdict, cfg: ScoreConfig | None = None,
                       path: Path | None = None) -> np.ndarray:  # fmt: skip
    """Stage 3: (P,) PDM-Closed-style scores in [0, 1]: ``penalty * (0.01 + 0.99 * mean)``
    where the penalty is 0 for an at-fault collision or off-road and 1 otherwise, and the
    weighted mean is of progress (distance driven over the best collision-free one's),
    no-TTC-violation (1 / 0) and comfort (1 / 0). The 0.01 floor makes any collision-free
    trajectory outscore any colliding one, even one that stands still. Progress is the arc
    length gained along ``path`` (a sideways move is no progress), or without one the
    distance driven."""
    cfg = cfg or ScoreConfig()
    if path is not None:
        s_end, _ = path.project(traj.xy[:, -1])
        dist = s_end - path.project(traj.xy[:, 0])[0]
    else:
        dist = np.hypot(*np.diff(traj.xy, axis=1).transpose(2, 0, 1)).sum(1)
    free = ~verdict.collision & ~verdict.offroad
    best = dist[free].max() if free.any() else dist.max()
    progress = np.clip(dist / best, 0.0, 1.0) if best > 0.5 else np.ones(len(traj))
    weighted = (cfg.progress_weight * progress + cfg.ttc_weight * ~verdict.ttc
                + cfg.comfort_weight * comfort_ok(traj, cfg))  # fmt: skip
    total = cfg.progress_weight + cfg.ttc_weight + cfg.comfort_weight
    mean = weighted / total if total > 0 else np.zeros(len(traj))
    return free * (0.01 + 0.99 * mean)


def best_trajectory(scores: np.ndarray) -> int:
    """Index of the highest score (the first among ties: proposal order is the priority)."""
    return int(np.argmax(scores))


def current_speed(history_disp: np.ndarray) -> float:
    """[m/s] the ego's speed now: the last displacement over one keyframe step."""
    return float(np.hypot(*np.asarray(history_disp, np.float64)[-1])) / KEYFRAME_DT


# --- the MPC's candidate-set reference ---------------------------------------------------

REFERENCE_RULES: tuple[str, ...] = ("learned", "candidates")
"""``PlannerConfig.reference``: the MPC starts from the learned plan, or from the best of a
candidate set (:func:`choose_reference`)."""
BLOCKED_RULES: tuple[str, ...] = ("learned", "latest")
"""``CandidateConfig.when_blocked``: the reference when every candidate collides."""
CANDIDATE_PATHS: tuple[str, ...] = ("learned", "cv", "route")
"""Paths the candidate proposals follow: the selected learned plan's, the constant-velocity
one, and the route's centreline where the caller knows the route (closed loop; without
one that path is skipped)."""


@dataclass(frozen=True)
class CandidateConfig:
    """The candidate set of the MPC reference (``PlannerConfig.reference: candidates``):
    the learned modes, constant velocity, and IDM proposals along the learned plan's and
    the constant-velocity path, scored on the cost maps (:class:`CostMapJudge`)."""

    lateral_offsets: tuple[float, ...]
    """[m] sideways shifts of each path (left > 0)."""
    speed_scales: tuple[float, ...]
    """[1] target speeds as fractions of the current speed; 0 brakes to a stop."""
    paths: tuple[str, ...]
    """Paths the proposals follow (:data:`CANDIDATE_PATHS`): "learned" (the selected
    learned plan's), "cv", "route" (the route centreline, target speeds fractions of the
    speed limit; only where a route is given)."""
    switch_margin: float
    """[1] the learned plan stays the reference unless the best candidate outscores it by
    more than this (scores in [0, 1]): an alternative must be clearly better, not merely
    faster, so the refinement keeps the learned plan wherever it is safe."""
    offroad_tolerance: float | None = None
    """[m] disc centres this far off the cost maps' drivable area fail a candidate (None:
    :class:`ScoreConfig`'s 0.5 m); 0 with the closed loop's eroded road keeps the car's
    body on the road."""
    route_corridor: float | None = None
    """[m] a candidate whose box centre strays farther than this from the route centreline
    (left or right), and farther than the ego already is, fails like one off the road
    (None: no limit; only where a route is given). The route runs along the ego's own
    lanes in its driving direction, so this keeps the reference out of the neighbouring
    lanes the cost maps call drivable, the oncoming one among them, which a judge of
    obstacles and road alone cannot tell from the ego's (:func:`off_route`)."""
    when_blocked: str = "learned"
    """The reference when every candidate collides: "learned" (the learned plan) or
    "latest" (of the candidates on the road, where any is, the one whose first collision
    comes latest, the slowest among equals): the learned plan is then no better than any
    other, and the MPC, which must keep clear of every obstacle, swerves least from the
    candidate that meets one last. A set that is free but off the road keeps the
    learned plan either way."""

    def __post_init__(self):
        if self.when_blocked not in BLOCKED_RULES:
            raise ConfigError(f"CandidateConfig.when_blocked: expected one of {BLOCKED_RULES}, "
                              f"got {self.when_blocked!r}")  # fmt: skip
        if self.route_corridor is not None and not self.route_corridor > 0:
            raise ConfigError(f"CandidateConfig.route_corridor: expected > 0 or null, got "
                              f"{self.route_corridor}")  # fmt: skip
        if self.offroad_tolerance is not None and not self.offroad_tolerance >= 0:
            raise ConfigError(f"CandidateConfig.offroad_tolerance: expected >= 0 or null, got "
                              f"{self.offroad_tolerance}")  # fmt: skip
        bad = [p for p in self.paths if p not in CANDIDATE_PATHS]
        if bad:
            raise ConfigError(f"CandidateConfig.paths: {bad} not in {CANDIDATE_PATHS}")
        if not self.switch_margin >= 0:
            raise ConfigError(f"CandidateConfig.switch_margin: expected >= 0, got "
                              f"{self.switch_margin}")  # fmt: skip
        ProposalConfig(self.lateral_offsets, self.speed_scales)  # validates both

    @property
    def proposals(self) -> ProposalConfig:
        return ProposalConfig(tuple(self.lateral_offsets), tuple(self.speed_scales))


CANDIDATE_FAMILIES: tuple[str, ...] = ("learned", "other mode", "cv", "keep", "slower",
                                       "stop", "offset")  # fmt: skip
"""How the eval counts the winning reference: the learned plan itself, another learned
mode, constant velocity, and proposals keeping the speed on the path, slower, braking to a
stop, or with a lateral offset."""


def latest_blocked(traj: Trajectories, verdict: Verdict) -> int:
    """Index of the trajectory whose first collision (``verdict.first_hit`` [s]) comes
    latest among those on the road (all, where none is), the slowest on average among
    equals, then the first: what ``CandidateConfig.when_blocked: latest`` refines when
    every candidate is blocked."""
    first = verdict.first_hit
    if first is None:
        raise ConfigError("when_blocked 'latest': the judge gives no collision times")
    pool = np.flatnonzero(~verdict.offroad)
    pool = pool if pool.size else np.arange(len(traj))
    key = np.lexsort((traj.speed[pool].mean(1), -first[pool]))  # last key first
    return int(pool[key[0]])


def off_route(traj: Trajectories, route: Path, corridor: float) -> np.ndarray:
    """(P,) whether a trajectory's box centre leaves the corridor of ``corridor`` [m] either
    side of ``route`` (current lidar frame) at any step, where the ego's box centre now is
    inside it, or moves farther from the route than it is now where it is already outside
    (a candidate leading back to the route passes)."""
    centers = traj.centers()  # (P, T, 2)
    _, d = route.project(centers.reshape(-1, 2))
    d = np.abs(d.reshape(centers.shape[:2]))  # (P, T)
    limit = max(corridor, float(d[:, 0].min()) + 1e-6)  # every candidate starts at the ego
    return (d[:, 1:] > limit).any(1)


def candidate_family(name: str) -> str:
    """The :data:`CANDIDATE_FAMILIES` entry of a candidate name (:func:`choose_reference`)."""
    if name in ("learned", "cv"):
        return name
    if name.startswith("mode"):
        return "other mode"
    _, speed, offset = name.split()
    if float(offset[1:]) != 0.0:
        return "offset"
    scale = float(speed[1:])
    return "keep" if scale >= 1.0 else "stop" if scale == 0.0 else "slower"


def choose_reference(learned_lidar: np.ndarray, modes_lidar: np.ndarray | None,
                     selected_mode: int | None, cv_lidar: np.ndarray, history_disp: np.ndarray,
                     yaw_change: float, speed0: float, costmaps, footprint,
                     cfg: CandidateConfig, scoring: ScoreConfig | None = None,
                     route_lidar: np.ndarray | None = None, speed_limit: float | None = None
                     ) -> tuple[np.ndarray, str]:  # fmt: skip
    """The MPC's reference (6, 2) [m] (lidar frame) and its name: the best of the learned
    plan (``"learned"``), the other learned modes (``"mode k"``), constant velocity
    (``"cv"``) and IDM proposals (``"learned-path v0.7 y+1"``, ...: :func:`generate_proposals`
    along each of ``cfg.paths``, behind :class:`CostMapLeaders`), scored by
    :func:`score_trajectories` with :class:`CostMapJudge` on ``costmaps`` (current ego
    frame) with the MPC's ``footprint``; the learned plan is kept unless beaten by more than
    ``cfg.switch_margin``. speed0 [m/s]: the ego's speed now.

    route_lidar: (M, 2) [m] the route centreline ahead (current lidar frame) for the
    ``"route"`` path (``"route-path v1 y+0"``, ...), whose target speeds are fractions of
    ``speed_limit`` [m/s] (of speed0 where None); the learned and constant-velocity paths
    keep speed0 as their target. Without a route the ``"route"`` path is skipped. With a
    route and ``cfg.route_corridor``, a candidate leaving the route's corridor
    (:func:`off_route`) fails as one off the road does."""
    scoring = scoring or ScoreConfig()
    if cfg.offroad_tolerance is not None:
        scoring = replace(scoring, offroad_tolerance=cfg.offroad_tolerance)
    plans, names = [np.asarray(learned_lidar, np.float64)], ["learned"]
    if modes_lidar is not None:
        for k, m in enumerate(modes_lidar):
            if k != selected_mode:
                plans.append(np.asarray(m, np.float64))
                names.append(f"mode {k}")
    plans.append(np.asarray(cv_lidar, np.float64))
    names.append("cv")
    parts = [trajectories_from_waypoints(np.stack(plans), speed0, tuple(names))]
    leaders = CostMapLeaders(costmaps)
    for which in cfg.paths:
        target = speed0
        if which == "route":
            if route_lidar is None:
                continue
            path = Path.from_points(np.asarray(route_lidar, np.float64), np.zeros(2))
            target = speed0 if speed_limit is None else float(speed_limit)
        elif which == "learned":
            path = plan_path(learned_lidar)
        else:
            path = constant_velocity_path(history_disp, yaw_change)
        parts.append(generate_proposals(path, speed0, target, leaders, cfg.proposals,
                                        f"{which}-path"))  # fmt: skip
    traj = Trajectories.concat(parts)
    verdict = CostMapJudge(costmaps, footprint)(traj, scoring)
    if cfg.route_corridor is not None and route_lidar is not None:
        route = Path.from_points(np.asarray(route_lidar, np.float64), np.zeros(2))
        outside = off_route(traj, route, cfg.route_corridor)
        verdict = replace(verdict, offroad=verdict.offroad | outside)
    scores = score_trajectories(traj, verdict, scoring)
    best = best_trajectory(scores)
    if scores[best] <= scores[0] + cfg.switch_margin:
        best = 0
    if cfg.when_blocked == "latest" and verdict.collision.all():
        best = latest_blocked(traj, verdict)
    wp = traj.waypoints()[best] if best >= len(plans) else plans[best]
    return wp, traj.names[best]
