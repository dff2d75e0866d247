"""Speed of the closed-loop simulator: simulated seconds per wall-clock second.

Target (issue 25): at least 1 simulated second per wall-clock second with the shipped
model on a 2-core machine, first-call compile excluded. One episode per row is driven
first to warm up (torch, numba and the solvers' first calls); then ``--episodes``
episodes of ``--duration`` seconds are timed, the time split into

* plan: the planner's ``compute_plan`` (world model, cost maps, MPC), including, for the
  oracle, the world's own prediction;
* render: the occupancy frames the ego observes (one per 0.5 s keyframe);
* world: stepping the traffic (every 0.1 s), the perceived objects and the route;
* rest: the tracking controller, the bicycle model and the trace.

World construction (drawing the scene and simulating its expert) is reported apart.
``taskset`` / ``OCCPLAN_THREADS`` control the cores, as for the other benchmarks.
"""

from __future__ import annotations

import argparse
import time

from occplan.sim import ReactiveSynthWorld, SimConfig, run_episode
from occplan.sim.rows import build_rows


class Timed:
    """Wraps a bound method and sums its wall time [s]."""

    def __init__(self, fn):
        self.fn, self.total = fn, 0.0

    def __call__(self, *args, **kw):
        t = time.perf_counter()
        try:
            return self.fn(*args, **kw)
        finally:
            self.total += time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="learned+osqp", help="comma list of sim rows")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--duration", type=float, default=4.0, help="[s] per episode")
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--checkpoint", default="occworld-tiny-synth")
    args = ap.parse_args()
    rows = build_rows(tuple(args.rows.split(",")), args.checkpoint)
    config = SimConfig(duration=args.duration)
    t = time.perf_counter()
    worlds = [ReactiveSynthWorld(i, args.seed, "val", duration=args.duration)
              for i in range(args.episodes + 1)]  # fmt: skip
    print(f"world construction: {(time.perf_counter() - t) / len(worlds):.2f} s per scene")
    for name, planner in rows.items():
        run_episode(worlds[-1], planner, SimConfig(duration=1.0))  # warm-up, not timed
        timers = {}
        wall = sim = 0.0
        for world in worlds[:-1]:
            if planner is not None:
                timers.setdefault("plan", []).append(Timed(planner.compute_plan))
                planner.compute_plan = timers["plan"][-1]
                if hasattr(planner, "compute_plan_privileged"):
                    timed = Timed(planner.compute_plan_privileged)
                    timers["plan"].append(timed)
                    planner.compute_plan_privileged = timed
            for part, method in (("render", "render"), ("plan", "predict_occupancy"),
                                 ("world", "step"),
                                 ("world", "objects"), ("world", "agent_states")):
                timed = Timed(getattr(world, method))
                timers.setdefault(part, []).append(timed)
                setattr(world, method, timed)
            t = time.perf_counter()
            trace = run_episode(world, planner, config)
            wall += time.perf_counter() - t
            sim += trace.duration
            if planner is not None:
                planner.compute_plan = timers["plan"][0].fn
                if hasattr(planner, "compute_plan_privileged"):
                    planner.compute_plan_privileged = timers["plan"][1].fn
        parts = {k: sum(x.total for x in v) for k, v in timers.items()}
        rest = wall - sum(parts.values())
        split = ", ".join(f"{k} {v / wall:.0%}" for k, v in {**parts, "rest": rest}.items())
        print(f"{name}: {sim:.1f} simulated s in {wall:.1f} s wall = {sim / wall:.2f} sim s "
              f"per wall s ({split})")


if __name__ == "__main__":
    main()
