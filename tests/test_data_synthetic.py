"""Synthetic world: determinism, idempotent writing, the expert's guarantees, agent conventions.

The expert checks are re-done here from what was WRITTEN (occupancy labels and the
info pickle), independently of the shapely checks the simulator runs.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import shapely

from occplan.constants import (
    DETECTION_NAMES,
    DRIVEABLE_SURFACE,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    FREE,
    GRID_SHAPE,
    KEYFRAME_DT,
    LIDAR2EGO_TRANSLATION,
    LIDARSEG_HUMAN,
    LIDARSEG_VEHICLE,
    MANMADE,
    PEDESTRIAN,
)
from occplan.data.formats import labels_path, load_infos, load_infos_file, load_labels
from occplan.data.synthetic import DEFAULT_KINDS, generate_dataset, generate_scene
from occplan.data.synthetic.render import FrameRenderer, StaticMap
from occplan.data.types import AgentSet
from occplan.geometry import lidar2ego_matrix, pose_matrix, voxel_centers

AGENT_CLASSES = np.arange(1, 11)  # barrier .. truck: every annotated object class


@pytest.fixture(scope="module")
def extra_scenes():
    """A left/right turn and a lane closure, in memory (deterministic seeds, see ids)."""
    return {
        "turn": generate_scene(11, 0, "val", 20),
        "lane_closure": generate_scene(9, 0, "val", 16),
    }


def _scenes(synthetic_data, extra_scenes):
    infos = load_infos(synthetic_data.infos_path)
    out = []
    for name, samples in infos.items():
        labels = [
            load_labels(labels_path(synthetic_data.data_root, name, s["token"])) for s in samples
        ]
        out.append((name, samples, labels))
    out += [(g.name, g.infos, g.labels) for g in extra_scenes.values()]
    return out


def _ego_footprint_columns() -> np.ndarray:
    """bool (X, Y): columns whose centre lies inside the ego box (ego frame)."""
    cx, cy = np.meshgrid(voxel_centers(0), voxel_centers(1), indexing="ij")
    return (np.abs(cx - EGO_REAR_AXLE_TO_CENTER) <= EGO_LENGTH / 2) & (np.abs(cy) <= EGO_WIDTH / 2)


def test_expert_never_collides_and_stays_on_the_road(synthetic_data, extra_scenes):
    foot = _ego_footprint_columns()
    assert foot.sum() > 30
    for name, samples, labels in _scenes(synthetic_data, extra_scenes):
        for s, lab in zip(samples, labels, strict=True):
            cols = lab.semantics[foot]  # (n, Z)
            assert not np.isin(cols[:, 3:], AGENT_CLASSES).any(), f"{name}: agent in ego footprint"
            assert np.all(cols[:, 1:3] == DRIVEABLE_SURFACE), f"{name}: ego off the road"
            # and against the annotated boxes, in the lidar frame, with the yaw_s convention
            ego = shapely.box(
                -EGO_WIDTH / 2,
                EGO_REAR_AXLE_TO_CENTER - EGO_LENGTH / 2,
                EGO_WIDTH / 2,
                EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2,
            )
            ego = shapely.affinity.translate(ego, 0.0, -LIDAR2EGO_TRANSLATION[0])
            agents = AgentSet.from_info(s)
            for box, yaw in zip(agents.boxes, agents.yaw_lidar, strict=True):
                c, si = np.cos(yaw), np.sin(yaw)
                hl, hw = box[4] / 2, box[3] / 2  # l along the heading, w across
                corners = [
                    (box[0] + c * a - si * b, box[1] + si * a + c * b)
                    for a, b in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
                ]
                assert not ego.intersects(shapely.Polygon(corners)), f"{name}: box overlap"


def test_expert_respects_kinematic_limits(synthetic_data, extra_scenes):
    for name, samples, _ in _scenes(synthetic_data, extra_scenes):
        xy = np.array([s["ego2global_translation"][:2] for s in samples])
        v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / KEYFRAME_DT
        a = np.diff(v) / KEYFRAME_DT
        assert v.max() < 16.0, name
        assert a.min() > -6.5 and a.max() < 3.0, f"{name}: accel {a.min():.2f}..{a.max():.2f}"


def test_scenarios_behave_as_named(extra_scenes):
    turn = extra_scenes["turn"]
    cmds = [int(np.argmax(s["pose_mode"])) for s in turn.infos]
    assert turn.kind == "turn" and ({0, 1} & set(cmds)), "a turn scene must issue right/left"
    closure = extra_scenes["lane_closure"]
    assert closure.kind == "lane_closure" and closure.sim.lane_changes >= 1
    names = {str(n) for s in closure.infos for n in s["gt_names"]}
    assert {"traffic_cone", "barrier", "construction_vehicle"} <= names


def test_scene_kinds_round_robin_and_metadata(synthetic_data):
    meta = load_infos_file(synthetic_data.infos_path)["metadata"]
    kinds = list(meta["scenarios"].values())
    assert kinds == [DEFAULT_KINDS[i % len(DEFAULT_KINDS)] for i in range(len(kinds))]
    assert "kinds" not in meta["generator"] and "traffic" not in meta["generator"]


def test_agents_written_with_the_real_conventions(synthetic_data):
    infos = load_infos(synthetic_data.infos_path)
    moving = 0
    for samples in infos.values():
        for s in samples:
            agents = AgentSet.from_info(s)
            assert set(agents.names) <= set(DETECTION_NAMES)
            t = agents.lidarseg_type
            human = (t >= LIDARSEG_HUMAN.start) & (t < LIDARSEG_HUMAN.stop)
            vehicle = (t >= LIDARSEG_VEHICLE.start) & (t < LIDARSEG_VEHICLE.stop)
            assert np.all(human == (agents.names == "pedestrian"))
            is_obj = np.isin(agents.names, ["barrier", "traffic_cone"])
            assert np.all(vehicle | human | is_obj)
            # box centre z: standing on the ground, lidar 1.84 m up
            np.testing.assert_allclose(
                agents.boxes[:, 2], agents.boxes[:, 5] / 2 - LIDAR2EGO_TRANSLATION[2], atol=1e-6
            )
            # the heading from yaw_s points along the motion of moving agents
            step = agents.fut_trajs[:, 0]
            fast = (np.linalg.norm(step, axis=1) > 1.0) & (agents.fut_masks[:, 0] > 0)
            if fast.any():
                motion = np.arctan2(step[fast, 1], step[fast, 0])
                err = np.angle(np.exp(1j * (motion - agents.yaw_lidar[fast])))
                assert np.all(np.abs(err) < 0.35)
                moving += int(fast.sum())
            feat = np.asarray(s["gt_agent_lcf_feat"])
            np.testing.assert_allclose(feat[:, 2], agents.yaw_lidar, atol=1e-5)
            assert np.all(agents.valid == (np.asarray(s["num_lidar_pts"]) > 0))
    assert moving > 20


def test_masks_model_visibility(synthetic_data):
    infos = load_infos(synthetic_data.infos_path)
    name, samples = next(iter(infos.items()))
    lab = load_labels(labels_path(synthetic_data.data_root, name, samples[3]["token"]))
    for mask in (lab.mask_lidar, lab.mask_camera):
        share = mask.mean()
        assert 0.05 < share < 0.9  # neither all ones nor empty
        assert not mask[:, :, 0].any()  # below the ground surface
        assert not mask[_ego_footprint_columns()].any()  # the ego's own body
    assert lab.mask_lidar[lab.semantics == DRIVEABLE_SURFACE].mean() > 0.3


def test_visibility_occlusion_by_a_wall():
    """Hand-made scene: a wall 10 m ahead hides the ground behind it, not the ground before it."""
    empty = np.zeros((2, 2), np.uint8)
    renderer = FrameRenderer(StaticMap(0.0, 0.0, empty, empty, empty, empty))
    sem = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    sem[:, :, 1:3] = DRIVEABLE_SURFACE
    wall_i = 125  # x centre = 10.2 m
    sem[wall_i, 90:111, 3:15] = MANMADE  # 8 m wide, up to 4.6 m
    lidar, camera = renderer.visibility(sem)
    for mask in (lidar, camera):
        assert mask[115, 100, 2] == 1  # ground at x = 6.2 m, in front of the wall
        assert mask[wall_i, 100, 5] == 1  # the wall's face
        assert mask[150, 100, 2] == 0  # ground at x = 20.2 m, behind the wall
        assert mask[150, 100, 10] == 0
        assert mask[150, 150, 2] == 1  # ground off to the side is not hidden
    # a 2 m x 2 m object 14 m away at 48 deg hides the ground twice as far along that ray
    sem[123:128, 123:128, 3:7] = PEDESTRIAN
    lidar, _ = renderer.visibility(sem)
    assert lidar[148, 151, 2] == 0 and lidar[148, 60, 2] == 1


def test_generation_is_deterministic(synthetic_data):
    infos = load_infos(synthetic_data.infos_path)
    name = next(iter(infos))
    again = generate_scene(0, synthetic_data.seed, "val", synthetic_data.num_frames)
    assert again.name == name
    for s, s2, lab2 in zip(infos[name], again.infos, again.labels, strict=True):
        assert s["token"] == s2["token"]
        np.testing.assert_array_equal(s["gt_boxes"], s2["gt_boxes"])
        lab = load_labels(labels_path(synthetic_data.data_root, name, s["token"]))
        np.testing.assert_array_equal(lab.semantics, lab2.semantics)
        np.testing.assert_array_equal(lab.mask_camera, lab2.mask_camera)


def test_dataset_writing_is_idempotent_and_complete(tmp_path):
    path = generate_dataset(tmp_path, 1, 3, seed=5, split="train")
    files = sorted((tmp_path / "gts").rglob("labels.npz"))
    assert len(files) == 3 and not (tmp_path / ".synth").exists()
    stamps = [f.stat().st_mtime_ns for f in files]
    before = load_infos(path)
    assert generate_dataset(tmp_path, 1, 3, seed=5, split="train") == path
    assert [f.stat().st_mtime_ns for f in files] == stamps  # complete scenes are kept
    after = load_infos(path)
    assert [s["token"] for s in after["synth-train-s5-0000"]] == [
        s["token"] for s in before["synth-train-s5-0000"]
    ]
    # lidar2ego is the real nuScenes extrinsic
    s = after["synth-train-s5-0000"][0]
    np.testing.assert_allclose(
        pose_matrix(s["lidar2ego_translation"], s["lidar2ego_rotation"]),
        lidar2ego_matrix(),
        atol=1e-9,
    )


def _occupied_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    p, g = pred != FREE, gt != FREE
    return float((p & g).sum() / (p | g).sum())


def test_ego_motion_explains_most_of_the_change(synthetic_data):
    """Warping the current frame with the GT ego motion beats Copy & Paste clearly (3 s ahead)."""
    from occplan.data.dataset import WindowDataset
    from occplan.data.types import warp_occupancy

    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path)
    for i in (0, len(ds) - 1):
        s = ds[i]
        cur, gt = s.history_occ[-1], s.future_occ[-1]
        warped = warp_occupancy(cur, s.future_poses[-1])
        assert _occupied_iou(warped, gt) > _occupied_iou(cur, gt) + 0.1


def _digest(obj, h=None) -> str:
    """sha256 of nested dicts / lists / arrays / scalars (sorted keys; dtype, shape, bytes)."""
    h = hashlib.sha256() if h is None else h
    if isinstance(obj, dict):
        h.update(b"{")
        for k in sorted(obj, key=str):
            h.update(repr(k).encode())
            _digest(obj[k], h)
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for v in obj:
            _digest(v, h)
        h.update(b"]")
    elif isinstance(obj, np.ndarray):
        h.update(f"{obj.dtype.str}{obj.shape}".encode())
        h.update(np.ascontiguousarray(obj).tobytes())
    else:
        h.update(repr(obj).encode())
    return h.hexdigest()


# Digests of the DEFAULT (urban) synthetic output, computed with the generator as it was
# before the traffic kinds were added (the shipped model was trained on this world, and the
# demo / headline tables are measured on it): the conftest split (3 scenes x 14 frames,
# seed 0, val: info pickle incl. metadata + every labels array), the lane-closure and turn
# scenes of ``extra_scenes`` and scene 4 (follow) of seed 0 at 10 frames. A change here
# means existing datasets and the shipped checkpoint's world changed: regenerate and retrain
# on purpose, then update these constants. Updated once, for generator version 2 (issue 31):
# agent velocity, agent futures past the end of a track and the goal class follow the
# nuScenes / VAD definitions; occupancy labels, ego poses / futures / commands and boxes are
# bit-identical to version 1.
DEFAULT_SPLIT_DIGEST = "3cb3d1668d5e6b24b22b380e89c8619a9bd8bdb36e09e9765495c0465586d95e"
DEFAULT_SCENE_DIGESTS = {
    "lane_closure": "04d49567a84a4022d5dff6eb44817861fdb398ad0c3619c6afdfd2e5665460f1",
    "turn": "55dd1e4aaf57ef62e158054f5d1110fa275738f4a95f4b0f2c809c76bfc700b7",
    "follow": "ef230e85a7d3c365b8ad3a7fe1e2bfbe1b930d8375cc2e8870f1196608f270a8",
}


def _scene_digest(g) -> str:
    labels = [[lab.semantics, lab.mask_lidar, lab.mask_camera] for lab in g.labels]
    return _digest([g.name, g.kind, g.layout, g.attempts, g.infos, labels])


def test_default_output_is_unchanged(synthetic_data, extra_scenes):
    data = load_infos_file(synthetic_data.infos_path)
    h = hashlib.sha256()
    _digest(data, h)
    for name, samples in data["infos"].items():
        for s in samples:
            lab = load_labels(labels_path(synthetic_data.data_root, name, s["token"]))
            _digest([lab.semantics, lab.mask_lidar, lab.mask_camera], h)
    assert h.hexdigest() == DEFAULT_SPLIT_DIGEST
    scenes = {**extra_scenes, "follow": generate_scene(4, 0, "val", 10)}
    assert {k: _scene_digest(g) for k, g in scenes.items()} == DEFAULT_SCENE_DIGESTS
