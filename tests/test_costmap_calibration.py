"""Calibrated occupancy probability (occplan.costmap.calibration): the map is monotone
and in [0, 1], a fit recovers known probabilities, bad files fail with one line, and the
risk maps with a probability of 1 on every sampled obstacle are the argmax path's."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from occplan.costmap import CostMapConfig, build_costmaps
from occplan.costmap.calibration import (
    FEATURES,
    SHIPPED,
    CalibrationFitter,
    CalibrationMap,
    OccupancyCalibration,
    calibrated_probability,
    fit_levels,
    fit_score,
    load_calibration,
    sample_features,
    save_calibration,
)
from occplan.costmap.risk import build_risk_costmaps
from occplan.errors import ConfigError, DataError
from occplan.planner import Planner, PlannerConfig, SampledPlanningConfig, default_planner_config

from .test_costmap_risk import frames  # (M, 200, 200, 16) free occupancy with car boxes

CFG = CostMapConfig(sdf_clip=3.0)
R_HARD, R_SOFT = 1.55, 2.0  # [m] about the planner's


def random_window(rng, k=4, s=3, n=48, rate=0.05):
    """K noisy copies of one step's random blobs, and a GT that is each sample's cell
    with probability rising in the share of samples."""
    base = rng.random((s, n, n)) < rate
    obstacle = np.stack([base ^ (rng.random((s, n, n)) < rate) for _ in range(k)])
    share = obstacle.mean(axis=0)
    gt = rng.random((s, n, n)) < 0.02 + 0.8 * share
    return obstacle, gt


@pytest.mark.parametrize("k", [1, 4])
def test_fitted_map_is_monotone_in_the_evidence_and_in_unit_interval(k):
    rng = np.random.default_rng(k)
    fitter = CalibrationFitter(k)
    for _ in range(3):
        obstacle, gt = random_window(rng, k)
        fitter.add(obstacle, np.arange(1, 4), gt)
    cmap = fitter.fit(max_levels=8)
    assert all(w >= 0 for w in cmap.weights[:4]) and len(cmap.levels) <= 8
    grid = np.array(list(itertools.product(np.linspace(0, 1, k + 1), repeat=3)))
    for step, a in itertools.product((1 / 6, 1.0), (0.0, 1.0)):
        x = np.column_stack([grid, np.full(len(grid), a), np.full(len(grid), step)])
        p = cmap.probability(x)
        assert p.min() >= 0 and p.max() <= 1
        for f in range(3):  # one more sample on / near the cell never lowers p
            up = x.copy()
            up[:, f] = np.minimum(1.0, up[:, f] + 1 / k)
            assert np.all(cmap.probability(up) >= p - 1e-7), FEATURES[f]


def test_fit_recovers_known_probabilities():
    """Counts with known outcome rates per share level: the map returns those rates."""
    k, q = 4, np.array([0.01, 0.08, 0.3, 0.55, 0.9])  # P(occupied | share = i / 4)
    share = np.arange(k + 1) / k
    x = np.column_stack([share, share, share, share >= 0.5, np.full(k + 1, 0.5)])
    n = np.full(k + 1, 20000.0)
    pos = np.round(q * n)
    w, b = fit_score(x, n, pos)
    edges, levels = fit_levels(b + x @ w, n, pos, max_levels=12)
    cmap = CalibrationMap(num_samples=k, weights=tuple(w), bias=b, z_edges=tuple(edges),
                          levels=tuple(levels))  # fmt: skip
    np.testing.assert_allclose(cmap.probability(x), q, atol=1e-6)


def test_fitter_levels_are_calibrated_on_their_own_cells():
    """Isotonic binning: on the fitted cells every level's mean outcome is the level."""
    rng = np.random.default_rng(0)
    fitter = CalibrationFitter(4)
    windows = [random_window(rng) for _ in range(2)]
    for obstacle, gt in windows:
        fitter.add(obstacle, np.arange(1, 4), gt)
    cmap = fitter.fit(max_levels=6)
    p = np.concatenate([calibrated_probability(o, np.arange(1, 4), cmap).ravel()
                        for o, _ in windows])  # fmt: skip
    y = np.concatenate([g.ravel() for _, g in windows])
    for level in np.unique(p):
        assert y[p == level].mean() == pytest.approx(level, abs=1e-6)


def test_features_count_samples_on_and_near_a_cell():
    obstacle = np.zeros((2, 1, 9, 9), bool)
    obstacle[0, 0, 4, 4] = True  # sample 0 (the argmax) at the centre
    obstacle[1, 0, 4, 6] = True  # sample 1 two cells to the right
    x = sample_features(obstacle, np.array([3]))[0]
    assert tuple(x[4, 4]) == (0.5, 0.5, 1.0, 1.0, 0.5)
    assert tuple(x[4, 5, :3]) == (0.0, 1.0, 1.0)
    with pytest.raises(DataError, match="steps"):
        sample_features(obstacle, np.array([0]))


def test_calibration_file_round_trip_and_bad_files_fail_with_one_line(tmp_path):
    cmap = CalibrationMap(num_samples=2, weights=(1.0, 0.0, 0.0, 0.0, 0.0), bias=0.0,
                          z_edges=(0.25, 0.75), levels=(0.0, 0.4, 0.9))  # fmt: skip
    calib = OccupancyCalibration(checkpoint="micro", temperature=1.0, top_k=None,
                                 resolution=0.4, maps=(cmap,))  # fmt: skip
    path = save_calibration(calib, tmp_path / "c.json")
    assert load_calibration(path) == calib
    assert load_calibration(path).map_for(2, 1.0, None, 0.4) == cmap
    for bad, match in ((dict(levels=[0.9, 0.4, 0.0]), "non-decreasing"),
                       (dict(levels=[0.0, 0.4, 1.5]), r"\[0, 1\]"),
                       (dict(weights=[-1.0, 0, 0, 0, 0]), ">= 0"),
                       (dict(z_edges=[0.75]), "levels and")):  # fmt: skip
        doc = json.loads(path.read_text())
        doc["maps"][0].update(bad)
        (tmp_path / "bad.json").write_text(json.dumps(doc))
        with pytest.raises(ConfigError, match=match) as e:
            load_calibration(tmp_path / "bad.json")
        assert "\n" not in str(e.value) and "bad.json" in str(e.value)
    (tmp_path / "torn.json").write_text(path.read_text()[:40])
    with pytest.raises(ConfigError, match="cannot read JSON"):
        load_calibration(tmp_path / "torn.json")
    with pytest.raises(ConfigError, match="no map for K = 4"):
        calib.map_for(4, 1.0, None, 0.4)
    with pytest.raises(ConfigError, match="temperature"):
        calib.map_for(2, 2.0, None, 0.4)


def test_shipped_calibration_loads_for_the_planner_settings():
    calib = load_calibration("shipped")
    assert load_calibration(SHIPPED) == calib
    for k in (1, 4, 8):
        assert calib.map_for(k, 1.0, None, 0.4).num_samples == k


def test_probability_one_on_every_sampled_obstacle_costs_what_the_argmax_charges():
    """A map that gives 1 to every cell some sample occupies and 0 elsewhere: the risk
    maps are the argmax maps of the samples' union, bit for bit (frame 0 observed)."""
    a = frames([[(90, 100, 95, 100)], [(92, 102, 96, 101)]])
    b = frames([[(90, 100, 95, 100)], [(20, 30, 20, 25)]])
    union = frames([[(90, 100, 95, 100)], [(92, 102, 96, 101), (20, 30, 20, 25)]])
    sure = CalibrationMap(num_samples=2, weights=(1.0, 0.0, 0.0, 0.0, 0.0), bias=0.0,
                          z_edges=(1e-6,), levels=(0.0, 1.0))  # fmt: skip
    times = np.array([0.0, 0.5])
    risk = build_risk_costmaps(np.stack([a, b]), np.broadcast_to(np.eye(4), (2, 2, 4, 4)), CFG,
                               times, 0.5, R_HARD, R_SOFT, calibration=sure)  # fmt: skip
    argmax = build_costmaps(union, np.broadcast_to(np.eye(4), (2, 4, 4)), CFG, times)
    for name in ("obstacle", "sdf", "grad"):
        np.testing.assert_array_equal(getattr(risk, name), getattr(argmax, name), err_msg=name)


def test_planner_calibration_setting_fails_with_one_line():
    with pytest.raises(ConfigError, match="calibration"):
        SampledPlanningConfig(calibration=3)
    cfg: PlannerConfig = default_planner_config()
    from dataclasses import replace

    bad = replace(cfg, sampling=SampledPlanningConfig(enabled=True, num_samples=3,
                                                      calibration="shipped"))  # fmt: skip
    with pytest.raises(ConfigError, match="no map for K = 3"):
        Planner(None, config=bad)
    good = replace(cfg, sampling=SampledPlanningConfig(enabled=True, calibration="shipped"))
    assert Planner(None, config=good).calibration.num_samples == 4
