"""What a closed-loop episode leaves behind: the input of the closed-loop metrics.

A simulator (``occplan.sim``) writes one :class:`EpisodeTrace` per episode and planner
row; :mod:`occplan.metrics.closed_loop` scores it. Everything is in one planar world
frame (x east, y north) [m], headings [rad] from +x counter-clockwise, speeds [m/s]
along the heading, sampled every ``dt`` seconds from the episode's first step.

Boxes are given by their centre: the ego's rear axle lies ``ego_rear_axle_offset``
behind it (the at-fault rule's ``BoxState`` convention).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from occplan.errors import DataError
from occplan.validate import polyline


@dataclass(frozen=True)
class Lane:
    """One lane: its area and its centreline, ordered along the legal direction of travel."""

    polygon: shapely.Polygon
    centreline: np.ndarray  # (P, 2) [m] world frame
    speed_limit: float | None = None  # [m/s]

    def __post_init__(self) -> None:
        polyline("Lane.centreline", self.centreline)


@dataclass(frozen=True)
class DrivableRaster:
    """A drivable-area raster in the world frame (for logs without map polygons).

    mask: bool (H, W), ``mask[i, j]`` the cell whose centre is
    ``origin + ((i + 0.5) * resolution, (j + 0.5) * resolution)`` (i along x, j along y).
    """

    mask: np.ndarray
    origin: tuple[float, float]  # [m] world x, y of the mask's lower corner
    resolution: float  # [m] cell size

    def __post_init__(self) -> None:
        m = np.asarray(self.mask)
        if m.ndim != 2 or m.dtype != np.bool_:
            raise DataError(f"DrivableRaster.mask: expected bool (H, W), got {m.dtype} {m.shape}")
        if not self.resolution > 0:
            raise DataError(f"DrivableRaster.resolution must be positive, got {self.resolution}")


@dataclass(frozen=True)
class EpisodeMap:
    """The map facts the metrics read. drivable: a polygon (synthetic worlds) or a raster
    (log replay), or None (drivable compliance not scored); lanes: empty where unknown
    (driving-direction compliance and the lane-change test then not scored); route: the
    ego's route centreline (progress is measured along it)."""

    route: np.ndarray  # (M, 2) [m] world frame, ordered along travel
    drivable: shapely.Geometry | DrivableRaster | None = None
    lanes: tuple[Lane, ...] = ()
    speed_limit: float | None = None  # [m/s] where lanes carry none

    def __post_init__(self) -> None:
        polyline("EpisodeMap.route", self.route)


@dataclass(frozen=True)
class ReplanObstacles:
    """What the planner's cost maps held at each replan (for the episode GIF, not scored).

    first: (R, H, W) uint8, per replan and cell of its planning frame: 0 where none of the
    replan's K maps marks the cell an obstacle, else 1 + the index of the first map that
    does; times: (K,) [s] of the maps after the replan (0: the observed frame); pose:
    (R, 3) world x, y, yaw of each replan's planning frame (the ego's rear axle, x
    forward, y left); origin: (x_min, y_min) [m] of cell (0, 0)'s lower corner in that
    frame (axis 0 along x, axis 1 along y); resolution: [m] cell edge.
    """

    first: np.ndarray
    times: np.ndarray
    pose: np.ndarray
    origin: tuple[float, float]
    resolution: float

    def __post_init__(self) -> None:
        first, times, pose = (np.asarray(a) for a in (self.first, self.times, self.pose))
        if first.ndim != 3 or first.dtype != np.uint8:
            raise DataError(f"ReplanObstacles.first: expected uint8 (R, H, W), got "
                            f"{first.dtype} {first.shape}")  # fmt: skip
        if times.ndim != 1 or len(times) < 1 or int(first.max(initial=0)) > len(times):
            raise DataError(f"ReplanObstacles: times {times.shape} do not cover the map "
                            f"indices of first (max {int(first.max(initial=0))})")  # fmt: skip
        if pose.shape != (len(first), 3) or not np.all(np.isfinite(pose)):
            raise DataError(f"ReplanObstacles.pose: expected finite (R={len(first)}, 3), got "
                            f"{pose.shape}")  # fmt: skip
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise DataError(f"ReplanObstacles.resolution must be positive, got "
                            f"{self.resolution}")  # fmt: skip


@dataclass(frozen=True)
class EpisodeTrace:
    """One episode driven by one planner row.

    ego: (T, 4) box-centre x, y, yaw, speed. agents: (T, N, 4) the same for every other
    road user, ``agent_valid`` (T, N) where it exists; agent_size (N, 2) length, width;
    agent_type (N,) nuScenes lidarseg category index (vehicle 14..23, human 2..8).
    expert: (T, 4) the expert's (or the log's) ego over the same steps, or None.
    plans: (R, 6, 2) [m] world-frame waypoints of each replan, made at steps
    ``plan_steps`` (R,), for plots and debugging; fallback: (R,) bool, the planner
    reported a fallback plan at that replan. scene: the scene the episode was cut from
    (episodes of one scene share it, so the closed-loop bootstrap resamples them
    together); empty: the episode is its own scene. obstacles: the cost maps' obstacles at
    each replan (:class:`ReplanObstacles`, R replans), or None where the planner builds no
    cost maps.
    """

    episode: str  # episode id (scene name and seed)
    kind: str  # scenario kind (synthetic) or "log"
    planner: str  # planner row name
    dt: float  # [s] step of the arrays
    ego: np.ndarray
    ego_length: float
    ego_width: float
    ego_rear_axle_offset: float
    agents: np.ndarray
    agent_valid: np.ndarray
    agent_size: np.ndarray
    agent_type: np.ndarray
    map: EpisodeMap
    expert: np.ndarray | None = None
    plans: np.ndarray = field(default_factory=lambda: np.zeros((0, 6, 2)))
    plan_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    fallback: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    scene: str = ""
    obstacles: ReplanObstacles | None = None

    def __post_init__(self) -> None:
        w = f"EpisodeTrace({self.episode}, {self.planner})"
        if not self.dt > 0:
            raise DataError(f"{w}: dt must be positive, got {self.dt}")
        ego = np.asarray(self.ego)
        if ego.ndim != 2 or ego.shape[1] != 4 or len(ego) < 2 or not np.all(np.isfinite(ego)):
            raise DataError(f"{w}: ego must be finite (T >= 2, 4), got {ego.shape}")
        t = len(ego)
        ag = np.asarray(self.agents)
        if ag.ndim != 3 or ag.shape[0] != t or ag.shape[2] != 4:
            raise DataError(f"{w}: agents must be (T={t}, N, 4), got {ag.shape}")
        n = ag.shape[1]
        valid = np.asarray(self.agent_valid)
        if valid.shape != (t, n) or valid.dtype != np.bool_:
            raise DataError(f"{w}: agent_valid must be bool (T={t}, N={n}), got {valid.shape}")
        if not np.all(np.isfinite(ag[valid])):
            raise DataError(f"{w}: agents hold non-finite states where valid")
        if np.asarray(self.agent_size).shape != (n, 2):
            raise DataError(f"{w}: agent_size must be (N={n}, 2)")
        if np.asarray(self.agent_type).shape != (n,):
            raise DataError(f"{w}: agent_type must be (N={n},)")
        if self.expert is not None and np.asarray(self.expert).shape != (t, 4):
            raise DataError(f"{w}: expert must be (T={t}, 4), got {np.asarray(self.expert).shape}")
        r = len(np.asarray(self.plan_steps))
        if np.asarray(self.plans).shape != (r, 6, 2) or np.asarray(self.fallback).shape != (r,):
            raise DataError(f"{w}: plans (R, 6, 2), plan_steps (R,), fallback (R,) disagree")
        if self.obstacles is not None and len(self.obstacles.first) != r:
            raise DataError(f"{w}: obstacles hold {len(self.obstacles.first)} replans, "
                            f"plans {r}")  # fmt: skip

    @property
    def duration(self) -> float:
        """[s] from the first to the last step."""
        return (len(self.ego) - 1) * self.dt


__all__ = ["DrivableRaster", "EpisodeMap", "EpisodeTrace", "Lane", "ReplanObstacles"]
