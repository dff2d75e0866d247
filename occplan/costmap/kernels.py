"""Compiled (numba ``njit``) loops of the cost-map build: warp, signed distance, gradient.

Each stage is a few passes over K x 200 x 200 cells. The numpy formulations
(uint8 shift-and-min passes, fixed-point index arithmetic, shifted slices)
were each already vectorised, but made several passes and temporaries per
stage; a compiled loop makes one pass per output with the data in cache. Same
results: the warp uses the same fixed-point indices, the distance the same
capped squared distances and code table, the gradient the same float32
operations (``tests/test_costmap.py`` checks them against scipy's EDT,
``np.gradient`` and moving boxes). ``cache=True``: compiled once per install.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True}


@njit(**_JIT)
def warp_codes(code_src, u_i, u_j, v_i, v_j, shift, unknown, out):
    """Nearest-neighbour gather of BEV codes: out (2, K, H, W) bool (bit 0, bit 1 of the
    code) from code_src (K, X, Y) uint8.

    The source index of output cell (k, i, j) is ``(u_i[k, i] + u_j[k, j]) >> shift``
    (x) and ``(v_i[k, i] + v_j[k, j]) >> shift`` (y), int64 fixed point, on the source
    grid padded by one ring; indices are clipped into the padded grid, and the ring
    reads ``unknown``.
    """
    k, nx, ny = code_src.shape
    h, w = u_i.shape[1], u_j.shape[1]
    px, py = nx + 1, ny + 1  # last index of the padded grid
    for f in range(k):
        src, uj, vj = code_src[f], u_j[f], v_j[f]
        for i in range(h):
            ui, vi = u_i[f, i], v_i[f, i]
            o0, o1 = out[0, f, i], out[1, f, i]
            for j in range(w):
                ix = min(max((ui + uj[j]) >> shift, 0), px)
                iy = min(max((vi + vj[j]) >> shift, 0), py)
                if ix == 0 or iy == 0 or ix == px or iy == py:
                    c = unknown
                else:
                    c = src[ix - 1, iy - 1]
                o0[j] = (c & 1) != 0
                o1[j] = (c & 2) != 0


@njit(**_JIT)
def _min_shifted(dst, src, add):
    """dst[k] = min(dst[k], src[k] + add), uint8, for views of equal length (the offset is
    in the views, so every index is the loop counter: the loop vectorises)."""
    for k in range(dst.shape[0]):
        dst[k] = min(dst[k], np.uint8(src[k] + add))


@njit(**_JIT)
def _row_distance(g, tmp, r):
    """Row g (W,) uint8, 0 on target cells and r + 1 elsewhere -> the 1D distance to the
    nearest target, capped at r + 1: shifts 1, 2, 4, ... (< 2 (r + 1)) both ways."""
    w = g.shape[0]
    s = 1
    while s <= r and s < w:  # (a shift beyond the row reaches nothing)
        tmp[:] = g
        _min_shifted(g[s:], tmp[: w - s], np.uint8(s))
        _min_shifted(g[: w - s], tmp[s:], np.uint8(s))
        s *= 2


@njit(**_JIT)
def signed_distance_codes(masks, r, table, out):
    """Signed distance of each map of masks (N, H, W) bool into out (N, H, W) float32:
    ``table[d2 | 128 * inside]`` with d2 the squared distance [cells^2] from the cell to
    the nearest cell of the other side (True for a False cell and vice versa), exact up
    to r^2 + (r + 1)^2 and capped above (at 127); cells beyond the border belong to
    neither side.

    Separable, uint8: per row and side the 1D distance along y to the nearest cell of
    that side, capped at r + 1 (:func:`_row_distance`, on a row that stays in the
    first-level cache), squared; then per cell the minimum over row offsets |di| <= r
    of g^2 + di^2 (shifts of the flat map by whole rows: nothing wraps); then one
    table look-up per cell for its side. Loops run over views (:func:`_min_shifted`).
    """
    n, h, w = masks.shape
    size = h * w
    cap = np.uint8(r + 1)
    zero = np.uint8(0)
    top = np.uint8(127)
    g_t = np.empty((h, w), np.uint8)  # 1D, then squared distance to the nearest True cell
    g_f = np.empty((h, w), np.uint8)  # ... to the nearest False cell
    d_t = np.empty((h, w), np.uint8)  # squared distances
    d_f = np.empty((h, w), np.uint8)
    tmp = np.empty(w, np.uint8)
    for m in range(n):
        mk = masks[m]
        for i in range(h):
            row, gt, gf = mk[i], g_t[i], g_f[i]
            for j in range(w):
                gt[j] = zero if row[j] else cap
                gf[j] = cap if row[j] else zero
            _row_distance(gt, tmp, r)
            _row_distance(gf, tmp, r)
            for j in range(w):
                gt[j] = gt[j] * gt[j]
                gf[j] = gf[j] * gf[j]
        ft, ff = g_t.reshape(size), g_f.reshape(size)
        dt, df = d_t.reshape(size), d_f.reshape(size)
        dt[:] = ft
        df[:] = ff
        for di in range(1, min(r, h - 1) + 1):
            shift, dd = di * w, np.uint8(di * di)
            _min_shifted(dt[shift:], ft[: size - shift], dd)
            _min_shifted(dt[: size - shift], ft[shift:], dd)
            _min_shifted(df[shift:], ff[: size - shift], dd)
            _min_shifted(df[: size - shift], ff[shift:], dd)
        for i in range(h):
            row, rt, rf, o = mk[i], d_t[i], d_f[i], out[m, i]
            for j in range(w):
                if row[j]:
                    o[j] = table[min(rf[j], top) | 128]
                else:
                    o[j] = table[min(rt[j], top)]


@njit(**_JIT)
def gradient_maps(field, half, out):
    """d field / d(x, y) of maps (N, H, W) float32 into out (N, H, W, 2) float32:
    ``(f[i+1] - f[i-1]) * half`` inside (half = 0.5 / resolution, float32), one-sided
    ``(f[1] - f[0]) * half * 2`` at the borders (as ``np.gradient``); H, W >= 2."""
    n, h, w = field.shape
    two = np.float32(2.0)
    for m in range(n):
        f = field[m]
        for i in range(h):
            row, o = f[i], out[m, i]
            if i == 0:
                a, b, scale = f[1], f[0], half * two
            elif i == h - 1:
                a, b, scale = f[h - 1], f[h - 2], half * two
            else:
                a, b, scale = f[i + 1], f[i - 1], half
            for j in range(w):
                o[j, 0] = (a[j] - b[j]) * scale
            o[0, 1] = (row[1] - row[0]) * half * two
            o[w - 1, 1] = (row[w - 1] - row[w - 2]) * half * two
            left, right, mid = row[: w - 2], row[2:], o[1 : w - 1]
            for j in range(w - 2):
                mid[j, 1] = (right[j] - left[j]) * half
