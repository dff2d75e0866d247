"""Evaluations bound the MPC by iterations, not wall-clock: records do not depend on load."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from occplan.eval.records import record_path
from occplan.eval.runner import EvalSettings, configs_of, evaluate

from .planner_fixtures import write_micro_checkpoint

HOG_SECONDS = 120  # the hog stops itself after this even if the test is killed
HOG = f"import time\nt = time.time()\nwhile time.time() - t < {HOG_SECONDS}: pass\n"


@pytest.fixture(scope="module")
def settings(synthetic_data, tmp_path_factory):
    ckpt = write_micro_checkpoint(tmp_path_factory.mktemp("ckpt") / "micro.safetensors")
    return EvalSettings(
        data_root=str(synthetic_data.data_root), infos=str(synthetic_data.infos_path),
        checkpoint=str(ckpt), controllers=("osqp", "casadi"), occupancy=("forecast",),
        max_samples=1,
    )  # fmt: skip


def test_eval_mpc_has_no_wall_clock_limit(settings):
    _, mpc = configs_of(settings)
    assert mpc.osqp.time_limit is None and mpc.casadi.time_limit is None
    _, timed = configs_of(EvalSettings(**{**vars(settings),
                                          "mpc_overrides": {"osqp": {"time_limit": 0.1}}}))
    assert timed.osqp.time_limit == 0.1  # a run may still ask for one


def _records(out, n):
    """Every record field but the wall-clock measurements."""
    recs = []
    for i in range(n):
        data = json.loads(record_path(out, i).read_text())
        data.pop("timings", None)
        for row in data.get("rows", {}).values():
            row.pop("solve_time", None)
        recs.append(data)
    return recs


def test_records_identical_under_a_parallel_cpu_hog(settings, tmp_path):
    evaluate(settings, tmp_path / "quiet", progress=False)
    quiet = _records(tmp_path / "quiet", settings.max_samples)
    assert {"osqp/forecast", "casadi/forecast"} <= set(quiet[0]["rows"])
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(os.cpu_count() or 2)]
    try:
        evaluate(settings, tmp_path / "loaded", progress=False)
    finally:
        for p in hogs:
            p.kill()
            p.wait()
    assert _records(tmp_path / "loaded", settings.max_samples) == quiet


def test_time_limit_is_positive_or_none():
    from controllers import CasadiOptions, OSQPOptions
    from occplan.errors import ConfigError

    assert OSQPOptions(time_limit=None).time_limit is None
    for cls in (OSQPOptions, CasadiOptions):
        with pytest.raises(ConfigError, match="time_limit"):
            cls(time_limit=0.0)
