"""Configuration of the occupancy cost maps (one frozen dataclass, parsed from YAML by
:func:`occplan.config.load_config`; ``configs/costmap.yaml`` documents the default)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from occplan.constants import (
    DRIVEABLE_SURFACE,
    GRID_MIN,
    GRID_SHAPE,
    NUM_CLASSES,
    TRUCK,
    VOXEL_SIZE,
)
from occplan.errors import ConfigError

TimeRule = Literal["nearest", "union"]
TIME_RULES: tuple[str, ...] = ("nearest", "union")

DEFAULT_OBSTACLE_CLASSES: tuple[int, ...] = tuple(range(TRUCK + 1))  # 0 others .. 10 truck
DEFAULT_DRIVABLE_CLASSES: tuple[int, ...] = (DRIVEABLE_SURFACE,)
DEFAULT_SDF_CLIP = 2.0  # [m]


@dataclass(frozen=True)
class CostMapConfig:
    """How occupancy becomes cost maps. Defaults reproduce the Occ3D grid.

    Class grouping (default): obstacles are the movable and unlabelled object
    classes 0..10 (others, barrier, bicycle, bus, car, construction_vehicle,
    motorcycle, pedestrian, traffic_cone, trailer, truck), the things that the
    clearance constraint must keep the ego away from; drivable is class 11
    (driveable_surface). Static scenery (15 manmade, 16 vegetation) and the
    other ground classes (12 other_flat, 13 sidewalk, 14 terrain) are "other":
    they are not drivable, so the off-road term keeps the plan away from them,
    but they are not hard clearance obstacles, because the dense, noisy static
    voxels at road edges would otherwise leave many scenes without a
    collision-free plan. Add 15 and 16 to ``obstacle_classes`` to make them hard.
    """

    obstacle_classes: tuple[int, ...] = DEFAULT_OBSTACLE_CLASSES
    """Class ids (0..16) counted as obstacles inside the height band."""
    drivable_classes: tuple[int, ...] = DEFAULT_DRIVABLE_CLASSES
    """Class ids (0..16) whose presence in the height band makes a column drivable."""
    z_min: float = GRID_MIN[2]
    """[m] ego frame of each frame: lowest voxel centre of the height band (default:
    the grid bottom, so low obstacles and the road surface at any ground height count)."""
    z_max: float = 2.0
    """[m] ego frame: highest voxel centre of the height band. The default 2.0 m keeps
    voxel layers 0..7 (tops up to 2.2 m): the Zoe is 1.56 m tall and the ground lies
    at z of about -0.6 .. 0.2 m, so overhanging canopy, signs and bridges are ignored.
    One band serves both masks (a drivable voxel far above the ego is not its road)."""
    resolution: float = VOXEL_SIZE
    """[m] edge of an output BEV cell."""
    x_range: tuple[float, float] = (GRID_MIN[0], -GRID_MIN[0])
    """[m] planning frame x extent (min, max) of the output maps."""
    y_range: tuple[float, float] = (GRID_MIN[1], -GRID_MIN[1])
    """[m] planning frame y extent (min, max) of the output maps."""
    time_rule: TimeRule = "nearest"
    """How a query time between two map times picks maps (see occplan.costmap.maps)."""
    sdf_clip: float = DEFAULT_SDF_CLIP
    """[m] the SDF and the off-road distance saturate at +-sdf_clip; beyond it their
    gradient is zero. Keeps splines well conditioned and bounds the distance work;
    the default 2.0 m exceeds the ego disc radius (about 1.15 m) plus a margin, so the
    clearance constraint always sees a gradient where it can be active. Clip radii
    above 10 cells (3.8 m at 0.4 m) fall back to scipy's EDT (about 18x slower)."""
    source_grid_min: tuple[float, float, float] = GRID_MIN
    """[m] lower corner (x, y, z) of the input occupancy grid in its own ego frame."""
    source_voxel_size: float = VOXEL_SIZE
    """[m] voxel edge of the input occupancy grid."""

    def __post_init__(self):
        for name in ("obstacle_classes", "drivable_classes"):
            ids = getattr(self, name)
            bad = [
                c
                for c in ids
                if not (isinstance(c, (int, np.integer)) and 0 <= c < NUM_CLASSES - 1)
            ]
            if bad:
                raise ConfigError(
                    f"CostMapConfig.{name}: class ids must be integers 0..16, got {bad}"
                )
            if len(set(ids)) != len(ids):
                raise ConfigError(f"CostMapConfig.{name}: duplicate class ids in {ids}")
        both = sorted(set(self.obstacle_classes) & set(self.drivable_classes))
        if both:
            raise ConfigError(f"CostMapConfig: classes {both} are both obstacle and drivable")
        if not self.z_min < self.z_max:
            raise ConfigError(f"CostMapConfig: z_min {self.z_min} must be < z_max {self.z_max}")
        for name in ("resolution", "sdf_clip", "source_voxel_size"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"CostMapConfig.{name}: must be a finite number > 0, got {v}")
        for name in ("x_range", "y_range"):
            lo, hi = getattr(self, name)
            n = (hi - lo) / self.resolution
            if not hi > lo or abs(n - round(n)) > 1e-6 or round(n) < 2:
                raise ConfigError(
                    f"CostMapConfig.{name}: ({lo}, {hi}) must be increasing and a whole number "
                    f"(>= 2) of cells of resolution {self.resolution}"
                )
        if self.time_rule not in TIME_RULES:
            raise ConfigError(f"CostMapConfig.time_rule: {self.time_rule!r} not in {TIME_RULES}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) cells of the output maps."""
        return (
            round((self.x_range[1] - self.x_range[0]) / self.resolution),
            round((self.y_range[1] - self.y_range[0]) / self.resolution),
        )

    @property
    def origin(self) -> tuple[float, float]:
        """(x_min, y_min) [m] of cell (0, 0)'s lower corner, planning frame."""
        return (float(self.x_range[0]), float(self.y_range[0]))

    def observed_extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) [m], planning frame: the part of the output maps the
        current frame's source grid covers (``source_grid_min``, the Occ3D grid's
        ``GRID_SHAPE``, identity pose), i.e. what the ego observes now. Maps that reach
        past it (``x_range`` beyond the grid, for plans at speed) get the rest from the
        future frames only (a forecast, or the oracle's GT), each placed by its pose."""
        x0 = max(self.x_range[0], self.source_grid_min[0])
        x1 = min(self.x_range[1], self.source_grid_min[0] + GRID_SHAPE[0] * self.source_voxel_size)
        y0 = max(self.y_range[0], self.source_grid_min[1])
        y1 = min(self.y_range[1], self.source_grid_min[1] + GRID_SHAPE[1] * self.source_voxel_size)
        return (float(x0), float(max(x1, x0)), float(y0), float(max(y1, y0)))

    def observed_cells(self) -> tuple[int, int, int, int]:
        """(i0, i1, j0, j1): the output cells [i0, i1) x [j0, j1) whose centres lie in
        :meth:`observed_extent` (at least one cell each way)."""
        x0, x1, y0, y1 = self.observed_extent()
        h, w = self.shape
        r = self.resolution

        def window(lo, hi, origin, n):
            a = int(np.clip(np.ceil((lo - origin) / r - 0.5 - 1e-9), 0, n - 1))
            b = int(np.clip(np.floor((hi - origin) / r - 0.5 + 1e-9) + 1, a + 1, n))
            return a, b

        return (*window(x0, x1, self.x_range[0], h), *window(y0, y1, self.y_range[0], w))
