"""Speed of the cost-map build: all K = 6 forecast steps of a 200 x 200 x 16 Occ3D grid
(masks + warp + obstacle SDF + off-road distance + gradients + container checks).

Target (issue 6): under 10 ms per call on one core. Pin the process to one core for
a fair figure, e.g. ``taskset -c 0 .venv/bin/python benchmarks/bench_costmap.py``.
Prints wall-clock and thread CPU time (median / p95 / min / max); ``--stages`` adds a
per-stage breakdown (wall; outputs preallocated as the build does; the rest of the
build is input validation and the container's checks).

Scenes are drawn procedurally (seeded): a road along x (driveable_surface) with
sidewalk and terrain beside it, buildings and trees beyond, parked and moving cars,
pedestrians and cones; the ego drives along the road with a slight turn, and each
frame is rendered in its own ego frame, as the world model's forecast would be.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from occplan.constants import (
    CAR,
    DRIVEABLE_SURFACE,
    FREE,
    MANMADE,
    PEDESTRIAN,
    SIDEWALK,
    TERRAIN,
    TRAFFIC_CONE,
    TRUCK,
    VEGETATION,
    VOXEL_SIZE,
)
from occplan.costmap import CostMapConfig, build_costmaps, grid_gradient, signed_distance
from occplan.costmap.build import padded_bev_codes, warp_bev
from occplan.geometry import se2

NUM_STEPS = 6
GRID = 200
LAYERS = 16


def draw_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One procedural scene: occupancy (K, 200, 200, 16) uint8, each frame in its own ego
    frame, and the poses (K, 4, 4) T_plan_ego_k of the ego along its path."""
    times = 0.5 * np.arange(1, NUM_STEPS + 1)
    speed, yaw_rate = rng.uniform(3.0, 12.0), rng.uniform(-0.15, 0.15)
    yaw = yaw_rate * times
    x = np.cumsum(speed * 0.5 * np.cos(yaw - 0.5 * yaw_rate * 0.5))
    y = np.cumsum(speed * 0.5 * np.sin(yaw - 0.5 * yaw_rate * 0.5))
    poses = np.tile(np.eye(4), (NUM_STEPS, 1, 1))
    poses[:, :2, :2] = se2(x, y, yaw)[:, :2, :2]
    poses[:, 0, 3], poses[:, 1, 3] = x, y
    half_road = rng.uniform(3.5, 7.0)
    parked = [
        (rng.uniform(-40, 80), side * (half_road - 1.0)) for side in (-1, 1) for _ in range(8)
    ]
    movers = [(rng.uniform(-20, 60), rng.uniform(-half_road + 1.5, half_road - 1.5),
               rng.uniform(-8, 8)) for _ in range(6)]  # fmt: skip
    walkers = [(rng.uniform(-40, 80), rng.choice([-1, 1]) * (half_road + 1.5)) for _ in range(8)]
    trees = [(rng.uniform(-40, 80), rng.choice([-1, 1]) * (half_road + 4.0)) for _ in range(12)]
    centres = -40.0 + VOXEL_SIZE * (np.arange(GRID) + 0.5)
    p_ego = np.stack(np.meshgrid(centres, centres, indexing="ij"), axis=-1)  # (X, Y, 2)
    occ = np.full((NUM_STEPS, GRID, GRID, LAYERS), FREE, dtype=np.uint8)
    for k in range(NUM_STEPS):
        p = p_ego @ poses[k, :2, :2].T + poses[k, :2, 3]  # planning frame (the "world")
        px, py = p[..., 0], p[..., 1]
        ground = np.where(np.abs(py) < half_road, DRIVEABLE_SURFACE,
                          np.where(np.abs(py) < half_road + 3.0, SIDEWALK, TERRAIN))  # fmt: skip
        occ[k, :, :, 1] = ground
        occ[k, np.abs(py) > half_road + 8.0, 2:12] = MANMADE
        for cx, cy in parked:
            occ[k, (np.abs(px - cx) < 2.2) & (np.abs(py - cy) < 0.95), 2:6] = CAR
        for cx, cy, v in movers:
            cx = cx + v * times[k]
            occ[k, (np.abs(px - cx) < 2.3) & (np.abs(py - cy) < 1.0), 2:7] = TRUCK if v > 6 else CAR
        for cx, cy in walkers:
            occ[k, (np.abs(px - cx - 1.2 * times[k]) < 0.3) & (np.abs(py - cy) < 0.3), 2:7] = (
                PEDESTRIAN
            )
        for cx, cy in trees:
            occ[k, np.hypot(px - cx, py - cy) < 1.5, 6:12] = VEGETATION
        occ[k, (np.abs(px - 25.0) < 0.2) & (np.abs(py) < 0.2), 2:4] = TRAFFIC_CONE
    return occ, poses


def stats(ms: np.ndarray) -> str:
    return (f"median {np.median(ms):7.3f}  p95 {np.percentile(ms, 95):7.3f}  "
            f"min {ms.min():7.3f}  max {ms.max():7.3f} ms")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=8, help="procedural scenes (seeded)")
    parser.add_argument("--repeats", type=int, default=50, help="timed builds per scene")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--time-rule", choices=["nearest", "union"], default="nearest",
                        help="cost-map time rule (does not change the build work)")  # fmt: skip
    parser.add_argument("--stages", action="store_true", help="also time each stage")
    parser.add_argument("--sdf-clip", type=float, default=None,
                        help="[m] SDF saturation (default: CostMapConfig's; the planner uses "
                             "3.0 m, configs/planner.yaml)")
    args = parser.parse_args(argv)
    cfg = CostMapConfig(time_rule=args.time_rule)
    if args.sdf_clip is not None:
        cfg = dataclasses.replace(cfg, sdf_clip=args.sdf_clip)
    rng = np.random.default_rng(args.seed)
    scenes = [draw_scene(rng) for _ in range(args.scenes)]
    for occ, poses in scenes:  # warm-up (imports, allocator)
        build_costmaps(occ, poses, cfg)
    total, cpu = [], []
    for occ, poses in scenes:
        for _ in range(args.repeats):
            c0, t0 = time.thread_time(), time.perf_counter()
            build_costmaps(occ, poses, cfg)
            total.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    total_ms = 1e3 * np.asarray(total)
    occ, poses = scenes[0]
    maps = build_costmaps(occ, poses, cfg)
    print(f"cost maps: K={NUM_STEPS} steps, grid {GRID}x{GRID}x{LAYERS} -> {maps.shape[1:]} BEV, "
          f"clip {cfg.sdf_clip} m, {args.scenes} scenes x {args.repeats} builds")  # fmt: skip
    print(f"obstacle share {maps.obstacle.mean():.3f}, drivable share {maps.drivable.mean():.3f}")
    print(f"build_costmaps (all {NUM_STEPS} steps)  wall {stats(total_ms)}")
    # On a shared machine wall time includes waits for the CPU; thread CPU time does not
    # (it still includes cache misses caused by neighbours).
    print(f"build_costmaps (all {NUM_STEPS} steps)  cpu  {stats(1e3 * np.asarray(cpu))}")
    if args.stages:
        names = ("masks", "warp", "fields", "gradients")
        stage_times: dict[str, list[float]] = {n: [] for n in names}
        h, w = cfg.shape
        masks = np.empty((2, NUM_STEPS, h, w), dtype=bool)  # outputs reused, as in the build
        fields = np.empty((2 * NUM_STEPS, h, w), dtype=np.float32)
        grads = np.empty((2 * NUM_STEPS, h, w, 2), dtype=np.float32)
        for occ, poses in scenes:
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                code = padded_bev_codes(occ, cfg)
                t1 = time.perf_counter()
                warp_bev(code, poses, cfg, out=masks)
                t2 = time.perf_counter()
                signed_distance(masks.reshape(2 * NUM_STEPS, h, w), cfg.resolution,
                                cfg.sdf_clip, out=fields)  # fmt: skip
                t3 = time.perf_counter()
                grid_gradient(fields, cfg.resolution, out=grads)
                t4 = time.perf_counter()
                for name, dt in zip(stage_times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                    stage_times[name].append(dt)
        for name, values in stage_times.items():
            print(f"  {name:10s} {stats(1e3 * np.asarray(values))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
