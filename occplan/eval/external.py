"""Plans from any planner, scored and refined: ``occplan score`` and ``occplan refine``.

``score``: a plans file (:func:`occplan.planners.read_plans`: JSON lines keyed by sample
token) is scored with the evaluation's metrics, row by row, beside the ``cv`` and ``gt``
baselines; given an ``occplan eval`` run's ``per_sample.jsonl`` it reproduces that run's
table. ``refine``: the plans become the MPC's references on the chosen occupancy sources
(GT, the world model's forecast, the current frame copied), through the planner's
planning path (:meth:`occplan.planner.Planner.plan_sample_sources`); the file's plans
are the ``learned`` row, each refinement a ``<controller>/<source>`` row, as in
``occplan eval``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.constants import NUM_HISTORY
from occplan.errors import DataError
from occplan.eval.records import RowRecord, SampleRecord
from occplan.eval.runner import (
    BASELINES,
    EvalSettings,
    RowScorerSet,
    SampleEvaluator,
    baseline_rows,
    open_dataset,
    rows_of_plans,
)
from occplan.eval.scoring import summarize, table_markdown
from occplan.planners import read_plans


def token_index(dataset) -> dict[str, int]:
    """Sample token of each window's current frame -> window index."""
    return {dataset.infos[scene][start + NUM_HISTORY - 1]["token"]: i
            for i, (scene, start) in enumerate(dataset.index)}  # fmt: skip


def _windows(plans: dict, dataset, path) -> list[tuple[int, str]]:
    index = token_index(dataset)
    missing = [t for t in plans if t not in index]
    if missing:
        raise DataError(f"{path}: {len(missing)} sample token(s) are not windows of this split "
                        f"(e.g. {missing[0]}): another split, or another --protocol?")
    return sorted((index[t], t) for t in plans)


def _write(out_dir, results, records) -> None:
    if out_dir is None:
        return
    out_dir = Path(out_dir)
    results.to_json(out_dir / "metrics.json")
    atomic_write_text(out_dir / "table.md", table_markdown(results))
    lines = [json.dumps(r.to_dict(), allow_nan=False) for r in records]
    atomic_write_text(out_dir / "per_sample.jsonl", "\n".join(lines) + "\n")


def score_plans(plans_path: str | os.PathLike, data_root: str, infos: str,
                protocol: str = "clean", out_dir: str | os.PathLike | None = None,
                row: str = "learned"):  # fmt: skip
    """Score a plans file on a split; returns the :class:`EvalResults` (written to
    ``out_dir`` as metrics.json, table.md, per_sample.jsonl when given). ``row`` names
    the plans of a one-plan-a-line file."""
    plans = read_plans(plans_path, default_row=row)
    settings = EvalSettings(data_root=str(data_root), infos=str(infos), protocol=protocol)
    dataset = open_dataset(settings)
    windows = _windows(plans, dataset, plans_path)
    names = list(next(iter(plans.values())))
    names += [b for b in BASELINES if b not in names]
    scorers, records = RowScorerSet(names, dataset.scene_kinds), []
    for i, token in windows:
        sample = dataset[i]
        rows = {k: RowRecord.from_dict(v) for k, v in plans[token].items()}
        rows = baseline_rows(sample) | rows
        if set(rows) != set(names):
            raise DataError(f"{plans_path}: sample {token} has rows {sorted(rows)}, the first "
                            f"line {sorted(names)}")  # fmt: skip
        record = SampleRecord(i, sample.scene, token, {k: rows[k] for k in names})
        scorers.add(sample, record)
        records.append(record)
    meta = {"plans": str(plans_path), "data_root": str(data_root), "infos": str(infos),
            "protocol": protocol}  # fmt: skip
    results = summarize(scorers, metadata=meta)
    _write(out_dir, results, records)
    return results


def refine_plans(plans_path: str | os.PathLike, settings: EvalSettings,
                 out_dir: str | os.PathLike | None = None, row: str | None = None):
    """Refine a plans file's plans with the MPC back ends of ``settings.controllers`` on
    its ``settings.occupancy`` sources and score the plans and the refinements; the
    world model (``settings.checkpoint``) runs only for the ``forecast`` source."""
    plans = read_plans(plans_path)
    rows_in = {name for by_row in plans.values() for name in by_row}
    row = row or ("learned" if rows_in == {"learned"} else None)
    if row is None or row not in rows_in:
        raise DataError(f"{plans_path}: holds the plans of {sorted(rows_in)}; pick one "
                        "(--row)")  # fmt: skip
    dataset = open_dataset(settings)
    windows = _windows(plans, dataset, plans_path)
    evaluator = SampleEvaluator(settings)
    names = settings.row_names()
    scorers, records = RowScorerSet(names, dataset.scene_kinds), []
    for i, token in windows:
        sample = dataset[i]
        if row not in plans[token]:
            raise DataError(f"{plans_path}: sample {token} has no {row!r} plan")
        reference = np.asarray(plans[token][row]["traj_lidar"], dtype=np.float64)
        by_source = evaluator.planner.plan_sample_sources(
            sample, settings.occupancy, settings.use_command, evaluator.controllers,
            reference_lidar=reference)  # fmt: skip
        rows = rows_of_plans(settings, by_source) | baseline_rows(sample)
        record = SampleRecord(i, sample.scene, token, {k: rows[k] for k in names})
        scorers.add(sample, record)
        records.append(record)
    results = summarize(scorers, settings, metadata={"plans": str(plans_path), "row": row})
    _write(out_dir, results, records)
    return results
