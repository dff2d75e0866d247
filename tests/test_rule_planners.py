"""Rule-based planners (occplan.rule_planners) and the shared proposal machinery
(occplan.proposals): braking for a stopped car, a colliding proposal never chosen over a
free one, NaN-free empty scenes, route following."""

import numpy as np
import pytest

from occplan.constants import GRID_SHAPE, NUM_HISTORY
from occplan.data.types import TrackedObjects
from occplan.planners import EgoObservation, run_planner
from occplan.proposals import (
    IDMConfig,
    NoLeaders,
    ObjectJudge,
    ObjectLeaders,
    Path,
    ProposalConfig,
    ScoreConfig,
    Trajectories,
    Verdict,
    constant_velocity_path,
    generate_proposals,
    idm_accel,
    score_trajectories,
    trajectories_from_waypoints,
)
from occplan.rule_planners import IDMPlanner, PDMClosedPlanner

CAR = 17  # lidarseg vehicle.car


def cars(*xy_v) -> TrackedObjects:
    """Cars heading forward (lidar +y) at (x, y) [m] with forward speed v [m/s]."""
    n = len(xy_v)
    boxes = np.zeros((n, 7))
    vel = np.zeros((n, 2))
    for i, (x, y, v) in enumerate(xy_v):
        boxes[i] = [x, y, 0.8, 1.9, 4.5, 1.6, -np.pi]  # yaw_s = -yaw_lidar - pi/2, yaw_lidar = pi/2
        vel[i] = [0.0, v]
    return TrackedObjects(boxes, vel, np.full(n, CAR, dtype=np.int64))


def observation(speed: float, objects=None, route=None, speed_limit=None) -> EgoObservation:
    disp = np.tile([0.0, 0.5 * speed], (NUM_HISTORY, 1))
    occ = np.full((NUM_HISTORY, *GRID_SHAPE), 17, dtype=np.uint8)
    return EgoObservation("t", occ, disp, objects=objects, route=route, speed_limit=speed_limit)


@pytest.mark.parametrize("planner", [IDMPlanner(), PDMClosedPlanner()], ids=lambda p: p.name)
def test_brakes_for_a_stopped_car_ahead(planner):
    v = 10.0
    free = planner.compute_plan(observation(v)).trajectory.xy
    np.testing.assert_allclose(free[-1], [0.0, 3.0 * v], atol=0.2)  # free road: keeps 10 m/s
    plan = planner.compute_plan(observation(v, cars((0.0, 25.0, 0.0)))).trajectory.xy
    assert np.all(np.isfinite(plan))
    front = plan[:, 1] + 0.44 + 4.084 / 2  # ego bumper along lidar y
    if planner.name == "cv-idm":
        assert front.max() < 25.0 - 2.25  # stops behind the car's rear bumper
        assert plan[-1, 1] < free[-1, 1] - 5.0
    else:  # may swerve past it instead: then clear of it sideways
        passed = np.abs(plan[:, 0]) > (1.85 + 1.9) / 2
        assert np.all((front < 25.0 - 2.25) | passed)


def test_idm_matches_the_formula():
    cfg = IDMConfig()
    v, v0, gap, vl = 8.0, 10.0, 20.0, 5.0
    root = 2 * np.sqrt(cfg.max_accel * cfg.comfort_decel)
    s_star = cfg.min_gap + v * cfg.headway + v * (v - vl) / root
    want = cfg.max_accel * (1 - (v / v0) ** 4 - (s_star / gap) ** 2)
    assert idm_accel(v, v0, gap, vl, cfg) == pytest.approx(max(want, -cfg.max_decel))
    assert idm_accel(5.0, 0.0, np.inf, 0.0, cfg) == -cfg.comfort_decel  # target 0: brake
    assert idm_accel(0.0, 0.0, np.inf, 0.0, cfg) == 0.0


def test_colliding_proposal_never_chosen_over_a_free_one():
    # a stopped car 20 m ahead: proposals blind to it hit it at speed, brake short of it at 0
    objects = cars((0.0, 20.0, 0.0))
    v = 8.0
    path = constant_velocity_path(np.tile([0.0, 0.5 * v], (5, 1)))
    traj = generate_proposals(path, v, v, NoLeaders(), ProposalConfig(), "cv")  # blind: may hit
    verdict = ObjectJudge(objects)(traj, ScoreConfig())
    assert verdict.collision.any() and (~verdict.collision).any()
    scores = score_trajectories(traj, verdict)
    assert scores[verdict.collision].max() < scores[~verdict.collision].min()
    # even a free proposal that stands still beats a colliding one with full progress
    stand = trajectories_from_waypoints(np.zeros((1, 6, 2)), 0.0, ("stand",))
    go = trajectories_from_waypoints(np.array([[[0, 5.0 * k] for k in range(1, 7)]]), 10.0, ("go",))
    both = Trajectories.concat([go, stand])
    v2 = Verdict(np.array([True, False]), np.array([False, True]), np.zeros(2, bool))
    s2 = score_trajectories(both, v2)
    assert s2[1] > s2[0] == 0.0


@pytest.mark.parametrize("planner", [IDMPlanner(), PDMClosedPlanner()], ids=lambda p: p.name)
@pytest.mark.parametrize("speed", [0.0, 12.0])
def test_nan_free_on_empty_scenes(planner, speed):
    empty = TrackedObjects(np.zeros((0, 7)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64))
    for objects in (None, empty):
        plan = planner.compute_plan(observation(speed, objects)).trajectory.xy
        assert plan.shape == (6, 2) and np.all(np.isfinite(plan))
        if speed == 0.0:
            np.testing.assert_allclose(plan, 0.0, atol=1e-9)


def test_pdm_closed_follows_the_route_at_the_speed_limit():
    # a route turning gently left (lidar -x is left), ego on it; limit 12 m/s from 10 m/s
    s = np.linspace(0, 120, 241)
    route = np.stack([-0.002 * s**2, s], -1)
    planner = PDMClosedPlanner()
    plan = planner.compute_plan(observation(10.0, route=route, speed_limit=12.0)).trajectory.xy
    s_plan, lat = Path.from_points(route).project(plan)
    assert np.all(np.abs(lat) < 1.2)  # within the +-1 m offsets of the centreline
    assert 30.0 < s_plan[-1] < 37.0  # 10 m/s accelerating toward 12 m/s
    assert planner.last_choice.startswith("route")


def test_object_leaders_report_the_nearest_car_in_the_corridor():
    path = constant_velocity_path(np.tile([0.0, 5.0], (5, 1)))
    leaders = ObjectLeaders(cars((0.0, 30.0, 4.0), (0.0, 50.0, 0.0), (4.0, 15.0, 0.0)))
    gap, v_lead = leaders(0.0, path, np.zeros(1), [lambda s: np.zeros_like(s)])
    assert gap[0] == pytest.approx(30.0 - 2.25 - 0.44 - 2.042, abs=0.05)  # the car in lane
    assert v_lead[0] == pytest.approx(4.0)


def test_run_planner_works_with_rule_planners(synthetic_data):
    from occplan.data.dataset import WindowDataset

    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path)
    samples = [ds[i] for i in range(2)]
    for planner in (IDMPlanner(), PDMClosedPlanner()):
        plans = run_planner(planner, samples)
        assert len(plans) == 2 and all(np.all(np.isfinite(p)) for p in plans.values())


def test_rule_plans_cli_writes_plans_that_score(synthetic_data, tmp_path):
    from occplan.cli import main
    from occplan.planners import read_plans

    plans = tmp_path / "pdm.jsonl"
    root, infos = str(synthetic_data.data_root), str(synthetic_data.infos_path)
    assert main(["rule-plans", "--planner", "pdm-closed", "--data-root", root, "--infos", infos,
                 "--max-samples", "2", "--out", str(plans)]) == 0
    assert len(read_plans(plans)) == 2
    assert main(["score", "--plans", str(plans), "--row", "pdm-closed", "--data-root", root,
                 "--infos", infos, "--out", str(tmp_path / "s")]) == 0
    assert "pdm-closed" in (tmp_path / "s" / "table.md").read_text()
