"""The evaluation runner: rows, resume, sharded merge, bad inputs, the demo's quick mode."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from occplan.cli import main
from occplan.constants import CLASS_NAMES
from occplan.data.dataset import WindowDataset
from occplan.data.types import warp_occupancy
from occplan.errors import DataError
from occplan.eval.records import read_record, record_path
from occplan.eval.runner import EvalSettings, evaluate
from occplan.metrics.results import EvalResults
from occplan.planner import Planner, history_commands, poses_from_waypoints

from .planner_fixtures import UNTIMED_MPC, write_micro_checkpoint
from .ports import free_port

N = 3
MPC_ROWS = ("osqp", "casadi")


@pytest.fixture(scope="module")
def micro_checkpoint(tmp_path_factory):
    return write_micro_checkpoint(tmp_path_factory.mktemp("ckpt") / "micro.safetensors")


@pytest.fixture(scope="module")
def settings(synthetic_data, micro_checkpoint):
    return EvalSettings(
        data_root=str(synthetic_data.data_root), infos=str(synthetic_data.infos_path),
        checkpoint=str(micro_checkpoint), controllers=("learned", "osqp"),
        occupancy=("forecast", "gt"), max_samples=N, mpc_overrides=UNTIMED_MPC,
    )  # fmt: skip


@pytest.fixture(scope="module")
def reference_run(settings, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_ref")
    return out, evaluate(settings, out, progress=False)


def _metrics(results):
    return {(r.controller, r.occupancy_source): r.metrics for r in results.rows}


def _same(a, b):
    """Every metric equal, except wall-clock solve times (they are measurements).

    MPC rows are compared to 1e-2: the settings remove the wall-clock limits and a solve
    does not depend on the solves before it (test_mpc), so what is left between processes
    is float rounding.
    """
    assert a.keys() == b.keys()
    for row in a:
        assert a[row].keys() == b[row].keys()
        for key, v in a[row].items():
            if key.startswith("solve.time_"):
                continue
            w = b[row][key]
            tol = 1e-2 if row[0] in MPC_ROWS else 1e-9
            assert (math.isnan(v) and math.isnan(w)) or v == pytest.approx(w, abs=tol), (row, key)


def test_rows_and_files(reference_run):
    out, results = reference_run
    rows = [(r.controller, r.occupancy_source) for r in results.rows]
    assert rows == [("learned", "-"), ("osqp", "forecast"), ("osqp", "gt"), ("cv", "-"),
                    ("gt", "-")]  # fmt: skip
    gt_row = _metrics(results)[("gt", "-")]
    assert gt_row["plan.l2_at_t.avg"] == pytest.approx(0.0, abs=1e-9)
    for name in ("metrics.json", "table.md", "per_sample.jsonl", "settings.json"):
        assert (out / name).is_file()
    lines = (out / "per_sample.jsonl").read_text().splitlines()
    assert len(lines) == N and {"learned", "osqp/gt"} <= json.loads(lines[0])["rows"].keys()
    assert "L2 at t (m) 1s" in (out / "table.md").read_text()
    for metrics in _metrics(results).values():  # the collision details are in every row
        assert {"quality.col_at_fault_at_t.avg", "plan.col_box_edge_share_at_t.avg"} <= set(metrics)
    assert "Col. at-fault at t (%) 1s" in (out / "table.md").read_text()
    assert results.metadata["machine"]["cpu"]  # latencies name their machine
    # every other row paired with the learned plan over the same windows (test_metrics_paired)
    paired = results.metadata["paired_vs_learned"]
    assert list(paired) == ["osqp/forecast", "osqp/gt", "cv", "gt"]
    assert paired["gt"]["l2_change_pct"] == pytest.approx(-100.0)
    assert paired["gt"]["windows"] == N
    assert f"Change against the learned plan over the same {N} windows" in (
        out / "table.md").read_text()


@pytest.mark.parametrize("use_command", [True, False])
def test_every_row_is_the_planner_called_directly(settings, reference_run, use_command):
    """One planning path: each row of the evaluation (the records on disk, or the evaluator
    without the command) equals Planner.plan_sample on the same window (the MPC rows to
    float rounding: an OSQP solve's last digits depend on the solves before it)."""
    import dataclasses

    from occplan.eval.runner import SampleEvaluator, configs_of, open_dataset

    out, _ = reference_run
    settings = dataclasses.replace(settings, use_command=use_command, max_samples=2)
    pcfg, mcfg = configs_of(settings)
    direct = {c: Planner.from_pretrained(settings.checkpoint, controller=c, mpc_config=mcfg,
                                         config=pcfg) for c in ("none", "osqp")}  # fmt: skip
    evaluator = None if use_command else SampleEvaluator(settings)
    dataset = open_dataset(settings)
    for i in range(2):
        sample = dataset[i]
        rows = read_record(out, i).rows if use_command else evaluator(i, sample).rows
        for src in settings.occupancy:
            learned = direct["none"].plan_sample(sample, src, use_command)
            name = "learned" if use_command else f"learned/{src}"
            np.testing.assert_array_equal(rows[name].traj_lidar, learned.learned_lidar)
            assert rows[name].selected_mode == learned.selected_mode
            mpc = direct["osqp"].plan_sample(sample, src, use_command)
            row = rows[f"osqp/{src}"]
            np.testing.assert_allclose(row.traj_lidar, mpc.optimized_lidar, rtol=0, atol=1e-9)
            np.testing.assert_allclose(row.heading_ego, mpc.optimized_poses_ego[:, 2], rtol=0,
                                       atol=1e-9)  # fmt: skip
            assert row.status == mpc.mpc.status


def test_resume_gives_the_same_metrics(settings, reference_run, tmp_path):
    ref_out, ref = reference_run
    # a run interrupted after the first sample: only its record is on disk
    (tmp_path / "records").mkdir()
    record_path(tmp_path, 0).write_bytes(record_path(ref_out, 0).read_bytes())
    (tmp_path / "settings.json").write_bytes((ref_out / "settings.json").read_bytes())
    (tmp_path / "fingerprint.json").write_bytes((ref_out / "fingerprint.json").read_bytes())
    resumed = evaluate(settings, tmp_path, progress=False)
    _same(_metrics(ref), _metrics(resumed))


def test_workers_merge_equals_single_process(settings, reference_run, tmp_path):
    _, ref = reference_run
    merged = evaluate(settings, tmp_path, workers=2, progress=False)
    _same(_metrics(ref), _metrics(merged))
    for row in ("cv", "gt"):  # rows without a solver (the learned plan: float rounding)
        a, b = (r.metadata["paired_vs_learned"][row] for r in (merged, ref))
        assert a.keys() == b.keys()
        for key in a:
            assert np.asarray(a[key], float) == pytest.approx(
                np.asarray(b[key], float), rel=1e-9, abs=1e-9, nan_ok=True), (row, key)


def test_other_settings_in_the_same_directory_are_refused(settings, reference_run):
    import dataclasses

    out, _ = reference_run
    with pytest.raises(DataError, match="other settings"):
        evaluate(dataclasses.replace(settings, occupancy=("copy",)), out, progress=False)


def test_cli_bad_inputs_fail_with_one_line(synthetic_data, micro_checkpoint, tmp_path, capsys):
    base = ["eval", "--data-root", str(synthetic_data.data_root), "--infos",
            str(synthetic_data.infos_path), "--out", str(tmp_path / "o"), "--max-samples", "1"]
    assert main(base + ["--checkpoint", str(tmp_path / "missing.safetensors")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not found" in err[0]
    bad_pickle = tmp_path / "bad.pkl"
    import pickle

    bad_pickle.write_bytes(pickle.dumps({"infos": {"scene-x": [{"token": "a"}]}}))
    argv = ["eval", "--data-root", str(synthetic_data.data_root), "--infos", str(bad_pickle),
            "--checkpoint", str(micro_checkpoint), "--out", str(tmp_path / "o2")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.pkl" in err[0]


def test_cli_planner_config_reaches_the_planner(synthetic_data, micro_checkpoint, tmp_path,
                                                capsys):  # fmt: skip
    """--planner-config: a bad key fails before any output with one line naming it; a good one
    is recorded in the settings and turns the forecast gate off in the evaluator's planners."""
    from occplan.eval.runner import SampleEvaluator
    from occplan.viz.render import load_settings

    base = ["eval", "--data-root", str(synthetic_data.data_root), "--infos",
            str(synthetic_data.infos_path), "--checkpoint", str(micro_checkpoint),
            "--max-samples", "1", "--controllers", "learned,osqp", "--occupancy", "forecast",
            "--no-plots", "--threads", "1"]  # fmt: skip
    bad = tmp_path / "bad.yaml"
    bad.write_text("forecast_gate: {max_sped: 3.0}\n")
    assert main(base + ["--out", str(tmp_path / "o1"), "--planner-config", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "max_sped" in err[0]
    assert not (tmp_path / "o1").exists()
    off = tmp_path / "off.yaml"
    off.write_text("forecast_gate: {enabled: false}\n")
    assert main(base + ["--out", str(tmp_path / "o2"), "--planner-config", str(off)]) == 0
    settings = load_settings(tmp_path / "o2")
    assert settings.planner_overrides == {"forecast_gate": {"enabled": False}}
    assert not SampleEvaluator(settings).planner.config.forecast_gate.enabled


def test_demo_quick_mode(micro_checkpoint, tmp_path, capsys):
    rc = main(["demo", "--quick", "--out", str(tmp_path / "demo"), "--checkpoint",
               str(micro_checkpoint)])  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "demo finished" in out and "Controller" in out
    assert (tmp_path / "demo" / "results" / "metrics.json").is_file()
    assert list((tmp_path / "demo" / "results" / "viz").glob("*/bev.png"))
    assert "[5/5] closed loop" in out and (tmp_path / "demo" / "sim" / "table.md").is_file()
    assert len(list((tmp_path / "demo" / "sim").glob("*.gif"))) == 1


def test_demo_gif_shows_where_the_mpc_avoids_what_the_learned_plan_hits():
    from occplan.demo import telling_episode

    def record(episode, planner, at_fault):
        hits = [{"at_fault": False}, {"at_fault": True}] if at_fault else [{"at_fault": False}]
        return {"episode": episode, "planner": planner, "scores": {"collisions": hits}}

    rows = ("expert", "learned", "learned+osqp", "learned+casadi")
    records = [record("a", "expert", False), record("a", "learned", True),
               record("a", "learned+osqp", True), record("a", "learned+casadi", True),
               record("b", "expert", False), record("b", "learned", True),
               record("b", "learned+osqp", True), record("b", "learned+casadi", False)]
    assert telling_episode(records, rows) == ("b", "learned+casadi")
    records[-1] = record("b", "learned+casadi", True)
    assert telling_episode(records, rows) == ("a", "learned+casadi")  # none: the first episode


def test_torchrun_shards_merge_equal_single_process(settings, reference_run, tmp_path):
    """The same command under torchrun (2 gloo ranks) merges to the single-process metrics."""
    import os
    import subprocess
    import sys

    import yaml

    from occplan.metrics.results import EvalResults

    _, ref = reference_run
    out = tmp_path / "ddp"
    untimed = tmp_path / "untimed.yaml"  # the reference run's settings: no binding wall-clock limit
    untimed.write_text(yaml.safe_dump(settings.mpc_overrides))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", str(free_port()), "-m", "occplan.cli", "eval", "--data-root",
           settings.data_root, "--infos", settings.infos, "--checkpoint", settings.checkpoint,
           "--controllers", ",".join(settings.controllers), "--occupancy",
           ",".join(settings.occupancy), "--max-samples", str(N), "--out", str(out),
           "--mpc-config", str(untimed), "--threads", "1", "--no-plots"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _same(_metrics(ref), _metrics(EvalResults.from_json(out / "metrics.json")))


def test_eval_forecast_cli_scores_both_rows_and_every_class(synthetic_data, micro_checkpoint,
                                                            tmp_path, capsys):  # fmt: skip
    """`occplan eval-forecast`: files, rows, and Copy & Paste's and the moved frame's
    per-class IoU (and Copy & Paste's mIoU) against a count of the voxels done here."""
    out = tmp_path / "fc"
    rc = main(["eval-forecast", "--data-root", str(synthetic_data.data_root), "--infos",
               str(synthetic_data.infos_path), "--checkpoint", str(micro_checkpoint),
               "--max-samples", "2", "--out", str(out)])  # fmt: skip
    assert rc == 0
    assert "Per-class IoU" in capsys.readouterr().out
    res = EvalResults.from_json(out / "forecast_metrics.json")
    assert [r.controller for r in res.rows] == ["world model", "world model, dynamic carry",
                                                "world model, decoded only",
                                                "current frame moved by the plan",
                                                "copy & paste"]  # fmt: skip
    table = (out / "forecast_table.md").read_text()
    assert all(f"| {name} |" in table for name in CLASS_NAMES[:17])

    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path,
                       load_future_occ=True)  # fmt: skip
    planner = Planner.from_pretrained(micro_checkpoint, controller="none")
    tp, union = np.zeros((2, 6, 17)), np.zeros((2, 6, 17))  # copy & paste, moved frame
    for i in range(2):
        s = ds[i]
        _, modes, mode = planner.decoded_forecast(
            np.asarray(s.history_occ), np.asarray(s.history_disp),
            history_commands(s.command, s.history_command))  # fmt: skip
        poses = poses_from_waypoints(modes[mode], planner.lidar2ego)
        for f in range(6):
            gt = s.future_occ[f]
            preds = (s.history_occ[-1], warp_occupancy(np.asarray(s.history_occ[-1]), poses[f]))
            for row, pred in enumerate(preds):
                for c in range(17):
                    tp[row, f, c] += np.sum((pred == c) & (gt == c))
                    union[row, f, c] += np.sum((pred == c) | (gt == c))
    got = res.metadata["class_iou"]
    for h, f in (("1s", 1), ("2s", 3), ("3s", 5)):
        for c in range(17):
            value = got["current frame moved by the plan"][CLASS_NAMES[c]][h]
            if union[1, f, c] == 0:
                assert value is None
            else:
                assert value == pytest.approx(100 * tp[1, f, c] / union[1, f, c], abs=1e-4)
    tp, union = tp[0], union[0]
    for h, f in (("1s", 1), ("2s", 3), ("3s", 5)):
        ious = []
        for c in range(17):
            value = got["copy & paste"][CLASS_NAMES[c]][h]
            if union[f, c] == 0:
                assert value is None
            else:
                ious.append(100 * tp[f, c] / union[f, c])
                assert value == pytest.approx(ious[-1], abs=1e-4)
            wm = got["world model"][CLASS_NAMES[c]][h]
            assert wm is None or 0.0 <= wm <= 100.0
        copy_row = res.rows[4].metrics
        assert copy_row[f"occ.miou.{h}"] == pytest.approx(np.mean(ious), abs=1e-9)


def _copy_run(src, dst, settings):
    """A finished run of ``settings`` in ``dst``: src's first max_samples records, its
    settings.json and a metrics.json naming ``settings`` (the split copied elsewhere)."""
    import dataclasses
    import shutil

    (dst / "records").mkdir(parents=True)
    for i in range(settings.max_samples):
        shutil.copy(record_path(src, i), record_path(dst, i))
    meta = json.loads((src / "metrics.json").read_text())
    meta["metadata"]["settings"] = json.loads(json.dumps(dataclasses.asdict(settings)))
    (dst / "metrics.json").write_text(json.dumps(meta))


def test_eval_merge_pools_the_windows_of_several_runs(settings, reference_run, synthetic_data,
                                                      tmp_path, capsys):  # fmt: skip
    """eval-merge re-scores the records of each run on its own split and merges the
    accumulators: a copy of the split with its first window only, merged with the 3-window
    reference, gives every rate of the 4 windows together (the window-weighted mean of
    the two runs), not the mean of the two tables."""
    import dataclasses
    import shutil

    ref_out, ref = reference_run
    copy_root = tmp_path / "split_copy"
    shutil.copytree(synthetic_data.data_root, copy_root)
    copy_infos = copy_root / synthetic_data.infos_path.name
    one = dataclasses.replace(settings, data_root=str(copy_root), infos=str(copy_infos),
                              max_samples=1)  # fmt: skip
    one_out = tmp_path / "one"
    _copy_run(ref_out, one_out, one)
    # the first window alone, scored by the evaluation's own (resume) path
    first_dir = tmp_path / "first"
    (first_dir / "records").mkdir(parents=True)
    shutil.copy(record_path(ref_out, 0), record_path(first_dir, 0))
    shutil.copy(ref_out / "fingerprint.json", first_dir / "fingerprint.json")
    first = _metrics(evaluate(dataclasses.replace(settings, max_samples=1), first_dir,
                              progress=False))  # fmt: skip
    assert main(["eval-merge", "--results", str(ref_out), str(one_out), "--out",
                 str(tmp_path / "merged"), "--no-plots"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "4 windows from 2 evaluations" in out and "Controller" in out
    merged = EvalResults.from_json(tmp_path / "merged" / "metrics.json")
    assert merged.metadata["samples"] == 4
    assert [s["samples"] for s in merged.metadata["merged_from"]] == [N, 1]
    assert (tmp_path / "merged" / "table.md").is_file()
    whole = _metrics(ref)
    for row, values in _metrics(merged).items():
        for key in ("plan.l2_at_t.avg", "plan.l2_at_t.3s", "plan.col_box_at_t.avg"):
            expected = (N * whole[row][key] + first[row][key]) / (N + 1)
            assert values[key] == pytest.approx(expected, abs=1e-9), (row, key)
    # the paired changes are over the pooled windows too: the GT path's L2 is -100 %
    gt = merged.metadata["paired_vs_learned"]["gt"]
    assert gt["windows"] == N + 1 and float(gt["l2_change_pct"]) == pytest.approx(-100.0)


def test_eval_merge_refuses_what_cannot_be_pooled(settings, reference_run, synthetic_data,
                                                  tmp_path, capsys):  # fmt: skip
    import dataclasses
    import shutil

    ref_out, _ = reference_run
    copy_root = tmp_path / "split_copy"
    shutil.copytree(synthetic_data.data_root, copy_root)
    moved = dataclasses.replace(settings, data_root=str(copy_root),
                                infos=str(copy_root / synthetic_data.infos_path.name))
    cases = {
        "only the split may differ": dataclasses.replace(moved, occupancy=("forecast",)),
        "given twice": dataclasses.replace(settings, max_samples=1),
    }
    for i, (message, other) in enumerate(cases.items()):
        d = tmp_path / f"run{i}"
        _copy_run(ref_out, d, dataclasses.replace(other, max_samples=other.max_samples or N))
        argv = ["eval-merge", "--results", str(ref_out), str(d), "--out", str(tmp_path / "m"),
                "--no-plots"]  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    # a run whose records are not all there, and a directory that holds no evaluation
    gap = tmp_path / "gap"
    _copy_run(ref_out, gap, moved)
    record_path(gap, 1).unlink()
    for d, message in ((gap, "record 1 is missing"), (tmp_path, "no metrics.json")):
        assert main(["eval-merge", "--results", str(ref_out), str(d), "--out",
                     str(tmp_path / "m"), "--no-plots"]) == 2  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "m").exists()
    # an --out that is a merged run, or another evaluation, keeps its own results
    before = (ref_out / "metrics.json").read_bytes()
    for out, message in ((ref_out, "is one of the merged runs"),
                         (gap, "holds an 'occplan eval' run")):
        assert main(["eval-merge", "--results", str(ref_out), str(tmp_path / "run0"), "--out",
                     str(out), "--no-plots"]) == 2  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert (ref_out / "metrics.json").read_bytes() == before


def test_eval_compare_pairs_two_runs_window_by_window(settings, reference_run, synthetic_data,
                                                      tmp_path, capsys):  # fmt: skip
    """eval-compare of a run with itself changes nothing; a candidate whose learned plan is
    moved 1 m sideways changes that row only, by the L2 change computed here from the
    split's GT paths; runs of other splits are refused in one line."""
    import dataclasses
    import shutil

    from occplan.metrics.planning import l2_per_step

    ref_out, _ = reference_run
    same = tmp_path / "same"
    assert main(["eval-compare", "--base", str(ref_out), "--candidate", str(ref_out),
                 "--out", str(same)]) == 0  # fmt: skip
    result = json.loads((same / "compare.json").read_text())
    assert list(result["change_vs_base"]) == ["learned", "osqp/forecast", "osqp/gt", "cv", "gt"]
    assert result["change_vs_base"]["osqp/forecast"]["l2_change_pct_ci95"] == [0.0, 0.0]
    assert "Change against the base's same row" in (same / "compare.md").read_text()
    # the candidate: the same records, the learned plan moved 1 m to the right
    moved = tmp_path / "moved"
    _copy_run(ref_out, moved, settings)
    dataset = WindowDataset(settings.data_root, settings.infos)
    old_sum = new_sum = 0.0
    for i in range(N):
        rec = json.loads(record_path(moved, i).read_text())
        traj = np.asarray(rec["rows"]["learned"]["traj_lidar"])
        gt = dataset[i].gt_traj
        old_sum += l2_per_step(traj, gt)[[1, 3, 5]].mean()
        traj[:, 0] += 1.0
        new_sum += l2_per_step(traj, gt)[[1, 3, 5]].mean()
        rec["rows"]["learned"]["traj_lidar"] = traj.tolist()
        record_path(moved, i).write_text(json.dumps(rec))
    capsys.readouterr()
    assert main(["eval-compare", "--base", str(ref_out), "--candidate", str(moved),
                 "--out", str(tmp_path / "cmp")]) == 0  # fmt: skip
    changes = json.loads((tmp_path / "cmp" / "compare.json").read_text())["change_vs_base"]
    assert changes["learned"]["l2_change_pct"] == pytest.approx(100 * (new_sum / old_sum - 1))
    assert changes["osqp/gt"]["l2_change_pct"] == 0.0
    assert "| learned |" in capsys.readouterr().out
    # another split (a copy elsewhere) is not the same windows' pairing
    copy_root = tmp_path / "split_copy"
    shutil.copytree(synthetic_data.data_root, copy_root)
    other = tmp_path / "other"
    _copy_run(ref_out, other, dataclasses.replace(
        settings, data_root=str(copy_root), infos=str(copy_root / synthetic_data.infos_path.name)))
    assert main(["eval-compare", "--base", str(ref_out), "--candidate", str(other),
                 "--out", str(tmp_path / "bad")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "different splits" in err[0], err
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("n, shards", [(0, 2), (1, 3), (7, 2), (120, 2), (10, 4)])
def test_shards_are_contiguous_blocks_covering_every_window_once(n, shards):
    from occplan.eval.runner import shard_indices

    indices = list(range(n))
    parts = [shard_indices(indices, k, shards) for k in range(shards)]
    assert sum(parts, []) == indices  # in order, each window once
    assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_sampled_rows_are_the_same_sharded_or_not(settings, synthetic_data):
    """Sampled planning (K = 2, seeded): a window's samples do not depend on the windows
    its shard walked before it (frame cache warm or cold), so neither do its rows."""
    from occplan.eval.runner import SampleEvaluator, open_dataset

    sampled = dataclasses.replace(settings, planner_overrides={"sampling": {
        "enabled": True, "num_samples": 2, "temperature": 1.0, "seed": 5,
        "calibration": None}})  # the shipped calibration has no map for K = 2
    ds = open_dataset(sampled)

    def args(s):
        return (np.asarray(s.history_occ), np.asarray(s.history_disp),
                history_commands(s.command, s.history_command))

    walked, fresh = SampleEvaluator(sampled).planner, SampleEvaluator(sampled).planner
    walked.sampled_forecast(*args(ds[1]))
    a, b = (p.sampled_forecast(*args(ds[2])) for p in (walked, fresh))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_eval_forecast_cli_scores_calibration(synthetic_data, micro_checkpoint, tmp_path):
    out = tmp_path / "fc"
    rc = main(["eval-forecast", "--data-root", str(synthetic_data.data_root), "--infos",
               str(synthetic_data.infos_path), "--checkpoint", str(micro_checkpoint),
               "--max-samples", "1", "--samples", "2", "--out", str(out)])  # fmt: skip
    assert rc == 0
    res = EvalResults.from_json(out / "forecast_metrics.json")
    calib = res.metadata["calibration"]
    assert list(calib) == ["argmax (K = 1)", "sampled (K = 2, T = 1)"]
    for c in calib.values():
        assert 0 <= c["calib.brier"] <= 1 and 0 <= c["calib.ece"] <= 100
        assert sum(c["bins"]["count"]) == c["calib.cells"]
    assert (out / "reliability.png").stat().st_size > 0
    assert "ECE" in (out / "forecast_table.md").read_text()


def test_calibrate_cli_fits_a_file_that_eval_forecast_scores(synthetic_data, micro_checkpoint,
                                                             tmp_path):  # fmt: skip
    from occplan.costmap.calibration import load_calibration

    data = ["--data-root", str(synthetic_data.data_root), "--infos",
            str(synthetic_data.infos_path), "--checkpoint", str(micro_checkpoint)]  # fmt: skip
    path = tmp_path / "calib.json"
    assert main(["calibrate", *data, "--max-samples", "1", "--samples", "1,2",
                 "--out", str(path)]) == 0  # fmt: skip
    calib = load_calibration(path)
    assert [m.num_samples for m in calib.maps] == [1, 2]
    out = tmp_path / "fc"
    assert main(["eval-forecast", *data, "--max-samples", "1", "--samples", "2",
                 "--calibration", str(path), "--out", str(out)]) == 0  # fmt: skip
    rows = EvalResults.from_json(out / "forecast_metrics.json").metadata["calibration"]
    raw, cal = rows["sampled (K = 2, T = 1)"], rows["sampled (K = 2, T = 1), calibrated"]
    assert cal["calib.cells"] == raw["calib.cells"]  # the same cells as the share
    marked = rows["sampled (K = 2, T = 1), calibrated, sample-marked cells"]
    assert marked["calib.cells"] == pytest.approx(raw["calib.cells"]
                                                  * (1 - raw["calib.missed"] / 100))
    assert main(["eval-forecast", *data, "--max-samples", "1", "--samples", "3",
                 "--calibration", str(path)]) == 2  # no map for K = 3: one line, exit 2
