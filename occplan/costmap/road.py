"""The road the MPC's off-road term keeps the car on: the observed frame's road, kept
for every step and shrunk by a margin.

Why: the off-road term (``MPCWeights.offroad``) reads the cost maps' off-road distance at
the footprint's disc centres, which lie on the car's centre line. Measured on the drivable
area of each step's own frame, it had two gaps in closed loop (docs/sim.md):

* a disc centre on the road leaves half the car's width (0.93 m) beside it unpenalised,
  while the closed-loop drivable-area rule fails an episode once a corner is 0.3 m off;
* the forecast frames' drivable area is the world model's guess, and where the forecast
  smears the road edge the term has nothing to push against.

The road does not move, so the observed frame (step 0, the current ego frame) says where
it is for the whole horizon. Its road is the drivable columns plus the obstacle columns
(a car or a pedestrian stands on the road; in real Occ3D frames the ground under a car is
often unlabelled), eroded by ``margin`` [m]: the off-road distance is the road's plus
``margin``, so a disc centre within ``margin`` of the road edge already counts as
off-road, by its distance to the eroded edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occplan.costmap.distance import grid_gradient, signed_distance
from occplan.costmap.maps import CostMaps
from occplan.errors import ConfigError


@dataclass(frozen=True)
class RoadConfig:
    """Which road the off-road distance of the cost maps measures."""

    observed: bool = False
    """True: the observed frame's road (drivable or obstacle columns) at every step;
    False: each step's own drivable columns (the maps as built)."""
    margin: float = 0.0
    """[m] >= 0, below the maps' ``sdf_clip``: the road is eroded by this much, so disc
    centres closer to its edge count as off-road (0: the edge itself)."""

    def __post_init__(self):
        if not isinstance(self.observed, bool):
            raise ConfigError(f"RoadConfig.observed: expected a bool, got {self.observed!r}")
        m = self.margin
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not (
                math.isfinite(m) and m >= 0):  # fmt: skip
            raise ConfigError(f"RoadConfig.margin: expected a number >= 0 [m], got {m!r}")

    @property
    def active(self) -> bool:
        return self.observed or self.margin > 0


def observed_road(obstacle: np.ndarray, drivable: np.ndarray) -> np.ndarray:
    """(H, W) bool road of one frame's BEV masks (H, W): drivable or obstacle columns."""
    return np.asarray(drivable, dtype=bool) | np.asarray(obstacle, dtype=bool)


def with_road(maps: CostMaps, config: RoadConfig) -> CostMaps:
    """``maps`` with ``drivable`` / ``offroad_dist`` / ``offroad_grad`` replaced by the road
    of ``config`` (module docstring); obstacles and the SDF unchanged. Planning frame."""
    if not config.active:
        return maps
    if not config.margin < maps.sdf_clip:
        raise ConfigError(f"RoadConfig.margin {config.margin} m must be below the cost maps' "
                          f"sdf_clip {maps.sdf_clip} m")  # fmt: skip
    if config.observed:  # one road for every step: its distance is computed once
        road = observed_road(maps.obstacle[0], maps.drivable[0])[None]
    else:
        road = np.ascontiguousarray(maps.drivable)
    # the eroded road's distance: the road's, shifted by the margin (exact, no cell
    # rounding); saturated at +sdf_clip, so it has a gradient up to sdf_clip - margin
    # beyond the road's edge
    off = signed_distance(road, maps.resolution, maps.sdf_clip)
    off = np.minimum(off + np.float32(config.margin), np.float32(maps.sdf_clip))
    grad = grid_gradient(off, maps.resolution)
    k = maps.shape[0]
    if len(off) != k:
        off, grad = np.repeat(off, k, axis=0), np.repeat(grad, k, axis=0)
    return CostMaps(times=maps.times, obstacle=maps.obstacle, drivable=off < 0, sdf=maps.sdf,
                    grad=maps.grad, origin=maps.origin, resolution=maps.resolution,
                    time_rule=maps.time_rule, sdf_clip=maps.sdf_clip, offroad_dist=off,
                    offroad_grad=grad)  # fmt: skip
