"""Typed, validated containers for what flows between occplan components, and frame helpers.

Frames (``docs/data.md``):
* ``"ego"``: a sample's ego frame (rear axle; x forward, y left, z up) - Occ3D grids;
* ``"lidar"``: its LIDAR_TOP frame (x right, y forward, z up) - boxes, trajectories;
* ``"global"``: the nuScenes map frame.

A pose ``T_a_b`` (4, 4) maps points in frame b to frame a. Every container checks
shapes, dtypes and finiteness in ``__post_init__`` and raises
:class:`occplan.errors.DataError` naming the field and what was expected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occplan.constants import (
    FREE,
    GRID_MIN,
    GRID_SHAPE,
    KEYFRAME_DT,
    LIDARSEG_HUMAN,
    LIDARSEG_VEHICLE,
    NUM_FUTURE,
    VOXEL_SIZE,
)
from occplan.errors import DataError
from occplan.geometry import (
    invert_se3,
    pose_matrix,
    se3_to_se2,
    transform_points,
    voxel_centers,
)

FRAMES: tuple[str, ...] = ("ego", "lidar", "global")


def _check(arr, name: str, shape: tuple, dtype, where: str, finite: bool = True) -> None:
    """Raise DataError unless ``arr`` is an ndarray of ``shape`` (None = any) and ``dtype``."""
    if not isinstance(arr, np.ndarray):
        raise DataError(f"{where}: '{name}' must be a numpy array, got {type(arr).__name__}")
    ok = arr.ndim == len(shape) and all(
        s is None or s == a for s, a in zip(shape, arr.shape, strict=True)
    )
    if not ok:
        want = tuple("*" if s is None else s for s in shape)
        raise DataError(f"{where}: '{name}' has shape {arr.shape}, expected {want}")
    if dtype is not None and arr.dtype != np.dtype(dtype):
        raise DataError(f"{where}: '{name}' has dtype {arr.dtype}, expected {np.dtype(dtype)}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise DataError(f"{where}: '{name}' holds non-finite values")


def _check_frame(frame: str, where: str) -> None:
    if frame not in FRAMES:
        raise DataError(f"{where}: frame must be one of {FRAMES}, got {frame!r}")


# --- poses ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class EgoPose:
    """The ego pose ``ego2global`` = T_global_ego (4, 4) float64 of one sample."""

    ego2global: np.ndarray

    def __post_init__(self) -> None:
        _check(self.ego2global, "ego2global", (4, 4), np.float64, "EgoPose")
        rot = self.ego2global[:3, :3]
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6):
            raise DataError("EgoPose: 'ego2global' rotation block is not orthonormal")

    @classmethod
    def from_info(cls, sample: dict) -> EgoPose:
        """From an info sample's ``ego2global_translation`` / ``ego2global_rotation`` (w,x,y,z)."""
        return cls(pose_matrix(sample["ego2global_translation"], sample["ego2global_rotation"]))

    @property
    def xy(self) -> np.ndarray:
        """Global position (2,) [m]."""
        return self.ego2global[:2, 3].copy()

    @property
    def yaw(self) -> float:
        """Global heading [rad] of the ego x axis."""
        return float(np.arctan2(self.ego2global[1, 0], self.ego2global[0, 0]))

    def se2(self) -> np.ndarray:
        """The pose projected on the ground plane: (3, 3) SE(2) T_global_ego."""
        return se3_to_se2(self.ego2global)

    def relative_to(self, other: EgoPose) -> np.ndarray:
        """T_other_self (4, 4): maps points in this ego frame into ``other``'s ego frame."""
        return relative_pose(self.ego2global, other.ego2global)


def relative_pose(src2global: np.ndarray, dst2global: np.ndarray) -> np.ndarray:
    """T_dst_src = inv(T_global_dst) @ T_global_src, (..., 4, 4)."""
    return invert_se3(np.asarray(dst2global)) @ np.asarray(src2global)


def lidar_to_ego(points_lidar: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """Points (..., 3) [m] from the lidar frame to the ego frame."""
    return transform_points(lidar2ego, points_lidar)


def ego_to_lidar(points_ego: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """Points (..., 3) [m] from the ego frame to the lidar frame."""
    return transform_points(invert_se3(lidar2ego), points_ego)


def lidar_xy_to_ego_xy(xy_lidar: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """Ground-plane points (..., 2) [m], lidar frame -> ego frame (z taken as the lidar's 0)."""
    xy_lidar = np.asarray(xy_lidar, dtype=np.float64)
    pts = np.concatenate([xy_lidar, np.zeros(xy_lidar.shape[:-1] + (1,))], axis=-1)
    return lidar_to_ego(pts, lidar2ego)[..., :2]


def ego_xy_to_lidar_xy(xy_ego: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """Ground-plane points (..., 2) [m], ego frame -> lidar frame (z of the lidar origin)."""
    xy_ego = np.asarray(xy_ego, dtype=np.float64)
    z = np.full(xy_ego.shape[:-1] + (1,), lidar2ego[2, 3])
    return ego_to_lidar(np.concatenate([xy_ego, z], axis=-1), lidar2ego)[..., :2]


def warp_points(
    points_src: np.ndarray, src2global: np.ndarray, dst2global: np.ndarray
) -> np.ndarray:
    """Points (..., 3) [m] from the ego frame of one sample to that of another (via global)."""
    return transform_points(relative_pose(src2global, dst2global), points_src)


def warp_occupancy(semantics: np.ndarray, T_src_dst: np.ndarray, fill: int = FREE) -> np.ndarray:
    """Resample an occupancy grid (X, Y, Z) from frame src into frame dst (nearest voxel).

    T_src_dst (4, 4) maps dst-frame points into the src frame (e.g. ``relative_pose(dst2global,
    src2global)``). Only the ground-plane part (x, y, yaw) is used, layers are kept; voxels
    whose source lies outside the grid get ``fill``.
    """
    out, _ = resample_occupancy(semantics, T_src_dst, fill, "warp_occupancy")
    return out


def resample_occupancy(semantics: np.ndarray, T_src_dst: np.ndarray, fill: int = FREE,
                       where: str = "resample_occupancy") -> tuple[np.ndarray, np.ndarray]:
    """:func:`warp_occupancy` and where it had a source: (X, Y) bool, True for the columns
    whose source column lies on the src grid (the rest hold ``fill``)."""
    _check(semantics, "semantics", GRID_SHAPE, None, where, finite=False)
    T_src_dst = np.asarray(T_src_dst, dtype=np.float64)
    if T_src_dst.shape != (4, 4) or not np.all(np.isfinite(T_src_dst)):
        raise DataError(f"{where}: T_src_dst must be a finite (4, 4) pose, got shape "
                        f"{T_src_dst.shape}")  # fmt: skip
    cx, cy = np.meshgrid(voxel_centers(0), voxel_centers(1), indexing="ij")  # (X, Y) dst
    c, s = T_src_dst[0, 0], T_src_dst[1, 0]
    yaw = np.arctan2(s, c)
    c, s = np.cos(yaw), np.sin(yaw)
    sx = c * cx - s * cy + T_src_dst[0, 3]
    sy = s * cx + c * cy + T_src_dst[1, 3]
    i = np.floor((sx - GRID_MIN[0]) / VOXEL_SIZE).astype(np.int64)
    j = np.floor((sy - GRID_MIN[1]) / VOXEL_SIZE).astype(np.int64)
    inside = (i >= 0) & (i < GRID_SHAPE[0]) & (j >= 0) & (j < GRID_SHAPE[1])
    out = np.full(semantics.shape, fill, dtype=semantics.dtype)
    out[inside] = semantics[i[inside], j[inside]]
    return out, inside


# --- containers -----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class OccupancySequence:
    """T Occ3D frames ``semantics`` uint8 (T, 200, 200, 16), class ids 0..17.

    Each frame is in ITS OWN ego frame (``frame="ego"``) unless warped; ``ego2global``
    (T, 4, 4) float64 gives each frame's pose, or None when unknown.
    """

    semantics: np.ndarray
    frame: str = "ego"
    ego2global: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check(self.semantics, "semantics", (None, *GRID_SHAPE), np.uint8, "OccupancySequence")
        _check_frame(self.frame, "OccupancySequence")
        if self.semantics.size and int(self.semantics.max()) > FREE:
            raise DataError(
                f"OccupancySequence: 'semantics' holds class id {int(self.semantics.max())}, "
                f"expected 0..{FREE}"
            )
        if self.ego2global is not None:
            _check(
                self.ego2global, "ego2global", (len(self), 4, 4), np.float64, "OccupancySequence"
            )

    def __len__(self) -> int:
        return int(self.semantics.shape[0])


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Waypoints ``xy`` float64 (T, 2) [m] at ``dt`` [s] spacing in ``frame``, cumulative positions.

    ``mask`` float32 (T,) is 1 where a waypoint is valid.
    """

    xy: np.ndarray
    frame: str = "lidar"
    dt: float = KEYFRAME_DT
    mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check(self.xy, "xy", (None, 2), np.float64, "Trajectory")
        _check_frame(self.frame, "Trajectory")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise DataError(f"Trajectory: dt must be a positive time step [s], got {self.dt}")
        if self.mask is not None:
            _check(self.mask, "mask", (len(self.xy),), np.float32, "Trajectory")

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @classmethod
    def from_displacements(cls, disp: np.ndarray, frame: str = "lidar", mask=None) -> Trajectory:
        """Cumulative waypoints from per-step displacements (T, 2) [m]."""
        xy = np.cumsum(np.asarray(disp, dtype=np.float64), axis=0)
        m = None if mask is None else np.asarray(mask, dtype=np.float32)
        return cls(xy, frame=frame, mask=m)

    def displacements(self) -> np.ndarray:
        """Per-step displacements (T, 2) [m] (the first from the origin)."""
        return np.diff(np.concatenate([np.zeros((1, 2)), self.xy]), axis=0)


@dataclass(frozen=True, eq=False)
class AgentSet:
    """N annotated agents of one sample in its LIDAR frame (x right, y forward, z up).

    boxes: float64 (N, 7) x, y, z (centre), w, l, h [m], yaw_s [rad] where
      yaw_s = -yaw_lidar - pi/2 (VAD's gt_boxes convention).
    lidarseg_type: int64 (N,) nuScenes lidarseg category index (human 2..8, vehicle 14..23).
    names: (N,) str mmdet3d names. valid: bool (N,) (lidar+radar points > 0).
    fut_trajs: float64 (N, 6, 2) per-step displacements [m]; fut_masks: float32 (N, 6);
    fut_yaw: float64 (N, 6) per-step yaw changes [rad] (lidar yaw convention).
    velocity: float64 (N, 2) [m/s] lidar frame (``gt_agent_lcf_feat[:, 3:5]``), or None.
    """

    boxes: np.ndarray
    lidarseg_type: np.ndarray
    names: np.ndarray
    valid: np.ndarray
    fut_trajs: np.ndarray
    fut_masks: np.ndarray
    fut_yaw: np.ndarray
    velocity: np.ndarray | None = None  # float64 (N, 2) [m/s] lidar frame, or None

    def __post_init__(self) -> None:
        w = "AgentSet"
        _check(self.boxes, "boxes", (None, 7), np.float64, w)
        n = len(self.boxes)
        _check(self.lidarseg_type, "lidarseg_type", (n,), np.int64, w)
        _check(self.names, "names", (n,), None, w, finite=False)
        _check(self.valid, "valid", (n,), np.bool_, w)
        _check(self.fut_trajs, "fut_trajs", (n, NUM_FUTURE, 2), np.float64, w)
        _check(self.fut_masks, "fut_masks", (n, NUM_FUTURE), np.float32, w)
        _check(self.fut_yaw, "fut_yaw", (n, NUM_FUTURE), np.float64, w)
        if self.velocity is not None:
            _check(self.velocity, "velocity", (n, 2), np.float64, w)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @classmethod
    def from_info(cls, sample: dict) -> AgentSet:
        """From an info sample's gt_* keys (type from ``gt_agent_lcf_feat[:, 8]``)."""
        boxes = np.asarray(sample["gt_boxes"], dtype=np.float64).reshape(-1, 7)
        n = len(boxes)
        fut = np.asarray(sample["gt_agent_fut_trajs"], dtype=np.float64).reshape(n, NUM_FUTURE, 2)
        feat = np.asarray(sample["gt_agent_lcf_feat"], dtype=np.float64).reshape(n, 9)
        return cls(
            boxes=boxes,
            lidarseg_type=np.rint(feat[:, 8]).astype(np.int64),
            names=np.asarray(sample["gt_names"]).astype(str).reshape(n),
            valid=np.asarray(sample["valid_flag"], dtype=bool).reshape(n),
            fut_trajs=fut,
            fut_masks=np.asarray(sample["gt_agent_fut_masks"], dtype=np.float32).reshape(n, -1),
            fut_yaw=np.asarray(sample["gt_agent_fut_yaw"], dtype=np.float64).reshape(n, -1),
            velocity=np.ascontiguousarray(feat[:, 3:5]),
        )

    @property
    def yaw_lidar(self) -> np.ndarray:
        """Heading [rad] of each box in the lidar frame: -yaw_s - pi/2."""
        return _yaw_lidar(self.boxes)

    def future_centers(self) -> np.ndarray:
        """(N, 6, 2) box-centre xy [m] at each future step: centre + cumsum of displacements."""
        return self.boxes[:, None, :2] + np.cumsum(self.fut_trajs, axis=1)

    def future_yaw_lidar(self) -> np.ndarray:
        """(N, 6) heading [rad] at each future step: yaw_lidar + cumsum of yaw changes."""
        return self.yaw_lidar[:, None] + np.cumsum(self.fut_yaw, axis=1)

    def obstacle_mask(self) -> np.ndarray:
        """bool (N,): vehicle (lidarseg 14..23) or human (2..8) agents, as the metric counts."""
        return _obstacle_types(self.lidarseg_type)

    def tracked(self) -> TrackedObjects:
        """The current state only (what a perception stack reports; no futures). Agents
        without a velocity (``velocity`` None) are reported at rest."""
        vel = np.zeros((len(self), 2)) if self.velocity is None else self.velocity
        return TrackedObjects(self.boxes.copy(), np.asarray(vel, dtype=np.float64).copy(),
                              self.lidarseg_type.copy())  # fmt: skip


def _yaw_lidar(boxes: np.ndarray) -> np.ndarray:
    return -boxes[:, 6] - np.pi / 2


def _obstacle_types(t: np.ndarray) -> np.ndarray:
    human = (t >= LIDARSEG_HUMAN.start) & (t < LIDARSEG_HUMAN.stop)
    vehicle = (t >= LIDARSEG_VEHICLE.start) & (t < LIDARSEG_VEHICLE.stop)
    return human | vehicle


@dataclass(frozen=True)
class TrackedObjects:
    """The road users a perception stack reports at the current frame, in its LIDAR frame:
    the state now, never the future (the input of object-based planners, e.g. a
    PDM-style rule planner).

    boxes: float64 (N, 7) x, y, z (centre), w, l, h [m], yaw_s [rad] (AgentSet's convention).
    velocity: float64 (N, 2) [m/s] lidar frame.
    lidarseg_type: int64 (N,) nuScenes lidarseg category index.
    """

    boxes: np.ndarray
    velocity: np.ndarray
    lidarseg_type: np.ndarray

    def __post_init__(self) -> None:
        w = "TrackedObjects"
        _check(self.boxes, "boxes", (None, 7), np.float64, w)
        n = len(self.boxes)
        _check(self.velocity, "velocity", (n, 2), np.float64, w)
        _check(self.lidarseg_type, "lidarseg_type", (n,), np.int64, w)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def yaw_lidar(self) -> np.ndarray:
        """Heading [rad] of each box in the lidar frame: -yaw_s - pi/2."""
        return _yaw_lidar(self.boxes)

    def obstacle_mask(self) -> np.ndarray:
        """bool (N,): vehicle or human objects (the metric's obstacles)."""
        return _obstacle_types(self.lidarseg_type)
