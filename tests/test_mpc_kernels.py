"""The compiled MPC kernels (``controllers.kernels``) against independent numpy code.

Each reference below is the numpy (or scalar Python) formulation the back ends
used before the kernels: the kernels must give the same numbers to round-off,
on random iterates, maps and plans. A further test checks that the argument
types of real solves are the ones ``warm_up`` compiled (otherwise the first
solve of a process would compile again inside its time limit).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controllers import MPCConfig, VehicleLimits, VehicleState, build_controller, simulate
from controllers import kernels as K
from controllers.osqp_backend import _A_PATTERN, _B_PATTERN
from controllers.problem import (
    evaluate_cost,
    make_problem,
    track_reference,
)
from controllers.vehicle import (
    IACCEL,
    ISTEER,
    ISTEER_RATE,
    IV,
    IX,
    IY,
    IYAW,
    STATE_DIM,
    bicycle_step_jacobians,
    lateral_accel,
    saturate_controls,
    steer_rate_bound,
)
from occplan.constants import KEYFRAME_DT

from .planner_fixtures import untimed
from .test_mpc import make_maps, straight_reference

CFG = untimed(MPCConfig())
SPLIT = replace(CFG, weights=replace(CFG.weights, along_scale=0.3))  # along / across tracking


def split_error(err: np.ndarray, yaw_ref: np.ndarray, along_scale: float) -> np.ndarray:
    """(N,) squared position errors err (N, 2) split at the reference headings (N,)."""
    t = np.stack([np.cos(yaw_ref), np.sin(yaw_ref)], -1)
    n = np.stack([-np.sin(yaw_ref), np.cos(yaw_ref)], -1)
    return along_scale * np.sum(err * t, -1) ** 2 + np.sum(err * n, -1) ** 2
LIM = VehicleLimits()


def random_plan(rng, n=30, v0=8.0, steer0=0.0):
    """Controls (N, 2) and their saturated roll-out (N+1, 5): about straight ahead along
    y = 0 from a moving start, with random accelerations and steering."""
    u = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.2, 0.2, n)])
    x0 = np.array([0.0, rng.uniform(-0.5, 0.5), 0.0, v0, steer0 + rng.uniform(-0.05, 0.05)])
    return saturate_controls(x0, u, CFG.dt, CFG.limits)


# --- numpy references ----------------------------------------------------------------


def saturated_step_reference(state, accel, steer_rate, dt, lim):
    """Scalar clip-and-step (the former ``controllers.vehicle.saturated_step``)."""
    x, y, yaw, v, s = state
    a_lo = max(lim.min_accel, min((lim.min_speed - v) / dt, lim.max_accel))
    a_hi = min(lim.max_accel, max((lim.max_speed - v) / dt, lim.min_accel))
    a = min(max(accel, a_lo), a_hi)
    r_max = float(steer_rate_bound(max(v, v + dt * a), lim))
    r_lo = max(-r_max, min((-lim.max_steer - s) / dt, r_max))
    r_hi = min(r_max, max((lim.max_steer - s) / dt, -r_max))
    r = min(max(steer_rate, r_lo), r_hi)
    h = 0.5 * dt
    vm = v + h * a
    w = vm * math.tan(s + h * r) / lim.wheelbase
    ym = yaw + h * w
    nxt = (x + dt * vm * math.cos(ym), y + dt * vm * math.sin(ym), yaw + dt * w, v + dt * a,
           s + dt * r)  # fmt: skip
    return a, r, nxt


def pure_pursuit_reference(pb, braking):
    """Scalar Python reference tracker (the former ``track_reference`` body)."""
    cfg, lim = pb.config, pb.config.limits
    dt, n, wb = cfg.dt, cfg.num_steps, lim.wheelbase
    path = np.concatenate([pb.x0[None, :2], pb.ref[:, :2]], axis=0)
    seg = np.diff(path, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    arc = np.concatenate([[0.0], np.cumsum(seg_len)])
    nz = np.flatnonzero(seg_len > 1e-6)
    ext = seg[nz[-1]] / seg_len[nz[-1]]
    states, controls = [tuple(pb.x0)], []
    x, i = tuple(pb.x0), 0
    for k in range(n):
        xx, yy, yaw, v, steer = x
        d2 = (path[:, 0] - xx) ** 2 + (path[:, 1] - yy) ** 2
        while i + 1 < len(path) and d2[i + 1] <= d2[i]:
            i += 1
        s_t = arc[i] + max(cfg.min_lookahead, v * cfg.lookahead_time)
        if s_t >= arc[-1]:
            target = path[-1] + ext * (s_t - arc[-1])
        else:
            j = int(np.searchsorted(arc, s_t, side="left")) - 1
            j = max(j, i)
            f = (s_t - arc[j]) / max(arc[j + 1] - arc[j], 1e-9)
            target = path[j] + f * (path[j + 1] - path[j])
        dxp, dyp = target[0] - xx, target[1] - yy
        alpha = math.atan2(dyp, dxp) - yaw
        steer_des = math.atan(2.0 * wb * math.sin(alpha) / max(math.hypot(dxp, dyp), 1e-3))
        if braking:
            accel = -cfg.fallback_decel
        else:
            rk = pb.ref[k]
            along = (rk[0] - xx) * math.cos(yaw) + (rk[1] - yy) * math.sin(yaw)
            accel = (rk[3] - v) / KEYFRAME_DT + 0.5 * along
        a, r, x = saturated_step_reference(x, accel, (steer_des - steer) / dt, dt, lim)
        controls.append((a, r))
        states.append(x)
    return np.asarray(states), np.asarray(controls)


def plan_cost_reference(pb, states, controls):
    """The cost terms of :mod:`controllers.problem` in numpy (bilinear CostMaps lookups)."""
    cfg, w, fp = pb.config, pb.config.weights, pb.footprint
    dt, lim = cfg.dt, cfg.limits
    x, ref = states[1:], pb.ref
    pos_err = split_error(x[:, :2] - ref[:, :2], ref[:, 2], w.along_scale)
    centers = fp.centers(x).reshape(-1, 2)
    sdf, _ = pb.costmaps.lookup(pb.disc_times, centers)
    offd, _ = pb.costmaps.offroad_lookup(pb.disc_times, centers)
    a, r = controls[:, IACCEL], controls[:, ISTEER_RATE]
    lat = np.maximum(0.0, np.abs(lateral_accel(x, lim.wheelbase)) - lim.max_lateral_accel)
    slack = np.maximum(0.0, fp.radius + cfg.safety_margin - sdf)
    soft = np.tile(fp.soft, x.shape[0])  # (N * D,) step-major, as the lookups
    terms = {
        "tracking": dt * np.sum(w.position * pos_err + w.yaw * (x[:, IYAW] - ref[:, 2]) ** 2
                                + w.speed * (x[:, IV] - ref[:, 3]) ** 2) + w.terminal * pos_err[-1],
        "effort": dt * np.sum(w.accel * a**2 + w.steer_rate * r**2),
        "smoothness": dt * np.sum(w.jerk * (np.diff(a) / dt) ** 2
                                  + w.steer_accel * (np.diff(r) / dt) ** 2),
        "lateral": dt * w.lateral * np.sum(lat**2),
        "clearance": dt * w.clearance * np.sum(
            soft * np.maximum(0.0, fp.radius + cfg.clearance_buffer - sdf) ** 2),
        "offroad": dt * w.offroad * np.sum(soft * np.maximum(offd, 0.0) ** 2),
        "slack": w.slack * np.sum(slack),
    }  # fmt: skip
    return terms, float(slack.max(initial=0.0))


def shifted_costs_reference(pb, states, shifts, ramp):
    """Tracking + map terms of laterally shifted plans, numpy on ``CostMaps`` lookups."""
    cfg, w, fp = pb.config, pb.config.weights, pb.footprint
    normal = np.stack([-np.sin(states[:, IYAW]), np.cos(states[:, IYAW])], axis=-1)
    out = []
    for shift in shifts:
        cand = states.copy()
        cand[:, :2] += (shift * ramp)[:, None] * normal
        pos_err = split_error(cand[1:, :2] - pb.ref[:, :2], pb.ref[:, 2], w.along_scale)
        centers = fp.centers(cand[1:]).reshape(-1, 2)
        sdf, _ = pb.costmaps.lookup(pb.disc_times, centers)
        offd, _ = pb.costmaps.offroad_lookup(pb.disc_times, centers)
        soft = np.tile(fp.soft, states.shape[0] - 1)
        out.append(cfg.dt * w.position * pos_err.sum() + w.terminal * pos_err[-1]
                   + cfg.dt * w.clearance * np.sum(soft * np.maximum(
                       0, fp.radius + cfg.clearance_buffer - sdf) ** 2)
                   + cfg.dt * w.offroad * np.sum(soft * np.maximum(offd, 0) ** 2)
                   + w.slack * np.sum(np.maximum(0, fp.radius + cfg.safety_margin - sdf)))
    return np.asarray(out)  # fmt: skip


def linearise_reference(ctrl, pb, xbar, ubar, trust, q_ref):
    """The OSQP back end's QP values in numpy (the former ``_linearise``)."""
    cfg, lim, fp, w = ctrl.config, ctrl.config.limits, ctrl.footprint, ctrl.config.weights
    n, d, dt = ctrl.n, ctrl.d, cfg.dt
    nd = n * d
    nxt, Aj, Bj = bicycle_step_jacobians(xbar[:-1], ubar, dt, lim.wheelbase)
    c_aff = np.einsum("kij,kj->ki", Aj, xbar[:-1]) + np.einsum("kij,kj->ki", Bj, ubar) - nxt
    centers = fp.centers(xbar[1:]).reshape(-1, 2)
    sdf, grad = pb.costmaps.lookup(pb.disc_times, centers)
    offd, offg = pb.costmaps.offroad_lookup(pb.disc_times, centers)
    sdf, offd = sdf.reshape(n, d), offd.reshape(n, d)
    grad, offg = grad.reshape(n, d, 2), offg.reshape(n, d, 2)
    yaw = xbar[1:, IYAW][:, None]
    off = fp.offsets[None, :]
    dcx, dcy = -off * np.sin(yaw), off * np.cos(yaw)
    gcoef = np.concatenate([grad, (grad[..., 0] * dcx + grad[..., 1] * dcy)[..., None]], -1)
    ocoef = np.concatenate([offg, (offg[..., 0] * dcx + offg[..., 1] * dcy)[..., None]], -1)
    xyz = xbar[1:, None, :3]
    g_aff = np.sum(gcoef * xyz, axis=-1) - sdf
    o_aff = np.sum(ocoef * xyz, axis=-1) - offd
    v, st = xbar[1:, IV], xbar[1:, ISTEER]
    tn = np.tan(st)
    lv, ls = 2 * v * tn / lim.wheelbase, v * v * (1 + tn * tn) / lim.wheelbase
    lat = lateral_accel(xbar[1:], lim.wheelbase)
    l_aff = lv * v + ls * st - lat
    soft = fp.soft[None, :] > 0  # the hinges of the discs with soft terms only
    active = (soft & (sdf < ctrl._buf_pad), soft & (offd > 0.0),
              np.abs(lat) > lim.max_lateral_accel)  # fmt: skip
    wc = np.where(active[0], 2 * dt * w.clearance, 0.0)
    wo = np.where(active[1], 2 * dt * w.offroad, 0.0)
    h3 = np.einsum("kd,kdi,kdj->kij", wc, gcoef, gcoef) + np.einsum("kd,kdi,kdj->kij", wo, ocoef,
                                                                      ocoef)  # fmt: skip
    q3 = -np.einsum("kd,kdi->ki", wc * (ctrl._buf_pad + g_aff), gcoef) - np.einsum(
        "kd,kdi->ki", wo * o_aff, ocoef)  # fmt: skip
    sign = np.sign(lat)
    wl = np.where(active[2], 2 * dt * w.lateral, 0.0)
    c_lat = sign * l_aff + lim.max_lateral_accel
    pv = ctrl._p_base.copy()
    diag, po = ctrl._p_diag, ctrl._p_off
    # position tracking: 2 dt w_position M_k (+ 2 w_terminal M_N), M_k = a t t' + n n'
    t = np.stack([np.cos(pb.ref[:, 2]), np.sin(pb.ref[:, 2])], -1)
    nrm = np.stack([-np.sin(pb.ref[:, 2]), np.cos(pb.ref[:, 2])], -1)
    m = w.along_scale * np.einsum("ki,kj->kij", t, t) + np.einsum("ki,kj->kij", nrm, nrm)
    wk = np.full(n, 2 * dt * w.position)
    wk[-1] += 2 * w.terminal
    m = wk[:, None, None] * m
    pv[diag[:, IX]] += h3[:, 0, 0] + m[:, 0, 0]
    pv[diag[:, IY]] += h3[:, 1, 1] + m[:, 1, 1]
    pv[diag[:, IYAW]] += h3[:, 2, 2]
    pv[diag[:, IV]] += wl * lv * lv
    pv[diag[:, ISTEER]] += wl * ls * ls
    pv[po[:, 0]] = h3[:, 0, 1] + m[:, 0, 1]
    pv[po[:, 1]], pv[po[:, 2]] = h3[:, 0, 2], h3[:, 1, 2]
    pv[po[:, 3]] = wl * lv * ls
    q = q_ref.copy()
    qx = q[STATE_DIM : (n + 1) * STATE_DIM].reshape(n, STATE_DIM)
    qx[:, :3] += q3
    qx[:, IV] -= wl * c_lat * sign * lv
    qx[:, ISTEER] -= wl * c_lat * sign * ls
    vals, sl = ctrl._vals.copy(), ctrl._val_slices
    a_r, a_c = np.array(_A_PATTERN).T
    b_r, b_c = np.array(_B_PATTERN).T
    vals[sl["A"]] = Aj[:, a_r, a_c].ravel()
    vals[sl["B"]] = Bj[:, b_r, b_c].ravel()
    vals[sl["clear"]] = gcoef.ravel()
    vals[sl["lat"]] = np.column_stack([lv, ls]).ravel()
    lo, hi = ctrl._lo0.copy(), ctrl._hi0.copy()
    lo[: STATE_DIM * n] = hi[: STATE_DIM * n] = c_aff.ravel()
    rows = ctrl.row_id + STATE_DIM * np.arange(1, n + 1)
    for i, t in ((IX, trust[0]), (IY, trust[0]), (IYAW, trust[1])):
        lo[rows + i], hi[rows + i] = xbar[1:, i] - t, xbar[1:, i] + t
    lo[ctrl.row_clear : ctrl.row_clear + nd] = ctrl._clear_pad + g_aff.ravel()
    lo[ctrl.row_lat : ctrl.row_lat + n] = l_aff - pb.lat_bound  # |lat_lin| <= bound
    hi[ctrl.row_lat : ctrl.row_lat + n] = l_aff + pb.lat_bound
    return pv[ctrl._P_perm], vals[ctrl._A_perm], q, lo, hi, active


# --- tests ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_saturated_rollout_matches_the_scalar_step(seed):
    rng = np.random.default_rng(seed)
    x0 = np.array([0.0, 0.0, 0.1, rng.uniform(0, 21), rng.uniform(-0.6, 0.6)])  # may start out
    u = np.column_stack([rng.uniform(-9, 5, 30), rng.uniform(-1.5, 1.5, 30)])
    u_k, x_k = saturate_controls(x0, u, 0.1, LIM)
    state, ref_x, ref_u = tuple(x0), [x0], []
    for a, r in u:
        a, r, state = saturated_step_reference(state, a, r, 0.1, LIM)
        ref_u.append((a, r))
        ref_x.append(state)
    np.testing.assert_allclose(u_k, ref_u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(x_k, ref_x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(simulate(x0, u_k, 0.1, LIM.wheelbase), x_k, rtol=0, atol=1e-9)


@pytest.mark.parametrize("braking", [False, True])
@pytest.mark.parametrize("curvature", [0.0, 0.03, -0.05])
def test_pure_pursuit_matches_the_python_tracker(braking, curvature):
    maps = make_maps()
    ref = straight_reference(9.0, 1.0 + 0.05 * curvature * np.arange(1, 7) ** 2 * 9.0)
    pb = make_problem(CFG, build_controller(CFG, "osqp").footprint,
                      VehicleState(v=7.0, steer=0.1), ref, maps)  # fmt: skip
    xs, us = track_reference(pb, braking=braking)
    xr, ur = pure_pursuit_reference(pb, braking)
    np.testing.assert_allclose(us, ur, rtol=0, atol=1e-9)
    np.testing.assert_allclose(xs, xr, rtol=0, atol=1e-9)


@pytest.mark.parametrize("protocol_box", [False, True])
@pytest.mark.parametrize("time_rule", ["nearest", "union"])
@pytest.mark.parametrize("seed", range(3))
def test_plan_cost_matches_numpy(time_rule, seed, protocol_box):
    rng = np.random.default_rng(seed)
    maps = make_maps([(10, 14, -1, 1), (20, 23, 1, 3)], road=(-0.5, 1.0),
                     time_rule=time_rule)  # fmt: skip
    cfg = replace(SPLIT if seed == 2 else CFG, protocol_box=protocol_box)
    ctrl = build_controller(cfg, "osqp")
    ref = straight_reference(8.0)
    ref[:, 2] += 0.2 * np.sin(np.arange(len(ref)) + seed)  # headings that tilt the split
    pb = make_problem(cfg, ctrl.footprint, VehicleState(v=8.0), ref, maps)
    u, x = random_plan(rng)
    terms, slack = evaluate_cost(pb, x, u)
    terms_ref, slack_ref = plan_cost_reference(pb, x, u)
    assert terms.keys() == terms_ref.keys()
    for k in terms:
        assert terms[k] == pytest.approx(terms_ref[k], rel=1e-6, abs=1e-6), k
    assert slack == pytest.approx(slack_ref, abs=1e-6)
    assert terms["clearance"] > 0 and terms["offroad"] > 0  # the map terms are exercised


@pytest.mark.parametrize("protocol_box", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_osqp_linearisation_matches_numpy(seed, protocol_box):
    rng = np.random.default_rng(seed)
    maps = make_maps([(12, 15, -1.5, 0.5), (9, 13, 2.5, 5.0)], road=(-0.5, 1.0))
    cfg = replace(SPLIT, protocol_box=protocol_box)
    ctrl = build_controller(cfg, "osqp")
    ref = straight_reference(11.0)
    ref[:, 2] += 0.2 * rng.uniform(-1, 1, len(ref))  # headings that couple x and y
    pb = make_problem(cfg, ctrl.footprint, VehicleState(v=11.0, steer=0.15), ref, maps)
    ctrl._bounds_template(pb)
    u, x = random_plan(rng, v0=11.0, steer0=0.12)
    trust, q_ref = (rng.uniform(0.5, 3), rng.uniform(0.1, 0.5)), ctrl._q(pb)
    got = [a.copy() for a in ctrl._linearise(pb, x, u, trust, q_ref)]
    active = ctrl._active
    *want, active_ref = linearise_reference(ctrl, pb, x, u, trust, q_ref)
    for name, g, r in zip(("P", "A", "q", "l", "u"), got, want, strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-9, atol=1e-9, err_msg=name)
    for a, b in zip(active, active_ref, strict=True):
        np.testing.assert_array_equal(a, b)
    assert [a.any() for a in active] == [True, True, True], "hinges not all exercised"


@pytest.mark.parametrize("protocol_box", [False, True])
@pytest.mark.parametrize("time_rule", ["nearest", "union"])
def test_shifted_costs_match_numpy(time_rule, protocol_box):
    maps = make_maps([(14, 18, -1.0, 1.0)], road=(-4, 4), time_rule=time_rule)
    cfg = replace(SPLIT if protocol_box else CFG, protocol_box=protocol_box)
    ctrl = build_controller(cfg, "osqp")
    ref = straight_reference(8.0)
    ref[:, 2] = np.linspace(0.0, 0.3, len(ref))  # a bending heading: the split turns with it
    pb = make_problem(cfg, ctrl.footprint, VehicleState(v=8.0), ref, maps)
    _, x = random_plan(np.random.default_rng(1))
    shifts = np.array([0.0, -3.0, -1.5, 1.5, 3.0])
    ramp = np.minimum(CFG.dt * np.arange(x.shape[0]) / 1.0, 1.0)
    lk, fp = pb._lookup, pb.footprint
    got = K.shifted_costs(x, pb.ref, shifts, ramp, fp.offsets, fp.shifts, fp.soft, lk.base0,
                          lk.base1, lk.union, lk.sdf, lk.off, lk.h, lk.w, lk.grid, CFG.dt,
                          pb.weights, fp.radius, CFG.clearance_buffer, CFG.safety_margin,
                          np.empty(5))  # fmt: skip
    want = shifted_costs_reference(pb, x, shifts, ramp)
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert np.ptp(want) > 1.0  # the shifts change the cost (obstacle and road edges in reach)


def test_solves_use_the_types_warm_up_compiled():
    """A solve of either back end adds no specialisation to what ``warm_up`` compiled."""
    K.warm_up()
    before = {k.__name__: list(k.signatures) for k in K.KERNELS}
    assert all(len(s) == 1 for s in before.values()), before
    maps = make_maps([(18.0, 22.0, -1.0, 1.0)], time_rule="union")
    for backend in ("osqp", "casadi"):
        ctrl = build_controller(CFG, backend)
        res = ctrl.solve(VehicleState(v=8.0), straight_reference(8.0), maps)
        ctrl.solve(VehicleState(v=8.0), straight_reference(8.0), maps, warm_start=res)
    assert {k.__name__: list(k.signatures) for k in K.KERNELS} == before
