"""Evaluation results: named metric families, the time conventions, JSON and Markdown.

Every metric occplan reports belongs to a *family* (for example ``plan.l2_at_t``)
whose label names its convention and unit (``L2 at t (m)``). A family that is
reported over the planning horizon has one value per horizon ``1s``, ``2s``,
``3s`` and their mean ``avg``; its flat keys are ``<family>.<horizon>``
(``plan.l2_at_t.2s``). Scalar families (``quality.feasible_rate``) have one key,
the family name itself.

Time conventions (``docs/metrics.md``), for per-step values
``v[s]``, s = 1..6 at 0.5 s:

* ``at t`` ("single" in OccWorld's code): the value at step 2k for horizon k s.
* ``avg<=t`` (VAD style): the mean over steps 1..2k.
* ``avg``: the mean of the 1 s, 2 s and 3 s values of the same convention.

:class:`EvalResults` holds one row per (controller, occupancy source) with its
flat metric dict, and round-trips through JSON.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.errors import DataError

RESULTS_FORMAT_VERSION = 1
HORIZONS: tuple[str, ...] = ("1s", "2s", "3s")
HORIZON_STEPS: dict[str, int] = {"1s": 2, "2s": 4, "3s": 6}  # number of 0.5 s steps
AVG = "avg"
HORIZON_KEYS: tuple[str, ...] = HORIZONS + (AVG,)
# Occupancy forecasts: index of the frame at 1 s, 2 s, 3 s among the six 0.5 s frames.
OCC_HORIZON_INDEX: dict[str, int] = {"1s": 1, "2s": 3, "3s": 5}


@dataclasses.dataclass(frozen=True)
class MetricFamily:
    """A metric with its convention; ``horizon`` families expand to 1s/2s/3s/avg keys."""

    key: str  # flat key prefix, e.g. "plan.l2_at_t"
    label: str  # column name, e.g. "L2 at t (m)"
    horizon: bool  # True: one value per horizon + avg
    description: str  # one line: what it measures, how it is averaged


def _families(*items: MetricFamily) -> dict[str, MetricFamily]:
    return {f.key: f for f in items}


METRIC_FAMILIES: dict[str, MetricFamily] = _families(
    # --- published planning protocol (ST-P3 / VAD / OccWorld) ---
    MetricFamily("plan.l2_at_t", "L2 at t (m)", True, "L2 at step 2k, mean over samples"),
    MetricFamily(
        "plan.l2_avg_up_to_t", "L2 avg<=t (m)", True, "L2 mean over steps 1..2k and samples"
    ),
    MetricFamily(
        "plan.col_box_at_t", "Col. box at t (%)", True,
        "published box collision at step 2k (GT-colliding steps add 0)",
    ),
    MetricFamily(
        "plan.col_box_avg_up_to_t", "Col. box avg<=t (%)", True,
        "published box collision, mean over steps 1..2k",
    ),
    MetricFamily(
        "plan.gt_col_box_at_t", "GT col. box at t (%)", True,
        "share of samples whose GT trajectory itself collides at step 2k (excluded steps)",
    ),
    MetricFamily(
        "plan.col_box_edge_share_at_t", "Col. box at grid edge at t (% of col.)", True,
        "published collisions at step 2k whose ego box was clipped onto the +-50 m grid edge "
        "(avg: pooled over the three steps)",
    ),
    MetricFamily(
        "plan.col_box_edge_share_avg_up_to_t", "Col. box at grid edge avg<=t (% of col.)", True,
        "the same over the published collisions of steps 1..2k (avg: pooled)",
    ),
    # --- published occupancy forecasting protocol (OccWorld) ---
    MetricFamily(
        "occ.miou_parity", "mIoU parity (%)", True,
        "mIoU over classes 0..16, a class absent from the GT counts 1 (reference rule)",
    ),
    MetricFamily(
        "occ.miou", "mIoU (%)", True,
        "mIoU over classes 0..16 present in GT or prediction (absent from both: left out)",
    ),
    MetricFamily(
        "occ.iou_parity", "IoU parity (%)", True,
        "binary occupied-vs-free IoU (an empty GT counts 1, reference rule)",
    ),
    MetricFamily("occ.iou", "IoU (%)", True, "binary occupied-vs-free IoU (empty: left out)"),
    # --- occplan's planning-quality metrics ---
    MetricFamily(
        "quality.col_footprint_at_t", "Col. footprint at t (%)", True,
        "heading-aware ego footprint overlaps GT obstacle occupancy at step 2k",
    ),
    MetricFamily(
        "quality.col_footprint_avg_up_to_t", "Col. footprint avg<=t (%)", True,
        "footprint collision, mean over steps 1..2k",
    ),
    MetricFamily(
        "quality.col_at_fault_at_t", "Col. at-fault at t (%)", True,
        "oriented ego box in an at-fault contact with a GT agent box at step 2k (closed-loop "
        "rule; GT-colliding steps add 0)",
    ),
    MetricFamily(
        "quality.col_at_fault_avg_up_to_t", "Col. at-fault avg<=t (%)", True,
        "at-fault box collision, mean over steps 1..2k",
    ),
    MetricFamily(
        "quality.offroad_share_at_t", "Off-road share at t (%)", True,
        "share of the footprint outside drivable cells at step 2k",
    ),
    MetricFamily(
        "quality.offroad_share_avg_up_to_t", "Off-road share avg<=t (%)", True,
        "off-road share, mean over steps 1..2k",
    ),
    MetricFamily(
        "quality.offroad_at_t", "Off-road at t (%)", True,
        "steps whose off-road share exceeds the configured threshold, at step 2k",
    ),
    MetricFamily(
        "quality.offroad_avg_up_to_t", "Off-road avg<=t (%)", True,
        "off-road steps, mean over steps 1..2k",
    ),
    MetricFamily(
        "quality.feasible_rate", "Feasible (%)", False, "plans the bicycle model can drive"
    ),
    MetricFamily(
        "quality.worst_violation", "Worst feasibility violation (x limit)", False,
        "largest excess over a feasibility limit, in multiples of that limit",
    ),
    MetricFamily("quality.comfort_rate", "Comfortable (%)", False, "plans within nuPlan comfort"),
    MetricFamily(
        "quality.progress_ratio", "Progress ratio (%)", False,
        "arc length along the GT route reached by the plan / GT route length",
    ),
    MetricFamily(
        "plan.beyond_grid_rate", "Beyond grid (%)", False,
        "plans whose ego box leaves the current frame's +-40 m grid (the MPC assumed free "
        "space there, or saw only the future frames' occupancy with longer maps)",
    ),
    MetricFamily(
        "solve.time_median_ms", "Solve time median (ms)", False, "median optimiser wall time"
    ),
    MetricFamily("solve.time_p95_ms", "Solve time p95 (ms)", False, "95th percentile wall time"),
    MetricFamily(
        "solve.limit_or_fail_rate", "Solve limit/fail (%)", False,
        "solves that hit a time or iteration limit or failed (fallback used)",
    ),
    MetricFamily(
        "solve.slack_rate", "Solve slack > 0 (%)", False, "solves with a positive slack"
    ),
    MetricFamily(
        "solve.fallback_rate", "Solve fallback (%)", False, "solves whose fallback plan was used"
    ),
)


def horizon_key(family: str, horizon: str) -> str:
    """Flat key of one horizon (``1s``/``2s``/``3s``/``avg``) of a horizon family."""
    if horizon not in HORIZON_KEYS:
        raise DataError(f"horizon {horizon!r}: expected one of {HORIZON_KEYS}")
    return f"{family}.{horizon}"


def at_t(per_step: np.ndarray) -> dict[str, float]:
    """``at t`` convention: per-step values (6,) at 0.5 s -> {1s, 2s, 3s, avg}."""
    v = _as_six(per_step)
    out = {h: float(v[HORIZON_STEPS[h] - 1]) for h in HORIZONS}
    out[AVG] = float(np.mean([out[h] for h in HORIZONS]))
    return out


def avg_up_to_t(per_step: np.ndarray) -> dict[str, float]:
    """``avg<=t`` convention: per-step values (6,) -> mean over steps 1..2k, and avg."""
    v = _as_six(per_step)
    out = {h: float(np.mean(v[: HORIZON_STEPS[h]])) for h in HORIZONS}
    out[AVG] = float(np.mean([out[h] for h in HORIZONS]))
    return out


def at_frames(per_frame: np.ndarray) -> dict[str, float]:
    """Occupancy convention: six per-frame values (0.5..3 s) -> frames 1, 3, 5 and their mean."""
    v = _as_six(per_frame)
    out = {h: float(v[OCC_HORIZON_INDEX[h]]) for h in HORIZONS}
    out[AVG] = float(np.mean([out[h] for h in HORIZONS]))
    return out


def _as_six(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (6,):
        raise DataError(f"per-step values: expected shape (6,), got {v.shape}")
    return v


def expand(family: str, by_horizon: Mapping[str, float]) -> dict[str, float]:
    """{1s: a, ...} -> {"<family>.1s": a, ...}; the family must be registered."""
    if family not in METRIC_FAMILIES:
        raise DataError(f"unknown metric family {family!r}")
    return {horizon_key(family, h): float(v) for h, v in by_horizon.items()}


@dataclasses.dataclass(frozen=True)
class EvalRow:
    """Metrics of one (controller, occupancy source) pair over one split.

    ``metrics`` maps flat keys (``plan.l2_at_t.1s``, ``quality.feasible_rate``)
    to numbers; NaN means "not defined on this split" (serialised as null).
    ``counts`` holds integer bookkeeping (samples scored, skipped, ...).
    """

    controller: str
    occupancy_source: str
    metrics: dict[str, float]
    counts: dict[str, int] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not self.controller or not self.occupancy_source:
            raise DataError("EvalRow: controller and occupancy_source must be non-empty")
        for k, v in self.metrics.items():
            if not isinstance(k, str):
                raise DataError(f"EvalRow {self.controller}: metric key {k!r} is not a string")
            if not isinstance(v, (int, float, np.floating, np.integer)):
                raise DataError(f"EvalRow {self.controller}: metric {k} = {v!r} is not a number")
        for k, v in self.counts.items():
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
                raise DataError(f"EvalRow {self.controller}: count {k} = {v!r} is not an int")


@dataclasses.dataclass
class EvalResults:
    """Rows of metrics plus metadata (split, protocol, command use, ...), JSON round trip."""

    rows: list[EvalRow] = dataclasses.field(default_factory=list)
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

    def add_row(
        self,
        controller: str,
        occupancy_source: str,
        metrics: Mapping[str, float],
        counts: Mapping[str, int] | None = None,
    ) -> EvalRow:
        """Append a row; a second row with the same (controller, source) is an error."""
        for r in self.rows:
            if (r.controller, r.occupancy_source) == (controller, occupancy_source):
                raise DataError(f"EvalResults: duplicate row ({controller}, {occupancy_source})")
        row = EvalRow(controller, occupancy_source, dict(metrics), dict(counts or {}))
        self.rows.append(row)
        return row

    # --- JSON -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": RESULTS_FORMAT_VERSION,
            "metadata": _json_safe(self.metadata),
            "labels": {k: f.label for k, f in METRIC_FAMILIES.items()},
            "rows": [
                {
                    "controller": r.controller,
                    "occupancy_source": r.occupancy_source,
                    "metrics": {k: _json_number(v) for k, v in r.metrics.items()},
                    "counts": {k: int(v) for k, v in r.counts.items()},
                }
                for r in self.rows
            ],
        }

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        """JSON text (NaN as null); with ``path`` also written atomically."""
        text = json.dumps(self.to_dict(), indent=2, sort_keys=False, allow_nan=False) + "\n"
        if path is not None:
            atomic_write_text(path, text)
        return text

    @classmethod
    def from_json(cls, text_or_path: str | os.PathLike) -> EvalResults:
        """Parse what :meth:`to_json` wrote (a JSON string or a file path)."""
        where = "results JSON"
        text = str(text_or_path)
        if not text.lstrip().startswith("{"):
            where = str(text_or_path)
            try:
                with open(text_or_path, encoding="utf-8") as f:
                    text = f.read()
            except OSError as err:
                raise DataError(f"{where}: cannot read: {err}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise DataError(f"{where}: invalid JSON: {err}") from None
        if not isinstance(data, dict) or data.get("format_version") != RESULTS_FORMAT_VERSION:
            raise DataError(
                f"{where}: expected format_version {RESULTS_FORMAT_VERSION}, "
                f"got {data.get('format_version') if isinstance(data, dict) else type(data)}"
            )
        out = cls(metadata=dict(data.get("metadata", {})))
        for i, r in enumerate(data.get("rows", [])):
            try:
                metrics = {
                    k: (math.nan if v is None else float(v)) for k, v in r["metrics"].items()
                }
                out.add_row(r["controller"], r["occupancy_source"], metrics, r.get("counts", {}))
            except (KeyError, TypeError, ValueError) as err:
                raise DataError(f"{where}: row {i}: {err!r}") from None
        return out

    # --- Markdown ---------------------------------------------------------------------
    def to_markdown(self, families: Sequence[str] | None = None, digits: int = 2,
                    horizons: Sequence[str] = HORIZON_KEYS) -> str:  # fmt: skip
        """A Markdown table: one row per (controller, source), columns named by convention.

        ``families`` picks metric families (default: every registered family that
        any row has). A horizon family gives columns ``<label> 1s`` .. ``<label> avg``
        (``horizons`` picks among them, e.g. ``("avg",)`` for a summary).
        """
        if families is None:
            present = {k for r in self.rows for k in r.metrics}
            families = [
                f for f, fam in METRIC_FAMILIES.items()
                if any(k in present for k in _family_keys(fam))
            ]
        columns: list[tuple[str, str]] = []  # (header, flat key)
        for f in families:
            if f not in METRIC_FAMILIES:
                raise DataError(f"to_markdown: unknown metric family {f!r}")
            fam = METRIC_FAMILIES[f]
            if fam.horizon:
                columns += [(f"{fam.label} {h}", horizon_key(f, h)) for h in horizons]
            else:
                columns.append((fam.label, f))
        header = ["Controller", "Occupancy"] + [c for c, _ in columns]
        body = [[r.controller, r.occupancy_source]
                + [format_cell(r.metrics.get(key), digits) for _, key in columns]
                for r in self.rows]  # fmt: skip
        return markdown_table(header, body, labels=2)


def format_cell(value: float | None, digits: int = 2) -> str:
    """A table cell: the number with ``digits`` decimals, "-" for None / NaN / inf."""
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def markdown_table(header: Sequence[str], body: Iterable[Sequence[str]], labels: int = 1) -> str:
    """A Markdown table of string cells; the first ``labels`` columns left-aligned, the
    others (numbers) right-aligned."""
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join(["---"] * labels + ["---:"] * (len(header) - labels)) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def _family_keys(fam: MetricFamily) -> Iterable[str]:
    return [horizon_key(fam.key, h) for h in HORIZON_KEYS] if fam.horizon else [fam.key]


def _json_number(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _json_safe(value: Any) -> Any:
    """``value`` with NaN (a missing value) as None (JSON null) and an infinite float as its
    name ("inf", "-inf"): strict JSON has no such numbers, and metadata (e.g. an MPC
    override ``.inf``, a rate over no windows) may hold them."""
    if isinstance(value, (float, np.floating)) and not math.isfinite(value):
        return None if math.isnan(value) else str(float(value))
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value
