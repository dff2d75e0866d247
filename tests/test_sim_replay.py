"""Log replay: the expert reproduces the log, the re-rendered frames the logged ones."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from occplan.data.formats import labels_path, load_infos, load_infos_file, load_labels
from occplan.errors import DataError
from occplan.planners import ConstantVelocityPlanner
from occplan.sim import SimConfig, run_episode
from occplan.sim.frames import box_centre
from occplan.sim.replay import LogReplayWorld
from occplan.sim.runner import SimSettings, run_sim

DURATION = 2.0  # [s]: the conftest scenes have 14 keyframes (2 s of history + up to 4.5 s)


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
    assert trace.map.drivable is None and trace.kind == "log"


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
