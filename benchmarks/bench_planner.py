"""End-to-end ``Planner.plan()`` latency on CPU, per stage.

    python benchmarks/bench_planner.py [--checkpoint occworld-tiny-synth] [--threads 2]
        [--controllers osqp,casadi] [--samples 10]

Plans on windows of a synthetic val split (generated into --data if absent) with the
shipped tiny model by default, and prints the median (and p95) of each stage:
forecast (encode + cached rollout + decode), cost maps, MPC, total.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from occplan.data.dataset import WindowDataset
from occplan.data.synthetic import generate_dataset
from occplan.planner import Planner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--checkpoint", default="occworld-tiny-synth")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--controllers", default="osqp,casadi")
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--data", default=str(Path(tempfile.gettempdir()) / "occplan_bench_val"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    infos = generate_dataset(args.data, 2, 16, 4321, "val")
    ds = WindowDataset(args.data, infos)
    print(f"checkpoint {args.checkpoint}, {args.threads} threads, {args.samples} samples, "
          f"torch {torch.__version__}")
    for name in args.controllers.split(","):
        planner = Planner.from_pretrained(args.checkpoint, controller=name)
        s0 = ds[0]
        planner.plan_sample(s0)  # warm-up (allocations, CasADi first call)
        stages: dict[str, list[float]] = {}
        for i in range(args.samples):
            s = ds[i % len(ds)]
            t0 = time.perf_counter()
            r = planner.plan_sample(s)
            wall = time.perf_counter() - t0
            for k, v in r.timings.items():
                stages.setdefault(k, []).append(v)
            stages.setdefault("wall", []).append(wall)
        print(f"\ncontroller {name}: median / p95 [ms]")
        for k, v in stages.items():
            v = 1000 * np.asarray(v)
            print(f"  {k:<15} {np.median(v):9.1f} {np.percentile(v, 95):9.1f}")


if __name__ == "__main__":
    main()
