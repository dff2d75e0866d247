"""Vehicle model, footprint, limits and the frame conversions of controllers/."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers import (
    VehicleLimits,
    VehicleState,
    estimate_initial_state,
    footprint_discs,
    lidar_waypoints_to_rear_axle,
    limit_violation,
    rear_axle_to_lidar_waypoints,
    saturate_controls,
    simulate,
)
from controllers.reference import interpolate_reference, path_headings, waypoint_times
from controllers.vehicle import (
    Footprint,
    bicycle_step,
    bicycle_step_casadi,
    bicycle_step_jacobians,
)
from occplan.constants import (
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    LIDAR2EGO_TRANSLATION,
    METRIC_EGO_BOX_OFFSET,
)
from occplan.errors import ConfigError, DataError
from occplan.geometry import lidar2ego_matrix, transform_points

LIM = VehicleLimits()


def _continuous(state, control, L):
    x, y, yaw, v, s = state
    return np.array([v * math.cos(yaw), v * math.sin(yaw), v * math.tan(s) / L, control[0],
                     control[1]])  # fmt: skip


def _rk4(state, control, dt, L, sub=200):
    h = dt / sub
    x = np.array(state, dtype=float)
    for _ in range(sub):
        k1 = _continuous(x, control, L)
        k2 = _continuous(x + 0.5 * h * k1, control, L)
        k3 = _continuous(x + 0.5 * h * k2, control, L)
        k4 = _continuous(x + h * k3, control, L)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("num_discs", [3, 4, 6])
def test_discs_cover_the_box(num_discs):
    fp = footprint_discs(VehicleLimits(num_discs=num_discs))
    # dense sample of the box (rear-axle body frame), boundary included
    xs = np.linspace(EGO_REAR_AXLE_TO_CENTER - EGO_LENGTH / 2, EGO_REAR_AXLE_TO_CENTER
                     + EGO_LENGTH / 2, 201)  # fmt: skip
    ys = np.linspace(-EGO_WIDTH / 2, EGO_WIDTH / 2, 101)
    px, py = np.meshgrid(xs, ys, indexing="ij")
    d = np.hypot(px[..., None] - fp.offsets, py[..., None])  # (X, Y, D)
    assert np.all(d.min(-1) <= fp.radius + 1e-9)
    # the box corners lie on a circle: the radius cannot shrink
    assert math.isclose(fp.radius, math.hypot(EGO_LENGTH / (2 * num_discs), EGO_WIDTH / 2))
    assert fp.offsets.shape == (num_discs,)
    assert math.isclose(fp.offsets.mean(), EGO_REAR_AXLE_TO_CENTER)


@pytest.mark.parametrize("yaw", [0.0, 0.4, -0.9, 1.6])
def test_protocol_discs_cover_the_published_box(yaw):
    """The extra discs of ``protocol_box`` cover the published metric's ego box: axis-aligned
    in the current lidar frame, centred 0.5 m ahead (lidar +y) of the lidar waypoint."""
    fp = footprint_discs(LIM, protocol_box=True)
    d = LIM.num_discs
    assert fp.offsets.shape == (2 * d,) and fp.soft.tolist() == [1.0] * d + [0.0] * d
    np.testing.assert_array_equal(fp.offsets[:d], footprint_discs(LIM).offsets)
    pose = np.array([[3.0, -1.0, yaw]])  # rear axle, ego frame
    wp = rear_axle_to_lidar_waypoints(pose)[0]  # lidar frame (x right, y forward)
    u = np.linspace(-EGO_WIDTH / 2, EGO_WIDTH / 2, 41)
    v = np.linspace(-EGO_LENGTH / 2, EGO_LENGTH / 2, 81) + METRIC_EGO_BOX_OFFSET
    pu, pv = np.meshgrid(u, v, indexing="ij")
    pts = np.stack([wp[0] + pu.ravel(), wp[1] + pv.ravel(), np.zeros(pu.size)], -1)
    ego = transform_points(lidar2ego_matrix(), pts)[:, :2]
    centres = fp.centers(pose)[0]  # (2D, 2)
    dist = np.linalg.norm(ego[:, None] - centres[None, d:], axis=-1)
    assert dist.min(axis=1).max() <= fp.radius + 1e-6
    # and the car's own discs turn with it: at a yaw they do not cover that box
    own = np.linalg.norm(ego[:, None] - centres[None, :d], axis=-1).min(axis=1).max()
    assert own > fp.radius + 0.1 if abs(yaw) > 0.3 else own <= fp.radius + 0.1


@pytest.mark.parametrize("yaw", [0.0, 0.3, -0.7])
def test_protocol_margin_puts_every_published_cell_inside_the_hard_clearance(yaw):
    """The published metric tests its box as the 0.5 m raster cells at ``trunc(x / 0.5 + j)``
    (occplan.metrics.planning.ego_cells_px), up to 0.58 m left of the box (planning +y).
    With a second row 0.35 m to the left every corner of every such cell lies within 3 cm
    of the discs' hard clearance radius (radius + the planner's 0.4 m safety margin; the
    worst is a rear-left corner), so an obstacle the cost maps show in a tested cell
    violates the constraint; with one row (margin 0) corners lie 0.29 m and more beyond."""
    from occplan.metrics.planning import ego_box_cells, ego_cells_px

    safety = 0.4
    rng = np.random.default_rng(0)
    wps = np.column_stack([rng.uniform(-3.0, 3.0, 300), rng.uniform(2.0, 45.0, 300)])  # lidar
    v, u = ego_cells_px(wps, ego_box_cells())  # (T, M) pixel rows / columns
    corners = np.array([[0, 0], [0, 1], [1, 0], [1, 1]]) * 0.5
    lat = (-50.0 + 0.5 * u)[..., None] + corners[:, 0]  # (T, M, 4) lidar x of the corners
    fwd = (50.0 - 0.5 * v)[..., None] - corners[:, 1]  # lidar y
    heading = np.stack([np.cos(yaw), np.sin(yaw)])
    rear = np.column_stack([wps[:, 1], -wps[:, 0]]) - LIDAR2EGO_TRANSLATION[0] * heading
    states = np.column_stack([rear, np.full(len(wps), yaw)])
    worst = {}
    for margin in (0.0, 0.35):
        fp = footprint_discs(LIM, protocol_box=True, protocol_margin=margin)
        c = fp.centers(states)[:, fp.soft == 0]  # (T, D', 2) planning frame
        d = np.hypot(fwd[..., None] - c[:, None, None, :, 0],
                     -lat[..., None] - c[:, None, None, :, 1])  # fmt: skip
        worst[margin] = d.min(axis=-1).max()
    assert worst[0.35] <= footprint_discs(LIM).radius + safety + 0.03
    assert worst[0.0] > footprint_discs(LIM).radius + safety + 0.25


def test_protocol_margin_rows_and_bounds():
    d = LIM.num_discs
    one = footprint_discs(LIM, protocol_box=True)
    np.testing.assert_array_equal(footprint_discs(LIM, protocol_box=True,
                                                  protocol_margin=0.0).shifts, one.shifts)
    two = footprint_discs(LIM, protocol_box=True, protocol_margin=0.35)
    assert two.offsets.shape == (3 * d,) and two.soft.tolist() == [1.0] * d + [0.0] * 2 * d
    np.testing.assert_array_equal(two.shifts[d:2 * d, 0], one.shifts[d:, 0])
    assert two.shifts[d:2 * d, 1].tolist() == [0.0] * d  # the box itself
    assert two.shifts[2 * d:, 1].tolist() == [0.35] * d  # and shifted left (+y)
    for bad in (-0.1, EGO_WIDTH / 2, math.nan):
        with pytest.raises(ConfigError, match="protocol_margin"):
            footprint_discs(LIM, protocol_box=True, protocol_margin=bad)
    from controllers import MPCConfig

    with pytest.raises(ConfigError, match="protocol_margin"):
        MPCConfig(protocol_margin=-0.5)


def test_footprint_rejects_bad_discs():
    with pytest.raises(ConfigError, match="shifts"):
        Footprint(offsets=np.zeros(3), radius=1.0, shifts=np.zeros((2, 2)))
    with pytest.raises(ConfigError, match="soft 0 or 1"):
        Footprint(offsets=np.zeros(3), radius=1.0, soft=np.array([1.0, 0.5, 1.0]))
    with pytest.raises(ConfigError, match="finite"):
        Footprint(offsets=np.array([0.0, np.nan, 1.0]), radius=1.0)


def test_too_few_discs_rejected():
    with pytest.raises(ConfigError, match="num_discs"):
        VehicleLimits(num_discs=2)


def test_step_matches_fine_integration():
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.uniform(0, 20)
        s_max = min(0.45, math.atan(6.0 * LIM.wheelbase / max(v, 1e-3) ** 2))  # |lat acc| <= 6
        state = np.array([*rng.normal(size=2), rng.uniform(-3, 3), v, rng.uniform(-s_max, s_max)])
        control = np.array([rng.uniform(-6, 2.5), rng.uniform(-0.5, 0.5)])
        err = [
            np.abs(bicycle_step(state, control, dt, LIM.wheelbase)
                   - _rk4(state, control, dt, LIM.wheelbase)).max()
            for dt in (0.1, 0.05)
        ]  # fmt: skip
        # second-order scheme: local error O(dt^3), under 1 cm at 0.1 s; halving dt gives ~1/8
        assert err[0] < 1e-2
        assert err[1] < err[0] / 6 + 1e-9


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(1)
    states = np.column_stack([rng.normal(size=(8, 2)) * 5, rng.uniform(-3, 3, 8),
                              rng.uniform(0, 20, 8), rng.uniform(-0.5, 0.5, 8)])  # fmt: skip
    controls = np.column_stack([rng.uniform(-6, 2.5, 8), rng.uniform(-0.6, 0.6, 8)])
    nxt, A, B = bicycle_step_jacobians(states, controls, 0.1, LIM.wheelbase)
    np.testing.assert_allclose(nxt, bicycle_step(states, controls, 0.1, LIM.wheelbase))
    eps = 1e-6
    for j in range(5):
        e = np.zeros(5)
        e[j] = eps
        fd = (bicycle_step(states + e, controls, 0.1, LIM.wheelbase)
              - bicycle_step(states - e, controls, 0.1, LIM.wheelbase)) / (2 * eps)  # fmt: skip
        np.testing.assert_allclose(A[:, :, j], fd, atol=1e-7)
    for j in range(2):
        e = np.zeros(2)
        e[j] = eps
        fd = (bicycle_step(states, controls + e, 0.1, LIM.wheelbase)
              - bicycle_step(states, controls - e, 0.1, LIM.wheelbase)) / (2 * eps)  # fmt: skip
        np.testing.assert_allclose(B[:, :, j], fd, atol=1e-7)


def test_casadi_step_is_the_numpy_step():
    import casadi as ca

    xs, us = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    f = ca.Function("f", [xs, us], [bicycle_step_casadi(xs, us, 0.1, LIM.wheelbase)])
    state, control = np.array([1.0, -2.0, 0.3, 7.0, 0.2]), np.array([1.5, -0.4])
    want = bicycle_step(state, control, 0.1, LIM.wheelbase)
    np.testing.assert_allclose(np.asarray(f(state, control)).ravel(), want, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(v0=st.floats(0, 25), s0=st.floats(-0.7, 0.7), seed=st.integers(0, 2**31 - 1))
def test_saturated_controls_respect_limits(v0, s0, seed):
    rng = np.random.default_rng(seed)
    controls = rng.normal(size=(30, 2)) * [8.0, 2.0]
    x0 = np.array([0.0, 0.0, 0.0, v0, s0])
    u, x = saturate_controls(x0, controls, 0.1, LIM)
    np.testing.assert_allclose(simulate(x0, u, 0.1), x, atol=1e-12)
    assert np.all(np.isfinite(x))
    # controls always inside their bounds; states once reachable (start may be outside)
    assert np.all(u[:, 0] >= LIM.min_accel - 1e-12) and np.all(u[:, 0] <= LIM.max_accel + 1e-12)
    assert np.all(np.abs(u[:, 1]) <= LIM.max_steer_rate + 1e-12)
    if LIM.min_speed <= v0 <= LIM.max_speed and abs(s0) <= LIM.max_steer:
        assert limit_violation(x, u, LIM) <= 1e-9


def test_saturation_leaves_feasible_controls_alone():
    controls = np.tile([0.5, 0.1], (20, 1))
    x0 = np.array([0.0, 0.0, 0.0, 5.0, 0.0])
    u, _ = saturate_controls(x0, controls, 0.1, LIM)
    np.testing.assert_array_equal(u, controls)


def test_lidar_waypoint_straight_line_known_values():
    # 6 waypoints straight ahead at 2 m per step (lidar: y forward)
    traj_lidar = np.stack([np.zeros(6), 2.0 * np.arange(1, 7)], -1)
    poses = lidar_waypoints_to_rear_axle(traj_lidar)
    np.testing.assert_allclose(poses[:, 0], 2.0 * np.arange(1, 7), atol=1e-12)
    np.testing.assert_allclose(poses[:, 1:], 0.0, atol=1e-12)
    # lateral: lidar x right = ego -y
    poses = lidar_waypoints_to_rear_axle(np.array([[1.0, 0.0]] * 6))
    np.testing.assert_allclose(poses[0, :2], [LIDAR2EGO_TRANSLATION[0] - math.cos(poses[0, 2])
                                              * LIDAR2EGO_TRANSLATION[0],
                                              -1.0 - math.sin(poses[0, 2])
                                              * LIDAR2EGO_TRANSLATION[0]])  # fmt: skip


def test_lidar_rear_axle_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(10):
        steps = rng.uniform(0.5, 6.0, size=6)
        turn = rng.uniform(-0.15, 0.15)
        ang = np.cumsum(np.full(6, turn))
        traj_lidar = np.cumsum(np.stack([np.sin(ang) * steps, np.cos(ang) * steps], -1), axis=0)
        poses = lidar_waypoints_to_rear_axle(traj_lidar)
        back = rear_axle_to_lidar_waypoints(poses)
        np.testing.assert_allclose(back, traj_lidar, atol=1e-9)


def test_rear_axle_circle_converts_within_side_slip():
    # rear axle on a circle of radius R; lidar point = rear + l (cos, sin)(yaw)
    R, l = 30.0, LIDAR2EGO_TRANSLATION[0]
    th = np.linspace(0.05, 0.6, 6)
    poses = np.stack([R * np.sin(th), R * (1 - np.cos(th)), th], -1)
    traj_lidar = rear_axle_to_lidar_waypoints(poses)
    back = lidar_waypoints_to_rear_axle(traj_lidar)
    # the estimated heading is the lidar point's path tangent: off by the side slip atan(l / R)
    assert np.abs(back[1:-1, 2] - th[1:-1]).max() < math.atan(l / R) + 0.02
    assert np.abs(back[:, :2] - poses[:, :2]).max() < 0.15


def test_path_headings_keep_yaw_when_standing():
    pts = np.array([[0.0, 0.0], [0.01, 0.0], [0.02, 0.0], [0.03, 0.0]])
    np.testing.assert_allclose(path_headings(pts, 0.4), 0.4)


def test_initial_state_from_history():
    hist = np.array([[0.0, 4.0]] * 5)  # 4 m forward per 0.5 s, lidar frame
    s = estimate_initial_state(hist)
    assert s == VehicleState(0.0, 0.0, 0.0, 8.0, 0.0)
    # yaw change 0.1 rad over the 4 m arc -> curvature 0.025 1/m
    s = estimate_initial_state(hist, yaw_change=0.1)
    assert math.isclose(s.steer, math.atan(LIM.wheelbase * 0.1 / 4.0))
    assert estimate_initial_state(hist * 10).v == LIM.max_speed
    with pytest.raises(DataError):
        estimate_initial_state(np.zeros((5, 3)))


def test_initial_speed_is_extrapolated_to_the_current_frame():
    # braking at 4 m/s^2: the 0.5 s steps' mean speeds are the speeds at their midpoints,
    # so the last step's 3 m (6 m/s at t - 0.25 s) means 5 m/s now; accelerating at
    # 4 m/s^2 (the same steps reversed) is clipped to max_accel
    v_mid = np.array([12.0, 10.0, 8.0, 6.0])
    hist = np.stack([np.zeros(4), v_mid * 0.5], axis=-1)
    assert math.isclose(estimate_initial_state(hist).v, 5.0)
    assert math.isclose(estimate_initial_state(hist[::-1]).v, 12.0 + 0.25 * LIM.max_accel)
    # beyond the braking limit the acceleration is clipped: 12 -> 8 m/s is -8 m/s^2, so
    # 8 - 0.25 * 6 = 6.5 m/s (not 6); 8 -> 1 m/s ends below zero and is clipped to min_speed
    assert math.isclose(estimate_initial_state(np.array([[0.0, 6.0], [0.0, 4.0]])).v, 6.5)
    assert estimate_initial_state(np.array([[0.0, 4.0], [0.0, 0.5]])).v == LIM.min_speed
    assert math.isclose(estimate_initial_state(np.array([[0.0, 3.0]])).v, 6.0)  # one row


def test_reference_interpolation_hits_the_waypoints():
    ref = np.stack([np.arange(1, 7) * 4.0, np.arange(1, 7) * 0.2, np.arange(1, 7) * 0.01], -1)
    out = interpolate_reference(VehicleState(v=8.0), ref, waypoint_times(), waypoint_times())
    np.testing.assert_allclose(out[:, :3], ref, atol=1e-12)
    np.testing.assert_allclose(out[1:-1, 3], np.hypot(4.0, 0.2) / 0.5, atol=1e-9)


def test_vehicle_state_rejects_nan():
    with pytest.raises(DataError, match="VehicleState.v"):
        VehicleState(v=float("nan"))


def test_steer_rate_bound_falls_only_above_its_speed():
    from controllers.vehicle import steer_rate_bound

    lim = VehicleLimits()
    assert lim.max_speed == 40.0 and lim.steer_rate_speed == 20.0
    np.testing.assert_allclose(steer_rate_bound([0.0, 10.0, 20.0, 40.0], lim),
                               [0.6, 0.6, 0.6, 0.15])  # fmt: skip
    # saturation holds it at speed: full steering-rate commands at 30 m/s are cut
    u = np.tile([0.0, 0.6], (10, 1))
    u_sat, states = saturate_controls(np.array([0, 0, 0, 30.0, 0]), u, 0.1, lim)
    np.testing.assert_allclose(u_sat[:, 1], 0.6 * (20 / 30) ** 2)
    assert limit_violation(states, u_sat, lim) == 0.0
    assert limit_violation(states, u, lim) > 0.3  # the uncut commands violate it
    unbounded = VehicleLimits(steer_rate_speed=np.inf)
    assert float(steer_rate_bound(40.0, unbounded)) == 0.6
    with pytest.raises(ConfigError, match="steer_rate_speed"):
        VehicleLimits(steer_rate_speed=0.0)
