"""Calibration of a forecast's occupancy probability: reliability bins, Brier score, ECE.

The probability is the one the planner plans on (:mod:`occplan.eval.forecast_eval`):
per forecast step and BEV cell of the ``forecast`` source's maps (planning frame), the
share of K sampled futures whose obstacle mask holds the cell, or its calibrated
probability; K = 1 (the argmax forecast) gives 0 / 1. The outcome is the GT frame of that
step placed by its true pose in the same frame.

Where it is scored: the cells of the area (the observed +-40 m that the GT frame covers)
that the GT or at least one sample marks occupied (for a calibrated probability,
:mod:`occplan.costmap.calibration`, the same cells: ``marked`` is then the samples'
union, not where the probability is above 0). The cells that every
sample and the GT leave free (about 97 % of a 200 x 200 frame) would each add a perfect
(0, 0) pair and make any model look calibrated; they are left out.

* Reliability: the scored cells fall into ``NUM_BINS`` = 10 equal probability bins
  [0, 0.1), ..., [0.9, 1.0] (1.0 in the last); per bin the count, the mean probability
  and the observed occupied share.
* ECE (expected calibration error) [%]: ``sum_b n_b / N |mean p_b - share_b|`` (bins
  weighted by count).
* Brier score: ``mean (p - y)^2`` over the scored cells.
* Missed [%]: the share of the scored cells that no sample marks (GT obstacles the
  samples miss). Each is an outcome 1 by how the cells are chosen, so it adds about
  ``missed x (1 - p)`` to the ECE of any probability that does not know where they are.
  Missed moving [%]: those of them that are GT cells of moving objects (vehicles,
  pedestrians, two-wheelers: :data:`occplan.dynamic_carry.MOVING_CLASS_GROUPS`); the
  rest are static obstacles.

The accumulator keeps sums only (per bin: count, sum of p, sum of y; the sum of squared
errors), so shards merge exactly by addition.
"""

from __future__ import annotations

import numpy as np

from occplan.errors import DataError

NUM_BINS = 10
"""Equal-width probability bins of the reliability diagram and the ECE."""


class CalibrationAccumulator:
    """Sums of (probability, outcome) pairs over the scored cells (module docstring)."""

    def __init__(self, num_bins: int = NUM_BINS):
        if not isinstance(num_bins, int) or num_bins < 1:
            raise DataError(f"CalibrationAccumulator: num_bins must be an int >= 1, got "
                            f"{num_bins!r}")  # fmt: skip
        self.num_bins = num_bins
        self.count = np.zeros(num_bins, dtype=np.int64)
        self.sum_p = np.zeros(num_bins, dtype=np.float64)
        self.sum_y = np.zeros(num_bins, dtype=np.int64)
        self.sum_sq = 0.0
        self.missed = 0
        self.missed_moving = 0

    def add(self, prob: np.ndarray, occupied: np.ndarray, area: np.ndarray | None = None,
            marked: np.ndarray | None = None, moving: np.ndarray | None = None
            ) -> None:  # fmt: skip
        """One window's probability (S, X, Y) float in [0, 1] against the GT's obstacle
        columns (S, X, Y) bool; ``area`` (X, Y) or (S, X, Y) bool: the scored area (None: all
        cells).
        Only cells that the GT or some sample marks occupied are scored; ``marked`` (S, X,
        Y) bool: the cells some sample occupies (None: where p > 0); ``moving`` (S, X, Y)
        bool: the GT cells of moving objects (the missed ones are counted apart)."""
        p = np.asarray(prob, dtype=np.float64)
        y = np.asarray(occupied)
        if y.dtype != np.bool_ or p.shape != y.shape or p.ndim != 3:
            raise DataError(f"calibration: expected probability (S, X, Y) and a bool outcome "
                            f"of the same shape, got {p.shape} and {y.dtype} {y.shape}")
        if not np.all(np.isfinite(p)) or p.min(initial=0.0) < 0 or p.max(initial=0.0) > 1:
            raise DataError("calibration: probabilities must be finite and in [0, 1]")
        marked = p > 0 if marked is None else np.asarray(marked)
        if marked.dtype != np.bool_ or marked.shape != p.shape:
            raise DataError(f"calibration: marked must be {p.shape} bool, got {marked.dtype} "
                            f"{marked.shape}")  # fmt: skip
        scored = marked | y
        if area is not None:
            area = np.asarray(area)
            if area.dtype != np.bool_ or area.shape not in (p.shape, p.shape[1:]):
                raise DataError(f"calibration: area must be {p.shape} or {p.shape[1:]} bool, "
                                f"got {area.dtype} {area.shape}")  # fmt: skip
            scored &= area
        ps, ys = p[scored], y[scored]
        self.missed += int(np.count_nonzero(scored & ~marked))
        if moving is not None:
            moving = np.asarray(moving)
            if moving.dtype != np.bool_ or moving.shape != p.shape:
                raise DataError(f"calibration: moving must be {p.shape} bool, got "
                                f"{moving.dtype} {moving.shape}")  # fmt: skip
            self.missed_moving += int(np.count_nonzero(scored & ~marked & moving))
        b = np.minimum((ps * self.num_bins).astype(np.int64), self.num_bins - 1)
        self.count += np.bincount(b, minlength=self.num_bins)
        self.sum_p += np.bincount(b, weights=ps, minlength=self.num_bins)
        self.sum_y += np.bincount(b, weights=ys, minlength=self.num_bins).astype(np.int64)
        self.sum_sq += float(np.sum((ps - ys) ** 2))

    def merge(self, other: CalibrationAccumulator) -> CalibrationAccumulator:
        if other.num_bins != self.num_bins:
            raise DataError(f"calibration: cannot merge {other.num_bins} bins into "
                            f"{self.num_bins}")  # fmt: skip
        self.count += other.count
        self.sum_p += other.sum_p
        self.sum_y += other.sum_y
        self.sum_sq += other.sum_sq
        self.missed += other.missed
        self.missed_moving += other.missed_moving
        return self

    @property
    def cells(self) -> int:
        return int(self.count.sum())

    def bins(self) -> dict[str, list]:
        """Per bin: ``edges`` (num_bins + 1,), ``count``, ``mean_p`` and ``observed``
        (None where a bin is empty)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_p = self.sum_p / self.count
            observed = self.sum_y / self.count
        empty = self.count == 0
        return {"edges": np.linspace(0, 1, self.num_bins + 1).round(6).tolist(),
                "count": self.count.tolist(),
                "mean_p": [None if e else float(v) for v, e in zip(mean_p, empty, strict=True)],
                "observed": [None if e else float(v)
                             for v, e in zip(observed, empty, strict=True)]}  # fmt: skip

    def summary(self) -> dict[str, float]:
        """``calib.ece`` [%], ``calib.brier`` [1], ``calib.cells``, ``calib.missed`` [%] and
        ``calib.missed_moving`` [%] (the missed cells of moving objects, of all scored
        cells; 0 where ``add`` got no ``moving``) (NaN when no cell was scored)."""
        n = self.cells
        if n == 0:
            return {"calib.ece": float("nan"), "calib.brier": float("nan"), "calib.cells": 0,
                    "calib.missed": float("nan"), "calib.missed_moving": float("nan")}
        full = self.count > 0
        gap = np.abs(self.sum_p[full] - self.sum_y[full]) / self.count[full]
        ece = float(np.sum(self.count[full] / n * gap))
        return {"calib.ece": 100.0 * ece, "calib.brier": self.sum_sq / n, "calib.cells": n,
                "calib.missed": 100.0 * self.missed / n,
                "calib.missed_moving": 100.0 * self.missed_moving / n}


__all__ = ["NUM_BINS", "CalibrationAccumulator"]
