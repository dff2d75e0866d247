"""The MPC problem both back ends solve: configuration, cost, result, fallback.

Planning frame: the current EGO frame (x forward, y left); every pose is the
rear axle. Steps k = 0..N at ``t_k = k * dt``; state k = 0 is the given start.

Cost (running terms are integrals: each step's value is multiplied by ``dt``,
so the weights do not depend on the step size), summed over k = 1..N for
states and k = 0..N-1 for controls:

* ``tracking``: ``w_position |p_k - p_ref_k|_A^2 + w_yaw (yaw_k - yaw_ref_k)^2
  + w_speed (v_k - v_ref_k)^2``, plus ``w_terminal |p_N - p_ref_N|_A^2`` (not dt-scaled),
  where ``|e|_A^2 = along_scale (t . e)^2 + (n . e)^2`` splits the position error into
  its part along the reference's heading t = (cos yaw_ref, sin yaw_ref) and across it
  (n = (-sin yaw_ref, cos yaw_ref)); ``along_scale`` 1 is the plain squared distance, below
  1 lagging behind (or running ahead of) the reference costs less than leaving its line;
* ``effort``: ``w_accel a^2 + w_steer_rate r^2``;
* ``smoothness``: ``w_jerk ((a_k - a_{k-1}) / dt)^2 + w_steer_accel ((r_k - r_{k-1}) / dt)^2``;
* ``lateral``: ``w_lateral max(0, |v^2 tan(steer) / L| - max_lateral_accel)^2`` (the soft
  limit; the hard one, ``hard_lateral_accel``, is a constraint: :func:`lateral_bounds`);
* ``clearance``: ``w_clearance max(0, radius + clearance_buffer - sdf(c_kj))^2``
  over discs j (a soft preference for room around the car);
* ``offroad``: ``w_offroad max(0, offroad(c_kj))^2`` (signed distance [m] of a disc
  centre outside the drivable area, ``CostMaps.offroad_lookup``); these two over the discs
  with ``Footprint.soft`` 1 only (the protocol box's discs, ``MPCConfig.protocol_box``,
  carry the hard constraint below and nothing else);
* ``slack``: ``w_slack * sum_kj s_kj`` (L1, not dt-scaled) where the constraint
  ``sdf(c_kj) + s_kj >= radius + safety_margin``, ``s_kj >= 0`` keeps the problem
  always feasible; ``slack_max = max s_kj`` [m] > 0 is an unresolved conflict.

Both back ends report ``cost_terms`` evaluated by :func:`evaluate_cost` on the
returned plan with the bilinear cost-map lookup, so their numbers compare.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from controllers.kernels import (
    COST_TERMS,
    limits_vector,
    plan_cost,
    pure_pursuit,
    shifted_costs,
    weights_vector,
)
from controllers.lookup import DiscLookup
from controllers.reference import interpolate_reference, waypoint_times
from controllers.vehicle import (
    CONTROL_DIM,
    ISTEER,
    IV,
    IYAW,
    STATE_DIM,
    Footprint,
    VehicleLimits,
    VehicleState,
    footprint_discs,
    lateral_accel,
    saturate_controls,
    steer_rate_bound,
)
from occplan.constants import KEYFRAME_DT, NUM_FUTURE
from occplan.costmap import CostMaps
from occplan.errors import ConfigError, DataError

# Slack below this [m] counts as zero (solver round-off).
SLACK_TOLERANCE = 1e-3
CLIP_HEADROOM = 0.3
"""[m] the cost maps' SDF clip must exceed the hard clearance threshold (disc radius +
safety margin) by this much, and reach the soft one (radius + clearance buffer): free
space must satisfy the constraint with room for the back ends' pads (OSQP 0.03 m, CasADi
0.1 m) and the spline's smoothing, or every disc carries slack everywhere."""
# Lateral shifts [m] tried for the first linearisation point / initial guess of a path in
# conflict, ramped in over SHIFT_RAMP [s].
SHIFTS = (-3.0, -1.5, 1.5, 3.0)
SHIFT_RAMP = 1.0
# CasadiOptions.compile values.
COMPILE_MODES = ("auto", "never")


class SolverStatus(str, enum.Enum):
    """How a solve ended (``MPCResult.status``). A ``str`` enum: it compares equal to, and
    is written to JSON as, its value (``"solved"``, ...)."""

    SOLVED = "solved"
    """converged (or no significant change left); the only status with ``success``"""
    MAX_ITERATIONS = "max_iterations"
    """the iteration limit ended the solve"""
    TIME_LIMIT = "time_limit"
    """the wall-clock limit ended the solve"""
    SOLVER_ERROR = "solver_error"
    """the QP / NLP solver failed"""
    INFEASIBLE_START = "infeasible_start"
    """the initial state violates a hard limit: nothing was solved"""

    def __str__(self) -> str:
        return self.value


STATUS_SOLVED = SolverStatus.SOLVED
STATUS_MAX_ITERATIONS = SolverStatus.MAX_ITERATIONS
STATUS_TIME_LIMIT = SolverStatus.TIME_LIMIT
STATUS_SOLVER_ERROR = SolverStatus.SOLVER_ERROR
STATUS_INFEASIBLE_START = SolverStatus.INFEASIBLE_START
# Fallback names of MPCResult.
FALLBACK_LAST_ITERATE = "last_feasible_iterate"
FALLBACK_LAST_ITERATE_IN_CONFLICT = "last_iterate_in_conflict"
"""The solver's last iterate although it has slack (still in conflict): cheaper by the
MPC's cost than braking. Never labelled ``last_feasible_iterate``."""
FALLBACK_REFERENCE_TRACKING = "reference_tracking"
FALLBACK_REFERENCE_BRAKING = "reference_braking"


@dataclass(frozen=True)
class MPCWeights:
    """Cost weights (see the module docstring for each term); running terms are per second."""

    position: float = 10.0  # [1/(m^2 s)] position tracking
    yaw: float = 1.0  # [1/(rad^2 s)] heading tracking
    speed: float = 0.5  # [s/m^2] speed tracking
    terminal: float = 5.0  # [1/m^2] final position tracking
    accel: float = 0.05  # [s^3/m^2] acceleration effort
    steer_rate: float = 0.5  # [s/rad^2] steering-rate effort
    jerk: float = 0.01  # [s^5/m^2] (accel change / dt)^2
    steer_accel: float = 0.02  # [s^3/rad^2] (steering-rate change / dt)^2
    lateral: float = 5.0  # [s^3/m^2] lateral acceleration beyond its soft limit
    clearance: float = 20.0  # [1/(m^2 s)] clearance below radius + buffer
    offroad: float = 10.0  # [1/(m^2 s)] disc centre outside the drivable area
    slack: float = 200.0  # [1/m] L1 weight of the clearance-constraint slack
    along_scale: float = 1.0  # [1] factor on the along-reference part of position tracking

    def __post_init__(self):
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"MPCWeights.{name}: expected >= 0, got {value}")


def _check_time_limit(value: float | None, owner: str) -> None:
    if value is not None and not value > 0:
        raise ConfigError(f"{owner}.time_limit: expected > 0 s or null (iterations only), "
                          f"got {value}")


@dataclass(frozen=True)
class OSQPOptions:
    """Sequential convex programming (SQP on OSQP) settings."""

    max_iterations: int = 8  # SQP iterations (QP solves) at most; 0 forces the fallback
    trust_position: float = 3.0  # [m] initial trust radius on x, y of every state
    trust_yaw: float = 0.5  # [rad] initial trust radius on yaw
    trust_shrink: float = 0.5  # factor applied to the radii after a rejected step
    tolerance: float = 1e-2  # stop when the cost decrease < tolerance * cost + cost_tolerance
    cost_tolerance: float = 0.05  # [cost units] absolute part of the stopping test
    qp_max_iter: int = 150  # ADMM iterations per QP (an inexact QP is fine: steps are checked)
    qp_eps: float = 1e-3  # OSQP eps_abs = eps_rel
    qp_rho: float = 0.1  # OSQP initial ADMM step (adaptive)
    qp_scaling: int = 2  # OSQP Ruiz equilibration passes, redone on every QP's update (10 is
    # OSQP's default: same ADMM iterations here, 0.25 ms more per QP)
    time_limit: float | None = 0.2  # [s] wall time for the whole solve (checked between QPs);
    # None: no wall-clock limit, the solve is bounded by the iteration limits alone, so its
    # result does not depend on the machine's load (evaluations; real time keeps a limit)

    def __post_init__(self):
        _check_time_limit(self.time_limit, "OSQPOptions")


@dataclass(frozen=True)
class CasadiOptions:
    """IPOPT on a smooth (cubic B-spline) SDF."""

    max_iterations: int = 60  # IPOPT max_iter; 0 forces the fallback
    time_limit: float | None = 0.5  # [s] IPOPT max_wall_time; None: iterations only (as OSQP)
    tolerance: float = 1e-4  # IPOPT tol (acceptable_tol is 10x)
    spline_cells: tuple[int, int] = (16, 16)  # nodes (x, y) of each step's spline window
    spline_resolution: float = 0.8  # [m] node spacing (>= the cost-map resolution)
    exact_hessian: bool = True  # False: L-BFGS Hessian approximation
    compile: str = "auto"  # "auto": NLP functions as C built by the system compiler, cached
    # (controllers.nlp_compile; interpreted when there is no compiler); "never": interpreted

    def __post_init__(self):
        _check_time_limit(self.time_limit, "CasadiOptions")
        if self.compile not in COMPILE_MODES:
            raise ConfigError(f"CasadiOptions.compile: {self.compile!r} not in {COMPILE_MODES}")


@dataclass(frozen=True)
class MPCConfig:
    """Model-predictive refinement of a learned trajectory (both back ends)."""

    horizon: float = 3.0  # [s] planning horizon (the 6 learned waypoints at 0.5 s)
    dt: float = 0.1  # [s] internal step, 0.1 .. 0.25
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    weights: MPCWeights = field(default_factory=MPCWeights)
    safety_margin: float = 0.1  # [m] hard clearance beyond the disc radius (slack-penalised)
    clearance_buffer: float = 0.6  # [m] soft clearance beyond the radius (>= safety_margin)
    fallback_decel: float = 6.0  # [m/s^2] braking of the fallback, <= -limits.min_accel
    brake_above_slack: float = math.inf  # [m] replace plans with more slack by braking (off)
    lookahead_time: float = 0.6  # [s] pure-pursuit look-ahead of the reference tracker
    min_lookahead: float = 2.0  # [m] pure-pursuit minimum look-ahead distance
    # also keep the published collision metric's axis-aligned ego box clear (hard
    # clearance only): controllers.vehicle.footprint_discs(protocol_box=True)
    protocol_box: bool = False
    # [m] the protocol box's discs also cover it shifted this much to the left (a second
    # row; 0: one row), where the metric's truncated 0.5 m cells overhang it
    protocol_margin: float = 0.0
    osqp: OSQPOptions = field(default_factory=OSQPOptions)
    casadi: CasadiOptions = field(default_factory=CasadiOptions)

    def __post_init__(self):
        if not 0.1 - 1e-9 <= self.dt <= 0.25 + 1e-9:
            raise ConfigError(f"MPCConfig.dt: expected 0.1 .. 0.25 s, got {self.dt}")
        steps = self.horizon / self.dt
        if self.horizon <= 0 or abs(steps - round(steps)) > 1e-6:
            raise ConfigError(
                f"MPCConfig.horizon: must be a positive multiple of dt={self.dt}, "
                f"got {self.horizon}"
            )
        if not 0 <= self.safety_margin <= self.clearance_buffer:
            raise ConfigError(
                "MPCConfig: expected 0 <= safety_margin <= clearance_buffer, "
                f"got {self.safety_margin}, {self.clearance_buffer}"
            )
        if not (math.isfinite(self.protocol_margin)
                and 0 <= self.protocol_margin < self.limits.width / 2):  # fmt: skip
            raise ConfigError(f"MPCConfig.protocol_margin: expected 0 <= margin < "
                              f"{self.limits.width / 2} m (half the width), got "
                              f"{self.protocol_margin}")  # fmt: skip
        if not self.brake_above_slack >= 0:
            raise ConfigError(
                f"MPCConfig.brake_above_slack: expected >= 0, got {self.brake_above_slack}"
            )
        if not 0 < self.fallback_decel <= -self.limits.min_accel:
            raise ConfigError(
                f"MPCConfig.fallback_decel: expected in (0, {-self.limits.min_accel}], "
                f"got {self.fallback_decel}"
            )

    @property
    def num_steps(self) -> int:
        """N, the number of control steps."""
        return int(round(self.horizon / self.dt))

    @property
    def step_times(self) -> np.ndarray:
        """Times (N,) [s] of states 1..N."""
        return self.dt * np.arange(1, self.num_steps + 1)


@dataclass(frozen=True)
class MPCResult:
    """A plan in the planning ego frame (rear axle); never contains a NaN.

    status: a :class:`SolverStatus`; success: status == solved; states (N+1, 5)
    ``(x, y, yaw, v, steer)``; controls (N, 2) ``(accel, steer_rate)``; waypoints
    (6, 3) ``(x, y, yaw)`` at 0.5 .. 3.0 s; cost_terms: name -> value (see
    :mod:`controllers.problem`); iterations: SQP iterations / IPOPT iterations;
    solve_time [s] wall time of ``solve`` including the cost-map lookups;
    slack_max [m]: largest clearance shortfall below radius + safety_margin of
    the returned plan; fallback: None or the name of the fallback used.
    """

    status: SolverStatus
    success: bool
    states: np.ndarray
    controls: np.ndarray
    waypoints: np.ndarray
    cost_terms: dict[str, float]
    iterations: int
    solve_time: float
    slack_max: float
    fallback: str | None

    def __post_init__(self):
        n = self.controls.shape[0] if self.controls.ndim == 2 else -1
        shapes = {"states": (self.states, (n + 1, STATE_DIM)),
                  "controls": (self.controls, (n, CONTROL_DIM)),
                  "waypoints": (self.waypoints, (NUM_FUTURE, 3))}  # fmt: skip
        for name, (arr, shape) in shapes.items():
            if arr.shape != shape:
                raise DataError(f"MPCResult.{name}: expected shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise DataError(f"MPCResult.{name}: contains non-finite values")
        scalars = [self.solve_time, self.slack_max, *self.cost_terms.values()]
        if not all(math.isfinite(v) for v in scalars):
            raise DataError("MPCResult: non-finite cost term, solve time or slack")

    @property
    def total_cost(self) -> float:
        return float(sum(self.cost_terms.values()))


def validate_reference(reference: np.ndarray) -> np.ndarray:
    """(6, 3) rear-axle poses (x [m], y [m], yaw [rad]), finite."""
    reference = np.asarray(reference, dtype=np.float64)
    if reference.shape != (NUM_FUTURE, 3):
        raise DataError(f"reference: expected shape (6, 3) (x, y, yaw), got {reference.shape}")
    if not np.all(np.isfinite(reference)):
        raise DataError("reference: contains non-finite values")
    return reference


@dataclass
class Problem:
    """One solve's data: reference at the steps, map access, footprint (shared by back ends)."""

    config: MPCConfig
    footprint: Footprint
    x0: np.ndarray  # (5,) start state
    ref: np.ndarray  # (N, 4) x, y, yaw, v at steps 1..N
    ref_waypoints: np.ndarray  # (6, 3)
    costmaps: CostMaps
    disc_times: np.ndarray  # (N * D,) time of each (step, disc) lookup, step-major
    reach: tuple[np.ndarray, np.ndarray]  # (N, 2) lo, hi of (v, steer) (reachable_bounds)
    lat_bound: np.ndarray  # (N,) [m/s^2] hard bound on |lateral accel| of states 1..N
    rate_bound: np.ndarray | None = None  # (N,) [rad/s] bound on |steer rate| of controls
    # 0..N-1 (steering_rate_bounds; None: computed from reach)

    def __post_init__(self):
        self._lookup = DiscLookup(self.costmaps, self.disc_times)
        if self.rate_bound is None:
            self.rate_bound = steering_rate_bounds(self.x0, self.reach, self.config.limits)
        self._cache_key = None
        self._cache_val = None
        lim = self.config.limits
        self.lim = limits_vector(lim)
        self.weights = weights_vector(self.config.weights)

    def fields(self, states: np.ndarray):
        """Map values at the disc centres of states 1..N (states (N+1, 5)):
        sdf (N, D) [m], sdf grad (N, D, 2), offroad (N, D) [m], offroad grad (N, D, 2),
        all views of one (N*D, 6) array (:meth:`DiscLookup.disc_fields`). The last call
        is cached (an iterate is evaluated, then linearised)."""
        if self._cache_key is states:
            return self._cache_val
        fld = self._lookup.disc_fields(states, self.footprint)
        n, d = states.shape[0] - 1, self.footprint.offsets.shape[0]
        f3 = fld.reshape(n, d, 6)
        val = (f3[..., 0], f3[..., 1:3], f3[..., 3], f3[..., 4:6], fld)
        self._cache_key, self._cache_val = states, val
        return val


def make_problem(config: MPCConfig, footprint: Footprint, initial_state: VehicleState,
                 reference: np.ndarray, costmaps) -> Problem:  # fmt: skip
    """Validate inputs and precompute what every back end needs for one solve."""
    if not isinstance(initial_state, VehicleState):
        raise DataError(f"initial_state: expected a VehicleState, got {type(initial_state)}")
    reference = validate_reference(reference)
    if not isinstance(costmaps, CostMaps):
        raise DataError(f"costmaps: expected occplan.costmap.CostMaps, got {type(costmaps)}")
    hard = footprint.radius + config.safety_margin
    soft = footprint.radius + config.clearance_buffer
    if costmaps.sdf_clip < max(hard + CLIP_HEADROOM, soft):
        raise DataError(
            f"costmaps: sdf_clip {costmaps.sdf_clip} m is too small for this MPC: disc radius "
            f"{footprint.radius:.3f} m + safety_margin {config.safety_margin} m + "
            f"{CLIP_HEADROOM} m headroom and radius + clearance_buffer {config.clearance_buffer} "
            f"m must stay within it (free space would violate the clearance constraint); build "
            f"the cost maps with a larger CostMapConfig.sdf_clip"
        )
    ref = interpolate_reference(initial_state, reference, config.step_times, waypoint_times())
    d = footprint.offsets.shape[0]
    disc_times = np.repeat(config.step_times, d)
    x0 = initial_state.as_array()
    reach = reachable_bounds(x0, config.num_steps, config.dt, config.limits)
    return Problem(config, footprint, x0, ref, reference, costmaps, disc_times, reach,
                   lateral_bounds(reach, config.limits))  # fmt: skip


def evaluate_cost(problem: Problem, states: np.ndarray, controls: np.ndarray
                  ) -> tuple[dict[str, float], float]:  # fmt: skip
    """Cost terms of a plan (states (N+1, 5), controls (N, 2)) and its slack_max [m]
    (:func:`controllers.kernels.plan_cost`, the formulas of the module docstring)."""
    cfg = problem.config
    fld = problem.fields(states)[4]
    terms = np.empty(len(COST_TERMS))
    slack_max = plan_cost(states, np.ascontiguousarray(controls, dtype=np.float64), problem.ref,
                          fld, problem.footprint.soft, cfg.dt, problem.weights,
                          cfg.limits.wheelbase, cfg.limits.max_lateral_accel,
                          problem.footprint.radius, cfg.clearance_buffer, cfg.safety_margin,
                          terms)  # fmt: skip
    return dict(zip(COST_TERMS, terms.tolist(), strict=True)), float(slack_max)


# --- reference tracker (initial guess and fallback) -----------------------------------


def track_reference(problem: Problem, braking: bool = False, ref: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Follow the reference path with the model: pure pursuit + speed control.

    Steering: pure pursuit on the reference polyline (start pose + the N step
    poses, extended straight beyond its end) at look-ahead
    ``max(min_lookahead, v * lookahead_time)``, as a steering-rate command.
    Speed: ``accel = (v_ref - v) / 0.5 s`` plus 0.5 1/s^2 times the along-track
    position error; with ``braking`` the car instead decelerates at
    ``fallback_decel`` to a stop (steering still follows the path). Controls are
    saturated to the limits, so the plan is always feasible. Scalar Python (the
    steps are sequential). Returns (states (N+1, 5), controls (N, 2)).
    """
    cfg = problem.config
    n = cfg.num_steps
    ref_steps = problem.ref if ref is None else np.ascontiguousarray(ref, dtype=np.float64)
    controls = np.empty((n, CONTROL_DIM))
    states = np.empty((n + 1, STATE_DIM))
    pure_pursuit(problem.x0, ref_steps, cfg.dt, problem.lim, cfg.lookahead_time,
                 cfg.min_lookahead, KEYFRAME_DT, braking, cfg.fallback_decel, controls,
                 states)  # fmt: skip
    return states, controls


def shifted_guess(problem: Problem, states: np.ndarray, controls: np.ndarray, cost: float
                  ) -> np.ndarray:  # fmt: skip
    """The lowest-cost of ``states`` (N+1, 5) and copies shifted sideways by ``SHIFTS``
    (perpendicular to the heading, ramped in over ``SHIFT_RAMP`` s).

    Breaks the symmetry of an obstacle centred on the path, where the SDF gradient
    has no lateral component. A shift moves positions only, so candidates differ in
    the position-tracking and map terms alone (compiled:
    :func:`controllers.kernels.shifted_costs`). The shifted copies are not
    dynamically consistent: they only serve as a linearisation point / initial
    guess. ``cost`` is unused (kept for the callers).
    """
    cfg, fp, lk = problem.config, problem.footprint, problem._lookup
    n = states.shape[0] - 1
    ramp = np.minimum(cfg.dt * np.arange(n + 1) / SHIFT_RAMP, 1.0)
    shifts = np.asarray((0.0, *SHIFTS))  # (C,) candidate 0 = no shift
    part = shifted_costs(np.ascontiguousarray(states, dtype=np.float64), problem.ref, shifts,
                         ramp, fp.offsets, fp.shifts, fp.soft, lk.base0, lk.base1, lk.union,
                         lk.sdf, lk.off, lk.h, lk.w, lk.grid, cfg.dt, problem.weights, fp.radius,
                         cfg.clearance_buffer, cfg.safety_margin,
                         np.empty(shifts.size))  # fmt: skip
    best = int(np.argmin(part))
    if best == 0:
        return states
    normal = np.stack([-np.sin(states[:, IYAW]), np.cos(states[:, IYAW])], axis=-1)
    guess = states.copy()
    guess[:, :2] += (shifts[best] * ramp)[:, None] * normal
    return guess


def shifted_start(problem: Problem, states: np.ndarray, controls: np.ndarray, cost: float,
                  slack: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """A better start for a path in conflict (slack > 0).

    Returns (linearisation point (N+1, 5), states, controls, cost, slack): the
    linearisation point is the best laterally shifted copy of the states
    (:func:`shifted_guess`; not dynamically consistent); the iterate is the cheaper
    of the given one and the model tracking the reference shifted the same way
    (dynamically consistent). Without a conflict everything is returned unchanged.
    """
    if slack <= 0.0:
        return states, states, controls, cost, slack
    guess = shifted_guess(problem, states, controls, cost)
    if guess is states:
        return states, states, controls, cost, slack
    ref = problem.ref.copy()
    ref[:, :2] += guess[1:, :2] - states[1:, :2]  # the chosen shift at each step
    xs, us = track_reference(problem, ref=ref)
    terms, sl = evaluate_cost(problem, xs, us)
    total = sum(terms.values())
    if total < cost:
        return guess, xs, us, total, sl
    return guess, states, controls, cost, slack


def waypoints_from_states(states: np.ndarray, dt: float) -> np.ndarray:
    """Rear-axle poses (6, 3) at 0.5 .. 3.0 s, linearly interpolated from states (N+1, 5)."""
    t = dt * np.arange(states.shape[0])
    tw = waypoint_times()
    return np.stack([np.interp(tw, t, states[:, i]) for i in range(3)], axis=-1)


def initial_start_blocked(problem: Problem) -> bool:
    """True if a disc centre of the start pose lies inside an obstacle (SDF < 0 at t_1)."""
    centers = problem.footprint.centers(problem.x0)  # (D, 2), queried at step 1's time
    return bool(np.min(problem._lookup.values(centers)[:, 0]) < 0.0)


def _fallback_plan(problem: Problem, status: SolverStatus,
                   iterate: tuple[np.ndarray, np.ndarray] | None
                   ) -> tuple[np.ndarray, np.ndarray, str]:  # fmt: skip
    """The documented fallback order for a result that is not usable as it is.

    ``iterate``: the solver's last iterate (states, controls), saturated and
    re-simulated, or None. It is returned if free of conflict; else a blocked
    start brakes; else the tracked reference if free of conflict; else the
    cheapest by the MPC's own cost (whose L1 slack penalty prices the conflict)
    of the braking plan and the iterate in conflict: in a corridor narrower than
    the margin every plan is, and braking to a stop there only trades the
    conflict for a large tracking cost.
    Returns (states (N+1, 5), controls (N, 2), fallback name).
    """
    iterate_cost = None
    if iterate is not None:
        terms, slack_max = evaluate_cost(problem, *iterate)
        if slack_max <= SLACK_TOLERANCE:
            return iterate[0], iterate[1], FALLBACK_LAST_ITERATE
        iterate_cost = sum(terms.values())
    if status == STATUS_INFEASIBLE_START:
        states, controls = track_reference(problem, braking=True)
        return states, controls, FALLBACK_REFERENCE_BRAKING
    tracking = track_reference(problem)
    if evaluate_cost(problem, *tracking)[1] <= SLACK_TOLERANCE:
        return tracking[0], tracking[1], FALLBACK_REFERENCE_TRACKING
    braking = track_reference(problem, braking=True)
    braking_cost = sum(evaluate_cost(problem, *braking)[0].values())
    if iterate_cost is not None and iterate_cost < braking_cost:
        return iterate[0], iterate[1], FALLBACK_LAST_ITERATE_IN_CONFLICT
    return braking[0], braking[1], FALLBACK_REFERENCE_BRAKING


def finalize(problem: Problem, status: SolverStatus, controls: np.ndarray | None, iterations: int,
             t_start: float, candidate_ok: bool, states: np.ndarray | None = None
             ) -> MPCResult:  # fmt: skip
    """Turn a back end's controls into a checked MPCResult, with the documented fallback.

    The controls are saturated and re-simulated (so states always follow the
    model and the limits). If the status is not ``solved`` (or the controls are
    not finite), :func:`_fallback_plan` picks the plan: the solver's last iterate
    when ``candidate_ok`` and it has zero slack (``last_feasible_iterate``:
    feasible means within the vehicle limits; ``slack_max`` says whether it is in
    conflict); a blocked start brakes; the reference tracked by forward simulation
    when that has zero slack (``reference_tracking``); otherwise the cheaper by the
    MPC's cost of the braking plan (``reference_braking``) and the last iterate
    (``last_iterate_in_conflict``).
    Any plan whose slack exceeds ``brake_above_slack`` is replaced by the braking
    plan.
    ``states``: the roll-out of ``controls`` when they come out of
    :func:`saturate_controls` already (skips a second saturation).
    """
    import time

    cfg = problem.config
    fallback = None
    if states is None and controls is not None and np.all(np.isfinite(controls)):
        controls, states = saturate_controls(problem.x0, controls, cfg.dt, cfg.limits)
    if states is not None and not np.all(np.isfinite(states)):
        states = None
    if status != STATUS_SOLVED or states is None:
        iterate = (states, controls) if states is not None and candidate_ok else None
        states, controls, fallback = _fallback_plan(problem, status, iterate)
    terms, slack_max = evaluate_cost(problem, states, controls)
    if slack_max > cfg.brake_above_slack and fallback != FALLBACK_REFERENCE_BRAKING:
        states, controls = track_reference(problem, braking=True)
        fallback = FALLBACK_REFERENCE_BRAKING
        terms, slack_max = evaluate_cost(problem, states, controls)
    status = SolverStatus(status)  # a back end may name it by its value
    return MPCResult(
        status=status, success=status == STATUS_SOLVED, states=states, controls=controls,
        waypoints=waypoints_from_states(states, cfg.dt), cost_terms=terms, iterations=iterations,
        solve_time=time.perf_counter() - t_start, slack_max=slack_max, fallback=fallback,
    )  # fmt: skip


def reachable_bounds(x0: np.ndarray, n: int, dt: float, limits: VehicleLimits
                        ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Bounds (N, 2, 2) [lo/hi, (v, steer)] of states 1..N: the hard limits intersected
    with the set reachable from x0 (never empty, even for a start outside the limits)."""
    k = np.arange(1, n + 1) * dt
    v_lo_r, v_hi_r = x0[IV] + k * limits.min_accel, x0[IV] + k * limits.max_accel
    s_lo_r, s_hi_r = x0[ISTEER] - k * limits.max_steer_rate, x0[ISTEER] + k * limits.max_steer_rate
    v_lo = np.clip(limits.min_speed, v_lo_r, v_hi_r)
    v_hi = np.clip(limits.max_speed, v_lo_r, v_hi_r)
    s_lo = np.clip(-limits.max_steer, s_lo_r, s_hi_r)
    s_hi = np.clip(limits.max_steer, s_lo_r, s_hi_r)
    return np.stack([v_lo, s_lo], -1), np.stack([v_hi, s_hi], -1)


def steering_rate_bounds(x0: np.ndarray, reach: tuple[np.ndarray, np.ndarray],
                         limits: VehicleLimits) -> np.ndarray:  # fmt: skip
    """(N,) bound [rad/s] on |steer rate| of controls 0..N-1: :func:`steer_rate_bound` at
    the highest speed either end of the step can reach from x0 (5,) (``reach``, the bounds
    of states 1..N, :func:`reachable_bounds`). A box bound both back ends can impose
    before the speeds are known; it is never looser than the bound of the plan's own speeds
    (which :func:`controllers.vehicle.saturate_controls` and ``limit_violation`` use), and
    equals ``max_steer_rate`` wherever the reachable speed stays below ``steer_rate_speed``."""
    v_hi = np.concatenate([[max(float(x0[IV]), 0.0)], reach[1][:, 0]])  # (N+1,)
    return steer_rate_bound(np.maximum(v_hi[:-1], v_hi[1:]), limits)


def lateral_bounds(reach: tuple[np.ndarray, np.ndarray], limits: VehicleLimits) -> np.ndarray:
    """(N,) bound [m/s^2] on |v^2 tan(steer) / L| of states 1..N: ``hard_lateral_accel``,
    raised at the steps where every state reachable from the start exceeds it (a start
    turning hard at speed: braking and unwinding the steering at their limits need a few
    steps) to 1 % above the least reachable value, so the constraint is never infeasible.
    ``reach``: the (v, steer) bounds of states 1..N, :func:`reachable_bounds`."""
    lo, hi = reach
    v_min = np.maximum(lo[:, 0], 0.0)
    s_lo, s_hi = lo[:, 1], hi[:, 1]
    s_min = np.where((s_lo <= 0.0) & (s_hi >= 0.0), 0.0, np.minimum(np.abs(s_lo), np.abs(s_hi)))
    least = v_min**2 * np.tan(s_min) / limits.wheelbase
    return np.maximum(limits.hard_lateral_accel, 1.01 * least)


def lateral_excess(problem: Problem, states: np.ndarray) -> np.ndarray:
    """(N,) excess [m/s^2] (>= 0) of states 1..N (of (N+1, 5)) over ``problem.lat_bound``."""
    lat = np.abs(lateral_accel(states[1:], problem.config.limits.wheelbase))
    return np.maximum(lat - problem.lat_bound, 0.0)


def default_footprint(config: MPCConfig) -> Footprint:
    return footprint_discs(config.limits, protocol_box=config.protocol_box,
                           protocol_margin=config.protocol_margin)  # fmt: skip
