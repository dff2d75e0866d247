"""Cost maps that reach past the current frame's +-40 m grid (PlannerConfig.costmap.x_range
ahead to 120 m, the option configs/planner-ahead.yaml): a stopped car that only the future
GT frames show, 52 m ahead of an ego at 20 m/s, is avoided by the MPC of both back ends
(which drive into it on +-40 m maps); by default the gt source's maps alone reach that far
(PlannerConfig.gt_x_range); the forecast gate keeps what lies beyond
the observed area; the observed area is the current frame's grid."""

import dataclasses

import numpy as np
import pytest
from shapely.geometry import Polygon, box

from occplan.constants import CAR, DRIVEABLE_SURFACE, FREE, GRID_MIN, GRID_SHAPE, VOXEL_SIZE
from occplan.costmap import CostMapConfig
from occplan.costmap.gating import ForecastGateConfig, reachable_mask
from occplan.errors import ConfigError
from occplan.planner import Planner, default_mpc_config, default_planner_config, make_controller

from .planner_fixtures import untimed

SPEED = 20.0  # [m/s] the ego's speed and the straight reference's
AHEAD = (-40.0, 120.0)  # [m] x_range of configs/planner-ahead.yaml
CAR_BOX = (52.0, 56.5, -1.0, 1.0)  # [m] planning frame: a stopped car on the lane
GT_X = SPEED * 0.5 * np.arange(1, 7) - 2.0 * (0.5 * np.arange(1, 7)) ** 2  # logged ego braking


def _cells(lo, hi, axis):
    n = GRID_SHAPE[axis]
    return slice(int(np.clip(round((lo - GRID_MIN[axis]) / VOXEL_SIZE), 0, n)),
                 int(np.clip(round((hi - GRID_MIN[axis]) / VOXEL_SIZE), 0, n)))  # fmt: skip


def frame(ego_x: float = 0.0) -> np.ndarray:
    """One Occ3D frame in the ego frame of a logged ego at ``ego_x`` [m]: a road |y| < 8 m and
    the stopped car where that frame's grid reaches it."""
    occ = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    occ[:, _cells(-8.0, 8.0, 1), 2] = DRIVEABLE_SURFACE
    x0, x1, y0, y1 = CAR_BOX
    occ[_cells(x0 - ego_x, x1 - ego_x, 0), _cells(y0, y1, 1), 3:6] = CAR
    return occ


def plan_into_stopped_car(x_range, gt_x_range=None, gt_protocol_margin=None):
    history = np.stack([frame()] * 5)  # the car is 52 m ahead: beyond the current grid
    future = np.stack([frame(x) for x in GT_X])
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, 0, 3] = GT_X
    config = default_planner_config()
    config = dataclasses.replace(config, costmap=dataclasses.replace(config.costmap,
                                                                     x_range=x_range),
                                 gt_x_range=gt_x_range,
                                 gt_protocol_margin=gt_protocol_margin)  # fmt: skip
    ctrls = tuple(make_controller(b, untimed(default_mpc_config())) for b in ("osqp", "casadi"))
    straight = np.stack([np.zeros(6), SPEED * 0.5 * np.arange(1, 7)], -1)  # lidar: y forward
    disp = np.tile([0.0, 0.5 * SPEED], (5, 1))
    res = Planner(None, config=config).plan_sources(
        history, disp, sources=("gt",), future_occ=future, future_poses=poses,
        controllers=ctrls, reference_lidar=straight)["gt"]  # fmt: skip
    return {b: res[b] for b in ("osqp", "casadi")}


def clearance_to_car(result) -> float:
    """[m] least distance over the plan's 0.1 s states between the oriented ego box and the
    car (0: they overlap)."""
    lim = default_mpc_config().limits
    car = box(CAR_BOX[0], CAR_BOX[2], CAR_BOX[1], CAR_BOX[3])
    gaps = []
    for x, y, yaw in result.mpc.states[:, :3]:
        c, s = np.cos(yaw), np.sin(yaw)
        cx, cy = x + lim.rear_axle_to_center * c, y + lim.rear_axle_to_center * s
        hl, hw = lim.length / 2, lim.width / 2
        ego = Polygon([(cx + a * hl * c - b * hw * s, cy + a * hl * s + b * hw * c)
                       for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))])  # fmt: skip
        gaps.append(ego.distance(car))
    return min(gaps)


def test_a_stopped_car_that_only_the_future_gt_frames_show_is_avoided_by_the_mpc():
    for backend, res in plan_into_stopped_car(AHEAD).items():
        assert clearance_to_car(res) > 0.3, backend  # stopped short of it or steered past
        assert res.mpc.slack_max == 0.0 and res.fallback is None, backend
    # on the default +-40 m maps the car lies outside them: both drive into it
    assert default_planner_config().costmap.x_range == (-40.0, 40.0)
    for backend, res in plan_into_stopped_car((-40.0, 40.0)).items():
        assert clearance_to_car(res) == 0.0, backend


def test_the_gt_and_forecast_sources_reach_120_m_by_default():
    # the default: +-40 m maps for copy; gt, whose real future frames fill them, and the
    # forecast, where past the grid only the carried moving objects stand
    # (PlannerConfig.gt_x_range / forecast_x_range), reach 120 m; the stopped car is
    # avoided on the gt maps
    config = default_planner_config()
    assert config.costmap.x_range == (-40.0, 40.0) and config.gt_x_range == AHEAD
    assert config.costmap_for("gt").x_range == AHEAD
    assert config.costmap_for("forecast").x_range == AHEAD
    assert config.dynamic_carry.enabled and config.dynamic_carry.beyond_view == "carried"
    assert config.costmap == config.costmap_for("copy")
    assert dataclasses.replace(config, gt_x_range=None).costmap_for("gt") == config.costmap
    for backend, res in plan_into_stopped_car((-40.0, 40.0), AHEAD, 0.35).items():
        assert res.costmaps.extent[:2] == AHEAD, backend
        assert clearance_to_car(res) > 0.3, backend
        assert res.mpc.slack_max < 0.01 and res.fallback is None, backend
    with pytest.raises(ConfigError, match="x_range"):
        dataclasses.replace(config, gt_x_range=(-40.0, 120.1))  # not whole 0.4 m cells


def test_the_gate_keeps_forecast_obstacles_beyond_the_observed_area():
    shape, res = (300, 200), 0.4
    empty = np.zeros(shape, dtype=bool)
    cfg = ForecastGateConfig()
    keep = reachable_mask(np.array([0.5]), empty, empty, cfg, res, observed=(0, 200, 0, 200))[0]
    edge = int(np.ceil(cfg.moving_reach(0.5) / res)) + 2
    assert keep[200:].all()  # no observation covers it: kept
    assert not keep[edge:200 - edge, edge:200 - edge].any()  # observed empty: dropped
    whole = reachable_mask(np.array([0.5]), empty, empty, cfg, res)
    assert np.array_equal(whole, reachable_mask(np.array([0.5]), empty, empty, cfg, res,
                                                observed=(0, 300, 0, 200)))  # fmt: skip
    with pytest.raises(Exception, match="observed cells"):
        reachable_mask(np.array([0.5]), empty, empty, cfg, res, observed=(0, 301, 0, 200))


def test_the_observed_area_is_the_current_frames_grid():
    assert CostMapConfig().observed_cells() == (0, 200, 0, 200)
    ahead = CostMapConfig(x_range=(-40.0, 120.0))
    assert ahead.shape == (400, 200)
    assert ahead.observed_extent() == (-40.0, 40.0, -40.0, 40.0)
    assert ahead.observed_cells() == (0, 200, 0, 200)
    small = CostMapConfig(x_range=(-20.0, 20.0), y_range=(-50.0, 50.0), resolution=0.5)
    assert small.observed_extent() == (-20.0, 20.0, -40.0, 40.0)
    assert small.observed_cells() == (0, 80, 20, 180)


def test_the_ahead_config_file_sets_the_120_m_maps():
    from pathlib import Path

    from occplan.config import load_yaml

    path = Path(__file__).parents[1] / "configs" / "planner-ahead.yaml"
    assert tuple(load_yaml(path)["costmap"]["x_range"]) == AHEAD
