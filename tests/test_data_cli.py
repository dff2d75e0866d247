"""``occplan data synth`` / ``occplan data check``: exit codes, summaries, one-line errors."""

from __future__ import annotations

import pickle

from occplan.cli import main


def test_check_prints_summary(synthetic_data, capsys):
    rc = main(
        [
            "data",
            "check",
            str(synthetic_data.data_root),
            "--infos",
            str(synthetic_data.infos_path),
            "--quiet",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert f"scenes: {synthetic_data.num_scenes}" in out
    assert "class histogram" in out and "driveable_surface" in out
    assert "command histogram: right" in out and "scenario histogram" in out


def test_check_finds_the_only_info_pickle(synthetic_data, capsys):
    assert main(["data", "check", str(synthetic_data.data_root), "--quiet", "--every", "7"]) == 0
    assert "OK" in capsys.readouterr().out


def test_check_bad_pickle_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "gts").mkdir()
    bad = tmp_path / "nuscenes_infos_val_temporal_v3_scene.pkl"
    bad.write_bytes(pickle.dumps({"infos": {"scene-1": [{"token": "abc"}]}}))
    rc = main(["data", "check", str(tmp_path), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert str(bad) in err and "missing required key" in err


def test_check_missing_labels_is_reported(synthetic_data, tmp_path, capsys):
    infos = pickle.loads(synthetic_data.infos_path.read_bytes())
    path = tmp_path / "nuscenes_infos_val_temporal_v3_scene.pkl"
    path.write_bytes(pickle.dumps(infos))
    rc = main(["data", "check", str(tmp_path), "--infos", str(path), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "labels.npz: occupancy file not found" in err


def test_synth_rejects_bad_arguments_and_writes(tmp_path, capsys):
    assert main(["data", "synth", "--out", str(tmp_path), "--frames", "1", "--quiet"]) == 2
    assert "num_frames must be >= 2" in capsys.readouterr().err
    rc = main(
        [
            "data",
            "synth",
            "--out",
            str(tmp_path),
            "--scenes",
            "1",
            "--frames",
            "2",
            "--split",
            "val",
            "--quiet",
        ]
    )
    assert rc == 0
    assert (tmp_path / "nuscenes_infos_val_temporal_v3_scene.pkl").is_file()
    assert len(list((tmp_path / "gts").rglob("labels.npz"))) == 2
