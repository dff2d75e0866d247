"""Each row's change against the learned plan, paired by window, with a scene bootstrap.

One 120-window split holds about ten colliding steps of the learned plan, so a
collision cut of "-40 %" or "-60 %" is one or two steps, and a row's table value
alone cannot say whether a difference between two checkpoints or two planner
settings is more than noise. This module puts an interval on it:

* Every row is scored on the same windows as the learned plan, so the change is
  *paired*: the ratio of the row's summed metric to the learned plan's summed
  metric over the same windows, minus 1 (in %), for L2 at t (avg of 1/2/3 s, m)
  and box collision at t (avg, %), plus the collision difference in points.
* The windows of one scene overlap (consecutive keyframes, the same agents), so
  they are not independent samples: the 95 % interval resamples whole *scenes*
  with replacement (``BOOTSTRAP_DRAWS`` draws, fixed seed, percentile interval).
  With one scene there is nothing to resample and the interval is the point.

Results are independent of the order in which the windows were scored (shards,
workers, merged runs): scores are sorted before summing. A window given twice (a split
pooled with a copy of itself) counts twice, in its one scene.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from occplan.errors import DataError
from occplan.metrics.results import markdown_table

REFERENCE_ROW = "learned"
MIN_SCENES = 5
"""Fewer resampled scenes than this and the intervals are flagged as unreliable."""
"""The row every other row is compared with."""
BOOTSTRAP_DRAWS = 2000
BOOTSTRAP_SEED = 0
INTERVAL = (2.5, 97.5)  # percentiles of the 95 % interval
MIN_DEFINED_SHARE = 0.95
"""A ratio interval is reported only if the reference sum is non-zero in this share of
the draws (otherwise the draws that drop every colliding scene would be ignored)."""


@dataclasses.dataclass(frozen=True)
class SampleScore:
    """One scored window of one row: L2 at t avg [m] and box collision at t avg [%]."""

    scene: str
    token: str
    l2: float
    col: float

    def __post_init__(self):
        if not (math.isfinite(self.l2) and math.isfinite(self.col)):
            raise DataError(f"SampleScore {self.scene}/{self.token}: non-finite score")


@dataclasses.dataclass(frozen=True)
class PairedValues:
    """One scored unit (a window, an episode) of one row: any number of metric values.

    The generic form of :class:`SampleScore` for :func:`paired_values_change` and
    :func:`scene_bootstrap_mean`; units are paired across rows by ``(scene, token)``."""

    scene: str
    token: str
    values: tuple[float, ...]

    def __post_init__(self):
        if not all(math.isfinite(v) for v in self.values):
            raise DataError(f"PairedValues {self.scene}/{self.token}: non-finite value")


def _scene_sums(scores: list[PairedValues]) -> tuple[list[str], np.ndarray]:
    """Scenes (sorted) and per-scene sums (S, V + 1) of [values..., units]."""
    ordered = sorted(scores, key=lambda s: (s.scene, s.token, s.values))  # any input order
    scenes = sorted({s.scene for s in ordered})
    where = {name: i for i, name in enumerate(scenes)}
    width = len(ordered[0].values) if ordered else 0
    sums = np.zeros((len(scenes), width + 1))
    for s in ordered:
        sums[where[s.scene]] += (*s.values, 1.0)
    return scenes, sums


def _as_values(scores: list[SampleScore]) -> list[PairedValues]:
    return [PairedValues(s.scene, s.token, (s.l2, s.col)) for s in scores]


def _ratio_change(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """100 (num / den - 1), NaN where den is 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, 100.0 * (num / den - 1.0), np.nan)


def _interval(draws: np.ndarray) -> list[float]:
    finite = draws[np.isfinite(draws)]
    if finite.size < MIN_DEFINED_SHARE * draws.size:
        return [math.nan, math.nan]
    lo, hi = np.percentile(finite, INTERVAL)
    return [float(lo), float(hi)]


def _paired_draws(reference: list[PairedValues], row: list[PairedValues], draws: int,
                  seed: int, what: str, unit: str = "units") -> tuple:
    """Scene count, point sums (V + 1,) of reference and row, and their sums over the
    resampled scenes (draws, V + 1): the one scene bootstrap of this module."""
    if sorted((s.scene, s.token) for s in reference) != sorted((s.scene, s.token) for s in row):
        raise DataError(f"{what}: the row and the reference must score the same "
                        f"{unit} ({len(row)} vs {len(reference)} scores)")
    if not reference:
        raise DataError(f"{what}: no scored {unit.rstrip('s')}")
    scenes, ref = _scene_sums(reference)
    _, cur = _scene_sums(row)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(scenes), size=(draws, len(scenes)))  # (draws, S) scenes
    return len(scenes), ref.sum(axis=0), cur.sum(axis=0), ref[pick].sum(axis=1), \
        cur[pick].sum(axis=1)


def paired_change(reference: list[SampleScore], row: list[SampleScore],
                  draws: int = BOOTSTRAP_DRAWS, seed: int = BOOTSTRAP_SEED) -> dict:
    """Change of ``row`` against ``reference`` over the same windows (module doc).

    Returns ``{"windows", "scenes", "l2_change_pct", "l2_change_pct_ci95",
    "col_change_pct", "col_change_pct_ci95", "col_diff_points", "col_diff_points_ci95"}``;
    a ratio is NaN where the reference sum is 0 (no collision to cut).
    """
    n_scenes, ref_t, cur_t, ref_d, cur_d = _paired_draws(
        _as_values(reference), _as_values(row), draws, seed, "paired_change", "windows")
    n = ref_t[2]
    return {
        "windows": int(n),
        "scenes": n_scenes,
        "l2_change_pct": float(_ratio_change(cur_t[0], ref_t[0])),
        "l2_change_pct_ci95": _interval(_ratio_change(cur_d[:, 0], ref_d[:, 0])),
        "col_change_pct": float(_ratio_change(cur_t[1], ref_t[1])),
        "col_change_pct_ci95": _interval(_ratio_change(cur_d[:, 1], ref_d[:, 1])),
        "col_diff_points": float((cur_t[1] - ref_t[1]) / n),
        "col_diff_points_ci95": _interval((cur_d[:, 1] - ref_d[:, 1]) / ref_d[:, 2]),
    }


def paired_values_change(reference: list[PairedValues], row: list[PairedValues],
                         names: tuple[str, ...], draws: int = BOOTSTRAP_DRAWS,
                         seed: int = BOOTSTRAP_SEED) -> dict:
    """:func:`paired_change` for any values: per value ``name`` (in ``values`` order) the
    row's mean, the difference of the means ``<name>_diff`` and the ratio change
    ``<name>_change_pct`` (100 (sum row / sum reference - 1), NaN where the reference
    sums to 0), each with its scene-bootstrap interval ``..._ci95``; plus ``units`` and
    ``scenes``."""
    n_scenes, ref_t, cur_t, ref_d, cur_d = _paired_draws(
        reference, row, draws, seed, "paired_values_change")
    if len(names) != len(ref_t) - 1:
        raise DataError(f"paired_values_change: {len(names)} names for {len(ref_t) - 1} values")
    n = ref_t[-1]
    out: dict = {"units": int(n), "scenes": n_scenes}
    for i, name in enumerate(names):
        out[f"{name}_mean"] = float(cur_t[i] / n)
        out[f"{name}_diff"] = float((cur_t[i] - ref_t[i]) / n)
        out[f"{name}_diff_ci95"] = _interval((cur_d[:, i] - ref_d[:, i]) / ref_d[:, -1])
        out[f"{name}_change_pct"] = float(_ratio_change(cur_t[i], ref_t[i]))
        out[f"{name}_change_pct_ci95"] = _interval(_ratio_change(cur_d[:, i], ref_d[:, i]))
    return out


def scene_bootstrap_mean(scores: list[PairedValues], names: tuple[str, ...],
                         draws: int = BOOTSTRAP_DRAWS, seed: int = BOOTSTRAP_SEED) -> dict:
    """One row's means with their scene-bootstrap intervals: ``{<name>: mean,
    <name>_ci95: [lo, hi]}`` (the same scene resampling as the paired changes)."""
    _, _, cur_t, _, cur_d = _paired_draws(scores, scores, draws, seed, "scene_bootstrap_mean")
    if len(names) != len(cur_t) - 1:
        raise DataError(f"scene_bootstrap_mean: {len(names)} names for {len(cur_t) - 1} values")
    out: dict = {}
    for i, name in enumerate(names):
        out[name] = float(cur_t[i] / cur_t[-1])
        out[f"{name}_ci95"] = _interval(cur_d[:, i] / cur_d[:, -1])
    return out


def paired_vs_reference(scores: dict[str, list[SampleScore]]) -> dict[str, dict]:
    """:func:`paired_change` of every row but the reference (empty without the reference)."""
    if REFERENCE_ROW not in scores:
        return {}
    ref = scores[REFERENCE_ROW]
    return {name: paired_change(ref, s) for name, s in scores.items() if name != REFERENCE_ROW}


def _with_interval(value: float | str, ci: list, digits: int) -> str:
    """'+1.2 [-0.5, +3.0]'; values may be the strings JSON metadata keeps NaN as."""
    value, lo, hi = (float(v) for v in (value, *ci))
    if not math.isfinite(value):
        return "-"
    return f"{_signed(value, digits)} [{_signed(lo, digits)}, {_signed(hi, digits)}]"


def _signed(value: float, digits: int) -> str:
    """'+1.5' / '-0.2' / '+0' (never '-0'); '-' for NaN."""
    return f"{round(value, digits) + 0.0:+.{digits}f}" if math.isfinite(value) else "-"


def paired_markdown(paired: dict[str, dict], against: str = f"the {REFERENCE_ROW} plan") -> str:
    """The paired changes (row name -> :func:`paired_change`) as a Markdown table with a
    one-line caption naming what they are changes ``against`` ('' if none)."""
    if not paired:
        return ""
    first = next(iter(paired.values()))
    caption = (f"Change against {against} over the same {first['windows']} "
               f"windows ({first['scenes']} scenes), 95 % interval from resampling scenes "
               f"({BOOTSTRAP_DRAWS} draws):")
    header = ["Row", "L2 at t avg change (%)", "Col. box at t avg change (%)",
              "Col. box at t avg difference (points)"]
    body = [[name, _with_interval(p["l2_change_pct"], p["l2_change_pct_ci95"], 1),
             _with_interval(p["col_change_pct"], p["col_change_pct_ci95"], 0),
             _with_interval(p["col_diff_points"], p["col_diff_points_ci95"], 2)]
            for name, p in paired.items()]  # fmt: skip
    table = caption + "\n\n" + markdown_table(header, body)
    if first["scenes"] < MIN_SCENES:
        table += (f"\n\nWarning: these intervals rest on {first['scenes']} scene(s), fewer "
                  f"than {MIN_SCENES}: too few to say how sure a change is.")
    return table


__all__ = ["REFERENCE_ROW", "PairedValues", "SampleScore", "paired_change", "paired_markdown",
           "paired_values_change", "paired_vs_reference", "scene_bootstrap_mean"]
