"""The README as written: its Python blocks run, its commands parse, its links resolve."""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path

import pytest

from occplan.cli import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCK = re.compile(r"```(\w*)\n(.*?)```", re.S)


def blocks(lang: str) -> list[str]:
    return [body for tag, body in BLOCK.findall(README.read_text()) if tag == lang]


def commands() -> list[str]:
    out = []
    for body in blocks("bash"):
        for line in body.splitlines():
            line = line.split(" #")[0].strip()
            if line.startswith("occplan "):
                out.append(line)
    return out


def test_the_readme_is_short_and_names_no_outside_file():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    assert "/work/" not in text and "../shared" not in text and "shared/spec" not in text


def test_every_link_is_a_file_of_the_repository():
    for target in re.findall(r"\]\(([^)#]+)\)", README.read_text()):
        if not target.startswith("http"):
            assert (README.parent / target).exists(), target


@pytest.mark.parametrize("line", commands())
def test_every_command_parses(line):
    """Each `occplan ...` line of the README is a valid command line (flags as written)."""
    argv = shlex.split(line)[1:]
    assert build_parser().parse_args(argv).func


def test_the_python_blocks_run(synthetic_data, tmp_path, monkeypatch):
    """The README's Python blocks, in order, on a small synthetic split in place of
    data/val1234 (the README's `occplan data synth` command makes the real one)."""
    (tmp_path / "data").mkdir()
    os.symlink(synthetic_data.data_root, tmp_path / "data" / "val1234")
    assert (tmp_path / "data/val1234/nuscenes_infos_val_temporal_v3_scene.pkl").is_file()
    monkeypatch.chdir(tmp_path)
    code = blocks("python")
    assert len(code) >= 2
    for body in code:
        exec(compile(body, str(README), "exec"), {})
    from occplan.planners import read_plans

    assert len(read_plans(tmp_path / "plans.jsonl")) == 4
