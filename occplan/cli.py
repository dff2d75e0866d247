"""``occplan`` command line.

Each sub-command lives next to the code it drives and exposes a ``register``
function, which adds its parser and sets ``func`` (called with the parsed
namespace, returning an exit code). :data:`COMMANDS` names them all, so that
``occplan --help`` lists every command without importing any (torch, the solvers)
and ``occplan CMD`` imports only the module of CMD. Errors occplan raises on purpose
(:class:`occplan.errors.OccplanError`) are printed as one line, exit status 2; any
other failure (disk full, permission denied, a bug) as one line, exit status 1.

Before anything imports torch, the OpenMP wait policy is set (passive unless
``OCCPLAN_WAIT_POLICY`` / ``OMP_WAIT_POLICY`` say otherwise) and ``OCCPLAN_THREADS``
sets torch's threads (:mod:`occplan.threads`; a command's ``--threads`` overrides it).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from occplan import threads
from occplan.errors import OccplanError

COMMANDS: dict[str, tuple[str, str, str]] = {
    "data": ("occplan.data.cli", "register", "generate and validate datasets"),
    "train": ("worldmodel.train.cli", "register",
              "train the world model (stage 1 tokenizer, stage 2 transformer)"),
    "convert-checkpoint": ("worldmodel.cli", "register", "convert a public OccWorld "
                           "checkpoint (.pth) into an occplan checkpoint"),
    "eval": ("occplan.eval.cli", "register", "planning evaluation: learned vs MPC plans "
             "(published protocol + occplan metrics)"),
    "eval-forecast": ("occplan.eval.cli", "register",
                      "forecast mIoU / IoU at 1/2/3 s beside Copy & Paste"),
    "calibrate": ("occplan.eval.cli", "register", "fit the occupancy probability's "
                  "calibration on a tuning split"),
    "eval-merge": ("occplan.eval.cli", "register",
                   "pool finished evaluations of several splits into one table"),
    "eval-compare": ("occplan.eval.cli", "register", "compare two sets of finished "
                     "evaluations window by window (e.g. a candidate checkpoint vs the "
                     "shipped one)"),
    "ablate": ("occplan.eval.cli", "register_ablate",
               "run an ablation grid through the evaluation"),
    "score": ("occplan.eval.cli", "register_plans",
              "score a file of plans from any planner with the evaluation's metrics"),
    "refine": ("occplan.eval.cli", "register_plans", "refine a file of plans with the MPC "
               "on GT / forecast occupancy and score both"),
    "rule-plans": ("occplan.eval.cli", "register_plans", "write the plans of a rule-based "
                   "planner (cv-idm, pdm-closed) over a split as a plans file"),
    "viz": ("occplan.viz.render", "register",
            "render an evaluated sample: BEV figure, GIF, forecast strip"),
    "sim": ("occplan.sim.cli", "register", "closed-loop simulation: the planner drives the "
            "ego in reactive synthetic scenes or a replayed log (records, resume, shards)"),
    "sim-viz": ("occplan.viz.sim_gif", "register", "GIF of one closed-loop episode (BEV: "
                "driven path, plans, agents)"),
    "demo": ("occplan.demo", "register",
             "the whole stack on a synthetic split (the README's first command)"),
}  # fmt: skip
"""command -> (module, register function, help): what ``occplan --help`` lists."""


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("occplan")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown"


def build_parser(command: str | None = None, lazy: bool = False) -> argparse.ArgumentParser:
    """The parser of every command (``lazy``: only ``command``'s is imported and built, the
    others are listed by name and help)."""
    parser = argparse.ArgumentParser(
        prog="occplan",
        description="Model-predictive planning on an OccWorld occupancy world model.",
    )
    parser.add_argument("--version", action="version", version=f"occplan {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    if lazy and command in COMMANDS:  # its module may register more commands than this
        module, func, _ = COMMANDS[command]
        getattr(importlib.import_module(module), func)(sub)
    for name, (module, func, help_) in COMMANDS.items():
        if name in sub.choices:
            continue
        if lazy:
            sub.add_parser(name, help=help_, add_help=False)
        else:
            getattr(importlib.import_module(module), func)(sub)
    return parser


EXIT_INTERNAL = 1  # an environment or internal failure (disk full, no permission, a bug)
EXIT_BAD_INPUT = 2  # the input (a file, an argument, a config) is wrong: the message says how


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.strerror:
        where = f": {err.filename}" if err.filename else ""
        return f"{err.strerror}{where}"
    text = " ".join(str(err).split())
    return text or type(err).__name__


def exit_status(err: BaseException, command: str) -> int:
    """Print the one line that ends a failed ``command`` and return its exit status:
    ``EXIT_BAD_INPUT`` (2) for occplan's own errors about the input, ``EXIT_INTERNAL`` (1)
    for an OSError (disk full, permission denied) or an unexpected exception (re-raised,
    traceback and all, with ``OCCPLAN_TRACEBACK=1``), 130 on Ctrl-C, 0 for a closed
    output pipe (piped into e.g. ``head``, which has exited)."""
    if isinstance(err, OccplanError):
        print(f"{command}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if isinstance(err, KeyboardInterrupt):
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    if isinstance(err, BrokenPipeError):
        sys.stderr.close()
        return 0
    if isinstance(err, OSError):
        print(f"{command}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_INTERNAL
    if os.environ.get("OCCPLAN_TRACEBACK"):
        raise err
    print(f"{command}: internal error: {type(err).__name__}: {_one_line(err)} (set "
          "OCCPLAN_TRACEBACK=1 for the traceback)", file=sys.stderr)
    return EXIT_INTERNAL


def main(argv: list[str] | None = None) -> int:
    """Run one command; every failure ends in one line on stderr and an exit status
    (:func:`exit_status`)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    name = next((a for a in argv if not a.startswith("-")), None)
    command = "occplan"
    try:
        threads.prepare_environment()  # before build_parser's imports load torch
        parser = build_parser(name, lazy=True)
        args = parser.parse_args(argv)
        command = f"occplan {args.command}"
        threads.set_threads()
        return int(args.func(args) or 0)
    except (Exception, KeyboardInterrupt) as err:  # noqa: BLE001 - the one-line contract
        return exit_status(err, command)


if __name__ == "__main__":
    sys.exit(main())
