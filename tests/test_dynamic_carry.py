"""The dynamic carry: observed moving objects carried into the forecast at their velocity."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from occplan.constants import CAR, DRIVEABLE_SURFACE, FREE, GRID_MIN, GRID_SHAPE, PEDESTRIAN
from occplan.dynamic_carry import (
    DynamicCarryConfig,
    carry_dynamic_objects,
    match_components,
    observed_objects,
)
from occplan.errors import ConfigError, DataError

ON = DynamicCarryConfig(enabled=True)


def cell(x: float) -> int:
    """Index of the grid line at x [m] (either axis: the grid is square; x on a line)."""
    return int(round((x - GRID_MIN[0]) / 0.4))


def frame(*boxes) -> np.ndarray:
    """(X, Y, Z) ground with boxes (class, x0, x1, y0, y1) [m] ego frame, layers 2-5."""
    occ = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    occ[..., 1] = DRIVEABLE_SURFACE
    for cls, x0, x1, y0, y1 in boxes:
        occ[cell(x0):cell(x1), cell(y0):cell(y1), 2:6] = cls
    return occ


def shift_pose(dx: float, dy: float = 0.0) -> np.ndarray:
    """(4, 4) pure translation [m]."""
    pose = np.eye(4)
    pose[:2, 3] = dx, dy
    return pose


def cells_of(occ2d_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.nonzero(occ2d_mask)
    return i, j


def test_moving_box_appears_at_its_extrapolated_place():
    """A car 4.4 m long at 10.4 m/s along x (ego still): in forecast step k it lies
    5.2 (k + 1) m further, every one of its cells, and nowhere else (off the grid at 3 s);
    the ground stays the forecast's."""
    prev = frame((CAR, 7.6, 12.0, -1.2, 0.8))
    now = frame((CAR, 12.8, 17.2, -1.2, 0.8))
    (obj,) = observed_objects(now, prev, np.eye(4), ON)
    assert obj.matched and obj.group == "vehicle"
    np.testing.assert_allclose(obj.velocity, [10.4, 0.0], atol=1e-9)
    forecast = np.full((6, *GRID_SHAPE), FREE, dtype=np.uint8)
    forecast[..., 1] = DRIVEABLE_SURFACE
    still = np.tile(np.eye(4), (6, 1, 1))
    out, carried = carry_dynamic_objects(forecast, now, [obj], still, ON)
    for k in range(6):
        d = 5.2 * (k + 1)
        want = frame((CAR, 12.8 + d, 17.2 + d, -1.2, 0.8))
        np.testing.assert_array_equal(out[k], want)
        assert carried[k].sum() == (want == CAR).sum()
    assert carried[0].any() and not carried[5].any()  # at 3 s the car has left the grid
    assert not np.shares_memory(out, forecast)


def test_still_box_stays_in_the_world_while_the_ego_moves():
    """A parked car seen from an ego driving 5.2 m per step: still (ground-fixed velocity
    0), and in frame k (ego 5.2 (k + 1) m further) 5.2 (k + 1) m nearer."""
    prev = frame((CAR, 15.2, 19.6, 3.2, 4.8))  # the previous ego frame, 5.2 m behind
    now = frame((CAR, 10.0, 14.4, 3.2, 4.8))
    (obj,) = observed_objects(now, prev, shift_pose(-5.2), ON)
    assert obj.matched and np.all(obj.velocity == 0)
    poses = np.stack([shift_pose(5.2 * (k + 1)) for k in range(6)])  # T_now <- ego_k
    empty = np.full((6, *GRID_SHAPE), FREE, dtype=np.uint8)
    out, _ = carry_dynamic_objects(empty, now, [obj], poses, ON)
    for k in range(6):
        i, _ = cells_of((out[k] == CAR).any(-1))
        d = 5.2 * (k + 1)
        assert (i.min(), i.max()) == (cell(10.0 - d), cell(14.4 - d) - 1)


def test_implausible_jump_is_not_matched():
    """A pedestrian 'moving' 6 m in 0.5 s is no match (gate 4 m/s * 0.5 s + 1 m): it stays
    still for unmatched_hold seconds; with a hold of 0 it is not carried at all."""
    prev = frame((PEDESTRIAN, 4.8, 5.6, 4.0, 4.8))
    now = frame((PEDESTRIAN, 4.8, 5.6, 10.0, 10.8))
    (obj,) = observed_objects(now, prev, np.eye(4), ON)
    assert not obj.matched and np.all(obj.velocity == 0)
    near = frame((PEDESTRIAN, 4.8, 5.6, 5.2, 6.0))  # 1.2 m in 0.5 s: a walk
    (walk,) = observed_objects(near, prev, np.eye(4), ON)
    assert walk.matched and walk.velocity[1] == pytest.approx(2.4)
    empty = np.full((6, *GRID_SHAPE), FREE, dtype=np.uint8)
    still = np.tile(np.eye(4), (6, 1, 1))
    for hold, steps in ((3.0, 6), (1.0, 2), (0.0, 0)):
        out, _ = carry_dynamic_objects(empty, now, [obj], still,
                                       replace(ON, unmatched_hold=hold))  # fmt: skip
        assert [(o == PEDESTRIAN).any() for o in out] == [k < steps for k in range(6)]


def test_cars_in_adjacent_lanes_match_along_their_lanes():
    """Fast traffic in two lanes (21.6 m/s), where the nearest previous car of the front car
    is the one a lane over: the lateral gate and the joint assignment keep each car in its
    lane."""
    prev = frame((CAR, -3.2, 1.2, 2.0, 4.0), (CAR, -1.2, 3.2, 5.6, 7.6),
                 (CAR, -19.2, -14.8, 2.0, 4.0))  # fmt: skip
    now = frame((CAR, 7.6, 12.0, 2.0, 4.0), (CAR, 9.6, 14.0, 5.6, 7.6),
                (CAR, -8.4, -4.0, 2.0, 4.0))  # fmt: skip
    objs = observed_objects(now, prev, np.eye(4), ON)
    assert len(objs) == 3 and all(o.matched for o in objs)
    for o in objs:
        np.testing.assert_allclose(o.velocity, [21.6, 0.0], atol=1e-9)


def test_match_components_is_a_unique_assignment():
    """Each previous component serves one current one at most; a pair outside the gate is
    never made even when nothing else is left."""
    c_now = np.array([[0.0, 0.0], [1.0, 0.0], [50.0, 0.0]])
    c_prev = np.array([[0.5, 0.0]])
    d = c_now[:, None] - c_prev[None]
    m = match_components(d, np.zeros((3, 2)), gate=3.0, lateral_gate=1.0)
    assert sorted(m.tolist()) == [-1, -1, 0]
    assert m[2] == -1


def test_config_and_inputs_are_validated():
    with pytest.raises(ConfigError, match="groups"):
        DynamicCarryConfig(groups=("truck",))
    with pytest.raises(ConfigError, match="pedestrian_max_speed"):
        DynamicCarryConfig(pedestrian_max_speed=-1.0)
    with pytest.raises(ConfigError, match="height band"):
        DynamicCarryConfig(z_min=3.0, z_max=2.0)
    with pytest.raises(ConfigError, match="enabled"):
        DynamicCarryConfig(enabled="yes")
    good = frame()
    with pytest.raises(DataError, match="current_occ"):
        observed_objects(good[:10], good, np.eye(4), ON)
    with pytest.raises(DataError, match="previous_pose"):
        observed_objects(good, good, np.full((4, 4), np.nan), ON)
    with pytest.raises(DataError, match="poses"):
        carry_dynamic_objects(np.stack([good] * 6), good, [], np.eye(4), ON)


@pytest.fixture(scope="module")
def micro_planner(tmp_path_factory):
    from occplan.planner import Planner

    from .planner_fixtures import write_micro_checkpoint

    path = write_micro_checkpoint(tmp_path_factory.mktemp("ckpt") / "micro.safetensors")
    return Planner.from_pretrained(path, controller="none")


def test_disabled_is_the_forecast_without_the_carry(micro_planner, synthetic_data):
    """Off: the forecast is the decoded one with the static world carried, bit for bit,
    and the gate gets nothing to keep; on (the default), it differs only by voxels of the
    moving classes, and the carried cells alone are exactly those."""
    from occplan.data.dataset import WindowDataset
    from occplan.dynamic_carry import MOVING_CLASS_GROUPS
    from occplan.planner import Planner, history_commands, history_yaw_change, planning_layers

    assert micro_planner.config.dynamic_carry.enabled
    off = replace(micro_planner.config.dynamic_carry, enabled=False)
    p = Planner(micro_planner.forecaster, config=replace(micro_planner.config, dynamic_carry=off))
    s = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path)[0]
    hist, disp, yaw = np.asarray(s.history_occ), np.asarray(s.history_disp), history_yaw_change(s)
    cmd = history_commands(s.command, s.history_command)
    occ, modes = p.forecast(hist, disp, cmd, yaw)
    layers = planning_layers(p.config.costmap) if p.config.forecast_decode == "band" else None
    decoded, _, mode = p.decoded_forecast(hist, disp, cmd, layers)
    np.testing.assert_array_equal(occ, p.carry_static(decoded, hist[-1], modes[mode]))
    assert p.carried_obstacles(hist, disp, yaw, modes[mode]) is None

    on = micro_planner
    occ_on, _ = on.forecast(hist, disp, cmd, yaw)
    moving = np.isin(occ_on, sum(MOVING_CLASS_GROUPS.values(), ()))
    assert np.all(moving[occ_on != occ])
    alone = on.carried_obstacles(hist, disp, yaw, modes[mode])
    np.testing.assert_array_equal(occ_on[alone != FREE], alone[alone != FREE])


def test_forecast_gate_keeps_the_carried_cells():
    """A car at 30 m/s, faster than the gate's 15 m/s bound for cells of unknown motion:
    its carried cells at 0.5 s lie beyond the gate's reach of the current car and stay
    only because they are carried."""
    from occplan.planner import Planner, constant_velocity_lidar, default_planner_config

    config = replace(default_planner_config(), dynamic_carry=ON)
    p = Planner(None, config=config)
    prev = frame((CAR, -29.2, -24.8, -1.2, 0.8))
    now = frame((CAR, -14.0, -9.6, -1.2, 0.8))  # 15.2 m in 0.5 s
    history = np.stack([prev] * 4 + [now])
    disp = np.zeros((5, 2))
    plan = constant_velocity_lidar(disp)  # the ego stands
    empty = np.full((6, *GRID_SHAPE), FREE, dtype=np.uint8)
    forecast = p.carry_dynamic(empty, history, disp, 0.0, plan)
    carried = p.carried_obstacles(history, disp, 0.0, plan)
    previous = p.previous_frame(history, disp, 0.0)
    maps = {c is None: p.costmaps_for("forecast", now, forecast, plan, None, None, previous,
                                      carried=c)
            for c in (carried, None)}  # fmt: skip
    i, j = cell(3.0), cell(0.0)  # the car's middle at 0.5 s: x 1.2 .. 5.6 m
    cfg = config.costmap  # the map cell of (3, 0) m
    mi, mj = int((3.0 - cfg.x_range[0]) / cfg.resolution), int(-cfg.y_range[0] / cfg.resolution)
    assert forecast[0, i, j].tolist().count(CAR) > 0
    assert maps[False].obstacle[1, mi, mj] and not maps[True].obstacle[1, mi, mj]


@pytest.mark.parametrize("beyond_view", ["forecast", "carried"])
def test_beyond_the_view_only_the_carried_objects_stay(beyond_view):
    """Maps 120 m ahead, the ego at 20 m/s: a car at 20 m/s 30 m ahead is carried past
    the grid's 40 m and stays there; a phantom the forecast puts beyond the view (1 s,
    42 m ahead, 30 m to the right) stays only with beyond_view 'forecast'."""
    from occplan.planner import Planner, constant_velocity_lidar, default_planner_config

    base = default_planner_config()
    config = replace(base, dynamic_carry=replace(ON, beyond_view=beyond_view),
                     forecast_x_range=(-40.0, 120.0))  # fmt: skip
    p = Planner(None, config=config)
    car = frame((CAR, 30.0, 34.4, -1.2, 0.8))  # as far ahead in both frames: 20 m/s
    history, disp = np.stack([car] * 5), np.tile([0.0, 10.0], (5, 1))  # lidar y forward
    plan = constant_velocity_lidar(disp)
    forecast = np.full((6, *GRID_SHAPE), FREE, dtype=np.uint8)
    forecast[1, cell(20.0):cell(24.4), cell(-30.8):cell(-28.8), 2:6] = CAR  # ego 1 at 20 m
    forecast = p.carry_dynamic(forecast, history, disp, 0.0, plan)
    maps = p.costmaps_for("forecast", car, forecast, plan, None, None,
                          p.previous_frame(history, disp, 0.0),
                          carried=p.carried_obstacles(history, disp, 0.0, plan))  # fmt: skip
    cfg = config.costmap_for("forecast")
    assert maps.obstacle.shape == (7, 400, 200)
    copy = p.costmaps_for("copy", car, None, None, None, None)
    assert copy.obstacle.shape == (7, 200, 200)  # forecast_x_range is the forecast's only

    def at(x, y):
        return (int((x - cfg.x_range[0]) / cfg.resolution),
                int((y - cfg.y_range[0]) / cfg.resolution))  # fmt: skip

    assert maps.obstacle[(2, *at(52.0, 0.0))]  # the car at 1 s: x 50 .. 54.4 m
    assert maps.obstacle[(2, *at(42.0, -30.0))] == (beyond_view == "forecast")


def test_every_sample_carries_the_observed_car_into_the_probability(micro_planner):
    """Sampled futures (K = 3): the car observed moving at 10.4 m/s is in every sample's
    planning-frame obstacle mask at its extrapolated place, so the occupancy probability
    the planner plans on (and eval-forecast scores) is 1 there, and the risk-aware maps
    make it a hard obstacle."""
    from occplan.costmap.calibration import calibrated_probability
    from occplan.costmap.risk import build_risk_costmaps
    from occplan.planner import Planner
    from worldmodel import SamplingConfig

    sampling = SamplingConfig(num_samples=3, temperature=1.0, seed=0, include_argmax=True)
    p = Planner(micro_planner.forecaster, config=replace(
        micro_planner.config, sampling=replace(micro_planner.config.sampling, calibration=None)))
    prev = frame((CAR, 7.6, 12.0, -1.2, 0.8))
    now = frame((CAR, 12.8, 17.2, -1.2, 0.8))
    history, disp = np.stack([prev] * 4 + [now]), np.zeros((5, 2))
    masks = p.sampled_obstacles(history, disp, yaw_change=0.0, sampling=sampling)
    assert masks.shape[:2] == (3, 7) and masks.dtype == np.bool_
    cfg = p.config.costmap_for("forecast")
    prob = calibrated_probability(masks, np.arange(7), None)
    for k, x in ((1, 20.2), (2, 25.4)):  # the car's middle at 0.5 / 1.0 s
        mi, mj = int((x - cfg.x_range[0]) / cfg.resolution), int(-cfg.y_range[0] / cfg.resolution)
        assert masks[:, k, mi, mj].all() and prob[k, mi, mj] == 1.0
    occ, modes, _ = p.sampled_forecast(history, disp, None, sampling, 0.0)
    occ_k, poses_k = p.sample_frames(now, occ, modes[:, 2])
    risk = build_risk_costmaps(occ_k, poses_k, cfg, 0.5 * np.arange(7), 0.5, 1.55, 2.0)
    assert risk.obstacle[1, int((20.2 - cfg.x_range[0]) / cfg.resolution),
                         int(-cfg.y_range[0] / cfg.resolution)]  # fmt: skip
    # sample 0 alone: the argmax maps' obstacles (the planner's K = 1 probability)
    argmax = p.costmaps_for("forecast", now, occ[0], modes[0, 2], None, None,
                            p.previous_frame(history, disp, 0.0),
                            carried=p.carried_obstacles(history, disp, 0.0, modes[0, 2]))
    np.testing.assert_array_equal(masks[0], argmax.obstacle)


def test_objects_found_once_carry_as_objects_found_per_call():
    """The K samples of a window share the observed objects (found once): the carry with
    them given is the carry that finds them itself, and off there are none."""
    from occplan.planner import Planner, constant_velocity_lidar, default_planner_config

    p = Planner(None, config=replace(default_planner_config(), dynamic_carry=ON))
    prev = frame((CAR, 7.6, 12.0, -1.2, 0.8), (PEDESTRIAN, -6.0, -5.6, 4.0, 4.4))
    now = frame((CAR, 12.8, 17.2, -1.2, 0.8), (PEDESTRIAN, -5.6, -5.2, 4.0, 4.4))
    history, disp = np.stack([prev] * 4 + [now]), np.full((5, 2), [1.0, 0.0])
    plan = constant_velocity_lidar(disp)
    empty = np.full((6, *GRID_SHAPE), FREE, dtype=np.uint8)
    objects = p.observed_moving(history, disp, 0.0)
    assert len(objects) == 2
    np.testing.assert_array_equal(p.carry_dynamic(empty, history, disp, 0.0, plan, objects),
                                  p.carry_dynamic(empty, history, disp, 0.0, plan))
    off = Planner(None, config=replace(default_planner_config(),
                                       dynamic_carry=replace(ON, enabled=False)))
    assert off.observed_moving(history, disp, 0.0) is None


def test_a_fast_car_vacates_where_it_was_and_nothing_where_it_may_be():
    """A car at 17.6 m/s along x: at 0.5 s it has left its current place even braking at
    6 m/s^2 (at least 8.05 m on), so its current middle is vacated; the place its
    observed speed takes it to (8.8 m on) is not, nor is anything a still car covers."""
    from occplan.dynamic_carry import vacated_columns

    prev = frame((CAR, 3.2, 7.6, -1.2, 0.8), (CAR, -20.0, -15.6, 10.0, 12.0))
    now = frame((CAR, 12.0, 16.4, -1.2, 0.8), (CAR, -20.0, -15.6, 10.0, 12.0))
    objects = observed_objects(now, prev, np.eye(4), ON)
    fast = [o for o in objects if np.linalg.norm(o.velocity) > 1.0]
    assert len(objects) == 2 and len(fast) == 1
    np.testing.assert_allclose(fast[0].velocity, [17.6, 0.0], atol=1e-9)
    left = vacated_columns(objects, 6.0)
    assert left.shape == (6, *GRID_SHAPE[:2])
    assert left[0, cell(14.2), cell(-0.2)]  # the car's middle now
    assert not left[0, cell(23.0), cell(-0.2)]  # its middle 8.8 m on: carried there
    assert not left[:, cell(-17.8), cell(11.0)].any()  # the still car
    assert not left[0, cell(14.2), cell(-4.0)]  # beside it: a lane over
    with pytest.raises(ConfigError, match="vacate_decel"):
        DynamicCarryConfig(enabled=True, vacate_decel=0.0)


def test_the_forecasts_frozen_copy_of_a_fast_car_is_dropped():
    """The world model keeps a car that drives 17.6 m/s where it was seen (a wall ahead of
    the ego in every frame): with ``vacate_decel`` the cost map at 0.5 s drops that copy
    and keeps the carried car 8.8 m further on; without it both stay."""
    from occplan.planner import Planner, constant_velocity_lidar, default_planner_config

    prev = frame((CAR, 3.2, 7.6, -1.2, 0.8))
    now = frame((CAR, 12.0, 16.4, -1.2, 0.8))
    history, disp = np.stack([prev] * 4 + [now]), np.zeros((5, 2))
    plan = constant_velocity_lidar(disp)  # the ego stands
    frozen = np.stack([now] * 6)  # the forecast: the car stands still
    cfg = default_planner_config().costmap_for("forecast")

    def at(x, y):
        return (int((x - cfg.x_range[0]) / cfg.resolution),
                int((y - cfg.y_range[0]) / cfg.resolution))  # fmt: skip

    maps = {}
    for decel in (None, 6.0):
        config = replace(default_planner_config(),
                         dynamic_carry=replace(ON, vacate_decel=decel))  # fmt: skip
        p = Planner(None, config=config)
        forecast = p.carry_dynamic(frozen, history, disp, 0.0, plan)
        vacated = p.vacated_obstacles(history, disp, 0.0)
        assert (vacated is None) == (decel is None)
        maps[decel] = p.costmaps_for("forecast", now, forecast, plan, None, None,
                                     p.previous_frame(history, disp, 0.0),
                                     carried=p.carried_obstacles(history, disp, 0.0, plan),
                                     vacated=vacated)  # fmt: skip
    here, there = at(14.2, -0.2), at(23.0, -0.2)
    assert maps[None].obstacle[1][here] and maps[None].obstacle[1][there]
    assert not maps[6.0].obstacle[1][here] and maps[6.0].obstacle[1][there]
    assert maps[6.0].obstacle[0][here]  # the observed frame keeps the car where it is
