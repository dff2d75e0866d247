"""The command line: every command listed without importing it, --version."""

from __future__ import annotations

import subprocess
import sys

from occplan.cli import COMMANDS, build_parser, main


def _subcommands(parser):
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return {a.dest: a.help for a in action._choices_actions}


def test_the_lazy_listing_is_the_full_one():
    assert _subcommands(build_parser()) == {k: v[2] for k, v in COMMANDS.items()}
    assert _subcommands(build_parser(lazy=True)) == _subcommands(build_parser())


def test_help_imports_no_heavy_module():
    code = ("import sys\nfrom occplan.cli import main\ntry:\n    main(['--help'])\n"
            "except SystemExit:\n    pass\n"
            "print(sorted(m for m in ('torch', 'casadi', 'osqp', 'scipy', 'numba') "
            "if m in sys.modules))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout  # fmt: skip
    assert out.strip().splitlines()[-1] == "[]"


def test_version(capsys):
    try:
        main(["--version"])
    except SystemExit as e:
        assert e.code == 0
    assert capsys.readouterr().out.startswith("occplan ")


def test_each_command_builds_alone():
    """`occplan CMD` builds CMD's parser (and its module's others) beside placeholders."""
    for name in COMMANDS:
        assert name in _subcommands(build_parser(name, lazy=True))
