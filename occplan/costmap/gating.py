"""Forecast gating: drop forecast obstacles that no observed object could reach.

A learned forecast can invent obstacles (a car decoded in front of the ego where the
history never had one, a parked car grown towards the ego's path), and the MPC swerves
around them. Objects do not appear from nothing: a forecast obstacle cell at time t is
kept only if an obstacle observed in the current frame could be there by then. The
motion evidence comes from the last two observed frames, both in the planning frame:

* a current obstacle cell is **static** if the previous frame had an obstacle within
  ``static_tolerance`` of it (after the ego-motion alignment), else **moving**;
* a static cell reaches ``shape_margin + (static_tolerance / dt) t + max_accel t^2 / 2``
  by time t (the object was no faster than static_tolerance / dt and may accelerate);
* a moving cell reaches that plus ``max_speed * t`` (its speed is not estimated: any
  speed up to max_speed, so braking, turning and cut-ins all stay inside);
* near the edge of the observed area, within the moving reach of it, and everywhere
  beyond it, everything is kept (objects entering the view, and cells no observation
  covers: a map that reaches past the current frame's grid, e.g. ahead of a fast ego,
  keeps the forecast there).

Gating only removes cells (it never adds an obstacle the forecast lacks) and leaves
the observed map (t = 0) untouched. Distances are Euclidean transforms of the two
masks, computed once per call and thresholded per step. docs/costmap.md, "Forecast
gating", has the measured effect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from occplan.constants import KEYFRAME_DT
from occplan.errors import ConfigError, DataError


@dataclass(frozen=True)
class ForecastGateConfig:
    """Physical bounds of the forecast gate (module docstring)."""

    enabled: bool = True
    """Gate the ``forecast`` occupancy source (``gt`` and ``copy`` are never gated)."""
    shape_margin: float = 0.6
    """[m] slack on an object's extent: a cell (0.4 m) plus the nearest-neighbour warp
    error (0.28 m) is about what a static object's edge moves between frames."""
    static_tolerance: float = 0.45
    """[m] a current obstacle cell with a previous one this close is static: a cell
    centre that the warp moved to a neighbouring cell (0.4 m) still counts."""
    max_accel: float = 2.0
    """[m/s^2] acceleration an object may add to its observed motion."""
    max_speed: float = 15.0
    """[m/s] speed bound of a moving cell (and of objects entering at the grid edge)."""

    def __post_init__(self):
        for name in ("shape_margin", "static_tolerance", "max_accel", "max_speed"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"ForecastGateConfig.{name}: expected a finite value >= 0, "
                                  f"got {value}")  # fmt: skip

    def static_reach(self, t: np.ndarray) -> np.ndarray:
        """[m] distance a static cell's object can cover by times t [s] (with the margin)."""
        t = np.asarray(t, dtype=np.float64)
        return self.shape_margin + self.static_tolerance / KEYFRAME_DT * t \
            + 0.5 * self.max_accel * t * t  # fmt: skip

    def moving_reach(self, t: np.ndarray) -> np.ndarray:
        """[m] distance a moving cell's object can cover by times t [s] (with the margin)."""
        return self.static_reach(t) + self.max_speed * np.asarray(t, dtype=np.float64)


def motion_evidence(current: np.ndarray, previous: np.ndarray, config: ForecastGateConfig,
                    resolution: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Split the current obstacle cells (H, W) bool into static and moving ones by the
    previous frame's obstacles (H, W) bool, both in the planning frame, cells of
    ``resolution`` [m]. Returns (static, moving), (H, W) bool each."""
    current, previous = _check_mask(current, "current"), _check_mask(previous, "previous")
    if previous.shape != current.shape:
        raise DataError(f"motion_evidence: previous mask {previous.shape} differs from the "
                        f"current {current.shape}")  # fmt: skip
    near = _distance_to(previous, resolution) <= config.static_tolerance + 1e-9
    static = current & near
    return static, current & ~near


def reachable_mask(times: np.ndarray, current: np.ndarray, previous: np.ndarray,
                   config: ForecastGateConfig, resolution: float,
                   observed: tuple[int, int, int, int] | None = None) -> np.ndarray:  # fmt: skip
    """(K, H, W) bool: the cells some observed object can occupy at each of times (K,) [s]
    after the current frame (all of a map at t <= 0); forecast obstacles outside it are
    dropped (module docstring). current / previous: (H, W) bool observed obstacle masks
    of the current and the previous frame, planning frame, cells of ``resolution`` [m].
    observed: (i0, i1, j0, j1), the cells [i0, i1) x [j0, j1) of the map the current frame
    observed (None: the whole map); cells outside it are always kept.
    """
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or not np.all(np.isfinite(times)):
        raise DataError(f"reachable_mask: times must be finite (K,) [s], got {times.shape}")
    static, moving = motion_evidence(current, previous, config, resolution)
    d_static = _distance_to(static, resolution)
    d_moving = _distance_to(moving, resolution)
    h, w = static.shape
    i0, i1, j0, j1 = (0, h, 0, w) if observed is None else observed
    if not (0 <= i0 < i1 <= h and 0 <= j0 < j1 <= w):
        raise DataError(f"reachable_mask: observed cells {observed} do not lie in the "
                        f"({h}, {w}) map")  # fmt: skip
    ii, jj = np.arange(h), np.arange(w)
    i = np.minimum(ii - i0, i1 - 1 - ii)[:, None]  # cells to the observed area's edge
    j = np.minimum(jj - j0, j1 - 1 - jj)[None, :]  # (negative outside it)
    d_edge = np.maximum(np.minimum(i, j) + 0.5, 0.0) * resolution  # (H, W) [m], 0 outside
    keep = np.ones((times.size, h, w), dtype=bool)
    for k, t in enumerate(times):
        if t > 0:
            r_moving = config.moving_reach(t)
            keep[k] = (d_static <= config.static_reach(t)) | (d_moving <= r_moving) \
                | (d_edge <= r_moving)  # fmt: skip
    return keep


def _distance_to(mask: np.ndarray, resolution: float) -> np.ndarray:
    """[m] Euclidean distance of every cell centre to the nearest True cell (inf if none)."""
    if not mask.any():
        return np.full(mask.shape, np.inf)
    return ndimage.distance_transform_edt(~mask, sampling=resolution)


def _check_mask(mask, name: str) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.dtype != np.bool_ or mask.ndim != 2:
        raise DataError(f"forecast gate: {name} mask must be (H, W) bool, got "
                        f"{mask.dtype} {mask.shape}")  # fmt: skip
    return mask
