"""Speed of the published metrics: planning (6 steps) and occupancy (6 x 200 x 200 x 16).

Targets (issue 3): planning metric < 2 ms per sample, occupancy accumulator < 20 ms per
sample, on one core. Reports the best of ``--repeats`` runs, as wall time and as CPU
time of this process (on a shared machine the CPU time is the honest figure).

    .venv/bin/python benchmarks/bench_metrics.py            # pinned to core 0
    .venv/bin/python benchmarks/bench_metrics.py --check    # exit 1 when over a target
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from occplan.constants import FREE, GRID_SHAPE, NUM_FUTURE
from occplan.metrics.occupancy import OccupancyMetricAccumulator
from occplan.metrics.planning import PlanningMetricAccumulator

PLANNING_TARGET_MS = 2.0
OCCUPANCY_TARGET_MS = 20.0


def planning_samples(n: int, agents: int, rng: np.random.Generator) -> list[tuple]:
    """nuScenes-like samples: ``agents`` boxes within 50 m, mixed types, noisy plans."""
    out = []
    for _ in range(n):
        s = rng.uniform(0, 12) * 0.5 * np.arange(1, 7)
        gt = np.stack([np.zeros(6), s], -1)
        pred = gt + np.cumsum(rng.normal(0, 0.5, (6, 2)), 0)
        boxes = np.zeros((agents, 7))
        boxes[:, :2] = rng.uniform(-45, 45, (agents, 2))
        boxes[:, 3] = rng.uniform(0.5, 2.5, agents)
        boxes[:, 4] = rng.uniform(0.5, 10.0, agents)
        boxes[:, 6] = rng.uniform(-np.pi, np.pi, agents)
        types = rng.choice([2, 7, 9, 12, 14, 17, 23], agents)
        fut = rng.normal(0, 1.0, (agents, 6, 2))
        masks = np.ones((agents, 6))
        fut_yaw = rng.normal(0, 0.05, (agents, 6))
        out.append((pred, gt, np.ones(6), boxes, types, np.ones(agents, bool), fut, masks,
                    fut_yaw))  # fmt: skip
    return out


def time_per_call(fn, items, repeats: int) -> tuple[float, float]:
    """Best (wall, cpu) milliseconds per item over ``repeats`` passes."""
    fn(items[0])  # warm up
    best_wall = best_cpu = float("inf")
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        for it in items:
            fn(it)
        best_wall = min(best_wall, (time.perf_counter() - w) / len(items) * 1e3)
        best_cpu = min(best_cpu, (time.process_time() - c) / len(items) * 1e3)
    return best_wall, best_cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--core", type=int, default=0, help="CPU core to pin to (-1: no pinning)")
    ap.add_argument("--repeats", type=int, default=5, help="passes; the best is reported")
    ap.add_argument("--agents", type=int, default=40, help="agents per planning sample")
    ap.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    args = ap.parse_args(argv)
    if args.core >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.core})
    rng = np.random.default_rng(0)

    plan = PlanningMetricAccumulator()
    samples = planning_samples(100, args.agents, rng)
    p_wall, p_cpu = time_per_call(lambda s: plan.add(*s), samples, args.repeats)

    occ = OccupancyMetricAccumulator()
    shape = (NUM_FUTURE, *GRID_SHAPE)
    probs = np.r_[np.full(FREE, 0.1 / FREE), 0.9]  # Occ3D-like: about 90 % free voxels
    frames = [(rng.choice(FREE + 1, size=shape, p=probs).astype(np.uint8),
               rng.choice(FREE + 1, size=shape, p=probs).astype(np.uint8)) for _ in range(3)]
    o_wall, o_cpu = time_per_call(lambda f: occ.add(*f), frames, args.repeats)

    print(f"pinned to core: {args.core if args.core >= 0 else 'none'}; "
          f"load average: {os.getloadavg()[0]:.2f}")  # fmt: skip
    print(f"{'metric':40s} {'wall ms':>9s} {'cpu ms':>9s} {'target ms':>10s}")
    label = f"planning, 6 steps, {args.agents} agents"
    print(f"{label:40s} {p_wall:9.3f} {p_cpu:9.3f} "
          f"{PLANNING_TARGET_MS:10.1f}")  # fmt: skip
    print(f"{'occupancy, 6 x 200 x 200 x 16':40s} {o_wall:9.3f} {o_cpu:9.3f} "
          f"{OCCUPANCY_TARGET_MS:10.1f}")  # fmt: skip
    ok = p_cpu < PLANNING_TARGET_MS and o_cpu < OCCUPANCY_TARGET_MS
    print("targets met (cpu time)" if ok else "TARGET MISSED (cpu time)")
    return 0 if ok or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())
