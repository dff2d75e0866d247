"""Risk-aware cost maps from K sampled futures (the rule and why:
docs/costmap.md, "Risk-aware cost maps").

The MPC reads one signed distance field ``f`` per step and uses it twice: the hard
constraint ``f >= r_hard`` (disc radius + safety margin, with slack) and the soft cost
``w max(0, r_soft - f)^2`` (disc radius + clearance buffer). From K sampled futures,
each warped into the planning frame along its own plan, this module builds the
occupancy probability ``p`` of every cell (the share of the samples, or the calibrated
probability of :mod:`occplan.costmap.calibration`) and the field that makes both
terms mean what ``p`` says:

* **hard part**: the cells with ``p >= threshold`` (the high-probability obstacles,
  the ``obstacle`` mask of the result); their SDF ``d_H`` carries the hard constraint
  as in the argmax maps;
* **soft part**: the expected soft-clearance penalty ``E`` of the obstacle set
  ``{p >= u}`` with u uniform on [0, 1] (the layer-cake sum over the distinct
  probability levels ``tau_1 < ... < tau_J`` of the frame:
  ``E = sum_j (tau_j - tau_(j-1)) max(0, r_soft - d_j)^2``, ``d_j`` the SDF of
  ``{p >= tau_j}``). With the share of K samples whose obstacles nest this is the
  samples' mean penalty; a level whose set is the whole frame adds the same cost
  everywhere, which moves no plan, and is left out. ``E`` becomes the field
  ``g = r_soft - sqrt(E)`` (``+sdf_clip`` where E = 0): the MPC's soft cost of ``g``
  is then exactly ``w E``. ``g`` is floored at ``r_hard + HARD_FLOOR`` so that
  low-probability obstacles never reach the hard constraint; their soft penalty is
  therefore capped at ``w (r_soft - r_hard - HARD_FLOOR)^2`` per disc and second;
* ``f = min(d_H, g)``.

A cell of probability 1 (occupied in every sample, or calibrated to 1) is in the hard
part and, when ``p`` is 0 / 1 (identical samples), ``f`` is the argmax path's SDF
exactly (``g >= d_H`` wherever ``d_H < r_soft``), so it costs what the argmax path
charges. The drivable mask is the majority of the samples.
"""

from __future__ import annotations

import numpy as np

from occplan.costmap.build import _validate_occ, _validate_poses, padded_bev_codes, warp_bev
from occplan.costmap.calibration import CalibrationMap, calibrated_probability
from occplan.costmap.config import CostMapConfig
from occplan.costmap.distance import grid_gradient, signed_distance
from occplan.costmap.maps import CostMaps, _map_times
from occplan.errors import DataError

HARD_FLOOR = 0.01
"""[m] the soft part's field stays this far above the hard radius (no low-probability
obstacle activates the hard constraint, not even at the solver's tolerance)."""


def sample_masks(occ: np.ndarray, poses: np.ndarray, config: CostMapConfig,
                 obstacle_keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle and drivable masks (K, M, H, W) bool in the planning frame of K samples of
    M frames ``occ`` (K, M, X, Y, Z) uint8 placed by ``poses`` (K, M, 4, 4) T_plan_ego;
    obstacles cut to ``obstacle_keep`` (M, H, W) bool (the forecast gate) if given."""
    if not isinstance(occ, np.ndarray) or occ.ndim != 5:
        raise DataError(f"risk cost maps: occ must be (K, M, X, Y, Z) uint8, got "
                        f"{getattr(occ, 'shape', type(occ).__name__)}")  # fmt: skip
    k, m = occ.shape[:2]
    flat = _validate_occ(np.ascontiguousarray(occ.reshape(k * m, *occ.shape[2:])))
    poses = _validate_poses(np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4), k * m) \
        if np.size(poses) == k * m * 16 else None  # fmt: skip
    if poses is None:
        raise DataError(f"risk cost maps: poses must be ({k}, {m}, 4, 4), got "
                        f"{np.shape(poses)}")  # fmt: skip
    obstacle, drivable = warp_bev(padded_bev_codes(flat, config), poses, config)
    h, w = config.shape
    obstacle, drivable = obstacle.reshape(k, m, h, w), drivable.reshape(k, m, h, w)
    if obstacle_keep is not None:
        keep = np.asarray(obstacle_keep)
        if keep.dtype != np.bool_ or keep.shape != (m, h, w):
            raise DataError(f"risk cost maps: obstacle_keep must be {(m, h, w)} bool, got "
                            f"{keep.dtype} {keep.shape}")  # fmt: skip
        obstacle &= keep[None]
    return obstacle, drivable


def risk_field(obstacle: np.ndarray, threshold: float, r_hard: float, r_soft: float,
               resolution: float, sdf_clip: float,
               prob: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(hard mask (M, H, W) bool, field f (M, H, W) float32 [m]) of sample obstacle masks
    (K, M, H, W) bool (module docstring); radii [m] as the MPC's, r_hard < r_soft.
    ``prob``: (M, H, W) occupancy probability in [0, 1] (None: the share of samples)."""
    if not 0 < threshold <= 1:
        raise DataError(f"risk cost maps: threshold must be in (0, 1], got {threshold}")
    if not 0 < r_hard < r_soft <= sdf_clip:
        raise DataError(f"risk cost maps: need 0 < r_hard ({r_hard}) < r_soft ({r_soft}) <= "
                        f"sdf_clip ({sdf_clip}) [m]")  # fmt: skip
    m = obstacle.shape[1]
    prob = obstacle.mean(axis=0) if prob is None else np.asarray(prob, dtype=np.float64)
    if prob.shape != obstacle.shape[1:] or not np.all((prob >= 0) & (prob <= 1)):
        raise DataError(f"risk cost maps: prob must be {obstacle.shape[1:]} in [0, 1], got "
                        f"{prob.shape}")  # fmt: skip
    hard = prob >= threshold - 1e-9
    d_hard = signed_distance(hard, resolution, sdf_clip)  # (M, H, W) float32
    expected = np.zeros(prob.shape, dtype=np.float64)  # (M, H, W) [m^2]
    below = 0.0
    for tau in np.unique(prob[prob > 0]):  # the layer cake of {p >= tau}
        level = prob >= tau
        some = level.reshape(m, -1).any(axis=1) & ~level.reshape(m, -1).all(axis=1)
        if np.any(some):  # frames whose level set is empty or everything add nothing
            d = signed_distance(level[some], resolution, sdf_clip).astype(np.float64)
            short = np.maximum(0.0, r_soft - d)
            expected[some] += (tau - below) * short * short
        below = tau
    g = np.where(expected > 0, r_soft - np.sqrt(expected), sdf_clip)
    g = np.maximum(g, r_hard + HARD_FLOOR).astype(np.float32)
    return hard, np.minimum(d_hard, g)


def build_risk_costmaps(occ: np.ndarray, poses: np.ndarray, config: CostMapConfig,
                        times: np.ndarray, threshold: float, r_hard: float, r_soft: float,
                        obstacle_keep: np.ndarray | None = None,
                        calibration: CalibrationMap | None = None) -> CostMaps:  # fmt: skip
    """Risk-aware :class:`CostMaps` of K sampled futures (module docstring).

    occ: (K, M, X, Y, Z) uint8, sample k's M frames (the observed current frame as frame 0
        of every sample, then the forecast steps), each in its own ego frame.
    poses: (K, M, 4, 4) T_plan_ego of each sample's frames (its own plan's poses).
    times: (M,) [s] of the frames; threshold in (0, 1]; r_hard / r_soft [m]: the MPC's
        hard and soft clearance radii (disc radius + safety margin / clearance buffer).
    obstacle_keep: (M, H, W) bool, the forecast gate (None: keep all).
    calibration: the occupancy probability's map for these K samples (frame m is forecast
        step m; None: the share of the samples).

    ``obstacle`` holds the hard part (probability >= threshold); ``sdf`` the field f.
    """
    obstacle, drivable = sample_masks(occ, poses, config, obstacle_keep)
    times = _map_times(times, "build_risk_costmaps: times", obstacle.shape[1])
    prob = None
    if calibration is not None:
        prob = calibrated_probability(obstacle, np.arange(obstacle.shape[1]), calibration)
    hard, field = risk_field(obstacle, threshold, r_hard, r_soft, config.resolution,
                             config.sdf_clip, prob)  # fmt: skip
    k = drivable.shape[0]
    drive = 2 * drivable.sum(axis=0) >= k  # (M, H, W) majority of the samples
    offroad = signed_distance(drive, config.resolution, config.sdf_clip)
    return CostMaps(times=times, obstacle=hard, drivable=drive, sdf=field,
                    grad=grid_gradient(field, config.resolution),
                    origin=tuple(float(v) for v in config.origin),
                    resolution=float(config.resolution), time_rule=config.time_rule,
                    sdf_clip=float(config.sdf_clip), offroad_dist=offroad,
                    offroad_grad=grid_gradient(offroad, config.resolution))  # fmt: skip


__all__ = ["HARD_FLOOR", "build_risk_costmaps", "risk_field", "sample_masks"]
