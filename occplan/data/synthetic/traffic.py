"""Highway-type scenes: multi-lane carriageways at speed, dense traffic, on-ramps, waves.

The kinds ``highway``, ``dense``, ``merge`` and ``stop_and_go`` share one layout: a
dual carriageway (``n`` lanes each way, a median with a concrete barrier, paved
shoulders, guard rails, lighting poles, trees and a few buildings on the verges; no
sidewalks, no pedestrians), straight or with a wide curve built for
``TrafficConfig.max_curve_lat_accel`` at the fastest lane's speed. Same world frame
as :mod:`occplan.data.synthetic.world` (ego starts at the origin heading +x).

Traffic per kind:
* ``highway``: 3-5 lanes at 20-33 m/s (faster on the left), trucks and buses mostly on
  the right lanes, 1.5-4 s headways; in half of the scenes a faster car from a
  neighbouring lane cuts into the ego's gap;
* ``dense``: 2-4 lanes at 10-22 m/s, every lane (the ego's included, ahead and
  behind) filled at 1-2 s headways; one or two neighbours cut into the ego's gap;
* ``merge``: the ego starts on the acceleration lane of an on-ramp (140-240 m left
  before its taper) and changes into the carriageway's right lane when the lane is
  free (IDM against the lane end meanwhile);
* ``stop_and_go``: 2-4 lanes at 10-22 m/s and 1-2 s headways; the first vehicle
  ahead of the ego in each lane brakes at 3-6 m/s^2 down to 0-6 m/s, holds for
  1-3 s and speeds up again, every 9-14 s (the followers propagate the wave).
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union

from occplan.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, MANMADE
from occplan.data.synthetic.config import ExpertLimits, SynthConfig, TrafficConfig
from occplan.data.synthetic.paths import Path, arc, join, straight
from occplan.data.synthetic.world import (
    AGENT_TYPES,
    ROAD_BACK,
    Agent,
    Road,
    SceneLayout,
    StaticBlock,
    _add_tree,
    _agent,
    _rect,
)

HIGHWAY_KINDS: tuple[str, ...] = ("highway", "dense", "merge", "stop_and_go")
SHOULDER = (2.0, 3.0)  # [m] paved shoulder width range
MEDIAN_HALF = (1.5, 3.0)  # [m] median half-width range
TAPER = 50.0  # [m] length over which an acceleration lane narrows to the shoulder
BARRIER_SEGMENT = 12.0  # [m] length of one median-barrier / guard-rail block
MIN_GAP = 2.5  # [m] bumper gap added to every time headway when vehicles are placed
HEAVY = ("truck", "truck", "truck", "bus")  # heavy vehicles drawn (trucks three times as often)
HEAVY_MAX_SPEED = 25.0  # [m/s] cap of a heavy vehicle's desired speed (then x 0.92)


def build_highway_scene(
    kind: str, rng: np.random.Generator, cfg: SynthConfig, tcfg: TrafficConfig, duration: float
) -> SceneLayout:
    """Draw the carriageway, scenery and traffic of one ``HIGHWAY_KINDS`` scene."""
    if kind not in HIGHWAY_KINDS:
        raise ValueError(f"unknown highway scenario kind {kind!r}; expected one of {HIGHWAY_KINDS}")
    W = cfg.lane_width
    if kind == "highway":
        n_fwd = int(rng.integers(tcfg.highway_lanes[0], tcfg.highway_lanes[1] + 1))
        v_ref = float(rng.uniform(*tcfg.highway_speed))
    elif kind == "merge":
        n_fwd = int(rng.integers(2, 4))
        v_ref = float(rng.uniform(tcfg.dense_speed[1] - 4.0, tcfg.highway_speed[1] - 6.0))
    else:
        n_fwd = int(rng.integers(2, 5))
        v_ref = float(rng.uniform(*tcfg.dense_speed))
    v_top = min(tcfg.max_speed - 1.5, 1.1 * v_ref)  # [m/s] the fastest lane's speed
    median = float(rng.uniform(*MEDIAN_HALF))
    shoulder = float(rng.uniform(*SHOULDER))
    ahead = ROAD_BACK + (v_top + 5.0) * duration + 400.0
    curved = rng.random() < 0.4
    if curved:
        r_min = max(400.0, v_top**2 / tcfg.max_curve_lat_accel)
        radius = float(rng.uniform(r_min, r_min + 1500.0))
        angle = float(rng.uniform(0.1, 0.35)) * (1 if rng.random() < 0.5 else -1)
        p = straight(np.array([-ROAD_BACK, 0.0]), 0.0, ROAD_BACK + float(rng.uniform(20.0, 200.0)))
        p = join(p, arc(p[-1], 0.0, radius, angle))
        p = join(p, straight(p[-1], angle, ahead))
    else:
        p = straight(np.array([-ROAD_BACK, 0.0]), 0.0, ROAD_BACK + ahead)
    centre = Path(p)
    road = Road(centre, n_fwd, n_fwd, W, median, shoulder, shoulder, 0.0)
    s0 = ROAD_BACK

    # --- drivable area (carriageways, shoulders, an on-ramp), median
    parts = [road.band(road.right_edge, road.left_edge)]
    lane_end = None
    if kind == "merge":
        d_in = -(median + n_fwd * W)  # inner edge of the acceleration lane
        d_out = d_in - W - shoulder
        s_end = s0 + float(rng.uniform(*tcfg.ramp_lane_length))
        s_start = s0 - float(rng.uniform(60.0, 100.0))
        parts.append(road.band(d_out, d_in, s_start - 30.0, s_end))
        steps = 8
        for k in range(steps):  # the taper, as steps of decreasing width
            d_k = d_out + (k + 1) / steps * (road.right_edge - d_out)
            parts.append(
                road.band(d_k, d_in, s_end + k * TAPER / steps, s_end + (k + 1) * TAPER / steps)
            )
        x, y, yaw = centre.pose(s_start, d_in - W / 2)
        ramp = Path(straight(np.array([float(x), float(y)]), float(yaw) + np.pi + 0.12, 160.0))
        ramp_road = Road(ramp, 1, 0, W, 0.0, 0.0, 0.0, 0.0)
        parts.append(ramp_road.band(-(W / 2 + 0.5), W / 2 + shoulder))
        lane_end = (s_end, road.fwd_offset(n_fwd))
    median_poly = road.band(-median, median)
    drivable = unary_union(parts).difference(median_poly)
    if drivable.geom_type == "MultiPolygon":  # the carriageways are apart: keep both
        drivable = unary_union([g for g in drivable.geoms if g.area > 50.0])

    # --- scenery
    ego_x_max = v_top * duration + 100.0
    s_lo, s_hi = s0 - 90.0, min(centre.length, s0 + ego_x_max + 60.0)
    statics: list[StaticBlock] = []
    s = s_lo
    while s < s_hi:  # median barrier (concrete, 0.8 m high)
        x, y, yaw = centre.pose(s + BARRIER_SEGMENT / 2, 0.0)
        statics.append(
            StaticBlock(MANMADE, float(x), float(y), float(yaw), BARRIER_SEGMENT, 0.6, 3, 4)
        )
        s += BARRIER_SEGMENT
    keep_out = drivable.buffer(1.5)
    for side in (-1, 1):
        edge = road.left_edge if side > 0 else road.right_edge
        if side < 0 and lane_end is not None:
            edge -= W  # beyond the acceleration lane
        s = s_lo
        while s < s_hi:  # guard rail just beyond the shoulder
            x, y, yaw = centre.pose(s + BARRIER_SEGMENT / 2, edge + side * 1.0)
            if not _rect(float(x), float(y), float(yaw), BARRIER_SEGMENT, 0.3).intersects(drivable):
                statics.append(
                    StaticBlock(MANMADE, float(x), float(y), float(yaw), BARRIER_SEGMENT, 0.3, 3, 4)
                )
            s += BARRIER_SEGMENT
        s = s_lo + float(rng.uniform(0.0, 30.0))
        while s < s_hi:  # lighting poles
            x, y, yaw = centre.pose(s, edge + side * 1.8)
            statics.append(
                StaticBlock(
                    MANMADE, float(x), float(y), float(yaw), 0.4, 0.4, 3, int(rng.integers(13, 16))
                )
            )
            s += float(rng.uniform(35.0, 60.0))
        s = s_lo
        while s < s_hi:  # trees in clusters, a building now and then
            if rng.random() < 0.5:
                for _ in range(int(rng.integers(1, 5))):
                    d = edge + side * float(rng.uniform(5.0, 22.0))
                    _add_tree(
                        statics,
                        road,
                        s + float(rng.uniform(0, 15)),
                        d,
                        float(rng.uniform(3.0, 6.5)),
                        keep_out,
                        rng,
                    )
            if rng.random() < 0.2:
                front, depth = float(rng.uniform(15.0, 35.0)), float(rng.uniform(10.0, 25.0))
                d_c = edge + side * (float(rng.uniform(18.0, 30.0)) + depth / 2)
                x, y, yaw = centre.pose(s + front / 2, d_c)
                if not _rect(float(x), float(y), float(yaw), front, depth).intersects(keep_out):
                    top = int(rng.integers(8, 16))
                    statics.append(
                        StaticBlock(MANMADE, float(x), float(y), float(yaw), front, depth, 1, top)
                    )
            s += float(rng.uniform(15.0, 40.0))

    # --- ego
    if kind == "merge":
        ego_lane = n_fwd  # the acceleration lane
        v_lane_ego = _lane_speed(v_ref, v_top, n_fwd, n_fwd - 1)
        ego_v_des = min(v_top, v_lane_ego * float(rng.uniform(1.0, 1.08)))
        ego_v0 = v_lane_ego * float(rng.uniform(0.8, 0.95))
        ego_lanes = [road.fwd_offset(n_fwd), road.fwd_offset(n_fwd - 1)]
    else:
        ego_lane = int(rng.integers(0, n_fwd))
        ego_v_des = min(
            v_top, _lane_speed(v_ref, v_top, n_fwd, ego_lane) * float(rng.uniform(0.95, 1.05))
        )
        ego_v0 = ego_v_des * float(rng.uniform(0.85, 1.0))
        ego_lanes = []
    sc = SceneLayout(
        kind=kind,
        layout="ramp" if kind == "merge" else ("curve" if curved else "straight"),
        roads=[road],
        ego_road=road,
        ego_path=centre,
        ego_s0=s0,
        ego_d0=road.fwd_offset(ego_lane),
        ego_v0=ego_v0,
        ego_v_des=ego_v_des,
        ego_lanes=ego_lanes,
        turn="none",
        drivable=drivable,
        sidewalk=Polygon(),
        other_flat=median_poly,
        statics=statics,
        agents=[],
        duration=duration,
        limits=ExpertLimits(
            max_speed=tcfg.max_speed,
            headway=tcfg.expert_headway,
            look_ahead=tcfg.look_ahead,
            look_behind=tcfg.look_ahead + 20.0,
            lane_change_time=tcfg.lane_change_time,
            lane_change_length=(30.0, 160.0),
            lane_free_headway=0.5,
            cah=True,
        ),
        lane_end=lane_end,
    )
    _spawn_traffic(sc, rng, tcfg, ego_lane, v_ref, v_top)
    return sc


def _lane_speed(v_ref: float, v_top: float, n_fwd: int, lane: int) -> float:
    """Desired traffic speed [m/s] of forward lane ``lane`` (0 = the left, fastest lane)."""
    return min(v_top, v_ref * (1.0 + 0.06 * ((n_fwd - 1) / 2 - lane)))


def _spawn_traffic(
    sc: SceneLayout,
    rng: np.random.Generator,
    tcfg: TrafficConfig,
    ego_lane: int,
    v_ref: float,
    v_top: float,
) -> None:
    """Fill both carriageways with IDM traffic and the kind's key agents (cut-ins, waves)."""
    road, kind, agents = sc.ego_road, sc.kind, sc.agents
    fwd, back = road.centre, road.centre.reversed()
    L, s0, T = road.centre.length, sc.ego_s0, sc.duration
    n = road.n_fwd
    dense = kind in ("dense", "stop_and_go")
    ego_c = s0 + EGO_REAR_AXLE_TO_CENTER  # [m] ego box centre on the centre path
    fwd_range = 150.0 + 0.3 * v_ref * T
    back_range = 80.0 + 0.2 * v_ref * T

    def headway() -> float:
        if dense:
            return float(rng.uniform(*tcfg.traffic_headway))
        return float(rng.uniform(1.5, 4.0))

    def name_for(lane: int) -> str:
        heavy_p = tcfg.truck_share * (2.0 if lane >= n - 2 else 0.2)
        if kind != "highway":
            heavy_p *= 0.6
        if rng.random() < heavy_p:
            return str(rng.choice(HEAVY))
        return "motorcycle" if rng.random() < 0.03 else "car"

    def vehicle(name, path, group, s, d, v_des, h) -> Agent:
        """A cruising vehicle at its desired speed; heavy ones drive at most 23 m/s."""
        if name in ("truck", "bus"):
            v_des = min(v_des, HEAVY_MAX_SPEED) * 0.92
        return _agent(
            name,
            "cruise",
            path=path,
            group=group,
            s=s,
            d=d,
            v=v_des,
            v_des=v_des,
            params={"headway": h},
        )

    def fill(path, group, d, s_from, s_to, lane, v_lane, direction, skip=()):
        """Vehicles from s_from towards s_to (direction +1: increasing s), time headway apart."""
        s = s_from
        while (s - s_to) * direction < 0:
            name = name_for(lane)
            ln = AGENT_TYPES[name][2]
            h = headway()
            if not any(lo <= s <= hi for lo, hi in skip) and (
                kind != "highway" or rng.random() > 0.25
            ):
                v_des = v_lane * float(rng.uniform(0.95, 1.05))
                agents.append(vehicle(name, path, group, s - direction * ln / 2, d, v_des, h))
            s += direction * (ln + MIN_GAP + h * v_lane)

    # --- forward carriageway: the ego lane ahead and behind, the other lanes around the ego
    cutters: list[tuple[int, float]] = []  # (lane, initial lag [m] behind the ego centre)
    if kind in ("dense", "highway") and n > 1:
        sides = [lane for lane in (ego_lane - 1, ego_lane + 1) if 0 <= lane < n]
        n_cut = int(rng.integers(1, 3)) if kind == "dense" else int(rng.random() < 0.5)
        for lane in list(rng.permutation(sides))[:n_cut]:
            lag = float(rng.uniform(2.0, 12.0)) if not cutters else float(rng.uniform(15.0, 30.0))
            cutters.append((int(lane), lag))
    for lane in range(n if kind != "merge" else n + 1):
        d = road.fwd_offset(lane)
        v_lane = _lane_speed(v_ref, v_top, n, min(lane, n - 1))
        if lane == ego_lane:
            if kind == "merge":
                continue  # the acceleration lane holds the ego only
            h_e = (
                tcfg.expert_headway * float(rng.uniform(1.0, 1.4))
                if dense
                else float(rng.uniform(1.5, 4.0))
            )
            lead = ego_c + EGO_LENGTH / 2 + MIN_GAP + h_e * sc.ego_v0
            if cutters:
                lead += 12.0  # room for a cut-in
            first_lead = len(agents)
            fill(fwd, 0, d, lead, s0 + fwd_range, lane, v_lane, +1)
            follow = ego_c - EGO_LENGTH / 2 - MIN_GAP - float(rng.uniform(1.5, 2.5)) * sc.ego_v0
            first_follow = len(agents)
            fill(fwd, 0, d, follow, s0 - back_range, lane, v_lane, -1)
            for a in agents[first_follow:]:  # vehicles behind the ego keep >= 1.5 s
                a.params["headway"] = max(a.params["headway"], 1.5)
            if kind == "stop_and_go" and first_follow > first_lead:
                _make_wave(agents[first_lead], rng, tcfg, 0.0)
        else:
            skip = []
            for c_lane, lag in cutters:
                if c_lane == lane:
                    skip.append((ego_c - lag - 12.0, ego_c - lag + 90.0))
            if kind == "merge" and lane == n - 1:  # a gap to merge into, near the ego
                off = float(rng.uniform(-10.0, 30.0))
                skip.append((ego_c + off - 35.0, ego_c + off + 35.0))
            start = ego_c + float(rng.uniform(-10.0, 10.0))
            first = len(agents)
            fill(fwd, 0, d, start, s0 + fwd_range, lane, v_lane, +1, skip)
            if kind == "stop_and_go" and len(agents) > first:
                _make_wave(agents[first], rng, tcfg, float(rng.uniform(0.5, 4.0)))
            fill(fwd, 0, d, start - 12.0, s0 - back_range, lane, v_lane, -1, skip)
    for c_lane, lag in cutters:
        v = min(tcfg.max_speed, max(sc.ego_v0, sc.ego_v_des) + float(rng.uniform(2.0, 4.0)))
        agents.append(
            _agent(
                "car",
                "cut_in",
                path=fwd,
                group=0,
                s=ego_c - lag,
                d=road.fwd_offset(c_lane),
                v=v,
                v_des=v,
                params={
                    "d_to": sc.ego_d0,
                    "gap": float(rng.uniform(3.0, 8.0)),
                    "len": float(rng.uniform(2.0, 3.0)) * v,
                    "slow": float(rng.uniform(0.0, 1.5)),
                    "headway": 1.0,
                },
            )
        )

    # --- opposite carriageway: sparser, passing the ego's stretch during the scene
    for lane in range(road.n_back):
        d = road.back_offset(lane)
        v_lane = _lane_speed(v_ref, v_top, road.n_back, lane)
        x_hi = 120.0 + (sc.ego_v_des + v_lane) * min(T, 12.0)
        s_from, s_to = L - (ROAD_BACK + x_hi), L - (ROAD_BACK - 80.0)
        s = s_from + float(rng.uniform(0.0, 30.0))
        while s < s_to:
            name = name_for(lane)
            v_des = v_lane * float(rng.uniform(0.95, 1.05))
            agents.append(vehicle(name, back, 1, s, d, v_des, 2.0))
            s += AGENT_TYPES[name][2] + MIN_GAP + float(rng.uniform(2.5, 6.0)) * v_lane


def _make_wave(a: Agent, rng: np.random.Generator, tcfg: TrafficConfig, t0: float) -> None:
    """Turn vehicle ``a`` into a stop-and-go leader whose first wave starts after ``t0`` [s]."""
    a.behaviour = "wave"
    a.params.update(
        state="cruise",
        t_next=t0 + float(rng.uniform(1.0, 4.0)),
        decel=float(rng.uniform(*tcfg.wave_decel)),
        v_low=float(rng.uniform(*tcfg.wave_low_speed)),
        hold=float(rng.uniform(1.0, 3.0)),
        period=float(rng.uniform(*tcfg.wave_period)),
        v_cruise=a.v_des,
    )
