"""occplan controllers: a kinematic bicycle model and an MPC with two back ends.

Public API::

    from controllers import MPCConfig, VehicleLimits, VehicleState, MPCResult, build_controller
    ctrl = build_controller(MPCConfig(), backend="osqp")  # or "casadi"; set up once
    res = ctrl.solve(initial_state, reference_poses_ego, costmaps, warm_start=None)

Frames: the planning frame is the current EGO frame (x forward, y left); all
poses are rear-axle poses. See :mod:`controllers.reference` for the
conversions from / to the learned plan's lidar-frame waypoints.
"""

from controllers.problem import (
    CasadiOptions,
    MPCConfig,
    MPCResult,
    MPCWeights,
    OSQPOptions,
    SolverStatus,
    evaluate_cost,
)
from controllers.reference import (
    estimate_initial_state,
    lidar_waypoints_to_rear_axle,
    rear_axle_to_lidar_waypoints,
)
from controllers.vehicle import (
    Footprint,
    VehicleLimits,
    VehicleState,
    footprint_discs,
    limit_violation,
    saturate_controls,
    simulate,
)
from occplan.errors import ConfigError

BACKENDS = ("osqp", "casadi")


def build_controller(config: MPCConfig, backend: str = "osqp"):
    """An MPC controller for ``config`` with the named back end ("osqp" or "casadi").

    The problem structure is built here, once (``setup``); each ``solve`` only
    updates numbers. Both controllers have the same ``solve`` signature.
    """
    if backend == "osqp":
        from controllers.osqp_backend import OSQPController

        return OSQPController(config)
    if backend == "casadi":
        from controllers.casadi_backend import CasadiController

        return CasadiController(config)
    raise ConfigError(f"build_controller: backend {backend!r} not in {BACKENDS}")


__all__ = [
    "BACKENDS", "CasadiOptions", "Footprint", "MPCConfig", "MPCResult", "MPCWeights",
    "OSQPOptions", "SolverStatus", "VehicleLimits", "VehicleState", "build_controller",
    "estimate_initial_state",
    "evaluate_cost", "footprint_discs", "lidar_waypoints_to_rear_axle", "limit_violation",
    "rear_axle_to_lidar_waypoints", "saturate_controls", "simulate",
]  # fmt: skip
