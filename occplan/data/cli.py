"""``occplan data`` sub-commands: ``synth`` (generate) and ``check`` (validate)."""

from __future__ import annotations

import argparse

from occplan.errors import DataError


def _not_ready(args: argparse.Namespace) -> int:
    raise DataError(f"'occplan data {args.data_command}' is not available yet")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``data`` command and its sub-commands to ``subparsers``."""
    parser = subparsers.add_parser("data", help="generate and validate datasets")
    sub = parser.add_subparsers(dest="data_command", required=True, metavar="ACTION")
    synth = sub.add_parser("synth", help="generate a synthetic dataset")
    synth.set_defaults(func=_not_ready)
    check = sub.add_parser("check", help="validate a dataset")
    check.set_defaults(func=_not_ready)
