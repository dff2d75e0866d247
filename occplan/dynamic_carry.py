"""Carry the moving objects the ego observed into the world model's forecast.

The shipped tokenizer keeps what is small or thin badly (pedestrians at about 46 %
IoU, bicycles and motorcycles barely: MODEL_CARD.md), so a pedestrian stepping in or
a car beside the ego can be missing from the decoded forecast although the ego saw
it in its last frames. What the ego saw moving is known to first order: its place now
and its displacement over the last history step. Each forecast frame k (at
t_k = 0.5 (k + 1) s) therefore also receives every observed moving object, moved at
its observed velocity, united with the decoded forecast:

1. **Objects.** The BEV columns of each moving class (:data:`MOVING_CLASS_GROUPS`:
   vehicles, pedestrians, two-wheelers) in the cost maps' height band, labelled into
   8-connected components per class (``scipy.ndimage.label``; a truck and the car
   behind it that touch stay two objects), in the current and in the previous history
   frame.
2. **Matching.** Both frames' components in the current ego frame (the previous
   frame's moved by T_now <- ego_prev, the forecast gate's pose from ``history_disp``
   and ``yaw_change``). A pair's displacement is its centroids' (per axis: where one
   touches the grid edge, that of the end inside the view, since the centroid of an
   object entering or leaving moves as the view cuts it, not as it drives). Pairs of
   one class are possible if the displacement is at most the group's plausible speed
   times 0.5 s plus ``match_margin`` (a pedestrian does not jump 5 m) and, for an
   elongated object, at most ``lateral_speed`` times 0.5 s plus the margin across its
   long axis (cars drive along their length: the one a lane over is another car); the
   matches are the unique assignment of least summed squared displacement
   (:func:`match_components`).
3. **Velocity.** A matched object moves at its centroid displacement / 0.5 s in the
   current ego frame (ground-fixed: the ego motion is taken out); below
   ``still_speed`` it is still (the warp's rounding moves a parked car's centroid by
   a cell). Unmatched current components stay where they are for ``unmatched_hold``
   seconds (something is there; where it goes is unknown).
4. **Placement.** Frame k receives the object's voxels (its class group's voxels of
   its columns, every height) moved by v t_k in the current ego frame, then into ego
   frame k by the pose T_now <- ego_k of the world model's own plan, as
   :mod:`occplan.static_world` places the static world: an inverse nearest-neighbour
   warp of the object's columns. Carried voxels take their class; every other voxel
   keeps the forecast's (the forecast's own version of the object stays too: the
   union is conservative).

Nothing is learned and the model is not run again. ``PlannerConfig.dynamic_carry``
switches it (docs/costmap.md, "Dynamic carry", has the rule's measurements); the
planner also keeps the carried cells through the forecast gate, whose speed bound is
for cells of unknown motion, while these move as observed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from occplan.constants import (
    BICYCLE,
    BUS,
    CAR,
    CONSTRUCTION_VEHICLE,
    FREE,
    GRID_MIN,
    GRID_SHAPE,
    KEYFRAME_DT,
    MOTORCYCLE,
    NUM_CLASSES,
    NUM_FUTURE,
    PEDESTRIAN,
    TRAILER,
    TRUCK,
    VOXEL_SIZE,
)
from occplan.errors import ConfigError, DataError

MOVING_CLASS_GROUPS: dict[str, tuple[int, ...]] = {
    "vehicle": (BUS, CAR, CONSTRUCTION_VEHICLE, TRAILER, TRUCK),
    "pedestrian": (PEDESTRIAN,),
    "two_wheeler": (BICYCLE, MOTORCYCLE),
}
"""The moving classes of nuScenes' taxonomy by group: components are labelled and matched
within a group, each with its own plausible speed."""

BEYOND_VIEW: tuple[str, ...] = ("forecast", "carried")
"""``DynamicCarryConfig.beyond_view`` values."""

_EIGHT = np.ones((3, 3), dtype=bool)  # 8-connectivity of ndimage.label
_ELONGATION = 2.0
"""A component whose long-axis variance is this many times its short one's has an axis
(a car's 4.5 x 1.9 m is about 5.6; a pedestrian's cell or two, none)."""


@dataclass(frozen=True)
class DynamicCarryConfig:
    """Which observed moving objects the forecast inherits, and how they move (module
    docstring)."""

    enabled: bool = False
    """Carry the observed moving objects into the ``forecast`` occupancy; False: the
    forecast as the world model (and the static carry) made it."""
    groups: tuple[str, ...] = ("vehicle", "pedestrian", "two_wheeler")
    """Class groups carried (keys of :data:`MOVING_CLASS_GROUPS`)."""
    vehicle_max_speed: float = 40.0
    """[m/s] fastest plausible vehicle (the vehicle model's speed range)."""
    pedestrian_max_speed: float = 4.0
    """[m/s] fastest plausible pedestrian (a run)."""
    two_wheeler_max_speed: float = 15.0
    """[m/s] fastest plausible bicycle / motorcycle in town."""
    lateral_speed: float = 2.0
    """[m/s] fastest motion across an elongated object's long axis (a lane change; a car
    does not drive sideways): the gate across the axis."""
    match_margin: float = 1.0
    """[m] slack on the matching gate: a centroid moves by up to a cell or two as the
    object's visible part changes."""
    still_speed: float = 0.5
    """[m/s] a matched object slower than this is still (0.25 m per step: under a cell)."""
    unmatched_hold: float = 3.0
    """[s] how long an unmatched current object is carried where it is (0: dropped;
    3: the whole forecast)."""
    beyond_view: str = "forecast"
    """Forecast obstacles where the cost maps reach past the current frame's observed
    +-40 m (``PlannerConfig.forecast_x_range`` beyond the grid): "forecast" (the model's
    and the carried ones) or "carried" (only the carried objects: the model's far field
    is a guess, what the ego saw driving into it is not)."""
    vacate_decel: float | None = None
    """[m/s^2] None: the forecast's own version of a carried object stays (the union).
    A number: in frame k the forecast's obstacles on the columns a matched moving object
    must have left by t_k, even braking this hard from its observed speed, and cannot
    reach at that speed either, are dropped (:func:`vacated_columns`): the world model
    can keep a fast car where it was (in closed loop on a highway the decoded traffic
    stood still in the ground frame, a wall across the ego's lane, while the carried cars
    drove on); docs/sim.md, "Phantoms of moving traffic"."""
    z_min: float = -1.0
    """[m] height band of the columns that define objects (ego frame; the cost maps')."""
    z_max: float = 2.0

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"DynamicCarryConfig.enabled: expected a bool, got "
                              f"{self.enabled!r}")  # fmt: skip
        bad = [g for g in self.groups if g not in MOVING_CLASS_GROUPS]
        if bad or not self.groups or len(set(self.groups)) != len(self.groups):
            raise ConfigError(f"DynamicCarryConfig.groups: expected distinct names of "
                              f"{sorted(MOVING_CLASS_GROUPS)}, got {list(self.groups)}")
        for name in ("vehicle_max_speed", "pedestrian_max_speed", "two_wheeler_max_speed",
                     "lateral_speed", "match_margin", "still_speed", "unmatched_hold"):  # fmt: skip
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) \
                    or v < 0:  # fmt: skip
                raise ConfigError(f"DynamicCarryConfig.{name}: expected a finite number >= 0, "
                                  f"got {v!r}")  # fmt: skip
        d = self.vacate_decel
        if d is not None and (isinstance(d, bool) or not isinstance(d, (int, float))
                              or not np.isfinite(d) or d <= 0):  # fmt: skip
            raise ConfigError(f"DynamicCarryConfig.vacate_decel: expected null or a finite "
                              f"number > 0, got {self.vacate_decel!r}")  # fmt: skip
        if self.beyond_view not in BEYOND_VIEW:
            raise ConfigError(f"DynamicCarryConfig.beyond_view: {self.beyond_view!r} is not one "
                              f"of {BEYOND_VIEW}")  # fmt: skip
        if not (np.isfinite(self.z_min) and np.isfinite(self.z_max) and self.z_min < self.z_max):
            raise ConfigError(f"DynamicCarryConfig: height band [{self.z_min}, {self.z_max}] m "
                              f"must be finite with z_min < z_max")  # fmt: skip
        if not band_layers(self):
            raise ConfigError(f"DynamicCarryConfig: height band [{self.z_min}, {self.z_max}] m "
                              f"holds no voxel centre")  # fmt: skip

    def max_speed(self, group: str) -> float:
        """[m/s] the matching gate's speed of class ``group``."""
        return float(getattr(self, f"{group}_max_speed"))


def band_layers(config: DynamicCarryConfig) -> tuple[int, int] | tuple[()]:
    """[lo, hi) of the voxel layers whose centres lie in the band (empty: none)."""
    centers = GRID_MIN[2] + VOXEL_SIZE * (np.arange(GRID_SHAPE[2]) + 0.5)
    sel = np.flatnonzero((centers >= config.z_min - 1e-9) & (centers <= config.z_max + 1e-9))
    return (int(sel[0]), int(sel[-1]) + 1) if sel.size else ()


@dataclass(frozen=True)
class CarriedObject:
    """One observed moving object: its voxels in the current frame and its velocity."""

    group: str
    """Class group (:data:`MOVING_CLASS_GROUPS`)."""
    cells: np.ndarray
    """(N, 2) int grid indices (i, j) of its BEV columns, current ego frame."""
    centroid: np.ndarray
    """(2,) [m] centroid of its columns, current ego frame (x forward, y left)."""
    velocity: np.ndarray
    """(2,) [m/s] current ego frame (ground-fixed); zero when still or unmatched."""
    matched: bool
    """Matched to a component of the previous frame (else carried still, for
    ``unmatched_hold``)."""


def _class_columns(occ: np.ndarray, classes: tuple[int, ...], band: tuple[int, int]
                   ) -> np.ndarray:  # fmt: skip
    """(X, Y) uint8: bit b set where the column holds class ``classes[b]`` (at most 8) in
    the layers ``band``."""
    lut = np.zeros(256, dtype=np.uint8)
    for b, c in enumerate(classes):
        lut[c] = np.uint8(1 << b)
    return np.bitwise_or.reduce(lut[occ[..., band[0]:band[1]]], axis=-1)


@dataclass(frozen=True)
class _Components:
    """The 8-connected BEV components 1..n of one class in one frame, described in the
    current ego frame [m]."""

    labels: np.ndarray  # (X, Y) int32, the frame's own grid
    centroid: np.ndarray  # (n, 2) [m]
    axis: np.ndarray  # (n, 2) unit long axis (zero: not elongated)
    lo: np.ndarray  # (n, 2) [m] smallest x, y of its cell centres
    hi: np.ndarray  # (n, 2) [m] largest
    edge_lo: np.ndarray  # (n, 2) bool: touches the grid's low x / y edge (own frame)
    edge_hi: np.ndarray  # (n, 2) bool: ... the high edge

    @property
    def n(self) -> int:
        return len(self.centroid)


def _components(mask: np.ndarray, pose: np.ndarray) -> _Components:
    """The components of ``mask`` (X, Y) bool, whose frame is ``pose`` (4, 4)
    T_ego_now <- ego_frame, described in the current ego frame."""
    labels, n = ndimage.label(mask, structure=_EIGHT)
    i, j = np.nonzero(labels)
    lab = labels[i, j] - 1
    xy = np.asarray(GRID_MIN[:2]) + VOXEL_SIZE * (np.stack([i, j], axis=1) + 0.5)
    xy = xy @ pose[:2, :2].T + pose[:2, 3]  # (N, 2) [m] current ego frame
    count = np.bincount(lab, minlength=n).astype(np.float64)
    centroid = np.stack([np.bincount(lab, weights=xy[:, a], minlength=n) / count
                         for a in range(2)], axis=1)  # fmt: skip
    dx, dy = (xy - centroid[lab]).T
    sxx = np.bincount(lab, weights=dx * dx, minlength=n) / count
    syy = np.bincount(lab, weights=dy * dy, minlength=n) / count
    sxy = np.bincount(lab, weights=dx * dy, minlength=n) / count
    half_gap = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy * sxy)
    big, small = 0.5 * (sxx + syy) + half_gap, 0.5 * (sxx + syy) - half_gap
    angle = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # of the long axis, from +x
    axis = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    axis[big < _ELONGATION * np.maximum(small, 1e-9)] = 0.0
    lo, hi = np.full((n, 2), np.inf), np.full((n, 2), -np.inf)
    np.minimum.at(lo, lab, xy)
    np.maximum.at(hi, lab, xy)
    edge_lo, edge_hi = np.zeros((n, 2), dtype=bool), np.zeros((n, 2), dtype=bool)
    for a, idx in enumerate((i, j)):
        edge_lo[np.unique(lab[idx == 0]), a] = True
        edge_hi[np.unique(lab[idx == mask.shape[a] - 1]), a] = True
    return _Components(labels, centroid, axis, lo, hi, edge_lo, edge_hi)


def displacements(now: _Components, prev: _Components) -> tuple[np.ndarray, np.ndarray]:
    """(n_now, n_prev, 2) [m] the displacement of each pair, current ego frame, and
    (n_now, n_prev) bool where it can be told. Per axis: the centroids' where neither
    component touches the grid edge on that axis; where one touches the high edge the
    smallest coordinates' (the end inside the view; the centroid moves as the object
    enters or leaves, not as it drives), at the low edge the largest coordinates'; where
    the pair touches both edges of an axis, nothing can be told."""
    hi = now.edge_hi[:, None] | prev.edge_hi[None]  # (n_now, n_prev, 2)
    lo = now.edge_lo[:, None] | prev.edge_lo[None]
    d = np.where(hi, now.lo[:, None] - prev.lo[None],
                 np.where(lo, now.hi[:, None] - prev.hi[None],
                          now.centroid[:, None] - prev.centroid[None]))  # fmt: skip
    return d, ~(hi & lo).any(-1)


def match_components(d: np.ndarray, axis_now: np.ndarray, gate: float, lateral_gate: float,
                     valid: np.ndarray | None = None) -> np.ndarray:
    """(n_now,) int: the previous component matched to each current one, -1 for none.

    d (n_now, n_prev, 2): [m] the pairs' displacements (:func:`displacements`), ``valid``
    (n_now, n_prev) bool where they can be told (None: all); axis_now (n_now, 2): each
    current component's unit long axis (zero: no axis). A pair is possible if the
    displacement is at most ``gate`` [m] and, for a component with an axis, its part
    across the axis at most ``lateral_gate`` [m] (a car drives along its length: one a
    lane over is another car). The matches minimise the summed squared displacement over
    all pairs at once (``linear_sum_assignment``, a component left unmatched costing
    ``gate`` squared), so one car cannot take its follower's predecessor because that
    lies nearer to it than its own."""
    n_now, n_prev = d.shape[:2]
    match = np.full(n_now, -1, dtype=np.int64)
    if n_now == 0 or n_prev == 0:
        return match
    cost = (d * d).sum(-1)
    across = np.abs(d[..., 0] * axis_now[:, None, 1] - d[..., 1] * axis_now[:, None, 0])
    possible = (cost <= gate * gate) & (across <= lateral_gate)
    if valid is not None:
        possible &= valid
    big = 4.0 * gate * gate + 1.0  # above any possible pair, or being unmatched
    full = np.full((n_now, n_prev + n_now), big)
    full[:, :n_prev] = np.where(possible, cost, big)
    full[np.arange(n_now), n_prev + np.arange(n_now)] = gate * gate  # unmatched
    rows, cols = linear_sum_assignment(full)
    ok = (cols < n_prev) & possible[rows, np.minimum(cols, n_prev - 1)]
    match[rows[ok]] = cols[ok]
    return match


def observed_objects(current_occ: np.ndarray, previous_occ: np.ndarray,
                     previous_pose: np.ndarray, config: DynamicCarryConfig
                     ) -> list[CarriedObject]:  # fmt: skip
    """The moving objects of ``current_occ`` (X, Y, Z) uint8 with their velocities from
    ``previous_occ`` (X, Y, Z), the history frame 0.5 s earlier, whose pose is
    ``previous_pose`` (4, 4) T_ego_now <- ego_prev (module docstring, steps 1-3).
    Components are labelled and matched per class (a truck and the car behind it that
    touch are two objects), gated by their group's speed."""
    current_occ, previous_occ = _check_frame(current_occ, "current_occ"), \
        _check_frame(previous_occ, "previous_occ")  # fmt: skip
    pose = np.asarray(previous_pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise DataError(f"observed_objects: previous_pose must be a finite (4, 4) "
                        f"T_ego_now <- ego_prev, got {pose.shape}")  # fmt: skip
    band = band_layers(config)
    groups = [(c, g) for g in config.groups for c in MOVING_CLASS_GROUPS[g]]  # <= 8 classes
    classes = tuple(c for c, _ in groups)
    col_now = _class_columns(current_occ, classes, band)
    col_prev = _class_columns(previous_occ, classes, band)
    objects = []
    for b, (_, group) in enumerate(groups):
        bit = np.uint8(1 << b)
        if not (col_now & bit).any():
            continue
        now = _components((col_now & bit).astype(bool), np.eye(4))
        prev = _components((col_prev & bit).astype(bool), pose)
        velocity = np.zeros((now.n, 2))
        matched = np.zeros(now.n, dtype=bool)
        if prev.n:
            d, valid = displacements(now, prev)
            gate = config.max_speed(group) * KEYFRAME_DT + config.match_margin
            lateral = config.lateral_speed * KEYFRAME_DT + config.match_margin
            match = match_components(d, now.axis, gate, lateral, valid)
            for a in np.flatnonzero(match >= 0):
                v = d[a, match[a]] / KEYFRAME_DT
                velocity[a] = v if np.linalg.norm(v) >= config.still_speed else 0.0
                matched[a] = True
        flat = now.labels.reshape(-1)
        sizes = np.bincount(flat, minlength=now.n + 1)[1:]
        order = np.argsort(flat, kind="stable")[-int(sizes.sum()):]
        cells = np.stack(np.unravel_index(order, now.labels.shape), axis=1)  # by label
        for a, part in enumerate(np.split(cells, np.cumsum(sizes)[:-1])):
            objects.append(CarriedObject(group, part, now.centroid[a], velocity[a],
                                         bool(matched[a])))  # fmt: skip
    return objects


def carry_dynamic_objects(forecast_occ: np.ndarray, current_occ: np.ndarray,
                          objects: list[CarriedObject], poses: np.ndarray,
                          config: DynamicCarryConfig) -> tuple[np.ndarray, np.ndarray]:
    """The forecast (S, X, Y, Z) uint8 with ``objects`` (of ``current_occ`` (X, Y, Z))
    carried into each frame k at t_k = 0.5 (k + 1) s, frame k's pose ``poses[k]``
    (4, 4) T_ego_now <- ego_k (module docstring, step 4). Returns (occupancy, carried):
    a new array, and (S, X, Y, Z) bool, the voxels the carry wrote."""
    forecast_occ = np.asarray(forecast_occ)
    if forecast_occ.dtype != np.uint8 or forecast_occ.ndim != 4 \
            or forecast_occ.shape[1:] != GRID_SHAPE:  # fmt: skip
        raise DataError(f"carry_dynamic_objects: forecast_occ must be uint8 (S, *{GRID_SHAPE}), "
                        f"got {forecast_occ.dtype} {forecast_occ.shape}")  # fmt: skip
    current_occ = _check_frame(current_occ, "current_occ")
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (len(forecast_occ), 4, 4) or not np.all(np.isfinite(poses)):
        raise DataError(f"carry_dynamic_objects: poses must be finite ({len(forecast_occ)}, 4, "
                        f"4) T_ego_now <- ego_k, got {poses.shape}")  # fmt: skip
    out = forecast_occ.copy()
    carried = np.zeros(out.shape, dtype=bool)
    nx, ny = GRID_SHAPE[:2]
    origin = np.asarray(GRID_MIN[:2])  # [m] (x, y) lower corner of the grid
    for obj in objects:
        classes = np.zeros(256, dtype=bool)
        classes[list(MOVING_CLASS_GROUPS[obj.group])] = True
        c_lo = obj.cells.min(0)  # the object's cells in a local mask from c_lo
        mask = np.zeros(obj.cells.max(0) - c_lo + 1, dtype=bool)
        mask[obj.cells[:, 0] - c_lo[0], obj.cells[:, 1] - c_lo[1]] = True
        src_xy = origin + VOXEL_SIZE * (obj.cells + 0.5)  # (N, 2) [m] current ego frame
        for k in range(len(out)):
            t = KEYFRAME_DT * (k + 1)
            if not obj.matched and t > config.unmatched_hold + 1e-9:
                continue
            shift = obj.velocity * t  # [m] current ego frame
            rot, trans = poses[k, :2, :2], poses[k, :2, 3]
            # the object's cells in ego frame k: p_k = R^T (p_now + shift - trans)
            p_k = (src_xy + shift - trans) @ rot
            lo = np.floor((p_k.min(0) - origin) / VOXEL_SIZE).astype(int) - 1
            hi = np.floor((p_k.max(0) - origin) / VOXEL_SIZE).astype(int) + 2
            lo, hi = np.maximum(lo, 0), np.minimum(hi, (nx, ny))
            if np.any(lo >= hi):
                continue  # left the grid
            ti, tj = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
            q = origin + VOXEL_SIZE * (np.stack([ti, tj], -1).reshape(-1, 2) + 0.5)  # ego k
            p = q @ rot.T + trans - shift  # target cell centres back in the current frame
            si = np.floor((p[:, 0] - origin[0]) / VOXEL_SIZE).astype(int)
            sj = np.floor((p[:, 1] - origin[1]) / VOXEL_SIZE).astype(int)
            li, lj = si - c_lo[0], sj - c_lo[1]
            ok = (li >= 0) & (li < mask.shape[0]) & (lj >= 0) & (lj < mask.shape[1])
            ok[ok] = mask[li[ok], lj[ok]]
            if not ok.any():
                continue
            ti, tj, si, sj = ti.reshape(-1)[ok], tj.reshape(-1)[ok], si[ok], sj[ok]
            columns = current_occ[si, sj]  # (M, Z)
            take = classes[columns]
            out[k, ti, tj] = np.where(take, columns, out[k, ti, tj])
            carried[k, ti, tj] |= take
    return out, carried


VACATE_STEP = 0.2
"""[m] spacing of the positions an object's columns are swept through (half a cell)."""
VACATE_GROW = 2
"""[cells] growth of the vacated columns (0.8 m): the decoded copy of a car is blurred
by a cell or two beyond the observed one's columns."""


def vacated_columns(objects: list[CarriedObject], decel: float, frames: int = NUM_FUTURE
                    ) -> np.ndarray:  # fmt: skip
    """(frames, X, Y) bool, current ego frame grid: per forecast frame k (t_k = 0.5 (k + 1)
    s) the columns that some matched moving object of ``objects`` covered on its way from
    now to the least distance it drives by t_k braking at ``decel`` [m/s^2] from its
    observed speed (its stopping distance if it stops sooner), grown by
    :data:`VACATE_GROW` cells, less the columns it covers anywhere from there to where its
    observed speed takes it: where no braking lets it still be, nor its observed speed put
    it. Still and unmatched objects vacate nothing."""
    if not decel > 0:
        raise ConfigError(f"vacated_columns: decel must be > 0, got {decel}")
    nx, ny = GRID_SHAPE[:2]
    out = np.zeros((frames, nx, ny), dtype=bool)
    for obj in objects:
        speed = float(np.linalg.norm(obj.velocity))
        if not obj.matched or speed <= 0.0:
            continue
        step = obj.velocity / speed * VACATE_STEP / VOXEL_SIZE  # [cells] per swept position
        for k in range(frames):
            t = KEYFRAME_DT * (k + 1)
            s_min = speed * t - 0.5 * decel * t * t if speed > decel * t else \
                speed * speed / (2.0 * decel)  # fmt: skip
            n_min, n_max = int(s_min / VACATE_STEP), int(np.ceil(speed * t / VACATE_STEP))
            if n_min < 1:
                continue
            left = _swept(obj.cells, step, 0, n_min, (nx, ny))
            left = ndimage.binary_dilation(left, structure=np.ones((3, 3), dtype=bool),
                                           iterations=VACATE_GROW)  # fmt: skip
            out[k] |= left & ~_swept(obj.cells, step, n_min, n_max, (nx, ny))
    return out


def _swept(cells: np.ndarray, step: np.ndarray, first: int, last: int,
           shape: tuple[int, int]) -> np.ndarray:  # fmt: skip
    """(X, Y) bool: ``cells`` (N, 2) shifted by n * ``step`` (2,) [cells], n = first ..
    last, rounded to the grid and clipped to it."""
    n = np.arange(first, last + 1)[:, None, None]
    idx = np.rint(cells[None] + n * step[None, None]).astype(np.int64).reshape(-1, 2)
    ok = (idx[:, 0] >= 0) & (idx[:, 0] < shape[0]) & (idx[:, 1] >= 0) & (idx[:, 1] < shape[1])
    mask = np.zeros(shape, dtype=bool)
    mask[idx[ok, 0], idx[ok, 1]] = True
    return mask


def _check_frame(occ: np.ndarray, name: str) -> np.ndarray:
    occ = np.asarray(occ)
    if occ.dtype != np.uint8 or occ.shape != GRID_SHAPE:
        raise DataError(f"dynamic carry: {name} must be uint8 {GRID_SHAPE}, got {occ.dtype} "
                        f"{occ.shape}")  # fmt: skip
    if occ.max(initial=0) >= NUM_CLASSES:
        raise DataError(f"dynamic carry: {name} holds class ids above {NUM_CLASSES - 1}")
    return occ


def carried_only(carried: np.ndarray, occ: np.ndarray) -> np.ndarray:
    """(S, X, Y, Z) uint8: ``occ``'s classes where ``carried``, FREE elsewhere (what the
    carry alone contributes, for the forecast gate's keep mask)."""
    return np.where(carried, occ, np.uint8(FREE))


__all__ = ["MOVING_CLASS_GROUPS", "CarriedObject", "DynamicCarryConfig",
           "carried_only", "carry_dynamic_objects", "observed_objects", "vacated_columns"]
