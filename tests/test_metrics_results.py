"""Time conventions (and the spec's published numbers from them), results JSON / Markdown."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from occplan.errors import DataError
from occplan.metrics import results as R


def test_conventions_from_per_step_values():
    v = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert R.at_t(v) == {"1s": 2.0, "2s": 4.0, "3s": 6.0, "avg": 4.0}
    assert R.avg_up_to_t(v) == {"1s": 1.5, "2s": 2.5, "3s": 3.5, "avg": 2.5}
    assert R.at_frames(v) == {"1s": 2.0, "2s": 4.0, "3s": 6.0, "avg": 4.0}
    with pytest.raises(DataError):
        R.at_t(np.zeros(5))


# Published numbers (the papers' tables): (1 s, 2 s, 3 s, avg) as printed, rounded to 0.01.
# Each printed value is rounded (error <= 0.005), so the recomputed mean of three rounded
# values differs from the printed avg by at most 0.005 + 0.005.
PUBLISHED = {
    "OccWorld L2 at t (m)": (0.43, 1.08, 1.99, 1.17),
    "OccWorld L2 avg<=t (m)": (0.32, 0.61, 0.99, 0.64),
    "OccWorld Col. box at t (%)": (0.07, 0.43, 1.30, 0.60),
    "OccWorld-O mIoU (%)": (25.78, 15.14, 10.51, 17.14),
    "OccWorld-O IoU (%)": (34.63, 25.07, 20.18, 26.63),
    "Copy & Paste mIoU (%)": (14.91, 10.54, 8.52, 11.33),
    "Copy & Paste IoU (%)": (24.47, 19.77, 17.31, 20.52),
}


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_published_averages_follow_the_avg_convention(name):
    a, b, c, avg = PUBLISHED[name]
    per_step = np.array([0.0, a, 0.0, b, 0.0, c])  # at t: steps 2, 4, 6 carry the values
    assert R.at_t(per_step)["avg"] == pytest.approx(avg, abs=0.01 + 1e-12)
    assert R.at_frames(per_step)["avg"] == pytest.approx(avg, abs=0.01 + 1e-12)


def test_avg_up_to_t_from_per_step_values_reproduces_a_known_split():
    # per-step collision rates whose running means give OccWorld's avg<=t row 0.06/0.22/0.46
    per_step = np.array([0.0, 0.12, 0.30, 0.46, 0.70, 1.18])
    out = R.avg_up_to_t(per_step)
    assert (round(out["1s"], 2), round(out["2s"], 2), round(out["3s"], 2)) == (0.06, 0.22, 0.46)


def make_results():
    res = R.EvalResults(metadata={"split": "val", "protocol": "clean"})
    m = R.expand("plan.l2_at_t", {"1s": 0.5, "2s": 1.0, "3s": 2.0, "avg": 7 / 6})
    m["quality.feasible_rate"] = 98.5
    m["plan.col_box_at_t.1s"] = math.nan
    res.add_row("osqp", "forecast", m, {"plan.num_samples": 10})
    res.add_row("learned", "-", {"plan.l2_at_t.1s": 0.7})
    return res


def test_json_round_trip_keeps_nan_and_counts(tmp_path):
    res = make_results()
    text = res.to_json(tmp_path / "m.json")
    data = json.loads(text)  # strict JSON: NaN written as null
    assert data["rows"][0]["metrics"]["plan.col_box_at_t.1s"] is None
    back = R.EvalResults.from_json(tmp_path / "m.json")
    assert back.metadata == res.metadata
    assert back.rows[0].counts == {"plan.num_samples": 10}
    assert math.isnan(back.rows[0].metrics["plan.col_box_at_t.1s"])
    assert back.rows[0].metrics["plan.l2_at_t.avg"] == 7 / 6
    assert R.EvalResults.from_json(text).rows[1].metrics == {"plan.l2_at_t.1s": 0.7}


def test_json_writes_non_finite_metadata_as_names(tmp_path):
    # e.g. an MPC override `hard_lateral_accel: .inf` in the evaluation settings
    res = R.EvalResults(metadata={"mpc": {"limits": {"hard_lateral_accel": math.inf}},
                                  "steps": [1.0, -math.inf, math.nan]})  # fmt: skip
    res.add_row("learned", "-", {"plan.l2_at_t.1s": 0.5})
    data = json.loads(res.to_json(tmp_path / "m.json"))  # strict JSON
    assert data["metadata"] == {"mpc": {"limits": {"hard_lateral_accel": "inf"}},
                                "steps": [1.0, "-inf", None]}  # NaN: null
    assert res.metadata["mpc"]["limits"]["hard_lateral_accel"] == math.inf  # unchanged


def test_markdown_columns_name_their_convention():
    md = make_results().to_markdown()
    header = md.splitlines()[0]
    assert "L2 at t (m) 1s" in header and "L2 at t (m) avg" in header
    assert "Feasible (%)" in header and "Col. box at t (%) 1s" in header
    assert "| learned | - | 0.70 |" in md
    assert md.count("\n") == 4  # header, rule, two rows
    sub = make_results().to_markdown(families=["plan.col_box_avg_up_to_t"])
    assert "Col. box avg<=t (%) 3s" in sub.splitlines()[0]


def test_bad_results_are_rejected(tmp_path):
    res = make_results()
    with pytest.raises(DataError, match="duplicate"):
        res.add_row("osqp", "forecast", {})
    with pytest.raises(DataError, match="unknown metric family"):
        res.to_markdown(families=["plan.nope"])
    with pytest.raises(DataError, match="not a number"):
        R.EvalRow("a", "b", {"x": "1"})
    (tmp_path / "bad.json").write_text('{"format_version": 99}')
    with pytest.raises(DataError, match="format_version"):
        R.EvalResults.from_json(tmp_path / "bad.json")
    with pytest.raises(DataError, match="cannot read"):
        R.EvalResults.from_json(tmp_path / "missing.json")
