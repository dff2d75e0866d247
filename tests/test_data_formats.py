"""Occ3D labels.npz and info-pickle I/O: round trips, the command rule, every bad-input case."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from occplan.constants import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT, COMMAND_NAMES, GRID_SHAPE
from occplan.data.formats import (
    OccLabels,
    command_from_traj,
    infos_path,
    labels_path,
    load_infos,
    load_labels,
    save_infos,
    save_labels,
)
from occplan.errors import DataError


def _labels(seed: int = 0) -> OccLabels:
    rng = np.random.default_rng(seed)
    return OccLabels(
        semantics=rng.integers(0, 18, GRID_SHAPE, dtype=np.uint8),
        mask_lidar=rng.integers(0, 2, GRID_SHAPE, dtype=np.uint8),
        mask_camera=rng.integers(0, 2, GRID_SHAPE, dtype=np.uint8),
    )


def _sample(n_agents: int = 2, token: str = "tok0") -> dict:
    rng = np.random.default_rng(1)
    return {
        "token": token,
        "gt_ego_fut_trajs": rng.normal(size=(6, 2)).astype(np.float32),
        "gt_ego_fut_masks": np.ones(6, dtype=np.float32),
        "pose_mode": np.array([0.0, 0.0, 1.0], dtype=np.float32),
        "gt_boxes": rng.normal(size=(n_agents, 7)),
        "gt_names": np.array(["car", "pedestrian"][:n_agents]),
        "valid_flag": np.ones(n_agents, dtype=bool),
        "num_lidar_pts": np.full(n_agents, 10, dtype=np.int64),
        "gt_velocity": np.full((n_agents, 2), np.nan),  # NaN allowed here (spec)
        "gt_agent_fut_trajs": rng.normal(size=(n_agents, 12)).astype(np.float32),
        "gt_agent_fut_masks": np.ones((n_agents, 6), dtype=np.float32),
        "gt_agent_fut_yaw": np.zeros((n_agents, 6), dtype=np.float32),
        "gt_agent_lcf_feat": np.zeros((n_agents, 9), dtype=np.float32),
        "ego2global_translation": [600.0, 1600.0, 0.0],
        "ego2global_rotation": [1.0, 0.0, 0.0, 0.0],
        "lidar2ego_translation": [0.943713, 0.0, 1.84023],
        "lidar2ego_rotation": [0.7071068, 0.0, 0.0, -0.7071068],
    }


def test_labels_round_trip_and_layout(tmp_path):
    lab = _labels()
    path = labels_path(tmp_path, "scene-0001", "abc")
    assert path == tmp_path / "gts" / "scene-0001" / "abc" / "labels.npz"
    save_labels(path, lab)
    with np.load(path) as npz:  # plain numpy reads it, keys in the Occ3D order
        assert npz.files == ["semantics", "mask_lidar", "mask_camera"]
    back = load_labels(path)
    for key in ("semantics", "mask_lidar", "mask_camera"):
        np.testing.assert_array_equal(getattr(back, key), getattr(lab, key))
    assert [p.name for p in path.parent.iterdir()] == ["labels.npz"]  # no temp file left


def _write_npz(path, **arrays):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


@pytest.mark.parametrize(
    "mutate, expect",
    [
        (lambda a: a.pop("mask_camera"), "missing array"),
        (lambda a: a.update(semantics=a["semantics"][:, :, :8]), "shape"),
        (lambda a: a.update(semantics=a["semantics"].astype(np.int64)), "dtype"),
        (lambda a: a["semantics"].__setitem__((0, 0, 0), 18), "class id 18"),
        (lambda a: a["mask_lidar"].__setitem__((0, 0, 0), 2), "0/1"),
    ],
)
def test_load_labels_rejects_bad_arrays(tmp_path, mutate, expect):
    lab = _labels()
    arrays = {k: getattr(lab, k).copy() for k in ("semantics", "mask_lidar", "mask_camera")}
    mutate(arrays)
    path = tmp_path / "labels.npz"
    _write_npz(path, **arrays)
    with pytest.raises(DataError, match=expect) as err:
        load_labels(path)
    assert str(path) in str(err.value)


def test_load_labels_missing_and_corrupt_file(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_labels(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="not a readable"):
        load_labels(bad)


def test_infos_round_trip(tmp_path):
    infos = {"scene-a": [_sample(token="t0"), _sample(token="t1")], "scene-b": [_sample(0, "t2")]}
    path = infos_path(tmp_path, "val")
    assert path.name == "nuscenes_infos_val_temporal_v3_scene.pkl"
    save_infos(path, infos, metadata={"version": "x"})
    back = load_infos(path)
    assert list(back) == ["scene-a", "scene-b"]
    for scene in infos:
        for a, b in zip(infos[scene], back[scene], strict=True):
            assert a.keys() == b.keys()
            for k in a:
                np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))


def _dump(path, data):
    path.write_bytes(pickle.dumps(data))
    return path


@pytest.mark.parametrize(
    "mutate, expect",
    [
        (lambda s: s.pop("gt_ego_fut_trajs"), "missing required key.*gt_ego_fut_trajs"),
        (lambda s: s.update(ego2global_translation=[np.nan, 0.0, 0.0]), "ego2global_translation"),
        (lambda s: s.update(ego2global_rotation=[2.0, 0.0, 0.0, 0.0]), "unit quaternion"),
        (lambda s: s.update(pose_mode=np.array([1.0, 1.0, 0.0])), "not one-hot"),
        (lambda s: s.update(pose_mode=np.array([0.0, 0.0, 0.0])), "not one-hot"),
        (lambda s: s.update(gt_boxes=np.zeros((2, 9))), "gt_boxes.*shape"),
        (lambda s: s.update(gt_names=np.array(["car"])), "gt_names.*rows"),
        (lambda s: s.update(gt_ego_fut_trajs=np.zeros((5, 2), np.float32)), "gt_ego_fut_trajs"),
        (lambda s: s.update(gt_agent_fut_trajs=np.full((2, 12), np.nan)), "non-finite"),
        (lambda s: s.update(token=""), "token"),
    ],
)
def test_load_infos_rejects_bad_samples(tmp_path, mutate, expect):
    sample = _sample()
    mutate(sample)
    path = _dump(tmp_path / "infos.pkl", {"infos": {"scene-a": [sample]}})
    with pytest.raises(DataError, match=expect) as err:
        load_infos(path)
    assert str(path) in str(err.value) and "scene-a" in str(err.value)


@pytest.mark.parametrize(
    "data, expect",
    [
        ({"samples": []}, "expected a dict with key 'infos'"),
        ([1, 2], "expected a dict with key 'infos'"),
        ({"infos": {}}, "no scenes"),
        ({"infos": {"s": []}}, "non-empty list"),
        ({"infos": [1]}, "must map scene name"),
    ],
)
def test_load_infos_rejects_bad_top_level(tmp_path, data, expect):
    path = _dump(tmp_path / "infos.pkl", data)
    with pytest.raises(DataError, match=expect):
        load_infos(path)


def test_load_infos_missing_and_not_pickle(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_infos(tmp_path / "none.pkl")
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(DataError, match="not a readable pickle"):
        load_infos(bad)


def test_save_infos_validates_before_writing(tmp_path):
    sample = copy.deepcopy(_sample())
    sample.pop("pose_mode")
    path = tmp_path / "infos.pkl"
    with pytest.raises(DataError, match="pose_mode"):
        save_infos(path, {"s": [sample]})
    assert not path.exists()


@pytest.mark.parametrize(
    "x, expected",
    [
        (2.0, CMD_RIGHT),
        (5.3, CMD_RIGHT),
        (1.999, CMD_STRAIGHT),
        (0.0, CMD_STRAIGHT),
        (-1.999, CMD_STRAIGHT),
        (-2.0, CMD_LEFT),
        (-7.0, CMD_LEFT),
    ],
)
def test_command_rule_threshold_and_order(x, expected):
    cum = np.zeros((6, 2))
    cum[:, 1] = np.linspace(2, 12, 6)  # moving forward (lidar y)
    cum[-1, 0] = x  # only the step-6 lateral position matters
    cmd = command_from_traj(cum)
    assert cmd.dtype == np.float32 and cmd.sum() == 1.0
    assert int(np.argmax(cmd)) == expected
    assert COMMAND_NAMES == ("right", "left", "straight")
