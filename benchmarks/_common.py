"""What the benchmark scripts share: the repository on the import path, the load line
every report carries (the machine may be shared), and the synthetic val split the
planner benchmarks time on.

Imported by the scripts of this folder (``python benchmarks/bench_x.py`` puts the folder
itself on the import path); it imports neither torch nor occplan at import time, so a
script can still set the OpenMP wait policy before torch loads."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

DEFAULT_DATA = Path(tempfile.gettempdir()) / "occplan_bench_val"
"""Where the planner benchmarks generate their val split when no ``--infos`` is given."""

VAL_SPLIT = {"num_scenes": 2, "num_frames": 16, "seed": 4321, "split": "val"}
"""The generated split: 2 scenes of 16 frames, a seed never used for training."""


def load_text() -> str:
    """``load average 1.02 0.98 0.75`` (1, 5, 15 min)."""
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def add_split_args(ap: argparse.ArgumentParser) -> None:
    """``--data`` / ``--infos``: a user's split, or the generated val split."""
    ap.add_argument("--data", default=str(DEFAULT_DATA),
                    help="data root (a synthetic split is generated there when --infos is "
                         "not given)")
    ap.add_argument("--infos", default=None, help="info pickle of --data (default: generate)")


def open_split(args: argparse.Namespace):
    """The :class:`occplan.data.dataset.WindowDataset` of ``--data`` / ``--infos``,
    generating the val split (:data:`VAL_SPLIT`) into ``--data`` when ``--infos`` is not
    given."""
    from occplan.data.dataset import WindowDataset
    from occplan.data.synthetic import generate_dataset

    s = VAL_SPLIT
    infos = args.infos or generate_dataset(args.data, s["num_scenes"], s["num_frames"],
                                           s["seed"], s["split"])
    return WindowDataset(args.data, infos)
