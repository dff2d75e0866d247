"""One source of the planner's defaults: configs/planner.yaml, loaded by the code."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from controllers import MPCConfig, VehicleLimits
from occplan.errors import ConfigError
from occplan.eval.runner import EvalSettings, configs_of
from occplan.metrics.quality import FeasibilityLimits
from occplan.planner import (
    PLANNER_YAML,
    Planner,
    default_mpc_config,
    default_planner_config,
    load_planner_config,
)

REPO = Path(__file__).resolve().parents[1]


def test_the_repository_file_is_the_shipped_one():
    assert (REPO / "configs" / "planner.yaml").resolve() == PLANNER_YAML.resolve()
    assert PLANNER_YAML.is_relative_to(REPO / "occplan")  # package data: occplan/configs/**


@pytest.mark.parametrize("use_command", [True, False])
def test_loading_the_yaml_gives_the_planner_eval_runs(use_command):
    """The evaluation runs exactly the file's planner and MPC (bounded by iterations only)."""
    settings = EvalSettings(data_root="d", infos="i", use_command=use_command)
    pcfg, mcfg = load_planner_config(REPO / "configs" / "planner.yaml")
    assert (pcfg, mcfg) == configs_of(settings)
    assert mcfg.osqp.time_limit is None and mcfg.casadi.time_limit is None
    assert (default_planner_config(), default_mpc_config()) == (pcfg, mcfg)
    assert Planner(None, None).config == pcfg


def test_mpc_keys_left_out_keep_the_mpc_defaults(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(PLANNER_YAML.read_text().split("\nmpc:")[0] + "\nmpc: {dt: 0.2}\n")
    pcfg, mcfg = load_planner_config(path)
    assert pcfg == default_planner_config()
    assert mcfg == dataclasses.replace(MPCConfig(), dt=0.2)
    path.write_text("mpc: {}\n")
    with pytest.raises(ConfigError, match="planner"):
        load_planner_config(path)


def test_vehicle_limits_are_defined_once():
    """The feasibility judge and the MPC read the same vehicle; the planner plans within it."""
    vehicle, judge = VehicleLimits(), FeasibilityLimits()
    assert (judge.wheelbase_m, judge.max_abs_steer_rad, judge.max_abs_steer_rate_radps,
            judge.min_accel_mps2, judge.max_accel_mps2) == (
        vehicle.wheelbase, vehicle.max_steer, vehicle.max_steer_rate, vehicle.min_accel,
        vehicle.max_accel)  # fmt: skip
    planning = default_mpc_config().limits
    assert planning.max_steer < vehicle.max_steer and planning.max_accel < vehicle.max_accel
    assert planning.min_accel > vehicle.min_accel
    geometry = ("wheelbase", "length", "width", "rear_axle_to_center", "max_steer_rate")
    assert all(getattr(planning, f) == getattr(vehicle, f) for f in geometry)
