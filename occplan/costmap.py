"""Occupancy cost maps for the MPC: per forecast step obstacle / drivable BEV masks,
a signed distance field (SDF) and its gradient, all in the planning frame.

Frames and grids
----------------
* **Planning frame**: the ego frame of the current sample (x forward, y left,
  origin at the rear axle). Every map of a :class:`CostMaps` is in this frame.
* **Ego frame of step k**: the frame a forecast (or GT) occupancy frame k is
  expressed in. ``poses[k] = T_plan_ego_k`` maps points of that frame into the
  planning frame; only its ground-plane part (x, y, yaw) is used.
* **BEV grid**: ``(H, W)`` cells of ``resolution`` metres; axis 0 is x (forward),
  axis 1 is y (left); cell ``(i, j)`` has its lower corner at
  ``origin + resolution * (i, j)`` and its centre half a cell further. The
  default grid is the Occ3D one (200 x 200 cells of 0.4 m over [-40, 40] m).

Values
------
* ``sdf`` [m]: signed distance to the obstacle region (the union of obstacle
  cells as squares), > 0 in free space, < 0 inside, saturated at +-``sdf_clip``.
  On the grid it is computed from the exact Euclidean distance between cell
  centres, shifted by half a cell, so that the bilinear interpolant crosses zero
  on the cell boundary between an obstacle cell and a free one (exact for
  grid-aligned edges, within half a cell otherwise).
* ``grad`` [1]: d sdf / d(x, y) by central differences on the grid (one-sided at
  the border); about unit length within ``sdf_clip`` of an obstacle, zero where
  the SDF is saturated.
* ``offroad_dist`` [m]: the same construction for the drivable region with the
  sign flipped: > 0 outside the drivable area (how far off-road), < 0 on it.

Time
----
``times[k]`` [s] is the time of map k after the current frame (0.5 .. 3.0 s for
the six OccWorld forecast steps). A query at time t uses, by ``time_rule``:

* ``"nearest"``: the map whose time is nearest to t (ties go to the earlier map);
* ``"union"``: the conservative union of the two maps whose times bracket t
  (the SDF is the pointwise minimum of theirs, which is the exact distance to
  the union of the two obstacle sets outside both); at t equal to a map time,
  that map alone.

Before ``times[0]`` (and after ``times[-1]``) the first (last) map is used. To
make the current frame part of the maps, pass it as step 0 with the identity
pose and ``times[0] = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from occplan.constants import (
    DRIVEABLE_SURFACE,
    GRID_MIN,
    GRID_SHAPE,
    KEYFRAME_DT,
    NUM_CLASSES,
    TRUCK,
    VOXEL_SIZE,
)
from occplan.errors import ConfigError, DataError

TimeRule = Literal["nearest", "union"]
TIME_RULES: tuple[str, ...] = ("nearest", "union")

DEFAULT_OBSTACLE_CLASSES: tuple[int, ...] = tuple(range(TRUCK + 1))  # 0 others .. 10 truck
DEFAULT_DRIVABLE_CLASSES: tuple[int, ...] = (DRIVEABLE_SURFACE,)
DEFAULT_SDF_CLIP = 3.0  # [m]
RIGID_TOL = 1e-4  # tolerance on R^T R = I, det R = 1 and the last row (0, 0, 0, 1) of a pose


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
    """Class ids (0..16) whose presence anywhere in a column makes the cell drivable."""
    z_min: float = GRID_MIN[2]
    """[m] ego frame: lowest voxel centre counted for obstacles (default: grid bottom)."""
    z_max: float = 2.0
    """[m] ego frame: highest voxel centre counted for obstacles. Default 2.0 m keeps
    voxel layers 0..7 (tops up to 2.2 m): the Zoe is 1.56 m tall and the ground
    lies at z in about [-0.6, 0.2] m, so overhanging canopy and signs are ignored."""
    resolution: float = VOXEL_SIZE
    """[m] edge of an output BEV cell."""
    x_range: tuple[float, float] = (GRID_MIN[0], -GRID_MIN[0])
    """[m] planning frame x extent (min, max) of the output maps."""
    y_range: tuple[float, float] = (GRID_MIN[1], -GRID_MIN[1])
    """[m] planning frame y extent (min, max) of the output maps."""
    time_rule: TimeRule = "nearest"
    """How a query time between two map times picks maps (module docstring)."""
    sdf_clip: float = DEFAULT_SDF_CLIP
    """[m] the SDF (and the off-road distance) saturate at +-sdf_clip; beyond it the
    gradient is zero. Keeps splines well conditioned and bounds the EDT work."""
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
            if not hi > lo or abs(n - round(n)) > 1e-6:
                raise ConfigError(
                    f"CostMapConfig.{name}: ({lo}, {hi}) must be increasing and a whole number "
                    f"of cells of resolution {self.resolution}"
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


@dataclass(frozen=True)
class CostMaps:
    """K cost maps in the planning frame (module docstring for frames, values, time).

    Validated on construction. ``offroad_dist`` / ``offroad_grad`` may be left out:
    they are then computed from ``drivable``. Use :meth:`from_masks` to build one
    from masks alone.
    """

    times: np.ndarray
    """(K,) float64 [s] time of each map after the current frame, strictly increasing."""
    obstacle: np.ndarray
    """(K, H, W) bool, planning frame, axis 0 = x forward, axis 1 = y left."""
    drivable: np.ndarray
    """(K, H, W) bool."""
    sdf: np.ndarray
    """(K, H, W) float32 [m] signed distance to the obstacle region, > 0 in free space."""
    grad: np.ndarray
    """(K, H, W, 2) float32 [1] d sdf / d(x, y)."""
    origin: tuple[float, float]
    """(x_min, y_min) [m] of cell (0, 0)'s lower corner."""
    resolution: float
    """[m] cell edge."""
    time_rule: str = "nearest"
    """"nearest" or "union" (module docstring)."""
    sdf_clip: float = DEFAULT_SDF_CLIP
    """[m] saturation of sdf / offroad_dist; the value of sdf outside the map."""
    offroad_dist: np.ndarray | None = field(default=None, repr=False)
    """(K, H, W) float32 [m] signed distance to the drivable region, > 0 off-road."""
    offroad_grad: np.ndarray | None = field(default=None, repr=False)
    """(K, H, W, 2) float32 [1] d offroad_dist / d(x, y)."""

    def __post_init__(self):
        times = _as_array(self.times, "times", np.float64, ndim=1)
        k = times.shape[0]
        if k == 0:
            raise DataError("CostMaps.times: need at least one map, got K = 0")
        if k > 1 and not np.all(np.diff(times) > 0):
            raise DataError(f"CostMaps.times: must be strictly increasing, got {times.tolist()}")
        obstacle = _as_array(self.obstacle, "obstacle", bool, ndim=3)
        if obstacle.shape[0] != k:
            raise DataError(f"CostMaps.obstacle: shape {obstacle.shape}, expected K = {k} maps")
        kh_w = obstacle.shape
        drivable = _as_array(self.drivable, "drivable", bool, shape=kh_w)
        sdf = _as_array(self.sdf, "sdf", np.float32, shape=kh_w)
        grad = _as_array(self.grad, "grad", np.float32, shape=kh_w + (2,))
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise DataError(f"CostMaps.resolution: must be > 0, got {self.resolution}")
        if not (np.isfinite(self.sdf_clip) and self.sdf_clip > 0):
            raise DataError(f"CostMaps.sdf_clip: must be > 0, got {self.sdf_clip}")
        origin = tuple(float(v) for v in self.origin)
        if len(origin) != 2 or not np.all(np.isfinite(origin)):
            raise DataError(f"CostMaps.origin: expected finite (x_min, y_min), got {self.origin}")
        if self.time_rule not in TIME_RULES:
            raise DataError(f"CostMaps.time_rule: {self.time_rule!r} not in {TIME_RULES}")
        # Sign consistency: the SDF must be negative exactly on obstacle cells.
        if np.any((sdf < 0) != obstacle):
            raise DataError(
                "CostMaps.sdf: sign disagrees with the obstacle mask (sdf < 0 <=> obstacle)"
            )
        if self.offroad_dist is None:
            if self.offroad_grad is not None:
                raise DataError("CostMaps: offroad_grad given without offroad_dist")
            dist = signed_distance(drivable, self.resolution, self.sdf_clip)
            ograd = grid_gradient(dist, self.resolution)
        else:
            dist = _as_array(self.offroad_dist, "offroad_dist", np.float32, shape=kh_w)
            if self.offroad_grad is None:
                ograd = grid_gradient(dist, self.resolution)
            else:
                ograd = _as_array(self.offroad_grad, "offroad_grad", np.float32, shape=kh_w + (2,))
        set_ = object.__setattr__
        for name, value in (
            ("times", times), ("obstacle", obstacle), ("drivable", drivable), ("sdf", sdf),
            ("grad", grad), ("origin", origin), ("resolution", float(self.resolution)),
            ("sdf_clip", float(self.sdf_clip)), ("offroad_dist", dist), ("offroad_grad", ograd),
        ):  # fmt: skip
            set_(self, name, value)

    # --- construction --------------------------------------------------------------

    @classmethod
    def from_masks(
        cls,
        times: np.ndarray,
        obstacle: np.ndarray,
        drivable: np.ndarray,
        origin: tuple[float, float],
        resolution: float,
        time_rule: str = "nearest",
        sdf_clip: float = DEFAULT_SDF_CLIP,
    ) -> CostMaps:
        """Cost maps from (K, H, W) bool obstacle / drivable masks in the planning frame."""
        obstacle = _as_array(obstacle, "obstacle", bool, ndim=3)
        sdf = signed_distance(obstacle, resolution, sdf_clip)
        return cls(
            times=times, obstacle=obstacle, drivable=drivable, sdf=sdf,
            grad=grid_gradient(sdf, resolution), origin=origin, resolution=resolution,
            time_rule=time_rule, sdf_clip=sdf_clip,
        )  # fmt: skip

    # --- geometry ------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int, int]:
        """(K, H, W)."""
        return self.obstacle.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) [m] of the maps, planning frame."""
        _, h, w = self.shape
        x0, y0 = self.origin
        return (x0, x0 + h * self.resolution, y0, y0 + w * self.resolution)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell centres [m]: x (H,) along axis 0 and y (W,) along axis 1, planning frame."""
        _, h, w = self.shape
        x = self.origin[0] + self.resolution * (np.arange(h) + 0.5)
        y = self.origin[1] + self.resolution * (np.arange(w) + 0.5)
        return x, y

    # --- time ----------------------------------------------------------------------

    def frame_indices(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map indices (k0, k1), each (M,) int, that ``time_rule`` uses at times t (M,) [s].

        "nearest" gives k0 == k1; "union" gives the bracketing pair (equal at a map
        time and outside [times[0], times[-1]]).
        """
        t = _query_times(t)
        k = len(self.times)
        if self.time_rule == "nearest":
            mid = 0.5 * (self.times[1:] + self.times[:-1])
            idx = np.searchsorted(mid, t, side="left")
            return idx, idx
        hi = np.clip(np.searchsorted(self.times, t, side="left"), 0, k - 1)
        exact_or_before = self.times[hi] <= t
        lo = np.where(exact_or_before, hi, np.maximum(hi - 1, 0))
        return lo, hi

    def maps_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whole-grid SDF (M, H, W) float32 [m] and gradient (M, H, W, 2) at times t (M,) [s].

        Applies ``time_rule`` on the grid (the union is the pointwise minimum), for
        example to fit one smooth interpolant per MPC step.
        """
        k0, k1 = self.frame_indices(t)
        s0, s1 = self.sdf[k0], self.sdf[k1]
        take1 = s1 < s0
        sdf = np.where(take1, s1, s0)
        grad = np.where(take1[..., None], self.grad[k1], self.grad[k0])
        return sdf, grad

    # --- lookups -------------------------------------------------------------------

    def lookup(self, t: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear SDF (M,) float64 [m] and gradient (M, 2) [1] at times t (M,) [s] (or one
        scalar time for all points) and points xy (M, 2) [m], planning frame.

        The gradient is the bilinear interpolation of ``grad`` (continuous, unlike
        the derivative of the bilinear SDF). Points outside the map extent get the
        free value ``+sdf_clip`` and a zero gradient; points between the border and
        the outermost cell centres take the border cells' values.
        """
        t, xy = _query(t, xy)
        k0, k1 = self.frame_indices(t)
        s0, g0, inside = self._bilinear(self.sdf, self.grad, k0, xy)
        if self.time_rule == "union":
            s1, g1, _ = self._bilinear(self.sdf, self.grad, k1, xy)
            take1 = s1 < s0
            s0 = np.where(take1, s1, s0)
            g0 = np.where(take1[:, None], g1, g0)
        s0 = np.where(inside, s0, self.sdf_clip)
        g0 = np.where(inside[:, None], g0, 0.0)
        return s0, g0

    def offroad_lookup(self, t: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear off-road distance (M,) float64 [m] (> 0 off the drivable area, < 0 on
        it, within +-sdf_clip) and its gradient (M, 2) at times t (M,) [s] and points
        xy (M, 2) [m], planning frame.

        Time rule as for :meth:`lookup` ("union" takes the larger off-road distance,
        the conservative choice). Outside the map the border values extend outward
        (the road is assumed to continue), so the distance stays continuous.
        """
        t, xy = _query(t, xy)
        k0, k1 = self.frame_indices(t)
        d0, g0, _ = self._bilinear(self.offroad_dist, self.offroad_grad, k0, xy)
        if self.time_rule == "union":
            d1, g1, _ = self._bilinear(self.offroad_dist, self.offroad_grad, k1, xy)
            take1 = d1 > d0
            d0 = np.where(take1, d1, d0)
            g0 = np.where(take1[:, None], g1, g0)
        return d0, g0

    def offroad(self, t: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Smooth off-road distance (M,) float64 [m], > 0 off the drivable area (see
        :meth:`offroad_lookup`); ``np.maximum(offroad(t, xy), 0)`` is a penalty."""
        return self.offroad_lookup(t, xy)[0]

    def _bilinear(self, values, grads, k, xy):
        """Bilinear values (M,) and gradients (M, 2) of maps ``k`` (M,) at xy (M, 2);
        also whether each point is inside the map extent (M,) bool."""
        _, h, w = self.shape
        u = (xy[:, 0] - self.origin[0]) / self.resolution - 0.5  # continuous cell-centre index
        v = (xy[:, 1] - self.origin[1]) / self.resolution - 0.5
        inside = (u >= -0.5) & (u <= h - 0.5) & (v >= -0.5) & (v <= w - 0.5)
        u = np.clip(u, 0.0, h - 1.0)
        v = np.clip(v, 0.0, w - 1.0)
        i0 = np.minimum(np.floor(u).astype(np.intp), max(h - 2, 0))
        j0 = np.minimum(np.floor(v).astype(np.intp), max(w - 2, 0))
        i1 = np.minimum(i0 + 1, h - 1)
        j1 = np.minimum(j0 + 1, w - 1)
        fu = (u - i0)[:, None]
        fv = (v - j0)[:, None]
        # Stack value and gradient so that one gather per corner serves both.
        corners = []
        for ii, jj in ((i0, j0), (i0, j1), (i1, j0), (i1, j1)):
            corners.append(np.concatenate([values[k, ii, jj][:, None], grads[k, ii, jj]], axis=1))
        c00, c01, c10, c11 = (c.astype(np.float64) for c in corners)
        out = (c00 * (1 - fv) + c01 * fv) * (1 - fu) + (c10 * (1 - fv) + c11 * fv) * fu
        return out[:, 0], out[:, 1:], inside


# --- grid math ----------------------------------------------------------------------


def signed_distance(mask: np.ndarray, resolution: float, clip: float) -> np.ndarray:
    """Signed distance [m] to the True region of masks (..., H, W) bool, > 0 outside it.

    Cell-centre Euclidean distances shifted by half a cell (module docstring),
    saturated at +-clip. A map without True cells is +clip everywhere; one
    without False cells is -clip everywhere. Returns float32 of the mask's shape.
    """
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    flat = mask.reshape((-1,) + mask.shape[-2:])
    out = np.empty(flat.shape, dtype=np.float32)
    for n, m in enumerate(flat):
        if not m.any():
            out[n] = clip
            continue
        if m.all():
            out[n] = -clip
            continue
        d_out = ndimage.distance_transform_edt(~m)
        d_in = ndimage.distance_transform_edt(m)
        out[n] = resolution * (d_out - d_in + np.where(m, 0.5, -0.5))
    np.clip(out, -clip, clip, out=out)
    return out.reshape(mask.shape)


def grid_gradient(field_: np.ndarray, resolution: float) -> np.ndarray:
    """d field / d(x, y) of grids (..., H, W) [m] on cells of ``resolution`` [m]:
    central differences inside, one-sided at the border. Returns (..., H, W, 2) float32."""
    gx, gy = np.gradient(np.asarray(field_, dtype=np.float32), resolution, axis=(-2, -1))
    return np.stack([gx, gy], axis=-1).astype(np.float32, copy=False)


# --- building from occupancy ----------------------------------------------------------


def build_costmaps(
    occ: np.ndarray,
    poses: np.ndarray,
    config: CostMapConfig,
    times: np.ndarray | None = None,
) -> CostMaps:
    """Cost maps in the planning frame from K occupancy frames.

    Args:
        occ: (K, X, Y, Z) uint8 class ids 0..17; frame k in its own ego frame, on the
            grid of ``config.source_grid_min`` / ``source_voxel_size`` (Occ3D).
        poses: (K, 4, 4) float64 rigid transforms ``T_plan_ego_k`` (ego frame of step k
            -> planning frame). Only x, y and yaw are used.
        config: class grouping, height band, output grid, time rule, SDF clip.
        times: (K,) [s] time of each frame after the current one; default
            0.5 s * (1 .. K).

    Warp: each output cell centre is mapped into frame k (inverse pose) and takes
    the BEV value of the source column it falls in (nearest neighbour); cells that
    fall outside the source grid are free and drivable (unknown is not penalised;
    the ego path stays near each frame's own origin, well inside its grid).
    """
    occ = _validate_occ(occ)
    k = occ.shape[0]
    poses = _validate_poses(poses, k)
    if times is None:
        times = KEYFRAME_DT * np.arange(1, k + 1)
    times = _as_array(times, "times", np.float64, shape=(k,))
    obstacle_src, drivable_src = bev_masks(occ, config)
    obstacle, drivable = warp_bev(obstacle_src, drivable_src, poses, config)
    return CostMaps.from_masks(
        times, obstacle, drivable, config.origin, config.resolution, config.time_rule,
        config.sdf_clip,
    )  # fmt: skip


def bev_masks(occ: np.ndarray, config: CostMapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle and drivable BEV masks (K, X, Y) bool of occupancy (K, X, Y, Z) uint8,
    each in its own ego frame: obstacle = any obstacle-class voxel whose centre lies in
    [z_min, z_max]; drivable = any drivable-class voxel in the column."""
    z_lo, z_hi = _z_slice(occ.shape[-1], config)
    lut = np.zeros(256, dtype=np.uint8)
    lut[list(config.obstacle_classes)] = 1
    obstacle = lut[occ[..., z_lo:z_hi]].any(axis=-1)
    lut[:] = 0
    lut[list(config.drivable_classes)] = 1
    drivable = lut[occ].any(axis=-1)
    return obstacle, drivable


def warp_bev(
    obstacle_src: np.ndarray,
    drivable_src: np.ndarray,
    poses: np.ndarray,
    config: CostMapConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour inverse warp of (K, X, Y) bool BEV masks, each in its ego frame
    k, into the planning-frame output grid (K, H, W) (see :func:`build_costmaps`)."""
    k, nx, ny = obstacle_src.shape
    h, w = config.shape
    x = config.x_range[0] + config.resolution * (np.arange(h) + 0.5)  # (H,) planning frame
    y = config.y_range[0] + config.resolution * (np.arange(w) + 0.5)  # (W,)
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])  # (K,)
    c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    dx = x[None, :, None] - poses[:, 0, 3][:, None, None]  # (K, H, 1)
    dy = y[None, None, :] - poses[:, 1, 3][:, None, None]  # (K, 1, W)
    # p_ego_k = R_k^T (p_plan - t_k)
    xk = c * dx + s * dy  # (K, H, W)
    yk = -s * dx + c * dy
    ix = np.floor((xk - config.source_grid_min[0]) / config.source_voxel_size).astype(np.intp)
    iy = np.floor((yk - config.source_grid_min[1]) / config.source_voxel_size).astype(np.intp)
    valid = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    flat = (
        np.arange(k)[:, None, None] * (nx * ny)
        + np.clip(ix, 0, nx - 1) * ny
        + np.clip(iy, 0, ny - 1)
    )
    obstacle = obstacle_src.reshape(-1)[flat] & valid
    drivable = drivable_src.reshape(-1)[flat] | ~valid
    return obstacle, drivable


# --- validation helpers ---------------------------------------------------------------


def _z_slice(nz: int, config: CostMapConfig) -> tuple[int, int]:
    """[lo, hi) of the voxel layers whose centres lie in [z_min, z_max]."""
    centers = config.source_grid_min[2] + config.source_voxel_size * (np.arange(nz) + 0.5)
    sel = np.flatnonzero((centers >= config.z_min - 1e-9) & (centers <= config.z_max + 1e-9))
    if sel.size == 0:
        raise ConfigError(
            f"CostMapConfig: height band [{config.z_min}, {config.z_max}] m holds no voxel "
            f"centre of the {nz}-layer source grid"
        )
    return int(sel[0]), int(sel[-1]) + 1


def _validate_occ(occ) -> np.ndarray:
    if not isinstance(occ, np.ndarray):
        raise DataError(f"build_costmaps: occ must be a numpy array, got {type(occ).__name__}")
    if occ.dtype != np.uint8:
        raise DataError(f"build_costmaps: occ dtype {occ.dtype}, expected uint8 class ids")
    if occ.ndim != 4 or occ.shape[0] == 0:
        raise DataError(
            f"build_costmaps: occ shape {occ.shape}, expected (K, X, Y, Z), e.g. "
            f"(6, {GRID_SHAPE[0]}, {GRID_SHAPE[1]}, {GRID_SHAPE[2]})"
        )
    top = int(occ.max())
    if top >= NUM_CLASSES:
        raise DataError(f"build_costmaps: occ holds class id {top}, expected 0..{NUM_CLASSES - 1}")
    return occ


def _validate_poses(poses, k: int) -> np.ndarray:
    poses = _as_array(poses, "poses", np.float64, shape=(k, 4, 4))
    rot = poses[:, :3, :3]
    ortho = np.abs(np.einsum("kji,kjl->kil", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    last = np.abs(poses[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = np.flatnonzero((ortho > RIGID_TOL) | (np.abs(det - 1) > RIGID_TOL) | (last > RIGID_TOL))
    if bad.size:
        raise DataError(
            f"build_costmaps: poses[{bad.tolist()}] are not rigid transforms T_plan_ego_k "
            f"(need R^T R = I, det R = 1, last row 0 0 0 1 within {RIGID_TOL})"
        )
    return poses


def _as_array(value, name, dtype, ndim=None, shape=None) -> np.ndarray:
    """``value`` as an array of ``dtype`` with a given ndim / shape; finite if float."""
    if not isinstance(value, np.ndarray):
        value = np.asarray(value)
    if dtype is bool:
        if value.dtype != np.bool_:
            raise DataError(f"{name}: dtype {value.dtype}, expected bool")
    elif value.dtype.kind not in "fiu":
        raise DataError(f"{name}: dtype {value.dtype}, expected a real number array")
    if ndim is not None and value.ndim != ndim:
        raise DataError(f"{name}: shape {value.shape}, expected {ndim} dimensions")
    if shape is not None and value.shape != tuple(shape):
        raise DataError(f"{name}: shape {value.shape}, expected {tuple(shape)}")
    value = value.astype(dtype, copy=False)
    if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise DataError(f"{name}: holds NaN or inf")
    return value


def _query_times(t, m: int | None = None) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim == 0 and m is not None:
        t = np.full(m, float(t))
    if t.ndim != 1:
        raise DataError(f"cost map query: t shape {t.shape}, expected (M,)")
    if not np.all(np.isfinite(t)):
        raise DataError("cost map query: t holds NaN or inf")
    return t


def _query(t, xy) -> tuple[np.ndarray, np.ndarray]:
    xy = np.asarray(xy, dtype=np.float64)
    t = _query_times(t, xy.shape[0] if xy.ndim == 2 else None)
    if xy.shape != (t.shape[0], 2):
        raise DataError(f"cost map query: xy shape {xy.shape}, expected ({t.shape[0]}, 2)")
    if not np.all(np.isfinite(xy)):
        raise DataError("cost map query: xy holds NaN or inf")
    return t, xy
