"""``occplan sim`` under torchrun: the ranks shard the episodes, rank 0 assembles, and the
files equal a single process's."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from occplan.sim.runner import SimSettings, run_sim

from .ports import free_port

SETTINGS = SimSettings(seed=5, scenes=3, kinds=("cut_in", "turn"), duration=1.0,
                       rows=("expert", "cv"))  # fmt: skip


def _files(path):
    out = {name: (path / name).read_text()
           for name in ("per_episode.jsonl", "metrics.json", "table.md", "facts.md")}
    for p in sorted((path / "records").glob("*.npz")):
        with np.load(p) as z:
            out[p.name] = {k: z[k].tobytes() for k in z.files}
    return out


def test_torchrun_ranks_shard_the_episodes_and_equal_one_process(tmp_path):
    single = tmp_path / "single"
    run_sim(SETTINGS, single, progress=False)
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", str(free_port()), "-m", "occplan.cli", "sim", "--out", str(out),
           "--seed", "5", "--scenes", "3", "--kinds", "cut_in,turn", "--duration", "1.0",
           "--rows", "expert,cv", "--no-progress"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _files(out) == _files(single)
    assert proc.stdout.count("All scenario kinds") == 1  # one table, printed by rank 0 only


def test_torchrun_ranks_all_stop_on_rank_zeros_refusal(tmp_path):
    """A foreign --out: rank 0 checks it (occplan.fingerprint.guard_on_rank_zero), the
    ranks end with the same one line, and nothing is written there. torchrun terminates
    the other ranks as soon as one exits with an error, so on a loaded machine the slower
    rank may be stopped before it prints: one or two identical lines."""
    out = tmp_path / "foreign"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", str(free_port()), "-m", "occplan.cli", "sim", "--out", str(out),
           "--seed", "5", "--scenes", "2", "--duration", "1.0", "--rows", "expert,cv",
           "--no-progress"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode != 0
    lines = [x for x in proc.stderr.splitlines() if x.startswith("occplan sim: error:")]
    assert 1 <= len(lines) <= 2 and len(set(lines)) == 1 and "not empty" in lines[0]
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
