"""CasADi back end: the MPC as one nonlinear program, solved by IPOPT.

Decision variables: states X (N+1, 5), controls U (N, 2), clearance slacks
S (N, D) >= 0. Constraints: the bicycle step (:func:`bicycle_step_casadi`,
the same discretisation as every other part), the start state and the
speed / steering / control bounds as variable bounds, per disc
``sdf(c_kj) + s_kj >= radius + safety_margin``, and per step the hard lateral
acceleration ``|v^2 tan(steer) / L| <= lat_bound`` (:func:`controllers.problem.lateral_bounds`,
bounds set per solve). The cost is the one of
:mod:`controllers.problem`, with the hinge terms written as ``fmax(0, .)^2``
(continuous gradient).

Smooth maps: a bilinear interpolant's gradient jumps at cell edges, which
stalls IPOPT, so the SDF and the off-road distance are cubic tensor-product
B-splines. Each step k has its own small window of ``spline_cells`` nodes
(``spline_resolution`` apart) centred between the reference and the initial
guess at that step; its node values are the cost-map samples at the step's
time (``occplan.costmap.sdf_grid``, so the cost map's time rule applies
as-is). The B-spline coefficients are those of the interpolating spline
(:func:`interpolating_coefficients`): the spline passes through every node
value, so it reproduces linear fields and keeps a ridge of the SDF (the
medial line between two obstacles) at its height. Using the node values
themselves as coefficients (a quasi-interpolant, until 18 Dec) lowered such a
ridge by 0.15 - 0.3 m at 0.8 m spacing, so in a lane between two vehicles the
NLP saw the path blocked and braked on a free road. Coefficients and window origins are NLP
parameters, so the NLP is built once (in ``setup``) and a solve only changes
numbers. Small per-step windows keep IPOPT's derivative work small: the
reverse sweep through a B-spline node touches all of its coefficients.
Queries are clamped to the window's interior (nodes 1 .. n-2, where the
spline is a partition of unity).

``expand=True`` does not apply to the B-spline nodes (MX only), so the
dynamics and the tracking cost are expanded SX functions mapped over the
horizon, and the per-step map terms one MX function mapped over the horizon.
Warm start: the previous result's states and controls, else the reference
tracker's roll-out (laterally shifted when it is in conflict, as in the OSQP
back end). IPOPT's ``max_iter`` and ``max_wall_time`` bound a solve (``time_limit``
None: ``max_iter`` alone, a result independent of the machine's load).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
from scipy.ndimage import spline_filter1d

from controllers.kernels import warm_up
from controllers.lookup import DiscLookup
from controllers.nlp_compile import compiled_solver
from controllers.problem import (
    STATUS_INFEASIBLE_START,
    STATUS_MAX_ITERATIONS,
    STATUS_SOLVED,
    STATUS_SOLVER_ERROR,
    STATUS_TIME_LIMIT,
    MPCConfig,
    MPCResult,
    Problem,
    default_footprint,
    evaluate_cost,
    finalize,
    initial_start_blocked,
    make_problem,
    shifted_start,
    track_reference,
)
from controllers.vehicle import (
    CONTROL_DIM,
    ISTEER,
    IV,
    IX,
    IY,
    IYAW,
    STATE_DIM,
    VehicleState,
    bicycle_step_casadi,
)
from occplan.errors import ConfigError

# [m] added to the safety margin inside the NLP only: between its nodes the spline of the
# SDF over- or undershoots the field slightly near its kinks, and the reported slack uses
# the bilinear map.
_NLP_MARGIN_PAD = 0.1
_IPOPT_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_IPOPT_STATUS = {
    "Maximum_Iterations_Exceeded": STATUS_MAX_ITERATIONS,
    "Maximum_WallTime_Exceeded": STATUS_TIME_LIMIT,
    "Maximum_CpuTime_Exceeded": STATUS_TIME_LIMIT,
}


# Extra nodes sampled beyond each side of a spline window before the interpolation
# prefilter and dropped after it: the prefilter's boundary error decays by 0.268 per node.
_PREFILTER_PAD = 4


def interpolating_coefficients(values: np.ndarray, pad: int = _PREFILTER_PAD) -> np.ndarray:
    """Cubic B-spline coefficients (W, cy, cx) whose spline interpolates ``values``.

    values (W, cy + 2 pad, cx + 2 pad): node values of W windows sampled ``pad`` nodes
    beyond each side (x index last). The separable prefilter (``scipy.ndimage.
    spline_filter1d`` along both window axes, mirror boundary) runs on the padded
    windows, which are then cropped, so the boundary condition's error reaches the kept
    nodes damped by 0.268 ** pad.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 3 or min(values.shape[1:]) <= 2 * pad:
        raise ValueError(f"interpolating_coefficients: expected (W, H, W') windows larger "
                         f"than 2 x pad = {2 * pad}, got {values.shape}")
    coef = spline_filter1d(values, order=3, axis=1, mode="mirror")
    coef = spline_filter1d(coef, order=3, axis=2, mode="mirror")
    return coef[:, pad:coef.shape[1] - pad, pad:coef.shape[2] - pad]


def _spline_pair(px, py, ox, oy, spacing, block, coef_a, coef_b, cells):
    """Two cubic B-splines (same windows) at points (px, py), elementwise MX matrices.

    Point m lies in the window whose node (0, 0) is at (ox, oy) [m] with node
    ``spacing`` [m]; ``block`` is the offset of that window's (cx * cy)
    coefficients in the flat coefficient vectors (column-major, x index fastest).
    Uniform cubic B-spline: on the cell [i0, i0 + 1] with fraction f the four
    nodes i0 - 1 .. i0 + 2 weigh ``(1-f)^3/6, (3f^3 - 6f^2 + 4)/6,
    (-3f^3 + 3f^2 + 3f + 1)/6, f^3/6``; the 16 coefficients are gathered with
    symbolic indices (cost independent of the window size; the index is
    piecewise constant, so derivatives flow through the weights only). Queries
    are clamped to [1, n - 2], where the basis is a partition of unity.
    """
    cx, cy = cells

    def axis(p, o, n):
        u = ca.fmin(ca.fmax((p - o) / spacing, 1.0), n - 2.0)
        i0 = ca.fmin(ca.floor(u), n - 3.0)
        f = u - i0
        f2, f3 = f * f, f * f * f
        wts = [(1 - f) ** 3 / 6, (3 * f3 - 6 * f2 + 4) / 6, (-3 * f3 + 3 * f2 + 3 * f + 1) / 6,
               f3 / 6]  # fmt: skip
        return i0, wts

    i0, wx = axis(px, ox, cx)
    j0, wy = axis(py, oy, cy)
    base = block + (i0 - 1) + cx * (j0 - 1)
    val_a, val_b = 0, 0
    for b in range(4):
        for a in range(4):
            idx = base + (a + cx * b)
            wab = wx[a] * wy[b]
            val_a += wab * coef_a[idx]
            val_b += wab * coef_b[idx]
    return val_a, val_b


class CasadiController:
    """MPC by IPOPT. ``setup`` builds the NLP once; ``solve`` per plan."""

    backend = "casadi"

    def __init__(self, config: MPCConfig):
        self.setup(config)

    def setup(self, config: MPCConfig) -> None:
        """Build the NLP (symbolic graph, derivatives, IPOPT instance) for ``config``;
        loads the compiled kernels (:func:`controllers.kernels.warm_up`)."""
        warm_up()
        self.config = config
        self.footprint = fp = default_footprint(config)
        self.n, self.d = n, d = config.num_steps, fp.offsets.shape[0]
        w, lim, dt = config.weights, config.limits, config.dt
        cx, cy = self.cells = tuple(int(c) for c in config.casadi.spline_cells)
        if min(self.cells) < 4:
            raise ConfigError(f"CasadiOptions.spline_cells: need >= 4 nodes, got {self.cells}")

        # --- SX: dynamics and tracking/lateral stage cost, expanded -----------------
        xs, us, rs = ca.SX.sym("x", STATE_DIM), ca.SX.sym("u", CONTROL_DIM), ca.SX.sym("r", 4)
        f_dyn = ca.Function("f", [xs, us], [bicycle_step_casadi(xs, us, dt, lim.wheelbase)])
        lat = xs[IV] ** 2 * ca.tan(xs[ISTEER]) / lim.wheelbase
        def split(ex, ey, yaw_ref):  # the split position error (controllers.problem)
            along = ca.cos(yaw_ref) * ex + ca.sin(yaw_ref) * ey
            cross = ca.cos(yaw_ref) * ey - ca.sin(yaw_ref) * ex
            return w.along_scale * along**2 + cross**2

        stage = dt * (w.position * split(xs[IX] - rs[0], xs[IY] - rs[1], rs[2])
                      + w.yaw * (xs[IYAW] - rs[2]) ** 2 + w.speed * (xs[IV] - rs[3]) ** 2
                      + w.lateral * (ca.fmax(0, lat - lim.max_lateral_accel) ** 2
                                     + ca.fmax(0, -lat - lim.max_lateral_accel) ** 2))  # fmt: skip
        f_stage = ca.Function("l", [xs, rs], [stage])

        X = ca.MX.sym("X", STATE_DIM, n + 1)
        U = ca.MX.sym("U", CONTROL_DIM, n)
        S = ca.MX.sym("S", d, n)
        P_ref = ca.MX.sym("ref", 4, n)
        P_sdf = ca.MX.sym("coef_sdf", cx * cy * n)  # step k's window: block k, column-major
        P_off = ca.MX.sym("coef_off", cx * cy * n)
        P_org = ca.MX.sym("org", 2, n)
        P_spc = ca.MX.sym("spc")

        dyn = f_dyn.expand().map(n)(X[:, :n], U)
        J = ca.sum2(f_stage.expand().map(n)(X[:, 1:], P_ref))
        J += w.terminal * split(X[IX, n] - P_ref[0, n - 1], X[IY, n] - P_ref[1, n - 1],
                                P_ref[2, n - 1])  # fmt: skip
        J += dt * (w.accel * ca.sumsqr(U[0, :]) + w.steer_rate * ca.sumsqr(U[1, :]))
        J += (w.jerk / dt) * ca.sumsqr(U[0, 1:] - U[0, :-1])
        J += (w.steer_accel / dt) * ca.sumsqr(U[1, 1:] - U[1, :-1])
        J += w.slack * ca.sum1(ca.sum2(S))

        # --- map terms, vectorised over the (D, N) disc centres ------------------------
        def per_disc(values):  # (D,) -> (D, N) constant
            return ca.DM(np.repeat(np.asarray(values, dtype=np.float64)[:, None], n, axis=1))

        off_dn = per_disc(fp.offsets)  # [m] along the heading
        yaw = ca.repmat(X[IYAW, 1:], d, 1)
        px = ca.repmat(X[IX, 1:], d, 1) + off_dn * ca.cos(yaw) + per_disc(fp.shifts[:, 0])
        py = ca.repmat(X[IY, 1:], d, 1) + off_dn * ca.sin(yaw) + per_disc(fp.shifts[:, 1])
        block = ca.DM(np.repeat((np.arange(n) * cx * cy)[None, :], d, axis=0))  # (D, N)
        sdf, off = _spline_pair(px, py, ca.repmat(P_org[0, :], d, 1),
                                ca.repmat(P_org[1, :], d, 1), P_spc, block, P_sdf, P_off,
                                self.cells)  # fmt: skip
        rad = fp.radius
        short = ca.fmax(0, rad + config.clearance_buffer - sdf)
        soft = per_disc(fp.soft)  # 0: hard clearance only (Footprint.soft)
        J += dt * w.clearance * ca.sum1(ca.sum2(soft * short**2))
        J += dt * w.offroad * ca.sum1(ca.sum2(soft * ca.fmax(0, off) ** 2))
        lat_n = X[IV, 1:] ** 2 * ca.tan(X[ISTEER, 1:]) / lim.wheelbase  # (1, N)
        g = ca.vertcat(ca.vec(dyn - X[:, 1:]), ca.vec(sdf + S), ca.vec(lat_n))
        wvar = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(S))
        pvar = ca.vertcat(ca.vec(P_ref), P_sdf, P_off, ca.vec(P_org), P_spc)
        opts = config.casadi
        ipopt = {
            "max_iter": int(opts.max_iterations),
            "tol": float(opts.tolerance), "acceptable_tol": 10 * float(opts.tolerance),
            "acceptable_iter": 3, "print_level": 0, "sb": "yes", "mu_strategy": "adaptive",
            "hessian_approximation": "exact" if opts.exact_hessian else "limited-memory",
        }  # fmt: skip
        if opts.time_limit is not None:  # None: IPOPT's own (no wall-clock) limit
            ipopt["max_wall_time"] = float(opts.time_limit)
        nlp_opts = {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
        self._solver = ca.nlpsol("mpc", "ipopt", {"x": wvar, "p": pvar, "f": J, "g": g}, nlp_opts)
        self.compiled = False
        if opts.compile == "auto":
            fast = compiled_solver(self._solver, "mpc", nlp_opts)
            if fast is not None:
                self._solver, self.compiled = fast, True
        n_dyn = STATE_DIM * n
        # the last N rows (hard lateral acceleration) are set per solve (lateral_bounds)
        self._lbg = np.concatenate(
            [np.zeros(n_dyn), np.full(n * d, rad + config.safety_margin + _NLP_MARGIN_PAD),
             np.full(n, -np.inf)]
        )  # fmt: skip
        self._ubg = np.concatenate([np.zeros(n_dyn), np.full(n * d, np.inf), np.full(n, np.inf)])
        self._nx, self._nu = STATE_DIM * (n + 1), CONTROL_DIM * n
        self._node_lookup = None  # (key, DiscLookup, costmaps kept alive for the key's id)

    # --- per solve ------------------------------------------------------------------

    def _parameters(self, pb: Problem, guess: np.ndarray) -> np.ndarray:
        """NLP parameter vector: reference, per-step spline coefficients and window origins.

        Window of step k: centred on the midpoint of the mean disc centre of the reference
        pose and of the initial guess at that step, snapped to the node spacing.
        """
        cfg, fp, n = self.config, self.footprint, self.n
        cx, cy = self.cells
        spacing = float(cfg.casadi.spline_resolution)
        mid, mid_shift = float(np.mean(fp.offsets)), fp.shifts.mean(axis=0)  # mean disc centre
        ref_c = (pb.ref[:, :2] + mid_shift
                 + mid * np.stack([np.cos(pb.ref[:, 2]), np.sin(pb.ref[:, 2])], -1))  # fmt: skip
        g = guess[1:]
        guess_c = (g[:, :2] + mid_shift
                   + mid * np.stack([np.cos(g[:, IYAW]), np.sin(g[:, IYAW])], -1))  # fmt: skip
        center = 0.5 * (ref_c + guess_c)  # (N, 2)
        half = 0.5 * spacing * (np.asarray(self.cells) - 1)
        origin = np.round((center - half) / spacing) * spacing  # (N, 2)
        pad = _PREFILTER_PAD
        a = np.arange(-pad, cx + pad) * spacing
        b = np.arange(-pad, cy + pad) * spacing
        # x index fastest (column-major), the order of ca.vec of a (cx, cy) SX matrix
        nodes = np.stack(np.meshgrid(a, b, indexing="xy"), -1).reshape(-1, 2)
        pts = origin[:, None, :] + nodes[None]  # (N, padded nodes, 2), x index fastest
        # one fused lookup of both fields (the cost maps' time rule, bilinear; +sdf_clip
        # outside the map for the SDF, border extension for the off-road distance)
        key = (nodes.shape[0], id(pb.costmaps))
        if self._node_lookup is None or self._node_lookup[0] != key:
            times = np.repeat(cfg.step_times, nodes.shape[0])
            self._node_lookup = (key, DiscLookup(pb.costmaps, times), pb.costmaps)
        vals = self._node_lookup[1].values(pts.reshape(-1, 2))  # (N * padded nodes, 2)
        # both fields' windows in one prefilter call: SDF windows first, then off-road
        windows = vals.T.reshape(2 * n, cy + 2 * pad, cx + 2 * pad)
        coef = interpolating_coefficients(windows).ravel()  # = [SDF coefs, off-road coefs]
        return np.concatenate([pb.ref.ravel(), coef, origin.ravel(), [spacing]])

    def solve(self, initial_state: VehicleState, reference: np.ndarray, costmaps,
              warm_start: MPCResult | None = None) -> MPCResult:  # fmt: skip
        """Plan from ``initial_state`` along ``reference`` (6, 3) rear-axle poses (ego frame)
        at 0.5 .. 3.0 s on ``costmaps``; see :class:`controllers.problem.MPCResult`."""
        t0 = time.perf_counter()
        cfg, lim = self.config, self.config.limits
        n, d = self.n, self.d
        pb = make_problem(cfg, self.footprint, initial_state, reference, costmaps)
        if initial_start_blocked(pb):
            return finalize(pb, STATUS_INFEASIBLE_START, None, 0, t0, False)

        if warm_start is not None and warm_start.controls.shape == (n, CONTROL_DIM):
            x_init, u_init = warm_start.states.copy(), warm_start.controls
            x_init[0] = pb.x0
        else:
            x_init, u_init = track_reference(pb)
            terms, slack = evaluate_cost(pb, x_init, u_init)
            x_init, _, u_init, _, _ = shifted_start(pb, x_init, u_init, sum(terms.values()),
                                                    slack)  # fmt: skip
        sdf, *_ = pb.fields(x_init)
        s_init = np.maximum(0.0, self.footprint.radius + cfg.safety_margin - sdf)  # (N, D)
        w0 = np.concatenate([x_init.ravel(), u_init.ravel(), s_init.ravel()])
        p = self._parameters(pb, x_init)

        blo, bhi = pb.reach
        xlo = np.full((n + 1, STATE_DIM), -np.inf)
        xhi = np.full((n + 1, STATE_DIM), np.inf)
        xlo[0] = xhi[0] = pb.x0
        xlo[1:, IV], xhi[1:, IV] = blo[:, 0], bhi[:, 0]
        xlo[1:, ISTEER], xhi[1:, ISTEER] = blo[:, 1], bhi[:, 1]
        ulo = np.stack([np.full(n, lim.min_accel), -pb.rate_bound], -1).ravel()
        uhi = np.stack([np.full(n, lim.max_accel), pb.rate_bound], -1).ravel()
        lbx = np.concatenate([xlo.ravel(), ulo, np.zeros(n * d)])
        ubx = np.concatenate([xhi.ravel(), uhi, np.full(n * d, np.inf)])
        w0 = np.clip(w0, lbx, ubx)

        lbg, ubg = self._lbg.copy(), self._ubg.copy()
        lbg[-n:], ubg[-n:] = -pb.lat_bound, pb.lat_bound
        try:
            sol = self._solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            stats = self._solver.stats()
        except RuntimeError:
            return finalize(pb, STATUS_SOLVER_ERROR, None, 0, t0, False)
        ret = stats.get("return_status", "")
        iters = int(stats.get("iter_count", 0))
        status = _IPOPT_STATUS.get(ret, STATUS_SOLVER_ERROR)
        if ret in _IPOPT_SOLVED:
            status = STATUS_SOLVED
        wsol = np.asarray(sol["x"]).ravel()
        u = wsol[self._nx : self._nx + self._nu].reshape(n, CONTROL_DIM)
        ok = bool(np.all(np.isfinite(wsol))) and iters > 0
        return finalize(pb, status, u if ok else None, iters, t0, ok)
