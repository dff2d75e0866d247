"""Closed-loop metrics of one driven episode and their aggregate, in the manner of nuPlan.

Input: an :class:`~occplan.metrics.episode.EpisodeTrace` (world frame, box centres, every
``dt`` seconds). :func:`score_episode` gives one :class:`EpisodeScores`; :func:`summarize`
pools them per planner row and scenario kind, with scene-bootstrap intervals and the
change paired against the ``learned`` row (:mod:`occplan.metrics.paired`);
:func:`format_table` and :func:`write_results` give ``table.md`` / ``metrics.json``.
Every rule and threshold, and where occplan departs from nuPlan, is in
``docs/metrics.md`` ("Closed-loop metrics"). In short, per episode:

* **collisions**: the first contact of the ego box with each agent (an agent counts
  once), classified and blamed by :func:`occplan.metrics.at_fault.is_at_fault`; the
  multiplier is nuPlan's: 0 after an at-fault contact with a vehicle or a vulnerable
  road user, 0.5 after one with an object, 0 after two;
* **drivable-area compliance**: 0 once an ego corner lies ``drivable_tolerance_m`` or
  more outside the drivable area; also the share of steps with every corner on it;
* **driving-direction compliance**: 1 / 0.5 / 0 as the largest distance driven
  against the lane direction within ``direction_horizon_s`` is below 2 m, 6 m, or not;
* **progress**: the ego's progress along the route over the expert's (both at least
  ``min_progress_m``), in [0, 1]; *making progress* (a multiplier): ratio >= 0.2;
* **time to collision**: constant-velocity projection of the ego and the agents ahead
  (or beside it while it changes lanes) every ``ttc_step_s`` up to ``ttc_horizon_s``;
  1 when it never falls to ``ttc_bound_s`` (0.95 s) or below;
* **comfort**: nuPlan's six thresholds (:class:`~occplan.metrics.quality.ComfortLimits`)
  on Savitzky-Golay derivatives of the driven speed and heading;
* **speed-limit compliance**: 1 - (integral of the overspeed) / (2.23 m/s x duration);
* **score** = (product of the multipliers) x (weighted mean: progress 5, TTC 5,
  speed 4, comfort 2), in [0, 1].
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import shapely
from scipy.ndimage import distance_transform_edt
from scipy.signal import savgol_filter

from occplan.atomic import atomic_write_text
from occplan.constants import LIDARSEG_HUMAN, LIDARSEG_VEHICLE
from occplan.errors import DataError
from occplan.metrics.at_fault import (
    BoxState,
    box_corners,
    boxes_overlap,
    collision_type,
    in_multiple_lanes,
    is_at_fault,
    off_corridor,
)
from occplan.metrics.episode import DrivableRaster, EpisodeTrace
from occplan.metrics.paired import (
    MIN_SCENES,
    REFERENCE_ROW,
    PairedValues,
    paired_values_change,
    scene_bootstrap_mean,
)
from occplan.metrics.quality import ComfortLimits
from occplan.metrics.results import format_cell, markdown_table

RESULTS_KIND = "occplan closed-loop"
RESULTS_FORMAT_VERSION = 1
BICYCLE_LIDARSEG = 14  # vehicle.bicycle: a vulnerable road user in nuPlan's sense
ALL_KINDS = "all"


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
    """Rules of the closed-loop metrics; defaults are nuPlan's (docs/metrics.md)."""

    drivable_tolerance_m: float = 0.3  # [m] corner this far off the drivable area: violation
    direction_horizon_s: float = 1.0  # [s] window of the against-the-lane distance
    direction_ok_m: float = 2.0  # [m] driven against the lane below this: compliant (1)
    direction_violation_m: float = 6.0  # [m] at or above this: violation (0); between: 0.5
    min_progress_m: float = 2.0  # [m] nuPlan's score_progress_threshold
    making_progress_ratio: float = 0.2  # progress ratio below this: the score is 0
    ttc_bound_s: float = 0.95  # [s] least acceptable time to collision
    ttc_horizon_s: float = 3.0  # [s] projection horizon
    ttc_step_s: float = 0.1  # [s] projection step
    ttc_stopped_speed_mps: float = 5e-3  # [m/s] a slower ego has no TTC (nuPlan's threshold)
    ahead_deg: float = 30.0  # [deg] agent centre within this of the heading: ahead
    behind_deg: float = 150.0  # [deg] beyond this: behind
    max_overspeed_mps: float = 2.23  # [m/s] overspeed that uses up the whole speed score
    comfort: ComfortLimits = ComfortLimits()
    comfort_window_s: float = 0.7  # [s] Savitzky-Golay window span (nuPlan: 8 samples, 10 Hz)
    comfort_polyorder: int = 2  # as nuPlan
    object_collisions_allowed: int = 1  # at-fault object contacts before the factor is 0
    weight_progress: float = 5.0
    weight_ttc: float = 5.0
    weight_speed: float = 4.0
    weight_comfort: float = 2.0

    def __post_init__(self):
        if not (self.ttc_step_s > 0 and self.ttc_horizon_s > self.ttc_step_s):
            raise ValueError("need 0 < ttc_step_s < ttc_horizon_s")
        if not self.direction_ok_m <= self.direction_violation_m:
            raise ValueError("need direction_ok_m <= direction_violation_m")
        if not (self.comfort_window_s > 0 and self.max_overspeed_mps > 0):
            raise ValueError("comfort_window_s and max_overspeed_mps must be > 0")


@dataclasses.dataclass(frozen=True)
class CollisionEvent:
    """The first contact of the ego with one agent in an episode."""

    agent: int  # index into the trace's agents
    step: int  # step of the first contact
    time_s: float  # [s] from the episode start
    type: str  # occplan.metrics.at_fault.CollisionType name
    at_fault: bool
    category: str  # "vehicle", "vru" (pedestrian, bicycle) or "object"


@dataclasses.dataclass(frozen=True)
class EpisodeScores:
    """The closed-loop metrics of one episode (NaN: not defined for it, e.g. no map layer).

    Ratios and 0/1 flags are floats in [0, 1]; ``to_dict`` / ``from_dict`` round-trip it
    through JSON (one line of a ``per_episode.jsonl``).
    """

    episode: str
    scene: str
    kind: str
    planner: str
    duration_s: float  # [s]
    collisions: tuple[CollisionEvent, ...]  # first contact per agent, in time order
    at_fault_multiplier: float  # nuPlan's no_ego_at_fault_collisions: 1, 0.5 or 0
    drivable_share: float  # steps with every ego corner on the drivable area
    drivable_compliance: float  # 1, or 0 once a corner was >= the tolerance off it
    direction_compliance: float  # 1, 0.5 or 0
    max_against_m: float  # [m] largest distance driven against the lane in the window
    progress_m: float  # [m] ego progress along the route
    expert_progress_m: float  # [m] the expert's
    progress_ratio: float  # nuPlan's ego_progress_along_expert_route
    making_progress: float  # 1 if progress_ratio >= the threshold, else 0
    min_ttc_s: float  # [s] smallest time to collision (inf: none within the horizon)
    ttc_within_bound: float  # 1 if the TTC never fell to the bound
    comfortable: float  # 1 if within every comfort threshold
    comfort_extremes: dict[str, float]  # worst value of each comfort signal
    speed_compliance: float  # nuPlan's speed_limit_compliance
    max_overspeed_mps: float  # [m/s]
    fallback_share: float  # replans that used the planner's fallback
    score: float  # multipliers x weighted mean

    @property
    def num_collisions(self) -> int:
        return len(self.collisions)

    @property
    def num_at_fault(self) -> int:
        return sum(c.at_fault for c in self.collisions)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (NaN as null, infinity as "inf")."""
        d = dataclasses.asdict(self)
        d["collisions"] = [dataclasses.asdict(c) for c in self.collisions]
        return _json_safe(d)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EpisodeScores:
        """The inverse of :meth:`to_dict`; a missing or malformed field is a DataError."""
        try:
            fields = {f.name for f in dataclasses.fields(cls)}
            kw = {k: d[k] for k in fields}
            kw["collisions"] = tuple(CollisionEvent(**c) for c in d["collisions"])
            kw["comfort_extremes"] = {k: _num(v) for k, v in d["comfort_extremes"].items()}
            for f in dataclasses.fields(cls):
                if f.type == "float":
                    kw[f.name] = _num(kw[f.name])
            return cls(**kw)
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise DataError(f"EpisodeScores record {d.get('episode', '?')}: {err!r}") from None


# --------------------------------------------------------------------------------------
# One episode
# --------------------------------------------------------------------------------------


def score_episode(trace: EpisodeTrace, config: ClosedLoopConfig = ClosedLoopConfig()
                  ) -> EpisodeScores:  # fmt: skip
    """Every closed-loop metric of one episode (module docstring, docs/metrics.md)."""
    if not isinstance(trace, EpisodeTrace):
        raise DataError(f"score_episode: expected an EpisodeTrace, got {type(trace).__name__}")
    ego = np.asarray(trace.ego, dtype=np.float64)
    corners = box_corners(ego[:, 0], ego[:, 1], ego[:, 2], trace.ego_length, trace.ego_width)
    on_drivable, far = _drivable(trace, corners, config)
    lane_of = _lane_assignment(trace, ego[:, :2])
    changing = _changing_lanes(trace, ego)
    events = _collisions(trace, ego, changing, on_drivable, config)
    direction, against = _direction(trace, ego[:, :2], lane_of, config)
    progress, expert_progress, ratio = _progress(trace, config)
    ttc = _time_to_collision(trace, ego, events, changing, on_drivable, config)
    comfortable, extremes = _comfort(ego, trace.dt, config)
    speed_score, overspeed = _speed(trace, ego, lane_of, config)

    at_fault_mult = _at_fault_multiplier(events, config)
    drivable_compliance = math.nan if far is None else float(not far.any())
    making = math.nan if math.isnan(ratio) else float(ratio >= config.making_progress_ratio)
    ttc_ok = float(np.all(ttc > config.ttc_bound_s))
    multipliers = at_fault_mult * np.prod([v for v in (drivable_compliance, direction, making)
                                           if not math.isnan(v)])  # fmt: skip
    weighted = [(config.weight_progress, ratio), (config.weight_ttc, ttc_ok),
                (config.weight_speed, speed_score), (config.weight_comfort, comfortable)]
    defined = [(w, v) for w, v in weighted if not math.isnan(v)]
    mean = sum(w * v for w, v in defined) / sum(w for w, _ in defined)
    score = math.nan if math.isnan(ratio) else float(multipliers * mean)
    fallback = np.asarray(trace.fallback, dtype=bool)
    return EpisodeScores(
        episode=trace.episode, scene=trace.scene or trace.episode, kind=trace.kind,
        planner=trace.planner, duration_s=float(trace.duration), collisions=tuple(events),
        at_fault_multiplier=at_fault_mult,
        drivable_share=math.nan if on_drivable is None else float(on_drivable.mean()),
        drivable_compliance=drivable_compliance, direction_compliance=direction,
        max_against_m=against, progress_m=progress, expert_progress_m=expert_progress,
        progress_ratio=ratio, making_progress=making, min_ttc_s=float(ttc.min()),
        ttc_within_bound=ttc_ok, comfortable=comfortable, comfort_extremes=extremes,
        speed_compliance=speed_score, max_overspeed_mps=overspeed,
        fallback_share=float(fallback.mean()) if fallback.size else 0.0, score=score,
    )  # fmt: skip


def agent_category(lidarseg: int) -> str:
    """nuPlan's collision categories from a lidarseg index: "vru" (human.*, bicycle),
    "vehicle" (the other vehicle.*) or "object" (anything else)."""
    if lidarseg in LIDARSEG_HUMAN or lidarseg == BICYCLE_LIDARSEG:
        return "vru"
    return "vehicle" if lidarseg in LIDARSEG_VEHICLE else "object"


def _ego_box(trace: EpisodeTrace, ego: np.ndarray, t: int) -> BoxState:
    x, y, yaw, v = ego[t]
    return BoxState(x, y, yaw, trace.ego_length, trace.ego_width, v, trace.ego_rear_axle_offset)


def _agent_box(trace: EpisodeTrace, t: int, n: int) -> BoxState:
    x, y, yaw, v = np.asarray(trace.agents)[t, n]
    length, width = np.asarray(trace.agent_size)[n]
    return BoxState(x, y, yaw, float(length), float(width), v)


def _agent_corners(trace: EpisodeTrace) -> tuple[np.ndarray, np.ndarray]:
    """Agent corners (T, N, 4, 2) [m] (invalid steps at a far point) and the valid mask."""
    ag = np.where(np.asarray(trace.agent_valid)[..., None], np.asarray(trace.agents), 0.0)
    size = np.asarray(trace.agent_size, dtype=np.float64)
    c = box_corners(ag[..., 0], ag[..., 1], ag[..., 2], size[:, 0], size[:, 1])
    return c, np.asarray(trace.agent_valid)


def _drivable(trace: EpisodeTrace, corners: np.ndarray, config: ClosedLoopConfig):
    """(on (T,) every corner on the drivable area, far (T,) a corner >= the tolerance off
    it), or (None, None) without a drivable layer."""
    layer = trace.map.drivable
    if layer is None:
        return None, None
    pts = corners.reshape(-1, 2)  # (T * 4, 2)
    if isinstance(layer, DrivableRaster):
        mask = np.asarray(layer.mask)
        res = layer.resolution
        ij = np.floor((pts - np.asarray(layer.origin)) / res).astype(np.int64)
        inside = np.all((ij >= 0) & (ij < np.array(mask.shape)), axis=1)
        i, j = np.clip(ij[:, 0], 0, mask.shape[0] - 1), np.clip(ij[:, 1], 0, mask.shape[1] - 1)
        on = inside & mask[i, j]
        # Distance from a cell centre to the nearest drivable cell centre, minus half a cell:
        # the distance to the drivable area's edge, to within half a cell.
        dist = distance_transform_edt(~mask, sampling=res) - 0.5 * res if mask.any() else None
        off = np.full(len(pts), np.inf) if dist is None else np.where(inside, dist[i, j], np.inf)
        off = np.where(on, 0.0, off)
    else:
        points = shapely.points(pts)
        on = np.asarray(shapely.intersects(layer, points))
        off = np.where(on, 0.0, np.asarray(shapely.distance(layer, points)))
    on = on.reshape(-1, 4).all(axis=1)
    far = (off.reshape(-1, 4) >= config.drivable_tolerance_m).any(axis=1)
    return on, far


def _lane_assignment(trace: EpisodeTrace, xy: np.ndarray) -> list[int | None]:
    """The lane of the ego centre at each step: the previous step's while it still holds
    the centre, else the first lane that does, else None (nuPlan's driven route)."""
    lanes = trace.map.lanes
    out: list[int | None] = [None] * len(xy)
    if not lanes:
        return out
    points = shapely.points(xy)
    inside = np.stack([np.asarray(shapely.intersects(lane.polygon, points)) for lane in lanes],
                      axis=1)  # (T, L)  # fmt: skip
    prev = None
    for t in range(len(xy)):
        if prev is not None and inside[t, prev]:
            out[t] = prev
        elif inside[t].any():
            out[t] = int(np.argmax(inside[t]))
        prev = out[t]
    return out


def _changing_lanes(trace: EpisodeTrace, ego: np.ndarray) -> np.ndarray:
    """(T,) bool: the ego box overlaps two or more lanes (nuPlan); without lane polygons,
    it leaves a lane-wide corridor around the route (at_fault.off_corridor)."""
    lanes = trace.map.lanes
    if not lanes:
        return off_corridor(ego[:, :2], trace.map.route, trace.ego_width)
    polys = [lane.polygon for lane in lanes]
    return np.array([in_multiple_lanes(_ego_box(trace, ego, t), polys) for t in range(len(ego))])


def _collisions(trace, ego, changing, on_drivable, config) -> list[CollisionEvent]:
    """First contact with each agent, classified and blamed at that step."""
    agent_c, valid = _agent_corners(trace)
    ego_c = box_corners(ego[:, 0], ego[:, 1], ego[:, 2], trace.ego_length, trace.ego_width)
    touch = boxes_overlap(ego_c[:, None], agent_c) & valid  # (T, N)
    types = np.asarray(trace.agent_type)
    events = []
    for n in np.flatnonzero(touch.any(axis=0)):
        for t in np.flatnonzero(touch[:, n]):
            e, a = _ego_box(trace, ego, t), _agent_box(trace, t, n)
            kind = collision_type(e, a)
            if kind is None:  # touching only to within the screening's rounding
                continue
            drivable = True if on_drivable is None else bool(on_drivable[t])
            fault = is_at_fault(e, a, bool(changing[t]), drivable)
            events.append(CollisionEvent(int(n), int(t), float(t * trace.dt), kind.name, fault,
                                         agent_category(int(types[n]))))  # fmt: skip
            break
    return sorted(events, key=lambda c: (c.step, c.agent))


def _at_fault_multiplier(events: list[CollisionEvent], config: ClosedLoopConfig) -> float:
    """nuPlan's no_ego_at_fault_collisions: prod over categories of max(0, 1 - n / (k + 1)),
    k = 0 for vehicles and VRUs, ``object_collisions_allowed`` for objects."""
    out = 1.0
    for cat, allowed in (("vehicle", 0), ("vru", 0), ("object", config.object_collisions_allowed)):
        n = sum(c.at_fault and c.category == cat for c in events)
        out *= max(0.0, 1.0 - n / (allowed + 1))
    return out


def _direction(trace, xy, lane_of, config) -> tuple[float, float]:
    """(compliance 1 / 0.5 / 0, largest distance [m] driven against the lane direction
    within the horizon); (NaN, NaN) without lanes."""
    lanes = trace.map.lanes
    if not lanes:
        return math.nan, math.nan
    lines = [shapely.LineString(lane.centreline) for lane in lanes]
    along = np.zeros(len(xy))  # progress along the lane's centreline in each step [m]
    for t in range(1, len(xy)):
        k = lane_of[t]
        if k is not None and lane_of[t - 1] == k:
            along[t] = lines[k].project(shapely.Point(xy[t])) - \
                lines[k].project(shapely.Point(xy[t - 1]))
    n = int(round(config.direction_horizon_s / trace.dt))
    window = np.array([along[max(0, t - n): t + 1].sum() for t in range(len(xy))])
    against = float(max(0.0, -window.min()))
    if against < config.direction_ok_m:
        return 1.0, against
    return (0.5 if against < config.direction_violation_m else 0.0), against


def _progress(trace: EpisodeTrace, config: ClosedLoopConfig) -> tuple[float, float, float]:
    """(ego progress [m], expert progress [m], ratio): progress is the route arc length of
    the last centre minus that of the first; ratio = 0 if the ego went back more than the
    threshold, else min(1, max(ego, thr) / max(expert, thr)) (nuPlan); NaN without expert."""
    route = shapely.LineString(np.asarray(trace.map.route, dtype=np.float64))

    def along(states: np.ndarray) -> float:
        return float(route.project(shapely.Point(states[-1, :2]))
                     - route.project(shapely.Point(states[0, :2])))  # fmt: skip

    ego = along(np.asarray(trace.ego))
    if trace.expert is None:
        return ego, math.nan, math.nan
    expert = along(np.asarray(trace.expert))
    thr = config.min_progress_m
    ratio = 0.0 if ego < -thr else min(1.0, max(ego, thr) / max(expert, thr))
    return ego, expert, float(ratio)


def _relative_angle(ego: np.ndarray, rear_offset: float, agents: np.ndarray) -> np.ndarray:
    """(T, N) angle [rad] between the ego heading and the direction from its rear axle to
    each agent centre (nuPlan's ``get_agent_relative_angle``)."""
    c, s = np.cos(ego[:, 2]), np.sin(ego[:, 2])
    rear = ego[:, :2] - rear_offset * np.stack([c, s], axis=1)
    d = agents[..., :2] - rear[:, None]  # (T, N, 2)
    norm = np.maximum(np.linalg.norm(d, axis=-1), 1e-9)
    return np.arccos(np.clip((d[..., 0] * c[:, None] + d[..., 1] * s[:, None]) / norm, -1, 1))


def _time_to_collision(trace, ego, events, changing, on_drivable, config) -> np.ndarray:
    """(T,) time to collision [s] (inf: none within the horizon), nuPlan's rule: 0 at the
    step of an at-fault collision; none while the ego stands; else the first overlap of the
    ego and each relevant agent projected at constant speed and heading."""
    t_steps = len(ego)
    agents = np.where(np.asarray(trace.agent_valid)[..., None], np.asarray(trace.agents), 0.0)
    valid = np.asarray(trace.agent_valid).copy()
    for c in events:  # a collided agent leaves the TTC from its first contact on
        valid[c.step:, c.agent] = False
    angle = _relative_angle(ego, trace.ego_rear_axle_offset, agents)
    ahead = angle < np.deg2rad(config.ahead_deg)
    not_behind = angle <= np.deg2rad(config.behind_deg)
    lateral_ok = changing.copy()
    if on_drivable is not None:
        lateral_ok |= ~on_drivable
    relevant = valid & (ahead | (lateral_ok[:, None] & not_behind))  # (T, N)
    relevant &= (np.abs(ego[:, 3]) > config.ttc_stopped_speed_mps)[:, None]
    times = np.arange(config.ttc_step_s, config.ttc_horizon_s - 1e-9, config.ttc_step_s)  # (K,)
    ttc = np.full(t_steps, np.inf)
    size = np.asarray(trace.agent_size, dtype=np.float64)
    # Only pairs that can meet within the horizon: centre distance within what the relative
    # velocity covers plus half of both diagonals.
    def velocity(s: np.ndarray) -> np.ndarray:
        return s[..., 3:4] * np.stack([np.cos(s[..., 2]), np.sin(s[..., 2])], axis=-1)

    v_rel = np.linalg.norm(velocity(ego)[:, None] - velocity(agents), axis=-1)  # (T, N)
    reach = v_rel * config.ttc_horizon_s
    reach += 0.5 * (np.hypot(trace.ego_length, trace.ego_width) + np.hypot(*size.T))[None]
    near = np.linalg.norm(agents[..., :2] - ego[:, None, :2], axis=-1) <= reach
    ti, ni = np.nonzero(relevant & near)  # (P,) pairs of step and agent
    if ti.size:
        e, a = ego[ti][:, None], agents[ti, ni][:, None]  # (P, 1, 4)
        tk = times[None, :]  # (1, K)
        ec = box_corners(e[..., 0] + tk * e[..., 3] * np.cos(e[..., 2]),
                         e[..., 1] + tk * e[..., 3] * np.sin(e[..., 2]), e[..., 2],
                         trace.ego_length, trace.ego_width)  # (P, K, 4, 2)
        ac = box_corners(a[..., 0] + tk * a[..., 3] * np.cos(a[..., 2]),
                         a[..., 1] + tk * a[..., 3] * np.sin(a[..., 2]), a[..., 2],
                         size[ni, 0][:, None], size[ni, 1][:, None])
        hit = boxes_overlap(ec, ac)  # (P, K)
        found = hit.any(axis=1)
        np.minimum.at(ttc, ti[found], times[np.argmax(hit[found], axis=1)])
    for c in events:
        if c.at_fault:
            ttc[c.step] = 0.0
    return ttc


def _savgol_window(dt: float, n: int, config: ClosedLoopConfig) -> int:
    return min(max(int(round(config.comfort_window_s / dt)) + 1, config.comfort_polyorder + 1), n)


def comfort_signals(ego: np.ndarray, dt: float, config: ClosedLoopConfig = ClosedLoopConfig()
                    ) -> dict[str, np.ndarray]:  # fmt: skip
    """The six comfort signals (T,) of a driven path: lon_accel [m/s^2], lat_accel
    (speed x yaw rate) [m/s^2], jerk (derivative of the acceleration magnitude) [m/s^3],
    lon_jerk [m/s^3], yaw_rate [rad/s], yaw_accel [rad/s^2]; Savitzky-Golay derivatives
    (``comfort_window_s`` span, order 2, as nuPlan) of the speed and the unwrapped heading."""
    n = len(ego)
    w = _savgol_window(dt, n, config)
    order = min(config.comfort_polyorder, w - 1)

    def d(y):
        return savgol_filter(y, w, order, deriv=1, delta=dt, mode="interp")

    speed, yaw = ego[:, 3], np.unwrap(ego[:, 2])
    lon, yaw_rate = d(speed), d(yaw)
    lat = speed * yaw_rate
    return {"lon_accel": lon, "lat_accel": lat, "jerk": d(np.hypot(lon, lat)),
            "lon_jerk": d(lon), "yaw_rate": yaw_rate, "yaw_accel": d(yaw_rate)}


def _comfort(ego: np.ndarray, dt: float, config: ClosedLoopConfig):
    """(1 if comfortable else 0, extremes): lon_accel min and max, the others' max |.|."""
    if len(ego) < 3:
        return math.nan, {}
    sig = comfort_signals(ego, dt, config)
    lim = config.comfort
    ext = {"lon_accel_min": float(sig["lon_accel"].min()),
           "lon_accel_max": float(sig["lon_accel"].max())}
    bounds = {"lat_accel": lim.max_abs_lat_accel_mps2, "jerk": lim.max_abs_jerk_mps3,
              "lon_jerk": lim.max_abs_lon_jerk_mps3, "yaw_rate": lim.max_abs_yaw_rate_radps,
              "yaw_accel": lim.max_abs_yaw_accel_radps2}
    ok = lim.min_lon_accel_mps2 <= ext["lon_accel_min"] and \
        ext["lon_accel_max"] <= lim.max_lon_accel_mps2
    for k, b in bounds.items():
        ext[k] = float(np.abs(sig[k]).max())
        ok &= ext[k] < b
    return float(ok), ext


def _speed(trace, ego, lane_of, config) -> tuple[float, float]:
    """(speed-limit compliance, largest overspeed [m/s]); NaN where no limit is known."""
    limits = np.full(len(ego), np.nan)
    for t, k in enumerate(lane_of):
        lane_limit = None if k is None else trace.map.lanes[k].speed_limit
        limit = trace.map.speed_limit if lane_limit is None else lane_limit
        if limit is not None:
            limits[t] = limit
    known = np.isfinite(limits)
    if not known.any():
        return math.nan, math.nan
    over = np.where(known, np.maximum(ego[:, 3] - np.where(known, limits, 0.0), 0.0), 0.0)
    if trace.duration <= 0 or not over.any():
        return 1.0, float(over.max())
    loss = over.sum() * trace.dt / (config.max_overspeed_mps * trace.duration)
    return float(max(0.0, 1.0 - loss)), float(over.max())


# --------------------------------------------------------------------------------------
# Aggregation, tables, files
# --------------------------------------------------------------------------------------

ROW_METRICS: tuple[tuple[str, str, str], ...] = (
    # (key, column label, how it is pooled over the row's episodes)
    ("score", "Score (x100)", "mean episode score x 100 (nuPlan closed-loop score)"),
    ("at_fault_rate", "At-fault col. (%)", "episodes with an at-fault collision"),
    ("collision_rate", "Any col. (%)", "episodes with any collision"),
    ("drivable_compliance", "Drivable (%)", "episodes never off the drivable area"),
    ("drivable_share", "On drivable (%)", "mean share of steps with every corner on it"),
    ("direction_compliance", "Direction (%)", "mean driving-direction compliance x 100"),
    ("progress_ratio", "Progress (%)", "mean progress ratio against the expert x 100"),
    ("making_progress", "Making progress (%)", "episodes with progress ratio >= 0.2"),
    ("ttc_within_bound", "TTC > 0.95 s (%)", "episodes whose TTC never fell to 0.95 s"),
    ("comfortable", "Comfortable (%)", "episodes within every comfort threshold"),
    ("speed_compliance", "Speed (%)", "mean speed-limit compliance x 100"),
    ("fallback_share", "Fallback (%)", "mean share of replans that fell back"),
)  # fmt: skip
"""Pooled columns of a row (metrics.json key, table label, definition)."""
INTERVAL_METRICS = ("score", "at_fault_rate", "progress_ratio")
"""Columns reported with a scene-bootstrap interval and paired against the learned row."""


def _episode_values(s: EpisodeScores) -> dict[str, float]:
    """An episode's contribution to each pooled column, in percent (NaN: undefined)."""
    return {
        "score": 100.0 * s.score, "at_fault_rate": 100.0 * (s.num_at_fault > 0),
        "collision_rate": 100.0 * (s.num_collisions > 0),
        **{k: 100.0 * getattr(s, k) for k, _, _ in ROW_METRICS[3:]},
    }  # fmt: skip


def _pool(scores: list[EpisodeScores]) -> dict[str, Any]:
    """Pooled columns of a set of episodes, with intervals for ``INTERVAL_METRICS``."""
    vals = [_episode_values(s) for s in scores]
    out: dict[str, Any] = {"episodes": len(scores), "scenes": len({s.scene for s in scores}),
                           "at_fault_collisions": sum(s.num_at_fault for s in scores),
                           "collisions": sum(s.num_collisions for s in scores)}  # fmt: skip
    for key, _, _ in ROW_METRICS:
        col = np.array([v[key] for v in vals], dtype=np.float64)
        out[key] = float(np.mean(col[np.isfinite(col)])) if np.isfinite(col).any() else math.nan
    units = _units(scores)
    if units:
        boot = scene_bootstrap_mean(units, INTERVAL_METRICS)
        out |= {f"{k}_ci95": boot[f"{k}_ci95"] for k in INTERVAL_METRICS}
    else:
        out |= {f"{k}_ci95": [math.nan, math.nan] for k in INTERVAL_METRICS}
    return out


def _units(scores: list[EpisodeScores]) -> list[PairedValues]:
    """Episodes with every interval metric defined, as bootstrap units."""
    units = []
    for s in scores:
        v = _episode_values(s)
        values = tuple(v[k] for k in INTERVAL_METRICS)
        if all(math.isfinite(x) for x in values):
            units.append(PairedValues(s.scene, s.episode, values))
    return units


def _paired(reference: list[EpisodeScores], row: list[EpisodeScores]) -> dict | None:
    """The row's change against the reference over the episodes both scored (None: none)."""
    ref_units = {(u.scene, u.token): u for u in _units(reference)}
    row_units = {(u.scene, u.token): u for u in _units(row)}
    common = sorted(ref_units.keys() & row_units.keys())
    if not common:
        return None
    return paired_values_change([ref_units[k] for k in common], [row_units[k] for k in common],
                                INTERVAL_METRICS)  # fmt: skip


def summarize(scores: Sequence[EpisodeScores], reference: str = REFERENCE_ROW,
              metadata: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Pool episode scores per planner row, overall and per scenario kind.

    Returns the metrics.json content: ``{"format", "format_version", "metadata",
    "labels", "rows": {planner: {"all": pooled, "by_kind": {kind: pooled}}},
    "paired_vs_<reference>": {planner: {"all": change, "by_kind": {...}}}}``, where
    ``pooled`` holds ``ROW_METRICS`` (percent), ``episodes``, ``scenes``, collision counts
    and ``<metric>_ci95`` for ``INTERVAL_METRICS``, and ``change`` is
    :func:`occplan.metrics.paired.paired_values_change` over the episodes both rows scored
    (``<metric>_diff`` in points, ``<metric>_change_pct``, with intervals). Rows keep their
    first-seen order; the same (planner, episode) twice is an error.
    """
    seen: set[tuple[str, str]] = set()
    by_row: dict[str, list[EpisodeScores]] = {}
    for s in scores:
        if not isinstance(s, EpisodeScores):
            raise DataError(f"summarize: expected EpisodeScores, got {type(s).__name__}")
        if (s.planner, s.episode) in seen:
            raise DataError(f"summarize: episode {s.episode} of row {s.planner} given twice")
        seen.add((s.planner, s.episode))
        by_row.setdefault(s.planner, []).append(s)
    rows: dict[str, Any] = {}
    for planner, eps in by_row.items():
        kinds = sorted({s.kind for s in eps})
        rows[planner] = {ALL_KINDS: _pool(eps),
                         "by_kind": {k: _pool([s for s in eps if s.kind == k]) for k in kinds}}
    paired: dict[str, Any] = {}
    if reference in by_row:
        ref = by_row[reference]
        for planner, eps in by_row.items():
            if planner == reference:
                continue
            kinds = sorted({s.kind for s in eps})
            entry = {ALL_KINDS: _paired(ref, eps), "by_kind": {
                k: _paired([s for s in ref if s.kind == k], [s for s in eps if s.kind == k])
                for k in kinds}}  # fmt: skip
            paired[planner] = entry
    return _json_safe({
        "format": RESULTS_KIND, "format_version": RESULTS_FORMAT_VERSION,
        "metadata": dict(metadata or {}),
        "labels": {k: label for k, label, _ in ROW_METRICS},
        "rows": rows, f"paired_vs_{reference}": paired, "reference": reference,
    })  # fmt: skip


def _cell(value, ci=None, digits: int = 1) -> str:
    v = _num(value)
    text = format_cell(v, digits)
    if ci is not None and text != "-" and all(math.isfinite(_num(c)) for c in ci):
        text += f" [{_num(ci[0]):.{digits}f}, {_num(ci[1]):.{digits}f}]"
    return text


def _signed_ci(value, ci, digits: int = 1) -> str:
    v = _num(value)
    if not math.isfinite(v):
        return "-"
    lo, hi = (_num(c) for c in ci)
    body = f"{round(v, digits) + 0.0:+.{digits}f}"
    if math.isfinite(lo) and math.isfinite(hi):
        body += f" [{round(lo, digits) + 0.0:+.{digits}f}, {round(hi, digits) + 0.0:+.{digits}f}]"
    return body


def format_table(summary: Mapping[str, Any]) -> str:
    """table.md: every row over all kinds (score, at-fault rate and progress with their 95 %
    scene-bootstrap intervals), the main columns per scenario kind, and the paired change
    of every row against the reference row; headed by ``metadata["agents"]`` where given
    (which other road users the table used: reactive or replayed)."""
    rows = summary["rows"]
    ci_keys = set(INTERVAL_METRICS)
    header = ["Planner", "Episodes"] + [label for _, label, _ in ROW_METRICS]
    body = [[name, str(r[ALL_KINDS]["episodes"])]
            + [_cell(r[ALL_KINDS][k], r[ALL_KINDS].get(f"{k}_ci95") if k in ci_keys else None)
               for k, _, _ in ROW_METRICS] for name, r in rows.items()]  # fmt: skip
    out = ["All scenario kinds (95 % intervals from resampling scenes):", "",
           markdown_table(header, body)]  # fmt: skip
    agents = (summary.get("metadata") or {}).get("agents")
    if agents:  # reactive or replayed agents change what a score means (docs/metrics.md)
        out = [f"Other road users: {agents}.", ""] + out
    main = ("score", "at_fault_rate", "collision_rate", "drivable_compliance",
            "progress_ratio", "ttc_within_bound")
    labels = dict((k, label) for k, label, _ in ROW_METRICS)
    kinds = sorted({k for r in rows.values() for k in r["by_kind"]})
    body = [[kind, name, str(r["by_kind"][kind]["episodes"])]
            + [_cell(r["by_kind"][kind][k]) for k in main]
            for kind in kinds for name, r in rows.items() if kind in r["by_kind"]]  # fmt: skip
    out += ["Per scenario kind:", "",
            markdown_table(["Kind", "Planner", "Episodes"] + [labels[k] for k in main],
                           body, labels=2)]  # fmt: skip
    reference = summary.get("reference", REFERENCE_ROW)
    paired = summary.get(f"paired_vs_{reference}") or {}
    body, fewest = [], None
    for name, p in paired.items():
        for kind, change in [(ALL_KINDS, p[ALL_KINDS])] + sorted(p["by_kind"].items()):
            if change is None:
                continue
            fewest = change["scenes"] if fewest is None else min(fewest, change["scenes"])
            body.append([name, kind, str(change["units"]),
                         _signed_ci(change["score_diff"], change["score_diff_ci95"]),
                         _signed_ci(change["at_fault_rate_diff"],
                                    change["at_fault_rate_diff_ci95"]),
                         _signed_ci(change["at_fault_rate_change_pct"],
                                    change["at_fault_rate_change_pct_ci95"], 0),
                         _signed_ci(change["progress_ratio_diff"],
                                    change["progress_ratio_diff_ci95"])])  # fmt: skip
    if body:
        out += [f"Change against the {reference} row over the same episodes (95 % interval "
                "from resampling scenes):", "",
                markdown_table(["Planner", "Kind", "Episodes", "Score diff (points)",
                                "At-fault col. diff (points)", "At-fault col. change (%)",
                                "Progress diff (points)"], body, labels=2)]  # fmt: skip
        if fewest is not None and fewest < MIN_SCENES:
            out.append(f"Warning: some intervals rest on {fewest} scene(s), fewer than "
                       f"{MIN_SCENES}: too few to say how sure a change is.\n")
    return "\n".join(out)


def write_results(out_dir: str | os.PathLike, scores: Sequence[EpisodeScores],
                  metadata: Mapping[str, Any] | None = None,
                  reference: str = REFERENCE_ROW) -> dict[str, Any]:
    """Write ``metrics.json`` (:func:`summarize`) and ``table.md`` (:func:`format_table`)
    into ``out_dir``, each atomically; returns the summary."""
    summary = summarize(scores, reference, metadata)
    os.makedirs(out_dir, exist_ok=True)
    text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
    atomic_write_text(os.path.join(out_dir, "metrics.json"), text)
    atomic_write_text(os.path.join(out_dir, "table.md"), format_table(summary))
    return summary


def _num(v) -> float:
    """A JSON number back to float: None -> NaN, "inf" / "-inf" -> infinity."""
    return math.nan if v is None else float(v)


def _json_safe(value: Any) -> Any:
    """NaN as None, infinity as "inf" / "-inf", numpy scalars as Python numbers."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else (None if math.isnan(v) else str(v))
    if isinstance(value, Mapping):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


__all__ = [
    "ClosedLoopConfig",
    "CollisionEvent",
    "EpisodeScores",
    "agent_category",
    "comfort_signals",
    "format_table",
    "score_episode",
    "summarize",
    "write_results",
]
