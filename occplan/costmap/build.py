"""From K occupancy frames, each in its own ego frame, to cost maps in the planning frame.

Pipeline (all vectorised over the K frames):

1. **Column masks** (:func:`bev_masks`), in each frame's own ego frame: a column is
   *obstacle* if a voxel of an obstacle class has its centre in the height band
   [z_min, z_max], *drivable* if a voxel of a drivable class does. The fast path
   reads the 8 layers of a column as one uint64 and tests its 8 class ids against
   each run of consecutive class ids at once (compiled, byte-parallel arithmetic:
   :func:`occplan.costmap.kernels.column_codes`); :func:`bev_masks_reference` is the
   plain numpy formulation it is tested against.
2. **Warp** (:func:`warp_bev`): nearest-neighbour inverse mapping. Each output cell
   centre (planning frame) is mapped into frame k with ``inverse(T_plan_ego_k)``
   (x, y, yaw only) and takes the column it falls in; the affine index map is
   evaluated in 16-bit fixed point (per-row and per-column terms in numpy, the
   gather compiled: :func:`occplan.costmap.kernels.warp_codes`). Cells that fall
   outside frame k's grid are free and drivable: unknown is not penalised (the ego
   path stays near each frame's own origin, well inside its grid).
   Nearest-neighbour resampling can shift a boundary by up to half a cell diagonal
   (0.28 m at 0.4 m) and, under rotation, drop or duplicate single cells of
   one-cell-thin structures; the MPC's clearance margin should cover this.
   Optionally the obstacle masks are cut to ``obstacle_keep`` (the forecast gate:
   :mod:`occplan.costmap.gating`).
3. **Fields** (:mod:`occplan.costmap.distance`): the obstacle SDF and the off-road
   distance of every map (compiled uint8 passes), then their gradients.
"""

from __future__ import annotations

import numpy as np

from occplan.constants import GRID_SHAPE, KEYFRAME_DT, NUM_CLASSES
from occplan.costmap.config import CostMapConfig
from occplan.costmap.distance import grid_gradient, signed_distance
from occplan.costmap.kernels import column_codes, warp_codes
from occplan.costmap.maps import CostMaps, _as_array, _map_times
from occplan.errors import ConfigError, DataError

RIGID_TOL = 1e-4  # tolerance on R^T R = I, det R = 1 and the last row (0, 0, 0, 1) of a pose
MAX_POSE_TRANSLATION = 1000.0  # [m] |x|, |y| of T_plan_ego_k; a 3 s horizon moves < 100 m
_FIXED_BITS = 16  # fractional bits of the fixed-point warp index
_LAYERS_PER_WORD = 8  # uint8 voxel layers read as one uint64
_OBSTACLE_BIT = np.uint8(1)  # BEV code bits used while warping
_DRIVABLE_BIT = np.uint8(2)
_UNKNOWN_CODE = _DRIVABLE_BIT  # cells outside a source frame's grid: free and drivable


def build_costmaps(
    occ: np.ndarray,
    poses: np.ndarray,
    config: CostMapConfig,
    times: np.ndarray | None = None,
    obstacle_keep: np.ndarray | None = None,
) -> CostMaps:
    """Cost maps in the planning frame from K occupancy frames.

    Args:
        occ: (K, X, Y, Z) uint8 class ids 0..17; frame k in its own ego frame, on the
            grid of ``config.source_grid_min`` / ``source_voxel_size`` (Occ3D).
        poses: (K, 4, 4) float64 rigid transforms ``T_plan_ego_k`` (ego frame of step k
            -> planning frame): the learned plan's poses for a forecast, GT poses for
            the oracle. Only x, y and yaw are used.
        config: class grouping, height band, output grid, time rule, SDF clip.
        times: (K,) [s] time of each frame after the current one, strictly
            increasing; default 0.5 s * (1 .. K).
        obstacle_keep: (K, H, W) bool on the output grid: obstacle cells outside it are
            dropped before the distance fields (the forecast gate,
            :func:`occplan.costmap.gating.reachable_mask`); default: keep all.

    Returns:
        :class:`CostMaps` with obstacle / drivable masks, SDF, off-road distance and
        gradients (module docstring for the steps).
    """
    occ = _validate_occ(occ)
    k = occ.shape[0]
    poses = _validate_poses(poses, k)
    if times is None:
        times = KEYFRAME_DT * np.arange(1, k + 1)
    times = _map_times(times, "build_costmaps: times", k)
    h, w = config.shape
    # All outputs live in one block: one large allocation that the allocator reuses
    # from call to call, instead of several whose fresh pages fault on first write
    # (measured: ~2000 page faults, ~3 ms, per build otherwise).
    masks, fields, grads = _carve([((2, k, h, w), np.bool_), ((2 * k, h, w), np.float32),
                                   ((2 * k, h, w, 2), np.float32)])  # fmt: skip
    obstacle, drivable = warp_bev(padded_bev_codes(occ, config), poses, config, out=masks)
    if obstacle_keep is not None:
        keep = np.asarray(obstacle_keep)
        if keep.dtype != np.bool_ or keep.shape != obstacle.shape:
            raise DataError(f"build_costmaps: obstacle_keep must be {obstacle.shape} bool, got "
                            f"{keep.dtype} {keep.shape}")  # fmt: skip
        obstacle &= keep
    signed_distance(masks.reshape(2 * k, h, w), config.resolution, config.sdf_clip, out=fields)
    grid_gradient(fields, config.resolution, out=grads)
    return CostMaps._built(
        times=times, obstacle=obstacle, drivable=drivable, sdf=fields[:k], grad=grads[:k],
        origin=tuple(float(v) for v in config.origin), resolution=float(config.resolution),
        time_rule=config.time_rule, sdf_clip=float(config.sdf_clip), offroad_dist=fields[k:],
        offroad_grad=grads[k:],
    )  # fmt: skip


# --- 1. column masks ----------------------------------------------------------------


def bev_masks(occ: np.ndarray, config: CostMapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle and drivable column masks (K, X, Y) bool of occupancy (K, X, Y, Z) uint8
    (each frame in its own ego frame; module docstring)."""
    code = padded_bev_codes(_validate_occ(occ), config)[:, 1:-1, 1:-1]
    return (code & _OBSTACLE_BIT).astype(bool), (code & _DRIVABLE_BIT).astype(bool)


def padded_bev_codes(occ: np.ndarray, config: CostMapConfig) -> np.ndarray:
    """(K, X + 2, Y + 2) uint8: bit 0 obstacle column, bit 1 drivable column, inside a
    one-cell ring of ``_UNKNOWN_CODE`` (what the warp reads outside the source grid).

    Fast path (Z a multiple of 8): each column's 8-layer groups that touch the height
    band are read as uint64 words and tested against the runs of consecutive class
    ids of each group at once, byte-parallel
    (:func:`occplan.costmap.kernels.column_codes`, which also finds class ids out of
    range in the same pass). Otherwise :func:`bev_masks_reference`. Raises
    :class:`DataError` if ``occ`` holds a class id >= NUM_CLASSES.
    """
    k, nx, ny, nz = occ.shape
    z_lo, z_hi = height_band(nz, config)
    if nz % _LAYERS_PER_WORD:
        _check_class_ids(occ)
        obstacle, drivable = bev_masks_reference(occ, config)
        code = np.full((k, nx + 2, ny + 2), _UNKNOWN_CODE, dtype=np.uint8)
        code[:, 1:-1, 1:-1] = obstacle.view(np.uint8) | (drivable.view(np.uint8) << 1)
        return code
    band = np.zeros(nz, dtype=np.uint8)
    band[z_lo:z_hi] = 0x80
    runs, bits = [], []
    for bit, classes in ((_OBSTACLE_BIT, config.obstacle_classes),
                         (_DRIVABLE_BIT, config.drivable_classes)):  # fmt: skip
        for run in _class_runs(classes):
            runs.append(run)
            bits.append(bit)
    words = np.ascontiguousarray(occ).view(np.uint64)  # (K, X, Y, Z / 8)
    code = np.empty((k, nx + 2, ny + 2), dtype=np.uint8)
    runs = np.array(runs, dtype=np.int64).reshape(-1, 2)  # (R, 2) first, last class id
    bad = column_codes(words, band.view(np.uint64), runs, np.array(bits, dtype=np.uint8),
                       _UNKNOWN_CODE, NUM_CLASSES, code)  # fmt: skip
    if bad:
        _check_class_ids(occ)
    return code


def padded_mask_codes(obstacle: np.ndarray) -> np.ndarray:
    """(K, X + 2, Y + 2) uint8 codes of obstacle column masks (K, X, Y) bool (each frame in
    its own ego frame) for :func:`warp_bev`, as :func:`padded_bev_codes` makes them from
    occupancy (no drivable bit inside the grid)."""
    obstacle = np.asarray(obstacle)
    if obstacle.dtype != np.bool_ or obstacle.ndim != 3:
        raise DataError(f"padded_mask_codes: expected (K, X, Y) bool, got {obstacle.dtype} "
                        f"{obstacle.shape}")  # fmt: skip
    k, nx, ny = obstacle.shape
    code = np.full((k, nx + 2, ny + 2), _UNKNOWN_CODE, dtype=np.uint8)
    code[:, 1:-1, 1:-1] = obstacle.view(np.uint8) * _OBSTACLE_BIT
    return code


def bev_masks_reference(occ: np.ndarray, config: CostMapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Plain numpy formulation of :func:`bev_masks` (class look-up table per voxel)."""
    z_lo, z_hi = height_band(occ.shape[-1], config)
    band = occ[..., z_lo:z_hi]
    obstacle = np.isin(band, config.obstacle_classes).any(axis=-1)
    drivable = np.isin(band, config.drivable_classes).any(axis=-1)
    return obstacle, drivable


def height_band(nz: int, config: CostMapConfig) -> tuple[int, int]:
    """[lo, hi) of the voxel layers whose centres lie in [z_min, z_max] (ego frame)."""
    centers = config.source_grid_min[2] + config.source_voxel_size * (np.arange(nz) + 0.5)
    sel = np.flatnonzero((centers >= config.z_min - 1e-9) & (centers <= config.z_max + 1e-9))
    if sel.size == 0:
        raise ConfigError(
            f"CostMapConfig: height band [{config.z_min}, {config.z_max}] m holds no voxel "
            f"centre of the {nz}-layer source grid"
        )
    return int(sel[0]), int(sel[-1]) + 1


def _class_runs(classes: tuple[int, ...]) -> list[tuple[int, int]]:
    """Sorted class ids as maximal runs of consecutive ids [(first, last), ...]."""
    runs: list[tuple[int, int]] = []
    for c in sorted(classes):
        if runs and c == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], c)
        else:
            runs.append((c, c))
    return runs


# --- 2. warp ------------------------------------------------------------------------


def warp_bev(
    padded: np.ndarray, poses: np.ndarray, config: CostMapConfig, out: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour inverse warp of BEV codes (:func:`padded_bev_codes`: (K, X + 2,
    Y + 2) uint8, bit 0 obstacle, bit 1 drivable, frame k in its ego frame, with a ring
    of the code of cells outside the grid) onto the planning-frame output grid:
    obstacle and drivable masks (K, H, W) bool (module docstring), written into
    ``out`` (2, K, H, W) bool if given."""
    padded = _validate_padded(padded)
    k = padded.shape[0]
    h, w = config.shape
    scale = float(1 << _FIXED_BITS) / config.source_voxel_size
    x = config.x_range[0] + config.resolution * (np.arange(h) + 0.5)  # (H,) planning frame
    y = config.y_range[0] + config.resolution * (np.arange(w) + 0.5)  # (W,)
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])[:, None]  # (K, 1)
    c, s = np.cos(yaw), np.sin(yaw)
    dx = x[None, :] - poses[:, 0, 3][:, None]  # (K, H)
    dy = y[None, :] - poses[:, 1, 3][:, None]  # (K, W)
    # p_ego_k = R_k^T (p_plan - t_k); index into the padded source grid
    # = (p_ego_k - grid_min) / voxel + 1: the sum of a term in i and a term in j, each
    # rounded to fixed point.
    one = float(1 << _FIXED_BITS)
    terms = [np.rint((c * dx - config.source_grid_min[0]) * scale) + one,  # u_i (K, H)
             np.rint(s * dy * scale),  # u_j (K, W)
             np.rint((-s * dx - config.source_grid_min[1]) * scale) + one,  # v_i (K, H)
             np.rint(c * dy * scale)]  # v_j (K, W)  # fmt: skip
    u_i, u_j, v_i, v_j = (a.astype(np.int64) for a in terms)
    if out is None:
        out = np.empty((2, k, h, w), dtype=bool)
    warp_codes(np.ascontiguousarray(padded), u_i, u_j, v_i, v_j, _FIXED_BITS, out)
    return out[0], out[1]


def _carve(specs: list[tuple[tuple[int, ...], type]]) -> list[np.ndarray]:
    """Arrays of the given (shape, dtype) as 64-byte aligned views of one allocation."""
    sizes = [int(np.prod(shape)) * np.dtype(dt).itemsize for shape, dt in specs]
    offsets = np.cumsum([0] + [(n + 63) // 64 * 64 for n in sizes])
    block = np.empty(int(offsets[-1]) + 64, dtype=np.uint8)
    start = (-block.ctypes.data) % 64
    return [block[start + o : start + o + n].view(dt).reshape(shape)
            for (shape, dt), o, n in zip(specs, offsets[:-1], sizes, strict=True)]  # fmt: skip


# --- validation ---------------------------------------------------------------------


def _validate_occ(occ) -> np.ndarray:
    if not isinstance(occ, np.ndarray):
        raise DataError(f"build_costmaps: occ must be a numpy array, got {type(occ).__name__}")
    if occ.dtype != np.uint8:
        raise DataError(f"build_costmaps: occ dtype {occ.dtype}, expected uint8 class ids")
    if occ.ndim != 4 or min(occ.shape) == 0:
        raise DataError(
            f"build_costmaps: occ shape {occ.shape}, expected (K, X, Y, Z) with K >= 1, e.g. "
            f"(6, {GRID_SHAPE[0]}, {GRID_SHAPE[1]}, {GRID_SHAPE[2]})"
        )
    return occ


def _validate_padded(padded) -> np.ndarray:
    """Codes from :func:`padded_bev_codes`: (K, X + 2, Y + 2) uint8 whose one-cell ring is
    ``_UNKNOWN_CODE`` (codes without the ring would warp one cell off)."""
    if not isinstance(padded, np.ndarray) or padded.dtype != np.uint8 or padded.ndim != 3 \
            or min(padded.shape[1:]) < 3:
        raise DataError(f"warp_bev: expected padded_bev_codes output, (K, X + 2, Y + 2) uint8, "
                        f"got {getattr(padded, 'dtype', type(padded).__name__)} "
                        f"{getattr(padded, 'shape', '')}")  # fmt: skip
    ring = (padded[:, 0], padded[:, -1], padded[:, :, 0], padded[:, :, -1])
    if any(np.any(edge != _UNKNOWN_CODE) for edge in ring):
        raise DataError("warp_bev: codes lack the ring of unknown cells around each frame: "
                        "pass padded_bev_codes(occ, config), not the bare column codes")
    return padded


def _check_class_ids(occ: np.ndarray):
    top = int(occ.max())
    if top >= NUM_CLASSES:
        raise DataError(f"build_costmaps: occ holds class id {top}, expected 0..{NUM_CLASSES - 1}")


def _validate_poses(poses, k: int) -> np.ndarray:
    poses = _as_array(poses, "build_costmaps: poses", np.float64, shape=(k, 4, 4))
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
    far = np.flatnonzero(np.abs(poses[:, :2, 3]).max(axis=1) > MAX_POSE_TRANSLATION)
    if far.size:
        raise DataError(
            f"build_costmaps: poses[{far.tolist()}] translate by more than "
            f"{MAX_POSE_TRANSLATION} m: expected T_plan_ego_k within one planning horizon "
            "(global poses passed by mistake?)"
        )
    return poses
