"""Closed-loop metrics on hand-built episodes (occplan.metrics.closed_loop).

A straight two-lane road along +x (lane 0 at y = 0, lane 1 at y = 3.5, both driven
towards +x), 0.1 s steps; each test builds the few states it needs.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely

from occplan.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from occplan.errors import DataError
from occplan.metrics.closed_loop import (
    ClosedLoopConfig,
    EpisodeScores,
    comfort_signals,
    format_table,
    score_episode,
    summarize,
    write_results,
)
from occplan.metrics.episode import DrivableRaster, EpisodeMap, EpisodeTrace, Lane

DT = 0.1
T = 51  # 5 s
CAR = 17  # lidarseg vehicle.car
CONE = 12  # lidarseg movable_object.trafficcone


def lane(y: float, reverse: bool = False, limit: float | None = None) -> Lane:
    c = np.array([[-100.0, y], [300.0, y]])
    return Lane(shapely.box(-100, y - 1.75, 300, y + 1.75), c[::-1] if reverse else c, limit)


ROAD = shapely.box(-100, -1.75, 300, 5.25)
TWO_LANES = (lane(0.0), lane(3.5))


def straight(v: float, x0: float = 0.0, y: float = 0.0, t: int = T) -> np.ndarray:
    """(T, 4) constant speed along +x."""
    s = np.zeros((t, 4))
    s[:, 0] = x0 + v * DT * np.arange(t)
    s[:, 1], s[:, 3] = y, v
    return s


def trace(ego, agents=(), types=None, lanes=TWO_LANES, drivable=ROAD,
          expert=None, speed_limit=None, **kw) -> EpisodeTrace:
    t = len(ego)
    ag = np.stack(agents, axis=1) if len(agents) else np.zeros((t, 0, 4))
    n = ag.shape[1]
    return EpisodeTrace(
        episode=kw.pop("episode", "e0"), kind=kw.pop("kind", "urban"),
        planner=kw.pop("planner", "learned"), dt=DT, ego=ego, ego_length=EGO_LENGTH,
        ego_width=EGO_WIDTH, ego_rear_axle_offset=EGO_REAR_AXLE_TO_CENTER, agents=ag,
        agent_valid=np.ones((t, n), bool), agent_size=np.tile([4.6, 1.9], (n, 1)),
        agent_type=np.full(n, CAR) if types is None else np.asarray(types),
        map=EpisodeMap(route=np.array([[-100.0, 0.0], [300.0, 0.0]]), drivable=drivable,
                       lanes=tuple(lanes), speed_limit=speed_limit),
        expert=straight(10.0) if expert is None else expert, **kw,
    )  # fmt: skip


def test_driving_into_a_stopped_car_is_at_fault():
    s = score_episode(trace(straight(10.0), [straight(0.0, x0=30.0)]))
    (c,) = s.collisions
    assert (c.type, c.at_fault, c.category) == ("STOPPED_AGENT", True, "vehicle")
    # contact when the ego front (x + 2.042) reaches the car's rear (27.7): step 26
    assert c.step == 26
    assert s.at_fault_multiplier == 0.0 and s.score == 0.0
    assert s.min_ttc_s == 0.0 and s.ttc_within_bound == 0.0


def test_rear_ended_by_a_faster_follower_in_lane_is_not_at_fault():
    s = score_episode(trace(straight(5.0), [straight(10.0, x0=-12.0)]))
    (c,) = s.collisions  # one contact, although the boxes overlap for many steps
    assert (c.type, c.at_fault) == ("ACTIVE_REAR", False)
    assert s.at_fault_multiplier == 1.0
    assert s.ttc_within_bound == 1.0  # the follower is behind: not in the ego's TTC
    assert s.score > 0.0


def _lane_change(v: float = 10.0, lateral: float = 1.0) -> np.ndarray:
    ego = straight(v)
    ego[:, 1] = np.minimum(lateral * DT * np.arange(T), 3.5)
    ego[:, 2] = np.where(ego[:, 1] < 3.5, np.arctan2(lateral, v), 0.0)
    return ego


def test_side_swipe_while_changing_lanes_is_at_fault():
    neighbour = straight(10.0, x0=-0.8, y=3.5)
    s = score_episode(trace(_lane_change(), [neighbour]))
    (c,) = s.collisions
    assert (c.type, c.at_fault) == ("ACTIVE_LATERAL", True)
    assert s.score == 0.0


def test_swiped_by_a_neighbour_while_keeping_the_lane_is_not_at_fault():
    neighbour = _lane_change()
    neighbour[:, 1] = 3.5 - neighbour[:, 1]  # drifts from lane 1 into lane 0
    neighbour[:, 2] *= -1
    neighbour[:, 0] -= 0.8
    s = score_episode(trace(straight(10.0), [neighbour]))
    (c,) = s.collisions
    assert (c.type, c.at_fault) == ("ACTIVE_LATERAL", False)


def test_without_lanes_the_lane_change_is_judged_against_the_route_corridor():
    neighbour = straight(10.0, x0=-0.8, y=3.5)
    s = score_episode(trace(_lane_change(), [neighbour], lanes=()))
    assert s.collisions[0].at_fault is True
    assert math.isnan(s.direction_compliance)  # no lanes: not scored


def test_an_object_costs_half_the_score_once_and_all_of_it_twice():
    one = score_episode(trace(straight(10.0), [straight(0.0, x0=30.0)], types=[CONE]))
    assert one.collisions[0].category == "object" and one.at_fault_multiplier == 0.5
    two = score_episode(trace(straight(10.0), [straight(0.0, x0=30.0), straight(0.0, x0=40.0)],
                              types=[CONE, CONE]))  # fmt: skip
    assert two.num_at_fault == 2 and two.at_fault_multiplier == 0.0


@pytest.mark.parametrize("y, share_below_one, compliant", [
    (0.0, False, 1.0),
    (-0.9, True, 1.0),  # right corners 0.075 m off the road: not on it, within 0.3 m
    (-1.3, True, 0.0),  # 0.475 m off: a violation
])  # fmt: skip
def test_off_road_steps(y, share_below_one, compliant):
    ego = straight(10.0)
    ego[20:30, 1] = y
    for drivable in (ROAD, _raster(ROAD)):
        s = score_episode(trace(ego, lanes=(), drivable=drivable))
        assert (s.drivable_share < 1.0) is share_below_one
        assert s.drivable_compliance == compliant
        if share_below_one:
            assert s.drivable_share == pytest.approx(41 / 51)
        assert (s.score == 0.0) is (compliant == 0.0)


def _raster(geom, res: float = 0.05) -> DrivableRaster:
    x = np.arange(-10.0, 80.0, res) + res / 2
    y = np.arange(-6.0, 8.0, res) + res / 2
    xx, yy = np.meshgrid(x, y, indexing="ij")
    return DrivableRaster(shapely.contains_xy(geom, xx, yy), (-10.0, -6.0), res)


@pytest.mark.parametrize("speed, compliance", [(1.5, 1.0), (4.0, 0.5), (10.0, 0.0)])
def test_driving_against_the_lane_direction(speed, compliance):
    s = score_episode(trace(straight(speed), lanes=(lane(0.0, reverse=True),),
                            expert=straight(speed)))  # fmt: skip
    # the largest distance against the lane in nuPlan's 1 s window: 11 steps of speed * dt
    assert s.max_against_m == pytest.approx(1.1 * speed)
    assert s.direction_compliance == compliance
    assert s.score == pytest.approx(compliance * 1.0)  # every other part scores 1


def test_a_stopped_ego_makes_no_progress_and_scores_zero():
    s = score_episode(trace(straight(0.0)))
    assert s.progress_m == 0.0 and s.expert_progress_m == pytest.approx(50.0)
    assert s.progress_ratio == pytest.approx(2.0 / 50.0)  # nuPlan's 2 m floor
    assert s.making_progress == 0.0 and s.score == 0.0
    assert math.isinf(s.min_ttc_s)  # a standing ego has no time to collision


def test_a_stopped_expert_and_a_stopped_ego_make_full_progress():
    s = score_episode(trace(straight(0.0), expert=straight(0.0)))
    assert s.progress_ratio == 1.0 and s.making_progress == 1.0


@pytest.mark.parametrize("gap_end, bound_ok", [(3.0, False), (12.0, True)])
def test_time_to_collision(gap_end, bound_ok):
    """Ego at 10 m/s behind a car at 3 m/s; the bumper gap at the last step is gap_end."""
    leader = straight(3.0, x0=0.0)
    ego = straight(10.0, x0=0.0)
    ego[:, 0] += leader[-1, 0] - ego[-1, 0] - (gap_end + (EGO_LENGTH + 4.6) / 2)
    s = score_episode(trace(ego, [leader], expert=ego))
    assert not s.collisions
    # the gap closes at 7 m/s; TTC is found on the 0.1 s projection grid (first overlap)
    assert s.min_ttc_s == pytest.approx(math.ceil(gap_end / 7.0 / 0.1 - 1e-9) * 0.1)
    assert s.ttc_within_bound == float(bound_ok)


def _braking(decel: float) -> np.ndarray:
    ego = straight(0.0)
    v = 26.0 - decel * DT * np.arange(T)  # no kink: still moving at the end
    ego[:, 3] = v
    ego[:, 0] = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    return ego


def _circle(yaw_rate: float, v: float = 5.0) -> np.ndarray:
    yaw = yaw_rate * DT * np.arange(T)
    r = v / yaw_rate
    return np.stack([r * np.sin(yaw), r * (1 - np.cos(yaw)), yaw, np.full(T, v)], axis=1)


@pytest.mark.parametrize("ego, comfortable", [
    (_braking(3.0), True),
    (_braking(5.0), False),  # below -4.05 m/s^2
    (_circle(0.8), True),
    (_circle(1.1), False),  # yaw rate above 0.95 rad/s (lateral 5.5 m/s^2 as well)
])  # fmt: skip
def test_comfort_thresholds(ego, comfortable):
    s = score_episode(trace(ego, lanes=(), drivable=None, expert=ego))
    assert s.comfortable == float(comfortable)


def test_comfort_signals_of_a_circle():
    sig = comfort_signals(_circle(0.8), DT)
    assert sig["yaw_rate"] == pytest.approx(np.full(T, 0.8))
    assert sig["lat_accel"] == pytest.approx(np.full(T, 4.0))
    assert np.abs(sig["lon_accel"]).max() < 1e-9


def test_the_score_equals_a_hand_computation():
    """Overspeeding 2 m/s over an 8 m/s limit at 80 % of the expert's progress."""
    s = score_episode(trace(straight(10.0), expert=straight(12.5), speed_limit=8.0,
                            lanes=(lane(0.0),)))  # fmt: skip
    progress = 50.0 / 62.5
    speed = 1.0 - (2.0 * T * DT) / (2.23 * (T - 1) * DT)
    assert s.progress_ratio == pytest.approx(progress)
    assert s.speed_compliance == pytest.approx(speed)
    assert s.max_overspeed_mps == pytest.approx(2.0)
    assert (s.ttc_within_bound, s.comfortable, s.drivable_compliance) == (1.0, 1.0, 1.0)
    assert s.score == pytest.approx((5 * progress + 5 * 1 + 4 * speed + 2 * 1) / 16)


def test_a_lane_speed_limit_overrides_the_map_limit():
    s = score_episode(trace(straight(10.0), speed_limit=5.0, lanes=(lane(0.0, limit=12.0),)))
    assert s.speed_compliance == 1.0


def test_scores_round_trip_through_json():
    s = score_episode(trace(straight(10.0), [straight(0.0, x0=30.0)]))
    again = EpisodeScores.from_dict(json.loads(json.dumps(s.to_dict())))
    assert again == s
    t = score_episode(trace(straight(0.0)))
    assert math.isinf(EpisodeScores.from_dict(json.loads(json.dumps(t.to_dict()))).min_ttc_s)
    with pytest.raises(DataError, match="EpisodeScores"):
        EpisodeScores.from_dict({"episode": "x"})


def _episodes():
    """Four episodes in two scenes of two kinds, for rows learned and mpc."""
    out = []
    for i, (kind, scene) in enumerate([("urban", "s0"), ("urban", "s0"), ("highway", "s1"),
                                        ("highway", "s2")]):  # fmt: skip
        crash = [straight(0.0, x0=30.0)] if i in (0, 2) else []
        out.append(score_episode(trace(straight(10.0), crash, episode=f"e{i}", scene=scene,
                                       kind=kind, planner="learned")))  # fmt: skip
        out.append(score_episode(trace(straight(10.0), episode=f"e{i}", scene=scene, kind=kind,
                                       planner="mpc")))  # fmt: skip
    return out


def test_summary_pools_rows_and_kinds_and_pairs_against_learned(tmp_path):
    scores = _episodes()
    summary = write_results(tmp_path, scores, metadata={"agents": "reactive (IDM)"})
    learned, mpc = summary["rows"]["learned"], summary["rows"]["mpc"]
    assert learned["all"]["episodes"] == 4 and learned["all"]["scenes"] == 3
    assert learned["all"]["at_fault_rate"] == pytest.approx(50.0)
    assert learned["by_kind"]["urban"]["at_fault_rate"] == pytest.approx(50.0)
    assert mpc["all"]["at_fault_rate"] == 0.0 and mpc["all"]["score"] == pytest.approx(100.0)
    assert learned["all"]["score"] == pytest.approx(50.0)
    p = summary["paired_vs_learned"]["mpc"]["all"]
    assert p["units"] == 4 and p["scenes"] == 3
    assert p["at_fault_rate_diff"] == pytest.approx(-50.0)
    assert p["at_fault_rate_change_pct"] == pytest.approx(-100.0)
    assert p["score_diff"] == pytest.approx(50.0)
    lo, hi = p["score_diff_ci95"]
    assert lo <= 50.0 <= hi
    assert json.loads((tmp_path / "metrics.json").read_text()) == summary
    table = (tmp_path / "table.md").read_text()
    assert table == format_table(summary)
    assert "| mpc | highway | 2 |" in table and "Warning" in table  # 3 scenes < 5
    assert table.startswith("Other road users: reactive (IDM).")


def test_summary_rejects_an_episode_given_twice():
    s = score_episode(trace(straight(10.0)))
    with pytest.raises(DataError, match="twice"):
        summarize([s, s])


def test_score_episode_needs_a_trace():
    with pytest.raises(DataError, match="EpisodeTrace"):
        score_episode({"ego": np.zeros((3, 4))})


def test_config_validates():
    with pytest.raises(ValueError):
        ClosedLoopConfig(ttc_step_s=0.0)
