"""Compiled inner loops of the MPC (numba ``njit``): the work done per iterate.

A solve evaluates the cost of, and linearises around, a handful of iterates of
N = 30 steps x D = 3 discs. Written with numpy, each of those is about a
hundred calls on arrays of a few dozen numbers, and the interpreter and call
overhead (2 - 25 us per call on the 2-core host) made up most of a solve;
here they are plain loops, compiled once. ``cache=True`` stores the machine
code beside this module's bytecode (or in numba's user cache when that is
read-only), so only the first process after an install compiles (about 20 s
for all kernels on the 2-core host). ``fastmath`` is off: results follow IEEE
arithmetic in the order written, within a few ulps of the numpy formulas
(``tests/test_mpc_kernels.py`` compares every kernel with an independent
numpy computation).

Layouts (float64 unless said):

* maps: flat views of :class:`occplan.costmap.CostMaps` arrays, K maps of
  H x W cells: ``sdf``, ``off`` (K*H*W,) float32, ``grad``, ``off_grad``
  (K*H*W, 2) float32; ``base0``, ``base1`` (M,) int: ``k * H * W`` of the map
  index pair that the time rule gives each query (equal unless ``union``);
  ``grid = (origin_x [m], origin_y [m], resolution [m], sdf_clip [m])``.
* ``fields`` (M, 6): sdf [m], d sdf / dx, d sdf / dy, off-road distance [m],
  d off / dx, d off / dy at M points (the bilinear lookup of
  :meth:`CostMaps.lookup` / :meth:`CostMaps.offroad_lookup`).
* ``lim`` (8,): ``(min_accel, max_accel, max_steer_rate, min_speed, max_speed,
  max_steer, wheelbase, steer_rate_speed)`` in SI units (:func:`limits_vector`).
* ``weights`` (12,): the :class:`controllers.problem.MPCWeights` fields in
  declaration order (:func:`weights_vector`).
* states (N+1, 5) ``(x, y, yaw, v, steer)``, controls (N, 2) ``(accel, steer_rate)``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numba import njit

from occplan.jitcache import cache_available

_JIT = {"cache": cache_available(lambda: None), "nogil": True}  # occplan/jitcache.py

# Indices into ``lim``.
(L_MIN_ACCEL, L_MAX_ACCEL, L_MAX_STEER_RATE, L_MIN_SPEED, L_MAX_SPEED, L_MAX_STEER, L_WHEELBASE,
 L_STEER_RATE_SPEED) = range(8)  # fmt: skip
# Indices into ``weights`` (MPCWeights declaration order).
(W_POSITION, W_YAW, W_SPEED, W_TERMINAL, W_ACCEL, W_STEER_RATE, W_JERK, W_STEER_ACCEL, W_LATERAL,
 W_CLEARANCE, W_OFFROAD, W_SLACK, W_ALONG) = range(13)  # fmt: skip
NUM_WEIGHTS = 13
# Order of the cost terms written by :func:`plan_cost`.
COST_TERMS = ("tracking", "effort", "smoothness", "lateral", "clearance", "offroad", "slack")


def limits_vector(limits) -> np.ndarray:
    """``lim`` (8,) of a :class:`controllers.vehicle.VehicleLimits`."""
    return np.array([limits.min_accel, limits.max_accel, limits.max_steer_rate,
                     limits.min_speed, limits.max_speed, limits.max_steer, limits.wheelbase,
                     limits.steer_rate_speed], dtype=np.float64)  # fmt: skip


def weights_vector(weights) -> np.ndarray:
    """``weights`` (13,) of a :class:`controllers.problem.MPCWeights`."""
    vec = np.array([getattr(weights, f.name) for f in dataclasses.fields(weights)], np.float64)
    if vec.shape != (NUM_WEIGHTS,):
        raise ValueError(f"weights_vector: expected {NUM_WEIGHTS} MPCWeights fields, got "
                         f"{vec.shape[0]}")  # fmt: skip
    return vec


@njit(inline="always", **_JIT)
def track_error(ex, ey, yaw_ref, along_scale):
    """Squared position error (ex, ey) [m] split at the reference heading yaw_ref [rad]:
    ``along_scale * along^2 + cross^2`` (:mod:`controllers.problem`, tracking term)."""
    c, s = math.cos(yaw_ref), math.sin(yaw_ref)
    along = c * ex + s * ey
    cross = c * ey - s * ex
    return along_scale * along * along + cross * cross


def track_matrices(yaw_ref: np.ndarray, along_scale: float) -> np.ndarray:
    """(N, 3) the entries (m_xx, m_xy, m_yy) of the symmetric matrix M_k with
    ``e' M_k e`` = :func:`track_error` at each reference heading yaw_ref (N,) [rad]."""
    c, s = np.cos(yaw_ref), np.sin(yaw_ref)
    return np.stack([along_scale * c * c + s * s, (along_scale - 1.0) * c * s,
                     along_scale * s * s + c * c], -1)  # fmt: skip


# --- cost-map lookup -------------------------------------------------------------------


@njit(inline="always", **_JIT)
def _cell_weights(px, py, h, w, grid):
    """Bilinear set-up of point (px, py) [m]: (flat cell of the lower corner, corner weights
    w00, w01, w10, w11, inside the map extent). Same convention as ``CostMaps._bilinear``:
    continuous cell-centre index, clamped to the outermost centres, lower corner capped at
    H-2 / W-2."""
    inv = 1.0 / grid[2]
    u = (px - grid[0]) * inv - 0.5
    v = (py - grid[1]) * inv - 0.5
    inside = u >= -0.5 and u <= h - 0.5 and v >= -0.5 and v <= w - 0.5
    u = min(max(u, 0.0), h - 1.0)
    v = min(max(v, 0.0), w - 1.0)
    i0 = min(int(u), max(h - 2, 0))
    j0 = min(int(v), max(w - 2, 0))
    fu, fv = u - i0, v - j0
    gu, gv = 1.0 - fu, 1.0 - fv
    return i0 * w + j0, gu * gv, gu * fv, fu * gv, fu * fv, inside


@njit(inline="always", **_JIT)
def _bilinear1(field, c, wdth, w00, w01, w10, w11):
    """Four-corner weighted sum of a flat field at cell c (row length wdth)."""
    return (w00 * field[c] + w01 * field[c + 1] + w10 * field[c + wdth]
            + w11 * field[c + wdth + 1])  # fmt: skip


@njit(inline="always", **_JIT)
def _bilinear6(cell, wdth, w00, w01, w10, w11, sdf, grad, off, off_grad, out, m):
    """out[m] = the four-corner weighted sum of the six fields at flat cell ``cell``."""
    c01, c10, c11 = cell + 1, cell + wdth, cell + wdth + 1
    out[m, 0] = _bilinear1(sdf, cell, wdth, w00, w01, w10, w11)
    out[m, 3] = _bilinear1(off, cell, wdth, w00, w01, w10, w11)
    for i in range(2):
        out[m, 1 + i] = (w00 * grad[cell, i] + w01 * grad[c01, i] + w10 * grad[c10, i]
                         + w11 * grad[c11, i])  # fmt: skip
        out[m, 4 + i] = (w00 * off_grad[cell, i] + w01 * off_grad[c01, i]
                         + w10 * off_grad[c10, i] + w11 * off_grad[c11, i])  # fmt: skip


@njit(inline="always", **_JIT)
def _lookup_point(px, py, b0, b1, union, sdf, grad, off, off_grad, h, w, grid, out, m, tmp):
    """Fields of point (px, py) [m] into out[m] (module docstring); tmp (1, 6) scratch.

    Outside the map extent the SDF is +sdf_clip with a zero gradient, the off-road
    distance extends the border (:func:`_cell_weights` clamps). Union rule: smaller
    SDF, larger off-road distance (ties keep the first map), each with its own gradient.
    """
    cell, w00, w01, w10, w11, inside = _cell_weights(px, py, h, w, grid)
    _bilinear6(b0 + cell, w, w00, w01, w10, w11, sdf, grad, off, off_grad, out, m)
    if union:
        _bilinear6(b1 + cell, w, w00, w01, w10, w11, sdf, grad, off, off_grad, tmp, 0)
        if tmp[0, 0] < out[m, 0]:
            out[m, 0], out[m, 1], out[m, 2] = tmp[0, 0], tmp[0, 1], tmp[0, 2]
        if tmp[0, 3] > out[m, 3]:
            out[m, 3], out[m, 4], out[m, 5] = tmp[0, 3], tmp[0, 4], tmp[0, 5]
    if not inside:
        out[m, 0], out[m, 1], out[m, 2] = grid[3], 0.0, 0.0


@njit(**_JIT)
def map_fields(xy, base0, base1, union, sdf, grad, off, off_grad, h, w, grid, out):
    """Fields (M, 6) into ``out`` at points xy (M, 2) [m], planning frame."""
    tmp = np.empty((1, 6))
    for m in range(xy.shape[0]):
        _lookup_point(xy[m, 0], xy[m, 1], base0[m], base1[m], union, sdf, grad, off, off_grad,
                      h, w, grid, out, m, tmp)  # fmt: skip
    return out


@njit(**_JIT)
def disc_fields(states, offsets, shifts, base0, base1, union, sdf, grad, off, off_grad, h, w,
                grid, out):  # fmt: skip
    """Fields (N*D, 6) into ``out`` at the disc centres of states 1..N (step-major):
    centre = rear axle + offset along the heading + fixed shift (``Footprint.centers``)."""
    tmp = np.empty((1, 6))
    d = offsets.shape[0]
    for k in range(states.shape[0] - 1):
        x, y, yaw = states[k + 1, 0], states[k + 1, 1], states[k + 1, 2]
        c, s = math.cos(yaw), math.sin(yaw)
        for j in range(d):
            m = k * d + j
            _lookup_point(x + c * offsets[j] + shifts[j, 0], y + s * offsets[j] + shifts[j, 1],
                          base0[m], base1[m], union, sdf, grad, off, off_grad, h, w, grid, out,
                          m, tmp)  # fmt: skip
    return out


@njit(inline="always", **_JIT)
def _values_point(px, py, b0, b1, union, sdf, off, h, w, grid):
    """(sdf, off-road distance) at point (px, py) [m]: the values of :func:`_lookup_point`."""
    cell, w00, w01, w10, w11, inside = _cell_weights(px, py, h, w, grid)
    s0 = _bilinear1(sdf, b0 + cell, w, w00, w01, w10, w11)
    o0 = _bilinear1(off, b0 + cell, w, w00, w01, w10, w11)
    if union:
        s0 = min(s0, _bilinear1(sdf, b1 + cell, w, w00, w01, w10, w11))
        o0 = max(o0, _bilinear1(off, b1 + cell, w, w00, w01, w10, w11))
    return (s0 if inside else grid[3]), o0


@njit(**_JIT)
def map_values(xy, base0, base1, union, sdf, off, h, w, grid, out):
    """SDF and off-road distance (M, 2) into ``out`` at points xy (M, 2) [m]: the values of
    :func:`map_fields` without the gradients (a third of the memory traffic)."""
    for m in range(xy.shape[0]):
        out[m, 0], out[m, 1] = _values_point(xy[m, 0], xy[m, 1], base0[m], base1[m], union, sdf,
                                             off, h, w, grid)  # fmt: skip
    return out


@njit(**_JIT)
def shifted_costs(states, ref, shifts, ramp, offsets, fixed, soft, base0, base1, union, sdf, off,
                  h, w, grid, dt, weights, radius, buffer, margin, out):  # fmt: skip
    """Position-tracking and map terms of laterally shifted copies of a plan, into out (C,).

    Candidate c moves state k of states (N+1, 5) by ``shifts[c] * ramp[k]`` [m] along the
    normal (-sin yaw, cos yaw), yaw unchanged; its cost is the tracking of positions
    against ref (N, 4) plus the clearance, off-road and slack terms at its disc centres
    (``controllers.problem.shifted_guess``). Discs: ``offsets`` (D,), ``fixed`` (D, 2)
    and ``soft`` (D,) of the ``Footprint``. The map bases are those of the N * D
    step-major disc queries.
    """
    n = states.shape[0] - 1
    d = offsets.shape[0]
    for c in range(shifts.shape[0]):
        pos = last = clear = offr = slack = 0.0
        for k in range(1, n + 1):
            yaw = states[k, 2]
            cs, sn = math.cos(yaw), math.sin(yaw)
            shift = shifts[c] * ramp[k]
            x, y = states[k, 0] - shift * sn, states[k, 1] + shift * cs
            ex, ey = x - ref[k - 1, 0], y - ref[k - 1, 1]
            last = track_error(ex, ey, ref[k - 1, 2], weights[W_ALONG])
            pos += last
            for j in range(d):
                m = (k - 1) * d + j
                sd, od = _values_point(x + cs * offsets[j] + fixed[j, 0],
                                       y + sn * offsets[j] + fixed[j, 1], base0[m], base1[m],
                                       union, sdf, off, h, w, grid)  # fmt: skip
                short = radius + buffer - sd
                if short > 0.0:
                    clear += soft[j] * short * short
                if od > 0.0:
                    offr += soft[j] * od * od
                if radius + margin - sd > 0.0:
                    slack += radius + margin - sd
        out[c] = (dt * weights[W_POSITION] * pos + weights[W_TERMINAL] * last
                  + dt * weights[W_CLEARANCE] * clear + dt * weights[W_OFFROAD] * offr
                  + weights[W_SLACK] * slack)  # fmt: skip
    return out


# --- vehicle model --------------------------------------------------------------------


@njit(inline="always", **_JIT)
def _clipped_step(x, y, yaw, v, s, accel, rate, dt, lim):
    """Clip (accel, rate) by the rule of :func:`saturated_rollout` at state (x, y, yaw, v, s)
    and take one bicycle step: returns (accel, rate, x, y, yaw, v, s)."""
    a_min, a_max, r_max = lim[L_MIN_ACCEL], lim[L_MAX_ACCEL], lim[L_MAX_STEER_RATE]
    v_min, v_max, s_max, wb = lim[L_MIN_SPEED], lim[L_MAX_SPEED], lim[L_MAX_STEER], lim[L_WHEELBASE]
    a_lo = max(a_min, min((v_min - v) / dt, a_max))
    a_hi = min(a_max, max((v_max - v) / dt, a_min))
    a = min(max(accel, a_lo), a_hi)
    v_top = max(v, v + dt * a, 1e-9)  # the step's higher speed: its steering-rate bound
    if v_top > lim[L_STEER_RATE_SPEED]:
        r_max = r_max * (lim[L_STEER_RATE_SPEED] / v_top) ** 2
    r_lo = max(-r_max, min((-s_max - s) / dt, r_max))
    r_hi = min(r_max, max((s_max - s) / dt, -r_max))
    r = min(max(rate, r_lo), r_hi)
    h = 0.5 * dt
    vm = v + h * a
    om = vm * math.tan(s + h * r) / wb
    ym = yaw + h * om
    return (a, r, x + dt * vm * math.cos(ym), y + dt * vm * math.sin(ym), yaw + dt * om,
            v + dt * a, s + dt * r)  # fmt: skip


@njit(**_JIT)
def saturated_rollout(x0, controls, dt, lim, u_out, x_out):
    """Clip controls (N, 2) step by step so speed and steering stay within ``lim`` and
    roll the bicycle model out from x0 (5,): ``u_out`` (N, 2), ``x_out`` (N+1, 5).

    Per step: accel within [min_accel, max_accel] and such that the next speed stays
    in [min_speed, max_speed]; steering rate within +-max_steer_rate (lowered above
    steer_rate_speed, :func:`controllers.vehicle.steer_rate_bound`, at the step's higher
    speed) and such that the next steering stays within +-max_steer (a start outside those bounds is
    brought back as fast as the rate limits allow); then the step of
    :func:`controllers.vehicle.bicycle_step` (midpoint rule). Controls inside the
    limits pass unchanged.
    """
    x, y, yaw, v, s = x0[0], x0[1], x0[2], x0[3], x0[4]
    for i in range(5):
        x_out[0, i] = x0[i]
    for k in range(controls.shape[0]):
        a, r, x, y, yaw, v, s = _clipped_step(x, y, yaw, v, s, controls[k, 0], controls[k, 1],
                                              dt, lim)  # fmt: skip
        u_out[k, 0], u_out[k, 1] = a, r
        x_out[k + 1, 0], x_out[k + 1, 1], x_out[k + 1, 2] = x, y, yaw
        x_out[k + 1, 3], x_out[k + 1, 4] = v, s


@njit(**_JIT)
def pure_pursuit(x0, ref, dt, lim, lookahead_time, min_lookahead, key_dt, braking, decel,
                 u_out, x_out):  # fmt: skip
    """Reference tracker of :func:`controllers.problem.track_reference` (its docstring
    has the rules): pure pursuit on the polyline x0 -> ref (N, 4) ``(x, y, yaw, v)``
    extended straight beyond its end, speed control ``(v_ref - v) / key_dt + 0.5
    along-track error`` or braking at ``decel``; controls clipped by the rule of
    :func:`saturated_rollout`. Writes ``u_out`` (N, 2), ``x_out`` (N+1, 5)."""
    n = ref.shape[0]
    m = n + 1
    px = np.empty(m)
    py = np.empty(m)
    arc = np.empty(m)
    px[0], py[0], arc[0] = x0[0], x0[1], 0.0
    ex, ey = math.cos(x0[2]), math.sin(x0[2])  # extension: last non-degenerate segment
    for i in range(n):
        px[i + 1], py[i + 1] = ref[i, 0], ref[i, 1]
        sx, sy = px[i + 1] - px[i], py[i + 1] - py[i]
        ln = math.hypot(sx, sy)
        arc[i + 1] = arc[i] + ln
        if ln > 1e-6:
            ex, ey = sx / ln, sy / ln
    wb = lim[L_WHEELBASE]
    x, y, yaw, v, s = x0[0], x0[1], x0[2], x0[3], x0[4]
    for i in range(5):
        x_out[0, i] = x0[i]
    i = 0
    for k in range(n):
        best = (px[i] - x) ** 2 + (py[i] - y) ** 2  # nearest vertex, searched forward
        while i + 1 < m:
            d2 = (px[i + 1] - x) ** 2 + (py[i + 1] - y) ** 2
            if d2 > best:
                break
            best, i = d2, i + 1
        s_t = arc[i] + max(min_lookahead, v * lookahead_time)
        if s_t >= arc[m - 1]:
            tx, ty = px[m - 1] + ex * (s_t - arc[m - 1]), py[m - 1] + ey * (s_t - arc[m - 1])
        else:
            j = i
            while arc[j + 1] < s_t:
                j += 1
            f = (s_t - arc[j]) / max(arc[j + 1] - arc[j], 1e-9)
            tx, ty = px[j] + f * (px[j + 1] - px[j]), py[j] + f * (py[j + 1] - py[j])
        dxp, dyp = tx - x, ty - y
        alpha = math.atan2(dyp, dxp) - yaw
        ld = max(math.hypot(dxp, dyp), 1e-3)
        steer_des = math.atan(2.0 * wb * math.sin(alpha) / ld)
        if braking:
            accel = -decel
        else:
            along = (ref[k, 0] - x) * math.cos(yaw) + (ref[k, 1] - y) * math.sin(yaw)
            accel = (ref[k, 3] - v) / key_dt + 0.5 * along
        a, r, x, y, yaw, v, s = _clipped_step(x, y, yaw, v, s, accel, (steer_des - s) / dt, dt,
                                              lim)  # fmt: skip
        u_out[k, 0], u_out[k, 1] = a, r
        x_out[k + 1, 0], x_out[k + 1, 1], x_out[k + 1, 2] = x, y, yaw
        x_out[k + 1, 3], x_out[k + 1, 4] = v, s


# --- cost ------------------------------------------------------------------------------


@njit(**_JIT)
def plan_cost(states, controls, ref, fields, soft, dt, weights, wheelbase, max_lat, radius,
              buffer, margin, terms):  # fmt: skip
    """Cost terms of a plan into ``terms`` (7,) in :data:`COST_TERMS` order; returns
    slack_max [m]. ``fields`` (N*D, 6) at the plan's disc centres; ref (N, 4); soft (D,)
    weighs each disc's clearance and off-road terms (``Footprint.soft``).
    Formulas: :mod:`controllers.problem` (module docstring)."""
    n = controls.shape[0]
    wt = weights
    track = 0.0
    pos_err = 0.0
    lat_sum = 0.0
    for k in range(n):
        ex, ey = states[k + 1, 0] - ref[k, 0], states[k + 1, 1] - ref[k, 1]
        pos_err = track_error(ex, ey, ref[k, 2], wt[W_ALONG])
        dyaw = states[k + 1, 2] - ref[k, 2]
        dv = states[k + 1, 3] - ref[k, 3]
        track += wt[W_POSITION] * pos_err + wt[W_YAW] * dyaw * dyaw + wt[W_SPEED] * dv * dv
        vk = states[k + 1, 3]
        lat = abs(vk * vk * math.tan(states[k + 1, 4]) / wheelbase) - max_lat
        if lat > 0.0:
            lat_sum += lat * lat
    effort = 0.0
    smooth = 0.0
    for k in range(n):
        a, r = controls[k, 0], controls[k, 1]
        effort += wt[W_ACCEL] * a * a + wt[W_STEER_RATE] * r * r
        if k > 0:
            da = (a - controls[k - 1, 0]) / dt
            dr = (r - controls[k - 1, 1]) / dt
            smooth += wt[W_JERK] * da * da + wt[W_STEER_ACCEL] * dr * dr
    clear = 0.0
    offr = 0.0
    slack = 0.0
    slack_max = 0.0
    d = soft.shape[0]
    for m in range(fields.shape[0]):
        sd = fields[m, 0]
        short = radius + buffer - sd
        if short > 0.0:
            clear += soft[m % d] * short * short
        od = fields[m, 3]
        if od > 0.0:
            offr += soft[m % d] * od * od
        sl = radius + margin - sd
        if sl > 0.0:
            slack += sl
            slack_max = max(slack_max, sl)
    terms[0] = dt * track + wt[W_TERMINAL] * pos_err
    terms[1] = dt * effort
    terms[2] = dt * smooth
    terms[3] = dt * wt[W_LATERAL] * lat_sum
    terms[4] = dt * wt[W_CLEARANCE] * clear
    terms[5] = dt * wt[W_OFFROAD] * offr
    terms[6] = wt[W_SLACK] * slack
    return slack_max


# --- OSQP linearisation -------------------------------------------------------------


@njit(inline="always", **_JIT)
def _hinge_block(w, c, a0, a1, a2, h00, h01, h02, h11, h12, h22, q0, q1, q2):
    """Gauss-Newton block of an active squared hinge on (x, y, yaw): adds ``w a a^T`` to the
    upper triangle (h00 .. h22) and ``-w c a`` to (q0, q1, q2); a = the hinge's gradient,
    c its affine offset. Returns the nine updated sums."""
    return (h00 + w * a0 * a0, h01 + w * a0 * a1, h02 + w * a0 * a2, h11 + w * a1 * a1,
            h12 + w * a1 * a2, h22 + w * a2 * a2, q0 - w * c * a0, q1 - w * c * a1,
            q2 - w * c * a2)  # fmt: skip


@njit(**_JIT)
def osqp_linearise(xbar, ubar, fields, offsets, soft, dt, weights, wheelbase, max_lat, buf_pad,
                   clear_pad, trust_p, trust_y, p_base, p_diag, p_off, p_perm, q_ref, lo0, hi0,
                   row_x, row_clear, val_a, val_b, val_clear, row_lat, val_lat, lat_bound,
                   vals, a_perm, px_out, ax_out, q, lo, hi, act_c, act_o, act_l):  # fmt: skip
    """Values of the SQP's QP around the iterate (xbar (N+1, 5), ubar (N, 2)); see
    :meth:`controllers.osqp_backend.OSQPController._linearise` for the model.

    Writes P's values in CSC order (``px_out = pv[p_perm]`` with ``pv`` = p_base plus
    the Gauss-Newton blocks at COO positions p_diag (N, 5), p_off (N, 4)), A's
    values in CSC order (``ax_out = vals[a_perm]`` after filling the dynamics
    Jacobians at val_a (13 per step, ``_A_PATTERN`` order), val_b (8 per step,
    ``_B_PATTERN`` order), the clearance gradients at val_clear (3 per disc) and the
    lateral-acceleration gradients (d/dv, d/dsteer) at val_lat (2 per step), whose rows
    from row_lat bound the linearised lateral acceleration by lat_bound (N,)),
    q, l = lo, u = hi (from the templates lo0, hi0, q_ref) and the active hinges
    act_c, act_o (N*D,) bool, act_l (N,) bool (the clearance-buffer and off-road hinges
    only of the discs with ``soft`` > 0; every disc has its hard clearance row).
    """
    n = ubar.shape[0]
    d = offsets.shape[0]
    pv = p_base.copy()
    for i in range(q.shape[0]):
        q[i] = q_ref[i]
    for i in range(lo.shape[0]):
        lo[i] = lo0[i]
        hi[i] = hi0[i]
    hdt = 0.5 * dt
    wc_on = 2.0 * dt * weights[W_CLEARANCE]
    wo_on = 2.0 * dt * weights[W_OFFROAD]
    wl_on = 2.0 * dt * weights[W_LATERAL]
    for k in range(n):
        # dynamics: next = f(x_k, u_k) linearised, rows 5k .. 5k+4 = A x + B u - f(xbar, ubar)
        x, y, yaw, v, st = xbar[k, 0], xbar[k, 1], xbar[k, 2], xbar[k, 3], xbar[k, 4]
        a, r = ubar[k, 0], ubar[k, 1]
        vm = v + hdt * a
        sm = st + hdt * r
        tn = math.tan(sm)
        sec2 = 1.0 + tn * tn
        om = vm * tn / wheelbase
        ym = yaw + hdt * om
        cm, sn = math.cos(ym), math.sin(ym)
        nx, ny, nyaw = x + dt * vm * cm, y + dt * vm * sn, yaw + dt * om
        nv, ns = v + dt * a, st + dt * r
        dw_dv = tn / wheelbase
        dw_ds = vm * sec2 / wheelbase
        dw_da, dw_dr = hdt * dw_dv, hdt * dw_ds
        dym_dv, dym_ds = hdt * dw_dv, hdt * dw_ds
        dym_da, dym_dr = hdt * dw_da, hdt * dw_dr
        a_xyaw = -dt * vm * sn
        a_xv = dt * cm - dt * vm * sn * dym_dv
        a_xs = -dt * vm * sn * dym_ds
        a_yyaw = dt * vm * cm
        a_yv = dt * sn + dt * vm * cm * dym_dv
        a_ys = dt * vm * cm * dym_ds
        a_yawv, a_yaws = dt * dw_dv, dt * dw_ds
        b_xa = 0.5 * dt * dt * cm - dt * vm * sn * dym_da
        b_xr = -dt * vm * sn * dym_dr
        b_ya = 0.5 * dt * dt * sn + dt * vm * cm * dym_da
        b_yr = dt * vm * cm * dym_dr
        b_yawa, b_yawr = dt * dw_da, dt * dw_dr
        p = val_a + 13 * k
        vals[p + 0], vals[p + 1], vals[p + 2], vals[p + 3] = 1.0, a_xyaw, a_xv, a_xs
        vals[p + 4], vals[p + 5], vals[p + 6], vals[p + 7] = 1.0, a_yyaw, a_yv, a_ys
        vals[p + 8], vals[p + 9], vals[p + 10], vals[p + 11], vals[p + 12] = (
            1.0, a_yawv, a_yaws, 1.0, 1.0)  # fmt: skip
        p = val_b + 8 * k
        vals[p + 0], vals[p + 1], vals[p + 2], vals[p + 3] = b_xa, b_xr, b_ya, b_yr
        vals[p + 4], vals[p + 5], vals[p + 6], vals[p + 7] = b_yawa, b_yawr, dt, dt
        row = 5 * k
        c0 = x + a_xyaw * yaw + a_xv * v + a_xs * st + b_xa * a + b_xr * r - nx
        c1 = y + a_yyaw * yaw + a_yv * v + a_ys * st + b_ya * a + b_yr * r - ny
        c2 = yaw + a_yawv * v + a_yaws * st + b_yawa * a + b_yawr * r - nyaw
        c3 = v + dt * a - nv
        c4 = st + dt * r - ns
        lo[row], lo[row + 1], lo[row + 2], lo[row + 3], lo[row + 4] = c0, c1, c2, c3, c4
        hi[row], hi[row + 1], hi[row + 2], hi[row + 3], hi[row + 4] = c0, c1, c2, c3, c4

        # state k+1: clearance (hard rows + buffer hinge), off-road and lateral hinges
        sx, sy, syaw, sv, sst = (xbar[k + 1, 0], xbar[k + 1, 1], xbar[k + 1, 2], xbar[k + 1, 3],
                                 xbar[k + 1, 4])  # fmt: skip
        snyaw, csyaw = math.sin(syaw), math.cos(syaw)
        h00 = h01 = h02 = h11 = h12 = h22 = 0.0
        q0 = q1 = q2 = 0.0
        for j in range(d):
            mm = k * d + j
            dcx, dcy = -offsets[j] * snyaw, offsets[j] * csyaw
            g0, g1 = fields[mm, 1], fields[mm, 2]
            g2 = g0 * dcx + g1 * dcy
            o0, o1 = fields[mm, 4], fields[mm, 5]
            o2 = o0 * dcx + o1 * dcy
            g_aff = g0 * sx + g1 * sy + g2 * syaw - fields[mm, 0]
            o_aff = o0 * sx + o1 * sy + o2 * syaw - fields[mm, 3]
            act_c[mm] = soft[j] > 0.0 and fields[mm, 0] < buf_pad
            act_o[mm] = soft[j] > 0.0 and fields[mm, 3] > 0.0
            pc = val_clear + 3 * mm
            vals[pc], vals[pc + 1], vals[pc + 2] = g0, g1, g2
            lo[row_clear + mm] = clear_pad + g_aff
            if act_c[mm]:
                h00, h01, h02, h11, h12, h22, q0, q1, q2 = _hinge_block(
                    wc_on, buf_pad + g_aff, g0, g1, g2, h00, h01, h02, h11, h12, h22, q0, q1, q2)
            if act_o[mm]:
                h00, h01, h02, h11, h12, h22, q0, q1, q2 = _hinge_block(
                    wo_on, o_aff, o0, o1, o2, h00, h01, h02, h11, h12, h22, q0, q1, q2)
        tns = math.tan(sst)
        lv = 2.0 * sv * tns / wheelbase
        ls = sv * sv * (1.0 + tns * tns) / wheelbase
        lat = sv * sv * tns / wheelbase
        l_aff = lv * sv + ls * sst - lat
        sign = 1.0 if lat > 0.0 else (-1.0 if lat < 0.0 else 0.0)
        act_l[k] = abs(lat) > max_lat
        wl = wl_on if act_l[k] else 0.0
        c_lat = sign * l_aff + max_lat
        # hard limit: |lv v + ls steer - l_aff| <= lat_bound (the linearised lateral accel)
        pl = val_lat + 2 * k
        vals[pl], vals[pl + 1] = lv, ls
        lo[row_lat + k] = l_aff - lat_bound[k]
        hi[row_lat + k] = l_aff + lat_bound[k]
        pv[p_diag[k, 0]] += h00
        pv[p_diag[k, 1]] += h11
        pv[p_diag[k, 2]] += h22
        pv[p_diag[k, 3]] += wl * lv * lv
        pv[p_diag[k, 4]] += wl * ls * ls
        pv[p_off[k, 0]] += h01  # p_base holds the split position tracking's x-y coupling
        pv[p_off[k, 1]], pv[p_off[k, 2]] = h02, h12
        pv[p_off[k, 3]] = wl * lv * ls
        qs = 5 * (k + 1)
        q[qs] += q0
        q[qs + 1] += q1
        q[qs + 2] += q2
        q[qs + 3] -= wl * c_lat * sign * lv
        q[qs + 4] -= wl * c_lat * sign * ls
        # trust region on x, y, yaw of state k+1 (speed / steering rows keep their bounds)
        rx = row_x + 5 * k
        lo[rx], hi[rx] = sx - trust_p, sx + trust_p
        lo[rx + 1], hi[rx + 1] = sy - trust_p, sy + trust_p
        lo[rx + 2], hi[rx + 2] = syaw - trust_y, syaw + trust_y
    for i in range(px_out.shape[0]):
        px_out[i] = pv[p_perm[i]]
    for i in range(ax_out.shape[0]):
        ax_out[i] = vals[a_perm[i]]


# --- loading ---------------------------------------------------------------------------

_LOADED = False


def warm_up() -> None:
    """Compile (first process after an install) or load (later ones) every kernel for the
    argument types the controllers pass, once per process.

    Called by the controllers' ``setup``, so that the first solve's time (and its
    ``time_limit``) does not include loading machine code (about 1 - 2 s per process,
    about 20 s when compiling). ``tests/test_mpc_kernels.py`` checks that solves add
    no further specialisations.
    """
    global _LOADED
    if _LOADED:
        return
    n, d, k, h, w = 2, 3, 1, 4, 4
    f32, i64 = np.float32, np.int64
    sdf, off = np.ones(k * h * w, f32), np.ones(k * h * w, f32)
    grad, off_grad = np.zeros((k * h * w, 2), f32), np.zeros((k * h * w, 2), f32)
    grid = np.array([0.0, 0.0, 1.0, 1.0])
    base = np.zeros(n * d, i64)
    maps = (base, base, False, sdf, grad, off, off_grad, h, w, grid)
    states, controls = np.zeros((n + 1, 5)), np.zeros((n, 2))
    fields = np.zeros((n * d, 6))
    offsets, fixed, soft = np.zeros(d), np.zeros((d, 2)), np.ones(d)
    lim = np.array([-6.0, 2.5, 0.6, 0.0, 40.0, 0.5, 2.6, 20.0])
    weights = np.ones(12)
    map_fields(np.zeros((n * d, 2)), *maps, fields)
    map_values(np.zeros((n * d, 2)), base, base, False, sdf, off, h, w, grid, np.empty((n * d, 2)))
    shifted_costs(states, np.zeros((n, 4)), np.zeros(5), np.zeros(n + 1), offsets, fixed, soft,
                  base, base, False, sdf, off, h, w, grid, 0.1, weights, 1.0, 0.5, 0.1,
                  np.empty(5))  # fmt: skip
    disc_fields(states, offsets, fixed, *maps, fields)
    saturated_rollout(states[0], controls, 0.1, lim, np.empty((n, 2)), np.empty((n + 1, 5)))
    pure_pursuit(states[0], np.zeros((n, 4)), 0.1, lim, 0.6, 2.0, 0.5, False, 6.0,
                 np.empty((n, 2)), np.empty((n + 1, 5)))  # fmt: skip
    plan_cost(states, controls, np.zeros((n, 4)), fields, soft, 0.1, weights, 2.6, 4.0, 1.0, 0.5,
              0.1, np.empty(len(COST_TERMS)))  # fmt: skip
    nz, m = 5 * (n + 1) + 2 * n + n * d, 5 * n + 5 * (n + 1) + 2 * n + 2 * n * d + n
    idx = np.zeros(1, i64)
    osqp_linearise(states, controls, fields, offsets, soft, 0.1, weights, 2.6, 4.0, 1.0, 1.0, 1.0,
                   1.0, np.zeros(nz), np.zeros((n, 5), i64), np.zeros((n, 4), i64), idx,
                   np.zeros(nz), np.zeros(m), np.zeros(m), 5 * n, 5 * n, 0, 0, 0, m - n, 0,
                   np.full(n, 4.5), np.zeros(nz * 4), idx,
                   np.empty(1), np.empty(1), np.empty(nz), np.empty(m), np.empty(m),
                   np.empty(n * d, np.bool_), np.empty(n * d, np.bool_),
                   np.empty(n, np.bool_))  # fmt: skip
    _LOADED = True


KERNELS = (map_fields, map_values, shifted_costs, disc_fields, saturated_rollout, pure_pursuit,
           plan_cost, osqp_linearise)  # fmt: skip
"""Every compiled entry point (for tests and diagnostics)."""
