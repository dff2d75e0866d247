"""End-to-end ``Planner.plan()`` latency on CPU, per stage.

    python benchmarks/bench_planner.py [--checkpoint occworld-tiny-synth] [--threads 2]
        [--wait-policy passive] [--controllers osqp,casadi] [--samples 10]
    python benchmarks/bench_planner.py --sequential [--paths planning,fast,uncached,bf16]
        [--data DIR --infos PKL] [--samples 8]
    python benchmarks/bench_planner.py --flops [--threads 2]

Default mode: plans on windows of a synthetic val split (generated into --data if
absent) with the shipped tiny model, and prints the median (and p95) of each stage:
forecast (encode + cached rollout + decode), cost maps, MPC, total.

``--sequential``: plans the consecutive windows of one scene, as an evaluation or a
closed-loop replan does, with several forecast paths in the same process on the same
weights, alternating path order from window to window:

* ``planning``: the planner's default, ``fast`` with the planning decode
  (``PlannerConfig.forecast_decode: band``: only the cost maps' height layers decoded);
* ``fast``: frame-code cache, fused class decode, every layer decoded, fp32;
* ``uncached``: no frame cache, full float logits then argmax, fp32 (the path before
  the cache);
* ``bf16``: ``fast`` under bfloat16 autocast.

``--flops``: the arithmetic of one sequential forecast (a window after the first of a
scene, the planner's default path) counted by ``torch.utils.flop_counter`` per stage
(encoding the one new frame, the transformer rollout, the planning decode), against
this machine's fp32 rate on a large matrix product (best of 5 calls, on ``--threads``
threads): their ratio is the fastest the forecast could run here at that rate, a
floor no scheduling or caching of the same work goes below.

Each path has its own controller (the MPC warm-starts from its previous solve). The
first window (every path encodes all five frames) is left out of the medians. The class
ids of every path are compared with ``uncached``'s in the layers the path decodes
(identical for ``fast`` and ``planning``; the fraction of voxels that differ for
``bf16``), and so are its MPC plans. Wall and process CPU time (all threads) are both
reported: on a shared machine the CPU time is the steadier figure. Every report line
gives the load average and the thread settings.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from _common import add_split_args, load_text, open_split  # repository on the path

PATHS = ("planning", "fast", "uncached", "bf16")


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--checkpoint", default="occworld-tiny-synth")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--wait-policy", choices=("passive", "active"), default=None,
                    help="OpenMP wait policy (default: OCCPLAN_WAIT_POLICY, else passive)")
    ap.add_argument("--controllers", default="osqp,casadi")
    ap.add_argument("--samples", type=int, default=10, help="plans per controller / path")
    add_split_args(ap)
    ap.add_argument("--sequential", action="store_true",
                    help="consecutive windows of one scene, paths side by side")
    ap.add_argument("--paths", default="planning,fast,uncached",
                    help=f"forecast paths for --sequential, from {','.join(PATHS)}")
    ap.add_argument("--flops", action="store_true",
                    help="count the forecast's FLOP per stage against this machine's rate")
    ap.add_argument("--scene-start", type=int, default=0, help="first window (--sequential)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.wait_policy:
        os.environ["OCCPLAN_WAIT_POLICY"] = args.wait_policy
    from occplan import threads

    threads.prepare_environment()  # before torch is imported
    import numpy as np
    import torch

    from occplan.planner import Planner

    threads.set_threads(args.threads)
    ds = open_split(args)
    print(f"checkpoint {args.checkpoint}, {threads.thread_settings()}, torch {torch.__version__}, "
          f"{load_text()}")
    if args.flops:
        return flop_floor(args, ds, torch, Planner)
    if args.sequential:
        return sequential(args, ds, np, torch, Planner)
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
        print(f"\ncontroller {name}: median / p95 [ms]; {load_text()}")
        for k, v in stages.items():
            v = 1000 * np.asarray(v)
            print(f"  {k:<15} {np.median(v):9.1f} {np.percentile(v, 95):9.1f}")
    return 0


def sequential(args, ds, np, torch, Planner) -> int:
    from dataclasses import replace

    from occplan.planner import make_controller, planning_layers
    from worldmodel import Forecaster

    paths = args.paths.split(",")
    bad = [p for p in paths if p not in PATHS]
    if bad:
        raise SystemExit(f"--paths: unknown {bad}; choose from {PATHS}")
    controller = args.controllers.split(",")[0]
    base = Planner.from_pretrained(args.checkpoint, controller=controller)
    model = base.forecaster.model
    forecasters = {
        "planning": Forecaster(model),
        "fast": Forecaster(model),
        "uncached": Forecaster(model, frame_cache_size=0, fused_decode=False),
        "bf16": Forecaster(model, autocast_dtype=torch.bfloat16),
    }
    full = replace(base.config, forecast_decode="full")
    planners = {p: Planner(forecasters[p], make_controller(controller),
                           replace(base.config, forecast_decode="band") if p == "planning"
                           else full) for p in paths}  # fmt: skip
    lo, hi = planning_layers(base.config.costmap)
    scene0, _ = ds.index[args.scene_start]
    windows = [i for i in range(args.scene_start, len(ds)) if ds.index[i][0] == scene0]
    windows = windows[:args.samples + 1]
    if len(windows) < 6:
        raise SystemExit(f"scene {scene0}: {len(windows)} windows, need at least 6")
    times = {p: [] for p in paths}
    cpu_times = {p: [] for p in paths}
    forecast_times = {p: [] for p in paths}
    diff = {p: [] for p in paths}
    plan_diff = {p: 0 for p in paths}
    loads = []
    for k, i in enumerate(windows):
        s = ds[i]
        order = paths if k % 2 == 0 else paths[::-1]
        occ, plan = {}, {}
        for p in order:
            c0, t0 = time.process_time(), time.perf_counter()
            r = planners[p].plan_sample(s)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            occ[p], plan[p] = r.forecast_occ, r.plan_lidar
            if k > 0:
                times[p].append(wall)
                cpu_times[p].append(cpu)
                forecast_times[p].append(r.timings["forecast"])
        ref = "uncached" if "uncached" in paths else paths[0]
        for p in paths:
            band = slice(lo, hi) if "planning" in (p, ref) else slice(None)
            diff[p].append(float(np.mean(occ[p][..., band] != occ[ref][..., band])))
            plan_diff[p] += int(not np.array_equal(plan[p], plan[ref]))
        loads.append(os.getloadavg()[0])
    print(f"\nsequential plan() over scene {scene0}, windows {windows[1]}..{windows[-1]} "
          f"({len(windows) - 1} timed, controller {controller}); load average 1-min "
          f"{min(loads):.2f}..{max(loads):.2f}")
    print(f"  {'path':<9} {'plan med':>9} {'p95':>7} {'cpu med':>9} {'forecast med':>13} "
          f"{'voxels != ':>11} {'plans != ':>9}")
    for p in paths:
        t, f = 1000 * np.asarray(times[p]), 1000 * np.asarray(forecast_times[p])
        c = 1000 * np.asarray(cpu_times[p])
        print(f"  {p:<9} {np.median(t):8.1f}ms {np.percentile(t, 95):6.0f} {np.median(c):8.1f}ms "
              f"{np.median(f):12.1f}ms {100 * max(diff[p]):10.3f}% {plan_diff[p]:9d}")
    for base_path in ("uncached", "fast"):
        if base_path not in paths:
            continue
        for p in paths:
            if p != base_path and not (base_path == "fast" and p == "uncached"):
                print(f"  speed-up {p} / {base_path} (median plan wall, cpu): "
                      f"{np.median(times[base_path]) / np.median(times[p]):.2f}x, "
                      f"{np.median(cpu_times[base_path]) / np.median(cpu_times[p]):.2f}x")
    for p in ("planning", "fast"):
        if p in paths:
            fc = forecasters[p].frame_cache
            print(f"  {p} frame cache: {fc.hits} hits, {fc.misses} misses")
    return 0


def matmul_rate(torch, n: int = 2048, calls: int = 5) -> float:
    """This machine's fp32 rate [FLOP/s] on an (n, n) @ (n, n) product, best of ``calls``."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(calls):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / best


def flop_floor(args, ds, torch, Planner) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    from occplan.planner import planning_layers

    planner = Planner.from_pretrained(args.checkpoint, controller="none")
    fc = planner.forecaster
    tok = fc.model.tokenizer
    layers = planning_layers(planner.config.costmap)
    scene0, _ = ds.index[args.scene_start]
    first, second = [i for i in range(args.scene_start, len(ds)) if ds.index[i][0] == scene0][:2]
    inputs = []
    for i in (first, second):
        s = ds[i]
        inputs.append((torch.as_tensor(s.history_occ)[None],
                       torch.as_tensor(s.history_disp, dtype=torch.float32)[None],
                       torch.as_tensor(s.history_command, dtype=torch.float32)[None]))

    def gflop(fn):
        """(GFLOP of ``fn()``, its result)."""
        with FlopCounterMode(display=False) as counter:
            out = fn()
        return counter.get_total_flops() / 1e9, out

    with torch.no_grad():
        fc.forecast(*inputs[0], layers=layers)  # fills the frame-code cache
        total, fcast = gflop(lambda: fc.forecast(*inputs[1], layers=layers))
        encode, _ = gflop(lambda: tok.encode(inputs[1][0][0, -1:].long()))
        decode, _ = gflop(lambda: tok.decode_classes(fcast.code_indices[0], layers=layers))
    rate = matmul_rate(torch) / 1e9
    print(f"\nsequential forecast of window {second} (frame cache filled by window {first}), "
          f"planning decode of layers {layers[0]}..{layers[1] - 1}:")
    for name, value in (("encode 1 new frame", encode),
                        ("transformer rollout", total - encode - decode),
                        ("decode 6 frames", decode), ("total", total)):
        print(f"  {name:<20} {value:7.1f} GFLOP")
    print(f"  fp32 matmul rate here: {rate:.0f} GFLOP/s on {torch.get_num_threads()} threads; "
          f"{load_text()}")
    print(f"  floor at that rate: {1000 * total / rate:.0f} ms per forecast")
    return 0


if __name__ == "__main__":
    sys.exit(main())
