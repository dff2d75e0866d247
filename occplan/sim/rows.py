"""The planner rows of a closed-loop run, by name.

* ``expert``: the synthetic expert (or the log) replayed over the episode;
* ``cv``: the last displacement repeated (constant velocity, no braking), tracked;
* ``learned``: the world model's plan (the mode of the route command), tracked;
* ``learned+osqp`` / ``learned+casadi``: that plan refined by the MPC on cost maps of the
  world model's own forecast, its controls applied;
* ``oracle-mpc``: the OSQP MPC refining the learned plan on privileged occupancy: the
  world's own prediction of the agents over the horizon (``World.predict_occupancy``), as
  the evaluation's ``gt`` source takes GT future occupancy;
* ``cv-idm`` / ``pdm-closed``: the rule-based planners of ``occplan.rule_planners`` where
  that module is installed.

Every learned row shares one world model; the MPC rows plan with the closed-loop settings
(:func:`closed_loop_configs`: the planner YAML's defaults with the observed road kept
under the car). Users drop their own planner in as an ``AbstractPlanner``
(:func:`occplan.sim.run_episode` takes any).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
from pathlib import Path

import numpy as np

from controllers import MPCConfig
from occplan.constants import KEYFRAME_DT, NUM_FUTURE
from occplan.costmap.road import RoadConfig
from occplan.data.types import Trajectory
from occplan.errors import ConfigError
from occplan.planner import (
    LEARNED,
    Planner,
    PlannerConfig,
    check_plan,
    default_mpc_config,
    default_planner_config,
    make_controller,
)
from occplan.planners import (
    AbstractPlanner,
    ConstantVelocityPlanner,
    EgoObservation,
    PlannerOutput,
)
from occplan.proposals import CandidateConfig
from occplan.sim.loop import EXPERT, PrivilegedPlanner
from worldmodel import Forecaster, load_checkpoint
from worldmodel.checkpoint import resolve_checkpoint

LEARNED_ROWS = ("learned", "learned+osqp", "learned+casadi", "oracle-mpc")
RULE_ROWS = ("cv-idm", "pdm-closed")
ROWS = (EXPERT, "cv", *LEARNED_ROWS, *RULE_ROWS)
DEFAULT_ROWS = (EXPERT, "learned", "learned+osqp", "oracle-mpc")

CLOSED_LOOP_ROAD = RoadConfig(observed=True, margin=1.0)
"""The road the closed-loop MPC keeps the car on: the observed frame's, eroded by 1 m."""
CLOSED_LOOP_OFFROAD_WEIGHT = 200.0
"""``MPCWeights.offroad`` in closed loop (the open-loop default is the planner YAML's)."""
CLOSED_LOOP_ALONG_SCALE = 0.2
"""``MPCWeights.along_scale`` in closed loop: lagging behind the reference along its path
costs a fifth of leaving its line by as much, so the MPC brakes behind what it meets
instead of swerving around it to keep up (docs/sim.md)."""
CLOSED_LOOP_CANDIDATES = CandidateConfig(lateral_offsets=(-1.0, 0.0, 1.0),
                                         speed_scales=(0.0, 0.4, 0.7, 1.0),
                                         paths=("learned", "route"), switch_margin=0.2,
                                         offroad_tolerance=0.0)
"""The MPC's reference in closed loop (``PlannerConfig.reference: candidates``): the
learned plan, its other modes, constant velocity, and IDM proposals along the learned
plan's path (target: the current speed) and along the route (target: the speed limit),
each behind the first point the cost maps block, all scored on the same cost maps (the
forecast's, for ``learned+osqp``); a candidate replaces the learned plan when it scores
0.2 more (about half the progress weight: a learned plan that slows for what it sees is
kept, one that stands behind nothing is replaced), and no candidate's disc centre may
leave the eroded road (the body stays on it)."""


CLOSED_LOOP_VACATE_DECEL: float | None = 6.0
"""[m/s^2] ``DynamicCarryConfig.vacate_decel`` in closed loop (None: off, the union). 6
(0.6 g) drops the forecast's obstacles where an observed moving object cannot still be:
the world model kept fast traffic standing where it was seen, and every candidate ran
into it. Adopted with :data:`CLOSED_LOOP_DRIVEN_STEER` and
:data:`CLOSED_LOOP_ROUTE_CORRIDOR` by the rule registered before the seed-4500 check
(docs/sim.md, "Keeping to the route's lanes")."""
CLOSED_LOOP_DRIVEN_STEER = True
"""Whether the MPC rows start each solve from the steering their previous plan drove
(:func:`driven_steer`) instead of the history's estimate; adopted by the same rule."""
CLOSED_LOOP_ROUTE_CORRIDOR: float | None = 2.0
"""[m] ``CandidateConfig.route_corridor`` in closed loop (None: off). 2 fails a candidate
whose box centre strays more than 2 m from the route centreline (its body then more than
about 1 m into the next lane; lanes are 3.5 m): with the steering start fixed the car
followed learned plans into the empty oncoming lane, which the cost maps call drivable
(docs/sim.md, "Keeping to the route's lanes"); adopted by the same rule."""


def closed_loop_configs(mpc_config: MPCConfig | None = None
                        ) -> tuple[PlannerConfig, MPCConfig]:  # fmt: skip
    """(PlannerConfig, MPCConfig) of the closed-loop MPC rows: the shipped defaults with
    :data:`CLOSED_LOOP_ROAD`, the candidate reference :data:`CLOSED_LOOP_CANDIDATES`, the
    gt source's open-loop settings off (its 120 m maps and the protocol box's left row) and,
    unless ``mpc_config`` is given, :data:`CLOSED_LOOP_OFFROAD_WEIGHT` and
    :data:`CLOSED_LOOP_ALONG_SCALE`.

    The protocol box's left row answers the published open-loop metric's raster, which the
    closed-loop scores do not use; the oracle row's 120 m maps are not measured in closed
    loop, so it plans on the +-40 m maps its measured table was made with.

    Why only here: driven, the car must stay on its road for seconds, and with the
    open-loop road term the MPC rows left it in most episodes (docs/sim.md, "Leaving the
    road and drifting"); in the open-loop eval these settings were tried on one tuning
    split only (a fallback and a colliding step more on 30 windows), so the open-loop
    defaults, and the README's tables, stay as they were measured."""
    from dataclasses import replace

    base_pcfg = default_planner_config()
    pcfg = replace(base_pcfg, road=CLOSED_LOOP_ROAD, reference="candidates",
                   candidates=replace(CLOSED_LOOP_CANDIDATES,
                                      route_corridor=CLOSED_LOOP_ROUTE_CORRIDOR),
                   gt_x_range=None, gt_protocol_margin=None,
                   dynamic_carry=replace(base_pcfg.dynamic_carry,
                                         vacate_decel=CLOSED_LOOP_VACATE_DECEL))
    if mpc_config is None:
        base = default_mpc_config()
        mpc_config = replace(base, weights=replace(base.weights,
                                                   offroad=CLOSED_LOOP_OFFROAD_WEIGHT,
                                                   along_scale=CLOSED_LOOP_ALONG_SCALE))
    return pcfg, mpc_config


def driven_steer(states: np.ndarray, yaw_change: float, wheelbase: float,
                 interval: float = KEYFRAME_DT, dt: float = 0.1) -> float:  # fmt: skip
    """[rad] the front wheels' angle now, after the MPC plan ``states`` (N+1, 5) ``(x, y,
    yaw, v, steer)`` at ``dt`` [s] was driven for ``interval`` [s] and turned the car by
    ``yaw_change`` [rad]: its controls change the steering by what they planned, from a
    start angle the MPC only estimated, so the angle driven is the planned one plus a
    constant offset, the one whose turn over the interval (midpoint rule of the bicycle
    model, the plan's speeds) equals the observed heading change (a few Newton steps).

    Why: the estimate from the last 0.5 s's mean curvature
    (:func:`controllers.estimate_initial_state`) lags a steering wheel that moved within
    it by up to 0.15 rad in closed loop, and the MPC's steering-rate controls, applied
    from the true angle, then turn the car where no plan meant it to (docs/sim.md)."""
    n = int(round(interval / dt))
    st = np.asarray(states, dtype=np.float64)[: n + 1]
    vm = 0.5 * (st[:-1, 3] + st[1:, 3])
    sm = 0.5 * (st[:-1, 4] + st[1:, 4])
    offset = 0.0
    for _ in range(4):
        t = np.tan(sm + offset)
        f = dt * float(np.sum(vm * t)) / wheelbase - yaw_change
        df = dt * float(np.sum(vm * (1.0 + t * t))) / wheelbase
        if not df > 1e-6:
            break
        offset -= f / df
    return float(st[n, 4] + offset)


def _follows(previous: str | None, token: str) -> bool:
    """Whether observation ``token`` ("episode/step") comes later in the episode of
    ``previous``."""
    if previous is None:
        return False
    a, _, i = previous.rpartition("/")
    b, _, j = token.rpartition("/")
    return bool(a) and a == b and i.isdigit() and j.isdigit() and int(j) > int(i)


class ForecastPlanner(AbstractPlanner):
    """The world model's plan, refined by ``controller`` (None: the learned plan alone) on
    the forecast's cost maps. ``last`` keeps the latest ``PlanResult`` (for plots).

    With ``driven_steer`` (:data:`CLOSED_LOOP_DRIVEN_STEER`) the MPC rows start each solve
    from the steering their previous plan drove (:func:`driven_steer`) where the last
    0.5 s were driven by it: the observed step
    matches the plan's first 0.5 s (within 0.3 m + 10 % of its length) and both
    observations are of one episode (tokens ``episode/step``, the step later); otherwise,
    as at an episode's first replan, the history's estimate."""

    def __init__(self, name: str, planner: Planner, controller=None,
                 driven_steer: bool = False) -> None:  # fmt: skip
        self.name, self.planner, self.controller = name, planner, controller
        self.driven_steer = bool(driven_steer)
        self.control_dt = None if controller is None else controller.config.dt
        self.last = None
        self.last_fallback = False
        self._last_token: str | None = None

    def _steer(self, o: EgoObservation) -> float | None:
        """[rad] the steering the previous plan drove (:func:`driven_steer`), or None."""
        r, prev = self.last, self._last_token
        if not self.driven_steer or self.controller is None or r is None or r.mpc is None \
                or o.yaw_change is None or not _follows(prev, o.token):  # fmt: skip
            return None
        dt = self.controller.config.dt
        n = int(round(KEYFRAME_DT / dt))
        states = r.mpc.states
        if len(states) <= n:
            return None
        planned = float(np.hypot(*r.plan_lidar[0]))
        driven = float(np.hypot(*np.asarray(o.history_disp)[-1]))
        if abs(driven - planned) > 0.3 + 0.1 * planned:
            return None
        return driven_steer(states, float(o.yaw_change),
                            self.controller.config.limits.wheelbase, KEYFRAME_DT, dt)

    def _result(self, o: EgoObservation, source: str, **kw):
        steer = self._steer(o)
        self._last_token = o.token
        plans = self.planner.plan_sources(
            o.history_occ, o.history_disp, o.command, history_command=o.history_command,
            sources=(source,), yaw_change=o.yaw_change, speed_limit=o.speed_limit,
            controllers=() if self.controller is None else (self.controller,),
            route_lidar=o.route, steer=steer, **kw)
        key = LEARNED if self.controller is None else self.controller.backend
        return plans[source][key]

    def _output(self, result) -> PlannerOutput:
        self.last = result
        self.last_fallback = result.fallback is not None
        controls = None if result.mpc is None else result.mpc.controls
        return PlannerOutput(Trajectory(check_plan(result.plan_lidar)), controls,
                             result.costmaps)

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        o = observation
        if self.controller is None and o.command is not None:  # no cost maps: no decode
            plan, _ = self.planner.learned_plan(o.history_occ, o.history_disp, o.command,
                                                history_command=o.history_command,
                                                speed_limit=o.speed_limit)  # fmt: skip
            self.last, self.last_fallback = None, False
            return PlannerOutput(Trajectory(check_plan(plan)))
        return self._output(self._result(o, "forecast"))


class OracleMPCPlanner(ForecastPlanner, PrivilegedPlanner):
    """The MPC on the world's own prediction of the scene (privileged occupancy)."""

    def compute_plan_privileged(self, observation: EgoObservation,
                                future_occ: np.ndarray) -> PlannerOutput:  # fmt: skip
        poses = np.tile(np.eye(4), (NUM_FUTURE, 1, 1))  # frames rendered in the current ego frame
        return self._output(self._result(observation, "gt", future_occ=future_occ,
                                         future_poses=poses))  # fmt: skip

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        return PrivilegedPlanner.compute_plan(self, observation)


def rule_planners_available() -> bool:
    return importlib.util.find_spec("occplan.rule_planners") is not None


def build_rows(names: tuple[str, ...], checkpoint: str | Path = "occworld-tiny-synth",
               device: str = "cpu", mpc_config: MPCConfig | None = None
               ) -> dict[str, AbstractPlanner | None]:  # fmt: skip
    """``{row: planner}`` (None for the expert) for the row names, in order."""
    names = tuple(names)
    bad = [n for n in names if n not in ROWS]
    if bad or not names or len(set(names)) != len(names):
        raise ConfigError(f"sim rows: {bad or list(names)} is not a list of distinct names "
                          f"from {list(ROWS)}")  # fmt: skip
    rules = [n for n in names if n in RULE_ROWS]
    if rules and not rule_planners_available():
        raise ConfigError(f"sim rows {rules}: occplan.rule_planners is not installed")
    forecaster = None
    if any(n in LEARNED_ROWS for n in names):
        model, _, _ = load_checkpoint(resolve_checkpoint(checkpoint), map_location=device)
        model.to(device)
        forecaster = Forecaster(model)
    pcfg, mpc_config = closed_loop_configs(mpc_config)
    out: dict[str, AbstractPlanner | None] = {}
    for n in names:
        if n == EXPERT:
            out[n] = None
        elif n == "cv":
            out[n] = ConstantVelocityPlanner()
        elif n == "learned":
            out[n] = ForecastPlanner(n, Planner(forecaster, None, pcfg))
        elif n in ("learned+osqp", "learned+casadi"):
            ctrl = make_controller(n.split("+")[1], mpc_config)
            out[n] = ForecastPlanner(n, Planner(forecaster, ctrl, pcfg), ctrl,
                                     CLOSED_LOOP_DRIVEN_STEER)  # fmt: skip
        elif n == "oracle-mpc":
            ctrl = make_controller("osqp", mpc_config)
            out[n] = OracleMPCPlanner(n, Planner(forecaster, ctrl, pcfg), ctrl,
                                      CLOSED_LOOP_DRIVEN_STEER)  # fmt: skip
        else:
            out[n] = _rule_planner(n)
    return out


def row_configs(names: tuple[str, ...]) -> dict[str, dict]:
    """The configuration the rows ``names`` drive with, as plain dicts: the closed-loop
    planner and MPC (:func:`closed_loop_configs`) where a world-model row runs, and each
    rule-based row's own config dataclasses. The sim fingerprint holds it, so that a
    folder resumes only records made by the same planners."""
    from occplan.config import to_dict

    out: dict[str, dict] = {}
    if any(n in LEARNED_ROWS for n in names):
        pcfg, mcfg = closed_loop_configs()
        out["planner"], out["mpc"] = to_dict(pcfg), to_dict(mcfg)
        out["driven_steer"] = {"enabled": CLOSED_LOOP_DRIVEN_STEER}
    for n in names:
        if n in RULE_ROWS and rule_planners_available():
            planner = _rule_planner(n)
            out[n] = {k: to_dict(v) for k, v in vars(planner).items()
                      if dataclasses.is_dataclass(v)}  # fmt: skip
    return out


def _rule_planner(name: str) -> AbstractPlanner:
    mod = importlib.import_module("occplan.rule_planners")
    cls = {"cv-idm": "IDMPlanner", "pdm-closed": "PDMClosedPlanner"}[name]
    planner = getattr(mod, cls)()
    planner.name = name
    return planner

