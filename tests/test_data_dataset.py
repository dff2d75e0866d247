"""Windowed dataset: both protocols index the frames the spec says; bad input raises DataError."""

from __future__ import annotations

import pickle
import shutil

import numpy as np
import pytest
import torch

from occplan.constants import NUM_FUTURE, NUM_HISTORY
from occplan.data.dataset import WindowDataset
from occplan.data.formats import labels_path, load_infos, load_labels
from occplan.errors import DataError
from occplan.geometry import invert_se3, pose_matrix


def _lidar2global(sample: dict) -> np.ndarray:
    ego = pose_matrix(sample["ego2global_translation"], sample["ego2global_rotation"])
    return ego @ pose_matrix(sample["lidar2ego_translation"], sample["lidar2ego_rotation"])


@pytest.fixture(scope="module")
def infos(synthetic_data):
    return load_infos(synthetic_data.infos_path)


@pytest.mark.parametrize("protocol, window", [("clean", 11), ("occworld", 12)])
def test_window_counts(synthetic_data, infos, protocol, window):
    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path, protocol=protocol)
    assert len(ds) == sum(len(v) - window + 1 for v in infos.values())
    assert ds.index[0] == (next(iter(infos)), 0)
    assert all(0 <= start <= len(infos[scene]) - window for scene, start in ds.index)


def test_clean_protocol_frames(synthetic_data, infos):
    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path, protocol="clean")
    i = 2
    scene, start = ds.index[i]
    s = ds[i]
    samples = infos[scene]
    t = start + NUM_HISTORY - 1
    assert s.token == samples[t]["token"] == s.traj_token and s.frame_index == t
    for k, f in enumerate(range(t - 4, t + 1)):
        lab = load_labels(labels_path(synthetic_data.data_root, scene, samples[f]["token"]))
        np.testing.assert_array_equal(s.history_occ[k], lab.semantics)
        np.testing.assert_array_equal(s.history_command[k], samples[f]["pose_mode"])
    for k, f in enumerate(range(t + 1, t + 1 + NUM_FUTURE)):
        lab = load_labels(labels_path(synthetic_data.data_root, scene, samples[f]["token"]))
        np.testing.assert_array_equal(s.future_occ[k], lab.semantics)
    np.testing.assert_allclose(s.gt_traj, np.cumsum(samples[t]["gt_ego_fut_trajs"], axis=0))
    np.testing.assert_array_equal(s.command, samples[t]["pose_mode"])
    np.testing.assert_allclose(s.agents.boxes, samples[t]["gt_boxes"])
    # history displacement INTO frame f, in frame f's lidar frame, by an independent path:
    # both lidar origins in global, the difference rotated into lidar f
    for k, f in enumerate(range(t - 4, t + 1)):
        if f == 0:
            np.testing.assert_array_equal(s.history_disp[k], 0.0)
            continue
        a, b = _lidar2global(samples[f - 1]), _lidar2global(samples[f])
        expect = b[:3, :3].T @ (b[:3, 3] - a[:3, 3])
        np.testing.assert_allclose(s.history_disp[k], expect[:2], atol=1e-4)
        assert np.linalg.norm(s.history_disp[k]) > 0.5  # the ego moves between frames


def test_clean_future_poses_match_the_gt_trajectory(synthetic_data):
    """future_poses (loader, from ego2global) and gt_traj (writer) describe one motion."""
    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path, load_future_occ=False)
    for i in (0, len(ds) - 1):
        s = ds[i]
        assert s.future_occ is None
        lidar_origin_in_t = invert_se3(s.lidar2ego) @ s.future_poses @ s.lidar2ego  # (6, 4, 4)
        np.testing.assert_allclose(lidar_origin_in_t[:, :2, 3], s.gt_traj, atol=1e-3)
        np.testing.assert_allclose(s.history_poses[-1], np.eye(4), atol=1e-9)


def test_occworld_protocol_frames(synthetic_data, infos):
    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path, protocol="occworld")
    i = 1
    scene, start = ds.index[i]
    s = ds[i]
    samples = infos[scene]
    rel = np.stack([samples[start + k]["gt_ego_fut_trajs"][0] for k in range(12)])
    np.testing.assert_allclose(s.history_disp, rel[0:5])
    np.testing.assert_allclose(s.gt_traj, np.cumsum(rel[5:11], axis=0), atol=1e-6)
    assert s.token == samples[start + 4]["token"]
    assert s.traj_token == samples[start + 5]["token"]
    np.testing.assert_allclose(s.agents.boxes, samples[start + 5]["gt_boxes"])
    np.testing.assert_array_equal(s.command, samples[start + 5]["pose_mode"])
    for k in range(NUM_FUTURE):
        tok = samples[start + 5 + k]["token"]
        lab = load_labels(labels_path(synthetic_data.data_root, scene, tok))
        np.testing.assert_array_equal(s.future_occ[k], lab.semantics)
    lab = load_labels(labels_path(synthetic_data.data_root, scene, samples[start]["token"]))
    np.testing.assert_array_equal(s.history_occ[0], lab.semantics)


def test_torch_adapter(synthetic_data):
    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path).torch_dataset()
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["history_occ"].shape == (2, 5, 200, 200, 16)
    assert batch["history_occ"].dtype == torch.int64
    assert batch["future_occ"].shape == (2, 6, 200, 200, 16)
    assert batch["gt_traj"].shape == (2, 6, 2) and batch["command"].shape == (2, 3)


def test_bad_inputs(synthetic_data, infos, tmp_path):
    root, path = synthetic_data.data_root, synthetic_data.infos_path
    with pytest.raises(DataError, match="protocol"):
        WindowDataset(root, path, protocol="future")
    with pytest.raises(DataError, match="no 'gts' directory"):
        WindowDataset(tmp_path, path)
    # a scene too short for a window
    scene = next(iter(infos))
    short = tmp_path / "short.pkl"
    short.write_bytes(pickle.dumps({"infos": {scene: infos[scene][:8]}}))
    with pytest.raises(DataError, match=r"has 8 frames.*needs at least 11") as err:
        WindowDataset(root, short)
    assert str(short) in str(err.value)
    with pytest.raises(DataError, match="no scene is long enough"):
        WindowDataset(root, short, skip_short=True)
    # a missing labels file is named when the window is read
    copy_root = tmp_path / "copy"
    shutil.copytree(root / "gts" / scene, copy_root / "gts" / scene)
    one = tmp_path / "one.pkl"
    one.write_bytes(pickle.dumps({"infos": {scene: infos[scene]}}))
    gone = labels_path(copy_root, scene, infos[scene][2]["token"])
    gone.unlink()
    ds = WindowDataset(copy_root, one)
    with pytest.raises(DataError, match="not found") as err:
        ds[0]
    assert str(gone) in str(err.value)
    with pytest.raises(IndexError):
        ds[len(ds)]
