"""Signed distance fields on BEV grids, and their gradients.

Convention (shared by every cost-map field): for a region R given as a mask of
cells, the signed distance of a cell is ``resolution * (d - 0.5)`` outside R and
``-resolution * (d - 0.5)`` inside, where ``d`` is the exact Euclidean distance
[cells] between the cell's centre and the nearest cell centre on the other side
(in R for a cell outside, outside R for a cell inside). The half-cell shift puts
the zero level of the bilinear interpolant on the boundary between an R cell and
a non-R cell: exact for grid-aligned edges, within half a cell otherwise. Values
saturate at +-clip. Cells beyond the grid border belong to neither side.

The fast path (:func:`signed_distance`) computes the distance only up to the clip
radius, with uint8 arithmetic vectorised over all maps at once:

1. along axis 1 (y), the 1D distance g to the nearest target cell, capped at
   ``r + 1`` cells, by doubling (shifts 1, 2, 4, ...: log2(r) passes);
2. along axis 0 (x), ``d2(i) = min_{|di| <= r} g(i + di)^2 + di^2`` (r passes),
   where r = floor(clip / resolution + 0.5) bounds the offsets of every distance
   that does not saturate;
3. one table look-up turns (squared distance, side) into the clipped metres.

It equals scipy's exact EDT wherever the distance is within the clip radius
(tests check this). :func:`signed_distance_reference` is the independent scipy
computation, also used when the clip radius exceeds what uint8 can hold.
"""

from __future__ import annotations

import math

import numpy as np

MAX_FAST_RADIUS = 10  # [cells] (r + 1)^2 + r^2 <= 255 and (r + 1)^2 < 128 keep uint8 exact
_CHUNK_MAPS = 8  # maps per block: keeps the uint8 working set in cache


def clip_radius(resolution: float, clip: float) -> tuple[int, int]:
    """(r, lim2): squared cell distances up to lim2 [cells^2] map below ``clip`` [m] and
    need exact values; they need offsets of at most r cells per axis. Every larger
    squared distance saturates at clip."""
    lim2 = math.floor((clip / resolution + 0.5) ** 2)
    return max(1, math.isqrt(lim2)), lim2


def signed_distance(
    mask: np.ndarray, resolution: float, clip: float, out: np.ndarray | None = None
) -> np.ndarray:
    """Signed distance [m] to the True region of masks (..., H, W) bool, > 0 outside.

    Module docstring for the convention; saturates at +-clip [m]. A map with no
    True cell is +clip everywhere, one with no False cell -clip. Returns float32
    of the mask's shape (written into ``out``, C-contiguous float32, if given).
    """
    mask = np.asarray(mask, dtype=bool)
    result = _output(out, mask.shape, np.float32, "signed_distance")
    r, lim2 = clip_radius(resolution, clip)
    if r > MAX_FAST_RADIUS or mask.ndim < 2:
        result[...] = signed_distance_reference(mask, resolution, clip)
        return result
    maps = np.ascontiguousarray(mask.reshape((-1,) + mask.shape[-2:]))  # (N, H, W)
    n, h, w = maps.shape
    table = _code_table(resolution, clip, lim2)
    out = result.reshape(n, h, w)
    per = max(1, _CHUNK_MAPS // 2)  # maps per block; each gives an outside and an inside map
    work = _Workspace(min(2 * per, 2 * n), h, w, r)
    code = np.empty((min(per, n), h, w), dtype=np.uint8)
    cap = np.uint8(r + 1)
    for c0 in range(0, n, per):
        m = maps[c0 : c0 + per]
        c = m.shape[0]
        g = work.padded[: 2 * c]
        g[...] = cap
        # outside: distance to the region (targets = mask); inside: to its complement
        np.multiply(~m, cap, out=g[:c, :h, :w], dtype=np.uint8, casting="unsafe")
        np.multiply(m, cap, out=g[c:, :h, :w], dtype=np.uint8, casting="unsafe")
        _squared_distance_inplace(g, r, work)
        cd = code[:c]
        np.bitwise_or(g[:c, :h, :w], g[c:, :h, :w], out=cd)  # one of the two is 0
        cd |= m.view(np.uint8) << 7  # _INSIDE_BIT
        # codes < 256 always index the table: mode="wrap" skips numpy's bounds-checked,
        # buffered path (about 40% faster here)
        np.take(table, cd, out=out[c0 : c0 + c], mode="wrap")
    return result


def _output(out, shape, dtype, name) -> np.ndarray:
    if out is None:
        return np.empty(shape, dtype=dtype)
    if out.shape != tuple(shape) or out.dtype != dtype or not out.flags.c_contiguous:
        raise ValueError(f"{name}: out must be C-contiguous {np.dtype(dtype)} {tuple(shape)}, "
                         f"got {out.dtype} {out.shape}")  # fmt: skip
    return out


def signed_distance_reference(mask: np.ndarray, resolution: float, clip: float) -> np.ndarray:
    """The same field as :func:`signed_distance` from scipy's exact EDT (slow, for tests
    and clip radii beyond the fast path)."""
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    flat = mask.reshape((-1,) + mask.shape[-2:])
    out = np.empty(flat.shape, dtype=np.float64)
    for n, m in enumerate(flat):
        if not m.any():
            out[n] = clip
        elif m.all():
            out[n] = -clip
        else:
            d_out = ndimage.distance_transform_edt(~m)
            d_in = ndimage.distance_transform_edt(m)
            out[n] = np.where(m, -resolution * (d_in - 0.5), resolution * (d_out - 0.5))
    return np.clip(out, -clip, clip).astype(np.float32).reshape(mask.shape)


def capped_squared_distance(targets: np.ndarray, r: int) -> np.ndarray:
    """Squared Euclidean distance [cells^2] from each cell centre to the nearest True
    cell of its map, for maps (N, H, W) bool; exact where <= r^2, otherwise some value
    in (r^2, (r + 1)^2]. Returns uint8 (N, H, W). Needs 1 <= r <= MAX_FAST_RADIUS."""
    if not 1 <= r <= MAX_FAST_RADIUS:
        raise ValueError(f"capped_squared_distance: r = {r} outside 1..{MAX_FAST_RADIUS}")
    n, h, w = targets.shape
    cap = np.uint8(r + 1)
    out = np.empty((n, h, w), dtype=np.uint8)
    work = _Workspace(min(_CHUNK_MAPS, n), h, w, r)
    for c0 in range(0, n, _CHUNK_MAPS):
        t = targets[c0 : c0 + _CHUNK_MAPS]
        g = work.padded[: t.shape[0]]
        g[...] = cap
        np.multiply(~t, cap, out=g[:, :h, :w], dtype=np.uint8, casting="unsafe")
        _squared_distance_inplace(g, r, work)
        out[c0 : c0 + t.shape[0]] = g[:, :h, :w]
    return out


class _Workspace:
    """uint8 scratch of (n, H + r, W + r) padded maps for :func:`_squared_distance_inplace`."""

    def __init__(self, n: int, h: int, w: int, r: int):
        self.padded = np.empty((n, h + r, w + r), dtype=np.uint8)
        self.shifted = np.empty_like(self.padded)
        self.squared = np.empty_like(self.padded)


def _squared_distance_inplace(g: np.ndarray, r: int, work: _Workspace) -> None:
    """Padded maps g (n, H + r, W + r) uint8, 0 on target cells and r + 1 elsewhere
    (pads included) -> squared distance [cells^2] to the nearest target, exact up to r^2.

    The pad cells hold the cap r + 1 and the maps are read as one flat array: a shift
    by s cells (phase 1) or by s rows (phase 2) is then one contiguous slice, and
    nothing travels from one row or map into the next within r.
    """
    m, _, wp = g.shape
    gf = g.reshape(-1)
    af = work.shifted[:m].reshape(-1)
    sq = work.squared[:m].reshape(-1)
    # 1. 1D distance along axis 2 (y), capped at r + 1, by doubling the shift.
    s = 1
    while s <= r:
        np.add(gf, np.uint8(s), out=af)
        np.minimum(gf[s:], af[:-s], out=gf[s:])
        np.minimum(gf[:-s], af[s:], out=gf[:-s])
        s *= 2
    # 2. min over row offsets di (axis 1, x) of g^2 + di^2.
    np.multiply(gf, gf, out=sq)
    gf[...] = sq
    for di in range(1, r + 1):
        rows = di * wp
        np.add(sq, np.uint8(di * di), out=af)
        np.minimum(gf[rows:], af[:-rows], out=gf[rows:])
        np.minimum(gf[:-rows], af[rows:], out=gf[:-rows])


def _code_table(resolution: float, clip: float, lim2: int) -> np.ndarray:
    """(256,) float32: code = squared distance [cells^2] | 128 if inside -> signed metres."""
    d2 = np.arange(256) & 127
    dist = np.clip(resolution * (np.sqrt(d2) - 0.5), 0.0, clip)
    dist[d2 > lim2] = clip  # not exact there, but saturated: lim2 from clip_radius
    inside = np.arange(256) >= 128
    return np.where(inside, -dist, dist).astype(np.float32)


def grid_gradient(
    field: np.ndarray, resolution: float, out: np.ndarray | None = None
) -> np.ndarray:
    """d field / d(x, y) of grids (..., H, W) on cells of ``resolution`` [m]: central
    differences inside, one-sided at the border (as ``np.gradient``). H, W >= 2.
    Returns (..., H, W, 2) float32, [field unit / m] (into ``out`` if given)."""
    f = np.asarray(field, dtype=np.float32)
    if f.ndim < 2 or f.shape[-1] < 2 or f.shape[-2] < 2:
        raise ValueError(f"grid_gradient: need (..., H, W) with H, W >= 2, got {f.shape}")
    result = _output(out, f.shape + (2,), np.float32, "grid_gradient")
    maps = f.reshape((-1,) + f.shape[-2:])
    out = result.reshape(maps.shape + (2,))
    half = np.float32(0.5 / resolution)
    for c0 in range(0, maps.shape[0], _CHUNK_MAPS):  # blocks of maps stay in cache
        m, o = maps[c0 : c0 + _CHUNK_MAPS], out[c0 : c0 + _CHUNK_MAPS]
        gx, gy = o[..., 0], o[..., 1]
        np.subtract(m[:, 2:], m[:, :-2], out=gx[:, 1:-1])
        np.subtract(m[:, 1], m[:, 0], out=gx[:, 0])
        np.subtract(m[:, -1], m[:, -2], out=gx[:, -1])
        np.subtract(m[:, :, 2:], m[:, :, :-2], out=gy[:, :, 1:-1])
        np.subtract(m[:, :, 1], m[:, :, 0], out=gy[:, :, 0])
        np.subtract(m[:, :, -1], m[:, :, -2], out=gy[:, :, -1])
        o *= half
        gx[:, 0] *= 2  # one-sided differences span one cell, not two
        gx[:, -1] *= 2
        gy[:, :, 0] *= 2
        gy[:, :, -1] *= 2
    return result
