"""``occplan`` command line.

Each sub-command lives next to the code it drives and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (called with
the parsed namespace, returning an exit code). Errors occplan raises on purpose
(:class:`occplan.errors.OccplanError`) are printed as one line, exit status 2.
"""

from __future__ import annotations

import argparse
import sys

from occplan.errors import OccplanError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="occplan",
        description="Model-predictive planning on an OccWorld occupancy world model.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # Imported here so that `occplan --help` lists every command in one place.
    from occplan.data import cli as data_cli

    data_cli.register(sub)
    from worldmodel.train import cli as train_cli

    train_cli.register(sub)
    from worldmodel import cli as worldmodel_cli

    worldmodel_cli.register(sub)
    from occplan import demo
    from occplan.eval import ablate, render
    from occplan.eval import cli as eval_cli

    eval_cli.register(sub)
    ablate.register(sub)
    render.register(sub)
    demo.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except OccplanError as err:
        print(f"occplan {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"occplan {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
