"""Configuration of the synthetic driving world (one frozen dataclass)."""

from __future__ import annotations

from dataclasses import dataclass

SCENARIO_KINDS: tuple[str, ...] = (
    "stopped_vehicle",  # a stopped car / truck in the ego lane ahead: change lane or wait
    "cut_in",  # a faster car from the adjacent lane cuts in close ahead, then slows
    "crossing_pedestrian",  # pedestrians cross at a crosswalk ahead: the ego yields
    "lane_closure",  # cones + barriers close the ego lane around a work zone: shift lanes
    "follow",  # a lead vehicle with varying speed in the ego lane
    "turn",  # a left or right turn at an intersection
)


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of :func:`occplan.data.synthetic.generate_scene`.

    Scenario kinds are assigned round-robin by scene index (``SCENARIO_KINDS``),
    so every kind holds a known share (1/6) of any dataset of 6k scenes.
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
