"""The forecast gate (occplan.costmap.gating) and its use by the planner's cost maps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from occplan.constants import CAR, FREE, GRID_SHAPE
from occplan.costmap.gating import ForecastGateConfig, motion_evidence, reachable_mask
from occplan.errors import ConfigError, DataError, UsageError

RES = 0.4
CFG = ForecastGateConfig()


def box(shape, rows, cols):
    m = np.zeros(shape, dtype=bool)
    m[rows[0]:rows[1], cols[0]:cols[1]] = True
    return m


def test_reach_grows_from_the_shape_margin():
    t = np.array([0.0, 0.5, 1.0, 3.0])
    static = CFG.static_reach(t)
    assert static[0] == pytest.approx(CFG.shape_margin)
    assert np.all(np.diff(static) > 0)
    np.testing.assert_allclose(CFG.moving_reach(t) - static, CFG.max_speed * t)
    # at 0.5 s: 0.6 m + 0.9 m/s * 0.5 s + 2 m/s^2 * 0.125 s^2
    assert static[1] == pytest.approx(0.6 + 0.45 + 0.25)


def test_a_parked_object_keeps_its_own_cells_but_not_a_phantom_beside_it():
    """The observed box sits still over both frames; a forecast box 3 m beside it is out of
    its reach at 0.5 and 1.0 s and inside it by 3 s (a parked car may drive off)."""
    shape = (200, 200)  # far from the edge band (objects entering the view)
    parked = box(shape, (95, 105), (90, 95))  # 4 m x 2 m
    keep = reachable_mask(np.array([0.0, 0.5, 1.0, 3.0]), parked, parked, CFG, RES)
    phantom = box(shape, (95, 105), (103, 106))  # 3.2 m to the side of its edge
    assert keep[0].all()  # the observed map is never gated
    for k in (1, 2):
        assert keep[k][parked].all()
        assert not keep[k][phantom].any()
    assert keep[3][phantom].all()


def test_a_moving_object_may_be_anywhere_within_its_speed_bound():
    """An object that moved 5 m (10 m/s) between the frames: its forecast 5 m further on, or
    braked behind, is kept; a phantom far ahead of any reach is not."""
    shape = (200, 200)
    prev, cur = box(shape, (80, 90), (95, 100)), box(shape, (92, 102), (95, 100))
    static, moving = motion_evidence(cur, prev, CFG, RES)
    assert moving.sum() > 0 and static.sum() == 0  # no cell within 0.45 m of the previous box
    keep = reachable_mask(np.array([0.5]), cur, prev, CFG, RES)[0]
    assert keep[box(shape, (104, 114), (95, 100))].all()  # constant velocity
    assert keep[box(shape, (96, 106), (95, 100))].all()  # braking
    reach = CFG.moving_reach(0.5)
    far_row = 102 + int(np.ceil(reach / RES)) + 2
    assert not keep[far_row:far_row + 5, 95:100].any()


def test_objects_may_enter_at_the_grid_edge_only():
    shape = (200, 200)
    empty = np.zeros(shape, dtype=bool)
    keep = reachable_mask(np.array([0.5]), empty, empty, CFG, RES)[0]
    edge = int(CFG.moving_reach(0.5) / RES)
    assert keep[:edge - 1].all() and keep[:, -(edge - 1):].all()
    assert not keep[edge + 2:-(edge + 2), edge + 2:-(edge + 2)].any()


def test_reachable_mask_equals_a_brute_force_distance_check():
    """Against every cell's distance to every static / moving cell, computed directly."""
    rng = np.random.default_rng(0)
    shape = (24, 30)
    cur, prev = rng.random(shape) < 0.05, rng.random(shape) < 0.05
    times = np.array([0.0, 0.25, 0.5])
    cfg = ForecastGateConfig(max_speed=3.0, max_accel=1.0)
    keep = reachable_mask(times, cur, prev, cfg, RES)
    ii, jj = np.indices(shape)
    centres = np.stack([ii.ravel(), jj.ravel()], 1) * RES

    def dist_to(mask):
        pts = centres[mask.ravel()]
        if not len(pts):
            return np.full(shape, np.inf)
        return np.linalg.norm(centres[:, None] - pts[None], axis=2).min(1).reshape(shape)

    static = cur & (dist_to(prev) <= cfg.static_tolerance + 1e-9)
    moving = cur & ~static
    edge = (np.minimum(np.minimum(ii, shape[0] - 1 - ii), np.minimum(jj, shape[1] - 1 - jj))
            + 0.5) * RES  # fmt: skip
    for k, t in enumerate(times):
        expect = np.ones(shape, bool) if t <= 0 else (
            (dist_to(static) <= cfg.static_reach(t)) | (dist_to(moving) <= cfg.moving_reach(t))
            | (edge <= cfg.moving_reach(t)))  # fmt: skip
        np.testing.assert_array_equal(keep[k], expect)


@pytest.mark.parametrize("field", ["shape_margin", "static_tolerance", "max_accel", "max_speed"])
def test_config_rejects_negative_or_infinite_bounds(field):
    with pytest.raises(ConfigError, match=field):
        ForecastGateConfig(**{field: -1.0})
    with pytest.raises(ConfigError, match=field):
        ForecastGateConfig(**{field: float("nan")})


def test_masks_of_other_shapes_are_refused():
    with pytest.raises(DataError, match="previous mask"):
        motion_evidence(np.zeros((4, 4), bool), np.zeros((4, 5), bool), CFG, RES)
    with pytest.raises(DataError, match="current mask must be"):
        motion_evidence(np.zeros((4, 4)), np.zeros((4, 4), bool), CFG, RES)


# --- the planner's cost maps ----------------------------------------------------------


def _planner(gate: ForecastGateConfig | None = None):
    from occplan.planner import Planner, default_planner_config

    return Planner(None, None, replace(default_planner_config(),
                                     forecast_gate=gate or ForecastGateConfig()))


def test_forecast_cost_maps_drop_a_phantom_and_keep_the_parked_car():
    """Planning frame: a car parked 10 m ahead, 3.2 m right, in both history frames (the ego
    drove 3 m between them); the forecast keeps it and adds a car in the ego's lane."""
    from occplan.planner import previous_frame_pose

    planner = _planner()
    current = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    current[120:130, 88:92, 3:6] = CAR  # x 8 .. 12 m, y -4.8 .. -3.2 m (ego frame)
    previous = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    disp = np.tile([0.0, 3.0], (5, 1))  # 6 m/s straight on (lidar frame: y forward)
    pose = previous_frame_pose(disp, 0.0, planner.lidar2ego)
    np.testing.assert_allclose(pose[:2, 3], [-3.0, 0.0], atol=1e-9)
    previous[127:137, 88:92, 3:6] = CAR  # the same car 3 m further ahead in the older frame
    plan = np.zeros((6, 2))  # a standing plan: forecast frames share the planning frame
    forecast = np.broadcast_to(current, (6, *GRID_SHAPE)).copy()
    forecast[:, 112:120, 98:102, 3:6] = CAR  # x 4.8 .. 8 m in the ego's lane
    lane = (slice(112, 120), slice(98, 102))
    maps = planner.costmaps_for("forecast", current, forecast, plan, None, None,
                                previous=(previous, pose))  # fmt: skip
    assert maps.obstacle[1:3][:, 120:130, 88:92].all()  # the parked car stays
    assert not maps.obstacle[1:3][(slice(None), *lane)].any()  # the phantom goes at 0.5, 1 s
    ungated = _planner(ForecastGateConfig(enabled=False)).costmaps_for(
        "forecast", current, forecast, plan, None, None)
    assert ungated.obstacle[1:3][(slice(None), *lane)].all()
    copy = planner.costmaps_for("copy", current, None, plan, None, None)  # never gated
    np.testing.assert_array_equal(copy.obstacle[1:], np.broadcast_to(copy.obstacle[0],
                                                                      copy.obstacle[1:].shape))


def test_forecast_cost_maps_need_the_previous_frame_while_gated():
    planner = _planner()
    current = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    forecast = np.broadcast_to(current, (6, *GRID_SHAPE)).copy()
    with pytest.raises(UsageError, match="needs the previous history frame"):
        planner.costmaps_for("forecast", current, forecast, np.zeros((6, 2)), None, None)
    with pytest.raises(DataError, match="previous occupancy"):
        planner.costmaps_for("forecast", current, forecast, np.zeros((6, 2)), None, None,
                             previous=(current[:-1], np.eye(4)))  # fmt: skip


def test_previous_frame_pose_matches_the_datasets_history_poses(synthetic_data):
    """From the last displacement and the GT heading change, the pose of frame t-1 is the
    loader's T_ego_t <- ego_{t-1} (every window of the synthetic split, turns included)."""
    from occplan.data.dataset import WindowDataset
    from occplan.planner import history_yaw_change, previous_frame_pose

    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path, load_future_occ=False)
    turned = 0.0
    for i in range(len(ds)):
        s = ds[i]
        yaw = history_yaw_change(s)
        turned = max(turned, abs(yaw))
        np.testing.assert_allclose(previous_frame_pose(s.history_disp, yaw, s.lidar2ego),
                                   s.history_poses[-2], atol=1e-5)  # fmt: skip
    assert turned > 0.0
