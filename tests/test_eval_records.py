"""Evaluation records, settings and ablation grids (no world model needed)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occplan.errors import ConfigError, DataError
from occplan.eval.ablate import load_grid
from occplan.eval.records import (
    RowRecord,
    SampleRecord,
    read_record,
    record_path,
    write_per_sample,
    write_record,
)
from occplan.eval.runner import EvalSettings
from occplan.eval.scoring import split_row_name


def _record(index: int) -> SampleRecord:
    traj = np.cumsum(np.full((6, 2), [0.1, 2.0]), axis=0)
    return SampleRecord(
        index=index, scene="scene-0001", token=f"tok{index}",
        rows={
            "learned": RowRecord(traj, selected_mode=2),
            "osqp/gt": RowRecord(traj + 0.5, heading_ego=np.linspace(0, 0.1, 6), status="solved",
                                 solve_time=0.004, slack_max=0.0, fallback=None, iterations=3),
        },
        timings={"forecast": 1.5},
    )  # fmt: skip


def test_record_round_trip(tmp_path):
    rec = _record(3)
    write_record(tmp_path, rec)
    back = read_record(tmp_path, 3)
    assert back.token == "tok3" and back.rows.keys() == rec.rows.keys()
    np.testing.assert_allclose(back.rows["osqp/gt"].traj_lidar, rec.rows["osqp/gt"].traj_lidar)
    np.testing.assert_allclose(back.rows["osqp/gt"].heading_ego, rec.rows["osqp/gt"].heading_ego)
    assert back.rows["osqp/gt"].iterations == 3 and back.rows["learned"].heading_ego is None
    assert read_record(tmp_path, 4) is None
    # no temporary file is left beside the record
    assert [p.name for p in record_path(tmp_path, 3).parent.iterdir()] == ["000003.json"]


def test_per_sample_in_index_order(tmp_path):
    for i in (2, 0, 1):
        write_record(tmp_path, _record(i))
    path = write_per_sample(tmp_path, [0, 1, 2])
    tokens = [json.loads(line)["token"] for line in path.read_text().splitlines()]
    assert tokens == ["tok0", "tok1", "tok2"]


def test_unreadable_record_names_the_file(tmp_path):
    path = record_path(tmp_path, 0)
    path.parent.mkdir(parents=True)
    path.write_text("{not json")
    with pytest.raises(DataError, match="000000.json"):
        read_record(tmp_path, 0)


@pytest.mark.parametrize("bad", [np.full((6, 2), np.nan), np.zeros((5, 2))])
def test_row_record_rejects_nan_or_wrong_shape(bad):
    with pytest.raises(DataError, match="traj_lidar"):
        RowRecord(bad)


def test_settings_validate_and_name_rows():
    s = EvalSettings("d", "i", controllers=("learned", "osqp"), occupancy=("forecast", "gt"))
    assert s.row_names() == ["learned", "osqp/forecast", "osqp/gt", "cv", "gt"]
    s = EvalSettings("d", "i", controllers=("learned",), occupancy=("gt",), use_command=False)
    assert s.row_names() == ["learned/gt", "cv", "gt"]
    for kwargs in ({"controllers": ("lqr",)}, {"occupancy": ("lidar",)}, {"protocol": "x"},
                   {"max_samples": 0}):  # fmt: skip
        with pytest.raises(DataError):
            EvalSettings("d", "i", **kwargs)


def test_split_row_name():
    assert split_row_name("osqp/forecast") == ("osqp", "forecast")
    assert split_row_name("cv") == ("cv", "-")


def test_ablation_grid(tmp_path):
    grid = tmp_path / "g.yaml"
    grid.write_text(
        "base: {controllers: [learned, osqp], occupancy: [gt]}\n"
        "variants:\n"
        "  - name: default\n"
        "  - name: by-cost\n    use_command: false\n"
        "  - name: coarse\n    mpc: {dt: 0.2}\n"
    )
    variants = load_grid(grid, "root", "infos.pkl", max_samples=5)
    names = [n for n, _ in variants]
    assert names == ["default", "by-cost", "coarse"]
    settings = dict(variants)
    assert settings["by-cost"].use_command is False and settings["default"].use_command
    assert settings["coarse"].mpc_overrides == {"dt": 0.2}
    assert all(s.max_samples == 5 and s.occupancy == ("gt",) for _, s in variants)


@pytest.mark.parametrize("text, match", [
    ("variants: []\n", "non-empty"),
    ("variants:\n  - {name: a}\n  - {name: a}\n", "unique"),
    ("variants:\n  - {name: a, horizon: 3}\n", "unknown key"),
    ("foo: 1\nvariants:\n  - {name: a}\n", "unknown top-level"),
])  # fmt: skip
def test_ablation_grid_errors(tmp_path, text, match):
    grid = tmp_path / "g.yaml"
    grid.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_grid(grid, "root", "infos.pkl")
