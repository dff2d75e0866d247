"""Planners as plug-ins: one small interface, any planner behind it.

A planner sees what the ego observed (:class:`EgoObservation`) and returns a
:class:`PlannerOutput`: a 6-step trajectory (lidar-origin waypoints in the current LIDAR
frame, x right, y forward, 0.5 s apart, the info pickle's convention) and, optionally,
the controls that drive it. Scoring never knows which planner made a plan::

    class MyPlanner(AbstractPlanner):
        name = "mine"
        def compute_plan(self, observation):
            return PlannerOutput(Trajectory(my_model(observation.history_occ)))

Implemented here: the world-model planner (:class:`WorldModelPlanner`, wrapping
:class:`occplan.planner.Planner`), constant velocity, the GT replay and a planner that
reads a plans file (:class:`FilePlanner`, the format of ``occplan score --plans``;
:func:`write_plans` writes one; the README, "Your own planner", documents the format).
"""

from __future__ import annotations

import json
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.constants import NUM_FUTURE
from occplan.costmap.maps import CostMaps
from occplan.data.types import TrackedObjects, Trajectory
from occplan.errors import DataError
from occplan.planner import Planner, check_plan, constant_velocity_lidar, history_yaw_change
from occplan.validate import polyline


@dataclass(frozen=True)
class EgoObservation:
    """What the ego observed at the current frame: its input to a planner.

    history_occ: (5, X, Y, Z) uint8 class ids, each frame in its own ego frame.
    history_disp: (5, 2) [m] ego displacement into each history frame, lidar frame.
    command: (3,) one-hot [right, left, straight] route command, or None (withheld).
    history_command: (5, 3) commands of the history frames, or None.
    yaw_change: [rad] heading change over the last history step.
    token: sample token of the current frame (how plans are keyed in files).
    objects: the road users perceived now (:class:`TrackedObjects`, current lidar frame,
      no futures), or None; object-based planners read it, the world model does not.
    route: (M, 2) [m] the route's centreline ahead of the ego in the current lidar frame,
      ordered along the direction of travel, or None where no map is known (open-loop
      logs); rule-based planners build their proposals on it.
    speed_limit: [m/s] the speed limit of the ego's road, or None.
    """

    token: str
    history_occ: np.ndarray
    history_disp: np.ndarray
    command: np.ndarray | None = None
    history_command: np.ndarray | None = None
    yaw_change: float = 0.0
    objects: TrackedObjects | None = None
    route: np.ndarray | None = None
    speed_limit: float | None = None

    def __post_init__(self):
        w = f"EgoObservation({self.token})"
        if self.objects is not None and not isinstance(self.objects, TrackedObjects):
            raise DataError(f"{w}: objects must be TrackedObjects, got {type(self.objects)}")
        if self.route is not None:
            polyline(f"{w}: route", self.route)
        if self.speed_limit is not None and not (np.isfinite(self.speed_limit)
                                                 and self.speed_limit > 0):  # fmt: skip
            raise DataError(f"{w}: speed_limit must be a positive number, got {self.speed_limit}")

    @classmethod
    def from_sample(cls, sample, use_command: bool = True) -> EgoObservation:
        """The observation of a :class:`occplan.data.dataset.PlanningSample` (its past only)."""
        return cls(sample.token, np.asarray(sample.history_occ),
                   np.asarray(sample.history_disp, dtype=np.float64),
                   sample.command if use_command else None,
                   sample.history_command if use_command else None,
                   history_yaw_change(sample), objects=sample.agents.tracked())  # fmt: skip


@dataclass(frozen=True)
class PlannerOutput:
    """A planner's answer. trajectory: 6 waypoints, lidar frame [m]; controls: optional
    (N, 2) (acceleration [m/s^2], steering rate [rad/s]) at the planner's own step;
    costmaps: optional, the cost maps the plan was made on (current ego frame), which the
    closed-loop GIF draws."""

    trajectory: Trajectory
    controls: np.ndarray | None = None
    costmaps: CostMaps | None = None

    def __post_init__(self):
        if self.trajectory.frame != "lidar" or len(self.trajectory) != NUM_FUTURE:
            raise DataError(f"PlannerOutput: expected {NUM_FUTURE} lidar-frame waypoints, got "
                            f"{len(self.trajectory)} in {self.trajectory.frame!r}")  # fmt: skip
        if self.controls is not None:
            c = np.asarray(self.controls)
            if c.ndim != 2 or c.shape[1] != 2 or not np.all(np.isfinite(c)):
                raise DataError(f"PlannerOutput.controls: expected finite (N, 2), got {c.shape}")
        if self.costmaps is not None and not isinstance(self.costmaps, CostMaps):
            raise DataError(f"PlannerOutput.costmaps: expected CostMaps or None, got "
                            f"{type(self.costmaps).__name__}")  # fmt: skip


class AbstractPlanner(ABC):
    """One method: from what the ego observed to a trajectory (and optionally controls)."""

    name: str = "planner"

    @abstractmethod
    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        """The plan for one observation."""


def _output(traj_lidar: np.ndarray, controls=None) -> PlannerOutput:
    return PlannerOutput(Trajectory(check_plan(traj_lidar)), controls)


class WorldModelPlanner(AbstractPlanner):
    """The world model's plan, refined by the planner's MPC where it has one (cost maps
    from the world model's own forecast); controls: the MPC's."""

    name = "occworld"

    def __init__(self, planner: Planner):
        self.planner = planner

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        o = observation
        if self.planner.controller is None and o.command is not None:  # no cost maps needed
            plan, _ = self.planner.learned_plan(o.history_occ, o.history_disp, o.command,
                                                history_command=o.history_command)  # fmt: skip
            return _output(plan)
        r = self.planner.plan(o.history_occ, o.history_disp, o.command,
                              history_command=o.history_command, yaw_change=o.yaw_change)
        return _output(r.plan_lidar, None if r.mpc is None else r.mpc.controls)


class ConstantVelocityPlanner(AbstractPlanner):
    """The displacement into the current frame repeated (the ``cv`` row, docs/metrics.md)."""

    name = "cv"

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        return _output(constant_velocity_lidar(observation.history_disp))


class GTReplayPlanner(AbstractPlanner):
    """The logged future of each sample (the ``gt`` row): an oracle for reference. Built
    from the samples it will be asked about; unlogged steps (mask 0) are 0."""

    name = "gt"

    def __init__(self, samples):
        self.plans = {s.token: np.where(np.asarray(s.gt_traj_mask)[:, None] > 0, s.gt_traj, 0.0)
                      for s in samples}  # fmt: skip

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        if observation.token not in self.plans:
            raise DataError(f"GTReplayPlanner: no logged future for sample {observation.token}")
        return _output(self.plans[observation.token])


class FilePlanner(AbstractPlanner):
    """Plans read from a plans file (:func:`read_plans`), e.g. another model's output;
    ``row`` picks one planner of a file that holds several."""

    def __init__(self, path: str | os.PathLike, row: str | None = None):
        self.path = Path(path)
        plans = read_plans(path)
        rows = {name for by_row in plans.values() for name in by_row}
        if row is None:
            if len(rows) != 1:
                raise DataError(f"{path}: holds the plans of {sorted(rows)}; pick one (row=)")
            row = next(iter(rows))
        self.name = row
        self.plans = {tok: by_row[row] for tok, by_row in plans.items() if row in by_row}

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        if observation.token not in self.plans:
            raise DataError(f"{self.path}: no plan for sample {observation.token}")
        return _output(self.plans[observation.token]["traj_lidar"])


# --- the plans file ---------------------------------------------------------------------


def read_plans(path: str | os.PathLike, default_row: str = "learned") -> dict[str, dict]:
    """``{token: {row: row_dict}}`` from a plans file (JSON lines). Each line is either

    * ``{"token": T, "traj_lidar": [[x, y], ...6]}``: one planner's plan (row
      ``default_row``); or
    * ``{"token": T, "rows": {name: {"traj_lidar": ..., ...}, ...}}``: several, e.g. a
      line of ``occplan eval``'s ``per_sample.jsonl`` (its solver fields are kept).

    Waypoints: lidar-origin, current LIDAR frame of sample T (x right, y forward) [m],
    cumulative, at 0.5 .. 3.0 s. Errors name the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: plans file not found")
    plans: dict[str, dict] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            d = json.loads(line)
        except json.JSONDecodeError as err:
            raise DataError(f"{where}: not JSON ({err.msg})") from None
        if not isinstance(d, dict) or not isinstance(d.get("token"), str):
            raise DataError(f"{where}: expected an object with a 'token' string")
        if "rows" in d:
            rows = d["rows"]
            if not isinstance(rows, dict) or not rows:
                raise DataError(f"{where}: 'rows' must map row names to plans")
        elif "traj_lidar" in d:
            rows = {default_row: {"traj_lidar": d["traj_lidar"]}}
        else:
            raise DataError(f"{where}: expected 'traj_lidar' (one plan) or 'rows'")
        for name, row in rows.items():
            if not isinstance(row, dict) or "traj_lidar" not in row:
                raise DataError(f"{where}: row {name!r} has no 'traj_lidar'")
            check_plan(row["traj_lidar"], f"{where}: row {name!r}: traj_lidar")
        if d["token"] in plans:
            raise DataError(f"{where}: sample {d['token']} appears twice")
        plans[d["token"]] = rows
    if not plans:
        raise DataError(f"{path}: no plans in the file")
    return plans


def write_plans(path: str | os.PathLike, plans: dict[str, np.ndarray]) -> Path:
    """Write ``{token: (6, 2) plan}`` as a plans file (one ``traj_lidar`` line each)."""
    lines = [json.dumps({"token": tok, "traj_lidar": check_plan(t).tolist()})
             for tok, t in plans.items()]  # fmt: skip
    atomic_write_text(Path(path), "\n".join(lines) + "\n")
    return Path(path)


def run_planner(planner: AbstractPlanner, samples, use_command: bool = True
                ) -> dict[str, np.ndarray]:  # fmt: skip
    """``{token: (6, 2) plan}`` of a planner over samples (for :func:`write_plans`)."""
    out = {}
    for s in samples:
        out[s.token] = planner.compute_plan(EgoObservation.from_sample(s, use_command)
                                            ).trajectory.xy  # fmt: skip
    return out
