"""What a picture shows: validated, read-only views of one sample.

The planner / evaluation fill these; the renderers in :mod:`occplan.viz`
only read them. Frames follow ``docs/data.md``:

* occupancy grids are (X, Y, Z) class ids in the EGO frame of their own
  time (axis 0 = x forward, axis 1 = y left, axis 2 = z up), centred on the
  ego origin with ``VOXEL_SIZE`` voxels (Occ3D: 200 x 200 x 16, [-40, 40] m);
* trajectories are cumulative LIDAR_TOP-origin waypoints in the CURRENT
  lidar frame (x right, y forward), one row per 0.5 s keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from occplan.constants import NUM_CLASSES, NUM_FUTURE
from occplan.errors import DataError
from occplan.geometry import lidar2ego_matrix
from occplan.validate import float_array


def _float_array(value: Any, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    """``value`` as a read-only float64 copy of ``shape`` (None = any length), finite."""
    arr = np.array(float_array(what, value, shape))
    arr.setflags(write=False)
    return arr


def as_occupancy(value: Any, what: str, ndim: int = 3) -> np.ndarray:
    """Validate a class-id grid: integer array with ``ndim`` dims, values 0..17 -> uint8.

    ``ndim`` = 3 for one (X, Y, Z) frame, 4 for a (T, X, Y, Z) sequence.
    Raises :class:`DataError` naming ``what`` on a wrong type, shape or value.
    """
    if not isinstance(value, np.ndarray):
        raise DataError(f"{what}: expected a numpy array, got {type(value).__name__}")
    letters = "TXYZ"[4 - ndim :]
    if value.ndim != ndim:
        raise DataError(f"{what}: expected shape ({', '.join(letters)}), got {value.shape}")
    if not (np.issubdtype(value.dtype, np.integer) or value.dtype == np.bool_):
        raise DataError(f"{what}: expected integer class ids (uint8), got dtype {value.dtype}")
    if value.dtype == np.bool_:
        raise DataError(f"{what}: expected class ids 0..{NUM_CLASSES - 1}, got a bool mask")
    if min(value.shape) == 0:
        raise DataError(f"{what}: empty grid {value.shape}")
    lo, hi = int(value.min()), int(value.max())
    if lo < 0 or hi >= NUM_CLASSES:
        raise DataError(f"{what}: class ids must lie in 0..{NUM_CLASSES - 1}, got {lo}..{hi}")
    out = value.astype(np.uint8, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class TrajectoryView:
    """One trajectory to draw.

    Attributes:
        name: legend label, e.g. ``"learned"``, ``"osqp"``.
        waypoints_lidar: (T, 2) [m] cumulative LIDAR_TOP-origin positions in the
            current lidar frame (x right, y forward) at 0.5 s, 1.0 s, ...; T is
            usually 6 (3 s).
        heading: (T,) [rad] vehicle yaw in the current EGO frame at each waypoint
            (0 = ego +x, counter-clockwise), or None to take it from the path.
        style: drawing style key (``gt``, ``learned``, ``osqp``, ``casadi``,
            ``cv``); None picks one from ``name``, else a fallback colour.
    """

    name: str
    waypoints_lidar: np.ndarray
    heading: np.ndarray | None = None
    style: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise DataError(f"TrajectoryView.name: expected a non-empty str, got {self.name!r}")
        what = f"trajectory {self.name!r}"
        wp = _float_array(self.waypoints_lidar, (None, 2), f"{what} waypoints_lidar")
        if wp.shape[0] < 1:
            raise DataError(f"{what} waypoints_lidar: expected at least one waypoint, got 0")
        object.__setattr__(self, "waypoints_lidar", wp)
        if self.heading is not None:
            hd = _float_array(self.heading, (wp.shape[0],), f"{what} heading")
            object.__setattr__(self, "heading", hd)
        if self.style is not None and not isinstance(self.style, str):
            raise DataError(f"{what} style: expected a str or None, got {self.style!r}")

    @property
    def num_steps(self) -> int:
        """T, the number of waypoints."""
        return int(self.waypoints_lidar.shape[0])


_COSTMAP_FIELDS = ("times", "obstacle", "drivable", "sdf", "origin", "resolution")


def check_costmaps(costmaps: Any) -> None:
    """Check the parts of an ``occplan.costmap.CostMaps`` the pictures read.

    Needs ``times (K,)`` [s], ``sdf (K, H, W)`` [m], ``obstacle`` / ``drivable``
    (K, H, W) bool, ``origin`` (x_min, y_min) [m] and ``resolution`` [m] in
    the current ego frame, with H along ego x and W along ego y. Raises
    :class:`DataError` naming the field.
    """
    missing = [f for f in _COSTMAP_FIELDS if not hasattr(costmaps, f)]
    if missing:
        raise DataError(f"costmaps: missing field(s) {', '.join(missing)} ({type(costmaps)})")
    times = np.asarray(costmaps.times)
    sdf = np.asarray(costmaps.sdf)
    if times.ndim != 1 or sdf.ndim != 3 or sdf.shape[0] != times.shape[0]:
        raise DataError(f"costmaps: expected times (K,) and sdf (K, H, W), got {times.shape}, "
                        f"{sdf.shape}")
    for field in ("obstacle", "drivable"):
        shape = np.shape(getattr(costmaps, field))
        if shape != sdf.shape:
            raise DataError(f"costmaps.{field}: expected shape {sdf.shape}, got {shape}")
    if np.shape(costmaps.origin) != (2,):
        raise DataError(f"costmaps.origin: expected (x_min, y_min), got {costmaps.origin!r}")
    if not float(costmaps.resolution) > 0:
        raise DataError(f"costmaps.resolution: expected > 0 m, got {costmaps.resolution!r}")


@dataclass(frozen=True)
class SampleView:
    """Everything drawn for one sample.

    Attributes:
        token: sample token (file names, titles).
        current_occ: (X, Y, Z) uint8 class ids, current ego frame.
        trajectories: the trajectories to draw (GT, learned, optimized, ...).
        costmaps: ``occplan.costmap.CostMaps`` of the plan (current ego frame),
            or None; see :func:`check_costmaps` for what is read.
        forecast_occ: (T, X, Y, Z) uint8 forecast, frame t in its own ego frame.
        gt_future_occ: (T, X, Y, Z) uint8 ground truth future, own ego frames.
        lidar2ego: (4, 4) LIDAR_TOP -> ego; None = the nuScenes default.
        title: figure title (the token is used where empty).
    """

    token: str
    current_occ: np.ndarray
    trajectories: tuple[TrajectoryView, ...]
    costmaps: Any = None
    forecast_occ: np.ndarray | None = None
    gt_future_occ: np.ndarray | None = None
    lidar2ego: np.ndarray | None = None
    title: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.token, str):
            raise DataError(f"SampleView.token: expected a str, got {self.token!r}")
        occ = as_occupancy(self.current_occ, f"sample {self.token!r} current_occ", ndim=3)
        object.__setattr__(self, "current_occ", occ)
        trajs = tuple(self.trajectories)
        for i, traj in enumerate(trajs):
            if not isinstance(traj, TrajectoryView):
                raise DataError(f"sample {self.token!r} trajectories[{i}]: expected a "
                                f"TrajectoryView, got {type(traj).__name__}")
        names = [t.name for t in trajs]
        if len(set(names)) != len(names):
            raise DataError(f"sample {self.token!r}: trajectory names repeat: {names}")
        object.__setattr__(self, "trajectories", trajs)
        for field in ("forecast_occ", "gt_future_occ"):
            value = getattr(self, field)
            if value is None:
                continue
            seq = as_occupancy(value, f"sample {self.token!r} {field}", ndim=4)
            if seq.shape[1:] != occ.shape:
                raise DataError(f"sample {self.token!r} {field}: frames {seq.shape[1:]} differ "
                                f"from current_occ {occ.shape}")
            if seq.shape[0] > NUM_FUTURE:
                raise DataError(f"sample {self.token!r} {field}: expected at most {NUM_FUTURE} "
                                f"future frames, got {seq.shape[0]}")
            object.__setattr__(self, field, seq)
        l2e = lidar2ego_matrix() if self.lidar2ego is None else self.lidar2ego
        l2e = _float_array(l2e, (4, 4), f"sample {self.token!r} lidar2ego")
        object.__setattr__(self, "lidar2ego", l2e)
        if self.costmaps is not None:
            check_costmaps(self.costmaps)
        if not isinstance(self.title, str):
            raise DataError(f"SampleView.title: expected a str, got {self.title!r}")
