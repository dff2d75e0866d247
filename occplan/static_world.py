"""Carry the static world of the current frame into the world model's forecast.

The shipped tokenizer folds the 200 x 200 x 16 grid into a 50 x 50 latent of
1.6 m cells and cannot keep what is smaller than that: barriers and traffic
cones come back as free space from the very first forecast frame, although they
are in the current frame and do not move. What does not move is known exactly
once the ego motion is: each forecast frame k is the current frame resampled
into ego frame k by the world model's own plan (the mode its rollout fed back),
for the static objects (:data:`STATIC_CLASSES`: barrier, traffic cone, manmade,
vegetation). The forecast keeps everything else: the vehicles and pedestrians it
moves, the ground (which it decodes about as well as the moved frame or better:
driveable surface IoU 93.1 against 85.5 % at 1 s on the val split), and the part
of the grid the current frame did not cover (what enters at the edges). Per
voxel of frame k, with W the current frame moved there:

* W lies on the current grid and holds a static class: W's class;
* W lies on the current grid and is free, the forecast holds a static class:
  free (the static world does not appear out of nothing inside the view);
* otherwise: the forecast's class.

Nothing is learned here and the model is not run again; the ego motion is the
model's. ``PlannerConfig.static_world`` switches it (on by default); the
``occplan eval-forecast`` table scores the forecast with and without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occplan.constants import (
    BARRIER,
    DRIVEABLE_SURFACE,
    FREE,
    GRID_SHAPE,
    MANMADE,
    NUM_CLASSES,
    OTHER_FLAT,
    SIDEWALK,
    TERRAIN,
    TRAFFIC_CONE,
    VEGETATION,
)
from occplan.data.types import resample_occupancy
from occplan.errors import ConfigError, DataError

STATIC_CLASSES: tuple[int, ...] = (BARRIER, TRAFFIC_CONE, MANMADE, VEGETATION)
"""The static objects of nuScenes' taxonomy, the classes carried by default. "others"
mixes movable and fixed things and is left out; so is the static ground
(:data:`STATIC_GROUND_CLASSES`): carrying it as well scored the same on the val split
(mIoU 37.67 against 37.69 %, IoU 86.95 % both) and changed the drivable area the MPC
plans on (two colliding steps more on planning split 1234, OSQP)."""
STATIC_GROUND_CLASSES: tuple[int, ...] = (DRIVEABLE_SURFACE, OTHER_FLAT, SIDEWALK, TERRAIN)
"""The ground classes, which never move either (``classes=STATIC_CLASSES +
STATIC_GROUND_CLASSES`` carries them too)."""


@dataclass(frozen=True)
class StaticWorldConfig:
    """Which classes of the current frame the forecast inherits (module docstring)."""

    enabled: bool = True
    """Carry the static world into the ``forecast`` occupancy (the planner's and
    ``eval-forecast``'s); False: the world model's decoded occupancy alone."""
    classes: tuple[int, ...] = STATIC_CLASSES
    """Class ids (0..16) taken from the current frame moved by the ego plan."""

    def __post_init__(self):
        bad = [c for c in self.classes
               if not (isinstance(c, (int, np.integer)) and 0 <= c < NUM_CLASSES - 1)]
        if bad or len(set(self.classes)) != len(self.classes):
            raise ConfigError(f"StaticWorldConfig.classes: expected distinct class ids "
                              f"0..{NUM_CLASSES - 2}, got {list(self.classes)}")  # fmt: skip


def carry_static_world(forecast_occ: np.ndarray, current_occ: np.ndarray,
                       poses: np.ndarray, classes: tuple[int, ...] = STATIC_CLASSES
                       ) -> np.ndarray:  # fmt: skip
    """The forecast (S, X, Y, Z) uint8 with the static world of ``current_occ`` (X, Y, Z)
    carried into each frame (module docstring); frame k's pose ``poses[k]`` (4, 4) is
    T_ego_now <- ego_k. Returns a new array; the inputs are not changed."""
    forecast_occ, current_occ = np.asarray(forecast_occ), np.asarray(current_occ)
    poses = np.asarray(poses, dtype=np.float64)
    if forecast_occ.dtype != np.uint8 or forecast_occ.shape[1:] != GRID_SHAPE \
            or forecast_occ.ndim != 4:  # fmt: skip
        raise DataError(f"carry_static_world: forecast_occ must be uint8 (S, *{GRID_SHAPE}), "
                        f"got {forecast_occ.dtype} {forecast_occ.shape}")  # fmt: skip
    if current_occ.dtype != np.uint8 or current_occ.shape != GRID_SHAPE:
        raise DataError(f"carry_static_world: current_occ must be uint8 {GRID_SHAPE}, got "
                        f"{current_occ.dtype} {current_occ.shape}")  # fmt: skip
    if poses.shape != (len(forecast_occ), 4, 4) or not np.all(np.isfinite(poses)):
        raise DataError(f"carry_static_world: poses must be finite ({len(forecast_occ)}, 4, "
                        f"4) T_ego_now <- ego_k, got {poses.shape}")  # fmt: skip
    if current_occ.max(initial=0) >= NUM_CLASSES:
        raise DataError(f"carry_static_world: current_occ holds class ids above "
                        f"{NUM_CLASSES - 1}")  # fmt: skip
    static = np.zeros(256, dtype=bool)  # lookup by class id (uint8)
    static[list(classes)] = True
    out = forecast_occ.copy()
    for k in range(len(out)):
        moved, inside = resample_occupancy(current_occ, poses[k], FREE, "carry_static_world")
        inside = inside[..., None]  # (X, Y, 1)
        take = inside & static[moved]  # (X, Y, Z)
        vanish = inside & (moved == FREE) & static[out[k]]
        out[k] = np.where(take, moved, np.where(vanish, np.uint8(FREE), out[k]))
    return out


__all__ = ["STATIC_CLASSES", "STATIC_GROUND_CLASSES", "StaticWorldConfig", "carry_static_world"]
