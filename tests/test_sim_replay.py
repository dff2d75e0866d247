"""Log replay: the expert reproduces the log, the re-rendered frames the logged ones."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from occplan.data.formats import labels_path, load_infos, load_infos_file, load_labels
from occplan.data.types import Trajectory
from occplan.errors import DataError
from occplan.metrics.closed_loop import score_episode
from occplan.metrics.episode import DrivableRaster
from occplan.planners import AbstractPlanner, ConstantVelocityPlanner, PlannerOutput
from occplan.sim import SimConfig, run_episode
from occplan.sim.frames import box_centre
from occplan.sim.records import load_trace, write_record
from occplan.sim.replay import LogReplayWorld
from occplan.sim.runner import SimSettings, run_sim

DURATION = 2.0  # [s]: the conftest scenes have 14 keyframes (2 s of history + up to 4.5 s)
LONG = 4.0  # [s]: long enough to swerve off a multi-lane road


@pytest.fixture(scope="module")
def world(synthetic_data):
    scene = sorted(load_infos(synthetic_data.infos_path))[0]
    return LogReplayWorld(synthetic_data.data_root, synthetic_data.infos_path, scene, DURATION)


def test_expert_replay_reproduces_the_log(world):
    trace = run_episode(world, None, SimConfig(DURATION))
    log = np.concatenate([world.ego_log, np.zeros((len(world.ego_log), 1))], axis=1)
    np.testing.assert_array_equal(trace.ego[::5, :3], box_centre(log)[4:, :3])  # each keyframe
    np.testing.assert_array_equal(trace.ego, trace.expert)
    # the agents at each keyframe are the logged boxes
    for k in (4, 6, 8):
        states = trace.agents[(k - 4) * 5][trace.agent_valid[(k - 4) * 5]]
        logged = world._global_boxes(k)
        assert len(states) == len(logged)
        d = np.linalg.norm(states[:, None, :2] - logged[None, :, :2], axis=-1)
        assert d.min(axis=1).max() < 1e-9


def test_frames_rerendered_at_the_logged_pose_equal_the_log(world, synthetic_data):
    world.reset()
    for k in (4, 7):
        world.step_idx = k * 5
        sem = world.render(world.expert_state(k * 5))
        ref = load_labels(labels_path(synthetic_data.data_root, world.name,
                                      world.frames[k]["token"])).semantics  # fmt: skip
        assert (sem == ref).mean() > 0.999


def test_a_planner_drives_the_log(world):
    trace = run_episode(world, ConstantVelocityPlanner(), SimConfig(DURATION))
    assert len(trace.plans) == 4 and np.all(np.isfinite(trace.ego))
    assert isinstance(trace.map.drivable, DrivableRaster) and trace.kind == "log"


class _Verge(AbstractPlanner):
    """Swerves 8 m to the right within 3 s: off any road lane."""

    name = "verge"

    def compute_plan(self, observation):
        t = np.arange(1, 7) / 6.0
        return PlannerOutput(Trajectory(np.stack([8.0 * t**2, 12.0 * t], axis=1)))


def test_the_log_s_road_is_scored(synthetic_data, tmp_path):
    """The drivable area of a log is the road it shows: the replayed expert complies, a
    planner that swerves off the road does not, and the raster survives the record."""
    scene = sorted(load_infos(synthetic_data.infos_path))[0]
    world = LogReplayWorld(synthetic_data.data_root, synthetic_data.infos_path, scene,
                           LONG)  # fmt: skip
    road = world.drivable_raster()
    assert 0.02 < road.mask.mean() < 0.9
    expert = score_episode(run_episode(world, None, SimConfig(LONG)))
    verge = run_episode(world, _Verge(), SimConfig(LONG))
    assert expert.drivable_compliance == 1.0
    assert score_episode(verge).drivable_compliance == 0.0
    write_record(tmp_path, verge)
    back = load_trace(tmp_path, verge.episode, verge.planner).map.drivable
    assert isinstance(back, DrivableRaster) and np.array_equal(back.mask, road.mask)
    assert back.origin == road.origin and back.resolution == road.resolution


def test_a_dataset_without_agent_futures_is_refused(synthetic_data, tmp_path):
    data = load_infos_file(synthetic_data.infos_path)
    for samples in data["infos"].values():
        for s in samples:
            s.pop("gt_agent_fut_trajs")
    bad = tmp_path / "infos.pkl"
    bad.write_bytes(pickle.dumps(data))
    scene = sorted(data["infos"])[0]
    with pytest.raises(DataError, match="gt_agent_fut_trajs") as err:
        LogReplayWorld(synthetic_data.data_root, bad, scene, DURATION)
    assert "\n" not in str(err.value)
    out = tmp_path / "out"
    with pytest.raises(DataError, match="gt_agent_fut_trajs"):
        run_sim(SimSettings(scenes=1, duration=DURATION, rows=("expert",),
                            data=str(synthetic_data.data_root), infos=str(bad)), out,
                progress=False)  # fmt: skip
    assert not list((out / "records").glob("*")) if (out / "records").exists() else True
