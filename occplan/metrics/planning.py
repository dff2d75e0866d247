"""Published planning metrics (ST-P3 / VAD / OccWorld protocol): L2 and box collision.

Reproduces, number for number, ``utils/metric_stp3.py::PlanningMetric`` and
``compute_planner_metric_stp3`` of the public OccWorld code (VAD's code), as
described in ``docs/metrics.md``. Written from that
description; its rasterisation rules are reproduced here without OpenCV or
scikit-image:

* Frames. Trajectories and agents are in the current LIDAR frame (x right,
  y forward) [m]. The obstacle raster is an image of ``S x S`` cells
  (S = 200 at 0.5 m): image column ``u`` grows with lidar x, image row ``v``
  grows with -y (row 0 is 50 m ahead).
* Agent polygons (OpenCV 4.8 ``fillPoly`` semantics, the reference's
  version; shift 0, 8-connected outline): corners rounded half-to-even to
  integer pixels ``u = ((x - b) + r/2) / r``, ``v = ((-y - b) + r/2) / r``
  with ``b = bev_min + r/2``; the pixel set is the union of (a) the four
  outline segments drawn with OpenCV's Bresenham line iterator (from the left
  endpoint, endpoints clipped to the image by its ``clipLine``) and (b) the
  scan-line fill: an edge joins rows ``y0 <= v < y1`` with x in 16-bit fixed
  point, starting half a pixel right of its upper vertex when both endpoints
  are inside the image, or re-derived from the clipped endpoints otherwise;
  per row the active x are sorted and paired, each pair filling
  ``floor(x_l) .. floor(x_r)``. (Established against cv2 4.8.0 on 20 000
  random polygons, clipped ones included: ``docs/metrics.md``.)
* Ego box (scikit-image ``polygon`` semantics): the axis-aligned
  ``length x width`` box centred ``offset`` ahead of the origin, in cell units
  relative to ``b``; a cell (i, j) is inside when ``i0 <= i <= i1`` and
  ``j0 <= j <= j1`` (boundary included) and ``i, j >= 0``. At a waypoint (x, y) the box cells are
  ``v = trunc(S - (y / r + i))``, ``u = trunc(x / r + j)``, clipped to the grid
  edge (cells beyond the edge are tested on the edge row/column, as the
  reference does).
* A step collides if any ego cell is set in the raster of that step. Steps
  where the GT trajectory collides add 0 (and stay in the denominator).
* The accumulator sums per step and divides by the number of scored samples,
  which equals the reference's mean of per-sample values.

Deviations: none in the numbers on float64 input. The reference converts
boxes and agent futures to float32 first; fed the same float32 values, the
results agree as well (checked beside the reference: see ``docs/metrics.md``).
The reference's ``obj_col`` single-cell test samples the wrong cell (an offset
bug) and is not reproduced.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from occplan.constants import (
    EGO_LENGTH,
    EGO_WIDTH,
    LIDARSEG_HUMAN,
    LIDARSEG_VEHICLE,
    METRIC_EGO_BOX_OFFSET,
    NUM_FUTURE,
)
from occplan.errors import DataError
from occplan.metrics.results import at_t, avg_up_to_t, expand
from occplan.validate import float_array

FIXED_SHIFT = 16  # OpenCV's XY_SHIFT: bits of the fixed-point x in the scan-line fill
NUM_LIDARSEG_CATEGORIES = 32  # nuScenes lidarseg list ('noise', 'animal', ...)
OBSTACLE_LIDARSEG: frozenset[int] = frozenset(LIDARSEG_VEHICLE) | frozenset(LIDARSEG_HUMAN)
_OBSTACLE_LUT = np.zeros(NUM_LIDARSEG_CATEGORIES, dtype=bool)
_OBSTACLE_LUT[list(OBSTACLE_LIDARSEG)] = True  # lidarseg index -> counts as an obstacle
_NO_EDGE = np.iinfo(np.int64).max // 4  # sentinel x of an inactive edge in a scan line


@dataclasses.dataclass(frozen=True)
class PublishedPlanningConfig:
    """Grid and ego box of the published collision metric (defaults: the reference's)."""

    bev_min_m: float = -50.0  # lower edge of the square BEV grid on both lidar axes [m]
    bev_max_m: float = 50.0  # upper edge [m]
    bev_resolution_m: float = 0.5  # cell size [m]
    ego_length_m: float = EGO_LENGTH  # ego box along lidar y (forward) [m]
    ego_width_m: float = EGO_WIDTH  # ego box along lidar x (right) [m]
    ego_box_offset_m: float = METRIC_EGO_BOX_OFFSET  # box centre ahead of the waypoint [m]
    num_steps: int = NUM_FUTURE  # waypoints per trajectory (0.5 s apart)

    def __post_init__(self):
        if not self.bev_resolution_m > 0 or not self.bev_max_m > self.bev_min_m:
            raise ValueError("need bev_resolution_m > 0 and bev_max_m > bev_min_m")
        cells = (self.bev_max_m - self.bev_min_m) / self.bev_resolution_m
        if abs(cells - round(cells)) > 1e-9:
            raise ValueError(f"grid extent / resolution = {cells} is not an integer")
        if not (self.ego_length_m > 0 and self.ego_width_m > 0):
            raise ValueError("ego box sides must be > 0")
        if self.num_steps < 1:
            raise ValueError("num_steps must be >= 1")

    @property
    def bev_size(self) -> int:
        """Number of cells S along each image axis."""
        return int(round((self.bev_max_m - self.bev_min_m) / self.bev_resolution_m))

    @property
    def _res(self) -> float:
        # The reference keeps these in float32 tensors; mimic that (exact at 0.5 m).
        return float(np.float32(self.bev_resolution_m))

    @property
    def _first_centre(self) -> float:
        return float(np.float32(self.bev_min_m + self.bev_resolution_m / 2.0))


# --------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------


def validate_trajectory(name: str, traj: Any, num_steps: int = NUM_FUTURE) -> np.ndarray:
    """(T, 2) float64 lidar-frame waypoints [m]; NaN / inf or a wrong shape is a DataError."""
    arr = float_array(name, traj, (num_steps, 2), finite=False)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise DataError(f"{name}: non-finite waypoint at step {bad[0]} (value {arr[tuple(bad)]})")
    return arr


@dataclasses.dataclass(frozen=True)
class AgentsLidar:
    """Validated agents of one sample (current lidar frame), fields as in PlanningSample.

    boxes (N, 7) x, y, z, w, l, h, yaw_s [m, rad] with yaw_s = -yaw_lidar - pi/2;
    lidarseg_type (N,) int in 0..31; valid (N,) bool; fut_trajs (N, T, 2) per-step
    displacements [m]; fut_masks (N, T) 0/1; fut_yaw (N, T) per-step yaw changes [rad].
    """

    boxes: np.ndarray
    lidarseg_type: np.ndarray
    valid: np.ndarray
    fut_trajs: np.ndarray
    fut_masks: np.ndarray
    fut_yaw: np.ndarray

    @classmethod
    def from_arrays(
        cls, boxes, lidarseg_type, valid, fut_trajs, fut_masks, fut_yaw, num_steps=NUM_FUTURE
    ) -> AgentsLidar:
        t = num_steps
        boxes = np.asarray(boxes, dtype=np.float64)
        if boxes.size == 0:  # no agents: accept any empty layout of the (empty) fields
            boxes = boxes.reshape(0, 7)

            def empty(a, shape, dtype=np.float64):
                return np.zeros(shape, dtype) if np.size(a) == 0 else a

            lidarseg_type = empty(lidarseg_type, (0,), np.int64)
            valid = empty(valid, (0,), bool)
            fut_trajs = empty(fut_trajs, (0, t, 2))
            fut_masks, fut_yaw = empty(fut_masks, (0, t)), empty(fut_yaw, (0, t))
        boxes = float_array("agents.boxes", boxes, (None, 7), finite=False)
        n = boxes.shape[0]
        types = np.asarray(lidarseg_type)
        if types.shape != (n,):
            raise DataError(f"agents.lidarseg_type: expected shape ({n},), got {types.shape}")
        if n and not np.issubdtype(types.dtype, np.number):
            raise DataError(f"agents.lidarseg_type: expected integers, got dtype {types.dtype}")
        if n:
            known = (types >= 0) & (types < NUM_LIDARSEG_CATEGORIES) & (types == np.round(types))
            if not known.all():
                raise DataError(
                    f"agents.lidarseg_type: unknown agent type(s) "
                    f"{np.unique(types[~known])[:5].tolist()}; expected nuScenes lidarseg "
                    f"indices 0..{NUM_LIDARSEG_CATEGORIES - 1}"
                )
        types = types.astype(np.int64)
        valid_arr = np.asarray(valid)
        if valid_arr.shape != (n,):
            raise DataError(f"agents.valid: expected shape ({n},), got {valid_arr.shape}")
        if valid_arr.dtype != np.bool_:
            if n and not np.all((valid_arr == 0) | (valid_arr == 1)):
                raise DataError("agents.valid: expected booleans (or 0/1)")
            valid_arr = valid_arr.astype(bool)
        fut_trajs = np.asarray(fut_trajs, dtype=np.float64)
        if fut_trajs.shape == (n, 2 * t):  # the info pickle's flat (N, 12) layout
            fut_trajs = fut_trajs.reshape(n, t, 2)
        fut_trajs = float_array("agents.fut_trajs", fut_trajs, (n, t, 2), finite=False)
        fut_masks = float_array("agents.fut_masks", fut_masks, (n, t), finite=False)
        fut_yaw = float_array("agents.fut_yaw", fut_yaw, (n, t), finite=False)
        if n and not np.all((fut_masks == 0) | (fut_masks == 1)):
            raise DataError("agents.fut_masks: expected values 0 or 1")
        used = valid_arr & _OBSTACLE_LUT[types]
        for name, arr in (("boxes", boxes), ("fut_trajs", fut_trajs), ("fut_yaw", fut_yaw)):
            if n and not np.isfinite(arr[used]).all():
                finite = np.isfinite(arr).reshape(n, -1).all(axis=1)
                i = int(np.argmax(used & ~finite))
                raise DataError(f"agents.{name}: non-finite values for valid agent {i}")
        return cls(boxes, types, valid_arr, fut_trajs, fut_masks, fut_yaw)

    @classmethod
    def from_sample_agents(cls, agents: Any, num_steps: int = NUM_FUTURE) -> AgentsLidar:
        """Duck-typed: anything with the PlanningSample ``agents`` field names."""
        try:
            return cls.from_arrays(
                agents.boxes, agents.lidarseg_type, agents.valid, agents.fut_trajs,
                agents.fut_masks, agents.fut_yaw, num_steps,
            )
        except AttributeError as err:
            raise DataError(f"agents: missing field ({err})") from None


# --------------------------------------------------------------------------------------
# Rasterisation (OpenCV fillPoly / scikit-image polygon rules, vectorised)
# --------------------------------------------------------------------------------------


def _trunc_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """C integer division (truncation toward zero) of int64 arrays; b != 0."""
    q = np.abs(a) // np.abs(b)
    return np.where((a < 0) != (b < 0), -q, q)


def agent_polygons_px(
    agents: AgentsLidar, config: PublishedPlanningConfig = PublishedPlanningConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Integer image polygons of the obstacle agents at every future step.

    Returns ``(poly (P, 4, 2) int64 [u, v] pixel corners, step (P,) int64 in 0..T-1)``
    for each (agent, step) with valid agent, vehicle / human lidarseg type and
    future mask 1, in the reference's corner order.
    """
    sel = agents.valid & _OBSTACLE_LUT[agents.lidarseg_type]
    boxes = agents.boxes[sel]
    masks = agents.fut_masks[sel] == 1  # (n, T)
    pos = np.cumsum(agents.fut_trajs[sel], axis=1) + boxes[:, None, 0:2]  # (n, T, 2)
    yaw = np.cumsum(agents.fut_yaw[sel], axis=1) + (-1 * (boxes[:, 6:7] + np.pi / 2))  # (n, T)
    agent_idx, step = np.nonzero(masks)
    length = boxes[agent_idx, 4][:, None]
    width = boxes[agent_idx, 3][:, None]
    cx = np.array([0.5, -0.5, -0.5, 0.5]) * length  # (P, 4) box frame, along heading
    cy = np.array([0.5, 0.5, -0.5, -0.5]) * width
    # Match the reference's expression: length / 2 (an exact halving either way).
    cos = np.cos(yaw[agent_idx, step])[:, None]
    sin = np.sin(yaw[agent_idx, step])[:, None]
    x = (cos * cx + (-sin) * cy) + pos[agent_idx, step, 0][:, None]
    y = (sin * cx + cos * cy) + pos[agent_idx, step, 1][:, None]
    b, r = config._first_centre, config._res
    u = np.rint(((x - b) + r / 2.0) / r)
    v = np.rint(((-y - b) + r / 2.0) / r)
    poly = np.stack([u, v], axis=-1).astype(np.int64)  # (P, 4, 2)
    return poly, step.astype(np.int64)


def _clip_segments(p1: np.ndarray, p2: np.ndarray, size: int) -> tuple[np.ndarray, ...]:
    """OpenCV ``clipLine`` on (E, 2) int64 endpoints for a size x size image.

    Returns clipped (x1, y1, x2, y2) and a mask of segments with anything inside.
    """
    right = bottom = size - 1
    x1, y1 = p1[:, 0].copy(), p1[:, 1].copy()
    x2, y2 = p2[:, 0].copy(), p2[:, 1].copy()

    def code(x, y):
        return (x < 0) * 1 + (x > right) * 2 + (y < 0) * 4 + (y > bottom) * 8

    c1, c2 = code(x1, y1), code(x2, y2)
    work = ((c1 & c2) == 0) & ((c1 | c2) != 0)
    one = np.ones_like(x1)
    # Vertical out-codes first (rows), exactly in the reference's order.
    m = work & ((c1 & 12) != 0)
    a = np.where(c1 < 8, 0, bottom)
    den = np.where(m, y2 - y1, one)
    x1 = np.where(m, x1 + _trunc_div((a - y1) * (x2 - x1), den), x1)
    y1 = np.where(m, a, y1)
    c1 = np.where(m, (x1 < 0) * 1 + (x1 > right) * 2, c1)
    m = work & ((c2 & 12) != 0)
    a = np.where(c2 < 8, 0, bottom)
    den = np.where(m, y2 - y1, one)
    x2 = np.where(m, x2 + _trunc_div((a - y2) * (x2 - x1), den), x2)
    y2 = np.where(m, a, y2)
    c2 = np.where(m, (x2 < 0) * 1 + (x2 > right) * 2, c2)
    work2 = work & ((c1 & c2) == 0) & ((c1 | c2) != 0)
    m = work2 & (c1 != 0)
    a = np.where(c1 == 1, 0, right)
    den = np.where(m, x2 - x1, one)
    y1 = np.where(m, y1 + _trunc_div((a - x1) * (y2 - y1), den), y1)
    x1 = np.where(m, a, x1)
    c1 = np.where(m, 0, c1)
    m = work2 & (c2 != 0)
    a = np.where(c2 == 1, 0, right)
    den = np.where(m, x2 - x1, one)
    y2 = np.where(m, y2 + _trunc_div((a - x2) * (y2 - y1), den), y2)
    x2 = np.where(m, a, x2)
    c2 = np.where(m, 0, c2)
    return x1, y1, x2, y2, (c1 | c2) == 0


def _clip_outside(p1: np.ndarray, p2: np.ndarray, size: int) -> tuple[np.ndarray, ...]:
    """``_clip_segments`` applied only to segments with an endpoint outside the image.

    Returns (x1, y1, x2, y2, drawn, outside), each (E,).
    """
    outside = np.any((p1 < 0) | (p1 >= size) | (p2 < 0) | (p2 >= size), axis=1)
    x1, y1, x2, y2 = p1[:, 0].copy(), p1[:, 1].copy(), p2[:, 0].copy(), p2[:, 1].copy()
    drawn = np.ones(len(p1), dtype=bool)
    if outside.any():
        c = _clip_segments(p1[outside], p2[outside], size)
        for arr, new in zip((x1, y1, x2, y2, drawn), c, strict=True):
            arr[outside] = new
    return x1, y1, x2, y2, drawn, outside


def _line_pixels(clipped: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of OpenCV 8-connected ``line`` segments -> (segment id, (M, 2) [u, v]).

    ``clipped`` is what :func:`_clip_outside` returns. Bresenham from the left
    endpoint: along the major axis one pixel per step, the minor offset at step
    k is ceil((2 d k - D) / (2 D)) (D major, d minor length).
    """
    x1, y1, x2, y2, inside, _ = clipped
    swap = x2 < x1  # left to right
    x1, x2 = np.where(swap, x2, x1), np.where(swap, x1, x2)
    y1, y2 = np.where(swap, y2, y1), np.where(swap, y1, y2)
    dx = x2 - x1  # >= 0
    dy = y2 - y1
    sy = np.where(dy < 0, -1, 1)
    ady = np.abs(dy)
    vert = ady > dx
    major = np.where(vert, ady, dx)
    minor = np.where(vert, dx, ady)
    count = np.where(inside, major + 1, 0)
    seg = np.repeat(np.arange(len(count)), count)
    if seg.size == 0:
        return seg, np.zeros((0, 2), dtype=np.int64)
    start = np.cumsum(count) - count
    k = np.arange(seg.size) - start[seg]
    D, d = major[seg], minor[seg]
    off = np.where(D > 0, (2 * d * k + D - 1) // np.maximum(2 * D, 1), 0)  # ceil((2dk-D)/2D)
    is_v = vert[seg]
    u = x1[seg] + np.where(is_v, off, k)
    v = y1[seg] + sy[seg] * np.where(is_v, k, off)
    return seg, np.stack([u, v], axis=-1)


def _poly_edges(poly: np.ndarray, clipped: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Scan-line edges of polygons (P, 4, 2): (y0, y1, x at y0 [fixed point], dx per row, flat).

    Edge i joins vertex i-1 to vertex i. OpenCV 4.8 ``CollectPolyEdges``: an edge
    inside the image starts half a pixel right (x + 0.5); an edge with an endpoint
    outside is re-derived from its ``clipLine``-clipped endpoints (if those are not
    on one row), keeping the unclipped row range.
    """
    half = 1 << (FIXED_SHIFT - 1)
    p0 = np.roll(poly, 1, axis=1).reshape(-1, 2)
    p1 = poly.reshape(-1, 2)
    cx0, cy0, cx1, cy1, _, outside = clipped
    use_clip = outside & (cy0 != cy1)
    shift_in = np.where(outside, 0, half)  # +0.5 px for edges fully inside the image
    ax0 = np.where(use_clip, cx0 << FIXED_SHIFT, (p0[:, 0] << FIXED_SHIFT) + shift_in)
    ax1 = np.where(use_clip, cx1 << FIXED_SHIFT, (p1[:, 0] << FIXED_SHIFT) + shift_in)
    ay0 = np.where(use_clip, cy0, p0[:, 1])
    ay1 = np.where(use_clip, cy1, p1[:, 1])
    flat = p0[:, 1] == p1[:, 1]
    dxf = _trunc_div(ax1 - ax0, np.where(ay1 == ay0, 1, ay1 - ay0))
    top0 = p0[:, 1] < p1[:, 1]
    y0 = np.where(top0, p0[:, 1], p1[:, 1])
    y1 = np.where(top0, p1[:, 1], p0[:, 1])
    x_top = np.where(top0, ax0 + (p0[:, 1] - ay0) * dxf, ax1 + (p1[:, 1] - ay1) * dxf)
    shape = poly.shape[:2]
    return (y0.reshape(shape), y1.reshape(shape), x_top.reshape(shape), dxf.reshape(shape),
            flat.reshape(shape))


def _scan_spans(
    poly: np.ndarray, rows: np.ndarray, size: int, clipped: tuple[np.ndarray, ...]
) -> tuple[np.ndarray, ...]:
    """Scan-line fill spans of ``poly`` (P, 4, 2) at image rows ``rows`` (P, R).

    Returns (left, right) int64 (P, R, 2) column ranges of the two possible
    spans per row (left > right where none), already clipped to the image.
    """
    y0, y1, xt, dxf, flat = _poly_edges(poly, clipped)
    yy = rows[:, :, None]  # (P, R, 1)
    active = (~flat[:, None, :]) & (y0[:, None, :] <= yy) & (yy < y1[:, None, :])
    xs = xt[:, None, :] + (yy - y0[:, None, :]) * dxf[:, None, :]
    xs = np.sort(np.where(active, xs, _NO_EDGE), axis=-1)  # (P, R, 4), inactive last
    n_active = active.sum(axis=-1)  # 0, 2 or 4
    left = xs[..., 0::2] >> FIXED_SHIFT  # floor of both ends (OpenCV 4.8 behaviour)
    right = xs[..., 1::2] >> FIXED_SHIFT
    has = np.stack([n_active >= 2, n_active >= 4], axis=-1)
    has &= (left < size) & (right >= 0) & (yy >= 0) & (yy < size)
    left = np.clip(left, 0, size - 1)
    right = np.clip(right, 0, size - 1)
    left = np.where(has, left, 1)
    right = np.where(has, right, 0)
    return left, right


def rasterize_polygons(
    poly: np.ndarray,
    step: np.ndarray,
    num_steps: int,
    size: int,
    window: tuple[np.ndarray, np.ndarray, int, int] | None = None,
) -> np.ndarray:
    """Fill integer polygons (P, 4, 2) [u, v] into (T, size, size) bool with fillPoly rules.

    ``window`` = (v0 (T,), u0 (T,), h, w) limits the output to rows v0..v0+h-1 and
    columns u0..u0+w-1 of each step (returns (T, h, w)); the pixels are the same as
    in the full image (clipping still happens at the image edge).
    """
    if window is None:
        v0 = np.zeros(num_steps, dtype=np.int64)
        u0 = np.zeros(num_steps, dtype=np.int64)
        h = w = size
    else:
        v0, u0, h, w = window
    out = np.zeros(num_steps * h * w, dtype=bool)
    if len(poly) == 0:
        return out.reshape(num_steps, h, w)
    # Keep polygons whose bounding box meets the window of their step.
    pv0, pu0 = v0[step], u0[step]
    keep = (
        (poly[..., 1].max(axis=1) >= pv0) & (poly[..., 1].min(axis=1) < pv0 + h)
        & (poly[..., 0].max(axis=1) >= pu0) & (poly[..., 0].min(axis=1) < pu0 + w)
    )
    poly, step, pv0, pu0 = poly[keep], step[keep], pv0[keep], pu0[keep]
    if len(poly) == 0:
        return out.reshape(num_steps, h, w)
    # (a) outlines
    clipped = _clip_outside(np.roll(poly, 1, axis=1).reshape(-1, 2), poly.reshape(-1, 2), size)
    seg, px = _line_pixels(clipped)
    pid = seg // 4
    lv, lu = px[:, 1] - pv0[pid], px[:, 0] - pu0[pid]
    ok = (lv >= 0) & (lv < h) & (lu >= 0) & (lu < w)
    out[(step[pid[ok]] * h + lv[ok]) * w + lu[ok]] = True
    # (b) scan-line fill of the rows inside the window
    lo = np.maximum(poly[..., 1].min(axis=1), pv0)
    hi = np.minimum(poly[..., 1].max(axis=1), pv0 + h - 1)
    n_rows = int(max((hi - lo).max() + 1, 0))
    if n_rows > 0:
        rows = lo[:, None] + np.arange(n_rows)[None, :]  # (P, R)
        rows_ok = rows <= hi[:, None]
        left, right = _scan_spans(poly, rows, size, clipped)  # (P, R, 2)
        left = np.maximum(left - pu0[:, None, None], 0)
        right = np.minimum(right - pu0[:, None, None], w - 1)
        cols = np.arange(w)
        filled = ((cols >= left[..., None]) & (cols <= right[..., None])).any(axis=2)  # (P,R,w)
        filled &= rows_ok[..., None]
        p_i, r_i, c_i = np.nonzero(filled)
        out[(step[p_i] * h + (rows[p_i, r_i] - pv0[p_i])) * w + c_i] = True
    return out.reshape(num_steps, h, w)


def obstacle_raster(
    agents: AgentsLidar, config: PublishedPlanningConfig = PublishedPlanningConfig()
) -> np.ndarray:
    """Published obstacle raster (T, S, S) bool: vehicles and humans at each future step.

    Image axes as in the module docstring (row v = (50 - y) / 0.5, column u = (x + 50) / 0.5).
    """
    poly, step = agent_polygons_px(agents, config)
    return rasterize_polygons(poly, step, config.num_steps, config.bev_size)


def ego_box_cells(config: PublishedPlanningConfig = PublishedPlanningConfig()) -> np.ndarray:
    """Cell offsets (M, 2) int64 [i (forward), j (lateral)] of the published ego box.

    scikit-image ``polygon`` rule (0.21, the reference's version) on the box corners in
    cell units ((p - b) / r): i0 <= i <= i1, j0 <= j <= j1 (cells on the boundary are
    inside) and i, j >= 0 (M = 32 for the defaults).
    """
    b, r = config._first_centre, config._res
    f_lo = -config.ego_length_m / 2.0 + config.ego_box_offset_m
    f_hi = config.ego_length_m / 2.0 + config.ego_box_offset_m
    i0, i1 = (f_lo - b) / r, (f_hi - b) / r
    j0, j1 = (-config.ego_width_m / 2.0 - b) / r, (config.ego_width_m / 2.0 - b) / r
    i = np.arange(max(int(np.ceil(i0)), 0), int(np.floor(i1)) + 1)  # closed: edges included
    j = np.arange(max(int(np.ceil(j0)), 0), int(np.floor(j1)) + 1)
    ii, jj = np.meshgrid(i, j, indexing="ij")
    return np.stack([ii.ravel(), jj.ravel()], axis=-1).astype(np.int64)


def ego_cells_px(
    traj: np.ndarray, cells: np.ndarray, config: PublishedPlanningConfig = PublishedPlanningConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Image pixels (v, u), each (T, M) int64, of the ego box at each waypoint (T, 2) [m].

    Clipped to the grid edge, as the reference does.
    """
    s, r = config.bev_size, config._res
    fwd = traj[:, 1:2] / r + cells[None, :, 0]  # (T, M)
    lat = traj[:, 0:1] / r + cells[None, :, 1]
    v = np.clip(np.trunc(s - fwd), 0, s - 1).astype(np.int64)
    u = np.clip(np.trunc(lat), 0, s - 1).astype(np.int64)
    return v, u


def ego_box_clipped(
    traj: np.ndarray, cells: np.ndarray, config: PublishedPlanningConfig = PublishedPlanningConfig()
) -> np.ndarray:
    """(T,) bool: some cell of the ego box at a waypoint (T, 2) [m] lies beyond the grid, so
    :func:`ego_cells_px` tests it on the edge row / column instead (the reference's clipping:
    a box beyond the edge "collides" with whatever is rasterised on the edge)."""
    s, r = config.bev_size, config._res
    v = np.trunc(s - (traj[:, 1:2] / r + cells[None, :, 0]))  # (T, M) before clipping
    u = np.trunc(traj[:, 0:1] / r + cells[None, :, 1])
    return ((v < 0) | (v > s - 1) | (u < 0) | (u > s - 1)).any(axis=1)


def box_collisions(
    trajs: list[np.ndarray],
    agents: AgentsLidar,
    config: PublishedPlanningConfig = PublishedPlanningConfig(),
    cells: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Published box collision flags (T,) bool for each trajectory (T, 2) against the agents.

    Rasterises only the cells the ego boxes can touch (same pixels as the full raster).
    """
    if cells is None:
        cells = ego_box_cells(config)
    t = config.num_steps
    vus = [ego_cells_px(tr, cells, config) for tr in trajs]
    v_all = np.concatenate([v for v, _ in vus], axis=1)  # (T, M * n)
    u_all = np.concatenate([u for _, u in vus], axis=1)
    v0, u0 = v_all.min(axis=1), u_all.min(axis=1)
    h = int((v_all.max(axis=1) - v0).max()) + 1
    w = int((u_all.max(axis=1) - u0).max()) + 1
    poly, step = agent_polygons_px(agents, config)
    local = rasterize_polygons(poly, step, t, config.bev_size, (v0, u0, h, w))  # (T, h, w)
    steps = np.arange(t)[:, None]
    return [local[steps, v - v0[:, None], u - u0[:, None]].any(axis=1) for v, u in vus]


def l2_per_step(pred_traj: np.ndarray, gt_traj: np.ndarray) -> np.ndarray:
    """Euclidean distance (T,) [m] between predicted and GT waypoints (T, 2)."""
    return np.sqrt((pred_traj[:, 0] - gt_traj[:, 0]) ** 2 + (pred_traj[:, 1] - gt_traj[:, 1]) ** 2)


# --------------------------------------------------------------------------------------
# Streaming accumulator
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PlanningSampleMetrics:
    """Per-sample published metrics (per step, 0.5 s apart)."""

    scored: bool  # False: GT trajectory incomplete (mask not all 1), sample skipped
    l2: np.ndarray  # (T,) [m]
    collision: np.ndarray  # (T,) bool, box collision of the plan, GT-colliding steps False
    gt_collision: np.ndarray  # (T,) bool, the GT trajectory's own box collision


class PlanningMetricAccumulator:
    """Streaming published L2 / box-collision metric over a split.

    ``add`` one sample at a time (nothing but per-step sums is kept), ``merge``
    accumulators of disjoint shards (exact: integer counts and float sums),
    ``summary`` for the flat metric dict. A sample whose GT trajectory is not
    complete (``gt_traj_mask`` not all 1, e.g. at the end of a scene) is not
    scored, as in VAD's ``fut_valid_flag``; it is counted in ``num_skipped``.
    """

    def __init__(self, config: PublishedPlanningConfig = PublishedPlanningConfig()):
        self.config = config
        self._cells = ego_box_cells(config)
        t = config.num_steps
        self.num_samples = 0
        self.num_skipped = 0
        self.l2_sum = np.zeros(t)  # [m], summed over scored samples
        self.collision_count = np.zeros(t, dtype=np.int64)
        self.gt_collision_count = np.zeros(t, dtype=np.int64)

    def add(
        self, pred_traj, gt_traj, gt_traj_mask, boxes, lidarseg_type, valid,
        fut_trajs, fut_masks, fut_yaw,
    ) -> PlanningSampleMetrics:
        """Score one sample; arguments as the PlanningSample fields (lidar frame, [m], [rad]).

        pred_traj, gt_traj (T, 2) cumulative waypoints; gt_traj_mask (T,);
        agent arrays as in :class:`AgentsLidar`.
        """
        t = self.config.num_steps
        pred = validate_trajectory("pred_traj", pred_traj, t)
        gt = validate_trajectory("gt_traj", gt_traj, t)
        mask = float_array("gt_traj_mask", gt_traj_mask, (t,), finite=False)
        if not np.all((mask == 0) | (mask == 1)):
            raise DataError("gt_traj_mask: expected values 0 or 1")
        agents = AgentsLidar.from_arrays(
            boxes, lidarseg_type, valid, fut_trajs, fut_masks, fut_yaw, t
        )
        if not np.all(mask == 1):
            self.num_skipped += 1
            zeros = np.zeros(t, dtype=bool)
            return PlanningSampleMetrics(False, np.full(t, np.nan), zeros, zeros)
        col, gt_col = box_collisions([pred, gt], agents, self.config, self._cells)
        col = col & ~gt_col
        l2 = l2_per_step(pred, gt)
        self.num_samples += 1
        self.l2_sum += l2
        self.collision_count += col
        self.gt_collision_count += gt_col
        return PlanningSampleMetrics(True, l2, col, gt_col)

    def add_sample(self, pred_traj, sample: Any) -> PlanningSampleMetrics:
        """``add`` with the GT fields taken from a PlanningSample-like object (duck-typed)."""
        try:
            a = sample.agents
            return self.add(
                pred_traj, sample.gt_traj, sample.gt_traj_mask, a.boxes, a.lidarseg_type,
                a.valid, a.fut_trajs, a.fut_masks, a.fut_yaw,
            )
        except AttributeError as err:
            raise DataError(f"sample: missing PlanningSample field ({err})") from None

    def merge(self, other: PlanningMetricAccumulator) -> PlanningMetricAccumulator:
        """Add another shard's sums into this one (in place; returns self)."""
        if not isinstance(other, PlanningMetricAccumulator) or other.config != self.config:
            raise DataError("merge: expected a PlanningMetricAccumulator with the same config")
        self.num_samples += other.num_samples
        self.num_skipped += other.num_skipped
        self.l2_sum += other.l2_sum
        self.collision_count += other.collision_count
        self.gt_collision_count += other.gt_collision_count
        return self

    def state_dict(self) -> dict[str, np.ndarray]:
        """Arrays to all-reduce (sum) across workers; ``load_state_dict`` restores them."""
        return {
            "counts": np.array([self.num_samples, self.num_skipped], dtype=np.int64),
            "l2_sum": self.l2_sum.copy(),
            "collision_count": self.collision_count.copy(),
            "gt_collision_count": self.gt_collision_count.copy(),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        t = self.config.num_steps
        try:
            counts = np.asarray(state["counts"], dtype=np.int64).reshape(2)
            arrays = [np.asarray(state[k]).reshape(t) for k in
                      ("l2_sum", "collision_count", "gt_collision_count")]
        except (KeyError, ValueError) as err:
            raise DataError(f"planning accumulator state: {err}") from None
        self.num_samples, self.num_skipped = int(counts[0]), int(counts[1])
        self.l2_sum = arrays[0].astype(np.float64)
        self.collision_count = arrays[1].astype(np.int64)
        self.gt_collision_count = arrays[2].astype(np.int64)

    def per_step(self) -> dict[str, np.ndarray]:
        """Split means per step: L2 [m], collision and GT collision [%] (NaN if empty)."""
        n = self.num_samples
        if n == 0:
            nan = np.full(self.config.num_steps, np.nan)
            return {"l2": nan, "collision": nan, "gt_collision": nan}
        return {
            "l2": self.l2_sum / n,
            "collision": 100.0 * self.collision_count / n,
            "gt_collision": 100.0 * self.gt_collision_count / n,
        }

    def summary(self) -> dict[str, float]:
        """Flat metrics: ``plan.l2_at_t.1s`` .. ``plan.col_box_avg_up_to_t.avg`` (L2 m, col %)."""
        if self.config.num_steps != NUM_FUTURE:
            raise DataError(f"summary needs {NUM_FUTURE} steps, config has {self.config.num_steps}")
        s = self.per_step()
        out: dict[str, float] = {}
        out |= expand("plan.l2_at_t", at_t(s["l2"]))
        out |= expand("plan.l2_avg_up_to_t", avg_up_to_t(s["l2"]))
        out |= expand("plan.col_box_at_t", at_t(s["collision"]))
        out |= expand("plan.col_box_avg_up_to_t", avg_up_to_t(s["collision"]))
        out |= expand("plan.gt_col_box_at_t", at_t(s["gt_collision"]))
        return out

    def counts(self) -> dict[str, int]:
        return {"plan.num_samples": self.num_samples, "plan.num_skipped": self.num_skipped}
