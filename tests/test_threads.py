"""Thread count and OpenMP wait policy from the environment (occplan.threads)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from occplan import threads
from occplan.errors import ConfigError


def test_env_parsing():
    assert threads.threads_from_env({}) is None
    assert threads.threads_from_env({"OCCPLAN_THREADS": " 3 "}) == 3
    for bad in ("0", "-1", "two"):
        with pytest.raises(ConfigError, match="OCCPLAN_THREADS"):
            threads.threads_from_env({"OCCPLAN_THREADS": bad})
    assert threads.wait_policy_from_env({}) == "passive"
    assert threads.wait_policy_from_env({"OCCPLAN_WAIT_POLICY": "Active"}) == "active"
    with pytest.raises(ConfigError, match="OCCPLAN_WAIT_POLICY"):
        threads.wait_policy_from_env({"OCCPLAN_WAIT_POLICY": "spin"})


def test_prepare_environment_after_torch_changes_nothing():
    env = {"OCCPLAN_WAIT_POLICY": "passive"}
    assert "torch" in sys.modules
    assert threads.prepare_environment(env) == "active"
    assert "OMP_WAIT_POLICY" not in env


def test_prepare_environment_before_torch_and_explicit_setting_wins():
    code = ("import os, sys; from occplan import threads; "
            "print(threads.prepare_environment(), 'torch' in sys.modules)")
    env = {"PATH": "", "OCCPLAN_WAIT_POLICY": "passive"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["passive", "False"]
    env["OMP_WAIT_POLICY"] = "ACTIVE"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["active", "False"]


def test_set_threads(monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("OCCPLAN_THREADS", "1")
        assert threads.set_threads() == 1
        assert threads.set_threads(2) == 2
        with pytest.raises(ConfigError, match="threads"):
            threads.set_threads(0)
        assert threads.thread_settings()["threads"] == 2
    finally:
        torch.set_num_threads(before)
