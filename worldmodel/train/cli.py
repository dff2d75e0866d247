"""``occplan train tokenizer|worldmodel``: the two OccWorld training stages.

Single process::

    occplan train tokenizer --config configs/worldmodel/tiny.yaml \
        --train-config configs/train/tiny-synth.yaml --data-root D --infos D/train.pkl --out R1

Several processes / GPUs / nodes: launch the same module under ``torchrun``
(``python -m worldmodel.train.cli`` takes the same arguments as ``occplan train``).
"""

from __future__ import annotations

import argparse
import sys


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="model config (configs/worldmodel/*.yaml)")
    p.add_argument("--train-config", default=None,
                   help="training config (configs/train/*.yaml); default: paper defaults")
    p.add_argument("--data-root", required=True, help="training split data root (holds gts/)")
    p.add_argument("--infos", required=True, help="training split info pickle")
    p.add_argument("--val-data-root", default=None,
                   help="validation split data root (default: --data-root)")
    p.add_argument("--val-infos", default=None,
                   help="validation split info pickle (omit to skip validation)")
    p.add_argument("--out", required=True, help="run directory (created)")
    p.add_argument("--resume", action="store_true",
                   help="continue exactly from OUT/checkpoints/last.pt")
    p.add_argument("--force", action="store_true",
                   help="without --resume: OUT holds a run (or other files): delete the run's "
                        "files there and start afresh")
    p.add_argument("--stop-at", type=int, default=None, metavar="STEP",
                   help="end after STEP steps; the learning-rate schedule still spans max_steps")
    p.add_argument("--seed", type=int, default=None, help="override the training config's seed")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto: the GPU of LOCAL_RANK when CUDA is available, else CPU")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads per process (0: torch's default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _args(ns: argparse.Namespace):
    # imported here so that `occplan --help` does not load torch and the model code
    from worldmodel.train.run import RunArgs, check_paths

    args = RunArgs(
        model_config=ns.config, train_config=ns.train_config, data_root=ns.data_root,
        infos=ns.infos, out=ns.out, val_data_root=ns.val_data_root, val_infos=ns.val_infos,
        tokenizer=getattr(ns, "tokenizer", None), resume=ns.resume, force=ns.force,
        stop_at=ns.stop_at,
        seed=ns.seed,
        device=ns.device, threads=ns.threads, progress=not ns.no_progress,
    )
    check_paths(args)
    return args


def _print(metrics: dict[str, float]) -> None:
    for key in sorted(metrics):
        print(f"{key}: {metrics[key]:.6g}")


def _run_tokenizer(ns: argparse.Namespace) -> int:
    from worldmodel.train.run import train_tokenizer

    metrics = train_tokenizer(_args(ns))
    _print(metrics)
    if metrics.get("unreachable_classes", 0) > 0:
        print(f"warning: the tokenizer's decoder can never predict "
              f"{int(metrics['unreachable_classes'])} classes (their embedding rows lie inside "
              f"the others' convex hull; run.json lists them): a larger tokenizer.class_dim "
              f"avoids it (docs/worldmodel.md, 'The tiny configuration')", file=sys.stderr)
    return 0


def _run_worldmodel(ns: argparse.Namespace) -> int:
    from worldmodel.train.run import train_worldmodel

    _print(train_worldmodel(_args(ns)))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train`` with ``tokenizer`` and ``worldmodel`` to the occplan CLI."""
    parser = subparsers.add_parser(
        "train", help="train the world model (stage 1 tokenizer, stage 2 transformer)",
        description="Two-stage OccWorld training; run under torchrun for several processes.")
    sub = parser.add_subparsers(dest="train_command", required=True, metavar="STAGE")
    tok = sub.add_parser("tokenizer", help="stage 1: the VQ-VAE scene tokenizer")
    _add_common(tok)
    tok.set_defaults(func=_run_tokenizer)
    wm = sub.add_parser("worldmodel", help="stage 2: the transformer on frozen, cached tokens")
    _add_common(wm)
    wm.add_argument("--tokenizer", required=True,
                    help="stage-1 checkpoint (RUN_DIR/tokenizer.safetensors)")
    wm.set_defaults(func=_run_worldmodel)


def main(argv: list[str] | None = None) -> int:
    """``python -m worldmodel.train.cli tokenizer|worldmodel ...`` (the torchrun entry);
    failures end in one line and an exit status, as ``occplan train``'s do."""
    from occplan.cli import exit_status

    parser = argparse.ArgumentParser(prog="python -m worldmodel.train.cli")
    register(parser.add_subparsers(dest="command", required=True))
    ns = parser.parse_args(["train", *(argv if argv is not None else sys.argv[1:])])
    try:
        return int(ns.func(ns) or 0)
    except (Exception, KeyboardInterrupt) as err:  # noqa: BLE001 - the one-line contract
        return exit_status(err, "occplan train")


if __name__ == "__main__":
    sys.exit(main())
