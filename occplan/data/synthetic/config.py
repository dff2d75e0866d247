"""Configuration of the synthetic driving world: scenario kinds, mixes, frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass

from occplan.errors import ConfigError

URBAN_KINDS: tuple[str, ...] = (
    "stopped_vehicle",  # a stopped car / truck in the ego lane ahead: change lane or wait
    "cut_in",  # a faster car from the adjacent lane cuts in close ahead, then slows
    "crossing_pedestrian",  # pedestrians cross at a crosswalk ahead: the ego yields
    "lane_closure",  # cones + barriers close the ego lane around a work zone: shift lanes
    "follow",  # a lead vehicle with varying speed in the ego lane
    "turn",  # a left or right turn at an intersection
)
TRAFFIC_KINDS: tuple[str, ...] = (
    "highway",  # multi-lane carriageway (3-5 lanes) at 20-33 m/s with trucks
    "dense",  # every lane filled at 1-2 s headways; neighbours cut into the ego's gap
    "merge",  # the ego joins the carriageway from an on-ramp's acceleration lane
    "stop_and_go",  # leaders brake at 3-6 m/s^2 to a crawl or a stop and go again (waves)
    "turn_across",  # urban intersection, oncoming traffic; an oncoming car turns across the ego
)
SCENARIO_KINDS: tuple[str, ...] = URBAN_KINDS + TRAFFIC_KINDS  # every kind the generator knows
MIXES: dict[str, tuple[str, ...]] = {
    "urban": URBAN_KINDS,  # the six original kinds (the default: the shipped model's world)
    "traffic": TRAFFIC_KINDS,  # only the fast / dense kinds
    "all": SCENARIO_KINDS,  # every kind in equal shares
}
DEFAULT_KINDS: tuple[str, ...] = MIXES["urban"]


def resolve_kinds(kinds: str | None = None, mix: str | None = None) -> tuple[str, ...]:
    """The scenario kinds of a dataset from a comma list (``"highway,dense"``) or a mix name.

    At most one of the two may be given; neither gives ``DEFAULT_KINDS``. A kind may
    repeat (``"highway,highway,dense"`` gives highway 2/3 of the scenes). Raises
    ConfigError naming the unknown kind or mix.
    """
    if kinds is not None and mix is not None:
        raise ConfigError("give either --kinds or --mix, not both")
    if mix is not None:
        if mix not in MIXES:
            raise ConfigError(f"unknown scenario mix {mix!r}; expected one of {sorted(MIXES)}")
        return MIXES[mix]
    if kinds is None:
        return DEFAULT_KINDS
    names = tuple(k.strip() for k in kinds.split(",") if k.strip())
    if not names:
        raise ConfigError("--kinds is empty; expected a comma list of scenario kinds")
    bad = [k for k in names if k not in SCENARIO_KINDS]
    if bad:
        raise ConfigError(
            f"unknown scenario kind(s) {bad}; expected names from {list(SCENARIO_KINDS)}"
        )
    return names


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of :func:`occplan.data.synthetic.generate_scene` (the urban kinds).

    Scenario kinds are assigned round-robin by scene index over the dataset's kinds
    (``DEFAULT_KINDS`` unless chosen), so every kind holds a known share of it.
    """

    lane_width: float = 3.5  # [m]
    min_lanes: int = 2  # total lanes of the ego road (both directions)
    max_lanes: int = 4
    sidewalk_width: tuple[float, float] = (2.0, 4.0)  # [m] range drawn per scene
    ego_speed: tuple[float, float] = (6.0, 11.0)  # [m/s] desired cruise speed range
    sim_dt: float = 0.1  # [s] simulation step (5 per 0.5 s keyframe)
    max_accel: float = 2.5  # [m/s^2] ego acceleration limit
    max_decel: float = 6.0  # [m/s^2] ego braking limit
    max_lat_accel: float = 2.5  # [m/s^2] ego lateral acceleration used for curve speeds
    background_vehicles: tuple[int, int] = (6, 14)  # moving vehicles per scene (range)
    sidewalk_pedestrians: tuple[int, int] = (4, 12)  # walking pedestrians per scene (range)
    parked_fraction: float = 0.35  # share of parking-strip slots holding a parked vehicle
    max_attempts: int = 8  # re-draws (deterministic) when an expert check fails


@dataclass(frozen=True)
class TrafficConfig:
    """Parameters of the traffic kinds (``TRAFFIC_KINDS``: highway, dense, merge, ...).

    Kept apart from :class:`SynthConfig` so that a dataset of the urban kinds records
    exactly the parameters it recorded before these kinds existed (same bytes).
    """

    highway_lanes: tuple[int, int] = (3, 5)  # forward lanes of a carriageway (range, inclusive)
    highway_speed: tuple[float, float] = (20.0, 33.0)  # [m/s] desired speed of highway traffic
    dense_speed: tuple[float, float] = (10.0, 22.0)  # [m/s] dense / stop-and-go traffic speed
    traffic_headway: tuple[float, float] = (1.0, 2.0)  # [s] time gaps in dense traffic
    # chance that a vehicle of the two right lanes is heavy (truck or bus) is twice this, on
    # the other lanes a fifth of it (highway kind; x 0.6 in dense / merge / stop_and_go)
    truck_share: float = 0.25
    wave_decel: tuple[float, float] = (3.0, 6.0)  # [m/s^2] braking of stop-and-go leaders
    wave_low_speed: tuple[float, float] = (0.0, 6.0)  # [m/s] speed a wave brakes down to
    wave_period: tuple[float, float] = (9.0, 14.0)  # [s] time between two waves of one leader
    ramp_lane_length: tuple[float, float] = (140.0, 240.0)  # [m] acceleration lane ahead of the ego
    expert_headway: float = 1.6  # [s] time headway of the expert ego in these kinds
    max_speed: float = 34.0  # [m/s] asserted bound on the expert's speed in these kinds
    look_ahead: float = 220.0  # [m] distance up to which the expert watches obstacles
    lane_change_time: float = 4.5  # [s] nominal expert lane change at speed
    max_curve_lat_accel: float = 1.5  # [m/s^2] lateral acceleration the road curves are built for


@dataclass(frozen=True)
class ExpertLimits:
    """How the expert ego drives and what is asserted of it; the defaults are the urban kinds'.

    The synthetic world keeps its own speed handling (not the planner's vehicle model):
    the traffic kinds drive up to ``TrafficConfig.max_speed``.
    """

    max_speed: float = 16.0  # [m/s] asserted bound on the ego speed
    headway: float = 1.3  # [s] IDM time headway of the expert
    look_ahead: float = 90.0  # [m] radius around the ego of the agents it watches
    # [m] how far back along its path agents are placed; those further back are clamped onto
    # that point (keep it >= look_ahead wherever traffic drives behind the ego)
    look_behind: float = 20.0
    lane_change_time: float = 3.5  # [s] nominal duration; the manoeuvre length is this x speed
    lane_change_length: tuple[float, float] = (14.0, 45.0)  # [m] bounds of that length
    lane_free_headway: float = 0.0  # [s] extra gap (x ego speed) a target lane needs, each side
    cah: bool = False  # blend IDM with the constant-acceleration heuristic (ACC model, no
    # panic braking when a faster car cuts in close ahead)
