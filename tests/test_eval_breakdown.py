"""L2 and box collision at t per command and per scenario kind in the evaluation's rows."""

from __future__ import annotations

import numpy as np
import pytest

from occplan.constants import COMMAND_NAMES
from occplan.data.dataset import WindowDataset
from occplan.eval.records import SampleRecord
from occplan.eval.runner import RowScorerSet, baseline_rows
from occplan.eval.scoring import (
    BREAKDOWN_COL,
    breakdown_count_key,
    breakdown_key,
    breakdown_markdown,
    summarize,
)
from occplan.metrics.planning import PlanningMetricAccumulator

ROWS = ["cv", "gt"]


@pytest.fixture(scope="module")
def windows(synthetic_data):
    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path)
    samples = [ds[i] for i in range(len(ds))]
    records = [SampleRecord(i, s.scene, s.token, baseline_rows(s)) for i, s in enumerate(samples)]
    return ds, samples, records


def score(samples, records, kinds):
    scorers = RowScorerSet(ROWS, kinds)
    for s, r in zip(samples, records, strict=True):
        scorers.add(s, r)
    return summarize(scorers)


def test_groups_are_the_mean_of_their_windows(windows):
    ds, samples, records = windows
    assert len(set(ds.scene_kinds.values())) >= 2  # the fixture mixes kinds
    results = score(samples, records, ds.scene_kinds)
    cv = next(r for r in results.rows if r.controller == "cv")
    per_window: dict[str, list[float]] = {}  # independent: one accumulator per window
    per_window_col: dict[str, list[float]] = {}
    for s in samples:
        acc = PlanningMetricAccumulator()
        if not acc.add_sample(constant_velocity(s), s).scored:
            continue
        v = acc.summary()["plan.l2_at_t.avg"]
        for g in (f"command.{COMMAND_NAMES[int(np.argmax(s.command))]}",
                  f"kind.{ds.scene_kinds[s.scene]}"):
            per_window.setdefault(g, []).append(v)
            per_window_col.setdefault(g, []).append(acc.summary()["plan.col_box_at_t.avg"])
    assert {k for k in cv.metrics if k.endswith(".plan.l2_at_t.avg")} == {
        breakdown_key(g) for g in per_window}
    for g, values in per_window.items():
        assert cv.metrics[breakdown_key(g)] == pytest.approx(np.mean(values), abs=1e-9)
        assert cv.counts[breakdown_count_key(g)] == len(values)
        col = cv.metrics[breakdown_key(g, family=BREAKDOWN_COL)]
        assert col == pytest.approx(np.mean(per_window_col[g]), abs=1e-9)
    assert any(v > 0 for vs in per_window_col.values() for v in vs)  # cv collides somewhere
    n_cmd = sum(v for k, v in cv.counts.items() if k.startswith("breakdown.command."))
    n_kind = sum(v for k, v in cv.counts.items() if k.startswith("breakdown.kind."))
    assert n_cmd == n_kind == cv.counts["plan.num_samples"]
    table = breakdown_markdown(results)
    assert "L2 at t avg (m) per command" in table and "Col. box at t avg (%) per command" in table
    for g, values in per_window.items():
        assert f"{g.partition('.')[2]} (n={len(values)})" in table


def constant_velocity(sample):
    from occplan.planner import constant_velocity_lidar

    return constant_velocity_lidar(sample.history_disp)


def test_breakdown_leaves_every_other_number_alone_and_needs_no_kind(windows):
    _, samples, records = windows
    with_kinds = score(samples, records, windows[0].scene_kinds)
    without = score(samples, records, {})  # real data: no kind recorded
    for a, b in zip(with_kinds.rows, without.rows, strict=True):
        plain = {k: v for k, v in a.metrics.items() if not k.startswith("breakdown.kind.")}
        assert plain.keys() == b.metrics.keys()
        for k, v in plain.items():  # NaN: a rate over no colliding step, in both
            assert (np.isnan(v) and np.isnan(b.metrics[k])) or v == b.metrics[k], k
        assert not any(k.startswith("breakdown.kind.") for k in b.metrics)
        assert any(k.startswith("breakdown.command.") for k in b.metrics)


def test_shards_merge_to_the_whole(windows):
    ds, samples, records = windows
    whole = score(samples, records, ds.scene_kinds)
    half = len(samples) // 2
    a, b = RowScorerSet(ROWS, ds.scene_kinds), RowScorerSet(ROWS, ds.scene_kinds)
    for s, r in zip(samples[:half], records[:half], strict=True):
        a.add(s, r)
    for s, r in zip(samples[half:], records[half:], strict=True):
        b.add(s, r)
    merged = summarize(a.merge(b))
    for x, y in zip(whole.rows, merged.rows, strict=True):
        assert x.counts == y.counts
        assert x.metrics.keys() == y.metrics.keys()
        for k, v in x.metrics.items():
            assert (np.isnan(v) and np.isnan(y.metrics[k])) or v == pytest.approx(y.metrics[k])
