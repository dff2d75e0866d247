"""OSQP back end: sequential convex programming (SQP) with a trust region.

Each iteration linearises, around the current iterate (a dynamically
consistent roll-out of the current controls), the bicycle dynamics (LTV:
``x_{k+1} = A_k x_k + B_k u_k + c_k``), the SDF clearance of every disc, the
off-road distance and the lateral acceleration, and solves one QP:

variables ``z = [x_0..x_N (5 each), u_0..u_{N-1} (2 each), s (N*D)]`` with s
the L1 clearance slack (305 for N = 30, D = 3); rows (575):

* dynamics (5N, equalities);
* one identity row per variable: start state fixed, trust region on x, y, yaw
  intersected with the hard speed / steering bounds (and what is reachable from
  the start), control bounds, s >= 0;
* clearance ``sdf_lin + s >= radius + safety_margin`` (N*D);
* hard lateral acceleration ``|lat_lin| <= lat_bound`` (N; ``lateral_bounds``). Steps
  are accepted on a merit (the cost plus ``_LAT_PENALTY`` x the roll-out's excess over
  the bound), which catches the constraint's linearisation error and does not keep a
  start guess that turns too hard for being cheap.

Cost: the tracking, effort and smoothness terms are exact quadratics (constant
P entries); the squared hinges (clearance below ``radius + clearance_buffer``,
off-road distance, lateral acceleration beyond its soft limit) enter as
Gauss-Newton quadratics of their linearised residuals, for the hinges active
at the iterate. So P changes per QP, but only on fixed entries (the (x, y,
yaw) and (v, steer) blocks of each state): the sparsity of P and A is fixed at
setup and each QP ``update``s values, q, l and u (one factorisation). Keeping
the hinges out of the constraints halves the QP (an earlier version carried
an excess variable and row per hinge: 515 variables, 995 rows) and its ADMM
iterations. The QP's controls are saturated and rolled out through the model,
backtracking on the control step (1, 1/2, 1/4) until the true cost
(:func:`controllers.problem.evaluate_cost`) decreases; such a step is
accepted, else the trust region shrinks. The solve stops (status ``solved``)
when the cost changes by less than ``tolerance * cost + cost_tolerance`` with
positions moving under 0.1 m; when a full, collision-free step was exact (its
roll-out within 0.05 m of the QP's states, the trust region not binding, the
same hinges active: the next QP would return the same point); when a
collision-free iterate would be traded for a colliding one of about the same
cost; after three rejected steps in a row; or when the slack stalls above
0.3 m (a blocked reference); else after ``max_iterations`` QPs
(``max_iterations``) or past ``time_limit`` (``time_limit``; None: no wall-clock
limit, so the result does not depend on the machine's load). All
linearisation is vectorised numpy.
"""

from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from controllers.kernels import osqp_linearise, track_matrices, warm_up
from controllers.problem import (
    SLACK_TOLERANCE,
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
    lateral_excess,
    make_problem,
    shifted_start,
    track_reference,
)
from controllers.vehicle import (
    CONTROL_DIM,
    IACCEL,
    ISTEER,
    ISTEER_RATE,
    IV,
    IX,
    IY,
    IYAW,
    STATE_DIM,
    VehicleState,
    lateral_accel,
    saturate_controls,
)
from occplan.errors import SolverError

# Structural non-zeros of the bicycle step Jacobians (row = next state, col = state/control).
_A_PATTERN = ((IX, IX), (IX, IYAW), (IX, IV), (IX, ISTEER), (IY, IY), (IY, IYAW), (IY, IV),
              (IY, ISTEER), (IYAW, IYAW), (IYAW, IV), (IYAW, ISTEER), (IV, IV),
              (ISTEER, ISTEER))  # fmt: skip
_B_PATTERN = ((IX, IACCEL), (IX, ISTEER_RATE), (IY, IACCEL), (IY, ISTEER_RATE),
              (IYAW, IACCEL), (IYAW, ISTEER_RATE), (IV, IACCEL), (ISTEER, ISTEER_RATE))  # fmt: skip
_INF = np.inf
# Trust radii never shrink below these (x, y [m]; yaw [rad]); a rejected step at the floor ends.
_MIN_TRUST_POSITION = 0.05
_MIN_TRUST_YAW = 0.01
# Step fractions tried on the QP's control step, until the true cost decreases.
_LINE_SEARCH = (1.0, 0.5, 0.25)
# Merit weight [cost per m/s^2, summed over the steps] of the excess over the hard
# lateral-acceleration bound: steps are accepted on cost + this x excess (an exact L1
# penalty), so a start that turns too hard is not kept for being cheap.
_LAT_PENALTY = 200.0
# [m] largest position change of a step that may count as converged.
_STEP_TOLERANCE = 0.1
# A blocked reference: after two QPs the slack [m] stays above _BLOCKED_SLACK and shrinks
# by less than _BLOCKED_PROGRESS per step -> stop (the conflict is reported as slack). A
# step out of a conflict-free iterate (one that trades slack for lateral acceleration
# above its hard bound) does not count.
_BLOCKED_SLACK = 0.3
_BLOCKED_PROGRESS = 0.05
# Consecutive rejected steps after which the current iterate is taken as converged.
_MAX_REJECTIONS = 3
# [m] added to the safety margin inside the QP only: absorbs the linearisation and ADMM
# tolerance so that the rolled-out plan clears the true margin.
_QP_MARGIN_PAD = 0.03
# A QP step counts as exact (the SQP's optimum, no confirming QP needed) when its roll-out
# lands within _MODEL_TOLERANCE [m] of the QP's states and it moved less than
# _TRUST_ACTIVE of the trust radii (the trust region did not bind).
_MODEL_TOLERANCE = 0.05
_TRUST_ACTIVE = 0.9
# OSQP statuses whose solution is used.
_QP_OK = ("solved", "solved inaccurate", "maximum iterations reached")


class OSQPController:
    """MPC by SQP on OSQP. ``setup`` builds the QP structure once; ``solve`` per plan."""

    backend = "osqp"

    def __init__(self, config: MPCConfig):
        self.config = config
        self.footprint = default_footprint(config)
        self._solver = None
        self.setup(config)

    # --- structure ----------------------------------------------------------------

    def setup(self, config: MPCConfig) -> None:
        """Index layout, P's and A's sparsity, the constant values and the OSQP workspace;
        loads the compiled kernels (:func:`controllers.kernels.warm_up`)."""
        warm_up()
        self.config = config
        n, d = config.num_steps, self.footprint.offsets.shape[0]
        dt, w = config.dt, config.weights
        self.n, self.d = n, d
        nx, nu, nd = (n + 1) * STATE_DIM, n * CONTROL_DIM, n * d
        self.ix_u = nx
        self.ix_s = nx + nu
        self.nz = nz = self.ix_s + nd

        # P (upper triangle): the constant diagonal and smoothness couplings, plus the
        # structural entries of the Gauss-Newton blocks that change per QP: (x, y, yaw)
        # of each state (clearance buffer, off-road) and (v, steer) (lateral excess).
        diag = np.zeros(nz)
        xs = np.arange(1, n + 1) * STATE_DIM
        # the position tracking's x, y entries depend on the reference (_p_tracking)
        diag[xs + IYAW] = 2 * dt * w.yaw
        diag[xs + IV] = 2 * dt * w.speed
        ua = self.ix_u + np.arange(n) * CONTROL_DIM + IACCEL
        ur = self.ix_u + np.arange(n) * CONTROL_DIM + ISTEER_RATE
        diag[ua] = 2 * dt * w.accel
        diag[ur] = 2 * dt * w.steer_rate
        p_rows, p_cols, p_vals = [np.arange(nz)], [np.arange(nz)], [diag]
        for idx, weight in ((ua, w.jerk), (ur, w.steer_accel)):
            c = 2 * weight / dt  # dt * weight * (du / dt)^2, times 2 for the 1/2 z'Pz form
            np.add.at(diag, idx[:-1], c)
            np.add.at(diag, idx[1:], c)
            p_rows.append(idx[:-1])
            p_cols.append(idx[1:])
            p_vals.append(np.full(n - 1, -c))
        gn_pairs = np.array([(IX, IY), (IX, IYAW), (IY, IYAW), (IV, ISTEER)])
        p_rows.append((xs[:, None] + gn_pairs[:, 0]).ravel())
        p_cols.append((xs[:, None] + gn_pairs[:, 1]).ravel())
        p_vals.append(np.zeros(4 * n))
        p_rows, p_cols = np.concatenate(p_rows), np.concatenate(p_cols)
        self._p_base = np.concatenate(p_vals)  # COO order
        # COO positions of the state diagonals and of the Gauss-Newton couplings
        self._p_diag = np.ascontiguousarray(xs[:, None] + np.arange(STATE_DIM), dtype=np.int64)
        self._p_off = nz + 2 * (n - 1) + np.arange(4 * n, dtype=np.int64).reshape(n, 4)
        self._P_template, self._P_perm = _csc_pattern(p_rows, p_cols, (nz, nz), "P")
        self.q0 = np.zeros(nz)
        self.q0[self.ix_s :] = w.slack

        # A: blocks in a fixed order; `_linearise` fills the same order.
        k = np.arange(n)
        a_r = np.array([p[0] for p in _A_PATTERN])
        a_c = np.array([p[1] for p in _A_PATTERN])
        b_r = np.array([p[0] for p in _B_PATTERN])
        b_c = np.array([p[1] for p in _B_PATTERN])
        blocks_r, blocks_c = [], []
        # dynamics rows 0 .. 5N-1: row 5k + i
        blocks_r += [(STATE_DIM * k[:, None] + a_r).ravel(), (STATE_DIM * k[:, None] + b_r).ravel(),
                     (STATE_DIM * k[:, None] + np.arange(STATE_DIM)).ravel()]  # fmt: skip
        blocks_c += [(STATE_DIM * k[:, None] + a_c).ravel(),
                     (self.ix_u + CONTROL_DIM * k[:, None] + b_c).ravel(),
                     (STATE_DIM * (k[:, None] + 1) + np.arange(STATE_DIM)).ravel()]  # fmt: skip
        r0 = STATE_DIM * n
        self.row_id = r0  # identity rows
        blocks_r.append(r0 + np.arange(nz))
        blocks_c.append(np.arange(nz))
        self.row_clear = r0 + nz
        self.row_lat = self.row_clear + nd
        self.m = m = self.row_lat + n
        # clearance rows: (x, y, yaw) of state k+1 and the slack, step-major over (k, disc)
        kd = np.repeat(k, d)
        state_cols = (STATE_DIM * (kd[:, None] + 1) + np.array([IX, IY, IYAW])).ravel()
        blocks_r += [np.repeat(self.row_clear + np.arange(nd), 3), self.row_clear + np.arange(nd)]
        blocks_c += [state_cols, self.ix_s + np.arange(nd)]
        # hard lateral-acceleration rows: (v, steer) of state k+1
        blocks_r.append(np.repeat(self.row_lat + k, 2))
        blocks_c.append((STATE_DIM * (k[:, None] + 1) + np.array([IV, ISTEER])).ravel())
        rows, cols = np.concatenate(blocks_r), np.concatenate(blocks_c)
        A_setup, self._A_perm = _csc_pattern(rows, cols, (m, nz), "A")
        # COO value buffer: constant entries set here, the others per linearisation
        sizes = [("A", 13 * n), ("B", 8 * n), ("neg_eye", STATE_DIM * n), ("id", nz),
                 ("clear", 3 * nd), ("clear_s", nd), ("lat", 2 * n)]  # fmt: skip
        self._val_slices, pos = {}, 0
        for name, size in sizes:
            self._val_slices[name] = slice(pos, pos + size)
            pos += size
        if pos != rows.size:
            raise SolverError("OSQP back end: value layout does not match the pattern")
        self._z0, self._y0 = np.zeros(nz), np.zeros(m)  # per-solve ADMM start (primal, dual)
        self._vals = np.ones(rows.size)
        self._vals[self._val_slices["neg_eye"]] = -1.0
        opts = self.config.osqp
        settings = dict(verbose=False, warm_starting=True, polishing=False, rho=opts.qp_rho,
                        max_iter=opts.qp_max_iter, eps_abs=opts.qp_eps, eps_rel=opts.qp_eps,
                        adaptive_rho=True, check_termination=10,
                        scaling=opts.qp_scaling)  # fmt: skip
        # Structure only: the values are replaced before the first QP. The P placeholder
        # is positive definite (Gauss-Newton blocks at 1e-3 of the identity's weight).
        p_setup = self._p_base.copy()
        p_setup[self._p_diag.ravel()] += 1.0
        p_setup[self._p_off.ravel()] = 1e-3
        self._P_template.data = p_setup[self._P_perm]
        A_setup.data = np.ones(rows.size)
        l0 = np.zeros(m)
        self._solver = osqp.OSQP()
        self._solver.setup(P=self._P_template, q=self.q0, A=A_setup, l=l0, u=l0 + 1.0,
                           **settings)  # fmt: skip
        self._constant_bounds()
        # output buffers of the linearisation (OSQP copies the values on update)
        self._buffers = {"Px": np.empty(self._P_perm.size), "Ax": np.empty(self._A_perm.size),
                         "q": np.empty(nz), "l": np.empty(m), "u": np.empty(m),
                         "act_c": np.empty(nd, dtype=np.bool_), "act_o": np.empty(nd, np.bool_),
                         "act_l": np.empty(n, dtype=np.bool_)}  # fmt: skip

    # --- per iteration --------------------------------------------------------------

    def _bounds_template(self, pb: Problem) -> None:
        """The parts of l, u that stay fixed during one solve: the start state and the
        speed / steering bounds reachable from it, on top of the constant rows (control
        bounds, slack >= 0, one-sided rows) prepared by :meth:`_constant_bounds`."""
        n, r0 = self.n, self.row_id
        lo, hi = self._lo0, self._hi0
        lo[r0 : r0 + STATE_DIM] = hi[r0 : r0 + STATE_DIM] = pb.x0
        blo, bhi = pb.reach  # (N, 2)
        rows = r0 + STATE_DIM * np.arange(1, n + 1)
        lo[rows + IV], hi[rows + IV] = blo[:, 0], bhi[:, 0]
        lo[rows + ISTEER], hi[rows + ISTEER] = blo[:, 1], bhi[:, 1]
        rate = r0 + (n + 1) * STATE_DIM + CONTROL_DIM * np.arange(n) + 1  # steer-rate rows
        lo[rate], hi[rate] = -pb.rate_bound, pb.rate_bound

    def _constant_bounds(self) -> None:
        """l, u templates (``_lo0``, ``_hi0``) with the rows that never change: control
        bounds, slack >= 0, everything else unbounded (filled per solve / iteration)."""
        cfg, lim = self.config, self.config.limits
        n, r0 = self.n, self.row_id
        nx = (n + 1) * STATE_DIM
        lo = np.full(self.m, -_INF)
        hi = np.full(self.m, _INF)
        lo[r0 + nx : r0 + self.ix_s] = np.tile([lim.min_accel, -lim.max_steer_rate], n)
        hi[r0 + nx : r0 + self.ix_s] = np.tile([lim.max_accel, lim.max_steer_rate], n)
        lo[r0 + self.ix_s : r0 + self.nz] = 0.0
        self._lo0, self._hi0 = lo, hi
        self._clear_pad = self.footprint.radius + cfg.safety_margin + _QP_MARGIN_PAD
        self._buf_pad = self.footprint.radius + cfg.clearance_buffer

    def _p_tracking(self, pb: Problem) -> np.ndarray:
        """P's constant values (COO order) for this reference: the setup's plus the
        position tracking ``dt w_position M_k`` (and ``w_terminal M_N``) with M_k the
        split at the reference heading (:func:`controllers.kernels.track_matrices`; 2 M
        for the 1/2 z'Pz form), the x-y coupling in the Gauss-Newton slot."""
        w, dt = self.config.weights, self.config.dt
        m = track_matrices(pb.ref[:, 2], w.along_scale)  # (N, 3)
        scale = np.full(self.n, 2 * dt * w.position)
        scale_t = 2 * w.terminal
        p = self._p_base.copy()
        p[self._p_diag[:, 0]] += scale * m[:, 0]
        p[self._p_diag[:, 1]] += scale * m[:, 2]
        p[self._p_off[:, 0]] += scale * m[:, 1]
        p[self._p_diag[-1, 0]] += scale_t * m[-1, 0]
        p[self._p_diag[-1, 1]] += scale_t * m[-1, 2]
        p[self._p_off[-1, 0]] += scale_t * m[-1, 1]
        return p

    def _linearise(self, pb: Problem, xbar: np.ndarray, ubar: np.ndarray, trust: tuple,
                   q_ref: np.ndarray):  # fmt: skip
        """P values, A values (CSC order), q, l, u of the QP around the iterate.

        The dynamics and the hard clearance are linearised into constraints; the
        squared-hinge terms (clearance buffer, off-road, lateral excess) become
        Gauss-Newton quadratics of their linearised residuals, active where the
        iterate's residual is positive (an inactive hinge is zero and flat):
        ``weight * (h . x - c)^2 -> P += 2 weight h h', q -= 2 weight c h``.
        Compiled: :func:`controllers.kernels.osqp_linearise` (``tests/test_mpc_kernels.py``
        compares it with a numpy transcription).
        """
        cfg, lim = self.config, self.config.limits
        fld = pb.fields(xbar)[4]  # (N*D, 6) at the iterate's disc centres
        sl = self._val_slices
        b = self._buffers
        fp = self.footprint
        osqp_linearise(xbar, ubar, fld, fp.offsets, fp.soft, cfg.dt, pb.weights, lim.wheelbase,
                       lim.max_lateral_accel, self._buf_pad, self._clear_pad, trust[0],
                       trust[1], self._p_tracking(pb), self._p_diag, self._p_off,
                       self._P_perm, q_ref, self._lo0, self._hi0, self.row_id + STATE_DIM,
                       self.row_clear, sl["A"].start, sl["B"].start, sl["clear"].start,
                       self.row_lat, sl["lat"].start, pb.lat_bound, self._vals,
                       self._A_perm, b["Px"], b["Ax"], b["q"], b["l"], b["u"],
                       b["act_c"], b["act_o"], b["act_l"])  # fmt: skip
        n, d = self.n, self.d
        self._active = (b["act_c"].reshape(n, d).copy(), b["act_o"].reshape(n, d).copy(),
                        b["act_l"].copy())  # fmt: skip
        return b["Px"], b["Ax"], b["q"], b["l"], b["u"]

    def _model_exact(self, pb: Problem, z: np.ndarray, x_lin: np.ndarray, x_new: np.ndarray,
                     trust: tuple) -> bool:  # fmt: skip
        """True if the QP's solution ``z`` is (to _MODEL_TOLERANCE) the optimum of the
        true problem: its roll-out ``x_new`` is where the linear model put it, the trust
        region did not bind and the hinges active at ``x_new`` are those the QP modelled.
        The next QP would then return about the same point: it is skipped."""
        n = self.n
        x_qp = z[: self.ix_u].reshape(n + 1, STATE_DIM)
        if np.max(np.abs(x_new[:, :2] - x_qp[:, :2])) > _MODEL_TOLERANCE:
            return False
        move = np.abs(x_qp[1:, :3] - x_lin[1:, :3])
        if np.max(move[:, :2]) > _TRUST_ACTIVE * trust[0] or np.max(move[:, 2]) > (
                _TRUST_ACTIVE * trust[1]):  # fmt: skip
            return False
        lim = self.config.limits
        sdf, _, offd, _, _ = pb.fields(x_new)  # cached: evaluate_cost looked these up
        lat = lateral_accel(x_new[1:], lim.wheelbase)
        now = _active_hinges(sdf, offd, lat, self._buf_pad, lim.max_lateral_accel)
        return all(np.array_equal(a, b) for a, b in zip(now, self._active, strict=True))

    def _q(self, pb: Problem) -> np.ndarray:
        """Linear cost: tracking targets (constant per solve) and the slack weight."""
        cfg, w = self.config, self.config.weights
        n, dt = self.n, cfg.dt
        q = self.q0.copy()
        xs = np.arange(1, n + 1) * STATE_DIM
        ref = pb.ref
        m = track_matrices(ref[:, 2], w.along_scale)  # gradient -2 M r of e' M e
        mx = m[:, 0] * ref[:, 0] + m[:, 1] * ref[:, 1]
        my = m[:, 1] * ref[:, 0] + m[:, 2] * ref[:, 1]
        q[xs + IX] = -2 * dt * w.position * mx
        q[xs + IY] = -2 * dt * w.position * my
        q[xs[-1] + IX] -= 2 * w.terminal * mx[-1]
        q[xs[-1] + IY] -= 2 * w.terminal * my[-1]
        q[xs + IYAW] = -2 * dt * w.yaw * ref[:, 2]
        q[xs + IV] = -2 * dt * w.speed * ref[:, 3]
        return q

    # --- solve ----------------------------------------------------------------------

    def solve(self, initial_state: VehicleState, reference: np.ndarray, costmaps,
              warm_start: MPCResult | None = None) -> MPCResult:  # fmt: skip
        """Plan from ``initial_state`` along ``reference`` (6, 3) rear-axle poses (ego frame)
        at 0.5 .. 3.0 s on ``costmaps``; see :class:`controllers.problem.MPCResult`."""
        t0 = time.perf_counter()
        cfg, opts = self.config, self.config.osqp
        pb = make_problem(cfg, self.footprint, initial_state, reference, costmaps)
        if initial_start_blocked(pb):
            return finalize(pb, STATUS_INFEASIBLE_START, None, 0, t0, False)
        self._bounds_template(pb)
        if warm_start is not None and warm_start.controls.shape == (self.n, CONTROL_DIM):
            ubar, xbar = saturate_controls(pb.x0, warm_start.controls, cfg.dt, cfg.limits)
        else:
            xbar, ubar = track_reference(pb)
        terms, slack = evaluate_cost(pb, xbar, ubar)
        jbar = sum(terms.values())
        # Linearisation point of the first QP: the iterate, or, when it is in conflict,
        # the best of laterally shifted copies (breaks the symmetry of an obstacle
        # centred on the path, where the SDF gradient has no lateral component).
        x_lin, xbar, ubar, jbar, slack = shifted_start(pb, xbar, ubar, jbar, slack)
        u_lin = ubar
        jbar += _lateral_merit(pb, xbar)
        q_ref = self._q(pb)
        trust = (opts.trust_position, opts.trust_yaw)
        status, it, rejected = STATUS_MAX_ITERATIONS, 0, 0
        while it < opts.max_iterations:
            if opts.time_limit is not None and time.perf_counter() - t0 > opts.time_limit:
                status = STATUS_TIME_LIMIT
                break
            Px, Ax, q, lo, hi = self._linearise(pb, x_lin, u_lin, trust, q_ref)
            self._solver.update(Px=Px, Ax=Ax, q=q, l=lo, u=hi)
            if it == 0:
                # ADMM starts from this problem's iterate and the configured step size, not
                # from the previous solve's QP and its adapted rho: a solve does not depend
                # on what was solved before (tested)
                self._solver.update_settings(rho=opts.qp_rho)
                self._z0[: self.ix_u] = x_lin.ravel()
                self._z0[self.ix_u : self.ix_s] = u_lin.ravel()
                self._solver.warm_start(x=self._z0, y=self._y0)
            res = self._solver.solve(raise_error=False)
            it += 1
            if res.info.status not in _QP_OK or res.x is None or not np.all(np.isfinite(res.x)):
                status = STATUS_SOLVER_ERROR
                break
            u_qp = res.x[self.ix_u : self.ix_s].reshape(self.n, CONTROL_DIM)
            # backtracking on the control step: the roll-out of the full QP step may
            # collide, or turn harder, than the linearised model said it would
            for alpha in _LINE_SEARCH:
                u_try = ubar + alpha * (u_qp - ubar)
                u_new, x_new = saturate_controls(pb.x0, u_try, cfg.dt, cfg.limits)
                terms, slack_new = evaluate_cost(pb, x_new, u_new)
                j_new = sum(terms.values()) + _lateral_merit(pb, x_new)
                if j_new < jbar:
                    break
            actual = jbar - j_new
            step = float(np.max(np.abs(x_new[:, :2] - xbar[:, :2])))
            small = abs(actual) < opts.tolerance * abs(jbar) + opts.cost_tolerance
            converged = (small and step < _STEP_TOLERANCE) or (
                alpha == 1.0 and actual > 0 and slack_new <= SLACK_TOLERANCE
                and self._model_exact(pb, res.x, x_lin, x_new, trust))  # fmt: skip
            # never trade a collision-free iterate for a colliding one at about the same cost
            keep_feasible = small and slack <= SLACK_TOLERANCE < slack_new
            accepted = actual > 0 and not keep_feasible
            if accepted:
                stalled = (it >= 2 and slack > _BLOCKED_SLACK and slack_new > _BLOCKED_SLACK
                           and slack - slack_new < _BLOCKED_PROGRESS)  # fmt: skip
                xbar, ubar, jbar, slack = x_new, u_new, j_new, slack_new
                rejected = 0
                if stalled:
                    status = STATUS_SOLVED  # converging to a conflict: slack reported
                    break
            if converged or keep_feasible:
                status = STATUS_SOLVED  # no significant change left (either way)
                break
            if not accepted:
                rejected += 1
                if rejected >= _MAX_REJECTIONS or (trust[0] <= _MIN_TRUST_POSITION
                                                   and trust[1] <= _MIN_TRUST_YAW):  # fmt: skip
                    status = STATUS_SOLVED  # no descent found inside a shrinking trust region
                    break
                trust = (max(trust[0] * opts.trust_shrink, _MIN_TRUST_POSITION),
                         max(trust[1] * opts.trust_shrink, _MIN_TRUST_YAW))  # fmt: skip
            x_lin, u_lin = xbar, ubar
        candidate_ok = it > 0 and status != STATUS_SOLVER_ERROR
        if status == STATUS_SOLVER_ERROR and it > 1:
            candidate_ok = True  # the last accepted iterate predates the failed QP
        if it == 0:
            return finalize(pb, status, None, it, t0, candidate_ok)
        return finalize(pb, status, ubar, it, t0, candidate_ok, states=xbar)


def _lateral_merit(pb: Problem, states: np.ndarray) -> float:
    """The merit's lateral term: ``_LAT_PENALTY`` x the summed excess of states (N+1, 5)
    over the hard lateral-acceleration bound (added to the cost when steps are compared)."""
    return _LAT_PENALTY * float(lateral_excess(pb, states).sum())


def _active_hinges(sdf, offd, lat, buffer: float, max_lat: float) -> tuple:
    """Where the squared-hinge cost terms are non-zero: (clearance buffer (N, D),
    off-road (N, D), lateral excess (N,))."""
    return sdf < buffer, offd > 0.0, np.abs(lat) > max_lat


def _csc_pattern(rows: np.ndarray, cols: np.ndarray, shape: tuple, name: str
                 ) -> tuple[sp.csc_matrix, np.ndarray]:  # fmt: skip
    """CSC structure of a COO pattern without duplicates, and the map from CSC storage
    position to COO position: ``matrix.data = coo_values[perm]`` fills it, every
    structural entry kept (zeros included)."""
    order = sp.coo_matrix((np.arange(1, rows.size + 1, dtype=np.float64), (rows, cols)),
                          shape=shape).tocsc()  # fmt: skip
    if order.nnz != rows.size:
        raise SolverError(f"OSQP back end: duplicate entries in the {name} pattern")
    return order, order.data.astype(np.int64) - 1
