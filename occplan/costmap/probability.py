"""Occupancy probability of sampled forecasts: per forecast step and BEV cell, the share
of the K sampled futures whose column holds an obstacle in the ego height band.

The obstacle test of a column is the cost maps' own (:func:`occplan.costmap.build.bev_masks`
with a :class:`CostMapConfig`: its obstacle classes and height band), so a cell that is
an obstacle in every sample has probability 1 exactly where the argmax path's mask
(built from the same occupancy) marks an obstacle. The samples come from
``worldmodel.Forecaster.forecast(..., sampling=SamplingConfig(...))``, whose
``SampledForecast.occ`` is (B, K, S, X, Y, Z); this module takes one window of it as a
numpy array (the world model is a lower layer and is not imported here).

This is the share in each step's own ego frame, as decoded. The probability the planner
plans on, and ``occplan eval-forecast`` scores, is that of the planning-frame masks of
the risk-aware maps (:meth:`occplan.planner.Planner.sampled_obstacles`: every sample
placed along its own plan, the forecast gate applied).
"""

from __future__ import annotations

import numpy as np

from occplan.costmap.build import bev_masks
from occplan.costmap.config import CostMapConfig
from occplan.errors import DataError


def sample_obstacle_masks(occ_samples: np.ndarray,
                          config: CostMapConfig | None = None) -> np.ndarray:  # fmt: skip
    """Each sample's obstacle columns (K, S, X, Y) bool: the cost maps' column test
    (``bev_masks``) of every step of every sample, in the step's own ego frame.

    occ_samples: (K, S, X, Y, Z) uint8 class ids, K samples of S forecast steps (one window
        of ``SampledForecast.occ``); config: class grouping and height band (default
        :class:`CostMapConfig`())."""
    config = CostMapConfig() if config is None else config
    if not isinstance(occ_samples, np.ndarray):
        raise DataError(f"sampled occupancy: occ_samples must be a numpy array, got "
                        f"{type(occ_samples).__name__}")
    if occ_samples.dtype != np.uint8 or occ_samples.ndim != 5 or min(occ_samples.shape) == 0:
        raise DataError(f"sampled occupancy: occ_samples must be (K, S, X, Y, Z) uint8 "
                        f"with K, S >= 1, got {occ_samples.shape} {occ_samples.dtype}")
    k, s = occ_samples.shape[:2]
    frames = np.ascontiguousarray(occ_samples.reshape(k * s, *occ_samples.shape[2:]))
    obstacle, _ = bev_masks(frames, config)  # (K*S, X, Y) bool
    return obstacle.reshape(k, s, *obstacle.shape[1:])


def occupancy_probability(occ_samples: np.ndarray,
                          config: CostMapConfig | None = None) -> np.ndarray:  # fmt: skip
    """Obstacle probability (S, X, Y) float32 in [0, 1] of sampled futures.

    occ_samples: (K, S, X, Y, Z) uint8 class ids, K samples of S forecast steps, each
        step in its own ego frame (one window of ``SampledForecast.occ``).
    config: class grouping and height band (default :class:`CostMapConfig`()).

    Returns, for each step and cell of the source grid (the ego frame of that step, not
    yet warped into the planning frame), the number of samples whose column is an
    obstacle divided by K (:func:`sample_obstacle_masks`).
    """
    masks = sample_obstacle_masks(occ_samples, config)
    counts = masks.sum(axis=0, dtype=np.int64)
    return (counts / masks.shape[0]).astype(np.float32)  # (S, X, Y)
