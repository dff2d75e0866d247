"""Procedural scene layout: roads, scenery and the agents of one scenario.

Everything here lives in a local WORLD frame (x east, y north, metres) in
which the ego starts at the origin heading +x; the writer adds a random
global offset to form ``ego2global``. The layout is drawn from a numpy
``Generator`` only, so a scene is a pure function of its seed.

Road cross-section (right-hand traffic), lateral offsets ``d`` [m] positive to
the LEFT of the road's centre path: forward lanes (the ego's direction) on the
right, ``d in [-(median + n_fwd W), -median]``, an optional parking strip beyond,
backward lanes mirrored on the left; sidewalks beyond the drivable edge; then
a verge (terrain, trees, hedges, street furniture) and buildings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

from occplan.constants import (
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONSTRUCTION_VEHICLE,
    MANMADE,
    MOTORCYCLE,
    OTHERS,
    PEDESTRIAN,
    TRAFFIC_CONE,
    TRAILER,
    TRUCK,
    VEGETATION,
)
from occplan.data.synthetic.config import URBAN_KINDS, ExpertLimits, SynthConfig
from occplan.data.synthetic.paths import Path, arc, fillet_path, join, straight

TURN_ACROSS_HORIZONS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)  # [s] expert predictions of a turner

PARK_WIDTH = 2.4  # [m] parking strip beside the outer lane
ROAD_BACK = 200.0  # [m] road length behind the ego start
CLOSE_RADIUS = 6.0  # [m] corner rounding of the drivable area at intersections

# name -> (class id, width [m], length [m], height [m]) of each annotated agent type
AGENT_TYPES: dict[str, tuple[int, float, float, float]] = {
    "car": (CAR, 1.9, 4.6, 1.6),
    "truck": (TRUCK, 2.5, 7.5, 3.2),
    "bus": (BUS, 2.9, 11.5, 3.4),
    "trailer": (TRAILER, 2.6, 8.5, 3.6),
    "construction_vehicle": (CONSTRUCTION_VEHICLE, 2.8, 6.5, 3.0),
    "motorcycle": (MOTORCYCLE, 0.8, 2.1, 1.5),
    "bicycle": (BICYCLE, 0.6, 1.8, 1.4),
    "pedestrian": (PEDESTRIAN, 0.65, 0.7, 1.75),
    "traffic_cone": (TRAFFIC_CONE, 0.4, 0.4, 0.8),
    "barrier": (BARRIER, 2.0, 0.5, 1.0),
}
URBAN_BUILT_KINDS = (*URBAN_KINDS, "turn_across")  # the kinds build_scene draws
VEHICLE_NAMES = ("car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle")


@dataclass
class Road:
    """A road along ``centre`` (its direction is 'forward'), lanes of width ``lane_width``."""

    centre: Path
    n_fwd: int
    n_back: int
    lane_width: float
    median: float  # [m] half-width of the central median (0: none)
    park_right: float  # [m] parking strip width on the right (0: none)
    park_left: float
    sidewalk: float  # [m]

    def fwd_offset(self, i: int) -> float:
        """Offset of forward lane i (0 = next to the centre) w.r.t. ``centre``."""
        return -(self.median + (i + 0.5) * self.lane_width)

    def back_offset(self, i: int) -> float:
        """Offset of backward lane i w.r.t. the REVERSED centre path."""
        return -(self.median + (i + 0.5) * self.lane_width)

    @property
    def right_edge(self) -> float:
        return -(self.median + self.n_fwd * self.lane_width + self.park_right)

    @property
    def left_edge(self) -> float:
        return self.median + self.n_back * self.lane_width + self.park_left

    def band(self, d0: float, d1: float, s0: float = 0.0, s1: float | None = None) -> Polygon:
        """Polygon between offsets d0 < d1 [m] over arc lengths [s0, s1]."""
        s1 = self.centre.length if s1 is None else s1
        s = self.centre.s[(self.centre.s >= s0) & (self.centre.s <= s1)]
        s = np.concatenate([[s0], s, [s1]])
        x0, y0, _ = self.centre.pose(s, d0)
        x1, y1, _ = self.centre.pose(s[::-1], d1)
        return Polygon(np.concatenate([np.stack([x0, y0], 1), np.stack([x1, y1], 1)]))


@dataclass
class Agent:
    """One annotated object; moving ones follow ``path`` at arc length s and offset d."""

    name: str
    cls: int
    w: float  # [m] width (across heading)
    l: float  # [m] length (along heading)
    h: float  # [m] height
    behaviour: str  # static | cruise | varying | stop_then_go | cut_in | crossing | walk | virtual
    path: Path | None = None
    group: int = -1  # agents with the same group share ``path`` and see each other
    s: float = 0.0  # [m] arc length of the box centre on ``path``
    d: float = 0.0  # [m] lateral offset of the box centre
    v: float = 0.0  # [m/s] speed along the path
    v_des: float = 0.0  # [m/s] desired speed
    a_max: float = 1.8  # [m/s^2]
    b_comf: float = 2.5  # [m/s^2]
    x: float = 0.0  # static pose (world frame) when ``path`` is None
    y: float = 0.0
    yaw: float = 0.0
    params: dict = field(default_factory=dict)
    visible: bool = True  # False for virtual stop-line obstacles (neither drawn nor annotated)


@dataclass
class StaticBlock:
    """A scenery element rasterised into the map: an oriented rectangle or a disc."""

    cls: int
    cx: float
    cy: float
    yaw: float
    length: float  # [m] (disc: diameter)
    width: float  # [m]
    bottom: int  # lowest occupied layer index
    top: int  # highest occupied layer index
    disc: bool = False
    trunk_top: int = -1  # disc only: the trunk (centre cells) fills layers 3 .. this one


@dataclass
class SceneLayout:
    kind: str
    layout: str  # straight | curve | intersection
    roads: list[Road]
    ego_road: Road
    ego_path: Path
    ego_s0: float  # [m] ego start (rear axle) on ego_path
    ego_d0: float  # [m] ego start offset on ego_path
    ego_v0: float  # [m/s]
    ego_v_des: float  # [m/s]
    ego_lanes: list[float]  # offsets on ego_path the ego may change to (empty: no changes)
    turn: str  # none | left | right
    drivable: Polygon
    sidewalk: Polygon  # sidewalk area (drivable excluded)
    other_flat: Polygon
    statics: list[StaticBlock]
    agents: list[Agent]
    duration: float  # [s]
    limits: ExpertLimits = field(default_factory=ExpertLimits)  # how the expert drives
    lane_end: tuple[float, float] | None = None  # (s, d) [m] on ego_path where the ego lane ends


def _agent(name: str, behaviour: str, **kw) -> Agent:
    cls, w, l, h = AGENT_TYPES[name]
    a_max, b = (
        (1.0, 2.0) if name in ("truck", "bus", "trailer", "construction_vehicle") else (1.8, 2.5)
    )
    kw.setdefault("a_max", a_max)
    kw.setdefault("b_comf", b)
    return Agent(name=name, cls=cls, w=w, l=l, h=h, behaviour=behaviour, **kw)


def _vehicle_name(rng: np.random.Generator) -> str:
    names = ("car", "truck", "bus", "motorcycle", "bicycle")
    return str(rng.choice(names, p=(0.64, 0.12, 0.08, 0.09, 0.07)))


def build_scene(
    kind: str, rng: np.random.Generator, cfg: SynthConfig, duration: float
) -> SceneLayout:
    """Draw the layout, scenery and agents of one urban scene of scenario ``kind``.

    ``kind`` is one of ``URBAN_KINDS`` or ``turn_across`` (an urban intersection the ego
    crosses straight while an oncoming car turns left across its path).
    """
    if kind not in URBAN_BUILT_KINDS:
        raise ValueError(
            f"unknown urban scenario kind {kind!r}; expected one of {URBAN_BUILT_KINDS}"
        )
    W = cfg.lane_width
    ahead = ROAD_BACK + 15.0 * duration + 250.0  # [m] road length ahead of the start
    # --- lanes and layout
    if kind in ("cut_in", "lane_closure"):
        n_lanes = int(rng.integers(max(3, cfg.min_lanes), cfg.max_lanes + 1))
    else:
        n_lanes = int(rng.integers(cfg.min_lanes, cfg.max_lanes + 1))
    n_fwd = 2 if n_lanes >= 3 else 1
    n_back = n_lanes - n_fwd
    if kind in ("turn", "turn_across"):
        layout = "intersection"
    elif kind in ("cut_in", "lane_closure", "stopped_vehicle"):
        layout = str(rng.choice(["straight", "curve"], p=[0.6, 0.4]))
    else:
        layout = str(rng.choice(["straight", "curve", "intersection"], p=[0.4, 0.3, 0.3]))
    sw = float(rng.uniform(*cfg.sidewalk_width))
    median = float(rng.uniform(0.6, 1.2)) if (n_lanes == 4 and rng.random() < 0.5) else 0.0

    def draw_parking() -> float:
        return PARK_WIDTH if rng.random() < 0.5 else 0.0

    x_int = float(rng.uniform(40.0, 70.0))
    if layout == "curve":
        l1 = ROAD_BACK + float(rng.uniform(20.0, 60.0))
        radius = float(rng.uniform(45.0, 120.0))
        angle = float(rng.uniform(0.5, 1.4)) * (1 if rng.random() < 0.5 else -1)
        p = straight(np.array([-ROAD_BACK, 0.0]), 0.0, l1)
        p = join(p, arc(p[-1], 0.0, radius, angle))
        p = join(p, straight(p[-1], angle, ahead))
        centre = Path(p)
    else:
        centre = Path(straight(np.array([-ROAD_BACK, 0.0]), 0.0, ROAD_BACK + ahead))
    road_a = Road(centre, n_fwd, n_back, W, median, draw_parking(), draw_parking(), sw)
    roads = [road_a]
    if layout == "intersection":
        n_b = int(rng.integers(2, 5))
        nf_b = 2 if n_b >= 3 else 1
        centre_b = Path(
            straight(np.array([x_int, -ROAD_BACK - 100.0]), np.pi / 2, 2 * ROAD_BACK + 200.0)
        )
        roads.append(Road(centre_b, nf_b, n_b - nf_b, W, 0.0, 0.0, 0.0, sw))
    s0 = ROAD_BACK  # ego start arc length on road A (world origin)

    # --- ego lane, path and turn
    turn = "none"
    ego_lane = int(rng.integers(0, n_fwd))
    if kind == "turn":
        turn = str(rng.choice(["left", "right"]))
        ego_lane = 0 if turn == "left" else n_fwd - 1
    d_e = road_a.fwd_offset(ego_lane)
    if turn == "none":
        ego_path, ego_s0, ego_d0 = centre, s0, d_e
        ego_lanes = [road_a.fwd_offset(i) for i in range(n_fwd)] if n_fwd > 1 else []
    else:
        rb = roads[1]
        if turn == "right":  # exit south on B's southbound (backward) lanes, west side
            x_exit = x_int - (rb.median + (rb.n_back - 1 + 0.5) * W)
            heading_out, radius = -np.pi / 2, float(rng.uniform(9.0, 11.0))
        else:  # exit north on B's northbound (forward) lanes, east side
            x_exit = x_int + (rb.median + 0.5 * W)
            heading_out, radius = np.pi / 2, float(rng.uniform(13.0, 16.0))
        pts = fillet_path(
            np.array([-ROAD_BACK, d_e]), 0.0, np.array([x_exit, d_e]), heading_out, radius, ahead
        )
        ego_path, ego_s0, ego_d0, ego_lanes = Path(pts), s0, 0.0, []

    # --- drivable, sidewalk, other_flat
    bands = [r.band(r.right_edge, r.left_edge) for r in roads]
    drivable = unary_union(bands)
    if len(roads) > 1:
        drivable = drivable.buffer(CLOSE_RADIUS, join_style="mitre").buffer(
            -CLOSE_RADIUS, join_style="round"
        )
    flats = []
    if median > 0:
        med = road_a.band(-median, median)
        if len(roads) > 1:
            rb = roads[1]
            med = med.difference(rb.band(rb.right_edge - 12.0, rb.left_edge + 12.0))
        flats.append(med)
    drivable = drivable.difference(unary_union(flats)) if flats else drivable
    if isinstance(drivable, shapely.MultiPolygon):  # keep the connected road area
        drivable = unary_union([g for g in drivable.geoms if g.area > 50.0])
    sidewalk_outer = drivable.buffer(sw, join_style="round")
    if flats:
        sidewalk_outer = unary_union([sidewalk_outer, *flats])
    sidewalk = sidewalk_outer.difference(unary_union([drivable, *flats]))
    statics: list[StaticBlock] = []
    keep_out = sidewalk_outer.buffer(0.6)
    ego_x_max = 15.0 * duration + 80.0
    region = box(-80.0, -ego_x_max - 80.0, ego_x_max + 80.0, ego_x_max + 80.0)

    # --- verge patches of other_flat (paved areas)
    for _ in range(int(rng.integers(0, 4))):
        r = roads[int(rng.integers(0, len(roads)))]
        s_c = float(rng.uniform(s0 - 40.0, s0 + ego_x_max))
        side = 1 if rng.random() < 0.5 else -1
        edge = r.left_edge if side > 0 else r.right_edge
        d_c = edge + side * (sw + float(rng.uniform(3.0, 7.0)))
        x, y, yaw = r.centre.pose(s_c, d_c)
        patch = _rect(
            float(x), float(y), float(yaw), float(rng.uniform(8, 20)), float(rng.uniform(4, 8))
        )
        patch = patch.difference(sidewalk_outer)
        if not patch.is_empty:
            flats.append(patch)
    other_flat = unary_union(flats) if flats else Polygon()

    # --- buildings, trees, hedges, poles, street furniture along every road side
    for r in roads:
        s_lo = (
            max(0.0, r.centre.project(np.array([[-70.0, 0.0]]))[0][0] - 60.0)
            if r is not road_a
            else s0 - 70.0
        )
        s_hi = min(r.centre.length, s_lo + ego_x_max + 200.0)
        for side in (-1, 1):
            edge = (r.left_edge if side > 0 else r.right_edge) + side * sw
            s = s_lo
            while s < s_hi:
                front = float(rng.uniform(10.0, 28.0))
                depth = float(rng.uniform(8.0, 20.0))
                setback = float(rng.uniform(1.5, 8.0))
                building = rng.random() < 0.6
                if building:
                    d_c = edge + side * (setback + depth / 2)
                    x, y, yaw = r.centre.pose(s + front / 2, d_c)
                    if region.contains(shapely.Point(float(x), float(y))):
                        rect = _rect(float(x), float(y), float(yaw), front, depth)
                        if not rect.intersects(keep_out) and not rect.intersects(other_flat):
                            top = int(rng.integers(8, 16))
                            statics.append(
                                StaticBlock(
                                    MANMADE, float(x), float(y), float(yaw), front, depth, 1, top
                                )
                            )
                elif rng.random() < 0.6:  # a park: a cluster of trees where no building stands
                    for _t in range(int(rng.integers(2, 6))):
                        diam = float(rng.uniform(3.0, 7.0))
                        off = setback + float(rng.uniform(0.0, depth))
                        _add_tree(
                            statics,
                            r,
                            s + float(rng.uniform(0, front)),
                            edge + side * (off + diam / 2),
                            diam,
                            keep_out,
                            rng,
                        )
                # trees in the verge between sidewalk and buildings
                if setback > 3.0 and rng.random() < 0.85:
                    for _t in range(int(rng.integers(1, 3))):
                        diam = float(rng.uniform(2.0, min(6.0, 2 * setback - 1.0)))
                        _add_tree(
                            statics,
                            r,
                            s + float(rng.uniform(0, front)),
                            edge + side * (diam / 2 + 0.7),
                            diam,
                            keep_out,
                            rng,
                        )
                elif setback > 2.0 and rng.random() < 0.5:  # hedge
                    x, y, yaw = r.centre.pose(s + front / 2, edge + side * 1.3)
                    rect = _rect(float(x), float(y), float(yaw), front * 0.8, 0.9)
                    if not rect.intersects(keep_out):
                        statics.append(
                            StaticBlock(
                                VEGETATION,
                                float(x),
                                float(y),
                                float(yaw),
                                front * 0.8,
                                0.9,
                                3,
                                int(rng.integers(3, 5)),
                            )
                        )
                s += front + float(rng.uniform(2.0, 10.0))
            # poles (manmade) and street furniture (others) on the sidewalk's outer part
            s = s_lo + float(rng.uniform(0, 20))
            while s < s_hi:
                x, y, yaw = r.centre.pose(s, edge - side * 0.4)
                pt = shapely.Point(float(x), float(y))
                if sidewalk.contains(pt):
                    if rng.random() < 0.6:
                        statics.append(
                            StaticBlock(
                                MANMADE,
                                float(x),
                                float(y),
                                float(yaw),
                                0.4,
                                0.4,
                                3,
                                int(rng.integers(12, 16)),
                            )
                        )
                    else:
                        ln = float(rng.choice([0.6, 1.8]))
                        statics.append(
                            StaticBlock(OTHERS, float(x), float(y), float(yaw), ln, 0.6, 3, 4)
                        )
                s += float(rng.uniform(15.0, 35.0))

    layout_obj = SceneLayout(
        kind=kind,
        layout=layout,
        roads=roads,
        ego_road=road_a,
        ego_path=ego_path,
        ego_s0=ego_s0,
        ego_d0=ego_d0,
        ego_v0=0.0,
        ego_v_des=float(rng.uniform(*cfg.ego_speed)),
        ego_lanes=ego_lanes,
        turn=turn,
        drivable=drivable,
        sidewalk=sidewalk,
        other_flat=other_flat,
        statics=statics,
        agents=[],
        duration=duration,
    )
    if kind == "turn_across":  # the ACC expert: no panic braking for a car turning across
        layout_obj.limits = ExpertLimits(cah=True)
    layout_obj.ego_v0 = layout_obj.ego_v_des * float(rng.uniform(0.6, 1.0))
    _spawn_agents(layout_obj, rng, cfg, ego_lane, x_int)
    return layout_obj


def _add_tree(statics, road, s, d, diam, keep_out, rng) -> None:
    """A tree (canopy disc over a trunk) at arc length s, offset d of ``road`` if clear."""
    x, y, _ = road.centre.pose(s, d)
    if shapely.Point(float(x), float(y)).buffer(diam / 2).intersects(keep_out):
        return
    bottom = int(rng.integers(5, 8))
    statics.append(
        StaticBlock(
            VEGETATION,
            float(x),
            float(y),
            0.0,
            diam,
            diam,
            bottom,
            int(rng.integers(bottom + 3, 15)),
            disc=True,
            trunk_top=bottom,
        )
    )


def _rect(cx: float, cy: float, yaw: float, length: float, width: float) -> Polygon:
    """Oriented rectangle (length along ``yaw``) as a shapely polygon [m]."""
    return Polygon(box_corners(cx, cy, yaw, length, width))


def box_corners(cx, cy, yaw, length, width) -> np.ndarray:
    """Corners (..., 4, 2) [m] of oriented rectangles (length along yaw)."""
    cx, cy, yaw, length, width = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (cx, cy, yaw, length, width))
    )
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    lx = np.stack([hl, -hl, -hl, hl], -1)
    ly = np.stack([hw, hw, -hw, -hw], -1)
    x = cx[..., None] + c[..., None] * lx - s[..., None] * ly
    y = cy[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([x, y], -1)


def _spawn_agents(
    sc: SceneLayout, rng: np.random.Generator, cfg: SynthConfig, ego_lane: int, x_int: float
) -> None:
    """Fill ``sc.agents`` with the scenario agents, background traffic, parked cars, pedestrians."""
    W = cfg.lane_width
    ra = sc.ego_road
    agents = sc.agents
    s0 = sc.ego_s0
    span = 12.0 * sc.duration + 120.0  # [m] range ahead that traffic is spread over
    fwd, back = ra.centre, ra.centre.reversed()
    L = ra.centre.length
    # groups: 0 = road A forward (centre path), 1 = road A backward (reversed), 10 = ego turn path,
    # 2/3 = road B forward/backward
    occupied: dict[tuple[int, float], list[float]] = {}

    def free(group: int, d: float, s: float, gap: float = 14.0) -> bool:
        return all(abs(s - o) > gap for o in occupied.get((group, round(d, 2)), []))

    def add(a: Agent) -> None:
        agents.append(a)
        if a.path is not None:
            occupied.setdefault((a.group, round(a.d, 2)), []).append(a.s)

    ego_d = sc.ego_d0
    ego_group = 0 if sc.turn == "none" else 10
    intersection = len(sc.roads) > 1
    s_int_a = x_int + ROAD_BACK  # arc length of the intersection centre on road A
    rb = sc.roads[1] if intersection else None

    def near_intersection(s_a: float, margin: float) -> bool:
        if not intersection:
            return False
        half = max(abs(rb.right_edge), rb.left_edge) + rb.sidewalk
        return abs(s_a - s_int_a) < half + margin

    # --- the scenario's key agents
    other_lane = None
    if ra.n_fwd > 1:
        other_lane = ra.fwd_offset(1 - ego_lane)
    if sc.kind == "stopped_vehicle":
        name = str(rng.choice(["car", "truck", "construction_vehicle"], p=[0.6, 0.3, 0.1]))
        s_obs = s0 + float(rng.uniform(35.0, 60.0))
        beh = "static" if other_lane is not None else "stop_then_go"
        add(
            _agent(
                name,
                beh,
                path=fwd,
                group=0,
                s=s_obs,
                d=ego_d,
                params={"t_go": float(rng.uniform(7.0, 12.0)), "v_go": float(rng.uniform(5, 9))},
            )
        )
        if beh == "stop_then_go":
            agents[-1].v_des = agents[-1].params["v_go"]
    elif sc.kind == "cut_in":
        v = sc.ego_v0 + float(rng.uniform(2.5, 4.0))
        add(
            _agent(
                "car",
                "cut_in",
                path=fwd,
                group=0,
                s=s0 + float(rng.uniform(-8.0, 0.0)),
                d=other_lane,
                v=v,
                v_des=v,
                params={
                    "d_to": ego_d,
                    "gap": float(rng.uniform(5.0, 9.0)),
                    "len": float(rng.uniform(18.0, 26.0)),
                    "slow": float(rng.uniform(2.0, 4.0)),
                },
            )
        )
    elif sc.kind == "lane_closure":
        s_cl = s0 + float(rng.uniform(45.0, 70.0))
        zone = float(rng.uniform(25.0, 40.0))
        side = 1.0 if ego_d < other_lane else -1.0  # direction from the closed lane to the open one
        inner = ego_d + side * (W / 2 - 0.3)  # lane boundary next to the open lane
        outer = ego_d - side * (W / 2 - 0.3)
        for k in range(5):  # taper of cones from the outer edge to the boundary
            t = k / 4
            add(
                _agent(
                    "traffic_cone",
                    "static",
                    path=fwd,
                    group=0,
                    s=s_cl + 2.5 * k,
                    d=outer + t * (inner - outer),
                )
            )
        s = s_cl + 12.5
        while s < s_cl + 12.5 + zone:
            add(
                _agent("barrier", "static", path=fwd, group=0, s=s, d=inner, params={"along": True})
            )
            s += 2.3
        for k in range(3):
            add(
                _agent(
                    "traffic_cone",
                    "static",
                    path=fwd,
                    group=0,
                    s=s + 1.5 * k,
                    d=inner + (k / 2) * (outer - inner),
                )
            )
        add(
            _agent(
                "construction_vehicle",
                "static",
                path=fwd,
                group=0,
                s=s_cl + 12.5 + zone / 2,
                d=ego_d - side * 0.2,
            )
        )
    elif sc.kind == "follow":
        v = sc.ego_v_des * float(rng.uniform(0.6, 0.9))
        add(
            _agent(
                str(rng.choice(["car", "truck", "bus"], p=[0.7, 0.2, 0.1])),
                "varying",
                path=fwd,
                group=0,
                s=s0 + float(rng.uniform(18.0, 30.0)),
                d=ego_d,
                v=v,
                v_des=v,
                params={
                    "amp": float(rng.uniform(1.5, 3.0)),
                    "period": float(rng.uniform(8.0, 14.0)),
                    "brake_t": float(rng.uniform(4.0, max(4.0, sc.duration))),
                    "base": v,
                },
            )
        )
    elif sc.kind == "crossing_pedestrian":
        s_c = s0 + float(rng.uniform(30.0, 55.0))
        while near_intersection(s_c, 8.0):
            s_c += 10.0
        n = int(rng.integers(1, 4))
        for k in range(n):
            from_right = rng.random() < 0.6
            d_a = ra.right_edge - ra.sidewalk / 2
            d_b = ra.left_edge + ra.sidewalk / 2
            if not from_right:
                d_a, d_b = d_b, d_a
            sk = s_c + float(rng.uniform(-1.5, 1.5))
            xa, ya, _ = fwd.pose(sk, d_a)
            xb, yb, _ = fwd.pose(sk, d_b)
            cross = Path(np.linspace([xa, ya], [xb, yb], 40))
            add(
                _agent(
                    "pedestrian",
                    "crossing",
                    path=cross,
                    group=100 + k,
                    s=0.3 + 0.8 * k,
                    d=0.0,
                    v_des=float(rng.uniform(1.1, 1.6)),
                    params={
                        "trigger": float(rng.uniform(22.0, 40.0)),
                        "s_cross": sk,
                        "wait": float(rng.uniform(0.0, 1.5)) * k,
                    },
                )
            )

    x_wait = None  # world x where the turn_across car waits
    if sc.kind == "turn_across":
        # an oncoming car waits in the inner backward lane, then turns left (south) across the
        # ego's lanes into road B's inner southbound lane once the ego comes within `trigger`
        y_b = ra.median + 0.5 * W
        x_exit = x_int - (rb.median + 0.5 * W)
        radius = float(rng.uniform(10.0, 14.0))
        p_in = np.array([x_int + 150.0, y_b])
        turn_path = Path(
            fillet_path(p_in, np.pi, np.array([x_exit, y_b]), -np.pi / 2, radius, 150.0)
        )
        x_wait = x_exit + radius + 3.0
        add(
            _agent(
                "car",
                "wait_for_ego",
                path=turn_path,
                group=20,
                s=float(p_in[0] - x_wait),
                d=0.0,
                a_max=2.2,
                params={
                    "trigger_s": s_int_a - float(rng.uniform(45.0, 60.0)),
                    "v_go": float(rng.uniform(6.0, 9.0)),
                    "horizons": TURN_ACROSS_HORIZONS,
                },
            )
        )

    # --- leader on the turn path
    if sc.turn != "none" and rng.random() < 0.6:
        v = sc.ego_v0 * float(rng.uniform(0.8, 1.0))
        add(
            _agent(
                "car",
                "cruise",
                path=sc.ego_path,
                group=10,
                s=s0 + float(rng.uniform(20.0, 32.0)),
                d=0.0,
                v=v,
                v_des=sc.ego_v_des * float(rng.uniform(0.8, 1.0)),
            )
        )

    # --- virtual stop lines (never drawn, never annotated)
    stops = []  # (group, path, s_stop, d)
    if intersection:
        gap_b = ra.sidewalk + 1.5
        cb, cbr = rb.centre, rb.centre.reversed()
        s_int_b = cb.project(np.array([[x_int, 0.0]]))[0][0]
        for i in range(rb.n_fwd):
            stops.append((2, cb, s_int_b + ra.right_edge - gap_b, rb.fwd_offset(i)))
        for i in range(rb.n_back):
            stops.append((3, cbr, cb.length - (s_int_b + ra.left_edge + gap_b), rb.back_offset(i)))
        if sc.turn == "left":
            for i in range(ra.n_back):
                stops.append((1, back, L - (s_int_a - rb.right_edge + gap_b), ra.back_offset(i)))
    for group, path, s_stop, d in stops:
        add(
            Agent(
                name="stop",
                cls=-1,
                w=3.0,
                l=0.2,
                h=0.0,
                behaviour="virtual",
                path=path,
                group=group,
                s=s_stop + 0.1,
                d=d,
                visible=False,
            )
        )

    # --- background moving traffic
    lanes = []  # (group, path, d, s_lo, s_hi, direction on road A: +1/-1/0)
    for i in range(ra.n_fwd):
        d = ra.fwd_offset(i)
        lo = s0 - 50.0
        if abs(d - ego_d) < 0.1 and ego_group == 0:
            lo = s0 + 45.0 if sc.kind != "follow" else s0 + 70.0
            if sc.kind in ("stopped_vehicle", "lane_closure"):
                lo = s0 + 150.0
        if sc.turn != "none" and abs(d - ego_d) < 0.1:
            continue
        if sc.kind == "cut_in" and other_lane is not None and abs(d - other_lane) < 0.1:
            lo = s0 + 40.0
        if x_wait is not None:  # turn_across: the road ahead is clear up to the intersection
            lo = s_int_a + rb.left_edge + rb.sidewalk + 15.0
        lanes.append((0, fwd, d, lo, s0 + span, 1))
    for i in range(ra.n_back):
        hi = L - (s0 - 60.0)
        lo = L - (s0 + span + 60.0)
        if sc.turn == "left":
            lo = L - (s0 + span + 60.0)
            hi = L - (s_int_a - rb.right_edge + ra.sidewalk + 8.0)
        if x_wait is not None and i == 0:  # only beyond the waiting car in its lane
            lo = L - (ROAD_BACK + x_wait) + 12.0
        lanes.append((1, back, ra.back_offset(i), lo, hi, -1))
    if intersection:
        cb, cbr = rb.centre, rb.centre.reversed()
        s_int_b = cb.project(np.array([[x_int, 0.0]]))[0][0]
        for i in range(rb.n_fwd):  # queue before the south stop line, movers beyond the north edge
            lanes.append(
                (2, cb, rb.fwd_offset(i), s_int_b - 90.0, s_int_b + ra.right_edge - 6.0, 0)
            )
            lanes.append(
                (2, cb, rb.fwd_offset(i), s_int_b + ra.left_edge + 8.0, s_int_b + 150.0, 0)
            )
        for i in range(rb.n_back):
            sb = cb.length - s_int_b
            lanes.append((3, cbr, rb.back_offset(i), sb - 90.0, sb - ra.left_edge - 6.0, 0))
            lo_b = sb - ra.right_edge + (45.0 if x_wait is not None and i == 0 else 8.0)
            lanes.append((3, cbr, rb.back_offset(i), lo_b, sb + 150.0, 0))
    n_bg = int(rng.integers(*cfg.background_vehicles))
    if lanes:
        for _ in range(4 * n_bg):
            if sum(a.behaviour == "cruise" for a in agents) >= n_bg:
                break
            group, path, d, lo, hi, _dir = lanes[int(rng.integers(0, len(lanes)))]
            if hi - lo < 10:
                continue
            s = float(rng.uniform(lo, hi))
            name = _vehicle_name(rng)
            if (
                group in (0, 1)
                and near_intersection(s if group == 0 else L - s, 4.0)
                and group == 0
            ):
                continue
            if not free(group, d, s):
                continue
            v_des = (
                float(rng.uniform(6.0, 12.0)) if name != "bicycle" else float(rng.uniform(3.5, 5.5))
            )
            dd = d
            if name == "bicycle":
                dd = d - (W / 2 - 0.7)  # ride near the right edge of the lane
            add(
                _agent(
                    name, "cruise", path=path, group=group, s=s, d=dd, v=v_des * 0.9, v_des=v_des
                )
            )

    # --- parked vehicles in the parking strips
    for strip_d, path, group in (
        (ra.right_edge + PARK_WIDTH / 2, fwd, 0) if ra.park_right else (None, None, None),
        (-(ra.left_edge - PARK_WIDTH / 2), back, 1) if ra.park_left else (None, None, None),
    ):
        if strip_d is None:
            continue
        s = (s0 - 60.0) if group == 0 else L - (s0 + span)
        s_end = s0 + span if group == 0 else L - (s0 - 60.0)
        while s < s_end:
            s_a = s if group == 0 else L - s
            if rng.random() < cfg.parked_fraction and not near_intersection(s_a, 10.0):
                name = str(
                    rng.choice(
                        ["car", "trailer", "truck", "construction_vehicle"],
                        p=[0.82, 0.06, 0.07, 0.05],
                    )
                )
                _, _, l, _ = AGENT_TYPES[name]
                add(_agent(name, "static", path=path, group=group, s=s + l / 2, d=strip_d))
                s += l + 1.5
            else:
                s += 6.5

    # --- pedestrians on the sidewalks (walk back and forth on a stretch, never on the road)
    n_ped = int(rng.integers(*cfg.sidewalk_pedestrians))
    for _ in range(n_ped):
        r = sc.roads[int(rng.integers(0, len(sc.roads)))]
        side = 1 if rng.random() < 0.5 else -1
        edge = r.left_edge if side > 0 else r.right_edge
        d = edge + side * (r.sidewalk * float(rng.uniform(0.3, 0.7)))
        path = r.centre.offset(0.0)
        if r is ra:
            s_lo, s_hi = s0 - 30.0, s0 + span
        else:
            s_int_b = r.centre.project(np.array([[x_int, 0.0]]))[0][0]
            s_lo, s_hi = s_int_b - 60.0, s_int_b + 60.0
        for _try in range(10):
            s = float(rng.uniform(s_lo, s_hi))
            stretch = (s - 15.0, s + 15.0)
            if r is ra and (
                near_intersection(stretch[0], 2.0)
                or near_intersection(stretch[1], 2.0)
                or near_intersection(s, 2.0)
            ):
                continue
            if (
                r is not ra
                and abs(s - s_int_b) < max(abs(ra.right_edge), ra.left_edge) + r.sidewalk + 17.0
            ):
                continue
            x, y, _ = path.pose(s, d)
            if not sc.sidewalk.contains(shapely.Point(float(x), float(y))):
                continue
            v = float(rng.uniform(0.8, 1.6)) if rng.random() < 0.8 else 0.0
            add(
                _agent(
                    "pedestrian",
                    "walk",
                    path=path,
                    group=200,
                    s=s,
                    d=d,
                    v=v * (1 if rng.random() < 0.5 else -1),
                    v_des=v,
                    params={"lo": stretch[0], "hi": stretch[1]},
                )
            )
            break

    # --- a few static barriers / cones on the sidewalk edge (road works, kerbside)
    if rng.random() < 0.4:
        side = 1 if rng.random() < 0.5 else -1
        edge = ra.left_edge if side > 0 else ra.right_edge
        s = s0 + float(rng.uniform(-20.0, span - 30.0))
        if not near_intersection(s, 15.0):
            for k in range(int(rng.integers(2, 6))):
                name = "barrier" if rng.random() < 0.6 else "traffic_cone"
                add(
                    _agent(
                        name,
                        "static",
                        path=fwd,
                        group=300,
                        s=s + 2.2 * k,
                        d=edge + side * 0.6,
                        params={"along": True},
                    )
                )
