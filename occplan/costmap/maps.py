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
  grid-aligned edges, within half a cell diagonal otherwise).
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

from dataclasses import dataclass, field, fields

import numpy as np

from occplan.costmap.config import DEFAULT_SDF_CLIP, TIME_RULES
from occplan.costmap.distance import grid_gradient, signed_distance
from occplan.costmap.kernels import nonfinite_count, signed_field_errors
from occplan.errors import DataError


@dataclass(frozen=True, eq=False)  # arrays: compare fields explicitly, hash by identity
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
        times = _map_times(self.times, "CostMaps.times")
        k = times.shape[0]
        obstacle = _as_array(self.obstacle, "CostMaps.obstacle", bool, ndim=3)
        if obstacle.shape[0] != k or min(obstacle.shape[1:]) < 2:
            raise DataError(
                f"CostMaps.obstacle: shape {obstacle.shape}, expected (K, H, W) with K = {k} "
                "(len(times)) and H, W >= 2"
            )
        khw = obstacle.shape
        drivable = _as_array(self.drivable, "CostMaps.drivable", bool, shape=khw)
        sdf = _as_array(self.sdf, "CostMaps.sdf", np.float32, shape=khw)
        grad = _as_array(self.grad, "CostMaps.grad", np.float32, shape=khw + (2,))
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise DataError(
                f"CostMaps.resolution: must be a finite number > 0, got {self.resolution}"
            )
        if not (np.isfinite(self.sdf_clip) and self.sdf_clip > 0):
            raise DataError(f"CostMaps.sdf_clip: must be a finite number > 0, got {self.sdf_clip}")
        origin = tuple(float(v) for v in self.origin)
        if len(origin) != 2 or not np.all(np.isfinite(origin)):
            raise DataError(f"CostMaps.origin: expected finite (x_min, y_min), got {self.origin}")
        if self.time_rule not in TIME_RULES:
            raise DataError(f"CostMaps.time_rule: {self.time_rule!r} not in {TIME_RULES}")
        _check_field(sdf, obstacle, self.sdf_clip, "sdf", "obstacle")
        if self.offroad_dist is None:
            if self.offroad_grad is not None:
                raise DataError("CostMaps: offroad_grad given without offroad_dist")
            dist = signed_distance(drivable, self.resolution, self.sdf_clip)
            ograd = grid_gradient(dist, self.resolution)
        else:
            dist = _as_array(self.offroad_dist, "CostMaps.offroad_dist", np.float32, shape=khw)
            _check_field(dist, drivable, self.sdf_clip, "offroad_dist", "drivable")
            if self.offroad_grad is None:
                ograd = grid_gradient(dist, self.resolution)
            else:
                ograd = _as_array(
                    self.offroad_grad, "CostMaps.offroad_grad", np.float32, shape=khw + (2,)
                )
        set_ = object.__setattr__
        for name, value in (
            ("times", times), ("obstacle", obstacle), ("drivable", drivable), ("sdf", sdf),
            ("grad", grad), ("origin", origin), ("resolution", float(self.resolution)),
            ("sdf_clip", float(self.sdf_clip)), ("offroad_dist", dist), ("offroad_grad", ograd),
        ):  # fmt: skip
            set_(self, name, value)

    # --- construction --------------------------------------------------------------

    @classmethod
    def _built(cls, **values) -> CostMaps:
        """A CostMaps from every field, without the checks of ``__post_init__``: only for
        :func:`occplan.costmap.build_costmaps`, whose outputs meet them by construction
        (float32 fields from a table of finite values within +-sdf_clip, negative exactly
        on their masks; gradients of them; validated times, config values). The checks
        would re-read the 5.8 MB of six steps' maps (~2 ms per build); the tests check
        that the validating constructor accepts every build."""
        maps = object.__new__(cls)
        for f in fields(cls):
            object.__setattr__(maps, f.name, values[f.name])
        return maps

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

        Applies ``time_rule`` on the grid (the union is the pointwise minimum of the
        grids; :meth:`lookup` takes the minimum of the two interpolated values, which
        differs from interpolating this grid only within cells where the two maps
        cross), for example to fit one smooth interpolant per MPC step.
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


# --- validation helpers ---------------------------------------------------------------


def _check_field(dist: np.ndarray, region: np.ndarray, clip: float, name: str, rname: str):
    """A finite signed distance field must be < 0 exactly on its region and within +-clip
    (one compiled pass: :func:`occplan.costmap.kernels.signed_field_errors`)."""
    dist_flat = np.ascontiguousarray(dist).reshape(-1)
    region_flat = np.ascontiguousarray(region).reshape(-1).view(np.uint8)
    sign, beyond = signed_field_errors(dist_flat, region_flat, np.float32(clip * (1 + 1e-6)))
    if sign:
        raise DataError(
            f"CostMaps.{name}: sign disagrees with the {rname} mask ({name} < 0 <=> {rname}) "
            f"in {sign} cells"
        )
    if beyond:
        worst = float(np.abs(dist).max())
        raise DataError(f"CostMaps.{name}: |value| reaches {worst:.3f} m > sdf_clip {clip} m")


def _map_times(times, name: str, k: int | None = None) -> np.ndarray:
    """Map times (K,) float64 [s]: finite, at least one (``k`` if given), strictly increasing."""
    times = _as_array(times, name, np.float64, ndim=1, shape=None if k is None else (k,))
    if times.shape[0] == 0:
        raise DataError(f"{name}: need at least one map, got K = 0")
    if times.shape[0] > 1 and not np.all(np.diff(times) > 0):
        raise DataError(f"{name}: must be strictly increasing, got {times.tolist()}")
    return times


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
    if value.dtype.kind == "f" and value.size and _nonfinite(value):
        raise DataError(f"{name}: holds NaN or inf")
    return value


_EXPONENT_BITS = {
    np.dtype(np.float32): (np.uint32, np.uint32(0x7F800000)),
    np.dtype(np.float64): (np.uint64, np.uint64(0x7FF0000000000000)),
}


def _nonfinite(value: np.ndarray) -> bool:
    """Whether a float array holds inf or NaN: one compiled pass over its bits for float32
    / float64 (:func:`occplan.costmap.kernels.nonfinite_count`), numpy otherwise."""
    bits = _EXPONENT_BITS.get(value.dtype)
    if bits is None:
        return not bool(np.isfinite(value).all())
    word, exponent = bits
    return nonfinite_count(np.ascontiguousarray(value).reshape(-1).view(word), exponent) > 0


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
