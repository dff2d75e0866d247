"""Chaining per-step ego displacements into waypoints (occplan.geometry.chain_displacements)."""

from __future__ import annotations

import numpy as np
import pytest

from occplan.constants import LIDAR2EGO_TRANSLATION
from occplan.geometry import (
    ARC_MAX_TURN,
    chain_displacements,
    invert_se3,
    lidar2ego_matrix,
    protocol_trajectory_rule,
    se2,
    step_heading_change,
)


def arc_poses(chords: np.ndarray, turns: np.ndarray) -> np.ndarray:
    """(S+1, 4, 4) ego poses in frame 0: the rear axle drives arc k with chord chords[k]
    [m] and heading change turns[k] [rad] (a straight step when the turn is 0)."""
    poses = [np.eye(4)]
    for c, dpsi in zip(chords, turns, strict=True):
        step = np.eye(4)  # chord leaves at dpsi / 2 from the heading
        step[:2, :2] = se2(0.0, 0.0, dpsi)[:2, :2]
        step[:2, 3] = c * np.array([np.cos(dpsi / 2), np.sin(dpsi / 2)])
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def lidar_motion(ego_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Into-frame displacements (S, 2) of the lidar origin, each in its own lidar frame,
    and its waypoints (S, 2) in the lidar frame of pose 0, from the full 3D transforms."""
    lid = ego_poses @ lidar2ego_matrix()  # T_0 <- lidar_k
    to_first = invert_se3(lid[0])
    origins = np.einsum("ij,kj->ki", to_first, lid[:, :, 3])[:, :2]  # lidar frame of 0
    # the previous origin seen from frame k is -disp_k
    disp = [-(invert_se3(lid[k]) @ lid[k - 1])[:2, 3] for k in range(1, len(lid))]
    return np.array(disp), origins[1:]


@pytest.mark.parametrize("chords, turns", [
    ([4.0] * 6, [0.1] * 6),  # left turn at 8 m/s
    ([4.0] * 6, [-0.1] * 6),  # right turn
    ([6.0, 6.0, 5.0, 4.0, 3.0, 3.0], [0.0, 0.05, 0.15, 0.2, 0.1, 0.0]),  # into and out of a bend
    ([1.0] * 6, [0.2] * 6),  # slower than 2 x the lidar offset per step (chord < 1.89 m)
])  # fmt: skip
def test_arc_rule_is_exact_on_piecewise_arcs(chords, turns):
    disp, waypoints = lidar_motion(arc_poses(np.array(chords), np.array(turns)))
    np.testing.assert_allclose(step_heading_change(disp, sigma=0.0), turns, atol=1e-9)
    np.testing.assert_allclose(chain_displacements(disp, "arc", sigma=0.0), waypoints, atol=1e-9)
    # the reference's sum is off by metres in a turn; the regularised default is close
    err_sum = np.abs(chain_displacements(disp, "sum") - waypoints).max()
    err_arc = np.abs(chain_displacements(disp) - waypoints).max()
    assert err_sum > 0.5 and err_arc < 0.5 * err_sum


def test_straight_motion_is_the_same_under_both_rules():
    disp = np.tile([0.0, 3.0], (6, 1))
    for rule in ("arc", "sum"):
        np.testing.assert_allclose(chain_displacements(disp, rule)[:, 1], 3.0 * np.arange(1, 7))
        np.testing.assert_allclose(chain_displacements(disp, rule)[:, 0], 0.0, atol=1e-12)
    batch = np.random.default_rng(0).normal(0, 2, (3, 4, 6, 2))
    np.testing.assert_allclose(chain_displacements(batch, "sum"), np.cumsum(batch, axis=-2))
    np.testing.assert_allclose(chain_displacements(batch)[1, 2], chain_displacements(batch[1, 2]))


def test_turn_estimate_is_bounded_and_zero_where_unobservable():
    a = LIDAR2EGO_TRANSLATION[0]
    # chord 2a straight ahead: the same displacement for any turn, so no turn is read
    assert step_heading_change(np.array([0.0, 2 * a])) == 0.0
    wild = np.random.default_rng(1).normal(0, 5, (100, 2))
    assert np.all(np.abs(step_heading_change(wild)) <= ARC_MAX_TURN)
    assert np.all(np.isfinite(chain_displacements(np.zeros((6, 2)))))


def test_bad_rule_and_shape_fail_clearly():
    with pytest.raises(ValueError, match="rule"):
        chain_displacements(np.zeros((6, 2)), "rotate")
    with pytest.raises(ValueError, match=r"\(\.\.\., S, 2\)"):
        chain_displacements(np.zeros((6, 3)))
    assert protocol_trajectory_rule("occworld") == "sum"
    assert protocol_trajectory_rule("clean") == "arc"


def test_arc_rule_follows_the_synthetic_data_turns(synthetic_data):
    """The clean ego inputs of the six future frames (the world model's targets), chained,
    land near the info pickle's GT trajectory (``gt_ego_fut_trajs``, summed in frame t);
    the reference's sum does not, wherever the ego turns (the generator's lane change has
    curvature varying within a step, so the arc rule is close, not exact)."""
    from occplan.data.formats import load_infos
    from worldmodel.train.worldmodel_stage import clean_ego_inputs

    err = {"arc": [], "sum": []}
    for samples in load_infos(synthetic_data.infos_path).values():
        disp = clean_ego_inputs(samples)
        for t in range(len(samples) - 6):
            gt = np.cumsum(np.asarray(samples[t]["gt_ego_fut_trajs"], np.float64), axis=0)
            for rule in err:
                err[rule].append(np.abs(chain_displacements(disp[t + 1:t + 7], rule) - gt).max())
    arc, summed = np.array(err["arc"]), np.array(err["sum"])
    turning = summed > 0.5  # [m] windows where the rules differ (the lane-change scene)
    assert turning.sum() >= 3
    assert arc[turning].mean() < 0.4 * summed[turning].mean()
    np.testing.assert_allclose(arc[~turning], summed[~turning], atol=0.2)
