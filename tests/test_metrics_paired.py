"""Paired change against the learned plan with a scene bootstrap (occplan.metrics.paired)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from occplan.errors import DataError
from occplan.metrics.paired import (
    BOOTSTRAP_DRAWS,
    BOOTSTRAP_SEED,
    SampleScore,
    paired_change,
    paired_markdown,
    paired_vs_reference,
)

THIRD = 100.0 / 3.0  # one colliding step of three horizons, in %


def _scores(rows):
    return [SampleScore(scene, f"{scene}-{i}", l2, col) for i, (scene, l2, col) in enumerate(rows)]


REF = _scores([("a", 1.0, 0.0), ("a", 2.0, THIRD), ("b", 1.0, THIRD)])
ROW = _scores([("a", 1.5, 0.0), ("a", 2.0, 0.0), ("b", 2.0, THIRD)])


def test_point_values_by_hand():
    p = paired_change(REF, ROW)
    assert (p["windows"], p["scenes"]) == (3, 2)
    assert p["l2_change_pct"] == pytest.approx(100.0 * (5.5 / 4.0 - 1.0))  # +37.5 %
    assert p["col_change_pct"] == pytest.approx(-50.0)  # two colliding steps -> one
    assert p["col_diff_points"] == pytest.approx(-THIRD / 3.0)
    for key in ("l2_change_pct", "col_change_pct", "col_diff_points"):
        lo, hi = p[f"{key}_ci95"]
        assert lo <= p[key] <= hi


def test_interval_equals_a_loop_over_the_draws():
    """The vectorised bootstrap against a plain loop over the same scene draws."""
    rng = np.random.default_rng(5)
    scenes = [f"s{i}" for i in range(7)]
    ref_rows = [(s, float(rng.uniform(0.5, 3)), float(rng.choice([0.0, THIRD])))
                for s in scenes for _ in range(int(rng.integers(1, 4)))]
    row_rows = [(s, l2 * float(rng.uniform(0.8, 1.4)), float(rng.choice([0.0, THIRD])))
                for s, l2, _ in ref_rows]
    ref, row = _scores(ref_rows), _scores(row_rows)
    p = paired_change(ref, row)
    pick = np.random.default_rng(BOOTSTRAP_SEED).integers(0, 7, size=(BOOTSTRAP_DRAWS, 7))
    changes = []
    for draw in pick:
        num = sum(r.l2 for k in draw for r in row if r.scene == scenes[k])
        den = sum(r.l2 for k in draw for r in ref if r.scene == scenes[k])
        changes.append(100.0 * (num / den - 1.0))
    assert p["l2_change_pct_ci95"] == pytest.approx(list(np.percentile(changes, [2.5, 97.5])))


def test_one_scene_has_nothing_to_resample():
    ref = [s for s in REF if s.scene == "a"]
    row = [s for s in ROW if s.scene == "a"]
    p = paired_change(ref, row)
    assert p["l2_change_pct_ci95"] == pytest.approx([p["l2_change_pct"]] * 2)
    assert p["col_change_pct_ci95"] == pytest.approx([-100.0, -100.0])


def test_independent_of_the_scoring_order():
    ref, row = list(REF), list(ROW)
    random.Random(0).shuffle(ref)
    random.Random(1).shuffle(row)
    assert paired_change(ref, row) == paired_change(REF, ROW)


def test_identical_rows_change_nothing():
    p = paired_change(REF, list(REF))
    assert p["l2_change_pct"] == 0.0 and p["l2_change_pct_ci95"] == [0.0, 0.0]
    assert p["col_diff_points_ci95"] == [0.0, 0.0]


def test_no_reference_collision_leaves_the_ratio_undefined():
    ref = _scores([("a", 1.0, 0.0), ("b", 1.0, 0.0)])
    row = _scores([("a", 1.0, THIRD), ("b", 1.0, 0.0)])
    p = paired_change(ref, row)
    assert math.isnan(p["col_change_pct"]) and all(math.isnan(v) for v in p["col_change_pct_ci95"])
    assert p["col_diff_points"] == pytest.approx(THIRD / 2.0)
    table = paired_markdown({"osqp/forecast": p})
    assert "| osqp/forecast | +0.0 [+0.0, +0.0] | - |" in table


@pytest.mark.parametrize("row", [ROW[:2], ROW + ROW[:1], _scores([("a", 1, 0), ("a", 1, 0),
                                                                   ("c", 1, 0)])])
def test_windows_that_do_not_pair_are_refused(row):
    with pytest.raises(DataError, match="same windows"):
        paired_change(REF, row)


def test_every_row_against_learned_and_the_table():
    paired = paired_vs_reference({"learned": REF, "osqp/forecast": ROW, "gt": list(REF)})
    assert set(paired) == {"osqp/forecast", "gt"}
    assert paired_vs_reference({"osqp/forecast": ROW}) == {}
    table = paired_markdown(paired)
    assert "over the same 3 windows (2 scenes)" in table
    assert "| gt | +0.0 [+0.0, +0.0] | +0 [+0, +0] | +0.00 [+0.00, +0.00] |" in table
    assert paired_markdown({}) == ""
