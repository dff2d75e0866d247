"""occplan's quality metrics: footprint vs shapely, kinematics on analytic paths, limits,
progress, streaming / merging, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from occplan.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from occplan.errors import DataError
from occplan.metrics import quality as Q

ORIGIN, RES, GRID = (-40.0, -40.0), 0.4, (200, 200)
MOUNT = 0.943713  # lidar origin ahead of the rear axle [m] (nuScenes LIDAR_TOP)


def lidar_from_rear(rear_xy, heading):
    """Lidar-frame waypoints of a rear-axle path (ego frame) with heading [rad]."""
    lid = rear_xy + MOUNT * np.stack([np.cos(heading), np.sin(heading)], -1)
    return np.stack([-lid[:, 1], lid[:, 0] - MOUNT], -1)  # ego -> lidar (x right, y forward)


def straight(speed, accel=0.0):
    t = 0.5 * np.arange(1, 7)
    x = speed * t + 0.5 * accel * t**2
    return lidar_from_rear(np.stack([x, 0 * x], -1), np.zeros(6))


def history(speed):
    hp = np.tile(np.eye(4), (5, 1, 1))
    hp[:, 0, 3] = -speed * 0.5 * np.arange(4, -1, -1)
    return hp


def masks(obstacle_cells=(), drivable=True):
    obs = np.zeros((6, *GRID), bool)
    for k, i, j in obstacle_cells:
        obs[k, i, j] = True
    return obs, np.full((6, *GRID), drivable, bool)


def test_footprint_cells_match_shapely_point_in_rectangle():
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = rng.uniform(-5, 5, 2)
        h = rng.uniform(-np.pi, np.pi)
        ii, jj, off = Q.footprint_cells(c, h, EGO_LENGTH, EGO_WIDTH, ORIGIN, RES, GRID)
        ux, uy = np.cos(h), np.sin(h)
        hl, hw = EGO_LENGTH / 2, EGO_WIDTH / 2
        rect = Polygon([(c[0] + a * hl * ux - b * hw * uy, c[1] + a * hl * uy + b * hw * ux)
                        for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))])  # fmt: skip
        want = {(i, j) for i in range(80, 120) for j in range(80, 120)
                if rect.covers(Point(ORIGIN[0] + (i + 0.5) * RES, ORIGIN[1] + (j + 0.5) * RES))}
        assert set(zip(ii.tolist(), jj.tolist(), strict=True)) == want and off == 0
        assert abs(len(want) * RES**2 - EGO_LENGTH * EGO_WIDTH) < 2.5  # area check


def test_footprint_off_grid_cells_are_counted_not_judged():
    ii, jj, off = Q.footprint_cells(np.array([39.9, 0.0]), 0.0, EGO_LENGTH, EGO_WIDTH,
                                    ORIGIN, RES, GRID)  # fmt: skip
    assert off > 0 and (ii < 200).all() and ii.size > 0


def test_straight_constant_speed_is_feasible_comfortable_and_on_route():
    traj = straight(8.0)
    obs, drv = masks()
    m = Q.quality_metrics(traj, traj, np.ones(6), obs, drv, ORIGIN, RES, history_poses=history(8.0))
    assert m.feasible and m.comfortable
    np.testing.assert_allclose(m.kinematics.speed, 8.0, atol=1e-9)
    np.testing.assert_allclose(m.kinematics.lon_accel, 0.0, atol=1e-9)
    assert m.progress_ratio == pytest.approx(1.0)
    assert (m.collision == 0).all() and (m.offroad_share == 0).all()


def test_footprint_collision_is_heading_aware_and_placed_from_the_rear_axle():
    traj = straight(8.0)  # rear axle at x = 4k m after step k
    # footprint centre of step 2 (index 1): 8 + 1.385 m; front edge at 9.385 + 2.042
    front = 8.0 + EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2
    i_in = int((front - 0.25 - ORIGIN[0]) / RES)  # centre 0.05..0.45 m behind the front edge
    i_out = int((front + 0.25 - ORIGIN[0]) / RES)
    for i, hit in ((i_in, True), (i_out, False)):
        obs, drv = masks([(1, i, 100)])
        m = Q.quality_metrics(traj, traj, np.ones(6), obs, drv, ORIGIN, RES)
        assert bool(m.collision[1]) is hit and np.nansum(m.collision) == int(hit)
    # the cell centred (8.2, 2.2) m at step 2: outside the footprint at heading 0 (|y| <= 0.925),
    # inside when the plan says the car is turned by 90 deg there (x 8 +- 0.925, y -0.66..3.43)
    j_left = int((2.0 - ORIGIN[1]) / RES)
    i_mid = int((8.0 - ORIGIN[0]) / RES)
    obs, drv = masks([(1, i_mid, j_left)])
    assert Q.quality_metrics(traj, traj, np.ones(6), obs, drv, ORIGIN, RES).collision[1] == 0
    heading = np.array([0.0, np.pi / 2, 0, 0, 0, 0])
    # keep the rear axle where it was: lidar points follow the given heading
    rear = np.stack([4.0 * np.arange(1, 7), np.zeros(6)], -1)
    turned = lidar_from_rear(rear, heading)
    m = Q.quality_metrics(turned, traj, np.ones(6), obs, drv, ORIGIN, RES, heading_ego=heading)
    assert m.collision[1] == 1


def test_offroad_share_matches_cell_count():
    traj = straight(8.0)
    obs, drv = masks()
    drv[:, :, 100:] = False  # y >= 0 (left half) is not drivable
    m = Q.quality_metrics(traj, traj, np.ones(6), obs, drv, ORIGIN, RES)
    c = np.array([4.0 + EGO_REAR_AXLE_TO_CENTER, 0.0])
    ii, jj, _ = Q.footprint_cells(c, 0.0, EGO_LENGTH, EGO_WIDTH, ORIGIN, RES, GRID)
    assert m.offroad_share[0] == pytest.approx(np.mean(jj >= 100))
    assert 0.3 < m.offroad_share[0] < 0.7


def test_circle_steer_matches_bicycle_geometry():
    radius, v = 20.0, 6.0
    s = v * 0.5 * np.arange(-4, 7)  # history and plan on one circle
    th = s / radius
    rear = np.stack([radius * np.sin(th), radius * (1 - np.cos(th))], -1)
    hp = np.tile(np.eye(4), (5, 1, 1))
    hp[:, 0, 3], hp[:, 1, 3] = rear[:5, 0], rear[:5, 1]
    hp[:, 0, 0] = hp[:, 1, 1] = np.cos(th[:5])
    hp[:, 1, 0], hp[:, 0, 1] = np.sin(th[:5]), -np.sin(th[:5])
    traj = lidar_from_rear(rear[5:], th[5:])
    m = Q.quality_metrics(traj, traj, np.ones(6), history_poses=hp, heading_ego=th[5:])
    k = m.kinematics
    judged = k.judged()
    np.testing.assert_allclose(k.yaw_rate[judged], v / radius, rtol=1e-6)
    np.testing.assert_allclose(k.speed[judged], v, rtol=0.01)
    np.testing.assert_allclose(k.steer[judged], np.arctan(2.588 / radius), rtol=0.01)
    np.testing.assert_allclose(k.lat_accel[judged], v**2 / radius, rtol=0.01)
    assert m.feasible and m.comfortable
    # heading estimated from the lidar-point path instead of given: within the lidar
    # mounting bias atan(0.94 / 20) = 2.7 deg (+ discretisation) of the truth
    est = Q.quality_metrics(traj, traj, np.ones(6), history_poses=hp)
    err = est.kinematics.heading[judged] - th[4:-1]  # judged: now .. the last waypoint but one
    assert np.abs(err).max() < np.radians(4.0)
    assert est.feasible and est.comfortable


def test_hard_braking_is_infeasible_and_uncomfortable():
    traj = straight(15.0, accel=-7.0)  # stops inside 3 s: clip at the stop
    traj[:, 1] = np.maximum.accumulate(traj[:, 1])
    m = Q.quality_metrics(traj, traj, np.ones(6), history_poses=history(15.0))
    assert not m.feasible and m.feasibility["accel"] > 0
    assert not m.comfortable and m.comfort["lon_accel"] > 0
    mild = Q.quality_metrics(straight(10.0, -1.0), traj, np.ones(6), history_poses=history(10.0))
    assert mild.feasible and mild.comfortable


def test_first_segment_judged_against_history_speed():
    plan = straight(10.0)  # 10 m/s plan
    slow = Q.quality_metrics(plan, plan, np.ones(6), history_poses=history(2.0))
    same = Q.quality_metrics(plan, plan, np.ones(6), history_poses=history(10.0))
    assert same.feasible and not slow.feasible  # 2 -> 10 m/s at once is not drivable


def test_progress_ratio():
    gt = straight(8.0)
    half = straight(4.0)
    assert Q.progress_ratio(half, gt, np.ones(6), 1.0) == pytest.approx(0.5, abs=1e-9)
    assert np.isnan(Q.progress_ratio(half, np.zeros((6, 2)), np.ones(6), 1.0))
    mask = np.array([1, 1, 1, 0, 0, 0.0])  # only the valid GT prefix forms the route
    assert Q.progress_ratio(gt, gt, mask, 1.0) == pytest.approx(1.0)


def test_accumulator_summary_merge_and_sample_duck_typing():
    traj = straight(8.0)
    obs, drv = masks([(1, 125, 100)])

    class Sample:
        gt_traj, gt_traj_mask, history_poses, lidar2ego = traj, np.ones(6), history(8.0), None

    class Maps:
        obstacle, drivable, origin, resolution = obs, drv, ORIGIN, RES

    one, a, b = Q.QualityAccumulator(), Q.QualityAccumulator(), Q.QualityAccumulator()
    for acc in (one, a):
        acc.add_sample(traj, Sample, Maps)
    for acc in (one, b):
        acc.add_sample(straight(15.0, accel=-7.0), Sample, None)  # no maps: footprint not judged
    a.merge(b)
    sa, so = a.summary(), one.summary()
    assert sa.keys() == so.keys()
    assert all(np.isclose(sa[k], so[k], equal_nan=True) for k in sa)
    assert a.counts() == one.counts() and a.counts()["quality.num_without_maps"] == 1
    assert sa["quality.feasible_rate"] == 50.0
    assert sa["quality.col_footprint_at_t.1s"] == 100.0  # 1 of 1 judged plans at step 2
    assert sa["quality.col_footprint_avg_up_to_t.1s"] == 50.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"traj_lidar": np.full((6, 2), np.nan)}, "traj_lidar"),
        ({"gt_traj_mask": np.ones(5)}, "gt_traj_mask"),
        ({"heading_ego": np.zeros(5)}, "heading_ego"),
        ({"obstacle": np.zeros((6, 4, 4), bool), "drivable": np.zeros((6, 4, 5), bool)},
         "drivable"),  # fmt: skip
        ({"obstacle": np.zeros((5, 4, 4), bool), "drivable": np.zeros((5, 4, 4), bool)},
         "obstacle"),  # fmt: skip
        ({"history_poses": np.zeros((5, 3, 3))}, "history_poses"),
    ],
)
def test_bad_input(kwargs, match):
    args = {"traj_lidar": straight(5.0), "gt_traj": straight(5.0), "gt_traj_mask": np.ones(6),
            "origin": ORIGIN, "resolution": RES} | kwargs  # fmt: skip
    with pytest.raises(DataError, match=match):
        Q.quality_metrics(**args)


@pytest.mark.parametrize(("radius", "v"), [(20.0, 6.0), (6.0, 1.5), (-8.0, 3.0)])
def test_tractrix_heading_recovers_the_bicycle_heading(radius, v):
    """The rear axle trailing the lidar point gives the true heading of a car on a circle
    (the direction of the lidar point's path is off by its sideslip atan(0.94 / R))."""
    s = v * 0.5 * np.arange(-4, 7)  # history and plan on one circle
    th = s / radius
    rear = np.stack([radius * np.sin(th), radius * (1 - np.cos(th))], -1)
    lid = rear + MOUNT * np.stack([np.cos(th), np.sin(th)], -1)
    est = Q.tractrix_heading(lid[4:], np.array([MOUNT, 0.0]), 0.0, lead_in=lid[:4])
    np.testing.assert_allclose(est, th[4:], atol=np.radians(0.5))


def test_a_stop_whose_last_step_is_centimetres_is_feasible():
    """Regression (split 1234, window 52): the GT brakes to a stop, its last step is 2 cm;
    the path direction of that step read as a half turn (steering 3.3 x the limit)."""
    steps = np.array([1.262, 0.932, 0.629, 0.369, 0.162, 0.021])
    traj = np.stack([np.zeros(6), np.cumsum(steps)], -1)
    hp = history(0.0)
    hp[:, 0, 3] = -np.cumsum([0.0, 1.6, 1.923, 2.217, 2.473])[::-1]
    m = Q.quality_metrics(traj, traj, np.ones(6), history_poses=hp)
    assert m.feasible, m.feasibility
    np.testing.assert_allclose(m.kinematics.heading, 0.0, atol=1e-12)
