"""The MPC's candidate-set reference (PlannerConfig.reference: candidates) and the
beyond-grid flag: a candidate that collides on the cost map never wins over a free one; a
plan beyond the +-40 m grid is flagged."""

import dataclasses

import numpy as np
import pytest

from controllers import VehicleLimits, footprint_discs
from occplan.constants import CAR, DRIVEABLE_SURFACE, FREE, GRID_MIN, GRID_SHAPE, VOXEL_SIZE
from occplan.costmap import CostMapConfig, build_costmaps
from occplan.planner import (
    BEYOND_GRID_WARNING,
    LEARNED,
    STATUS_BEYOND_GRID,
    Planner,
    default_mpc_config,
    default_planner_config,
    plan_beyond_grid,
)
from occplan.proposals import (
    CANDIDATE_FAMILIES,
    CostMapJudge,
    ScoreConfig,
    candidate_family,
    choose_reference,
    score_trajectories,
    trajectories_from_waypoints,
)

from .planner_fixtures import untimed, write_micro_checkpoint

FP = footprint_discs(VehicleLimits())
CFG = default_planner_config().candidates
HIST_OCC = np.full((5, *GRID_SHAPE), FREE, dtype=np.uint8)


def _cells(lo, hi, axis):
    return slice(int(round((lo - GRID_MIN[axis]) / VOXEL_SIZE)),
                 int(round((hi - GRID_MIN[axis]) / VOXEL_SIZE)))  # fmt: skip


def scene(cars=()):
    """7 static frames (now + 6): a road |y| < 8 m, car boxes (x0, x1, y0, y1) [m] (ego frame)."""
    occ = np.full((7, *GRID_SHAPE), FREE, dtype=np.uint8)
    occ[:, :, _cells(-8.0, 8.0, 1), 2] = DRIVEABLE_SURFACE
    for x0, x1, y0, y1 in cars:
        occ[:, _cells(x0, x1, 0), _cells(y0, y1, 1), 3:6] = CAR
    return occ


def maps(cars=()):
    return build_costmaps(scene(cars), np.tile(np.eye(4), (7, 1, 1)), CostMapConfig(),
                          0.5 * np.arange(7))  # fmt: skip


def straight(v):  # lidar frame: y forward
    return np.stack([np.zeros(6), v * 0.5 * np.arange(1, 7)], -1)


def test_a_candidate_colliding_on_the_cost_map_never_wins_over_a_free_one():
    v = 10.0
    disp = np.tile([0.0, 0.5 * v], (5, 1))
    blocked = maps([(18.0, 22.5, -1.0, 1.0)])  # a stopped car on the lane, 18 m ahead
    learned = straight(v)  # drives through it
    ref, name = choose_reference(learned, None, None, straight(v), disp, 0.0, v, blocked, FP, CFG)
    assert name not in ("learned", "cv") and candidate_family(name) in CANDIDATE_FAMILIES
    traj = trajectories_from_waypoints(np.stack([learned, ref]), v, ("learned", name))
    verdict = CostMapJudge(blocked, FP)(traj, ScoreConfig())
    assert verdict.collision.tolist() == [True, False]
    scores = score_trajectories(traj, verdict)
    assert scores[1] > scores[0] == 0.0
    # on a free road the learned plan stays the reference
    ref, name = choose_reference(learned, None, None, straight(v), disp, 0.0, v, maps(), FP, CFG)
    assert name == "learned" and np.array_equal(ref, learned)


def test_candidates_reference_is_refined_and_recorded(tmp_path):
    # a micro world model's learned plan on GT occupancy with a car across the lane: with
    # reference: candidates the MPC refines a named candidate, with learned the learned plan
    ckpt = write_micro_checkpoint(tmp_path / "micro.safetensors")
    v = 8.0
    disp = np.tile([0.0, 0.5 * v], (5, 1))
    occ = scene([(14.0, 18.5, -6.0, 6.0)])
    names = {}
    for rule in ("learned", "candidates"):
        cfg = dataclasses.replace(default_planner_config(), reference=rule)
        planner = Planner.from_pretrained(ckpt, controller="osqp", config=cfg,
                                          mpc_config=untimed(default_mpc_config()))
        res = planner.plan_sources(HIST_OCC, disp, sources=("gt",), future_occ=occ[1:],
                                   future_poses=np.tile(np.eye(4), (6, 1, 1)))["gt"]
        names[rule] = res["osqp"].reference
        assert res[LEARNED].reference is None and np.all(np.isfinite(res["osqp"].plan_lidar))
    assert names["learned"] == "learned"
    assert candidate_family(names["candidates"]) in CANDIDATE_FAMILIES


@pytest.mark.parametrize("speed, flagged", [(10.0, False), (16.0, True)])
def test_a_plan_beyond_the_grid_is_flagged(speed, flagged):
    extent = (-40.0, 40.0, -40.0, 40.0)
    assert plan_beyond_grid(straight(speed), extent) is flagged
    planner = Planner(None, None)
    disp = np.tile([0.0, 0.5 * min(speed, 12.0)], (5, 1))
    res = planner.plan_sources(HIST_OCC, disp, sources=("copy",),
                               reference_lidar=straight(speed))["copy"][LEARNED]
    assert res.beyond_grid is flagged
    assert (BEYOND_GRID_WARNING in res.warnings) is flagged
    assert (res.status == STATUS_BEYOND_GRID) is flagged
    sideways = np.stack([np.linspace(-7, -42, 6), np.linspace(1, 6, 6)], -1)
    assert plan_beyond_grid(sideways, extent)  # past the grid's side edge, too


def test_route_candidates_change_lanes_past_a_stopped_car_where_the_route_does():
    # the closed-loop candidate set: the learned plan stops behind a stopped car in the
    # ego's lane; the route moves one lane (3.5 m) left from 5 m on; its proposal at the
    # speed limit passes the car and becomes the reference. Without a route it is skipped.
    from occplan.sim.rows import CLOSED_LOOP_CANDIDATES

    v, limit = 6.0, 10.0
    disp = np.tile([0.0, 0.5 * v], (5, 1))
    blocked = maps([(18.0, 22.5, -1.0, 1.0)])
    s = np.arange(0.0, 80.0, 1.0)
    u = np.clip((s - 5.0) / 15.0, 0.0, 1.0)
    route = np.stack([-3.5 * u * u * (3 - 2 * u), s], -1)  # lidar frame: x right, y forward
    learned = np.stack([np.zeros(6), np.minimum(v * 0.5 * np.arange(1, 7), 12.0)], -1)
    ref, name = choose_reference(learned, None, None, straight(v), disp, 0.0, v, blocked, FP,
                                 CLOSED_LOOP_CANDIDATES, route_lidar=route, speed_limit=limit)
    assert name.startswith("route-path") and candidate_family(name) in CANDIDATE_FAMILIES
    assert ref[-1, 0] < -2.5 and ref[-1, 1] > 15.0  # in the left lane, beside the car
    _, name = choose_reference(learned, None, None, straight(v), disp, 0.0, v, blocked, FP,
                               CLOSED_LOOP_CANDIDATES, speed_limit=limit)
    assert not name.startswith("route-path")


def test_a_fully_blocked_set_refines_the_candidate_that_collides_last():
    """A wall across the road 14 m ahead at 12 m/s: even braking at 3 m/s^2 every
    candidate reaches it. ``when_blocked: latest`` refines the one that meets it last
    (the slowest: braking to a stop on a path), the default keeps the learned plan."""
    v = 12.0
    disp = np.tile([0.0, 0.5 * v], (5, 1))
    wall = maps([(14.0, 18.0, -8.0, 8.0)])
    learned = straight(v)
    _, kept = choose_reference(learned, None, None, straight(v), disp, 0.0, v, wall, FP, CFG)
    latest = dataclasses.replace(CFG, when_blocked="latest")
    ref, name = choose_reference(learned, None, None, straight(v), disp, 0.0, v, wall, FP,
                                 latest)  # fmt: skip
    assert kept == "learned"
    assert candidate_family(name) == "stop", name
    traj = trajectories_from_waypoints(np.stack([learned, ref]), v, ("learned", name))
    first = CostMapJudge(wall, FP)(traj, ScoreConfig()).first_hit
    assert np.isfinite(first).all() and first[1] > first[0]
    with pytest.raises(Exception, match="when_blocked"):
        dataclasses.replace(CFG, when_blocked="brake")


def test_a_learned_plan_drifting_out_of_the_route_corridor_is_replaced():
    """A 16 m wide empty road, the route straight on along the ego's lane (lidar x = 0);
    the learned plan drifts 4 m left, into the next (for all the cost maps know, oncoming)
    lane. Without a corridor nothing fails it and it stays the reference; with a 2 m
    corridor it fails and a route proposal, in the lane, replaces it. A candidate leading
    back to the route from outside the corridor passes."""
    from occplan.proposals import Path, off_route
    from occplan.sim.rows import CLOSED_LOOP_CANDIDATES

    v = 8.0
    disp = np.tile([0.0, 0.5 * v], (5, 1))
    route = np.stack([np.zeros(80), np.arange(80.0)], -1)  # lidar frame: x right, y forward
    u = np.arange(1, 7) / 6.0
    drift = np.stack([-4.0 * u * u, v * 0.5 * np.arange(1, 7)], -1)
    args = (drift, None, None, straight(v), disp, 0.0, v, maps(), FP)
    _, name = choose_reference(*args, CLOSED_LOOP_CANDIDATES, route_lidar=route,
                               speed_limit=v)  # fmt: skip
    assert name == "learned"
    lanes = dataclasses.replace(CLOSED_LOOP_CANDIDATES, route_corridor=2.0)
    ref, name = choose_reference(*args, lanes, route_lidar=route, speed_limit=v)
    assert name.startswith("route-path") and np.abs(ref[:, 0]).max() < 2.0
    # the ego already 3 m left of the route: back towards it passes, farther out fails
    path = Path.from_points(route + [3.0, 0.0], np.zeros(2))
    back = np.stack([3.0 * u, v * 0.5 * np.arange(1, 7)], -1)
    away = np.stack([-2.0 * u, v * 0.5 * np.arange(1, 7)], -1)
    traj = trajectories_from_waypoints(np.stack([back, away]), v, ("back", "away"))
    assert off_route(traj, path, 2.0).tolist() == [False, True]
    with pytest.raises(Exception, match="route_corridor"):
        dataclasses.replace(CFG, route_corridor=0.0)
