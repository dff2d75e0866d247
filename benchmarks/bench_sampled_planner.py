"""``Planner.plan()`` with K sampled futures against the argmax plan(), on CPU.

    python benchmarks/bench_sampled_planner.py [--ks 4,8] [--samples 6] [--threads 2]
        [--controller osqp] [--data DIR --infos PKL]

Plans the consecutive windows of one scene (as an evaluation or a closed-loop replan
does) with the argmax planner and one sampled planner per K (``PlannerConfig.sampling``,
sample 0 the argmax, temperature 1), all on the same weights in one process, the order
of the planners alternating from window to window. The first window (every planner
encodes all five history frames) is left out. Prints per planner the median plan() wall
time, the medians of its forecast and cost-map stages, and the ratio of the median plan()
to the argmax's (issue 27's budget: at most 2x). Every report gives the load average,
since the machine may be shared.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

from _common import add_split_args, load_text, open_split  # repository on the path


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--checkpoint", default="occworld-tiny-synth")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--controller", default="osqp", help="osqp, casadi or none")
    ap.add_argument("--ks", default="4,8", help="sample counts K to time beside the argmax")
    ap.add_argument("--samples", type=int, default=6, help="timed windows")
    add_split_args(ap)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from occplan import threads

    threads.prepare_environment()  # before torch is imported
    import numpy as np
    import torch

    from occplan.planner import Planner

    threads.set_threads(args.threads)
    ds = open_split(args)
    print(f"checkpoint {args.checkpoint}, {threads.thread_settings()}, torch {torch.__version__}, "
          f"{load_text()}")
    base = Planner.from_pretrained(args.checkpoint, controller=args.controller)
    planners = {"argmax": base}
    for k in (int(x) for x in args.ks.split(",") if x.strip()):
        cfg = replace(base.config, sampling=replace(base.config.sampling, enabled=True,
                                                    num_samples=k))
        planners[f"K={k}"] = Planner(base.forecaster, base.controller, cfg)
    scene0, _ = ds.index[0]
    windows = [i for i in range(len(ds)) if ds.index[i][0] == scene0][:args.samples + 1]
    names = list(planners)
    wall = {n: [] for n in names}
    stages = {n: {"forecast": [], "costmaps": []} for n in names}
    for j, i in enumerate(windows):
        s = ds[i]
        for n in (names if j % 2 == 0 else names[::-1]):
            t0 = time.perf_counter()
            r = planners[n].plan_sample(s)
            if j > 0:
                wall[n].append(time.perf_counter() - t0)
                for stage in stages[n]:
                    stages[n][stage].append(r.timings[stage])
    ref = np.median(wall["argmax"])
    print(f"\nplan() over scene {scene0}, {len(windows) - 1} timed windows, controller "
          f"{args.controller}; {load_text()}")
    print(f"  {'planner':<8} {'plan med':>10} {'forecast med':>13} {'costmaps med':>13} "
          f"{'vs argmax':>10}")
    for n in names:
        med = np.median(wall[n])
        print(f"  {n:<8} {1000 * med:8.0f}ms {1000 * np.median(stages[n]['forecast']):11.0f}ms "
              f"{1000 * np.median(stages[n]['costmaps']):11.1f}ms {med / ref:9.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
