"""Pool finished evaluations of several splits into one table (``occplan eval-merge``).

One split of 120 windows is a small sample: one colliding step at one horizon moves a
row's collision rate by 0.28 %. ``occplan eval-merge --results A B C --out M`` re-scores
the stored records of finished ``occplan eval`` runs (their ``records/``, with their own
data) and merges the accumulators, so M's rows are the metrics over all the windows
together, computed exactly as one evaluation of them would be (not a mean of the
tables). The runs must agree on everything but the split: the checkpoint, protocol,
rows, command use and planner / MPC overrides; the same split twice is refused.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from occplan.atomic import atomic_write_text
from occplan.errors import DataError
from occplan.eval.records import read_record
from occplan.eval.runner import (
    EvalSettings,
    RowScorerSet,
    open_dataset,
    selected_indices,
    settings_from_dict,
)
from occplan.eval.scoring import summarize, table_markdown
from occplan.metrics.results import EvalResults

SPLIT_FIELDS: tuple[str, ...] = ("data_root", "infos", "max_samples")
"""The settings allowed to differ between the merged runs."""


def load_run_settings(results_dir: str | Path) -> EvalSettings:
    """The settings (max_samples included) of the finished evaluation in ``results_dir``,
    from its ``metrics.json``."""
    path = Path(results_dir) / "metrics.json"
    if not path.is_file():
        raise DataError(f"{results_dir}: no metrics.json: not a finished 'occplan eval' "
                        "results directory (finish or resume the evaluation first)")
    return settings_from_dict(EvalResults.from_json(path).metadata.get("settings"),
                              f"{path} (metadata.settings)")


def score_finished_run(settings: EvalSettings, results_dir: str | Path) -> RowScorerSet:
    """Score every record of a finished run against its split (never evaluates anything:
    a missing record is an error)."""
    results_dir = Path(results_dir)
    dataset = open_dataset(settings)
    scorers = RowScorerSet(settings.row_names(), dataset.scene_kinds)
    for i in selected_indices(settings, len(dataset)):
        record = read_record(results_dir, i)
        if record is None:
            raise DataError(f"{results_dir}: record {i} is missing: resume that evaluation "
                            "(the same 'occplan eval' command) before merging it")
        sample = dataset[i]
        if record.token != sample.token:
            raise DataError(f"{results_dir}: record {i} is sample {record.token}, the split "
                            f"{settings.data_root} has {sample.token} there: the data changed "
                            "since the evaluation")  # fmt: skip
        scorers.add(sample, record)
    return scorers


def pool_runs(results_dirs: list[str | Path], command: str = "eval-merge"
              ) -> tuple[list[EvalSettings], RowScorerSet, list[dict]]:  # fmt: skip
    """Score and merge the finished evaluations in ``results_dirs`` (one or more).

    Refuses runs whose settings differ in anything but the split, and the same split
    twice (errors name ``command``). Returns each run's settings, the merged scorers and
    one source entry per run.
    """
    if not results_dirs:
        raise DataError(f"{command}: give at least one results directory")
    settings = [load_run_settings(d) for d in results_dirs]
    first = dataclasses.asdict(settings[0])
    for d, s in zip(results_dirs[1:], settings[1:], strict=True):
        other = dataclasses.asdict(s)
        for key, value in first.items():
            if key not in SPLIT_FIELDS and other[key] != value:
                raise DataError(f"{command}: {d} was evaluated with {key}={other[key]!r}, "
                                f"{results_dirs[0]} with {value!r}: only the split may "
                                "differ")  # fmt: skip
    splits = [split_of(s) for s in settings]
    if len(set(splits)) != len(splits):
        raise DataError(f"{command}: the same split (data root and info pickle) is given "
                        "twice; its windows would count twice")
    merged = None
    sources = []
    for d, s in zip(results_dirs, settings, strict=True):
        scorers = score_finished_run(s, d)
        sources.append({"results": str(d), "data_root": s.data_root, "infos": s.infos,
                        "samples": scorers.samples})  # fmt: skip
        merged = scorers if merged is None else merged.merge(scorers)
    return settings, merged, sources


def check_merge_out(results_dirs: list[str | Path], out: str | Path) -> None:
    """Refuse an ``out`` whose metrics.json / table.md are an evaluation's own: one of the
    merged runs, or any directory holding an ``occplan eval`` run (its records or settings)
    would have its results replaced by the pool's. A previous merge's directory is fine."""
    target = Path(out).resolve()
    for d in results_dirs:
        if Path(d).resolve() == target:
            raise DataError(f"eval-merge: --out {out} is one of the merged runs; its "
                            "metrics.json would be replaced by the pool's: give a new directory")
    if (target / "records").is_dir() or (target / "settings.json").is_file():
        raise DataError(f"eval-merge: --out {out} holds an 'occplan eval' run (records/ or "
                        "settings.json); its metrics.json would be replaced by the pool's: "
                        "give a new directory")


def split_of(settings: EvalSettings) -> tuple[Path, Path]:
    """The split an evaluation ran on: (data root, info pickle), resolved."""
    return Path(settings.data_root).resolve(), Path(settings.infos).resolve()


def merge_results(results_dirs: list[str | Path], out: str | Path) -> EvalResults:
    """Pool the finished evaluations in ``results_dirs`` (module docstring); writes
    ``out/metrics.json`` and ``out/table.md`` (atomically) and returns the results."""
    if len(results_dirs) < 2:
        raise DataError("eval-merge: give at least two results directories")
    check_merge_out(results_dirs, out)
    settings, merged, sources = pool_runs(results_dirs)
    results = summarize(merged, settings[0])
    pooled = dict(results.metadata["settings"])
    for key in SPLIT_FIELDS:
        pooled[key] = [getattr(s, key) for s in settings]
    results.metadata["settings"] = pooled
    results.metadata["merged_from"] = sources
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results.to_json(out / "metrics.json")
    atomic_write_text(out / "table.md", table_markdown(results))
    atomic_write_text(out / "sources.json", json.dumps(sources, indent=2) + "\n")
    return results


__all__ = ["check_merge_out", "load_run_settings", "merge_results", "pool_runs",
           "score_finished_run", "split_of"]
