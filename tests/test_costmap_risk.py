"""Risk-aware cost maps of sampled futures (occplan.costmap.risk), the calibration
accumulator and the planner's sampled path."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from occplan.constants import CAR, FREE
from occplan.costmap import CostMapConfig, build_costmaps
from occplan.costmap.probability import occupancy_probability
from occplan.costmap.risk import HARD_FLOOR, build_risk_costmaps, risk_field
from occplan.errors import ConfigError, DataError
from occplan.metrics.calibration import CalibrationAccumulator

CFG = CostMapConfig(sdf_clip=3.0)
R_HARD, R_SOFT = 1.55, 2.0  # [m] about the planner's (disc radius 1.15 m + 0.4 / 0.85 m)
TIMES = np.array([0.0, 0.5])


def frames(boxes_per_frame):
    """(M, 200, 200, 16) free occupancy with a car box (rows, cols) per frame in layer 3."""
    occ = np.full((len(boxes_per_frame), 200, 200, 16), FREE, dtype=np.uint8)
    for m, boxes in enumerate(boxes_per_frame):
        for r0, r1, c0, c1 in boxes:
            occ[m, r0:r1, c0:c1, 3] = CAR
    return occ


def poses(k, m):
    return np.broadcast_to(np.eye(4), (k, m, 4, 4)).copy()


def soft_cost(f):
    return np.maximum(0.0, R_SOFT - f.astype(np.float64)) ** 2


@pytest.mark.parametrize("k", [1, 3])
def test_identical_samples_give_the_argmax_maps_bit_for_bit(k):
    """Every cell occupied in every sample (and nothing else): the risk maps are the argmax
    path's, so such a cell costs exactly what the argmax path charges."""
    occ = frames([[(90, 100, 95, 100)], [(92, 102, 96, 101), (20, 30, 20, 25)]])
    argmax = build_costmaps(occ, poses(1, 2)[0], CFG, TIMES)
    risk = build_risk_costmaps(np.stack([occ] * k), poses(k, 2), CFG, TIMES, 0.5, R_HARD,
                               R_SOFT)  # fmt: skip
    for name in ("obstacle", "drivable", "sdf", "grad", "offroad_dist"):
        np.testing.assert_array_equal(getattr(risk, name), getattr(argmax, name), err_msg=name)


def test_a_rare_obstacle_is_soft_only_and_costs_its_expected_penalty():
    """A box in every sample is a hard obstacle; one in 1 of 4 samples never reaches the
    hard constraint, and its soft cost is the samples' mean penalty (below the cap)."""
    always = (60, 70, 60, 65)
    rare = (140, 150, 140, 145)
    occ = np.stack([frames([[always, rare]])] + [frames([[always]])] * 3)  # (4, 1, ...)
    p = occupancy_probability(occ, CFG)  # (S, X, Y): 1 on the sure box, 1/4 on the rare
    assert p.min() >= 0 and p.max() <= 1 and p[0, 62, 62] == 1 and p[0, 145, 142] == 0.25
    hard, f = risk_field(np.stack([build_costmaps(o, np.eye(4)[None], CFG).obstacle
                                   for o in occ]), 0.5, R_HARD, R_SOFT, 0.4, 3.0)
    assert hard[0, 62, 62] and not hard[0, 145, 142]
    one = build_costmaps(occ[0], np.eye(4)[None], CFG).sdf[0]
    near_rare = np.zeros_like(hard[0])
    near_rare[130:160, 130:155] = True
    assert f[0][near_rare].min() >= R_HARD + HARD_FLOOR - 1e-6  # never the hard constraint
    expected = soft_cost(one) / 4  # the other three samples have nothing near the rare box
    sel = near_rare & (expected < (R_SOFT - R_HARD - HARD_FLOOR) ** 2)
    np.testing.assert_allclose(soft_cost(f[0])[sel], expected[sel], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(f[0][55:75, 55:70], one[55:75, 55:70])  # the sure box


def test_sample_probability_averages_the_samples():
    occ = np.stack([frames([[(10, 12, 10, 12)]]), frames([[]])])  # (K=2, S=1, ...)
    p = occupancy_probability(occ, CFG)
    assert p[0, 11, 11] == 0.5 and p[0, 100, 100] == 0.0


@pytest.mark.parametrize("bad", [dict(threshold=0.0), dict(threshold=1.5),
                                 dict(r_hard=2.5), dict(r_soft=4.0)])
def test_bad_risk_settings_fail_with_one_line(bad):
    args = dict(threshold=0.5, r_hard=R_HARD, r_soft=R_SOFT) | bad
    with pytest.raises(DataError):
        risk_field(np.zeros((2, 1, 4, 4), bool), args["threshold"], args["r_hard"],
                   args["r_soft"], 0.4, 3.0)


def test_calibration_bins_brier_and_ece_by_hand():
    acc = CalibrationAccumulator()
    prob = np.array([[[0.0, 0.25, 0.25, 1.0, 0.0]]])
    occupied = np.array([[[True, False, True, True, False]]])  # the last cell is not scored
    acc.add(prob, occupied)
    s = acc.summary()
    assert s["calib.cells"] == 4
    # bins: p=0 (y=1), p=0.25 (y=0, 1), p=1 (y=1): gaps 1, 0.25, 0 weighted 1, 2, 1
    assert s["calib.ece"] == pytest.approx(100 * (1 + 2 * 0.25) / 4)
    assert s["calib.brier"] == pytest.approx((1 + 0.0625 + 0.5625 + 0) / 4)
    assert s["calib.missed"] == pytest.approx(25.0) and s["calib.missed_moving"] == 0
    other = CalibrationAccumulator().merge(acc)
    assert other.summary() == s
    moving = np.array([[[True, False, False, True, False]]])  # the missed cell is a car
    acc.add(prob, occupied, np.ones((1, 5), bool), moving=moving)
    assert acc.summary()["calib.missed_moving"] == pytest.approx(100 * 1 / 8)
    with pytest.raises(DataError):
        acc.add(prob * 2, occupied)


def test_sampled_planning_config_fails_with_one_line():
    from occplan.planner import SampledPlanningConfig

    with pytest.raises(ConfigError, match="threshold"):
        SampledPlanningConfig(threshold=0)
    with pytest.raises(ConfigError, match="num_samples"):
        SampledPlanningConfig(num_samples=0)
    with pytest.raises(ConfigError, match="temperature"):
        SampledPlanningConfig(temperature=-1.0)
    assert SampledPlanningConfig().sampling().include_argmax


def test_sampled_planning_runs_and_keeps_the_argmax_reference(planner_pair, sample):
    """K = 1 sampled planning (the argmax through the risk-aware maps) plans exactly as the
    argmax path; K = 2 keeps the argmax's learned plan as the reference."""
    argmax, sampled1, sampled2, _ = planner_pair
    kw = dict(history_command=sample.history_command)
    a = argmax.plan(sample.history_occ, sample.history_disp, sample.command, **kw)
    b = sampled1.plan(sample.history_occ, sample.history_disp, sample.command, **kw)
    np.testing.assert_array_equal(a.costmaps.sdf, b.costmaps.sdf)
    np.testing.assert_array_equal(a.learned_lidar, b.learned_lidar)
    np.testing.assert_allclose(a.optimized_lidar, b.optimized_lidar, atol=1e-9)
    c = sampled2.plan(sample.history_occ, sample.history_disp, sample.command, **kw)
    np.testing.assert_allclose(c.learned_lidar, a.learned_lidar, atol=1e-4)
    assert np.all(np.isfinite(c.optimized_lidar))


@pytest.fixture(scope="module")
def sample(synthetic_data):
    from occplan.data.dataset import WindowDataset

    return WindowDataset(synthetic_data.data_root, synthetic_data.infos_path)[0]


@pytest.fixture(scope="module")
def planner_pair(tmp_path_factory):
    from occplan.planner import Planner, default_mpc_config, default_planner_config

    from .planner_fixtures import untimed, write_micro_checkpoint

    ckpt = write_micro_checkpoint(tmp_path_factory.mktemp("ckpt") / "micro.safetensors")
    base = default_planner_config()
    out = []
    share = replace(base.sampling, calibration=None)
    for sampling in (share,
                     replace(share, enabled=True, num_samples=1, temperature=0.0),
                     replace(share, enabled=True, num_samples=2, temperature=1.0),
                     replace(share, enabled=True, num_samples=4, calibration="shipped")):
        out.append(Planner.from_pretrained(ckpt, controller="osqp",
                                           mpc_config=untimed(default_mpc_config()),
                                           config=replace(base, sampling=sampling)))
    return out


def test_calibrated_sampled_planning_keeps_the_observed_frame_hard(planner_pair, sample):
    """With the shipped calibration the forecast steps' hard cells are those whose
    calibrated probability of the planner's own sample masks (what eval-forecast scores)
    reaches the threshold; the observed frame stays hard as in the argmax maps."""
    from occplan.costmap.calibration import calibrated_probability

    argmax, *_, calibrated = planner_pair
    kw = dict(history_command=sample.history_command)
    a = argmax.plan(sample.history_occ, sample.history_disp, sample.command, **kw)
    c = calibrated.plan(sample.history_occ, sample.history_disp, sample.command, **kw)
    masks = calibrated.sampled_obstacles(sample.history_occ, sample.history_disp,
                                         sample.command, **kw)  # fmt: skip
    prob = calibrated_probability(masks, np.arange(masks.shape[1]), calibrated.calibration)
    np.testing.assert_array_equal(c.costmaps.obstacle[0], a.costmaps.obstacle[0])
    np.testing.assert_array_equal(c.costmaps.obstacle[1:], prob[1:] >= 0.5)
    assert np.all(np.isfinite(c.costmaps.sdf)) and np.all(np.isfinite(c.optimized_lidar))


def test_planner_truth_is_the_gt_in_the_planning_frame_and_its_view():
    """eval-forecast's outcome: GT frames placed by their poses in the forecast maps'
    planning frame; the scored area is the observed +-40 m that each GT frame covers."""
    from occplan.eval.forecast_eval import planner_truth
    from occplan.planner import Planner, default_planner_config

    p = Planner(None, config=default_planner_config())
    future = frames([[(100, 110, 98, 103)]] * 6)
    shift = np.tile(np.eye(4), (6, 1, 1))
    shift[:, 0, 3] = 8.0  # every GT frame 8 m ahead of the current one
    gt, area, moving = planner_truth(p, future, shift)
    np.testing.assert_array_equal(moving, gt)  # the box is a car
    cfg = p.config.costmap_for("forecast")
    i0, i1, j0, j1 = cfg.observed_cells()
    assert gt.shape == area.shape == (6, *cfg.shape) and not area[:, :i0].any()
    row = int((8.0 + 0.4 * 105 - 40.0 - cfg.x_range[0]) / cfg.resolution)  # the box's middle
    assert gt[:, row, int(-cfg.y_range[0] / cfg.resolution)].all() and not gt[:, :row - 10].any()
    assert area[:, i1 - 1].all() and not area[:, i0].any()  # frame k sees 8 .. 48 m, not -40
