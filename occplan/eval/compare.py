"""Compare two sets of finished evaluations window by window (``occplan eval-compare``).

The question behind every checkpoint or planner change: is the candidate's row better
than the base's on the same windows? Both sides are pooled as ``occplan eval-merge``
pools (:func:`occplan.eval.merge.pool_runs`: records re-scored on their own splits),
and every row the two sides share is compared with :func:`occplan.metrics.paired.
paired_change`, the base's row as the reference: the candidate's L2 and box-collision
change in %, with the 95 % scene-bootstrap interval. Pairing by window removes most of
the between-window spread (both plans see the same scene), so the intervals are much
narrower than those of two independent tables. The two sides must cover the same
splits; anything else (checkpoint, planner or MPC overrides) may differ: that is what
is being compared.
"""

from __future__ import annotations

import json
from pathlib import Path

from occplan.atomic import atomic_write_text
from occplan.errors import DataError
from occplan.eval.merge import pool_runs, split_of
from occplan.metrics.paired import paired_change, paired_markdown
from occplan.metrics.results import _json_safe


def compare_runs(base_dirs: list[str | Path], candidate_dirs: list[str | Path],
                 out: str | Path) -> dict:  # fmt: skip
    """Compare the candidate runs with the base runs (module doc); writes
    ``out/compare.json`` (NaN as null, as in metrics.json metadata) and
    ``out/compare.md`` (atomically) and returns the dict."""
    base_settings, base, _ = pool_runs(base_dirs, "eval-compare (--base)")
    cand_settings, cand, _ = pool_runs(candidate_dirs, "eval-compare (--candidate)")
    base_splits = sorted(split_of(s) for s in base_settings)
    cand_splits = sorted(split_of(s) for s in cand_settings)
    if base_splits != cand_splits:
        raise DataError("eval-compare: the base and candidate runs cover different splits "
                        f"({[str(d) for d, _ in base_splits]} vs "
                        f"{[str(d) for d, _ in cand_splits]})")  # fmt: skip
    rows = [name for name in base.rows if name in cand.rows]
    if not rows:
        raise DataError(f"eval-compare: no row in common (base {list(base.rows)}, candidate "
                        f"{list(cand.rows)})")  # fmt: skip
    changes = {}
    for name in rows:
        try:
            changes[name] = paired_change(base.rows[name].scores, cand.rows[name].scores)
        except DataError as err:
            raise DataError(f"eval-compare: row {name}: {err} (were the runs made with "
                            "different --max-samples?)") from None
    result = {
        "base": [str(d) for d in base_dirs], "candidate": [str(d) for d in candidate_dirs],
        "base_checkpoint": base_settings[0].checkpoint,
        "candidate_checkpoint": cand_settings[0].checkpoint,
        "rows_only_in_base": [n for n in base.rows if n not in cand.rows],
        "rows_only_in_candidate": [n for n in cand.rows if n not in base.rows],
        "change_vs_base": changes,
    }  # fmt: skip
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "compare.json", json.dumps(_json_safe(result), indent=2) + "\n")
    atomic_write_text(out / "compare.md", compare_markdown(result) + "\n")
    return result


def compare_markdown(result: dict) -> str:
    """The comparison table, with the two sides named."""
    head = (f"Candidate: {', '.join(result['candidate'])} "
            f"(checkpoint {result['candidate_checkpoint']})\n"
            f"Base: {', '.join(result['base'])} (checkpoint {result['base_checkpoint']})\n\n")
    return head + paired_markdown(result["change_vs_base"], against="the base's same row")


__all__ = ["compare_markdown", "compare_runs"]
