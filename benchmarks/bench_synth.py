"""Synthetic-data generation speed (and, on a dataset, how beatable Copy & Paste is).

Speed: generates ``--scenes`` x ``--frames`` (200 x 200 x 16 grid) into a
temporary directory, ``--repeats`` times, and reports frames per second of
generation + writing (wall clock and process CPU time, best repeat), with the
split into simulation+rendering and writing. Pin it to one core, e.g.

    taskset -c 0 .venv/bin/python benchmarks/bench_synth.py --scenes 4 --frames 40

Target (issue 2): >= 10 frames/s on one core. ``--kinds highway,dense`` (or
``--mix all``) times those scenario kinds (scene i has kind i mod len(kinds)); the
default is the urban mix.

Expert statistics (``--expert N``): simulates N scenes of every chosen kind (no
rendering) and prints per kind how many draws the expert needed, its top speed,
how many scenes braked harder than 5.5 m/s^2, its peak lateral acceleration and
its lane changes: what a planner's vehicle model must allow to imitate it.

Baselines on a dataset (``--data DIR --infos FILE``), over clean windows:
* mIoU / IoU at 1, 2, 3 s of Copy & Paste (the current frame repeated) against
  an ego-motion oracle (the current frame warped into each future ego frame
  with the GT poses): the gap is what a world model can learn from ego motion
  alone; moving agents add to it;
* the share of windows in which a naive plan (constant velocity from the last
  history displacement) and the GT trajectory overlap a future agent box
  (vehicles and pedestrians, the published ego box: 4.084 x 1.85 m,
  axis-aligned, centred 0.5 m ahead of the waypoint): what an MPC must fix.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import shapely

from occplan.constants import EGO_LENGTH, EGO_WIDTH, KEYFRAME_DT, METRIC_EGO_BOX_OFFSET
from occplan.data.dataset import WindowDataset
from occplan.data.synthetic import SynthConfig, TrafficConfig, generate_scene, resolve_kinds
from occplan.data.synthetic.generate import SPLIT_IDS, build_layout, write_scene
from occplan.data.synthetic.sim import ExpertCheckError, simulate
from occplan.data.types import warp_occupancy
from occplan.metrics.occupancy import confusion_matrices, iou_from_confusion


def bench_speed(scenes: int, frames: int, repeats: int, seed: int, kinds: tuple[str, ...]) -> None:
    best = None
    for rep in range(repeats):
        tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
        try:
            wall0, cpu0 = time.perf_counter(), time.process_time()
            gen_wall = write_wall = 0.0
            for i in range(scenes):
                t0 = time.perf_counter()
                scene = generate_scene(i, seed + rep, "train", frames, kinds=kinds)
                t1 = time.perf_counter()
                write_scene(tmp, scene, {"bench": True})
                gen_wall += t1 - t0
                write_wall += time.perf_counter() - t1
            wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
            size = sum(f.stat().st_size for f in (tmp / "gts").rglob("labels.npz"))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        n = scenes * frames
        row = (n / wall, n / cpu, 1e3 * gen_wall / n, 1e3 * write_wall / n, size / n)
        print(
            f"repeat {rep}: {row[0]:.1f} frames/s wall, {row[1]:.1f} frames/s CPU; "
            f"sim+render {row[2]:.1f} ms/frame, write {row[3]:.1f} ms/frame; "
            f"labels.npz {row[4] / 1e3:.1f} kB/frame"
        )
        if best is None or row[0] > best[0]:
            best = row
    print(
        f"best: {best[0]:.1f} frames/s wall ({best[1]:.1f} frames/s of CPU time), "
        f"{scenes} scenes x {frames} frames, 200x200x16, kinds {','.join(kinds)}"
    )


def bench_expert(scenes: int, frames: int, seed: int, kinds: tuple[str, ...]) -> None:
    cfg, traffic = SynthConfig(), TrafficConfig()
    duration = (frames - 1) * KEYFRAME_DT
    print(f"expert over {scenes} scenes x {frames} frames per kind (seed {seed}, train split):")
    for kind in dict.fromkeys(kinds):
        draws, rows = Counter(), []
        for i in range(scenes):
            for attempt in range(cfg.max_attempts):
                rng = np.random.default_rng([seed, SPLIT_IDS["train"], i, attempt])
                try:
                    sim = simulate(build_layout(kind, rng, cfg, traffic, duration), cfg, frames)
                except ExpertCheckError:
                    continue
                draws[attempt + 1] += 1
                rows.append(
                    (sim.ego[:, 3].max(), sim.max_decel, sim.max_lat_accel, sim.lane_changes)
                )
                break
            else:
                draws["failed"] += 1
        r = np.array(rows).reshape(-1, 4)
        hard = int((r[:, 1] > 5.5).sum())
        print(
            f"  {kind:<20s} draws {dict(sorted(draws.items(), key=str))}  "
            f"top speed {r[:, 0].max():.1f} m/s  braking > 5.5 m/s^2 in {hard}"
            f"  peak lateral {r[:, 2].max():.2f} m/s^2  lane changes {int(r[:, 3].sum())}"
        )


def bench_baselines(data: Path, infos: Path, max_windows: int) -> None:
    ds = WindowDataset(data, infos, protocol="clean")
    step = max(1, len(ds) // max_windows)
    conf_cp = np.zeros((6, 18, 18), dtype=np.int64)
    conf_warp = np.zeros((6, 18, 18), dtype=np.int64)
    n = hits_naive = hits_gt = 0
    for i in range(0, len(ds), step):
        s = ds[i]
        cur = s.history_occ[-1]
        cp = np.broadcast_to(cur, s.future_occ.shape)
        warp = np.stack([warp_occupancy(cur, s.future_poses[k]) for k in range(6)])
        conf_cp += confusion_matrices(cp, s.future_occ)
        conf_warp += confusion_matrices(warp, s.future_occ)
        naive = np.cumsum(np.repeat(s.history_disp[-1:].astype(np.float64), 6, axis=0), axis=0)
        hits_naive += _collides(naive, s.agents)
        hits_gt += _collides(s.gt_traj, s.agents)
        n += 1
    print(f"forecast baselines over {n} clean windows of {infos}:")
    for name, conf in (("copy & paste", conf_cp), ("ego-motion warp (oracle poses)", conf_warp)):
        _, miou, iou = iou_from_confusion(conf, parity=False)
        sel = [1, 3, 5]
        print(
            f"  {name:32s} mIoU 1/2/3 s: "
            + " / ".join(f"{100 * miou[k]:.2f}" for k in sel)
            + f" (avg {100 * np.mean(miou[sel]):.2f});  IoU: "
            + " / ".join(f"{100 * iou[k]:.2f}" for k in sel)
            + f" (avg {100 * np.mean(iou[sel]):.2f})"
        )
    print(
        f"  windows whose plan overlaps a future agent box within 3 s: naive constant velocity "
        f"{100 * hits_naive / n:.1f}%, GT trajectory {100 * hits_gt / n:.1f}%"
    )


def _collides(traj_lidar: np.ndarray, agents) -> bool:
    """Whether the published axis-aligned ego box at any waypoint (6, 2) overlaps an agent box."""
    keep = agents.obstacle_mask()
    centres, yaws = agents.future_centers()[keep], agents.future_yaw_lidar()[keep]
    masks, wl = agents.fut_masks[keep], agents.boxes[keep][:, 3:5]
    for k, (x, y) in enumerate(traj_lidar):
        ego = shapely.box(
            x - EGO_WIDTH / 2,
            y + METRIC_EGO_BOX_OFFSET - EGO_LENGTH / 2,
            x + EGO_WIDTH / 2,
            y + METRIC_EGO_BOX_OFFSET + EGO_LENGTH / 2,
        )
        for (cx, cy), yaw, m, (w, ln) in zip(
            centres[:, k], yaws[:, k], masks[:, k], wl, strict=True
        ):
            if m <= 0:
                continue
            c, si = np.cos(yaw), np.sin(yaw)
            pts = [
                (cx + c * a - si * b, cy + si * a + c * b)
                for a, b in ((ln / 2, w / 2), (-ln / 2, w / 2), (-ln / 2, -w / 2), (ln / 2, -w / 2))
            ]
            if ego.intersects(shapely.Polygon(pts)):
                return True
    return False


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=4, help="scenes per repeat (default 4)")
    p.add_argument("--frames", type=int, default=40, help="frames per scene (default 40)")
    p.add_argument("--repeats", type=int, default=2, help="repeats; the best is reported")
    p.add_argument("--seed", type=int, default=100, help="seed of the first repeat")
    p.add_argument("--data", type=Path, default=None, help="dataset root for the baselines")
    p.add_argument("--infos", type=Path, default=None, help="info pickle for the baselines")
    p.add_argument("--max-windows", type=int, default=200, help="windows for the baselines")
    p.add_argument("--skip-speed", action="store_true", help="only the baselines")
    p.add_argument("--kinds", default=None, help="comma list of scenario kinds to time")
    p.add_argument("--mix", default=None, help="named kind mix: urban (default), traffic, all")
    p.add_argument("--expert", type=int, default=0, help="expert statistics over N scenes/kind")
    args = p.parse_args()
    if args.expert:
        bench_expert(args.expert, args.frames, args.seed, resolve_kinds(args.kinds, args.mix))
        return
    if not args.skip_speed:
        kinds = resolve_kinds(args.kinds, args.mix)
        bench_speed(args.scenes, args.frames, args.repeats, args.seed, kinds)
    if args.data is not None:
        bench_baselines(args.data, args.infos, args.max_windows)


if __name__ == "__main__":
    main()
