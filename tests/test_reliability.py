"""Issue 30: untrusted files never run code, resumed work never mixes runs, every mistake
gets one line. One test (or a few) per case of the issue, on tiny data."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import pickle
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from occplan.atomic import atomic_dir, atomic_write_text
from occplan.cli import main
from occplan.data.dataset import WindowDataset
from occplan.data.formats import load_infos, load_infos_file
from occplan.data.safe_pickle import safe_loads
from occplan.errors import CheckpointError, ConfigError, DataError
from occplan.eval.runner import EvalSettings, guard_results_dir
from occplan.fingerprint import FINGERPRINT_FILE

from .planner_fixtures import write_micro_checkpoint
from .test_train_engine import CPU1, NoisyRegression, _train_toy, loop

INFOS_NAME = "nuscenes_infos_val_temporal_v3_scene.pkl"


class _RunsCode:
    """A pickle payload that runs ``touch MARKER`` when unpickled by plain pickle."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _split_copy(synthetic_data, dst: Path) -> Path:
    """A private copy of the session's synthetic split (tests may break it)."""
    shutil.copytree(synthetic_data.data_root, dst)
    return dst


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if "frame/s]" not in ln]  # progress bars
    assert len(lines) == 1, lines
    return lines[0]


# --- 1. info pickles never run code -----------------------------------------------------


def test_malicious_info_pickle_is_refused_everywhere(synthetic_data, tmp_path, capsys):
    data = _split_copy(synthetic_data, tmp_path / "d")
    marker = tmp_path / "PWNED"
    with open(data / INFOS_NAME, "wb") as f:
        pickle.dump({"infos": _RunsCode(marker)}, f)
    assert main(["data", "check", str(data)]) == 2
    line = _one_error_line(capsys)
    assert INFOS_NAME in line and "system" in line and "refused" in line
    with pytest.raises(DataError, match="refused to load"):
        WindowDataset(data, data / INFOS_NAME)
    from occplan.data.synthetic import generate_dataset

    generate_dataset(data, 1, 2, seed=5, split="val")  # synth into the folder: regenerated
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 5])
def test_real_format_pickles_still_load(synthetic_data, tmp_path, protocol):
    """numpy arrays, scalars, str / bool / object arrays, sets, OrderedDict, bytes; in the
    protocol mmcv writes (2) and the newest; numpy 1.x module names too."""
    import collections

    infos = load_infos(synthetic_data.infos_path)
    extra = {"s": {1, 2}, "o": collections.OrderedDict(a=1), "b": b"\x00\xff",
             "obj": np.array(["a", None], dtype=object), "f": np.float32(1.5),
             "flag": np.bool_(True)}
    blob = pickle.dumps({"infos": infos, "metadata": extra}, protocol=protocol)
    back = safe_loads(blob, "test")
    assert back["metadata"]["s"] == {1, 2} and back["metadata"]["b"] == b"\x00\xff"
    scene = next(iter(infos))
    np.testing.assert_array_equal(back["infos"][scene][3]["gt_boxes"],
                                  infos[scene][3]["gt_boxes"])
    if protocol == 2:  # what numpy 1.x writes: numpy.core.multiarray
        old = blob.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
        assert old != blob
        assert safe_loads(old, "old")["metadata"]["f"] == np.float32(1.5)


# --- 2. training checkpoints never run code -----------------------------------------------


def _engine(run_dir):
    from worldmodel.train.engine import Engine

    return Engine(NoisyRegression(), loop(), run_dir, CPU1, seed=7, stage="toy",
                  show_progress=False)


def test_malicious_checkpoint_is_refused(tmp_path):
    marker = tmp_path / "PWNED"
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    ckpt.parent.mkdir(parents=True)
    torch.save({"format": 1, "payload": _RunsCode(marker)}, ckpt)
    with pytest.raises(CheckpointError) as err:
        _engine(tmp_path / "run").load_checkpoint(tmp_path / "run")
    assert "\n" not in str(err.value) and "cannot read checkpoint" in str(err.value)
    assert not marker.exists()


def test_checkpoint_with_missing_keys_and_old_numpy_rng_state(tmp_path):
    _train_toy(tmp_path / "run")
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    state = torch.load(last, weights_only=True)
    # a checkpoint of the earlier format: the numpy RNG state as numpy's own tuple
    state["rng"][0]["numpy"] = np.random.get_state()  # noqa: NPY002
    torch.save(state, last)
    engine = _engine(tmp_path / "run")
    engine.load_checkpoint(tmp_path / "run")
    assert engine.step == 8
    del state["optimizer"]
    torch.save(state, last)
    with pytest.raises(CheckpointError, match=r"missing \['optimizer'\]"):
        _engine(tmp_path / "run").load_checkpoint(tmp_path / "run")


# --- 3. a resumed evaluation never mixes in other data or another checkpoint ---------------


@pytest.fixture()
def eval_inputs(synthetic_data, tmp_path):
    data = _split_copy(synthetic_data, tmp_path / "d")
    ckpt = write_micro_checkpoint(tmp_path / "a.safetensors", seed=0)
    settings = EvalSettings(data_root=str(data), infos=str(data / INFOS_NAME),
                            checkpoint=str(ckpt), controllers=("learned",),
                            occupancy=("copy",), max_samples=1)
    return settings, tmp_path


def test_resume_with_other_data_or_checkpoint_is_refused(eval_inputs):
    settings, tmp = eval_inputs
    out = tmp / "out"
    guard_results_dir(settings, out)
    assert (out / FINGERPRINT_FILE).is_file()
    guard_results_dir(settings, out)  # the same inputs resume
    infos = load_infos_file(settings.infos)
    scene = next(iter(infos["infos"]))
    infos["infos"][scene][0]["gt_ego_fut_trajs"] = infos["infos"][scene][0][
        "gt_ego_fut_trajs"] + np.float32(0.5)  # regenerated data at the same path
    with open(settings.infos, "wb") as f:
        pickle.dump(infos, f)
    with pytest.raises(DataError, match="the info pickle differ"):
        guard_results_dir(settings, out)
    shutil.copy(out / FINGERPRINT_FILE, tmp / "fp.json")
    guard_results_dir(settings, out, force=True)  # --force starts afresh
    write_micro_checkpoint(settings.checkpoint, seed=1)  # another checkpoint, same path
    with pytest.raises(DataError, match="the checkpoint differ"):
        guard_results_dir(settings, out)


def test_resume_with_other_resolved_configs_is_refused(eval_inputs, monkeypatch):
    """The same settings with another default MPC config (code or YAML changed) must not
    resume: the fingerprint holds the resolved planner and MPC configs."""
    import occplan.eval.runner as runner

    settings, tmp = eval_inputs
    out = tmp / "out"
    guard_results_dir(settings, out)
    base = runner.default_mpc_config()
    other = dataclasses.replace(base, safety_margin=base.safety_margin + 0.05)
    monkeypatch.setattr(runner, "default_mpc_config", lambda: other)
    with pytest.raises(DataError, match="planner / MPC / simulator configuration differ"):
        guard_results_dir(settings, out)


def test_checkpoint_with_nan_weights_is_refused(tmp_path):
    from safetensors.torch import load_file, save_file

    from worldmodel.checkpoint import load_checkpoint

    ckpt = write_micro_checkpoint(tmp_path / "a.safetensors")
    from safetensors import safe_open

    with safe_open(str(ckpt), "pt") as f:
        meta = f.metadata()
    state = load_file(ckpt)
    name = next(k for k, v in state.items() if v.is_floating_point())
    state[name] = torch.full_like(state[name], float("nan"))
    save_file(state, ckpt, metadata=meta)
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(ckpt)


# --- 4. no silent overwrite ----------------------------------------------------------------


def test_foreign_or_file_out_is_refused_without_force(eval_inputs, capsys):
    settings, tmp = eval_inputs
    foreign = tmp / "foreign"
    foreign.mkdir()
    (foreign / "metrics.json").write_text("{}")
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not empty"):
        guard_results_dir(settings, foreign)
    guard_results_dir(settings, foreign, force=True)
    assert (foreign / "notes.txt").read_text() == "mine"  # only occplan's own files go
    assert not (foreign / "metrics.json").exists()
    a_file = tmp / "a_file"
    a_file.write_text("x")
    args = ["eval", "--data-root", settings.data_root, "--infos", settings.infos,
            "--checkpoint", settings.checkpoint, "--controllers", "learned", "--occupancy",
            "copy", "--max-samples", "1", "--no-plots", "--out", str(a_file)]
    assert main(args) == 2
    assert "is a file" in _one_error_line(capsys)


def test_training_into_a_finished_run_needs_resume_or_force(tmp_path):
    from worldmodel.train.run import RunArgs, check_paths

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.pt").write_bytes(b"x")
    (run / "tokenizer.safetensors").write_bytes(b"x")
    (run / "mine.txt").write_text("keep")
    args = RunArgs(model_config="", train_config=None, data_root=str(tmp_path),
                   infos="", out=str(run))
    with pytest.raises(DataError, match="--resume"):
        check_paths(args)
    check_paths(RunArgs(**{**args.__dict__, "resume": True}))  # resuming is fine
    check_paths(RunArgs(**{**args.__dict__, "force": True}))
    assert not (run / "tokenizer.safetensors").exists()
    assert not (run / "checkpoints").exists() and (run / "mine.txt").is_file()


# --- 5. one data validation: shuffled frames, duplicate tokens, NaN agent fields ----------


def _broken_split(synthetic_data, tmp_path, how: str) -> Path:
    data = _split_copy(synthetic_data, tmp_path / how)
    top = load_infos_file(data / INFOS_NAME)
    scene = next(iter(top["infos"]))
    samples = top["infos"][scene]
    if how == "shuffled":
        samples[3], samples[4] = samples[4], samples[3]
    elif how == "duplicate":
        second = list(top["infos"])[1]
        top["infos"][second][2]["token"] = samples[5]["token"]
    elif how == "nan_yaw":
        yaw = np.array(samples[6]["gt_agent_fut_yaw"], dtype=np.float32)
        yaw.flat[0] = np.nan
        samples[6]["gt_agent_fut_yaw"] = yaw
    with open(data / INFOS_NAME, "wb") as f:
        pickle.dump(top, f)
    return data


@pytest.mark.parametrize(("how", "message"), [
    ("shuffled", "not in time order"), ("duplicate", "more than once"),
    ("nan_yaw", "'gt_agent_fut_yaw' holds non-finite"),
])
def test_check_and_dataset_share_one_validation(synthetic_data, tmp_path, capsys, how,
                                                message):
    data = _broken_split(synthetic_data, tmp_path, how)
    assert main(["data", "check", str(data)]) == 2
    line = _one_error_line(capsys)
    assert message in line and INFOS_NAME in line and "token" in line
    with pytest.raises(DataError, match=message):
        WindowDataset(data, data / INFOS_NAME)


def test_dataset_errors_name_the_window_token(synthetic_data, tmp_path):
    data = _split_copy(synthetic_data, tmp_path / "d")
    ds = WindowDataset(data, data / INFOS_NAME)
    scene, start = ds.index[0]
    victim = ds.infos[scene][start + 1]["token"]
    (data / "gts" / scene / victim / "labels.npz").write_bytes(b"torn")
    with pytest.raises(DataError, match=rf"window 0 \(scene '{scene}', token .*{victim}"):
        ds[0]


# --- 6. a torn metrics.jsonl line does not stop a resume -----------------------------------


def test_torn_metrics_line_is_tolerated_on_resume(tmp_path):
    reference = _train_toy(tmp_path / "a")
    with pytest.raises(KeyboardInterrupt):
        _train_toy(tmp_path / "b", fail_at=18)
    log = tmp_path / "b" / "metrics.jsonl"
    log.write_text(log.read_text() + '{"stage": "toy", "split": "tra')  # killed mid-write
    resumed = _train_toy(tmp_path / "b", resume=tmp_path / "b")
    for key, value in reference.items():
        assert torch.equal(value, resumed[key]), key
    events = [json.loads(x) for x in log.read_text().splitlines()]
    assert [e["step"] for e in events if e["split"] == "train"] == [2, 4, 6, 8]


# --- 7. files get the umask's mode -----------------------------------------------------------


@pytest.mark.parametrize(("umask", "file_mode", "dir_mode"), [(0o022, 0o644, 0o755),
                                                              (0o027, 0o640, 0o750)])
def test_atomic_files_follow_the_umask(tmp_path, umask, file_mode, dir_mode):
    old = os.umask(umask)
    try:
        atomic_write_text(tmp_path / "f.json", "{}")
        with atomic_dir(tmp_path / "scene") as d:
            (d / "x").write_text("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "f.json").stat().st_mode) == file_mode
    assert stat.S_IMODE((tmp_path / "scene").stat().st_mode) == dir_mode


def test_atomic_dir_syncs_its_files_before_the_rename(tmp_path, monkeypatch):
    """Files written without an fsync of their own (labels.npz) reach the disk before the
    directory takes its name, so a crash cannot leave the name on torn frames."""
    import occplan.atomic as atomic

    synced, renamed = [], []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real_fsync(fd)

    def replace(src, dst):
        renamed.append((list(synced), str(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    monkeypatch.setattr(atomic.os, "replace", replace)
    with atomic_dir(tmp_path / "scene") as d:
        for token in ("a", "b"):
            (d / token).mkdir()
            (d / token / "labels.npz").write_bytes(b"x")
    before, target = renamed[0]
    assert target == str(tmp_path / "scene")
    assert sum(p.endswith("labels.npz") for p in before) == 2


# --- 8. one line instead of a traceback ------------------------------------------------------


def test_disk_full_and_internal_errors_are_one_line(synthetic_data, monkeypatch, capsys):
    import occplan.data.check as check

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/data/out.json")

    monkeypatch.setattr(check, "check_dataset", full)
    assert main(["data", "check", str(synthetic_data.data_root)]) == 1
    assert "No space left on device: /data/out.json" in _one_error_line(capsys)

    def bug(*args, **kwargs):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(check, "check_dataset", bug)
    assert main(["data", "check", str(synthetic_data.data_root)]) == 1
    assert "internal error: ZeroDivisionError" in _one_error_line(capsys)


def test_unreadable_pickle_is_one_line(synthetic_data, monkeypatch, capsys):
    real = Path.read_bytes

    def denied(self):
        if self.name == INFOS_NAME:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", denied)
    assert main(["data", "check", str(synthetic_data.data_root)]) == 2
    assert "Permission denied" in _one_error_line(capsys)


def test_plan_rejects_strings():
    from occplan.planner import Planner

    planner = Planner(None)
    occ = np.full((5, 200, 200, 16), 17, np.uint8)
    with pytest.raises(DataError, match="history_disp"):
        planner.plan(occ, "fast", occupancy="copy")
    with pytest.raises(DataError, match="command"):
        planner.plan(occ, np.zeros((5, 2)), command="left", occupancy="copy")
    with pytest.raises(DataError, match="yaw_change"):
        planner.plan(occ, np.zeros((5, 2)), yaw_change="0.1", occupancy="copy")


def test_yaml_off_is_the_word_off(tmp_path):
    from worldmodel.train.config import load_train_config

    path = tmp_path / "t.yaml"
    path.write_text("tokenizer:\n  loop:\n    amp: off\n")
    assert load_train_config(path).tokenizer.loop.amp == "off"
    path.write_text("tokenizer:\n  loop:\n    amp: on\n")
    with pytest.raises(ConfigError, match="amp"):
        load_train_config(path)


def test_numba_without_a_writable_cache_still_imports(tmp_path):
    """numba raises at definition time when no cache directory is writable; the kernels
    ask occplan.jitcache first (the same lines as controllers/kernels.py)."""
    mod = tmp_path / "kmod.py"
    mod.write_text("from numba import njit\nfrom occplan.jitcache import cache_available\n"
                   "_JIT = {'cache': cache_available(lambda: None)}\n"
                   "@njit(**_JIT)\ndef f(x):\n    return x + 1\n")
    (tmp_path / "__pycache__").write_text("not a directory")
    blocked = tmp_path / "a_file"
    blocked.write_text("x")
    env = {**os.environ, "HOME": str(blocked), "XDG_CACHE_HOME": str(blocked),
           "NUMBA_CACHE_DIR": str(blocked / "numba"),
           "PYTHONPATH": os.pathsep.join([str(tmp_path), str(Path(__file__).parents[1])])}
    run = subprocess.run([sys.executable, "-B", "-c", "import kmod; print(kmod.f(1))"],
                         env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "2" and "cannot cache compiled kernels" in run.stderr


# --- 9. plan() flags a history it cannot represent -------------------------------------------


@pytest.mark.parametrize(("disp_last", "yaw", "flag"), [
    ((0.0, -5.0), None, "reversing"),
    ((0.0, 25.0), None, "beyond the vehicle"),  # 50 m/s: above the 40 m/s range
    ((0.0, 5.0), 10.0, "steering range"),
    ((0.0, 5.0), 0.05, None),
])
def test_plan_flags_unrepresentable_histories(disp_last, yaw, flag):
    from occplan.planner import STATUS_OK, STATUS_UNREPRESENTABLE_HISTORY, Planner

    planner = Planner(None)
    occ = np.full((5, 200, 200, 16), 17, np.uint8)
    disp = np.tile(np.asarray(disp_last, float), (5, 1))
    modes = np.tile(np.cumsum(np.full((6, 2), [0.0, 5.0]), 0)[None], (3, 1, 1))
    r = planner.plan_sources(occ, disp, sources=("copy",), yaw_change=yaw,
                             reference_lidar=modes[2])["copy"]["none"]
    if flag is None:
        assert r.status == STATUS_OK and r.warnings == ()
    else:
        assert r.status == STATUS_UNREPRESENTABLE_HISTORY
        assert len(r.warnings) == 1 and flag in r.warnings[0]


def test_training_resume_with_other_inputs_is_refused(tmp_path):
    from occplan.fingerprint import fingerprint, record_fingerprint

    data = tmp_path / "infos.pkl"
    data.write_bytes(b"a")
    first = fingerprint({"stage": "tokenizer", "seed": 0}, checkpoints=[data])
    record_fingerprint(tmp_path / "run", first, "training run", resume=False)
    record_fingerprint(tmp_path / "run", first, "training run", resume=True)  # same: fine
    data.write_bytes(b"b")
    other = fingerprint({"stage": "tokenizer", "seed": 0}, checkpoints=[data])
    with pytest.raises(DataError, match=r"--resume .* \(the checkpoint differ"):
        record_fingerprint(tmp_path / "run", other, "training run", resume=True)
    with pytest.raises(DataError, match="settings.seed"):
        record_fingerprint(tmp_path / "run", first | {"settings": {"stage": "tokenizer",
                                                                   "seed": 1}},
                           "training run", resume=True)
