"""Carrying the current frame's static world into the forecast (occplan.static_world)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from occplan.config import from_dict, to_dict
from occplan.constants import (
    BARRIER,
    CAR,
    DRIVEABLE_SURFACE,
    FREE,
    GRID_SHAPE,
    MANMADE,
    PEDESTRIAN,
    VOXEL_SIZE,
)
from occplan.dynamic_carry import DynamicCarryConfig
from occplan.errors import ConfigError, DataError
from occplan.planner import (
    Planner,
    PlannerConfig,
    default_planner_config,
    history_commands,
    poses_from_waypoints,
)
from occplan.static_world import (
    STATIC_CLASSES,
    STATIC_GROUND_CLASSES,
    StaticWorldConfig,
    carry_static_world,
)

from .planner_fixtures import write_micro_checkpoint


def _free(frames: int | None = None) -> np.ndarray:
    shape = GRID_SHAPE if frames is None else (frames, *GRID_SHAPE)
    return np.full(shape, FREE, dtype=np.uint8)


def _forward(dx: float, frames: int) -> np.ndarray:
    """(frames, 4, 4) T_now <- ego_k of an ego driving dx [m] per frame straight ahead."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 0, 3] = dx * np.arange(1, frames + 1)
    return poses


def test_identity_pose_takes_static_classes_and_clears_invented_ones():
    current, forecast = _free(), _free(1)
    current[100, 100, 3] = BARRIER  # static, lost by the forecast
    current[50, 50, 3] = CAR  # dynamic: the forecast decides where it is
    forecast[0, 50, 50, 3] = FREE
    forecast[0, 60, 60, 3] = CAR  # a vehicle the forecast moved there: kept
    forecast[0, 70, 70, 3] = MANMADE  # static, but not in the current frame: cleared
    forecast[0, 100, 100, 3] = PEDESTRIAN  # overwritten by the static barrier
    current[30, 30, 0] = DRIVEABLE_SURFACE  # ground: left to the forecast by default
    out = carry_static_world(forecast, current, np.eye(4)[None])
    assert out[0, 100, 100, 3] == BARRIER
    assert out[0, 50, 50, 3] == FREE and out[0, 60, 60, 3] == CAR
    assert out[0, 70, 70, 3] == FREE
    assert forecast[0, 100, 100, 3] == PEDESTRIAN  # the input is not changed
    changed = np.argwhere(out != forecast)
    assert sorted(map(tuple, changed)) == [(0, 70, 70, 3), (0, 100, 100, 3)]


@pytest.mark.parametrize("cells", [1, 5])
def test_static_voxels_move_against_the_ego_motion(cells):
    """Driving ``cells`` voxels forward per frame moves a fixed barrier (and, carried
    too, the road) that many voxels back in each frame; what enters at the front edge
    (no source on the current grid) keeps the forecast, even a static class."""
    frames = 3
    current, forecast = _free(), _free(frames)
    current[120, 80, 2] = BARRIER
    current[:, :, 0] = DRIVEABLE_SURFACE
    forecast[:, -1, 10, 5] = MANMADE  # at the front edge: off the current grid after moving
    out = carry_static_world(forecast, current, _forward(cells * VOXEL_SIZE, frames),
                             STATIC_CLASSES + STATIC_GROUND_CLASSES)  # fmt: skip
    for k in range(frames):
        shift = cells * (k + 1)
        assert out[k, 120 - shift, 80, 2] == BARRIER
        assert np.count_nonzero(out[k] == BARRIER) == 1
        assert np.all(out[k, : GRID_SHAPE[0] - shift, :, 0] == DRIVEABLE_SURFACE)
        assert np.all(out[k, GRID_SHAPE[0] - shift:, :, 0] == FREE)  # forecast kept there
        assert out[k, -1, 10, 5] == MANMADE


def test_classes_are_configurable_and_validated():
    current, forecast = _free(), _free(1)
    current[10, 10, 1] = BARRIER
    current[20, 20, 1] = CAR
    out = carry_static_world(forecast, current, np.eye(4)[None], classes=(CAR,))
    assert out[0, 10, 10, 1] == FREE and out[0, 20, 20, 1] == CAR
    assert BARRIER in STATIC_CLASSES and CAR not in STATIC_CLASSES
    with pytest.raises(ConfigError, match="StaticWorldConfig.classes"):
        StaticWorldConfig(classes=(FREE,))
    with pytest.raises(ConfigError, match="StaticWorldConfig.classes"):
        StaticWorldConfig(classes=(BARRIER, BARRIER))
    data = to_dict(default_planner_config()) | {"static_world": {"enabled": False}}
    cfg = from_dict(PlannerConfig, data, "planner")
    assert cfg.static_world == StaticWorldConfig(enabled=False)


@pytest.mark.parametrize("case", ["dtype", "forecast_shape", "current_shape", "poses", "nan",
                                  "class_id"])
def test_bad_inputs_name_the_argument(case):
    current, forecast, poses = _free(), _free(2), np.tile(np.eye(4), (2, 1, 1))
    if case == "dtype":
        forecast = forecast.astype(np.int64)
    elif case == "forecast_shape":
        forecast = forecast[:, :100]
    elif case == "current_shape":
        current = current[None]
    elif case == "poses":
        poses = poses[:1]
    elif case == "nan":
        poses[1, 0, 3] = np.nan
    else:
        current[0, 0, 0] = 200
    name = {"dtype": "forecast_occ", "forecast_shape": "forecast_occ",
            "current_shape": "current_occ", "poses": "poses", "nan": "poses",
            "class_id": "current_occ"}[case]  # fmt: skip
    with pytest.raises(DataError, match=f"carry_static_world: {name}"):
        carry_static_world(forecast, current, poses)


@pytest.fixture(scope="module")
def micro_checkpoint(tmp_path_factory):
    return write_micro_checkpoint(tmp_path_factory.mktemp("ckpt") / "micro.safetensors")


def test_planner_forecast_is_the_decoded_one_with_the_static_world(micro_checkpoint,
                                                                  synthetic_data):  # fmt: skip
    """Planner.forecast without the dynamic carry = carry_static_world(decoded, current
    frame, the rollout mode's poses); with the option off it is the decoded forecast
    itself."""
    from occplan.data.dataset import WindowDataset

    s = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path)[0]
    full = replace(default_planner_config(), forecast_decode="full",  # every layer decoded
                   dynamic_carry=DynamicCarryConfig())  # the moving objects not carried
    on = Planner.from_pretrained(micro_checkpoint, controller="none", config=full)
    off = Planner(on.forecaster, None, replace(full, static_world=StaticWorldConfig(False)))
    cmd = history_commands(s.command, s.history_command)
    occ_hist, disp = np.asarray(s.history_occ), np.asarray(s.history_disp)
    decoded, modes, mode = on.decoded_forecast(occ_hist, disp, cmd)
    assert mode == int(np.argmax(s.command))
    carried, modes_on = on.forecast(occ_hist, disp, cmd)
    plain, modes_off = off.forecast(occ_hist, disp, cmd)
    np.testing.assert_array_equal(modes_on, modes)
    np.testing.assert_array_equal(modes_off, modes)
    np.testing.assert_array_equal(plain, decoded)
    want = carry_static_world(decoded, occ_hist[-1], poses_from_waypoints(modes[mode],
                                                                          on.lidar2ego))
    np.testing.assert_array_equal(carried, want)
    assert np.any(carried != decoded)  # the synthetic frame has static classes to carry
