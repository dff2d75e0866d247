"""Solve-time benchmark of the MPC back ends over varied synthetic problems.

Each problem: a static scene (200 x 200 x 16 Occ3D grid: free space, a road of
random width and offset, 0..3 car boxes, some of them on the reference) turned
into cost maps by ``occplan.costmap.build_costmaps`` (not timed), a start state
(speed 1 .. 15 m/s, steering) and a reference of 6 rear-axle waypoints on an
arc of random curvature. ``solve_time`` is what ``MPCResult`` reports: the
whole ``solve`` call, cost-map lookups included (wall clock; the process CPU
time is printed beside it, a fairer figure on a shared machine). Prints, per
back end, median / p95 / max solve time, IPOPT or SQP iteration counts, the failure rate
(``success`` false), the fallbacks used, the share of plans with unresolved
conflicts (slack > 0) and the limit violations of the re-simulated controls
(always 0).

    .venv/bin/python benchmarks/bench_mpc.py --problems 200
    .venv/bin/python benchmarks/bench_mpc.py --problems 200 --config planner
    taskset -c 0 .venv/bin/python benchmarks/bench_mpc.py --backend osqp --repeat 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import Counter

import numpy as np

from controllers import MPCConfig, VehicleState, build_controller, limit_violation, simulate
from occplan.constants import CAR, DRIVEABLE_SURFACE, FREE, GRID_MIN, GRID_SHAPE, VOXEL_SIZE
from occplan.costmap import CostMapConfig, build_costmaps


def _cells(lo: float, hi: float, axis: int) -> slice:
    i0 = int(np.clip(round((lo - GRID_MIN[axis]) / VOXEL_SIZE), 0, GRID_SHAPE[axis]))
    i1 = int(np.clip(round((hi - GRID_MIN[axis]) / VOXEL_SIZE), 0, GRID_SHAPE[axis]))
    return slice(i0, max(i1, i0 + 1))


def make_problem(rng: np.random.Generator, costmap_config: CostMapConfig):
    """One random problem: (VehicleState, reference (6, 3), CostMaps)."""
    v = rng.uniform(1.0, 15.0)
    kappa = rng.uniform(-0.04, 0.04) if rng.random() < 0.6 else 0.0
    t = 0.5 * np.arange(1, 7)
    s = v * t
    yaw = kappa * s
    if abs(kappa) > 1e-9:
        ref = np.stack([np.sin(yaw) / kappa, (1 - np.cos(yaw)) / kappa, yaw], -1)
    else:
        ref = np.stack([s, np.zeros(6), np.zeros(6)], -1)
    occ = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
    half = rng.uniform(4.0, 12.0)
    centre = rng.uniform(-2.0, 2.0)
    occ[:, _cells(centre - half, centre + half, 1), 2] = DRIVEABLE_SURFACE
    for _ in range(rng.integers(0, 4)):
        if rng.random() < 0.5:  # on the reference, 2 .. 6 waypoints ahead
            k = rng.integers(1, 6)
            cx, cy = ref[k, 0] + rng.uniform(-1, 1), ref[k, 1] + rng.uniform(-1.5, 1.5)
        else:
            cx, cy = rng.uniform(3, 45), rng.uniform(-8, 8)
        lx, ly = rng.uniform(1.0, 4.5), rng.uniform(0.8, 2.0)
        occ[_cells(cx - lx / 2, cx + lx / 2, 0), _cells(cy - ly / 2, cy + ly / 2, 1), 3:6] = CAR
    occ = np.broadcast_to(occ, (6, *GRID_SHAPE)).copy()
    maps = build_costmaps(occ, np.tile(np.eye(4), (6, 1, 1)), costmap_config)
    x0 = VehicleState(v=v, steer=float(np.clip(np.arctan(2.588 * kappa), -0.5, 0.5)))
    return x0, ref, maps


def run(backend: str, problems, config: MPCConfig, repeat: int) -> dict:
    t_setup = time.perf_counter()
    ctrl = build_controller(config, backend)
    t_setup = time.perf_counter() - t_setup
    ctrl.solve(*problems[0])  # warm-up (first-call allocations)
    times, cpu, iters, status, fallback, slack, viol = [], [], [], Counter(), Counter(), [], []
    plans = []
    for x0, ref, maps in problems:
        best, best_cpu = None, np.inf
        for _ in range(repeat):
            c0 = time.process_time()
            res = ctrl.solve(x0, ref, maps)
            best_cpu = min(best_cpu, time.process_time() - c0)
            best = res if best is None or res.solve_time < best.solve_time else best
        res = best
        times.append(res.solve_time)
        cpu.append(best_cpu)
        plans.append((res.success and res.slack_max == 0.0, res.waypoints[:, :2]))
        iters.append(res.iterations)
        status[res.status] += 1
        fallback[str(res.fallback)] += 1
        slack.append(res.slack_max)
        states = simulate(x0, res.controls, config.dt, config.limits.wheelbase)
        viol.append(limit_violation(states, res.controls, config.limits))
    t = np.asarray(times) * 1e3
    c = np.asarray(cpu) * 1e3
    it = np.asarray(iters)
    n = len(problems)
    return {
        "backend": backend, "problems": n, "setup_s": t_setup,
        "median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
        "max_ms": float(t.max()), "mean_ms": float(t.mean()),
        "cpu_median_ms": float(np.median(c)), "cpu_p95_ms": float(np.percentile(c, 95)),
        "cpu_max_ms": float(c.max()),
        "iterations_median": float(np.median(it)), "iterations_p95": float(np.percentile(it, 95)),
        "iterations_max": int(it.max()),
        "failure_rate": 1.0 - status["solved"] / n, "status": dict(status),
        "fallback": dict(fallback), "slack_rate": float(np.mean(np.asarray(slack) > 0)),
        "max_limit_violation": float(max(viol)), "_plans": plans,
    }  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", choices=("osqp", "casadi", "both"), default="both",
                        help="which MPC back end to time (default: both)")
    parser.add_argument("--problems", type=int, default=200,
                        help="number of random problems (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the problems")
    parser.add_argument("--repeat", type=int, default=1,
                        help="solves per problem; the fastest counts (default 1)")
    parser.add_argument("--dt", type=float, default=0.1, help="MPC step [s] (default 0.1)")
    parser.add_argument("--config", choices=("mpc", "planner"), default="mpc",
                        help="'mpc': the controllers' defaults (MPCConfig); 'planner': the "
                             "settings the planner solves with (occplan.planner."
                             "default_mpc_config, configs/planner.yaml: tighter limits, "
                             "0.4 m clearance, lateral weight 50, more iterations; cost maps "
                             "clipped at 3.0 m)")
    parser.add_argument("--json", default=None, help="also write the summary to this JSON file")
    args = parser.parse_args(argv)  # fmt: skip
    rng = np.random.default_rng(args.seed)
    if args.config == "planner":  # the planner's MPC settings and cost maps (SDF clip 3.0 m)
        from occplan.planner import default_mpc_config, default_planner_config

        config = dataclasses.replace(default_mpc_config(), dt=args.dt)
        cm_cfg = default_planner_config().costmap
    else:
        config = MPCConfig(dt=args.dt)
        cm_cfg = CostMapConfig()
    t0 = time.perf_counter()
    problems = [make_problem(rng, cm_cfg) for _ in range(args.problems)]
    print(f"built {len(problems)} problems in {time.perf_counter() - t0:.1f} s (not timed)")
    print(f"config: {args.config}")
    backends = ("osqp", "casadi") if args.backend == "both" else (args.backend,)
    out = []
    for b in backends:
        r = run(b, problems, config, args.repeat)
        out.append(r)
        print(f"[{b}] setup {r['setup_s']:.2f} s | solve ms: median {r['median_ms']:.1f}  "
              f"p95 {r['p95_ms']:.1f}  max {r['max_ms']:.1f}  mean {r['mean_ms']:.1f} | "
              f"cpu ms: median {r['cpu_median_ms']:.1f} p95 {r['cpu_p95_ms']:.1f} "
              f"max {r['cpu_max_ms']:.1f} | "
              f"iterations median {r['iterations_median']:.0f} p95 {r['iterations_p95']:.0f} "
              f"max {r['iterations_max']} | failure rate {100 * r['failure_rate']:.1f} % "
              f"{r['status']} | fallback {r['fallback']} | slack>0 {100 * r['slack_rate']:.1f} % "
              f"| max limit violation {r['max_limit_violation']:.2g}")  # fmt: skip
    if len(out) == 2:
        both = [np.abs(a[1] - b[1]).max() for a, b in zip(out[0]["_plans"], out[1]["_plans"],
                                                        strict=True) if a[0] and b[0]]  # fmt: skip
        gap = np.asarray(both)
        print(f"[agreement] both solved collision-free: {gap.size} / {len(problems)}; waypoint "
              f"gap median {np.median(gap):.3f} m, within 0.3 m: {100 * np.mean(gap < 0.3):.1f} %, "
              f"max {gap.max():.2f} m (different local optima)")  # fmt: skip
    for r in out:
        r.pop("_plans")
    if args.json:
        from occplan.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
