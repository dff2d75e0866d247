"""The closed-loop simulator: reactive world, episode loop, rows, records, resume, shards."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occplan.data.dataset import WindowDataset
from occplan.data.synthetic.generate import generate_dataset, generate_scene
from occplan.data.types import Trajectory
from occplan.errors import ConfigError
from occplan.metrics.closed_loop import score_episode
from occplan.planner import history_yaw_change
from occplan.planners import AbstractPlanner, ConstantVelocityPlanner, PlannerOutput
from occplan.sim import PlannerFailure, ReactiveSynthWorld, SimConfig, run_episode
from occplan.sim.loop import Route, _observation, route_command
from occplan.sim.records import facts, load_trace, read_facts, record_paths
from occplan.sim.runner import SimSettings, assemble, run_shard, run_sim

from .planner_fixtures import write_micro_checkpoint

DURATION = 2.0  # [s] of closed loop: 4 replans
RAM_DURATION = 5.0  # [s] the stopped car is 28 m ahead of the ego at the takeover


@pytest.fixture(scope="module")
def stopped_world():
    return ReactiveSynthWorld(0, 3, "val", kinds=("stopped_vehicle",), duration=RAM_DURATION)


class RamPlanner(AbstractPlanner):
    """Drives straight at the nearest stopped vehicle ahead at 8 m/s (a planner at fault)."""

    name = "ram"

    def compute_plan(self, observation):
        o = observation.objects
        ahead = (o.boxes[:, 1] > 0) & (np.hypot(*o.velocity.T) < 0.2) & o.obstacle_mask()
        ahead &= (o.lidarseg_type >= 14)  # vehicles
        i = np.flatnonzero(ahead)[np.argmin(np.hypot(o.boxes[ahead, 0], o.boxes[ahead, 1]))]
        goal = o.boxes[i, :2]
        step = 8.0 * 0.5 * goal / np.linalg.norm(goal)
        return PlannerOutput(Trajectory(step[None] * np.arange(1, 7)[:, None]))


class NaNPlanner(AbstractPlanner):
    name = "nan"

    def compute_plan(self, observation):
        out = PlannerOutput(Trajectory(np.zeros((6, 2))))
        bad = Trajectory.__new__(Trajectory)  # past the validation, as a buggy plug-in might
        object.__setattr__(bad, "xy", np.full((6, 2), np.nan))
        object.__setattr__(out, "trajectory", bad)
        return out


def test_expert_replay_reproduces_the_generated_scene():
    world = ReactiveSynthWorld(1, 0, "val", duration=1.0)
    scene = generate_scene(1, 0, "val", len(world.expert.ego))
    trace = run_episode(world, None, SimConfig(duration=1.0))
    np.testing.assert_array_equal(trace.ego, trace.expert)
    world.reset()
    for step in range(world.num_steps + 1):
        ego = world.expert_state(step)
        if step % 5 == 0:
            k = step // 5
            labels = world.render_labels(ego)
            assert np.array_equal(labels.semantics, scene.labels[k].semantics)
            assert np.array_equal(labels.mask_lidar, scene.labels[k].mask_lidar)
            np.testing.assert_allclose(world.agent_states()[0][:, :3], scene.sim.agent_pose[k])
        if step < world.num_steps:
            world.step(ego, replay_expert=True)


def test_the_planner_inputs_at_the_expert_poses_are_the_datasets(tmp_path):
    # frames of the closed-loop inputs: the observation built from the ego's own poses
    # (displacements into each lidar frame, the heading change, the command, the frames)
    # equals the dataset window the world model was trained on, at the expert's poses
    world = ReactiveSynthWorld(0, 0, "val", duration=1.0)
    frames = len(world.expert.ego)
    pkl = generate_dataset(tmp_path, 1, frames, 0, "val")
    sample = WindowDataset(tmp_path, pkl, load_future_occ=False)[0]
    route = Route(world.episode_map().route)
    poses, occ, cmd = [], [], []
    for step in range(world.takeover_step + 1):
        ego = world.expert_state(step)
        if step % world.sub == 0:
            poses.append(ego[:3].copy())
            occ.append(world.render(ego))
            cmd.append(route_command(route, ego))
        world.step(ego, replay_expert=True)
    obs = _observation(world, ego, route, poses, occ, cmd, world.takeover_step)
    np.testing.assert_allclose(obs.history_disp, sample.history_disp, atol=1e-5)
    assert obs.yaw_change == pytest.approx(history_yaw_change(sample), abs=1e-6)
    np.testing.assert_array_equal(obs.history_occ, sample.history_occ)
    np.testing.assert_array_equal(obs.command, sample.command)


def test_same_seed_same_episode(stopped_world):
    other = ReactiveSynthWorld(0, 3, "val", kinds=("stopped_vehicle",), duration=RAM_DURATION)
    a = run_episode(stopped_world, ConstantVelocityPlanner(), SimConfig(DURATION))
    b = run_episode(other, ConstantVelocityPlanner(), SimConfig(DURATION))
    for f in ("ego", "agents", "plans", "expert"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.ego.shape == (int(DURATION / 0.1) + 1, 4) and len(a.plans) == 4
    np.testing.assert_array_equal(a.ego[0], a.expert[0])  # the planner takes the expert's state


def test_ramming_a_stopped_car_overlaps_it(stopped_world):
    trace = run_episode(stopped_world, RamPlanner(), SimConfig(RAM_DURATION))
    f = facts(trace)
    assert f["any_collision"], f
    hit = f["collision_agent"]
    t = int(round(f["collision_time"] / trace.dt))
    assert trace.agents[t, hit, 3] < 0.2 and trace.agent_type[hit] >= 14  # a stopped vehicle
    assert score_episode(trace).num_at_fault >= 1  # the closed-loop metric blames the ego
    expert = run_episode(stopped_world, None, SimConfig(RAM_DURATION))
    assert not facts(expert)["any_collision"] and score_episode(expert).num_at_fault == 0


def test_followers_react_to_the_ego():
    """An ego that brakes to a stop makes the follower in its lane brake behind it (the
    traffic is stepped against the simulated ego, not replayed)."""

    class Stop(AbstractPlanner):
        name = "stop"

        def compute_plan(self, observation):
            return PlannerOutput(Trajectory(np.zeros((6, 2))))

    world = ReactiveSynthWorld(0, 0, "val", kinds=("dense",), duration=3.0)
    stopped = run_episode(world, Stop(), SimConfig(3.0))
    expert = run_episode(world, None, SimConfig(3.0))
    e = stopped.ego[0]
    c, s = np.cos(e[2]), np.sin(e[2])
    rel = stopped.agents[0, :, :2] - e[:2]
    behind = np.flatnonzero((rel @ [c, s] < -3.0) & (rel @ [c, s] > -40.0)
                            & (np.abs(rel @ [-s, c]) < 1.5))  # fmt: skip
    assert len(behind) and stopped.ego[-1, 3] < 0.1
    assert np.all(stopped.agents[-1, behind, 3] < 0.6 * expert.agents[-1, behind, 3])
    assert not facts(stopped)["any_collision"]


def test_planner_failure_is_one_line_and_writes_nothing(stopped_world, tmp_path):
    with pytest.raises(PlannerFailure, match=r"planner 'nan' in episode synth-val-s3-0000"):
        run_episode(stopped_world, NaNPlanner(), SimConfig(DURATION))

    class Raises(AbstractPlanner):
        name = "boom"

        def compute_plan(self, observation):
            raise ZeroDivisionError("division by zero")

    settings = SimSettings(seed=3, scenes=1, kinds=("stopped_vehicle",), duration=RAM_DURATION,
                           rows=("expert", "cv"))  # fmt: skip
    with pytest.raises(PlannerFailure, match="planner 'boom' .* ZeroDivisionError") as err:
        run_shard(settings, tmp_path, [0], planners={"expert": None, "cv": Raises()})
    assert "\n" not in str(err.value)
    name = stopped_world.name
    assert read_facts(tmp_path, name, "expert") is not None
    assert not any(p.exists() for p in record_paths(tmp_path, name, "cv"))
    assert not [p for p in (tmp_path / "records").iterdir() if p.name.startswith(".")]


def test_bad_settings_are_one_line():
    with pytest.raises(ConfigError, match="unknown scenario kind"):
        SimSettings(kinds=("flying",))
    with pytest.raises(ConfigError, match="scenario kinds"):
        ReactiveSynthWorld(0, 0, "val", kinds=("flying",))
    with pytest.raises(ConfigError, match="unknown sim row"):
        SimSettings(rows=("expert", "teleport"))
    with pytest.raises(ConfigError, match="duration"):
        SimSettings(duration=0.0)


def _files(path):
    out = {"per_episode.jsonl": (path / "per_episode.jsonl").read_text(),
           "metrics.json": (path / "metrics.json").read_text(),
           "table.md": (path / "table.md").read_text()}
    for p in sorted((path / "records").glob("*.npz")):
        with np.load(p) as z:
            out[p.name] = {k: z[k].tobytes() for k in z.files}
    return out


SETTINGS = SimSettings(seed=5, scenes=2, kinds=("cut_in", "turn"),
                       duration=1.0, rows=("expert", "cv"))  # fmt: skip


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim_full")
    run_sim(SETTINGS, out, progress=False)
    return out


def test_resume_equals_uninterrupted(full_run, tmp_path, monkeypatch):
    import occplan.sim.runner as runner

    calls = {"n": 0}
    real = runner.write_record

    def interrupted(out, trace):
        if calls["n"] == 3:  # the last of the 4 records
            raise KeyboardInterrupt
        calls["n"] += 1
        return real(out, trace)

    monkeypatch.setattr(runner, "write_record", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_sim(SETTINGS, tmp_path, progress=False)
    assert len(list((tmp_path / "records").glob("*.json"))) == 3
    monkeypatch.setattr(runner, "write_record", real)
    run_sim(SETTINGS, tmp_path, progress=False)
    assert _files(tmp_path) == _files(full_run)
    lines = (tmp_path / "per_episode.jsonl").read_text().splitlines()
    assert [json.loads(x)["planner"] for x in lines] == ["expert", "cv"] * 2


def test_sharded_equals_single(full_run, tmp_path):
    """What ``--workers 2`` does: episode i to worker i mod 2, then one assembly."""
    run_shard(SETTINGS, tmp_path, [1])  # the shards of two workers, in either order
    run_shard(SETTINGS, tmp_path, [0])
    assemble(SETTINGS, tmp_path)
    assert _files(tmp_path) == _files(full_run)


def test_other_settings_are_refused(full_run):
    from occplan.errors import DataError

    with pytest.raises(DataError, match="other settings"):
        run_sim(SimSettings(seed=6, scenes=1, rows=("expert",), duration=1.0), full_run,
                progress=False)  # fmt: skip


def test_a_folder_of_other_planner_configs_or_checkpoint_is_refused(tmp_path, monkeypatch):
    """Equal command-line settings are not enough to resume: records made with other
    closed-loop configs (a changed code default) or another checkpoint file at the same
    path are refused; rows without the world model do not hash the checkpoint."""
    import occplan.sim.rows as rows
    from occplan.errors import DataError
    from occplan.sim.runner import _guard

    ckpt = write_micro_checkpoint(tmp_path / "micro.safetensors", seed=0)
    settings = SimSettings(scenes=1, duration=1.0, rows=("expert", "learned+osqp"),
                           checkpoint=str(ckpt))  # fmt: skip
    out = tmp_path / "out"
    _guard(settings, out, force=False)
    _guard(settings, out, force=False)  # the same: resumes
    monkeypatch.setattr(rows, "CLOSED_LOOP_ALONG_SCALE", 0.3)
    with pytest.raises(DataError, match="planner / MPC / simulator configuration differ"):
        _guard(settings, out, force=False)
    monkeypatch.undo()
    write_micro_checkpoint(ckpt, seed=1)  # another checkpoint at the same path
    with pytest.raises(DataError, match="the checkpoint differ"):
        _guard(settings, out, force=False)
    plain = SimSettings(scenes=1, duration=1.0, rows=("expert", "cv"),
                        checkpoint=str(tmp_path / "absent.safetensors"))  # fmt: skip
    _guard(plain, tmp_path / "plain", force=False)  # no world-model row: no checkpoint read


def test_record_round_trip(full_run):
    name = json.loads((full_run / "per_episode.jsonl").read_text().splitlines()[1])["episode"]
    trace = load_trace(full_run, name, "cv")
    assert trace.planner == "cv" and trace.map.drivable is not None
    assert facts(trace) == {k: v for k, v in read_facts(full_run, name, "cv").items()
                            if k in facts(trace)}  # fmt: skip


def test_learned_rows_drive(tmp_path):
    """A world-model row (micro checkpoint): the oracle MPC plans on the world's own
    prediction and its controls drive the ego."""
    from occplan.sim.rows import build_rows

    ckpt = write_micro_checkpoint(tmp_path / "micro.safetensors")
    rows = build_rows(("oracle-mpc",), checkpoint=str(ckpt))
    world = ReactiveSynthWorld(0, 3, "val", kinds=("stopped_vehicle",), duration=0.5)
    for name, planner in rows.items():
        trace = run_episode(world, planner, SimConfig(duration=0.5))
        assert trace.planner == name and len(trace.plans) == 1
        assert planner.control_dt == pytest.approx(0.1)
        assert planner.last.occupancy == "gt" and planner.last.mpc is not None
        assert np.all(np.isfinite(trace.ego))
    _check_replan_obstacles(trace, planner.planner.config.costmap_for("gt"), tmp_path)


def _check_replan_obstacles(trace, maps, tmp_path):
    """The MPC row's cost-map obstacles are recorded per replan in its planning frame
    (every road user on the observed grid stands on a cell the observed map marks), survive
    the record, and the GIF draws them (opaque exactly where a map marks a cell)."""
    from occplan.sim.frames import to_frame, world_ego
    from occplan.sim.records import write_record
    from occplan.viz.sim_gif import obstacle_image, render_episode_gif

    obs = trace.obstacles
    shape, (i0, i1, j0, j1) = maps.shape, maps.observed_cells()  # observed: +-40 m
    assert obs is not None and obs.first.shape == (1, *shape) and len(obs.times) == 7
    cells = (to_frame(world_ego(*obs.pose[0]), trace.agents[0, trace.agent_valid[0], :2])
             - np.array(obs.origin)) // obs.resolution  # fmt: skip
    on_grid = cells[np.all((cells >= (i0, j0)) & (cells < (i1, j1)), axis=1)].astype(int)
    assert len(on_grid) >= 3 and np.all(obs.first[0][on_grid[:, 0], on_grid[:, 1]] == 1)
    write_record(tmp_path, trace)
    back = load_trace(tmp_path, trace.episode, trace.planner).obstacles
    assert np.array_equal(back.first, obs.first) and np.array_equal(back.pose, obs.pose)
    assert back.origin == obs.origin and back.resolution == obs.resolution
    image = obstacle_image(back, 0)
    assert image.shape == (shape[1], shape[0], 4)
    assert np.array_equal(image[..., 3] > 0, obs.first[0].T > 0)
    gif = render_episode_gif(load_trace(tmp_path, trace.episode, trace.planner),
                             tmp_path / "ep.gif")  # fmt: skip
    assert gif.read_bytes()[:6] == b"GIF89a"


def test_episode_gif(full_run, tmp_path):
    from occplan.viz.sim_gif import render_episode_gif

    name = json.loads((full_run / "per_episode.jsonl").read_text().splitlines()[0])["episode"]
    trace = load_trace(full_run, name, "cv")
    assert trace.obstacles is None  # no cost maps: nothing to draw
    out = render_episode_gif(trace, tmp_path / "ep.gif")
    assert out.read_bytes()[:6] == b"GIF89a"


def test_a_simulated_ego_beyond_the_scenery_sees_bare_terrain():
    from occplan.data.synthetic.render import NO_OBJECT, TERRAIN, FrameRenderer, StaticMap

    shape = (500, 500)  # MAP_RES (0.4 m) cells, world x, y in [-100, 100) m
    zeros = np.zeros(shape, np.uint8)
    smap = StaticMap(-100.0, -100.0, np.full(shape, 7, np.uint8),
                     np.full(shape, NO_OBJECT, np.uint8), zeros, zeros)  # fmt: skip
    with pytest.raises(ValueError, match="beyond the static map"):
        FrameRenderer(smap).static_columns(500.0, 0.0, 0.0)
    ground, obj, _, _ = FrameRenderer(smap, beyond_map="terrain").static_columns(500.0, 0.0, 0.0)
    assert np.all(ground == TERRAIN) and np.all(obj == NO_OBJECT)
    inside = FrameRenderer(smap, beyond_map="terrain").static_columns(0.0, 0.0, 0.0)[0]
    np.testing.assert_array_equal(inside, FrameRenderer(smap).static_columns(0.0, 0.0, 0.0)[0])


def test_closed_loop_rows_keep_the_observed_road_the_open_loop_default_does_not():
    from occplan.planner import default_mpc_config, default_planner_config
    from occplan.sim.rows import CLOSED_LOOP_OFFROAD_WEIGHT, CLOSED_LOOP_ROAD, build_rows

    rows = build_rows(("learned", "learned+osqp", "oracle-mpc"))
    for name in ("learned+osqp", "oracle-mpc"):
        assert rows[name].planner.config.road == CLOSED_LOOP_ROAD
        assert rows[name].controller.config.weights.offroad == CLOSED_LOOP_OFFROAD_WEIGHT
    assert rows["learned"].planner.config.road == CLOSED_LOOP_ROAD
    assert not default_planner_config().road.observed
    assert default_mpc_config().weights.offroad != CLOSED_LOOP_OFFROAD_WEIGHT
    # the route candidates and the split tracking are closed-loop settings too
    from dataclasses import replace

    from occplan.sim.rows import (
        CLOSED_LOOP_ALONG_SCALE,
        CLOSED_LOOP_CANDIDATES,
        CLOSED_LOOP_ROUTE_CORRIDOR,
    )

    for name in ("learned+osqp", "oracle-mpc"):
        assert rows[name].planner.config.reference == "candidates"
        assert rows[name].planner.config.candidates == replace(
            CLOSED_LOOP_CANDIDATES, route_corridor=CLOSED_LOOP_ROUTE_CORRIDOR)
        assert "route" in CLOSED_LOOP_CANDIDATES.paths
        assert rows[name].controller.config.weights.along_scale == CLOSED_LOOP_ALONG_SCALE
    assert default_planner_config().reference == "learned"
    assert default_planner_config().candidates.route_corridor is None
    assert default_mpc_config().weights.along_scale == 1.0
    # the gt source's open-loop settings (120 m maps, the protocol box's left row) answer
    # the published metric's raster; the closed-loop oracle plans without them
    oracle = rows["oracle-mpc"].planner.config
    assert oracle.gt_x_range is None and oracle.gt_protocol_margin is None
    assert oracle.costmap_for("gt") == oracle.costmap
    assert default_planner_config().gt_x_range is not None
    assert default_planner_config().gt_protocol_margin is not None


def test_replan_obstacles_are_validated():
    from occplan.errors import DataError
    from occplan.metrics.episode import ReplanObstacles

    good = dict(first=np.zeros((2, 4, 4), np.uint8), times=np.array([0.0, 0.5]),
                pose=np.zeros((2, 3)), origin=(-0.8, -0.8), resolution=0.4)  # fmt: skip
    ReplanObstacles(**good)
    for bad in ({"first": np.zeros((2, 4, 4), np.int64)}, {"pose": np.zeros((1, 3))},
                {"first": np.full((2, 4, 4), 3, np.uint8)}, {"resolution": 0.0}):
        with pytest.raises(DataError, match="ReplanObstacles"):
            ReplanObstacles(**{**good, **bad})


def test_the_mpc_rows_start_from_the_steering_their_plan_drove():
    """A plan made from a steering estimate 0.1 rad off, driven for 0.5 s from the true
    angle by its steering-rate controls: the angle recovered from the observed heading
    change is the true one (to 1 mrad), not the plan's; another episode's plan is never
    used."""
    from controllers import VehicleLimits
    from occplan.sim.rows import _follows, driven_steer
    from occplan.sim.tracking import drive

    limits = VehicleLimits()
    controls = np.array([[0.5, 0.2], [0.5, 0.2], [0.0, -0.1], [0.0, -0.1], [-0.5, 0.0]])

    def roll(steer):
        states = [np.array([0.0, 0.0, 0.0, 8.0, steer])]
        for c in controls:
            states.append(drive(states[-1], c, limits, 0.1))
        return np.stack(states)

    plan, driven = roll(0.0), roll(0.1)  # the MPC's estimate, the true angle
    yaw_change = float(driven[-1, 2] - driven[0, 2])
    steer = driven_steer(plan, yaw_change, limits.wheelbase)
    assert abs(plan[-1, 4] - driven[-1, 4]) > 0.09
    assert abs(steer - driven[-1, 4]) < 1e-3
    assert _follows("ep-a/25", "ep-a/30") and not _follows("ep-a/25", "ep-b/30")
    assert not _follows(None, "ep-a/30") and not _follows("ep-a/30", "ep-a/30")
