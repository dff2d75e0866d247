"""MPC back ends (OSQP SQP, CasADi/IPOPT) on hand-made occupancy scenes (oracle cost maps).

Scenes: 200 x 200 x 16 uint8 grids filled with FREE, a road of driveable surface
and car boxes, turned into cost maps by ``occplan.costmap.build_costmaps``
(identity poses: a static scene). Each back end is built once per module.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box

from controllers import (
    MPCConfig,
    VehicleState,
    build_controller,
    limit_violation,
    simulate,
)
from controllers.lookup import DiscLookup
from controllers.problem import (
    FALLBACK_LAST_ITERATE,
    FALLBACK_LAST_ITERATE_IN_CONFLICT,
    FALLBACK_REFERENCE_BRAKING,
    FALLBACK_REFERENCE_TRACKING,
    STATUS_INFEASIBLE_START,
    STATUS_SOLVED,
    STATUS_TIME_LIMIT,
    MPCWeights,
)
from occplan.constants import (
    CAR,
    DRIVEABLE_SURFACE,
    FREE,
    GRID_MIN,
    GRID_SHAPE,
    LIDAR2EGO_TRANSLATION,
    METRIC_EGO_BOX_OFFSET,
    VOXEL_SIZE,
)
from occplan.costmap import CostMapConfig, CostMaps, build_costmaps
from occplan.errors import ConfigError, DataError

from .planner_fixtures import untimed, with_solver_options

CFG = untimed(MPCConfig())  # behaviour tests: no wall-clock limit binds (tested on its own)
BACKENDS = ("osqp", "casadi")
ROAD = (-8.0, 8.0)  # [m] lateral extent of the road (planning frame y)
# hypothesis examples per back end (MPC_EXAMPLES=200 for a longer local search)
N_EXAMPLES = {"osqp": int(os.environ.get("MPC_EXAMPLES", 12)),
              "casadi": int(os.environ.get("MPC_EXAMPLES", 6))}  # fmt: skip
ALL_FALLBACKS = (FALLBACK_LAST_ITERATE, FALLBACK_LAST_ITERATE_IN_CONFLICT,
                 FALLBACK_REFERENCE_TRACKING, FALLBACK_REFERENCE_BRAKING)


def _cells(lo: float, hi: float, axis: int) -> slice:
    return slice(int(round((lo - GRID_MIN[axis]) / VOXEL_SIZE)),
                 int(round((hi - GRID_MIN[axis]) / VOXEL_SIZE)))  # fmt: skip


def make_maps(boxes=(), road=ROAD, time_rule="nearest", sdf_clip=2.0) -> CostMaps:
    """Static scene: road |y| in road, car boxes (x0, x1, y0, y1) [m] in the ego frame."""
    occ = np.full((6, *GRID_SHAPE), FREE, dtype=np.uint8)
    occ[:, :, _cells(*road, 1), 2] = DRIVEABLE_SURFACE
    for x0, x1, y0, y1 in boxes:
        occ[:, _cells(x0, x1, 0), _cells(y0, y1, 1), 3:6] = CAR
    poses = np.tile(np.eye(4), (6, 1, 1))
    return build_costmaps(occ, poses, CostMapConfig(time_rule=time_rule, sdf_clip=sdf_clip))


def straight_reference(v: float, y: float = 0.0) -> np.ndarray:
    t = 0.5 * np.arange(1, 7)
    return np.stack([v * t, np.full(6, y), np.zeros(6)], -1)


def ego_polygon(state) -> Polygon:
    """Collision box of a rear-axle state, independent of the disc footprint."""
    lim = CFG.limits
    c, s = np.cos(state[2]), np.sin(state[2])
    cx = state[0] + lim.rear_axle_to_center * c
    cy = state[1] + lim.rear_axle_to_center * s
    hl, hw = lim.length / 2, lim.width / 2
    pts = [(cx + a * hl * c - b * hw * s, cy + a * hl * s + b * hw * c)
           for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]  # fmt: skip
    return Polygon(pts)


def check_plan(res, x0: VehicleState):
    """Invariants of every returned plan: finite, status set, limits, states = re-simulation."""
    assert isinstance(res.status, str) and res.status
    assert res.success == (res.status == STATUS_SOLVED)
    assert res.fallback is None or res.fallback in ALL_FALLBACKS
    if not res.success:
        assert res.fallback is not None
    for arr in (res.states, res.controls, res.waypoints):
        assert np.all(np.isfinite(arr))
    resim = simulate(x0, res.controls, CFG.dt)
    np.testing.assert_allclose(resim, res.states, atol=1e-9)
    assert limit_violation(resim, res.controls, CFG.limits) <= 1e-9
    np.testing.assert_allclose(res.waypoints, res.states[5::5, :3], atol=1e-9)
    assert np.isfinite(res.solve_time) and res.solve_time > 0
    assert res.slack_max >= 0


@pytest.fixture(scope="module")
def controllers():
    return {b: build_controller(CFG, b) for b in BACKENDS}


@pytest.fixture(scope="module")
def free_maps():
    return make_maps()


def test_config_validation():
    with pytest.raises(ConfigError, match="dt"):
        MPCConfig(dt=0.05)
    with pytest.raises(ConfigError, match="horizon"):
        MPCConfig(dt=0.2, horizon=3.1)
    with pytest.raises(ConfigError, match="backend"):
        build_controller(CFG, "acados")


@pytest.mark.parametrize("time_rule", ["nearest", "union"])
def test_fused_lookup_matches_costmaps(time_rule):
    maps = make_maps([(10, 14, -1, 1), (20, 22, 2, 4)], time_rule=time_rule)
    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(-45, 45, 300), rng.uniform(-45, 45, 300)])
    t = rng.uniform(0, 3.5, 300)
    lookup = DiscLookup(maps, t)
    s, g, o, og = lookup(xy)
    np.testing.assert_array_equal(lookup.values(xy), np.column_stack([s, o]))  # no-gradient path
    s_ref, g_ref = maps.lookup(t, xy)
    o_ref, og_ref = maps.offroad_lookup(t, xy)
    np.testing.assert_allclose(s, s_ref, atol=1e-6)
    np.testing.assert_allclose(g, g_ref, atol=1e-6)
    np.testing.assert_allclose(o, o_ref, atol=1e-6)
    np.testing.assert_allclose(og, og_ref, atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_tracks_feasible_reference_without_obstacles(controllers, free_maps, backend):
    # a feasible reference: the model driven by smooth controls, sampled at 0.5 s
    x0 = VehicleState(v=8.0, steer=0.0)
    t = CFG.dt * np.arange(CFG.num_steps)
    controls = np.stack([0.8 * np.sin(t), 0.08 * np.cos(1.5 * t)], -1)
    truth = simulate(x0, controls, CFG.dt)
    ref = truth[5::5, :3]
    res = controllers[backend].solve(x0, ref, free_maps)
    check_plan(res, x0)
    assert res.success and res.fallback is None
    assert res.slack_max == 0.0
    assert np.abs(res.waypoints[:, :2] - ref[:, :2]).max() < 0.1


@pytest.mark.parametrize("backend", BACKENDS)
def test_clears_an_obstacle_on_the_reference(controllers, backend):
    obstacle = (20.0, 24.0, -1.0, 1.0)
    maps = make_maps([obstacle])
    x0 = VehicleState(v=8.0)
    ref = straight_reference(8.0)  # drives straight through the car
    res = controllers[backend].solve(x0, ref, maps)
    check_plan(res, x0)
    assert res.slack_max == 0.0
    # independent check: the ego box never touches the obstacle box
    obs = box(obstacle[0], obstacle[2], obstacle[1], obstacle[3])
    gap = min(ego_polygon(s).distance(obs) for s in res.states)
    assert gap > 0.0
    # and it stays on the road
    assert np.all(np.abs(res.states[:, 1]) < ROAD[1] - 1.0)


def test_back_ends_reach_the_same_cost_around_a_centred_obstacle(controllers):
    # symmetric scene: both sides are optimal; the shared initial guess picks the same one
    maps = make_maps([(20.0, 24.0, -1.0, 1.0)])
    x0 = VehicleState(v=8.0)
    res = {b: controllers[b].solve(x0, straight_reference(8.0), maps) for b in BACKENDS}
    c_o, c_c = res["osqp"].total_cost, res["casadi"].total_cost
    assert all(r.success and r.slack_max == 0.0 for r in res.values())
    assert abs(c_o - c_c) <= 0.1 * max(c_o, c_c) + 0.5


def test_back_ends_agree_on_a_unique_optimum(controllers):
    # obstacle off to one side: a single, clear way around
    maps = make_maps([(20.0, 24.0, 0.5, 2.5)])
    x0 = VehicleState(v=8.0)
    ref = straight_reference(8.0)
    res = {b: controllers[b].solve(x0, ref, maps) for b in BACKENDS}
    for r in res.values():
        check_plan(r, x0)
        assert r.success and r.slack_max == 0.0
    gap = np.abs(res["osqp"].waypoints[:, :2] - res["casadi"].waypoints[:, :2]).max()
    assert gap < 0.3
    # the same cost, evaluated the same way, within a few percent
    c_o, c_c = res["osqp"].total_cost, res["casadi"].total_cost
    assert abs(c_o - c_c) <= 0.1 * max(c_o, c_c) + 0.5


@pytest.mark.parametrize("backend", BACKENDS)
def test_wall_clock_limit_reports_its_status_and_falls_back(backend):
    # a near-zero limit: the solve stops at its first check, says why, returns no NaN
    ctrl = build_controller(with_solver_options(CFG, time_limit=1e-6), backend)
    x0 = VehicleState(v=8.0)
    res = ctrl.solve(x0, straight_reference(8.0), make_maps([(18.0, 22.0, -1.0, 1.0)]))
    check_plan(res, x0)
    assert res.status == STATUS_TIME_LIMIT and not res.success
    assert res.fallback in ALL_FALLBACKS


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_solve_does_not_depend_on_the_solves_before_it(backend):
    """Each plan equals a fresh controller's plan, whatever was solved before. OSQP adapts
    its ADMM step size inside hard QPs and used to keep it for the next solve: on the
    benchmark's problems that moved plans by up to 1 m. Here a step size far off the
    configured one stands in for such a leftover (solving these scenes rarely adapts it)."""
    scenes = [([(18.0, 22.0, -1.0, 1.0)], 8.0), ([(10.0, 13.0, 0.5, 2.5)], 6.0),
              ([(25.0, 29.0, -2.5, -0.5), (12.0, 15.0, 1.0, 3.0)], 10.0), ([], 12.0)]  # fmt: skip
    problems = [(VehicleState(v=v), straight_reference(v), make_maps(boxes)) for boxes, v in scenes]
    shared = build_controller(CFG, backend)
    for k, p in enumerate(problems):
        if backend == "osqp":
            shared._solver.update_settings(rho=(50.0, 1e-3)[k % 2])
        seq = shared.solve(*p)
        fresh = build_controller(CFG, backend).solve(*p)
        np.testing.assert_allclose(fresh.controls, seq.controls, atol=1e-9)  # float-level
        assert fresh.status == seq.status and fresh.iterations == seq.iterations


@pytest.mark.parametrize("backend", BACKENDS)
def test_zero_iterations_forces_the_fallback(free_maps, backend):
    ctrl = build_controller(with_solver_options(CFG, max_iterations=0), backend)
    x0 = VehicleState(v=6.0)
    res = ctrl.solve(x0, straight_reference(6.0), free_maps)
    check_plan(res, x0)
    assert not res.success
    assert res.fallback in (FALLBACK_REFERENCE_TRACKING, FALLBACK_REFERENCE_BRAKING)
    # free road: the reference is tracked, not braked for
    assert res.fallback == FALLBACK_REFERENCE_TRACKING
    assert np.abs(res.waypoints[:, 0] - 6.0 * 0.5 * np.arange(1, 7)).max() < 1.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_unfinished_solve_in_a_corridor_does_not_stop(backend):
    # Parked cars on both sides leave a lane narrower than disc radius + margin on each
    # side: every plan, the reference too, is in conflict. An unfinished solve's last
    # iterate is then cheaper than braking to a stop (the cost's slack penalty prices
    # the conflict), so the car keeps driving along the lane.
    ctrl = build_controller(CFG, backend)
    half_gap = ctrl.footprint.radius + CFG.safety_margin - 0.05  # [m] centre line to a car
    maps = make_maps([(-10.0, 40.0, half_gap, half_gap + 2.0),
                      (-10.0, 40.0, -half_gap - 2.0, -half_gap)])
    x0 = VehicleState(v=6.0)
    res = build_controller(with_solver_options(CFG, max_iterations=1), backend).solve(
        x0, straight_reference(6.0), maps)
    check_plan(res, x0)
    assert not res.success and res.slack_max > 0.0
    assert res.fallback == FALLBACK_LAST_ITERATE_IN_CONFLICT  # never "feasible" with slack
    # braking at 6 m/s^2 would stop within 3 m; the plan follows the lane
    assert res.waypoints[-1, 0] > 12.0 and abs(res.waypoints[-1, 1]) < 0.3


@pytest.mark.parametrize("backend", BACKENDS)
def test_start_inside_an_obstacle_brakes(controllers, backend):
    maps = make_maps([(-1.0, 3.0, -1.0, 1.0)])  # a car where the ego stands
    x0 = VehicleState(v=5.0)
    res = controllers[backend].solve(x0, straight_reference(5.0), maps)
    check_plan(res, x0)
    assert res.status == STATUS_INFEASIBLE_START and not res.success
    assert res.fallback == FALLBACK_REFERENCE_BRAKING
    assert res.slack_max > 0.0
    assert np.all(np.diff(res.states[:, 3]) <= 1e-12) and res.states[-1, 3] == 0.0


def test_blocked_road_brakes_when_asked():
    # a wall across the whole road 12 m ahead: no free plan exists
    maps = make_maps([(12.0, 14.0, -9.0, 9.0)])
    x0 = VehicleState(v=8.0)
    ctrl = build_controller(dataclasses.replace(CFG, brake_above_slack=0.2), "osqp")
    res = ctrl.solve(x0, straight_reference(8.0), maps)
    check_plan(res, x0)
    assert res.fallback == FALLBACK_REFERENCE_BRAKING
    assert res.states[-1, 3] == 0.0
    # full braking from 8 m/s stops in 5.3 m: short of the wall
    assert res.slack_max == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_inputs_raise(controllers, free_maps, backend):
    ctrl = controllers[backend]
    with pytest.raises(DataError, match="reference"):
        ctrl.solve(VehicleState(v=5.0), np.zeros((5, 3)), free_maps)
    ref = straight_reference(5.0)
    ref[2, 1] = np.nan
    with pytest.raises(DataError, match="non-finite"):
        ctrl.solve(VehicleState(v=5.0), ref, free_maps)
    with pytest.raises(DataError, match="costmaps"):
        ctrl.solve(VehicleState(v=5.0), straight_reference(5.0), object())


@pytest.mark.parametrize("backend", BACKENDS)
def test_cost_maps_whose_clip_free_space_would_violate_are_refused(free_maps, backend):
    """radius 1.15 m + safety margin 0.8 m (the planner's) is 1.95 m: a 2.0 m SDF clip
    leaves free space inside the clearance constraint, so the solve refuses the maps."""
    cfg = untimed(dataclasses.replace(CFG, safety_margin=0.8, clearance_buffer=0.85))
    ctrl = build_controller(cfg, backend)
    assert free_maps.sdf_clip == 2.0
    with pytest.raises(DataError, match="sdf_clip 2.0 m is too small"):
        ctrl.solve(VehicleState(v=5.0), straight_reference(5.0), free_maps)
    res = ctrl.solve(VehicleState(v=5.0), straight_reference(5.0), make_maps(sdf_clip=3.0))
    assert res.status == "solved" and res.slack_max == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_warm_start_reproduces_the_plan(controllers, backend):
    maps = make_maps([(25.0, 29.0, -2.0, 0.0)])
    x0 = VehicleState(v=10.0)
    ref = straight_reference(10.0)
    first = controllers[backend].solve(x0, ref, maps)
    again = controllers[backend].solve(x0, ref, maps, warm_start=first)
    check_plan(again, x0)
    assert again.total_cost <= first.total_cost + 0.05 * abs(first.total_cost) + 0.1
    assert np.abs(again.waypoints[:, :2] - first.waypoints[:, :2]).max() < 0.3


SCENES = st.tuples(
    st.floats(0.0, 15.0),  # speed [m/s]
    st.floats(-0.04, 0.04),  # reference curvature [1/m]
    st.floats(-0.3, 0.3),  # initial steering [rad]
    st.lists(st.tuples(st.floats(5, 40), st.floats(-6, 6), st.floats(1, 5), st.floats(1, 3)),
             max_size=3),  # boxes: centre x, y, length, width [m]  # fmt: skip
)


def _scene_problem(scene):
    v, kappa, steer, boxes = scene
    t = 0.5 * np.arange(1, 7)
    s = v * t
    yaw = kappa * s
    if abs(kappa) > 1e-6:
        ref = np.stack([np.sin(yaw) / kappa, (1 - np.cos(yaw)) / kappa, yaw], -1)
    else:
        ref = np.stack([s, np.zeros(6), np.zeros(6)], -1)
    rects = [(cx - lx / 2, cx + lx / 2, cy - ly / 2, cy + ly / 2) for cx, cy, lx, ly in boxes]
    return VehicleState(v=v, steer=steer), ref, make_maps(rects)


@pytest.mark.parametrize("backend", BACKENDS)
def test_random_scenes_never_nan(controllers, backend):
    ctrl = controllers[backend]

    @settings(max_examples=N_EXAMPLES[backend], deadline=None,
              suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
    @given(scene=SCENES)
    def run(scene):
        x0, ref, maps = _scene_problem(scene)
        res = ctrl.solve(x0, ref, maps)
        check_plan(res, x0)
        assert all(np.isfinite(v) for v in res.cost_terms.values())

    run()


def test_spline_reproduces_linear_fields_and_is_smooth():
    import casadi as ca

    from controllers.casadi_backend import _spline_pair

    cells, spacing, origin = (8, 6), 0.8, (-2.0, 1.0)
    gx = origin[0] + spacing * np.arange(cells[0])
    gy = origin[1] + spacing * np.arange(cells[1])
    nx_, ny_ = np.meshgrid(gx, gy, indexing="xy")  # x index fastest, as the back end stores it
    lin = (0.7 * nx_ - 1.3 * ny_ + 2.0).ravel()
    quad = (0.2 * nx_**2 + 0.1 * nx_ * ny_).ravel()
    px, py = ca.MX.sym("px"), ca.MX.sym("py")
    ca_, cb_ = ca.MX.sym("ca", lin.size), ca.MX.sym("cb", quad.size)
    a, b = _spline_pair(px, py, origin[0], origin[1], spacing, 0, ca_, cb_, cells)
    g = ca.Function("f", [px, py, ca_, cb_], [a, b, ca.gradient(a, ca.vertcat(px, py)),
                                              ca.gradient(b, ca.vertcat(px, py))])  # fmt: skip

    def f(x, y):
        return g(x, y, lin, quad)

    rng = np.random.default_rng(0)
    # inside the window's interior (nodes 1 .. n-2) a linear field is reproduced exactly
    for x, y in zip(rng.uniform(gx[1], gx[-2], 50), rng.uniform(gy[1], gy[-2], 50), strict=True):
        va, _, ga, _ = (np.asarray(o).ravel() for o in f(x, y))
        assert abs(va[0] - (0.7 * x - 1.3 * y + 2.0)) < 1e-9
        np.testing.assert_allclose(ga, [0.7, -1.3], atol=1e-9)
    # C1 across a node line: gradient of the curved field continuous at x = gx[3]
    eps = 1e-7
    left = np.asarray(f(gx[3] - eps, 2.3)[3]).ravel()
    right = np.asarray(f(gx[3] + eps, 2.3)[3]).ravel()
    np.testing.assert_allclose(left, right, atol=1e-5)
    # queries outside the interior are clamped: the value stops changing
    out1 = float(f(gx[0] - 3.0, 2.3)[0])
    out2 = float(f(gx[0] - 5.0, 2.3)[0])
    assert out1 == out2


def test_interpolating_spline_keeps_the_sdf_ridge_between_two_obstacles():
    import casadi as ca

    from controllers.casadi_backend import _PREFILTER_PAD, _spline_pair, interpolating_coefficients

    # an SDF ridge: two walls 4 m apart, the medial line at y = 2 m holds 2.0 m
    cells, spacing, pad = (12, 12), 0.8, _PREFILTER_PAD
    gy = spacing * np.arange(-pad, cells[1] + pad) - 2.8
    gx = spacing * np.arange(-pad, cells[0] + pad)
    nx_, ny_ = np.meshgrid(gx, gy, indexing="xy")  # (y, x): x index last
    ridge = 2.0 - np.abs(ny_ - 2.0)
    lin = 0.7 * nx_ - 1.3 * ny_ + 2.0
    coef = interpolating_coefficients(np.stack([ridge, lin]))
    assert coef.shape == (2, cells[1], cells[0])
    px, py = ca.MX.sym("px"), ca.MX.sym("py")
    c1, c2 = ca.MX.sym("c1", coef[0].size), ca.MX.sym("c2", coef[1].size)
    a, b = _spline_pair(px, py, 0.0, -2.8, spacing, 0, c1, c2, cells)
    f = ca.Function("f", [px, py, c1, c2], [a, b])
    rng = np.random.default_rng(1)
    for i, j in zip(rng.integers(1, cells[0] - 1, 20), rng.integers(1, cells[1] - 1, 20),
                    strict=True):  # fmt: skip
        x, y = spacing * i, spacing * j - 2.8
        va, vb = (float(v) for v in f(x, y, coef[0].ravel(), coef[1].ravel()))
        assert abs(va - (2.0 - abs(y - 2.0))) < 1e-3  # node values are reproduced
        assert abs(vb - (0.7 * x - 1.3 * y + 2.0)) < 1e-3
    # on the ridge line (a node row: y = 2.0 m) the spline keeps the ridge's 2.0 m; the
    # node values used as coefficients (the quasi-interpolant) lowered it by 0.27 m
    top = float(f(4.0, 2.0, coef[0].ravel(), coef[1].ravel())[0])
    raw = ridge[pad:-pad, pad:-pad].ravel()
    quasi = float(f(4.0, 2.0, raw, coef[1].ravel())[0])
    assert abs(top - 2.0) < 1e-3 and quasi < 1.8
    with pytest.raises(ValueError):
        interpolating_coefficients(np.zeros((1, 8, 8)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_uses_the_map_of_each_step_time(controllers, backend):
    # a car sits on the path at x 18..22 m for the first second, then has moved off the
    # road; the ego (8 m/s) reaches x = 18 m only after 2 s: a time-aware plan goes straight
    occ = np.full((6, *GRID_SHAPE), FREE, dtype=np.uint8)
    occ[:, :, _cells(*ROAD, 1), 2] = DRIVEABLE_SURFACE
    for k in range(2):  # maps at 0.5 s and 1.0 s
        occ[k, _cells(18.0, 22.0, 0), _cells(-1.0, 1.0, 1), 3:6] = CAR
    maps = build_costmaps(occ, np.tile(np.eye(4), (6, 1, 1)), CostMapConfig())
    x0 = VehicleState(v=8.0)
    res = controllers[backend].solve(x0, straight_reference(8.0), maps)
    check_plan(res, x0)
    assert res.success and res.slack_max == 0.0
    assert np.abs(res.waypoints[:, 1]).max() < 0.1  # no detour
    # the same car parked for good forces one
    res_static = controllers[backend].solve(x0, straight_reference(8.0),
                                            make_maps([(18.0, 22.0, -1.0, 1.0)]))  # fmt: skip
    assert np.abs(res_static.waypoints[:, 1]).max() > 1.0


def test_lateral_bounds_relax_only_where_the_start_cannot_comply():
    from controllers.problem import lateral_bounds, reachable_bounds
    from controllers.vehicle import VehicleLimits

    lim = VehicleLimits()  # hard 4.5 m/s^2, steer rate 0.6 rad/s, braking 6 m/s^2
    n, dt = 30, 0.1
    calm = lateral_bounds(reachable_bounds(VehicleState(v=10.0, steer=0.05).as_array(), n, dt,
                                           lim), lim)  # fmt: skip
    assert np.all(calm == lim.hard_lateral_accel)
    # 15 m/s at 0.3 rad: 26.9 m/s^2 now; unwinding the steering takes 0.5 s
    got = lateral_bounds(reachable_bounds(VehicleState(v=15.0, steer=0.3).as_array(), n, dt,
                                          lim), lim)  # fmt: skip
    t = dt * np.arange(1, n + 1)
    least = (15.0 - 6.0 * t) ** 2 * np.tan(np.maximum(0.3 - 0.6 * t, 0.0)) / lim.wheelbase
    np.testing.assert_allclose(got, np.maximum(lim.hard_lateral_accel, 1.01 * least))
    assert got[0] > 15.0 and np.all(got[5:] == lim.hard_lateral_accel)
    with pytest.raises(ConfigError, match="hard_lateral_accel"):
        VehicleLimits(hard_lateral_accel=3.0)  # below the soft limit 4.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_plans_keep_the_hard_lateral_acceleration(backend):
    # a car 14 - 18 m ahead at 12 m/s: going round it asks for a hard swerve. Without the
    # soft penalty the plan turns harder than 3 m/s^2; with the hard limit at 3 it does not
    from controllers.vehicle import lateral_accel

    maps = make_maps([(14.0, 18.0, -1.0, 1.0)])
    x0 = VehicleState(v=12.0)
    peaks = {}
    for hard in (np.inf, 3.0):
        lim = dataclasses.replace(CFG.limits, max_lateral_accel=3.0, hard_lateral_accel=hard)
        cfg = dataclasses.replace(CFG, limits=lim, weights=MPCWeights(lateral=0.0))
        res = build_controller(cfg, backend).solve(x0, straight_reference(12.0), maps)
        check_plan(res, x0)
        assert res.success and res.fallback is None
        peaks[hard] = float(np.abs(lateral_accel(res.states[1:], lim.wheelbase)).max())
    assert peaks[np.inf] > 3.5
    assert peaks[3.0] <= 3.0 + 0.05


def published_box(state) -> Polygon:
    """The published metric's ego box at a rear-axle state (ego frame), independent of the
    discs: axis-aligned, centred 0.5 m ahead (+x) of the lidar origin, which sits
    LIDAR2EGO_TRANSLATION[0] ahead of the rear axle along the heading."""
    lim, lx = CFG.limits, LIDAR2EGO_TRANSLATION[0]
    cx = state[0] + lx * np.cos(state[2]) + METRIC_EGO_BOX_OFFSET
    cy = state[1] + lx * np.sin(state[2])
    return box(cx - lim.length / 2, cy - lim.width / 2, cx + lim.length / 2, cy + lim.width / 2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_protocol_box_keeps_the_published_box_clear_in_a_turn(backend):
    # a left turn of radius 12 m at 6 m/s; a car stands where the published (axis-aligned)
    # box sweeps at about 2 s but the turned car does not: without protocol_box the car
    # clears it and the published box overlaps it; with it both stay clear
    t = 0.5 * np.arange(1, 7)
    th = 6.0 * t / 12.0
    ref = np.stack([12.0 * np.sin(th), 12.0 * (1 - np.cos(th)), th], -1)
    obstacle = (13.4, 14.6, 5.2, 7.2)
    maps = make_maps([obstacle], road=(-20.0, 20.0))
    car = box(obstacle[0], obstacle[2], obstacle[1], obstacle[3])
    x0 = VehicleState(v=6.0)
    gap = {}
    for on in (False, True):
        res = build_controller(dataclasses.replace(CFG, protocol_box=on), backend).solve(
            x0, ref, maps)
        check_plan(res, x0)
        assert res.success and res.slack_max == 0.0
        assert min(ego_polygon(s).distance(car) for s in res.states) > 0.5
        gap[on] = min(published_box(s).distance(car) for s in res.states[1:])
        assert np.abs(res.waypoints[:, :2] - ref[:, :2]).max() < 0.5  # still the turn
    assert gap[False] == 0.0  # the published box overlaps the standing car
    assert gap[True] > 0.02  # clear (the margin is to the voxelised car, cells of 0.4 m)


@pytest.mark.parametrize("along_scale", [1.0, 0.2])
def test_osqp_qp_model_has_the_true_cost_gradient_at_its_linearisation_point(along_scale):
    """The QP objective (exact quadratics + Gauss-Newton hinges) is tangent to the true cost
    at the iterate: checks every P / q index, factor and sign, with the lateral hinge active
    and the position tracking split along / across headings that turn (along_scale 0.2).
    (A wide road and no obstacles: the map-based hinges use the maps' gradient fields,
    which finite differences of the bilinear maps match only to a few per cent.)"""
    from controllers.problem import evaluate_cost, make_problem

    cfg = dataclasses.replace(CFG, weights=dataclasses.replace(CFG.weights,
                                                               along_scale=along_scale))
    ctrl = build_controller(cfg, "osqp")
    free_maps = make_maps(road=(-45.0, 45.0))
    x0 = VehicleState(v=12.0, steer=0.2)  # 12^2 tan(0.2) / 2.588 = 11.3 m/s^2: hinge active
    ref = straight_reference(12.0, 1.0)
    ref[:, 2] = np.linspace(0.1, 0.5, len(ref))
    pb = make_problem(cfg, ctrl.footprint, x0, ref, free_maps)
    ctrl._bounds_template(pb)
    rng = np.random.default_rng(0)
    u = np.column_stack([rng.uniform(-1, 1, ctrl.n), rng.uniform(-0.1, 0.1, ctrl.n)])
    x = simulate(x0, u, cfg.dt)
    px, _, q, _, _ = ctrl._linearise(pb, x, u, (3.0, 0.5), ctrl._q(pb))
    assert ctrl._active[2].any()  # the lateral hinge is part of the model
    upper = ctrl._P_template.copy()
    upper.data = px
    p_full = (upper + upper.T).toarray() - np.diag(upper.diagonal())
    z = np.zeros(ctrl.nz)
    z[: ctrl.ix_u], z[ctrl.ix_u : ctrl.ix_s] = x.ravel(), u.ravel()
    grad_model = (p_full @ z + q)[5 : ctrl.ix_s]  # states 1..N and controls

    def cost(flat):
        xs = np.vstack([x[:1], flat[: x.size - 5].reshape(-1, 5)])
        terms, _ = evaluate_cost(pb, xs, flat[x.size - 5 :].reshape(-1, 2))
        return sum(v for k, v in terms.items() if k != "slack")

    flat = np.concatenate([x[1:].ravel(), u.ravel()])
    eps = 1e-6
    grad_fd = np.array([(cost(flat + eps * e) - cost(flat - eps * e)) / (2 * eps)
                        for e in np.eye(flat.size)])  # fmt: skip
    np.testing.assert_allclose(grad_model, grad_fd, rtol=1e-5, atol=1e-4)


def test_compiled_nlp_solves_like_the_interpreted_one():
    """The CasADi back end's C-compiled NLP functions give IPOPT the same problem."""
    from controllers.nlp_compile import compiler

    if compiler() is None:
        pytest.skip("no C compiler")
    compiled = build_controller(CFG, "casadi")
    plain_cfg = dataclasses.replace(CFG, casadi=dataclasses.replace(CFG.casadi, compile="never"))
    plain = build_controller(plain_cfg, "casadi")
    assert compiled.compiled and not plain.compiled
    for boxes, v in (([(18.0, 22.0, -1.0, 1.0)], 8.0), ([(10.0, 13.0, 0.5, 2.5)], 6.0)):
        args = (VehicleState(v=v), straight_reference(v), make_maps(boxes))
        a, b = compiled.solve(*args), plain.solve(*args)
        assert a.status == b.status == STATUS_SOLVED and a.iterations == b.iterations
        np.testing.assert_allclose(a.states, b.states, atol=1e-6)


@pytest.mark.parametrize("cc", ["/nonexistent/cc", "false"])
def test_without_a_working_compiler_the_nlp_runs_interpreted(cc, monkeypatch, tmp_path):
    monkeypatch.setenv("CC", cc)  # not found / exits 1
    monkeypatch.setenv("OCCPLAN_CACHE_DIR", str(tmp_path))  # nothing cached
    with pytest.warns(RuntimeWarning, match="interpreted"):
        ctrl = build_controller(CFG, "casadi")
    assert not ctrl.compiled
    res = ctrl.solve(VehicleState(v=8.0), straight_reference(8.0), make_maps())
    assert res.success
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]  # no half-built library left


def test_a_cached_nlp_library_that_does_not_load_is_removed(tmp_path):
    from controllers.nlp_compile import load_library

    bad = tmp_path / "occplan_mpc_nlp_0000000000000000.so"
    bad.write_bytes(b"not a shared library")
    with pytest.warns(RuntimeWarning, match="does not load"):
        assert load_library(bad, "mpc", {"print_time": False}) is None
    assert not bad.exists()


def test_solver_status_is_an_enum_that_reads_as_its_value():
    import json

    from controllers import SolverStatus

    assert SolverStatus.SOLVED == "solved" and str(SolverStatus.TIME_LIMIT) == "time_limit"
    assert json.dumps({"s": SolverStatus.MAX_ITERATIONS}) == '{"s": "max_iterations"}'
    assert SolverStatus("infeasible_start") is SolverStatus.INFEASIBLE_START


@pytest.mark.parametrize("backend", BACKENDS)
def test_highway_speed_lane_change_keeps_speed_and_the_speed_dependent_limits(backend):
    # 35 m/s, a 3.5 m lane change to the left within 3 s on an empty road: the speed is
    # kept (the former 20 m/s cap would have braked), the lateral acceleration stays
    # within its hard bound and the steering rate within steer_rate_bound(v)
    from controllers.problem import steering_rate_bounds
    from controllers.vehicle import lateral_accel, steer_rate_bound

    v = 35.0
    x0 = VehicleState(v=v)
    t = 0.5 * np.arange(1, 7)
    y = 3.5 * np.clip(t / 3.0, 0, 1) ** 2 * (3 - 2 * np.clip(t / 3.0, 0, 1))
    ref = np.stack([v * t, y, np.zeros(6)], -1)
    res = build_controller(CFG, backend).solve(x0, ref, make_maps(road=(-10.0, 10.0)))
    check_plan(res, x0)  # limit_violation includes the speed-dependent rate bound
    assert res.states[-1, 3] > 33.0
    assert res.states[-1, 1] > 2.0
    lat = np.abs(lateral_accel(res.states[1:], CFG.limits.wheelbase))
    assert lat.max() <= CFG.limits.hard_lateral_accel + 0.05
    rate = np.abs(res.controls[:, 1])
    bound = steer_rate_bound(np.maximum(res.states[:-1, 3], res.states[1:, 3]), CFG.limits)
    assert np.all(rate <= bound + 1e-9) and bound.max() < 0.25
    reach_bound = steering_rate_bounds(x0.as_array(), (np.zeros((30, 2)), np.full((30, 2), v)),
                                       CFG.limits)  # fmt: skip
    np.testing.assert_allclose(reach_bound, 0.6 * (20.0 / v) ** 2)


def test_split_tracking_keeps_the_line_of_a_reference_too_fast_to_follow():
    """A reference on a left arc at 16 m/s from a start at 6 m/s (2.5 m/s^2 cannot keep up):
    with the plain position tracking both back ends cut the arc's inside towards the
    reference points ahead; with the along / across split (along_scale 0.1) lagging is
    cheap and the plan stays nearer the arc; the back ends agree on it."""
    radius, v_ref = 40.0, 16.0
    t = 0.5 * np.arange(1, 7)
    ang = v_ref * t / radius
    ref = np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), ang], -1)
    maps = make_maps(road=(-45.0, 45.0))
    x0 = VehicleState(v=6.0)

    def off_arc(res):  # [m] largest distance of the plan's waypoints from the arc
        xy = res.waypoints[:, :2]
        return float(np.max(np.abs(np.hypot(xy[:, 0], xy[:, 1] - radius) - radius)))

    gaps = {}
    for scale in (1.0, 0.1):
        cfg = dataclasses.replace(CFG, weights=dataclasses.replace(CFG.weights,
                                                                   along_scale=scale))
        res = {b: build_controller(cfg, b).solve(x0, ref, maps) for b in BACKENDS}
        for r in res.values():
            check_plan(r, x0)
            assert r.success
        gaps[scale] = {b: off_arc(r) for b, r in res.items()}
        if scale < 1:
            gap = np.abs(res["osqp"].waypoints[:, :2] - res["casadi"].waypoints[:, :2]).max()
            assert gap < 0.3
    for b in BACKENDS:
        assert gaps[0.1][b] < 0.8 * gaps[1.0][b], gaps  # measured 3.2 against 4.4 m
