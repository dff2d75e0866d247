"""The planning API end to end on a micro world model (random weights) and synthetic data."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from occplan.errors import CheckpointError, ConfigError, DataError
from occplan.planner import (
    Planner,
    cap_plan_speed,
    constant_velocity_lidar,
    default_mpc_config,
    default_planner_config,
    make_controller,
)

from .planner_fixtures import untimed, write_micro_checkpoint


@pytest.fixture(scope="module")
def micro_checkpoint(tmp_path_factory):
    return write_micro_checkpoint(tmp_path_factory.mktemp("ckpt") / "micro.safetensors")


@pytest.fixture(scope="module")
def sample(synthetic_data):
    from occplan.data.dataset import WindowDataset

    return WindowDataset(synthetic_data.data_root, synthetic_data.infos_path)[0]


@pytest.fixture(scope="module")
def planner(micro_checkpoint):
    return Planner.from_pretrained(micro_checkpoint, controller="osqp",
                                   mpc_config=untimed(default_mpc_config()))


def test_plan_forecast_osqp(planner, sample):
    r = planner.plan(sample.history_occ, sample.history_disp, sample.command,
                     history_command=sample.history_command)  # fmt: skip
    assert r.learned_modes_lidar.shape == (3, 6, 2)
    assert r.mode_selection == "command" and r.selected_mode == int(np.argmax(sample.command))
    np.testing.assert_array_equal(r.learned_lidar, r.learned_modes_lidar[r.selected_mode])
    assert r.optimized_lidar.shape == (6, 2) and np.all(np.isfinite(r.optimized_lidar))
    assert r.optimized_poses_ego.shape == (6, 3)
    assert r.forecast_occ.shape == (6, 200, 200, 16) and r.forecast_occ.dtype == np.uint8
    assert r.costmaps.sdf.shape[0] == 7  # the observed frame at 0 s, then 0.5 .. 3.0 s
    np.testing.assert_allclose(r.costmaps.times, 0.5 * np.arange(7))
    assert r.mpc.status and isinstance(r.mpc.success, bool)
    assert set(r.timings) >= {"forecast", "costmaps", "mpc", "total"}
    np.testing.assert_array_equal(r.plan_lidar, r.optimized_lidar)


def test_plan_without_command_picks_mode_by_cost(planner, sample):
    r = planner.plan(sample.history_occ, sample.history_disp, None, occupancy="copy")
    assert r.mode_selection == "cost"
    costs = planner.mode_costs(r.learned_modes_lidar, r.costmaps)
    assert costs.shape == (3,) and np.all(np.isfinite(costs))
    assert costs[r.selected_mode] == pytest.approx(costs.min())


def test_plan_sources_forecasts_once_and_equals_plan(planner, sample):
    """One forecast for every source and controller; each result equals a plan() call (the
    MPC to float rounding: an OSQP solve's last digits depend on the solves before it)."""
    calls = []
    forecast = planner.forecast
    planner.forecast = lambda *a: calls.append(1) or forecast(*a)
    try:
        plans = planner.plan_sample_sources(sample, ("forecast", "gt", "copy"))
    finally:
        del planner.forecast
    assert len(calls) == 1
    for source, by_name in plans.items():
        assert set(by_name) == {"none", "osqp"}
        assert by_name["none"].mpc is None and by_name["none"].occupancy == source
        direct = planner.plan_sample(sample, source)
        np.testing.assert_allclose(by_name["osqp"].optimized_lidar, direct.optimized_lidar,
                                   rtol=0, atol=1e-9)
        np.testing.assert_array_equal(by_name["none"].learned_lidar, direct.learned_lidar)


def test_sources_other_than_the_forecast_skip_the_decode(planner, sample):
    """Without the forecast source the world model gives the plans only: nothing decoded,
    the same learned plans and refinements as a call that decodes."""
    decodes = []
    tok = planner.forecaster.model.tokenizer
    real = tok.decode_classes
    tok.decode_classes = lambda *a, **k: decodes.append(1) or real(*a, **k)
    try:
        both = planner.plan_sample_sources(sample, ("forecast", "gt"))
        n_both = len(decodes)
        gt_only = planner.plan_sample_sources(sample, ("gt",))
    finally:
        del tok.decode_classes
    assert n_both == 6 and len(decodes) == n_both  # one per forecast step, then none
    a, b = both["gt"], gt_only["gt"]
    assert b["none"].forecast_occ is None and a["none"].forecast_occ is not None
    np.testing.assert_array_equal(a["none"].learned_modes_lidar, b["none"].learned_modes_lidar)
    np.testing.assert_allclose(a["osqp"].optimized_lidar, b["osqp"].optimized_lidar,
                               rtol=0, atol=1e-9)


def test_learned_plan_equals_the_plan_of_a_planner_without_mpc(planner, sample):
    from occplan.errors import UsageError
    from occplan.planners import EgoObservation, WorldModelPlanner

    bare = Planner(planner.forecaster, None, planner.config)
    r = bare.plan(sample.history_occ, sample.history_disp, sample.command,
                  history_command=sample.history_command)  # fmt: skip
    plan, modes = bare.learned_plan(sample.history_occ, sample.history_disp, sample.command,
                                    history_command=sample.history_command)  # fmt: skip
    np.testing.assert_array_equal(plan, r.learned_lidar)
    np.testing.assert_array_equal(modes, r.learned_modes_lidar)
    out = WorldModelPlanner(bare).compute_plan(EgoObservation.from_sample(sample))
    np.testing.assert_array_equal(out.trajectory.xy, r.plan_lidar)
    with pytest.raises(UsageError, match="needs a command"):
        bare.learned_plan(sample.history_occ, sample.history_disp, None)


def test_forecast_without_decode_has_the_same_codes_and_modes(planner, sample):
    fc = planner.forecaster
    occ = torch.from_numpy(sample.history_occ)[None]
    disp = torch.from_numpy(sample.history_disp.astype(np.float32))[None]
    cmd = torch.from_numpy(sample.history_command)[None]
    full, bare = fc.forecast(occ, disp, cmd), fc.forecast(occ, disp, cmd, decode=False)
    assert bare.occ is None and full.occ is not None
    assert torch.equal(full.code_indices, bare.code_indices)
    assert torch.equal(full.disp_modes, bare.disp_modes) and torch.equal(full.mode, bare.mode)
    with pytest.raises(ConfigError, match="decode=False"):
        fc.forecast(occ, disp, cmd, decode=False, layers=(0, 8))


def test_cv_helper_and_trajectory_rule():
    disp = np.zeros((5, 2))
    disp[-1] = [0.1, 2.0]
    np.testing.assert_allclose(constant_velocity_lidar(disp)[-1], [0.6, 12.0])
    with pytest.raises(ConfigError, match="trajectory_rule"):
        replace(default_planner_config(), trajectory_rule="rotate")


@pytest.mark.parametrize("rule", ["arc", "sum"])
def test_learned_modes_chain_the_forecast_displacements_by_the_rule(planner, sample, rule):
    """The learned plans are the world model's displacements chained by the configured rule
    (the occworld protocol's evaluation uses "sum", the reference's)."""
    from occplan.geometry import chain_displacements

    p = Planner(planner.forecaster, None, replace(default_planner_config(), trajectory_rule=rule))
    cmd = np.asarray(sample.history_command, dtype=np.float32)
    _, modes = p.forecast(sample.history_occ, sample.history_disp, cmd)
    out = p.forecaster.forecast(torch.from_numpy(sample.history_occ)[None],
                                torch.from_numpy(sample.history_disp.astype(np.float32))[None],
                                torch.from_numpy(cmd)[None], steps=6)  # fmt: skip
    disp = out.disp_modes[0].permute(1, 0, 2).double().numpy()
    np.testing.assert_allclose(modes, chain_displacements(disp, rule), atol=1e-6)


@pytest.mark.parametrize("field, value, match", [
    ("history_occ", np.zeros((4, 200, 200, 16), np.uint8), "history_occ"),
    ("history_occ", np.full((5, 200, 200, 16), 18, np.uint8), "class ids"),
    ("history_disp", np.full((5, 2), np.nan), "history_disp"),
    ("command", np.array([1.0, 1.0, 0.0]), "one-hot"),
])  # fmt: skip
def test_plan_rejects_bad_inputs(planner, sample, field, value, match):
    kwargs = {"history_occ": sample.history_occ, "history_disp": sample.history_disp,
              "command": sample.command, field: value}  # fmt: skip
    with pytest.raises(DataError, match=match):
        planner.plan(**kwargs)


def test_gt_source_needs_future(planner, sample):
    with pytest.raises(DataError, match="future_occ"):
        planner.plan(sample.history_occ, sample.history_disp, sample.command, occupancy="gt")


def test_missing_checkpoint_is_one_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        Planner.from_pretrained(tmp_path / "nope.safetensors")


def test_forecast_smeared_over_the_ego_does_not_block_the_start():
    """A forecast object over the ego's current position (all six forecast frames) is judged
    on the observed current frame for the first MPC steps: no infeasible start, no
    braking fallback; the object still costs the plan (the MPC sees it from 0.25 s)."""
    from occplan.constants import CAR, FREE, GRID_SHAPE
    from occplan.costmap.gating import ForecastGateConfig

    # without the gate: no observed object could reach the ego, so it would drop the smear
    ungated = replace(default_planner_config(),
                      forecast_gate=ForecastGateConfig(enabled=False))
    planner = Planner(None, make_controller("osqp", untimed(default_mpc_config())), ungated)
    current = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    forecast = np.broadcast_to(current, (6, *GRID_SHAPE)).copy()
    forecast[:, 95:105, 97:103, 3:6] = CAR  # 4 m x 2.4 m around the lidar origin
    plan = np.cumsum(np.tile([0.0, 2.0], (6, 1)), axis=0)  # 4 m/s straight ahead
    maps = planner.costmaps_for("forecast", current, forecast, plan, None, None)
    assert not maps.obstacle[0].any() and maps.obstacle[1:].any()
    _, _, res = planner.refine(plan, np.tile([0.0, 2.0], (5, 1)), maps, 0.0)
    assert res.status != "infeasible_start" and res.fallback is None


def test_costmaps_for_rejects_a_missing_or_misshapen_forecast():
    from occplan.constants import FREE, GRID_SHAPE

    planner = Planner(None, make_controller("osqp", untimed(default_mpc_config())))
    current = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    plan = np.cumsum(np.tile([0.0, 2.0], (6, 1)), axis=0)
    with pytest.raises(DataError, match="future occupancy of shape"):
        planner.costmaps_for("forecast", current, None, plan, None, None)
    with pytest.raises(DataError, match="future occupancy of shape"):
        planner.costmaps_for("forecast", current, np.zeros((5, *GRID_SHAPE), np.uint8), plan,
                             None, None)  # fmt: skip


def test_a_speed_limit_caps_the_learned_plan_and_the_mpc_reference(planner, sample):
    kw = dict(command=sample.command, history_command=sample.history_command,
              sources=("copy",))
    free = planner.plan_sources(sample.history_occ, sample.history_disp, **kw)["copy"]
    limit = 0.5 * float(np.linalg.norm(np.diff(free["none"].learned_lidar, axis=0),
                                       axis=1).max()) / 0.5  # half its fastest step [m/s]
    capped = planner.plan_sources(sample.history_occ, sample.history_disp, speed_limit=limit,
                                  **kw)["copy"]  # fmt: skip
    want = cap_plan_speed(free["none"].learned_lidar, limit)
    assert not np.allclose(want, free["none"].learned_lidar)
    for name in ("none", "osqp"):  # the learned result and the MPC's reference
        np.testing.assert_array_equal(capped[name].learned_lidar, want)
    np.testing.assert_array_equal(capped["none"].plan_lidar, want)
    alone, _ = planner.learned_plan(sample.history_occ, sample.history_disp, sample.command,
                                    history_command=sample.history_command,
                                    speed_limit=limit)  # fmt: skip
    np.testing.assert_array_equal(alone, want)  # the no-decode path holds it the same way
    with pytest.raises(DataError, match="speed_limit"):
        planner.plan_sources(sample.history_occ, sample.history_disp, speed_limit=-1.0, **kw)
    with pytest.raises(DataError, match="speed_limit"):
        planner.learned_plan(sample.history_occ, sample.history_disp, sample.command,
                             speed_limit=-1.0)
