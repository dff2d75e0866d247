"""Calibrated occupancy probability of K sampled futures (the rule and why:
docs/sampled_planning.md, "Calibrated occupancy probability").

The share of samples that occupy a cell is not a probability one can plan on: the
shipped model places most vehicles a cell or two off the GT (an obstacle in all K
samples is a GT obstacle far less often than always), and with K samples the smallest
non-zero share is 1 / K. This module maps what the samples say about a cell to the
probability that the cell is occupied, with a map fitted on a tuning split:

* **features** of a cell at forecast step t (:data:`FEATURES`), from the K obstacle
  masks of that step: the share of samples occupying it, the share with an obstacle
  within 1 and within 2 cells (a car the samples place a cell or two off), whether the
  argmax sample (sample 0) occupies it, and the step t / 6;
* a **score** ``z = bias + w . x``, its weights fitted by logistic regression with the
  evidence weights (every feature but the step) held >= 0, so that more samples on or
  near a cell never lower its score;
* a **monotone map** from z to the probability: the isotonic regression of the
  outcomes on z (pool adjacent violators), pooled into at most ``max_levels``
  probability levels (histogram binning; a merge of adjacent levels keeps the order),
  a step function over z.

The masks are the ones the planner's risk-aware maps read
(:meth:`occplan.planner.Planner.sampled_obstacles`: the planning frame, every sample with
the static world and the carried moving objects, placed along its own plan and cut by
the forecast gate), and the map is fitted against the GT frames placed by their true
poses in that frame (:func:`occplan.eval.forecast_eval.planner_truth`), so the
probability ``occplan eval-forecast`` scores is the one the planner plans on.

The probability is therefore monotone in every evidence feature and lies in [0, 1].
Frame 0 of the planner's maps (the observed current frame, the same in every sample)
is not a forecast and keeps its share (0 / 1).

The fitted map is stored as a small versioned JSON file (:func:`save_calibration`,
written atomically; :func:`load_calibration` validates every field and fails with one
line). A file belongs to the checkpoint and sampling settings (K, temperature, top-k)
it was fitted with; it holds one map per K. ``occplan calibrate`` fits one on a user's
model and data.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.errors import ConfigError, DataError

FORMAT = "occplan-occupancy-calibration"
VERSION = 1
FEATURES: tuple[str, ...] = ("share", "near_1", "near_2", "argmax", "step")
"""The features of a cell, in the order of :attr:`CalibrationMap.weights`."""
EVIDENCE: tuple[bool, ...] = (True, True, True, True, False)
"""Which features are evidence of an obstacle (their weights are held >= 0)."""
NUM_STEPS = 6
"""Forecast steps of a window (0.5 .. 3.0 s); feature ``step`` is t / NUM_STEPS."""
SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / \
    "occworld-tiny-synth.calibration.json"  # fmt: skip
"""The calibration of the shipped checkpoint (``calibration: shipped``)."""


@dataclass(frozen=True)
class CalibrationMap:
    """One fitted map: K samples' features -> occupancy probability (module docstring)."""

    num_samples: int
    """K the map was fitted for (the features' share levels are multiples of 1 / K)."""
    weights: tuple[float, ...]
    """Score weights, one per :data:`FEATURES` entry (evidence weights >= 0)."""
    bias: float
    """Score offset."""
    z_edges: tuple[float, ...]
    """(L - 1,) increasing score thresholds between the L probability levels."""
    levels: tuple[float, ...]
    """(L,) non-decreasing probabilities in [0, 1]: level i holds scores in
    [z_edges[i - 1], z_edges[i])."""
    cells: int = 0
    """Cells the map was fitted on (for the record)."""

    def __post_init__(self):
        where = f"calibration map (K = {self.num_samples})"
        k = self.num_samples
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ConfigError(f"calibration map: num_samples must be an int >= 1, got {k!r}")
        w = np.asarray(self.weights, dtype=np.float64)
        if w.shape != (len(FEATURES),) or not np.all(np.isfinite(w)):
            raise ConfigError(f"{where}: weights must be {len(FEATURES)} finite numbers "
                              f"({', '.join(FEATURES)}), got {self.weights!r}")
        if np.any(w[list(EVIDENCE)] < 0):
            raise ConfigError(f"{where}: evidence weights must be >= 0, got {self.weights!r}")
        if not (isinstance(self.bias, (int, float)) and math.isfinite(self.bias)):
            raise ConfigError(f"{where}: bias must be a finite number, got {self.bias!r}")
        edges = np.asarray(self.z_edges, dtype=np.float64)
        levels = np.asarray(self.levels, dtype=np.float64)
        if levels.ndim != 1 or levels.size < 1 or edges.shape != (levels.size - 1,):
            raise ConfigError(f"{where}: need L >= 1 levels and L - 1 z_edges, got "
                              f"{levels.size} and {edges.size}")  # fmt: skip
        if not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
            raise ConfigError(f"{where}: z_edges must be finite and increasing")
        if not np.all(np.isfinite(levels)) or levels.min() < 0 or levels.max() > 1:
            raise ConfigError(f"{where}: levels must be probabilities in [0, 1]")
        if np.any(np.diff(levels) < 0):
            raise ConfigError(f"{where}: levels must be non-decreasing (a monotone map)")

    def score(self, features: np.ndarray) -> np.ndarray:
        """Score z (...) float64 of features (..., F)."""
        return self.bias + features @ np.asarray(self.weights, dtype=np.float64)

    def probability(self, features: np.ndarray) -> np.ndarray:
        """Occupancy probability (...) float32 in [0, 1] of features (..., F)."""
        level = np.searchsorted(np.asarray(self.z_edges), self.score(features), side="right")
        return np.asarray(self.levels, dtype=np.float32)[level]


def _dilate(masks: np.ndarray, radius: int) -> np.ndarray:
    """(..., H, W) bool: cells within ``radius`` cells (Chebyshev) of a True cell."""
    out = masks.copy()
    for axis in (-2, -1):  # separable: a square neighbourhood is two 1-D maxima
        grown = out.copy()
        n = out.shape[axis]
        for d in range(1, radius + 1):
            lo = [slice(None)] * out.ndim
            hi = [slice(None)] * out.ndim
            lo[axis], hi[axis] = slice(0, n - d), slice(d, n)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def sample_features(obstacle: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Features (M, H, W, F) float64 (:data:`FEATURES`) of K samples' obstacle masks
    (K, M, H, W) bool (sample 0 the argmax) whose frame m is forecast step ``steps[m]``
    (1 .. 6; (M,) int)."""
    obstacle = np.asarray(obstacle)
    if obstacle.dtype != np.bool_ or obstacle.ndim != 4 or obstacle.shape[0] < 1:
        raise DataError(f"calibration features: obstacle must be (K, M, H, W) bool, got "
                        f"{obstacle.dtype} {obstacle.shape}")  # fmt: skip
    steps = np.asarray(steps)
    if steps.shape != obstacle.shape[1:2] or np.any((steps < 1) | (steps > NUM_STEPS)):
        raise DataError(f"calibration features: steps must be {obstacle.shape[1:2]} ints in "
                        f"1..{NUM_STEPS}, got {steps!r}")  # fmt: skip
    m, h, w = obstacle.shape[1:]
    out = np.empty((m, h, w, len(FEATURES)), dtype=np.float64)
    out[..., 0] = obstacle.mean(axis=0)
    out[..., 1] = _dilate(obstacle, 1).mean(axis=0)
    out[..., 2] = _dilate(obstacle, 2).mean(axis=0)
    out[..., 3] = obstacle[0]
    out[..., 4] = (steps / NUM_STEPS)[:, None, None]
    return out


@dataclass(frozen=True)
class OccupancyCalibration:
    """A calibration file: one :class:`CalibrationMap` per K for one checkpoint and
    sampling temperature / top-k (module docstring)."""

    checkpoint: str
    """The world-model checkpoint the samples came from (name or file name)."""
    temperature: float
    """Code-logit temperature of samples 1 .. K-1."""
    top_k: int | None
    """Top-k of the samples (None: all codes)."""
    resolution: float
    """[m] BEV cell edge the near_1 / near_2 features count cells of."""
    maps: tuple[CalibrationMap, ...]
    """One map per K (distinct K)."""
    fitted_on: str = ""
    """What the maps were fitted on (split and windows; for the record)."""

    def __post_init__(self):
        if not isinstance(self.checkpoint, str) or not self.checkpoint:
            raise ConfigError("calibration: checkpoint must be a non-empty string")
        t = self.temperature
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) \
                or t < 0:  # fmt: skip
            raise ConfigError(f"calibration: temperature must be a finite number >= 0, got {t!r}")
        if self.top_k is not None and (isinstance(self.top_k, bool)
                                       or not isinstance(self.top_k, int) or self.top_k < 1):
            raise ConfigError(f"calibration: top_k must be null or an int >= 1, got "
                              f"{self.top_k!r}")  # fmt: skip
        r = self.resolution
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not (math.isfinite(r)
                                                                          and r > 0):
            raise ConfigError(f"calibration: resolution must be a number > 0 [m], got {r!r}")
        ks = [m.num_samples for m in self.maps]
        if not ks or len(set(ks)) != len(ks):
            raise ConfigError(f"calibration: need one map per K (distinct K), got K = {ks}")

    def map_for(self, num_samples: int, temperature: float, top_k: int | None,
                resolution: float) -> CalibrationMap:  # fmt: skip
        """The map of these sampling settings; ConfigError (one line) if the file was
        not fitted for them."""
        if num_samples > 1 and (abs(temperature - self.temperature) > 1e-9
                                or top_k != self.top_k):
            raise ConfigError(f"calibration ({self.checkpoint}) was fitted for temperature "
                              f"{self.temperature:g}, top_k {self.top_k}; the samples use "
                              f"{temperature:g}, {top_k} (fit one: occplan calibrate)")
        if abs(resolution - self.resolution) > 1e-9:
            raise ConfigError(f"calibration ({self.checkpoint}) was fitted on {self.resolution} "
                              f"m cells, the maps use {resolution} m")  # fmt: skip
        for m in self.maps:
            if m.num_samples == num_samples:
                return m
        raise ConfigError(f"calibration ({self.checkpoint}) has no map for K = {num_samples} "
                          f"(it has K = {[m.num_samples for m in self.maps]}; fit one: "
                          f"occplan calibrate)")  # fmt: skip


def calibrated_probability(obstacle: np.ndarray, steps: np.ndarray,
                           cmap: CalibrationMap | None) -> np.ndarray:  # fmt: skip
    """Occupancy probability (M, H, W) float32 in [0, 1] of K samples' obstacle masks
    (K, M, H, W) bool; frame m is forecast step ``steps[m]`` (0: the observed frame,
    which keeps its share). ``cmap`` None: the plain share of the samples."""
    obstacle = np.asarray(obstacle)
    share = obstacle.mean(axis=0).astype(np.float32)
    if cmap is None:
        return share
    if obstacle.shape[0] != cmap.num_samples:
        raise DataError(f"calibrated probability: the map is for K = {cmap.num_samples} "
                        f"samples, got {obstacle.shape[0]}")  # fmt: skip
    steps = np.asarray(steps)
    fc = steps > 0
    if np.any(fc):
        share[fc] = cmap.probability(sample_features(obstacle[:, fc], steps[fc]))
    return share


# --- fitting --------------------------------------------------------------------------


class CalibrationFitter:
    """Accumulates (features, outcome) counts of tuning windows for one K, then fits a
    :class:`CalibrationMap`. The features are discrete (shares in multiples of 1 / K, 6
    steps), so the counts per distinct feature vector are exact sufficient statistics
    and windows merge by addition."""

    def __init__(self, num_samples: int):
        self.num_samples = num_samples
        self.stats: dict[tuple, list[int]] = {}

    def add(self, obstacle: np.ndarray, steps: np.ndarray, occupied: np.ndarray,
            area: np.ndarray | None = None) -> None:  # fmt: skip
        """One window: sample masks (K, S, H, W) bool, steps (S,), the GT's obstacle
        columns (S, H, W) bool; ``area`` (H, W) bool: the cells to fit on (None: all)."""
        occupied = np.asarray(occupied)
        if occupied.dtype != np.bool_ or occupied.shape != np.shape(obstacle)[1:]:
            raise DataError(f"calibration fit: occupied must be {np.shape(obstacle)[1:]} bool, "
                            f"got {occupied.dtype} {occupied.shape}")  # fmt: skip
        if np.shape(obstacle)[0] != self.num_samples:
            raise DataError(f"calibration fit: expected K = {self.num_samples} samples, got "
                            f"{np.shape(obstacle)[0]}")  # fmt: skip
        x = sample_features(obstacle, steps)
        keep = np.ones(occupied.shape, bool) if area is None else np.broadcast_to(
            area, occupied.shape)  # fmt: skip
        x, y = x[keep], occupied[keep]
        code = np.round(x * np.array([self.num_samples] * 4 + [NUM_STEPS])).astype(np.int64)
        uniq, inv = np.unique(code, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        n = np.bincount(inv, minlength=len(uniq))
        pos = np.bincount(inv, weights=y, minlength=len(uniq)).astype(np.int64)
        for u, a, b in zip(map(tuple, uniq), n, pos, strict=True):
            s = self.stats.setdefault(u, [0, 0])
            s[0] += int(a)
            s[1] += int(b)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(features (U, F) float64, counts (U,), positives (U,)) of the distinct vectors."""
        if not self.stats:
            raise DataError("calibration fit: no cells were added")
        keys = sorted(self.stats)
        code = np.array(keys, dtype=np.float64)
        x = code / np.array([self.num_samples] * 4 + [NUM_STEPS])
        n = np.array([self.stats[k][0] for k in keys], dtype=np.float64)
        pos = np.array([self.stats[k][1] for k in keys], dtype=np.float64)
        return x, n, pos

    def fit(self, max_levels: int = 12) -> CalibrationMap:
        x, n, pos = self.arrays()
        w, b = fit_score(x, n, pos)
        z = b + x @ w
        edges, levels = fit_levels(z, n, pos, max_levels)
        return CalibrationMap(num_samples=self.num_samples, weights=tuple(float(v) for v in w),
                              bias=float(b), z_edges=tuple(edges), levels=tuple(levels),
                              cells=int(n.sum()))  # fmt: skip


def fit_score(x: np.ndarray, n: np.ndarray, pos: np.ndarray, ridge: float = 1e-3,
              iters: int = 50) -> tuple[np.ndarray, float]:  # fmt: skip
    """Weights (F,) and bias of a logistic regression of ``pos`` of ``n`` trials on
    features ``x`` (U, F), the :data:`EVIDENCE` weights held >= 0 (Newton's method on
    the free weights; a weight that turns negative is fixed at 0, active set)."""
    u, f = x.shape
    design = np.concatenate([np.ones((u, 1)), x], axis=1)  # (U, 1 + F)
    scale = max(float(n.sum()), 1.0)

    def loss(th: np.ndarray) -> float:  # mean negative log-likelihood + ridge
        s = design @ th
        return float(np.sum(n * np.logaddexp(0.0, s) - pos * s) / scale
                     + 0.5 * ridge * th[1:] @ th[1:])  # fmt: skip

    free = np.ones(f + 1, bool)
    theta = np.zeros(f + 1)
    theta[0] = math.log(max(pos.sum(), 0.5) / max(n.sum() - pos.sum(), 0.5))
    reg = np.full(f + 1, ridge)
    reg[0] = 0.0
    for _ in range(f + 1):
        for _ in range(iters):
            p = 0.5 * (1.0 + np.tanh(0.5 * (design @ theta)))  # the logistic, overflow-free
            grad = design.T @ (n * p - pos) / scale + reg * theta
            hess = (design * (n * p * (1 - p))[:, None]).T @ design / scale + np.diag(reg)
            a = np.ix_(free, free)
            step = np.zeros_like(theta)
            step[free] = -np.linalg.solve(hess[a] + 1e-12 * np.eye(free.sum()), grad[free])
            base, t = loss(theta), 1.0
            while t > 1e-6 and loss(theta + t * step) > base + 1e-4 * t * (grad @ step):
                t *= 0.5  # backtracking: Newton alone diverges on near-separable counts
            theta = theta + t * step
            if np.max(np.abs(t * step)) < 1e-8:
                break
        neg = [i + 1 for i, ev in enumerate(EVIDENCE) if ev and theta[i + 1] < 0]
        if not neg:
            break
        theta[neg] = 0.0
        free[neg] = False
    return theta[1:], float(theta[0])


def fit_levels(z: np.ndarray, n: np.ndarray, pos: np.ndarray,
               max_levels: int) -> tuple[list[float], list[float]]:  # fmt: skip
    """Monotone step map of scores: the isotonic regression of pos / n on z (pool
    adjacent violators over the distinct scores), then adjacent levels merged (the
    merge that raises the squared error least, first) until at most ``max_levels``
    remain. Returns (z_edges (L - 1,), levels (L,))."""
    if not isinstance(max_levels, int) or max_levels < 1:
        raise ConfigError(f"calibration fit: max_levels must be an int >= 1, got {max_levels!r}")
    order = np.argsort(z, kind="stable")
    z, n, pos = z[order], n[order], pos[order]
    blocks: list[list[float]] = []  # [n, pos, z_min]
    for zi, ni, pi in zip(z, n, pos, strict=True):
        if blocks and abs(zi - blocks[-1][2]) < 1e-12:  # equal scores: one value
            blocks[-1][0] += ni
            blocks[-1][1] += pi
        else:
            blocks.append([ni, pi, zi])
        while len(blocks) > 1 and blocks[-2][1] / blocks[-2][0] >= blocks[-1][1] / blocks[-1][0]:
            last = blocks.pop()
            blocks[-1][0] += last[0]
            blocks[-1][1] += last[1]
    while len(blocks) > max_levels:
        costs = [a[0] * b[0] / (a[0] + b[0]) * (a[1] / a[0] - b[1] / b[0]) ** 2
                 for a, b in zip(blocks[:-1], blocks[1:], strict=True)]  # fmt: skip
        i = int(np.argmin(costs))
        blocks[i][0] += blocks[i + 1][0]
        blocks[i][1] += blocks[i + 1][1]
        del blocks[i + 1]
    return [float(bl[2]) for bl in blocks[1:]], [float(bl[1] / bl[0]) for bl in blocks]


# --- file -----------------------------------------------------------------------------


def save_calibration(calib: OccupancyCalibration, path: str | os.PathLike) -> Path:
    """Write ``calib`` as versioned JSON, atomically."""
    doc = {"format": FORMAT, "version": VERSION, "checkpoint": calib.checkpoint,
           "temperature": calib.temperature, "top_k": calib.top_k,
           "resolution": calib.resolution, "features": list(FEATURES),
           "fitted_on": calib.fitted_on,
           "maps": [{"num_samples": m.num_samples, "weights": list(m.weights), "bias": m.bias,
                     "z_edges": list(m.z_edges), "levels": list(m.levels), "cells": m.cells}
                    for m in calib.maps]}  # fmt: skip
    path = Path(path)
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
    return path


def load_calibration(path: str | os.PathLike) -> OccupancyCalibration:
    """Read and validate a calibration file (``"shipped"``: the shipped checkpoint's);
    ConfigError with one line naming the file and what is wrong."""
    path = SHIPPED if str(path) == "shipped" else Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"calibration {path}: cannot read JSON ({e})") from None
    try:
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ConfigError(f"not an {FORMAT} file")
        if doc.get("version") != VERSION:
            raise ConfigError(f"version {doc.get('version')!r}, this occplan reads {VERSION}")
        if doc.get("features") != list(FEATURES):
            raise ConfigError(f"features {doc.get('features')!r}, expected {list(FEATURES)}")
        maps = doc.get("maps")
        if not isinstance(maps, list):
            raise ConfigError("'maps' must be a list")
        built = []
        for m in maps:
            if not isinstance(m, dict):
                raise ConfigError("every map must be an object")
            built.append(CalibrationMap(
                num_samples=m.get("num_samples"), weights=tuple(_floats(m, "weights")),
                bias=m.get("bias"), z_edges=tuple(_floats(m, "z_edges")),
                levels=tuple(_floats(m, "levels")), cells=int(m.get("cells", 0))))
        return OccupancyCalibration(checkpoint=doc.get("checkpoint"),
                                    temperature=doc.get("temperature"), top_k=doc.get("top_k"),
                                    resolution=doc.get("resolution"), maps=tuple(built),
                                    fitted_on=str(doc.get("fitted_on", "")))  # fmt: skip
    except (ConfigError, TypeError, ValueError) as e:
        raise ConfigError(f"calibration {path}: {e}") from None


def _floats(doc: dict, key: str) -> list[float]:
    v = doc.get(key)
    if not isinstance(v, list) or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                          for a in v):  # fmt: skip
        raise ConfigError(f"{key!r} must be a list of numbers")
    return [float(a) for a in v]


__all__ = ["EVIDENCE", "FEATURES", "SHIPPED", "CalibrationFitter", "CalibrationMap",
           "OccupancyCalibration", "calibrated_probability", "fit_levels", "fit_score",
           "load_calibration", "sample_features", "save_calibration"]
