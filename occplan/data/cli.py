"""``occplan data`` sub-commands: ``synth`` (generate a synthetic dataset), ``check`` and
``nuscenes`` (nuScenes tables -> info pickle)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from tqdm import tqdm

from occplan.data.formats import SPLITS


def _synth(args: argparse.Namespace) -> int:
    from occplan.data.synthetic import generate_dataset
    from occplan.data.synthetic.config import resolve_kinds

    kinds = resolve_kinds(args.kinds, args.mix)
    t0 = time.perf_counter()
    with tqdm(total=args.scenes, unit="scene", disable=args.quiet) as bar:
        path = generate_dataset(
            args.out,
            args.scenes,
            args.frames,
            seed=args.seed,
            split=args.split,
            progress=lambda n: bar.update(n - bar.n),
            kinds=kinds,
        )
    dt = time.perf_counter() - t0
    print(f"wrote {path} ({args.scenes} scenes x {args.frames} frames) in {dt:.1f} s")
    return 0


def _check(args: argparse.Namespace) -> int:
    from occplan.data.check import check_dataset, format_summary
    from occplan.data.formats import load_infos_file

    infos = args.infos
    if infos is None:
        found = sorted(Path(args.data_root).glob("nuscenes_infos_*_temporal_v3_scene.pkl"))
        if len(found) != 1:
            from occplan.errors import DataError

            raise DataError(
                f"{args.data_root}: pass --infos (found {len(found)} info pickles: "
                f"{[p.name for p in found]})"
            )
        infos = found[0]
    total = sum(len(v) for v in load_infos_file(infos)["infos"].values())
    with tqdm(total=total, unit="frame", disable=args.quiet) as bar:
        summary = check_dataset(
            args.data_root, infos, every=args.every, progress=lambda n: bar.update(n - bar.n)
        )
    print(f"{infos}: OK")
    print(format_summary(summary))
    return 0


def _nuscenes(args: argparse.Namespace) -> int:
    from occplan.data.nuscenes.convert import convert

    t0 = time.perf_counter()
    bar = tqdm(total=0, disable=args.quiet, unit_scale=True)
    stage = [""]

    def progress(what: str, done: int, total: int) -> None:
        if what != stage[0]:  # one bar, reset per stage: characters of a table, then scenes
            stage[0] = what
            bar.reset(total=total)
            bar.unit = "scene" if what.startswith("convert") else "B"
            bar.unit_scale = bar.unit == "B"
            bar.set_description(what)
        bar.update(done - bar.n)

    try:
        paths = convert(
            args.tables,
            args.version,
            args.occ3d,
            args.out,
            splits=args.split,
            can_bus=args.can_bus,
            force=args.force,
            progress=progress,
        )
    finally:
        bar.close()
    for split, path in paths.items():
        print(f"{split}: {path}")
    print(f"done in {time.perf_counter() - t0:.1f} s; check with: occplan data check {args.out}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``occplan data synth``, ``occplan data check`` and ``occplan data nuscenes``."""
    parser = subparsers.add_parser("data", help="generate and validate datasets")
    sub = parser.add_subparsers(dest="data_command", required=True, metavar="ACTION")
    synth = sub.add_parser(
        "synth",
        help="generate a synthetic dataset in the Occ3D / VAD info format",
        description="Generate a deterministic synthetic driving dataset (gts/ + info pickle). "
        "Re-running with the same arguments keeps complete scenes.",
    )
    synth.add_argument("--out", required=True, type=Path, help="output data root directory")
    synth.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    synth.add_argument(
        "--frames", type=int, default=40, help="keyframes per scene, 2 Hz (default 40)"
    )
    synth.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    synth.add_argument(
        "--split", choices=SPLITS, default="train", help="split name (default train)"
    )
    synth.add_argument(
        "--kinds",
        default=None,
        help="comma list of scenario kinds, assigned round-robin by scene index "
        "(e.g. highway,dense; names: stopped_vehicle, cut_in, crossing_pedestrian, "
        "lane_closure, follow, turn, highway, dense, merge, stop_and_go, turn_across)",
    )
    synth.add_argument(
        "--mix",
        default=None,
        help="named set of kinds instead of --kinds: urban (the six original kinds, the "
        "default), traffic (the five fast / dense kinds), all (every kind, equal shares)",
    )
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=_synth)
    check = sub.add_parser(
        "check",
        help="validate a dataset and print a summary",
        description="Validate the info pickle and the labels.npz files; print scenes, samples, "
        "class / command / scenario histograms. Exit status 2 on the first fault.",
    )
    check.add_argument("data_root", type=Path, help="data root holding gts/")
    check.add_argument(
        "--infos", type=Path, default=None, help="info pickle (default: the one in DIR)"
    )
    check.add_argument(
        "--every", type=int, default=1, help="read every N-th labels file (default 1)"
    )
    check.add_argument("--quiet", action="store_true", help="no progress bar")
    check.set_defaults(func=_check)
    nus = sub.add_parser(
        "nuscenes",
        help="build the info pickle from the nuScenes tables (no nuscenes-devkit)",
        description="Read the nuScenes metadata tables (JSON) and write "
        "nuscenes_infos_{train,val}_temporal_v3_scene.pkl as VAD / OccWorld do, checking that "
        "the Occ3D-nuScenes gts/ folder covers every sample. mini_train / mini_val are written "
        "as the train / val pickles. A pickle already written from the same inputs is kept.",
    )
    nus.add_argument(
        "--tables", required=True, type=Path, help="nuScenes root holding VERSION/ (or VERSION/)"
    )
    nus.add_argument(
        "--version",
        required=True,
        help="v1.0-trainval or v1.0-mini (another folder name needs VERSION/splits.json)",
    )
    nus.add_argument(
        "--occ3d", required=True, type=Path, help="Occ3D-nuScenes folder holding gts/ (or gts/)"
    )
    nus.add_argument("--out", required=True, type=Path, help="output folder for the info pickles")
    nus.add_argument(
        "--split",
        action="append",
        default=None,
        help="train | val | mini_train | mini_val (repeatable; default: every split of VERSION)",
    )
    nus.add_argument(
        "--can-bus",
        type=Path,
        default=None,
        help="CAN bus expansion folder (can_bus/); without it the CAN ego-status entries are 0",
    )
    nus.add_argument("--force", action="store_true", help="rewrite pickles that are up to date")
    nus.add_argument("--quiet", action="store_true", help="no progress bar")
    nus.set_defaults(func=_nuscenes)
