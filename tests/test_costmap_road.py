"""The road of the off-road term (occplan.costmap.road) and the speed cap of a learned plan
(occplan.planner.cap_plan_speed): hand-built static scenes, tiny and fast."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from shapely.geometry import LineString, Point

from controllers import MPCConfig, VehicleState, build_controller
from occplan.constants import CAR, DRIVEABLE_SURFACE, FREE, GRID_MIN, GRID_SHAPE, VOXEL_SIZE
from occplan.costmap import CostMapConfig, build_costmaps
from occplan.costmap.road import RoadConfig, with_road
from occplan.errors import ConfigError
from occplan.planner import cap_plan_speed

from .planner_fixtures import untimed


def _cells(lo: float, hi: float, axis: int) -> slice:
    return slice(int(round((lo - GRID_MIN[axis]) / VOXEL_SIZE)),
                 int(round((hi - GRID_MIN[axis]) / VOXEL_SIZE)))  # fmt: skip


def road_maps(road=(-5.2, 1.2), future_road: bool = True, car=None):
    """Static scene, ego frame: a road of driveable surface at y in ``road`` [m] (only in
    the observed frame 0 unless ``future_road``), optionally a car box (x0, x1, y0, y1)."""
    occ = np.full((7, *GRID_SHAPE), FREE, dtype=np.uint8)
    occ[0 if not future_road else slice(None), :, _cells(*road, 1), 2] = DRIVEABLE_SURFACE
    if car is not None:
        x0, x1, y0, y1 = car
        occ[:, _cells(x0, x1, 0), _cells(y0, y1, 1), 2:6] = CAR  # the ground under it unlabelled
    times = 0.5 * np.arange(7)
    return build_costmaps(occ, np.tile(np.eye(4), (7, 1, 1)), CostMapConfig(sdf_clip=3.0), times)


def test_the_observed_road_serves_every_step_eroded_by_the_margin():
    maps = road_maps(future_road=False)  # the forecast frames lost the road
    xy = np.array([[10.0, -1.0], [10.0, 0.6], [10.0, 1.6]])
    t = np.full(3, 2.0)
    assert np.all(maps.offroad(t, xy) > 0)  # as built: off-road everywhere at 2 s
    road = with_road(maps, RoadConfig(observed=True))
    np.testing.assert_array_equal(road.drivable, np.broadcast_to(maps.drivable[0], maps.shape))
    on = with_road(maps, RoadConfig(observed=True, margin=1.0)).offroad(t, xy)
    # the road's edge is at y = 1.2 m: 2.2 m inside, 0.6 m inside, 0.4 m outside
    np.testing.assert_allclose(on, [-1.2, 0.4, 1.4], atol=1e-5)
    np.testing.assert_array_equal(road.sdf, maps.sdf)  # obstacles untouched


def test_a_car_stands_on_the_road():
    maps = road_maps(car=(8.0, 12.0, -2.0, 0.0))
    assert maps.offroad(np.zeros(1), np.array([[10.0, -1.0]]))[0] > 0  # no ground under it
    road = with_road(maps, RoadConfig(observed=True))
    assert road.offroad(np.zeros(1), np.array([[10.0, -1.0]]))[0] < 0


def test_road_config_is_validated():
    with pytest.raises(ConfigError, match="margin"):
        RoadConfig(margin=-0.5)
    with pytest.raises(ConfigError, match="sdf_clip"):
        with_road(road_maps(), RoadConfig(margin=3.0))
    maps = road_maps()
    assert with_road(maps, RoadConfig()) is maps  # inactive: the maps as built


@pytest.mark.parametrize("backend", ["osqp", "casadi"])
def test_the_off_road_margin_keeps_the_car_body_on_the_road(backend):
    # the reference drifts to y = 1.0 m; the road's left edge is at 1.2 m, so the disc
    # centres stay on it while the car's left side (half width 0.93 m) leaves it
    cfg = untimed(MPCConfig())
    cfg = dataclasses.replace(cfg, weights=dataclasses.replace(cfg.weights, offroad=200.0))
    mpc = build_controller(cfg, backend)
    t = 0.5 * np.arange(1, 7)
    ref = np.stack([6.0 * t, np.minimum(1.0, t), np.zeros(6)], -1)
    x0 = VehicleState(v=6.0)
    half_width = cfg.limits.width / 2
    edge = 1.2
    maps = road_maps()
    plain = mpc.solve(x0, ref, maps).states
    kept = mpc.solve(x0, ref, with_road(maps, RoadConfig(observed=True, margin=1.0))).states
    assert plain[:, 1].max() + half_width > edge + 0.5  # the body leaves the road
    assert kept[:, 1].max() + half_width < edge + 0.3  # within the closed-loop tolerance


def test_cap_plan_speed_retimes_along_the_path():
    y = np.cumsum(0.5 * np.arange(6.0, 12.0))  # [m] forward, 6 .. 11 m/s: accelerating
    plan = np.stack([0.002 * y**2, y], -1)  # a gentle right-hand curve, lidar frame
    capped = cap_plan_speed(plan, 8.0)
    path = LineString(np.concatenate([np.zeros((1, 2)), plan]))
    # every retimed waypoint lies on the plan's own path, 4 m of path after the one before
    # where the plan was faster than 8 m/s (0.5 s steps), as far as the plan where slower
    assert max(path.distance(Point(p)) for p in capped) < 1e-9
    s_new = np.array([path.project(Point(p)) for p in capped])
    s_old = np.array([path.project(Point(p)) for p in plan])
    np.testing.assert_allclose(np.diff(s_new, prepend=0.0),
                               np.minimum(np.diff(s_old, prepend=0.0), 4.0), atol=1e-9)
    assert np.array_equal(capped[:2], plan[:2])  # the steps below the limit are kept
    assert np.array_equal(cap_plan_speed(plan, 12.0), plan)

