"""``occplan sim``: closed-loop episodes on reactive synthetic scenes or a replayed log
(docs/sim.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from occplan.data.synthetic.config import MIXES, resolve_kinds
from occplan.sim.rows import DEFAULT_ROWS, ROWS


def register(sub) -> None:
    p = sub.add_parser("sim", help="closed-loop simulation: the planner drives the ego in "
                       "reactive synthetic scenes or a replayed log (records, resume, shards)",
                       description=__doc__)  # fmt: skip
    p.add_argument("--out", required=True, help="results folder (resumed when it holds a run "
                   "with the same settings)")  # fmt: skip
    p.add_argument("--data", default=None, help="a real-format dataset root (Occ3D gts + "
                   "info pickle): log replay of its scenes instead of reactive synthetic "
                   "ones")  # fmt: skip
    p.add_argument("--infos", default=None, help="the info pickle of --data (default: the "
                   "--split one under it)")  # fmt: skip
    p.add_argument("--seed", type=int, default=1234, help="scene seed (default 1234; use "
                   "seeds never used in training)")  # fmt: skip
    p.add_argument("--scenes", type=int, default=6, help="number of episodes (default 6)")
    p.add_argument("--split", default="val", choices=("train", "val"),
                   help="split id of the scene seeds (default val)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--kinds", default=None, help="comma list of scenario kinds, round robin")
    g.add_argument("--mix", default=None, choices=sorted(MIXES),
                   help="a named mix of kinds (default: every kind)")
    p.add_argument("--duration", type=float, default=8.0,
                   help="[s] closed loop per episode after the 2 s of expert history (8-20)")
    p.add_argument("--rows", default=",".join(DEFAULT_ROWS),
                   help=f"comma list of planner rows from {list(ROWS)} "
                        f"(default {','.join(DEFAULT_ROWS)})")  # fmt: skip
    p.add_argument("--checkpoint", default="occworld-tiny-synth",
                   help="world model: shipped name or checkpoint path")
    p.add_argument("--workers", type=int, default=1, help="processes (episodes are sharded; "
                   "the result equals one process's; under torchrun the ranks shard "
                   "instead)")  # fmt: skip
    p.add_argument("--force", action="store_true", help="discard a run with other settings "
                   "in --out")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from occplan.sim.runner import SimSettings, run_sim

    if args.kinds is None and args.mix is None:
        kinds = resolve_kinds(mix="all")
    else:
        kinds = resolve_kinds(args.kinds, args.mix)
    settings = SimSettings(seed=args.seed, scenes=args.scenes, split=args.split, kinds=kinds,
                           duration=args.duration,
                           rows=tuple(r.strip() for r in args.rows.split(",") if r.strip()),
                           checkpoint=args.checkpoint, data=args.data,
                           infos=args.infos)  # fmt: skip
    records = run_sim(settings, args.out, workers=args.workers, force=args.force,
                      progress=not args.no_progress)
    if records:  # under torchrun only rank 0 assembles, and prints
        print((Path(args.out) / "table.md").read_text(), end="")
    return 0
