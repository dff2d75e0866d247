"""``occplan`` command line.

Each sub-command lives next to the code it drives and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (called with
the parsed namespace, returning an exit code). Errors occplan raises on purpose
(:class:`occplan.errors.OccplanError`) are printed as one line, exit status 2; any
other failure (disk full, permission denied, a bug) as one line, exit status 1.

Before anything imports torch, the OpenMP wait policy is set (passive unless
``OCCPLAN_WAIT_POLICY`` / ``OMP_WAIT_POLICY`` say otherwise) and ``OCCPLAN_THREADS``
sets torch's threads (:mod:`occplan.threads`; a command's ``--threads`` overrides it).
"""

from __future__ import annotations

import argparse
import os
import sys

from occplan import threads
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
    from occplan.eval import cli as eval_cli
    from occplan.viz import render

    eval_cli.register(sub)
    eval_cli.register_ablate(sub)
    eval_cli.register_plans(sub)
    render.register(sub)
    demo.register(sub)
    return parser


EXIT_INTERNAL = 1  # an environment or internal failure (disk full, no permission, a bug)
EXIT_BAD_INPUT = 2  # the input (a file, an argument, a config) is wrong: the message says how


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.strerror:
        where = f": {err.filename}" if err.filename else ""
        return f"{err.strerror}{where}"
    text = " ".join(str(err).split())
    return text or type(err).__name__


def main(argv: list[str] | None = None) -> int:
    """Run one command; every failure ends in one line on stderr and an exit status:
    ``EXIT_BAD_INPUT`` (2) for occplan's own errors about the input, ``EXIT_INTERNAL`` (1)
    for an OSError (disk full, permission denied) or an unexpected exception (its
    traceback with ``OCCPLAN_TRACEBACK=1``), 130 on Ctrl-C."""
    command = "occplan"
    try:
        threads.prepare_environment()  # before build_parser's imports load torch
        parser = build_parser()
        args = parser.parse_args(argv)
        command = f"occplan {args.command}"
        threads.set_threads()
        return int(args.func(args) or 0)
    except OccplanError as err:
        print(f"{command}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`, which has exited
        sys.stderr.close()
        return 0
    except OSError as err:
        print(f"{command}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_INTERNAL
    except Exception as err:  # noqa: BLE001 - the documented one-line contract
        if os.environ.get("OCCPLAN_TRACEBACK"):
            raise
        print(f"{command}: internal error: {type(err).__name__}: {_one_line(err)} (set "
              "OCCPLAN_TRACEBACK=1 for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
