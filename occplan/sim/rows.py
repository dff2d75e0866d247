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

Every learned row shares one world model (``occplan.planner.Planner`` with the planner
YAML's defaults). Users drop their own planner in as an ``AbstractPlanner``
(:func:`occplan.sim.run_episode` takes any).
"""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

import numpy as np

from controllers import MPCConfig
from occplan.constants import NUM_FUTURE
from occplan.data.types import Trajectory
from occplan.errors import ConfigError
from occplan.planner import LEARNED, Planner, check_plan, make_controller
from occplan.planners import (
    AbstractPlanner,
    ConstantVelocityPlanner,
    EgoObservation,
    PlannerOutput,
)
from occplan.sim.loop import EXPERT, PrivilegedPlanner
from worldmodel import Forecaster, load_checkpoint
from worldmodel.checkpoint import resolve_checkpoint

LEARNED_ROWS = ("learned", "learned+osqp", "learned+casadi", "oracle-mpc")
RULE_ROWS = ("cv-idm", "pdm-closed")
ROWS = (EXPERT, "cv", *LEARNED_ROWS, *RULE_ROWS)
DEFAULT_ROWS = (EXPERT, "learned", "learned+osqp", "oracle-mpc")


class ForecastPlanner(AbstractPlanner):
    """The world model's plan, refined by ``controller`` (None: the learned plan alone) on
    the forecast's cost maps. ``last`` keeps the latest ``PlanResult`` (for plots)."""

    def __init__(self, name: str, planner: Planner, controller=None) -> None:
        self.name, self.planner, self.controller = name, planner, controller
        self.control_dt = None if controller is None else controller.config.dt
        self.last = None
        self.last_fallback = False

    def _result(self, o: EgoObservation, source: str, **kw):
        plans = self.planner.plan_sources(
            o.history_occ, o.history_disp, o.command, history_command=o.history_command,
            sources=(source,), yaw_change=o.yaw_change, speed_limit=o.speed_limit,
            controllers=() if self.controller is None else (self.controller,), **kw)
        key = LEARNED if self.controller is None else self.controller.backend
        return plans[source][key]

    def _output(self, result) -> PlannerOutput:
        self.last = result
        self.last_fallback = result.fallback is not None
        controls = None if result.mpc is None else result.mpc.controls
        return PlannerOutput(Trajectory(check_plan(result.plan_lidar)), controls)

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        return self._output(self._result(observation, "forecast"))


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
    out: dict[str, AbstractPlanner | None] = {}
    for n in names:
        if n == EXPERT:
            out[n] = None
        elif n == "cv":
            out[n] = ConstantVelocityPlanner()
        elif n == "learned":
            out[n] = ForecastPlanner(n, Planner(forecaster, None))
        elif n in ("learned+osqp", "learned+casadi"):
            ctrl = make_controller(n.split("+")[1], mpc_config)
            out[n] = ForecastPlanner(n, Planner(forecaster, ctrl), ctrl)
        elif n == "oracle-mpc":
            ctrl = make_controller("osqp", mpc_config)
            out[n] = OracleMPCPlanner(n, Planner(forecaster, ctrl), ctrl)
        else:
            out[n] = _rule_planner(n)
    return out


def _rule_planner(name: str) -> AbstractPlanner:
    mod = importlib.import_module("occplan.rule_planners")
    cls = {"cv-idm": "IDMPlanner", "pdm-closed": "PDMClosedPlanner"}[name]
    planner = getattr(mod, cls)()
    planner.name = name
    return planner

