"""nuScenes tables -> info pickle: the published splits, the round trip through the synthetic
world's tables, every bad input as one DataError line, and atomic / resumable output."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from occplan.data.check import check_dataset
from occplan.data.formats import load_infos
from occplan.data.nuscenes import splits, tables
from occplan.data.nuscenes.convert import can_bus_vector, convert
from occplan.data.synthetic.generate import generate_scene, write_scene
from occplan.data.synthetic.nuscenes_tables import SYNTHETIC_VERSION, write_can_bus, write_tables
from occplan.errors import DataError
from occplan.geometry import quat_yaw, wrap_angle

SCENES = 6  # one of each scenario kind
FRAMES = 10  # enough for full 6-step futures and tracks that end
# key -> the column holding an angle [rad] (None: every entry), compared modulo 2 pi: a
# heading or turn of exactly +-pi may come out on either side of the wrap
ANGLE_KEYS = {"gt_boxes": 6, "gt_agent_lcf_feat": 2, "gt_agent_fut_yaw": None}


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A synthetic val split: generated scenes, their gts/, their nuScenes tables."""
    root = tmp_path_factory.mktemp("nusc")
    scenes = [generate_scene(i, 7, "val", FRAMES) for i in range(SCENES)]
    for sc in scenes:
        write_scene(root / "occ", sc, {})
    write_tables(root / "tables", scenes, {"val": [s.name for s in scenes]})
    return root, scenes


def _convert(root: Path, tables_dir: Path | None = None, **kw):
    return convert(
        tables_dir or root / "tables", SYNTHETIC_VERSION, root / "occ", root / "out", **kw
    )


def _copy_tables(root: Path, name: str) -> Path:
    dst = root / name
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(root / "tables", dst)
    return dst / SYNTHETIC_VERSION


def _rewrite(path: Path, edit) -> None:
    rows = json.loads(path.read_text())
    path.write_text(json.dumps(edit(rows)))


def assert_same_sample(ref: dict, got: dict, where: str) -> None:
    """Every key of ``ref`` equal in ``got``: floats to 1e-6 (headings mod 2 pi), rest exactly."""
    for key, want in ref.items():
        have = got[key]
        if isinstance(want, np.ndarray) and want.dtype.kind == "f":
            have = np.asarray(have)
            assert have.shape == want.shape and have.dtype.kind == "f", f"{where} {key}"
            a, b = want.astype(np.float64), have.astype(np.float64)
            if key in ANGLE_KEYS and len(a):
                c = ANGLE_KEYS[key]
                cols = slice(None) if c is None else [c]
                turn = wrap_angle(a[:, cols] - b[:, cols])
                assert np.allclose(turn, 0.0, atol=1e-6), f"{where} {key}"
                a, b = a.copy(), b.copy()
                a[:, cols] = b[:, cols] = 0.0
            assert np.allclose(a, b, rtol=0.0, atol=1e-6, equal_nan=True), f"{where} {key}"
        elif isinstance(want, np.ndarray):
            assert np.array_equal(want, np.asarray(have)), f"{where} {key}"
            assert np.asarray(have).dtype.kind == want.dtype.kind, f"{where} {key}"
        elif isinstance(want, list):
            assert np.allclose(want, have, rtol=0.0, atol=1e-6), f"{where} {key}"
        else:
            assert type(want) is type(have) and want == have, f"{where} {key}"


def test_published_splits_complete_and_disjoint():
    assert (len(splits.TRAIN), len(splits.VAL)) == (700, 150)
    assert (len(splits.MINI_TRAIN), len(splits.MINI_VAL)) == (8, 2)
    for names in (splits.TRAIN, splits.VAL, splits.MINI_TRAIN, splits.MINI_VAL):
        assert len(set(names)) == len(names)
    assert not set(splits.TRAIN) & set(splits.VAL)
    assert not set(splits.MINI_TRAIN) & set(splits.MINI_VAL)
    assert set(splits.MINI_TRAIN + splits.MINI_VAL) <= set(splits.TRAIN + splits.VAL)
    assert splits.split_scenes("v1.0-trainval", "val") == splits.VAL


def test_round_trip_equals_generator_pickle(synth):
    root, scenes = synth
    paths = _convert(root, force=True)
    got = load_infos(paths["val"])
    assert list(got) == [s.name for s in scenes]
    n_agents = 0
    for sc in scenes:
        assert len(got[sc.name]) == len(sc.infos)
        for ref, have in zip(sc.infos, got[sc.name], strict=True):
            assert_same_sample(ref, have, f"{sc.name}[{ref['frame_idx']}]")
            n_agents += len(ref["gt_boxes"])
        assert got[sc.name][0]["prev"] == "" and got[sc.name][-1]["next"] == ""
        assert got[sc.name][1]["prev"] == got[sc.name][0]["token"]
    assert n_agents > 100  # the comparison covered real agent sets
    # the output is a dataset occplan data check accepts
    summary = check_dataset(root / "out", paths["val"])
    assert summary.num_samples == SCENES * FRAMES


def test_rerun_keeps_an_up_to_date_pickle_and_force_rewrites(synth):
    root, _ = synth
    path = _convert(root)["val"]
    stamp = path.stat().st_mtime_ns
    _convert(root)
    assert path.stat().st_mtime_ns == stamp
    _convert(root, force=True)
    assert path.stat().st_mtime_ns != stamp


def test_interrupted_run_leaves_nothing_half_written(synth, monkeypatch):
    root, _ = synth
    import occplan.data.nuscenes.convert as conv

    calls = []

    def boom(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    real = conv.convert_scene
    monkeypatch.setattr(conv, "convert_scene", boom)
    out = root / "out_interrupted"
    with pytest.raises(KeyboardInterrupt):
        convert(root / "tables", SYNTHETIC_VERSION, root / "occ", out)
    assert not out.exists() or list(out.iterdir()) == []


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing_table", "missing table(s) ['ego_pose.json']"),
        ("other_version_scenes", "scene(s) not in v1.0-mini"),
        ("other_version_mixed", "a table of another version"),
        ("no_lidar_top", "have no LIDAR_TOP keyframe"),
        ("occ3d_not_covering", "does not cover the val split"),
        ("bad_json", "not a nuScenes table"),
        ("wrong_schema", "lacks field(s) ['num_lidar_pts']"),
    ],
)
def test_bad_input_is_one_line(synth, case, message):
    root, scenes = synth
    version, occ = SYNTHETIC_VERSION, root / "occ"
    folder = _copy_tables(root, f"bad_{case}")
    if case == "missing_table":
        (folder / "ego_pose.json").unlink()
    elif case == "other_version_scenes":  # synthetic tables presented as v1.0-mini
        version = "v1.0-mini"
        folder = folder.rename(folder.with_name(version))
    elif case == "other_version_mixed":  # a sample.json that does not belong to scene.json
        _rewrite(
            folder / "sample.json",
            lambda rows: [
                {**r, "scene_token": "f" * 32} if i == 0 else r for i, r in enumerate(rows)
            ],
        )
    elif case == "no_lidar_top":
        lidar = [r for r in json.loads((folder / "sensor.json").read_text())]
        lidar_sensor = next(r["token"] for r in lidar if r["channel"] == "LIDAR_TOP")
        cal = json.loads((folder / "calibrated_sensor.json").read_text())
        lidar_cal = {r["token"] for r in cal if r["sensor_token"] == lidar_sensor}
        victim = scenes[1].infos[2]["token"]
        _rewrite(
            folder / "sample_data.json",
            lambda rows: [
                r
                for r in rows
                if not (r["sample_token"] == victim and r["calibrated_sensor_token"] in lidar_cal)
            ],
        )
    elif case == "occ3d_not_covering":
        occ = root / "occ_partial"
        shutil.rmtree(occ, ignore_errors=True)
        shutil.copytree(root / "occ", occ)
        shutil.rmtree(occ / "gts" / scenes[2].name)
    elif case == "bad_json":
        text = (folder / "instance.json").read_text()
        (folder / "instance.json").write_text(text[: len(text) // 2])
    elif case == "wrong_schema":
        _rewrite(
            folder / "sample_annotation.json",
            lambda rows: [{k: v for k, v in r.items() if k != "num_lidar_pts"} for r in rows],
        )
    out = root / f"out_{case}"
    with pytest.raises(DataError) as err:
        convert(folder.parent, version, occ, out)
    text = str(err.value)
    assert message in text and "\n" not in text
    assert not list(out.glob("*.pkl"))


@pytest.mark.parametrize("chunk", [5, 64, 1 << 20])
def test_streaming_reader_matches_json_load(synth, monkeypatch, chunk):
    root, _ = synth
    monkeypatch.setattr(tables, "CHUNK", chunk)
    path = root / "tables" / SYNTHETIC_VERSION / "calibrated_sensor.json"
    assert list(tables.iter_records(path)) == json.loads(path.read_text())


def test_can_bus_fills_the_ego_status(synth):
    root, scenes = synth
    plain = load_infos(_convert(root)["val"])
    can = write_can_bus(root / "canbus_root", scenes)
    got = load_infos(
        convert(root / "tables", SYNTHETIC_VERSION, root / "occ", root / "out_can", can_bus=can)[
            "val"
        ]
    )
    for sc in scenes:
        for t, s in enumerate(got[sc.name]):
            assert s["can_bus"][13] == pytest.approx(sc.sim.ego[t, 3])  # vel x [m/s]
            assert s["gt_ego_lcf_feat"][7] == pytest.approx(sc.sim.ego[t, 3], rel=1e-6)
            assert np.all(plain[sc.name][t]["can_bus"] == 0)
            assert plain[sc.name][t]["gt_ego_lcf_feat"][7] == 0
        # curvature = heading rate / speed, the heading taken from the ego poses
        yaw = np.unwrap(quat_yaw(np.array([s["ego2global_rotation"] for s in sc.infos])))
        speed = sc.sim.ego[:, 3]
        want = np.where(speed > 0.1, np.gradient(yaw, 0.5) / np.maximum(speed, 0.1), 0.0)
        kappa = np.array([s["gt_ego_lcf_feat"][8] for s in got[sc.name]])
        assert np.allclose(kappa, want, atol=1e-5)


def test_can_bus_vector_takes_the_last_message_before_the_sample():
    msgs = [
        {
            "utime": u,
            "pos": [u, 0.0, 0.0],
            "orientation": [1.0, 0.0, 0.0, 0.0],
            "accel": [0.1 * u, 0.0, 9.8],
            "rotation_rate": [0.0, 0.0, 0.01],
            "vel": [5.0, 0.0, 0.0],
        }
        for u in (10, 20, 30)
    ]
    vec = can_bus_vector(msgs, 25)
    assert vec.shape == (18,)
    assert vec[0] == 20 and vec[7] == pytest.approx(2.0) and vec[13] == 5.0
    assert np.all(vec[16:] == 0)


def test_cli_converts_and_fails_in_one_line(synth, capsys):
    from occplan.cli import main

    root, _ = synth
    args = ["data", "nuscenes", "--tables", str(root / "tables"), "--occ3d", str(root / "occ")]
    out = root / "out_cli"
    assert main([*args, "--version", SYNTHETIC_VERSION, "--out", str(out), "--quiet"]) == 0
    assert "val: " in capsys.readouterr().out
    assert main(["data", "check", str(out), "--quiet"]) == 0  # gts/ linked into --out
    capsys.readouterr()
    rc = main([*args, "--version", "v1.0-mini", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "v1.0-mini" in err
