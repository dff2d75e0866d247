"""Kinematic bicycle model at the rear axle, its limits and its disc footprint.

Frame: the planning frame is the EGO frame of the current sample (x forward,
y left, origin at the rear axle of the current pose). Every pose here is the
REAR AXLE pose in that frame.

State  ``(x [m], y [m], yaw [rad], v [m/s], steer [rad])``  -> ``STATE_DIM = 5``
Control ``(accel [m/s^2], steer_rate [rad/s])``               -> ``CONTROL_DIM = 2``

Continuous model (rear-axle kinematic bicycle, wheelbase ``L``)::

    x' = v cos(yaw)    y' = v sin(yaw)    yaw' = v tan(steer) / L
    v' = accel         steer' = steer_rate

Discretisation (:func:`bicycle_step`): controls are held constant over a step
``dt``; speed and steering integrate exactly (they are linear in the controls);
heading and position use the midpoint rule (speed, steering and heading taken
at ``t + dt/2``), second-order accurate. The SAME step is used by the forward
simulation, the OSQP linearisation (:func:`bicycle_step_jacobians`) and the
CasADi NLP (:func:`bicycle_step_casadi`), so a plan re-simulated from its
controls reproduces its states to round-off.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from controllers.kernels import limits_vector, saturated_rollout
from occplan.constants import (
    EGO_LENGTH,
    EGO_MAX_ACCEL,
    EGO_MAX_SPEED,
    EGO_MAX_STEER,
    EGO_MAX_STEER_RATE,
    EGO_MIN_ACCEL,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_STEER_RATE_SPEED,
    EGO_WHEELBASE,
    EGO_WIDTH,
    LIDAR2EGO_TRANSLATION,
    METRIC_EGO_BOX_OFFSET,
)
from occplan.errors import ConfigError, DataError

STATE_DIM = 5
CONTROL_DIM = 2
# state indices
IX, IY, IYAW, IV, ISTEER = range(STATE_DIM)
# control indices
IACCEL, ISTEER_RATE = range(CONTROL_DIM)

# Tolerance when checking that a plan respects its limits (solver round-off).
LIMIT_TOLERANCE = 1e-6


@dataclass(frozen=True)
class VehicleLimits:
    """Vehicle geometry and actuation limits (defaults: the nuScenes Renault Zoe).

    Hard limits (``max_steer``, ``max_steer_rate``, accel and speed bounds) are
    constraints of both MPC back ends and are never violated by a returned
    plan; ``max_lateral_accel`` is soft (penalised, see ``MPCWeights``);
    ``hard_lateral_accel`` is a constraint of both back ends on the solved plan (OSQP:
    linearised per SQP iterate, so held to the linearisation error; relaxed at the
    steps where the start state cannot meet it, :func:`controllers.problem.lateral_bounds`;
    a fallback plan tracks the reference and may exceed it).

    At speed two bounds take over from the fixed ones: the lateral-acceleration bounds
    cap the steering angle at ``atan(L a_lat / v^2)`` (0.007 rad at 40 m/s for 4.5 m/s^2),
    and the steering rate is bounded by :func:`steer_rate_bound` above
    ``steer_rate_speed`` (a hard limit like ``max_steer_rate``). Below that speed both are
    as before: an urban plan never meets the speed-dependent rate bound.
    """

    wheelbase: float = EGO_WHEELBASE  # [m] rear axle to front axle
    length: float = EGO_LENGTH  # [m] collision box length
    width: float = EGO_WIDTH  # [m] collision box width
    rear_axle_to_center: float = EGO_REAR_AXLE_TO_CENTER  # [m] box centre ahead of the rear axle
    max_steer: float = EGO_MAX_STEER  # [rad] |front wheel angle|
    max_steer_rate: float = EGO_MAX_STEER_RATE  # [rad/s] |d steer / dt|
    min_accel: float = EGO_MIN_ACCEL  # [m/s^2] strongest braking
    max_accel: float = EGO_MAX_ACCEL  # [m/s^2]
    min_speed: float = 0.0  # [m/s] no reversing
    max_speed: float = EGO_MAX_SPEED  # [m/s] top of the speed range (configurable)
    max_lateral_accel: float = 4.0  # [m/s^2] soft limit on v^2 tan(steer) / L
    hard_lateral_accel: float = 4.5  # [m/s^2] hard limit on |v^2 tan(steer) / L| (inf: none)
    num_discs: int = 3  # discs covering the collision box (>= 3, see footprint_discs)
    steer_rate_speed: float = EGO_STEER_RATE_SPEED  # [m/s] above it |steer rate| <=
    # max_steer_rate * (steer_rate_speed / v)^2 (steer_rate_bound; inf: no speed dependence)

    def __post_init__(self):
        positive = ("wheelbase", "length", "width", "max_steer", "max_steer_rate", "max_speed",
                    "max_lateral_accel")  # fmt: skip
        for name in positive:
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"VehicleLimits.{name}: expected > 0, got {getattr(self, name)}")
        if not self.steer_rate_speed > 0:  # inf allowed (no speed dependence); NaN fails
            raise ConfigError(f"VehicleLimits.steer_rate_speed: expected > 0 m/s, got "
                              f"{self.steer_rate_speed}")  # fmt: skip
        if not self.min_accel < 0 < self.max_accel:
            raise ConfigError(
                f"VehicleLimits: expected min_accel < 0 < max_accel, "
                f"got {self.min_accel}, {self.max_accel}"
            )
        if not 0 <= self.min_speed < self.max_speed:
            raise ConfigError(
                f"VehicleLimits: expected 0 <= min_speed < max_speed, "
                f"got {self.min_speed}, {self.max_speed}"
            )
        if self.num_discs < 3:
            raise ConfigError(f"VehicleLimits.num_discs: expected >= 3, got {self.num_discs}")
        if not self.hard_lateral_accel >= self.max_lateral_accel:  # NaN fails too
            raise ConfigError(
                f"VehicleLimits.hard_lateral_accel: expected >= max_lateral_accel "
                f"({self.max_lateral_accel}), got {self.hard_lateral_accel}"
            )


@dataclass(frozen=True)
class VehicleState:
    """Rear-axle state in the planning (current ego) frame.

    x, y [m]; yaw [rad]; v [m/s] (>= 0); steer [rad] front wheel angle.
    """

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    v: float = 0.0
    steer: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(
                value
            ):
                raise DataError(f"VehicleState.{f.name}: expected a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))

    def as_array(self) -> np.ndarray:
        """(5,) float64 ``(x, y, yaw, v, steer)``."""
        return np.array([self.x, self.y, self.yaw, self.v, self.steer], dtype=np.float64)

    @classmethod
    def from_array(cls, state: np.ndarray) -> VehicleState:
        """From a (5,) array ``(x, y, yaw, v, steer)``."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (STATE_DIM,):
            raise DataError(f"VehicleState.from_array: expected shape (5,), got {state.shape}")
        return cls(*(float(s) for s in state))


@dataclass(frozen=True)
class Footprint:
    """Discs covering the collision box.

    Disc j's centre is the rear axle + ``offsets[j]`` [m] along the heading +
    ``shifts[j]`` (2,) [m] fixed in the planning frame (zero for the discs of the
    car's own box; the published metric's axis-aligned box does not turn with the
    car, :func:`footprint_discs`). ``soft[j]`` (1 or 0) says whether disc j carries
    the soft clearance and off-road terms; every disc carries the hard clearance
    constraint. radius [m], the same for all discs.
    """

    offsets: np.ndarray
    radius: float
    shifts: np.ndarray | None = None
    soft: np.ndarray | None = None

    def __post_init__(self):
        offsets = np.ascontiguousarray(self.offsets, dtype=np.float64)
        d = offsets.shape[0]
        shifts = np.zeros((d, 2)) if self.shifts is None else self.shifts
        soft = np.ones(d) if self.soft is None else self.soft
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "shifts", np.ascontiguousarray(shifts, dtype=np.float64))
        object.__setattr__(self, "soft", np.ascontiguousarray(soft, dtype=np.float64))
        if offsets.ndim != 1 or self.shifts.shape != (d, 2) or self.soft.shape != (d,):
            raise ConfigError(f"Footprint: expected offsets (D,), shifts (D, 2), soft (D,), got "
                              f"{offsets.shape}, {self.shifts.shape}, {self.soft.shape}")
        arrays = (offsets, self.shifts, self.soft)
        if not (all(np.isfinite(x).all() for x in arrays) and np.isin(self.soft, (0.0, 1.0)).all()
                and math.isfinite(self.radius) and self.radius > 0):  # fmt: skip
            raise ConfigError("Footprint: offsets and shifts must be finite, soft 0 or 1, radius "
                              f"> 0; got soft {self.soft.tolist()}, radius {self.radius}")

    def centers(self, states: np.ndarray) -> np.ndarray:
        """Disc centres (..., D, 2) [m] of rear-axle states (..., >=3) (x, y, yaw, ...)."""
        states = np.asarray(states, dtype=np.float64)
        c, s = np.cos(states[..., IYAW]), np.sin(states[..., IYAW])
        off = self.offsets
        cx = states[..., IX, None] + c[..., None] * off + self.shifts[:, 0]  # (..., D)
        cy = states[..., IY, None] + s[..., None] * off + self.shifts[:, 1]
        return np.stack([cx, cy], axis=-1)


def footprint_discs(limits: VehicleLimits, protocol_box: bool = False,
                    lidar_offset: float = LIDAR2EGO_TRANSLATION[0],
                    protocol_margin: float = 0.0) -> Footprint:  # fmt: skip
    """Cover the ``length x width`` box with ``num_discs`` equal discs.

    Derivation: cut the box along its length into D equal cells of size
    ``(length / D) x width``; the smallest disc containing a cell is centred on
    it with radius ``sqrt((length / (2 D))^2 + (width / 2)^2)`` (its corners lie
    on the circle). The union of the D discs covers the box. Centres, measured
    from the rear axle along the heading, are
    ``rear_axle_to_center - length / 2 + (i + 1/2) length / D``. Zoe, D = 3:
    radius 1.149 m, offsets (0.024, 1.385, 2.746) m.

    ``protocol_box`` adds D discs (hard clearance only, ``soft`` 0) covering the ego
    box of the published collision metric (``occplan.metrics.planning``): the same
    ``length x width``, centred ``METRIC_EGO_BOX_OFFSET`` (0.5 m) ahead of the lidar
    waypoint along the planning frame's x axis and never turned with the heading
    (the current lidar frame's forward axis is the planning frame's x). The lidar
    origin is ``lidar_offset`` [m] ahead of the rear axle along the heading (nuScenes'
    LIDAR_TOP, 0.944 m; its lateral offset is 0). In a turn that box reaches where the
    car is not, and the metric counts a collision there although the car is clear.

    ``protocol_margin`` [m] > 0 adds a second row of D discs, shifted ``protocol_margin``
    to the left (planning frame +y, lidar -x): together they cover the box widened by the
    margin on its left. Why that side: the metric tests the box as the cells of a 0.5 m
    raster at ``trunc(x / 0.5 + j)``, which truncates towards lidar -x, so those cells lie
    up to 0.58 m left of the box, 0.08 m right of it and 0.46 m behind it (never ahead),
    against an agent raster whose outline cells reach past the agent's box: a turned car
    on the left "collides" while its box is 0.6 m clear. The hard clearance
    (``safety_margin``) covers the other sides' overhang.
    """
    d = limits.num_discs
    cell = limits.length / d
    radius = math.hypot(cell / 2.0, limits.width / 2.0)
    along = -limits.length / 2.0 + cell * (np.arange(d) + 0.5)  # cell centres from the box centre
    offsets = limits.rear_axle_to_center + along
    if not protocol_box:
        return Footprint(offsets=offsets, radius=radius)
    if not (math.isfinite(protocol_margin) and 0.0 <= protocol_margin < limits.width / 2.0):
        raise ConfigError(f"footprint_discs: protocol_margin must be in [0, {limits.width / 2.0}) "
                          f"m (half the width), got {protocol_margin}")  # fmt: skip
    sides = (0.0,) if protocol_margin == 0.0 else (0.0, protocol_margin)  # left: +y
    shifts = np.zeros(((1 + len(sides)) * d, 2))
    for row, side in enumerate(sides, start=1):
        shifts[row * d:(row + 1) * d, 0] = METRIC_EGO_BOX_OFFSET + along
        shifts[row * d:(row + 1) * d, 1] = side
    n_box = len(sides) * d
    return Footprint(offsets=np.concatenate([offsets, np.full(n_box, float(lidar_offset))]),
                     radius=radius, shifts=shifts,
                     soft=np.concatenate([np.ones(d), np.zeros(n_box)]))  # fmt: skip


# --- dynamics ------------------------------------------------------------------------


def bicycle_step(states: np.ndarray, controls: np.ndarray, dt: float, wheelbase: float):
    """One step of the discrete bicycle model, batch-first.

    states (..., 5) ``(x, y, yaw, v, steer)``; controls (..., 2) ``(accel, steer_rate)``;
    dt [s]; wheelbase [m]. Returns next states (..., 5).
    """
    x, y, yaw, v, steer = np.moveaxis(np.asarray(states, dtype=np.float64), -1, 0)
    a, r = np.moveaxis(np.asarray(controls, dtype=np.float64), -1, 0)
    vm = v + 0.5 * dt * a
    sm = steer + 0.5 * dt * r
    w = vm * np.tan(sm) / wheelbase  # yaw rate at the midpoint [rad/s]
    ym = yaw + 0.5 * dt * w
    return np.stack(
        [x + dt * vm * np.cos(ym), y + dt * vm * np.sin(ym), yaw + dt * w, v + dt * a,
         steer + dt * r],
        axis=-1,
    )  # fmt: skip


def bicycle_step_jacobians(states: np.ndarray, controls: np.ndarray, dt: float, wheelbase: float):
    """Next states and Jacobians of :func:`bicycle_step`, vectorised over steps.

    states (T, 5), controls (T, 2) -> (next (T, 5), A (T, 5, 5) = d next / d state,
    B (T, 5, 2) = d next / d control).
    """
    states = np.asarray(states, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    n = states.shape[0]
    yaw, v, steer = states[:, IYAW], states[:, IV], states[:, ISTEER]
    a, r = controls[:, IACCEL], controls[:, ISTEER_RATE]
    vm = v + 0.5 * dt * a
    sm = steer + 0.5 * dt * r
    tn = np.tan(sm)
    sec2 = 1.0 + tn * tn
    w = vm * tn / wheelbase
    ym = yaw + 0.5 * dt * w
    cm, sn = np.cos(ym), np.sin(ym)
    nxt = np.stack(
        [states[:, IX] + dt * vm * cm, states[:, IY] + dt * vm * sn, yaw + dt * w, v + dt * a,
         steer + dt * r],
        axis=-1,
    )  # fmt: skip
    # partials of w and ym
    dw_dv = tn / wheelbase
    dw_ds = vm * sec2 / wheelbase
    dw_da = 0.5 * dt * dw_dv
    dw_dr = 0.5 * dt * dw_ds
    dym_dv, dym_ds = 0.5 * dt * dw_dv, 0.5 * dt * dw_ds
    dym_da, dym_dr = 0.5 * dt * dw_da, 0.5 * dt * dw_dr
    A = np.zeros((n, STATE_DIM, STATE_DIM))
    B = np.zeros((n, STATE_DIM, CONTROL_DIM))
    A[:, IX, IX] = 1.0
    A[:, IX, IYAW] = -dt * vm * sn
    A[:, IX, IV] = dt * cm - dt * vm * sn * dym_dv
    A[:, IX, ISTEER] = -dt * vm * sn * dym_ds
    A[:, IY, IY] = 1.0
    A[:, IY, IYAW] = dt * vm * cm
    A[:, IY, IV] = dt * sn + dt * vm * cm * dym_dv
    A[:, IY, ISTEER] = dt * vm * cm * dym_ds
    A[:, IYAW, IYAW] = 1.0
    A[:, IYAW, IV] = dt * dw_dv
    A[:, IYAW, ISTEER] = dt * dw_ds
    A[:, IV, IV] = 1.0
    A[:, ISTEER, ISTEER] = 1.0
    B[:, IX, IACCEL] = 0.5 * dt * dt * cm - dt * vm * sn * dym_da
    B[:, IX, ISTEER_RATE] = -dt * vm * sn * dym_dr
    B[:, IY, IACCEL] = 0.5 * dt * dt * sn + dt * vm * cm * dym_da
    B[:, IY, ISTEER_RATE] = dt * vm * cm * dym_dr
    B[:, IYAW, IACCEL] = dt * dw_da
    B[:, IYAW, ISTEER_RATE] = dt * dw_dr
    B[:, IV, IACCEL] = dt
    B[:, ISTEER, ISTEER_RATE] = dt
    return nxt, A, B


def bicycle_step_casadi(state, control, dt: float, wheelbase: float):
    """:func:`bicycle_step` on CasADi symbols: state (5,), control (2,) -> next (5,)."""
    import casadi as ca

    x, y, yaw, v, steer = (state[i] for i in range(STATE_DIM))
    a, r = control[0], control[1]
    vm = v + 0.5 * dt * a
    sm = steer + 0.5 * dt * r
    w = vm * ca.tan(sm) / wheelbase
    ym = yaw + 0.5 * dt * w
    return ca.vertcat(
        x + dt * vm * ca.cos(ym), y + dt * vm * ca.sin(ym), yaw + dt * w, v + dt * a, steer + dt * r
    )


def simulate(initial_state: VehicleState | np.ndarray, controls: np.ndarray, dt: float,
             wheelbase: float = EGO_WHEELBASE) -> np.ndarray:  # fmt: skip
    """Forward-simulate controls (T, 2) from a state: returns states (T + 1, 5).

    Plain model, no saturation: use :func:`saturate_controls` first to keep the
    speed and steering inside their limits. Vectorised: speed, steering and
    heading of :func:`bicycle_step` do not depend on the position, so every
    quantity is a cumulative sum (summed in step order, as the step loop would).
    """
    x0 = initial_state.as_array() if isinstance(initial_state, VehicleState) else initial_state
    x0 = np.asarray(x0, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    if x0.shape != (STATE_DIM,) or controls.ndim != 2 or controls.shape[1] != CONTROL_DIM:
        raise DataError(
            f"simulate: expected state (5,) and controls (T, 2), got {x0.shape}, {controls.shape}"
        )
    return _rollout(x0, controls[:, IACCEL], controls[:, ISTEER_RATE], dt, wheelbase)


def _rollout(x0: np.ndarray, a: np.ndarray, r: np.ndarray, dt: float, wheelbase: float
             ) -> np.ndarray:  # fmt: skip
    """Vectorised :func:`bicycle_step` chain: states (T + 1, 5) from x0 (5,), a, r (T,)."""
    v = np.cumsum(np.concatenate([[x0[IV]], dt * a]))
    s = np.cumsum(np.concatenate([[x0[ISTEER]], dt * r]))
    vm = v[:-1] + 0.5 * dt * a
    w = vm * np.tan(s[:-1] + 0.5 * dt * r) / wheelbase
    yaw = np.cumsum(np.concatenate([[x0[IYAW]], dt * w]))
    ym = yaw[:-1] + 0.5 * dt * w
    x = np.cumsum(np.concatenate([[x0[IX]], dt * vm * np.cos(ym)]))
    y = np.cumsum(np.concatenate([[x0[IY]], dt * vm * np.sin(ym)]))
    return np.stack([x, y, yaw, v, s], axis=-1)


def saturate_controls(initial_state: np.ndarray, controls: np.ndarray, dt: float,
                      limits: VehicleLimits) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Clip controls (T, 2) so the simulated plan respects every hard limit.

    Step by step: accel within [min_accel, max_accel] and such that the next speed
    stays in [min_speed, max_speed]; steering rate within +-max_steer_rate and
    such that the next steering stays within +-max_steer. Controls already
    inside the limits are returned unchanged. A start state outside the speed /
    steering bounds is brought back as fast as the rate limits allow.
    Compiled (:func:`controllers.kernels.saturated_rollout`).
    Returns (controls (T, 2), states (T + 1, 5)).
    """
    u = np.ascontiguousarray(controls, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != CONTROL_DIM:
        raise DataError(f"saturate_controls: expected controls (T, 2), got {u.shape}")
    x0 = np.ascontiguousarray(initial_state, dtype=np.float64)
    u_out = np.empty_like(u)
    states = np.empty((u.shape[0] + 1, STATE_DIM))
    saturated_rollout(x0, u, dt, limits_vector(limits), u_out, states)
    return u_out, states


def steer_rate_bound(speed: np.ndarray | float, limits: VehicleLimits) -> np.ndarray:
    """Bound [rad/s] on |steer rate| at speed [m/s] (any shape): ``max_steer_rate`` up to
    ``steer_rate_speed``, then ``max_steer_rate * (steer_rate_speed / v)^2``.

    Why: the lateral jerk of a steering change is about ``v^2 * steer_rate / L``; a fixed
    rate bound that suits town lets a car at 40 m/s jerk sideways four times as hard as
    at 20 m/s. Above ``steer_rate_speed`` the bound holds that jerk at its value there.
    A control step's bound is taken at the higher of its two speeds (start and end).
    """
    v = np.maximum(np.asarray(speed, dtype=np.float64), 1e-9)
    return limits.max_steer_rate * np.minimum(1.0, (limits.steer_rate_speed / v) ** 2)


def limit_violation(states: np.ndarray, controls: np.ndarray, limits: VehicleLimits) -> float:
    """Largest violation (>= 0) of the hard limits by states (T+1, 5) and controls (T, 2).

    Units mixed ([m/s], [rad], [m/s^2], [rad/s]); 0 means every limit holds.
    The start state (row 0) is not the plan's choice and is not checked; the steering
    rate of step k is held to :func:`steer_rate_bound` at the higher of speeds k, k+1.
    """
    v, s = states[1:, IV], states[1:, ISTEER]
    a, r = controls[:, IACCEL], controls[:, ISTEER_RATE]
    rate_max = steer_rate_bound(np.maximum(states[:-1, IV], states[1:, IV]), limits)
    parts = [
        limits.min_speed - v, v - limits.max_speed, np.abs(s) - limits.max_steer,
        limits.min_accel - a, a - limits.max_accel, np.abs(r) - rate_max,
    ]  # fmt: skip
    return float(max(0.0, max(float(np.max(p)) for p in parts)))


def lateral_accel(states: np.ndarray, wheelbase: float) -> np.ndarray:
    """Lateral acceleration v^2 tan(steer) / L [m/s^2] of states (..., 5)."""
    return states[..., IV] ** 2 * np.tan(states[..., ISTEER]) / wheelbase
