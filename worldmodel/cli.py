"""``occplan convert-checkpoint``: import a reference OccWorld .pth into occplan's format."""

from __future__ import annotations

import argparse

from worldmodel.config import OccWorldConfig, load_occworld_config


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "convert-checkpoint",
        help="convert a public OccWorld checkpoint (.pth) into an occplan checkpoint",
        description="Map every key of the reference OccWorld state_dict onto occplan's "
                    "world model, check every shape, refuse incomplete input, and write a "
                    "safetensors checkpoint (loading it never executes code).",
    )
    p.add_argument("ref", metavar="REF.pth", help="reference checkpoint (state_dict or "
                   "{'state_dict': ...}), read with torch.load(weights_only=True)")
    p.add_argument("out", metavar="OUT", help="output occplan checkpoint (.safetensors)")
    p.add_argument("--config", default=None, help="world-model YAML (default: the published "
                   "configuration, configs/worldmodel/occworld.yaml)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from worldmodel.convert import convert_reference_checkpoint

    config = load_occworld_config(args.config) if args.config else OccWorldConfig()
    report = convert_reference_checkpoint(args.ref, args.out, config)
    print(f"{report.summary()}; wrote {report.out_path}")
    return 0
