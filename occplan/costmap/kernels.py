"""Compiled (numba ``njit``) loops of the cost-map build: column codes, warp, signed
distance, gradient.

Each stage is a few passes over K x 200 x 200 cells. Every loop here is written so
that it vectorises: the innermost loop runs over a contiguous array (or views of
one, so that every index is the loop counter), without branches on the data and
without a table look-up, except the final gathers (the warp's source cell, the
distance code's metres). Same results as the numpy formulations they replace:
the warp uses the same fixed-point indices, the distance the same capped squared
distances and code table, the gradient the same float32 operations
(``tests/test_costmap.py`` checks them against scipy's EDT, ``np.gradient``,
the plain numpy column masks and moving boxes). ``cache=True``: compiled once per
install.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from occplan.jitcache import cache_available

_JIT = {"cache": cache_available(lambda: None), "nogil": True}  # occplan/jitcache.py
_HIGH_BITS = np.uint64(0x8080808080808080)  # bit 7 of each of the 8 bytes of a word
_LOW_BITS = np.uint64(0x0101010101010101)  # 1 in each byte
_FUSED_OFFSETS = 5  # distance offsets |d| <= 5 handled in one loop (the default clip radius)


# --- 1. column codes ------------------------------------------------------------------


@njit(**_JIT)
def column_codes(words, band, runs, bits, unknown, limit, code):
    """BEV codes of occupancy columns, padded: code (K, X + 2, Y + 2) uint8 gets, inside
    the ring, ``bits[q]`` for every run q of class ids (``runs[q] = (first, last)``,
    inclusive, < 128) that occurs in a band byte of the column; the one-cell ring
    around each frame gets ``unknown``. Returns the number of words holding a byte
    >= ``limit`` (<= 128; the codes are valid only if it is 0).

    ``words`` (K, X, Y, NW) uint64 is the occupancy (K, X, Y, Z) uint8 read as NW =
    Z / 8 words per column; ``band[w]`` has bit 7 set in the bytes of word w whose
    layers lie in the height band. Per byte x < 128, exactly (no carries cross bytes):
    ``x >= a`` is bit 7 of ``(x | 0x80) - a`` and ``x <= b`` bit 7 of
    ``(b | 0x80) - x``; a column hits a run if any band byte has both. A byte is
    >= limit if bit 7 is set in it or in ``(x | 0x80) - limit``.
    """
    k, nx, ny, nw = words.shape
    word = np.empty(ny, np.uint64)  # one word of each column of a row, contiguous
    at_least = np.uint64(limit) * _LOW_BITS
    bad = 0
    for f in range(k):
        out = code[f]
        out[0, :] = unknown
        out[nx + 1, :] = unknown
        for x in range(nx):
            row = out[x + 1, 1 : ny + 1]
            out[x + 1, 0] = unknown
            out[x + 1, ny + 1] = unknown
            row[:] = 0
            src = words[f, x]
            every = src.reshape(ny * nw)  # all layers of the row's columns
            for j in range(ny * nw):
                v = every[j]
                bad += ((v | ((v | _HIGH_BITS) - at_least)) & _HIGH_BITS) != 0
            for w in range(nw):
                in_band = band[w]
                if in_band == 0:
                    continue
                for j in range(ny):
                    word[j] = src[j, w]
                for q in range(runs.shape[0]):
                    first = np.uint64(runs[q, 0]) * _LOW_BITS
                    last = (np.uint64(runs[q, 1]) * _LOW_BITS) | _HIGH_BITS
                    bit = bits[q]
                    for j in range(ny):
                        v = word[j]
                        hit = ((v | _HIGH_BITS) - first) & (last - v) & in_band
                        row[j] |= bit * np.uint8(hit != 0)
    return bad


# --- 2. warp ----------------------------------------------------------------------


@njit(**_JIT)
def warp_codes(padded, u_i, u_j, v_i, v_j, shift, out):
    """Nearest-neighbour gather of BEV codes: out (2, K, H, W) bool (bit 0, bit 1 of the
    code) from ``padded`` (K, X + 2, Y + 2) uint8, the codes of each source frame with
    a one-cell ring (the code of cells outside the grid).

    The padded source index of output cell (k, i, j) is
    ``(u_i[k, i] + u_j[k, j]) >> shift`` (x) and ``(v_i[k, i] + v_j[k, j]) >> shift``
    (y), int64 fixed point, clipped into the padded grid (so that every cell outside
    reads the ring). Per output row: the flat source indices, the gather, then the
    two bits (three loops, two of which vectorise).
    """
    k, px, py = padded.shape
    h, w = u_i.shape[1], u_j.shape[1]
    index = np.empty(w, np.int64)
    codes = np.empty(w, np.uint8)
    one = np.uint8(1)
    bit0, bit1 = out[0].view(np.uint8), out[1].view(np.uint8)
    for f in range(k):
        flat = padded[f].reshape(px * py)
        uj, vj = u_j[f], v_j[f]
        for i in range(h):
            ui, vi = u_i[f, i], v_i[f, i]
            for j in range(w):
                ix = min(max((ui + uj[j]) >> shift, 0), px - 1)
                iy = min(max((vi + vj[j]) >> shift, 0), py - 1)
                index[j] = ix * py + iy
            for j in range(w):
                codes[j] = flat[index[j]]
            o0, o1 = bit0[f, i], bit1[f, i]
            for j in range(w):
                o0[j] = codes[j] & one
                o1[j] = (codes[j] >> one) & one


# --- 3. signed distance -------------------------------------------------------------


@njit(**_JIT)
def _min_offsets_fused(dst, s0, m1, p1, m2, p2, m3, p3, m4, p4, m5, p5, c1, c2, c3, c4, c5):
    """dst = min(s0, min(m_d, p_d) + c_d for d = 1..5), uint8, views of equal length."""
    for k in range(dst.shape[0]):
        a = s0[k]
        a = min(a, np.uint8(min(m1[k], p1[k]) + c1))
        a = min(a, np.uint8(min(m2[k], p2[k]) + c2))
        a = min(a, np.uint8(min(m3[k], p3[k]) + c3))
        a = min(a, np.uint8(min(m4[k], p4[k]) + c4))
        a = min(a, np.uint8(min(m5[k], p5[k]) + c5))
        dst[k] = a


@njit(**_JIT)
def _min_shifted(dst, src, add):
    """dst[k] = min(dst[k], src[k] + add), uint8, for views of equal length (the offset is
    in the views, so every index is the loop counter: the loop vectorises)."""
    for k in range(dst.shape[0]):
        dst[k] = min(dst[k], np.uint8(src[k] + add))


@njit(**_JIT)
def _min_offsets(dst, src, lo, hi, r, step, squared, saturated):
    """dst[lo:hi] = min over |d| <= r of src[k + d * step] + cost(d), cost d^2 if
    ``squared`` else |d|; src must be valid on [lo - r step, hi + r step).

    Offsets up to 5 in one loop (the views of offsets beyond r read ``saturated``, a
    buffer of 127: no sum that matters exceeds 127, and 127 + 25 does not wrap); the
    rest, for radii beyond 5, one loop per offset pair.
    """
    n = hi - lo
    views = []
    cost = np.zeros(_FUSED_OFFSETS, np.uint8)
    for d in range(1, _FUSED_OFFSETS + 1):
        cost[d - 1] = d * d if squared else d
        if d <= r:
            s = d * step
            views.append((src[lo - s : hi - s], src[lo + s : hi + s]))
        else:
            views.append((saturated[:n], saturated[:n]))
    (m1, p1), (m2, p2), (m3, p3), (m4, p4), (m5, p5) = views
    _min_offsets_fused(dst[lo:hi], src[lo:hi], m1, p1, m2, p2, m3, p3, m4, p4, m5, p5,
                       cost[0], cost[1], cost[2], cost[3], cost[4])  # fmt: skip
    for d in range(_FUSED_OFFSETS + 1, r + 1):
        s, c = d * step, np.uint8(d * d if squared else d)
        _min_shifted(dst[lo:hi], src[lo - s : hi - s], c)
        _min_shifted(dst[lo:hi], src[lo + s : hi + s], c)


@njit(**_JIT)
def _targets(mask_row, to_true, to_false, cap):
    """Row initialisation: 0 on the target cells of each side, cap elsewhere (mask 0/1)."""
    for j in range(mask_row.shape[0]):
        v = mask_row[j]
        to_true[j] = cap - cap * v
        to_false[j] = cap * v


@njit(**_JIT)
def _square(a):
    for k in range(a.shape[0]):
        a[k] = a[k] * a[k]


@njit(**_JIT)
def _side_codes(code, own, d2_true, d2_false, top):
    """code = d2 to the other side, capped at ``top``, | 128 on True cells (``own`` = 0
    exactly there: a True cell's distance to the True side)."""
    for k in range(code.shape[0]):
        inside = own[k] == 0
        code[k] = (min(d2_false[k], top) | np.uint8(128)) if inside else min(d2_true[k], top)


@njit(**_JIT)
def _gather(out, index, table):
    for j in range(out.shape[0]):
        out[j] = table[index[j]]


@njit(**_JIT)
def signed_distance_codes(masks, r, table, out):
    """Signed distance of each map of masks (N, H, W) uint8 0/1 into out (N, H, W)
    float32: ``table[d2 | 128 * inside]`` with d2 the squared distance [cells^2] from
    the cell to the nearest cell of the other side (1 for a 0 cell and vice versa),
    exact up to r^2 + (r + 1)^2 and capped above (at 127); cells beyond the border
    belong to neither side. r <= 10.

    Separable, uint8, on a flat padded layout (r rows of gap cells above and below
    the map, r gap cells before each row) so that every pass is a shift of the whole
    map by whole rows or cells with nothing wrapping: per side, the 1D distance along
    x capped at r + 1 (min over row offsets |d| <= r of the target map + |d|),
    squared; then along y the min over offsets |d| <= r of that + d^2; then the code
    of each cell's side and one table look-up.
    """
    n, h, w = masks.shape
    stride = w + r  # a row and the r gap cells after it
    base = r * stride + r  # r gap rows, then the gap before row 0
    size = base + (h + r) * stride
    cap = np.uint8(r + 1)
    top = np.uint8(127)
    t_in, f_in = np.full(size, cap, np.uint8), np.full(size, cap, np.uint8)  # 0 on targets
    t_x, f_x = np.full(size, cap, np.uint8), np.full(size, cap, np.uint8)  # along x, squared
    saturated = np.full(size, top, np.uint8)
    code = np.empty(size, np.uint8)
    lo, hi = base - r, base + h * stride  # rows and their gaps: what the y pass reads
    for m in range(n):
        mk = masks[m]
        for i in range(h):
            o = base + i * stride
            _targets(mk[i], t_in[o : o + w], f_in[o : o + w], cap)
        _min_offsets(t_x, t_in, lo, hi, r, stride, False, saturated)
        _min_offsets(f_x, f_in, lo, hi, r, stride, False, saturated)
        _square(t_x[lo:hi])
        _square(f_x[lo:hi])
        end = hi - r  # the y pass writes rows and the gaps between them into *_in
        _min_offsets(t_in, t_x, base, end, r, 1, True, saturated)
        _min_offsets(f_in, f_x, base, end, r, 1, True, saturated)
        _side_codes(code[base:end], t_x[base:end], t_in[base:end], f_in[base:end], top)
        for i in range(h):
            o = base + i * stride
            _gather(out[m, i], code[o : o + w], table)
        t_in[base:end] = cap  # the gaps between rows back to cap for the next map
        f_in[base:end] = cap


# --- 4. gradient --------------------------------------------------------------------


@njit(**_JIT)
def gradient_maps(field, half, out):
    """d field / d(x, y) of maps (N, H, W) float32 into out (N, H, W, 2) float32:
    ``(f[i+1] - f[i-1]) * half`` inside (half = 0.5 / resolution, float32), one-sided
    ``(f[1] - f[0]) * half * 2`` at the borders (as ``np.gradient``); H, W >= 2.
    Per row: both components into contiguous rows, then interleaved."""
    n, h, w = field.shape
    two = np.float32(2.0)
    gx = np.empty(w, np.float32)
    gy = np.empty(w, np.float32)
    for m in range(n):
        f = field[m]
        for i in range(h):
            row, o = f[i], out[m, i].reshape(2 * w)
            if i == 0:
                a, b, scale = f[1], f[0], half * two
            elif i == h - 1:
                a, b, scale = f[h - 1], f[h - 2], half * two
            else:
                a, b, scale = f[i + 1], f[i - 1], half
            for j in range(w):
                gx[j] = (a[j] - b[j]) * scale
            gy[0] = (row[1] - row[0]) * half * two
            gy[w - 1] = (row[w - 1] - row[w - 2]) * half * two
            left, right, mid = row[: w - 2], row[2:], gy[1 : w - 1]
            for j in range(w - 2):
                mid[j] = (right[j] - left[j]) * half
            for j in range(w):
                o[2 * j] = gx[j]
                o[2 * j + 1] = gy[j]


# --- 5. container checks ------------------------------------------------------------


@njit(**_JIT)
def nonfinite_count(bits, exponent):
    """Number of inf / NaN values in a float array read as unsigned integers of its width
    (``bits``, 1D): values whose exponent bits (the mask ``exponent``) are all set."""
    n = 0
    for k in range(bits.shape[0]):
        n += (bits[k] & exponent) == exponent
    return n


@njit(**_JIT)
def signed_field_errors(dist, region, limit):
    """(sign errors, values beyond limit) of a finite signed distance field ``dist`` (M,)
    float32 and its region ``region`` (M,) uint8 0/1: cells where ``dist < 0`` differs
    from the region, and cells with ``|dist| > limit``."""
    sign = 0
    beyond = 0
    for k in range(dist.shape[0]):
        v = dist[k]
        sign += (v < 0) != (region[k] != 0)
        beyond += abs(v) > limit
    return sign, beyond
