"""Rule-based planners as plug-ins (:class:`occplan.planners.AbstractPlanner`): the
closed-loop baselines a learned planner has to clear.

* :class:`IDMPlanner` (``cv-idm``): constant velocity along the current heading and turn,
  braking with IDM for the nearest object ahead in the ego's corridor.
* :class:`PDMClosedPlanner` (``pdm-closed``): PDM-Closed's planning step (tuplan_garage):
  centreline proposals at several target speeds and lateral offsets, each simulated with
  IDM, scored on a constant-velocity forecast of the objects; the best one is the plan.

Both read what the ego observed (:class:`occplan.planners.EgoObservation`): ``objects``
(current boxes and velocities, lidar frame; no futures), ``route`` (the centreline,
lidar frame; without one, the constant-velocity path) and ``speed_limit``. Their stages are
the components of :mod:`occplan.proposals`, which the MPC's candidate-set reference shares.
Plans: 6 lidar-origin waypoints at 0.5 .. 3.0 s in the current lidar frame [m].
"""

from __future__ import annotations

import numpy as np

from occplan.data.types import Trajectory
from occplan.planner import check_plan
from occplan.planners import AbstractPlanner, EgoObservation, PlannerOutput
from occplan.proposals import (
    IDMConfig,
    ObjectJudge,
    ObjectLeaders,
    Path,
    ProposalConfig,
    ScoreConfig,
    best_trajectory,
    constant_velocity_path,
    current_speed,
    generate_proposals,
    score_trajectories,
)


def _output(waypoints: np.ndarray) -> PlannerOutput:
    return PlannerOutput(Trajectory(check_plan(waypoints)))


class IDMPlanner(AbstractPlanner):
    """Constant velocity along the current heading and turn rate
    (:func:`occplan.proposals.constant_velocity_path`), braking with IDM for the nearest
    object ahead in the ego's corridor (``EgoObservation.objects`` moved at constant
    velocity); never faster than the ego is now. No map needed."""

    name = "cv-idm"

    def __init__(self, idm: IDMConfig | None = None):
        self.config = ProposalConfig(lateral_offsets=(0.0,), speed_scales=(1.0,),
                                     idm=idm or IDMConfig())

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        o = observation
        v0 = current_speed(o.history_disp)
        path = constant_velocity_path(o.history_disp, o.yaw_change)
        traj = generate_proposals(path, v0, v0, ObjectLeaders(o.objects), self.config, "cv")
        return _output(traj.waypoints()[0])


class PDMClosedPlanner(AbstractPlanner):
    """PDM-Closed on what the ego observed, in its stages:

    1. the path: ``EgoObservation.route`` from the ego's place on it (without a route, the
       constant-velocity path);
    2. proposals: every lateral offset x every target speed (fractions of ``speed_limit``,
       else of the current speed), simulated with IDM behind the objects'
       constant-velocity forecast (:func:`occplan.proposals.generate_proposals`);
    3. scores: at-fault collision with the forecast boxes, time-to-collision, progress and
       comfort (:func:`occplan.proposals.score_trajectories`, :class:`ObjectJudge`);
    4. the best proposal's six waypoints. ``last_choice`` names it.
    """

    name = "pdm-closed"

    def __init__(self, proposals: ProposalConfig | None = None,
                 scoring: ScoreConfig | None = None):  # fmt: skip
        self.proposals = proposals or ProposalConfig()
        self.scoring = scoring or ScoreConfig()
        self.last_choice: str | None = None

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        o = observation
        v0 = current_speed(o.history_disp)
        if o.route is not None:
            path, prefix = Path.from_points(np.asarray(o.route, np.float64), np.zeros(2)), "route"
        else:
            path, prefix = constant_velocity_path(o.history_disp, o.yaw_change), "cv"
        target = v0 if o.speed_limit is None else float(o.speed_limit)
        traj = generate_proposals(path, v0, target, ObjectLeaders(o.objects), self.proposals,
                                  prefix)  # fmt: skip
        scores = score_trajectories(traj, ObjectJudge(o.objects)(traj, self.scoring),
                                    self.scoring, path)  # fmt: skip
        best = best_trajectory(scores)
        self.last_choice = traj.names[best]
        return _output(traj.waypoints()[best])


__all__ = ["IDMPlanner", "PDMClosedPlanner"]
