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
radius, in compiled uint8 passes per map (:func:`occplan.costmap.kernels.signed_distance_codes`),
where r = floor(clip / resolution + 0.5) bounds the offsets of every distance that
does not saturate:

1. along axis 0 (x), the 1D distance g to the nearest cell of each side, capped
   at ``r + 1`` cells (``min_{|di| <= r}`` of the side's target map + |di|);
2. along axis 1 (y), ``d2(j) = min_{|dj| <= r} g(j + dj)^2 + dj^2``;
3. one table look-up turns (squared distance, side) into the clipped metres.

It equals scipy's exact EDT wherever the distance is within the clip radius
(tests check this). :func:`signed_distance_reference` is the independent scipy
computation, also used when the clip radius exceeds what the code table holds.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from occplan.costmap.kernels import gradient_maps, signed_distance_codes

MAX_FAST_RADIUS = 10  # [cells] then lim2 < 128: every squared distance below the clip is a code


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
    maps = maps.view(np.uint8)  # 0 / 1: the kernel computes with the values
    signed_distance_codes(maps, r, _code_table(resolution, clip, lim2), result.reshape(maps.shape))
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


@functools.lru_cache(maxsize=16)
def _code_table(resolution: float, clip: float, lim2: int) -> np.ndarray:
    """(256,) float32, read-only: code = squared distance [cells^2] | 128 if inside ->
    signed metres."""
    d2 = np.arange(256) & 127
    dist = np.clip(resolution * (np.sqrt(d2) - 0.5), 0.0, clip)
    dist[d2 > lim2] = clip  # not exact there, but saturated: lim2 from clip_radius
    inside = np.arange(256) >= 128
    table = np.where(inside, -dist, dist).astype(np.float32)
    table.flags.writeable = False
    return table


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
    maps = np.ascontiguousarray(f.reshape((-1,) + f.shape[-2:]))
    gradient_maps(maps, np.float32(0.5 / resolution), result.reshape(maps.shape + (2,)))
    return result
