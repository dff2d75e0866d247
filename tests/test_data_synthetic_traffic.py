"""Traffic scenario kinds (highway, dense, merge, stop_and_go, turn_across) and kind selection.

The expert's guarantees are re-checked from what was WRITTEN (labels and boxes), as in
test_data_synthetic.py; the scenes are tiny (8 frames) so every kind is covered fast.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from occplan.cli import main
from occplan.constants import (
    DETECTION_NAMES,
    DRIVEABLE_SURFACE,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    KEYFRAME_DT,
    LIDAR2EGO_TRANSLATION,
    LIDARSEG_VEHICLE,
)
from occplan.data.check import SPEED_BIN_EDGES, check_dataset
from occplan.data.formats import labels_path, load_infos, load_infos_file, load_labels
from occplan.data.synthetic import (
    DEFAULT_KINDS,
    MIXES,
    SCENARIO_KINDS,
    TRAFFIC_KINDS,
    URBAN_KINDS,
    generate_dataset,
    generate_scene,
    resolve_kinds,
)
from occplan.data.synthetic.sim import _wave_update
from occplan.data.synthetic.world import Agent
from occplan.data.types import AgentSet
from occplan.errors import ConfigError
from occplan.geometry import voxel_centers

FRAMES = 8
AGENT_CLASSES = np.arange(1, 11)


@pytest.fixture(scope="module")
def traffic_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("traffic_val")
    path = generate_dataset(
        root, len(TRAFFIC_KINDS), FRAMES, seed=0, split="val", kinds=TRAFFIC_KINDS
    )
    return root, path


def test_every_traffic_kind_generates_and_passes_the_check(traffic_data):
    root, path = traffic_data
    summary = check_dataset(root, path)
    assert summary.scenarios == {k: 1 for k in TRAFFIC_KINDS}
    assert set(summary.speeds) == set(TRAFFIC_KINDS)
    assert all(int(h.sum()) == FRAMES - 1 for h in summary.speeds.values())
    fast = np.searchsorted(SPEED_BIN_EDGES, 15.0)  # every highway sample at >= 15 m/s
    assert summary.speeds["highway"][fast:].sum() == FRAMES - 1
    meta = load_infos_file(path)["metadata"]
    assert meta["generator"]["kinds"] == list(TRAFFIC_KINDS)
    assert "highway_speed" in meta["generator"]["traffic"]
    stamps = [f.stat().st_mtime_ns for f in sorted((root / "gts").rglob("labels.npz"))]
    again = generate_dataset(
        root, len(TRAFFIC_KINDS), FRAMES, seed=0, split="val", kinds=TRAFFIC_KINDS
    )
    assert again == path  # complete scenes are kept
    assert [f.stat().st_mtime_ns for f in sorted((root / "gts").rglob("labels.npz"))] == stamps
    names = {
        str(n) for samples in load_infos(path).values() for s in samples for n in s["gt_names"]
    }
    assert "truck" in names and "car" in names


def _ego_box_lidar() -> shapely.Polygon:
    ego = shapely.box(
        -EGO_WIDTH / 2,
        EGO_REAR_AXLE_TO_CENTER - EGO_LENGTH / 2,
        EGO_WIDTH / 2,
        EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2,
    )
    return shapely.affinity.translate(ego, 0.0, -LIDAR2EGO_TRANSLATION[0])


def test_expert_never_collides_and_stays_on_the_road(traffic_data):
    root, path = traffic_data
    cx, cy = np.meshgrid(voxel_centers(0), voxel_centers(1), indexing="ij")
    foot = (np.abs(cx - EGO_REAR_AXLE_TO_CENTER) <= EGO_LENGTH / 2) & (np.abs(cy) <= EGO_WIDTH / 2)
    ego = _ego_box_lidar()
    for name, samples in load_infos(path).items():
        for s in samples:
            cols = load_labels(labels_path(root, name, s["token"])).semantics[foot]
            assert not np.isin(cols[:, 3:], AGENT_CLASSES).any(), f"{name}: agent in ego footprint"
            assert np.all(cols[:, 1:3] == DRIVEABLE_SURFACE), f"{name}: ego off the road"
            agents = AgentSet.from_info(s)
            for box, yaw in zip(agents.boxes, agents.yaw_lidar, strict=True):
                c, si = np.cos(yaw), np.sin(yaw)
                hl, hw = box[4] / 2, box[3] / 2
                corners = [
                    (box[0] + c * a - si * b, box[1] + si * a + c * b)
                    for a, b in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
                ]
                assert not ego.intersects(shapely.Polygon(corners)), f"{name}: box overlap"
        xy = np.array([s["ego2global_translation"][:2] for s in samples])
        v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / KEYFRAME_DT
        assert v.max() < 34.0 and np.diff(v).min() / KEYFRAME_DT > -6.5, name


def test_traffic_scene_is_deterministic(traffic_data):
    root, path = traffic_data
    infos = load_infos(path)
    again = generate_scene(1, 0, "val", FRAMES, kinds=TRAFFIC_KINDS)  # index 1: dense
    assert again.kind == "dense"
    for s, s2, lab2 in zip(infos[again.name], again.infos, again.labels, strict=True):
        np.testing.assert_array_equal(s["gt_boxes"], s2["gt_boxes"])
        np.testing.assert_array_equal(s["gt_agent_fut_trajs"], s2["gt_agent_fut_trajs"])
        lab = load_labels(labels_path(root, again.name, s["token"]))
        np.testing.assert_array_equal(lab.semantics, lab2.semantics)
        np.testing.assert_array_equal(lab.mask_lidar, lab2.mask_lidar)


def test_kind_selection():
    assert resolve_kinds() == DEFAULT_KINDS == URBAN_KINDS
    assert resolve_kinds(mix="all") == SCENARIO_KINDS == URBAN_KINDS + TRAFFIC_KINDS
    assert resolve_kinds("highway, dense") == ("highway", "dense")
    assert set(MIXES) == {"urban", "traffic", "all"}
    for bad in ({"kinds": "highway,warp"}, {"mix": "fast"}, {"kinds": ","}):
        with pytest.raises(ConfigError):
            resolve_kinds(**bad)
    with pytest.raises(ConfigError):
        resolve_kinds("highway", "all")
    with pytest.raises(ConfigError):
        generate_scene(0, 0, "val", 2, kinds=("warp",))


@pytest.mark.parametrize(
    "args, word", [(["--kinds", "highway,warp"], "warp"), (["--mix", "fast"], "fast")]
)
def test_synth_bad_kind_is_one_line_exit_2(tmp_path, capsys, args, word):
    rc = main(["data", "synth", "--out", str(tmp_path), "--scenes", "1", "--quiet", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and word in err
    assert not (tmp_path / "gts").exists()


def test_wave_leader_brakes_holds_and_goes_again():
    a = Agent("car", 4, 1.9, 4.6, 1.6, "wave", v=15.0, v_des=15.0)
    a.params.update(
        state="cruise", t_next=1.0, decel=5.0, v_low=2.0, hold=1.5, period=10.0, v_cruise=15.0
    )
    _wave_update(a, 0.5)
    assert a.params["state"] == "cruise" and a.v_des == 15.0
    _wave_update(a, 1.0)
    assert a.params["state"] == "brake" and a.v_des == 2.0
    a.v = 2.0
    _wave_update(a, 3.6)
    assert a.params["state"] == "hold" and a.params["t_hold"] == pytest.approx(5.1)
    _wave_update(a, 5.2)
    assert a.params["state"] == "cruise" and a.params["t_next"] == pytest.approx(15.2)
    assert a.v_des == 15.0


def test_agents_written_with_the_real_conventions(traffic_data):
    _, path = traffic_data
    fast = 0
    for samples in load_infos(path).values():
        for s in samples:
            agents = AgentSet.from_info(s)
            assert set(agents.names) <= set(DETECTION_NAMES)
            t = agents.lidarseg_type
            vehicle = (t >= LIDARSEG_VEHICLE.start) & (t < LIDARSEG_VEHICLE.stop)
            assert np.all(
                vehicle | np.isin(agents.names, ["pedestrian", "barrier", "traffic_cone"])
            )
            np.testing.assert_allclose(
                agents.boxes[:, 2], agents.boxes[:, 5] / 2 - LIDAR2EGO_TRANSLATION[2], atol=1e-6
            )
            assert np.all(np.abs(agents.boxes[:, :2]) <= 50.0)  # annotated within +-50 m
            step = agents.fut_trajs[:, 0]
            moving = (np.linalg.norm(step, axis=1) > 5.0) & (agents.fut_masks[:, 0] > 0)
            if moving.any():  # >= 10 m/s: heading along the motion
                motion = np.arctan2(step[moving, 1], step[moving, 0])
                err = np.angle(np.exp(1j * (motion - agents.yaw_lidar[moving])))
                assert np.all(np.abs(err) < 0.2)
                fast += int(moving.sum())
    assert fast > 50
