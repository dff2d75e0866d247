"""Plots of an evaluation's results (the per-sample pictures live in :mod:`occplan.viz`)."""

from __future__ import annotations

import math
from pathlib import Path

from occplan.metrics.results import EvalResults

L2_KEY = "plan.l2_at_t.avg"
COL_KEY = "plan.col_box_at_t.avg"
L2_LABEL = "L2 to the logged trajectory, mean at 1 / 2 / 3 s [m]"
COL_LABEL = "box collision rate, mean at 1 / 2 / 3 s [%]"


def scatter_rows(results: EvalResults, label_prefix: str = "") -> list[dict]:
    """Rows with finite L2 / collision as dicts for :func:`occplan.viz.plot_l2_vs_collision`."""
    rows = []
    for r in results.rows:
        l2, col = r.metrics.get(L2_KEY), r.metrics.get(COL_KEY)
        if l2 is None or col is None or not (math.isfinite(l2) and math.isfinite(col)):
            continue
        name = r.controller if r.occupancy_source == "-" else f"{r.controller}/{r.occupancy_source}"
        rows.append({"variant": label_prefix + name, L2_KEY: l2, COL_KEY: col})
    return rows


def write_eval_plots(results: EvalResults, out_dir: str | Path) -> list[Path]:
    """L2 vs collision scatter of every row; returns the files written."""
    from occplan.viz import plot_l2_vs_collision

    rows = scatter_rows(results)
    if not rows:
        return []
    return [plot_l2_vs_collision(rows, Path(out_dir) / "l2_vs_collision.png", L2_KEY, COL_KEY,
                                 xlabel=L2_LABEL, ylabel=COL_LABEL)]
