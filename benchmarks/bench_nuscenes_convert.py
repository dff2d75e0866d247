"""Time and peak memory of ``occplan data nuscenes`` on synthetic nuScenes tables at scale.

Builds a table set of ``--unique`` generated scenes (``--frames`` keyframes each,
occupancy rendered) written ``--copies`` times under new scene names and tokens
(the Occ3D frames hard-linked), with the non-key sweeps of every channel at the
real sensor rates, so that ``sample_data`` / ``ego_pose`` have the row counts
per keyframe of a real download. Defaults: 12 x 9 = 108 scenes x 40 frames =
4320 samples, 10.7x the v1.0-mini split (10 scenes, 404 samples).

Then converts it in a child process (``occplan.data.nuscenes.convert``) and
reports wall time, CPU time and the child's peak resident memory
(``VmHWM`` of ``/proc/self/status``, else ``ru_maxrss``), plus the tracemalloc peak
of the Python heap, the JSON bytes and rows per table, and the output size;
``--check`` also compares the pickle with the generator's, sample by sample.

    .venv/bin/python benchmarks/bench_nuscenes_convert.py --out /tmp/nusc_bench

The extrapolation to v1.0-trainval (34149 samples, 1166187 annotations, about
1.3 GB of JSON) scales time with the JSON bytes, and memory above the import
baseline and the pickle size with the larger of the sample and annotation
ratios (the converter keeps those records); it is printed, and is an
extrapolation, not a measurement.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

# v1.0-trainval row counts (as nuscenes-devkit prints them when it loads the version)
TRAINVAL_ROWS = {"sample": 34149, "sample_annotation": 1166187, "sample_data": 2631083}
TRAINVAL_JSON_BYTES = 1.3e9  # [B] its metadata tables, about
MINI_SAMPLES = 404


def rename_scene(sc, name: str):
    """A copy of a GeneratedScene under a new scene name (new sample and scene tokens)."""
    out = copy.copy(sc)
    out.name = name
    scene_token = hashlib.sha1(name.encode()).hexdigest()[:32]
    out.infos = [
        {
            **s,
            "token": hashlib.sha1(f"{name}/{t}".encode()).hexdigest()[:32],
            "scene_token": scene_token,
            "scene_name": name,
        }
        for t, s in enumerate(sc.infos)
    ]
    return out


def build(out: Path, unique: int, copies: int, frames: int, seed: int) -> list[str]:
    from occplan.data.formats import save_infos
    from occplan.data.synthetic.generate import generate_scene, scene_name, write_scene
    from occplan.data.synthetic.nuscenes_tables import write_tables

    t0 = time.perf_counter()
    base = [generate_scene(i, seed, "val", frames) for i in range(unique)]
    for sc in base:
        write_scene(out / "occ", sc, {})
    t1 = time.perf_counter()
    scenes = []
    for c in range(copies):
        for i, sc in enumerate(base):
            if c == 0:
                scenes.append(sc)
                continue
            new = rename_scene(sc, scene_name("val", seed, c * unique + i))
            for a, b in zip(sc.infos, new.infos, strict=True):
                dst = out / "occ" / "gts" / new.name / b["token"] / "labels.npz"
                dst.parent.mkdir(parents=True, exist_ok=True)
                if not dst.exists():
                    os.link(out / "occ" / "gts" / sc.name / a["token"] / "labels.npz", dst)
            scenes.append(new)
    names = [s.name for s in scenes]
    write_tables(out / "tables", scenes, {"val": names}, sweeps=True)
    save_infos(out / "reference.pkl", {s.name: s.infos for s in scenes})
    t2 = time.perf_counter()
    print(f"built {len(scenes)} scenes x {frames} frames: generate {t1 - t0:.1f} s, "
          f"copy + tables {t2 - t1:.1f} s")  # fmt: skip
    return names


CHILD = r"""
import json, resource, sys, time, tracemalloc

def mem_kb(key):  # VmHWM (peak) / VmRSS of this process image (exec resets them, unlike ru_maxrss)
    try:
        for line in open("/proc/self/status"):
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

t0 = time.perf_counter(); c0 = time.process_time()
from occplan.data.nuscenes.convert import convert
base = mem_kb("VmRSS")
if sys.argv[5] == "1":
    tracemalloc.start()
paths = convert(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], force=True)
peak_py = tracemalloc.get_traced_memory()[1] if tracemalloc.is_tracing() else 0
print(json.dumps({"wall": time.perf_counter() - t0, "cpu": time.process_time() - c0,
                  "import_rss_kb": base, "peak_rss_kb": mem_kb("VmHWM"),
                  "tracemalloc_peak": peak_py, "paths": {k: str(v) for k, v in paths.items()}}))
"""


def run_child(out: Path, tracemalloc: bool) -> dict:
    """Convert in a fresh interpreter; its own peak memory (VmHWM) and times."""
    from occplan.data.synthetic.nuscenes_tables import SYNTHETIC_VERSION

    args = [str(out / "tables"), SYNTHETIC_VERSION, str(out / "occ"), str(out / "infos")]
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, *args, "1" if tracemalloc else "0"],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def table_stats(folder: Path) -> tuple[int, dict[str, tuple[int, int]]]:
    from occplan.data.nuscenes.tables import iter_records

    stats = {}
    for p in sorted(folder.glob("*.json")):
        if p.name == "splits.json":
            continue
        stats[p.stem] = (p.stat().st_size, sum(1 for _ in iter_records(p)))
    return sum(b for b, _ in stats.values()), stats


def check(out: Path, path: str) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from occplan.data.formats import load_infos
    from tests.test_nuscenes_convert import assert_same_sample

    with open(out / "reference.pkl", "rb") as f:
        ref = pickle.load(f)["infos"]
    got = load_infos(path)
    assert list(got) == list(ref), "scene order differs"
    n = 0
    for scene, samples in ref.items():
        for a, b in zip(samples, got[scene], strict=True):
            assert_same_sample(a, b, f"{scene}[{a['frame_idx']}]")
            n += 1
    print(f"check: {n} samples of {len(ref)} scenes equal to the generator's, field by field")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="work folder (kept; reused if built)")
    ap.add_argument("--unique", type=int, default=12, help="generated scenes (default 12)")
    ap.add_argument("--copies", type=int, default=9, help="copies of each (default 9)")
    ap.add_argument("--frames", type=int, default=40, help="keyframes per scene (default 40)")
    ap.add_argument("--seed", type=int, default=11, help="generator seed (default 11)")
    ap.add_argument("--check", action="store_true", help="compare with the generator's pickle")
    args = ap.parse_args()
    if not (args.out / "tables").is_dir():
        build(args.out, args.unique, args.copies, args.frames, args.seed)
    from occplan.data.synthetic.nuscenes_tables import SYNTHETIC_VERSION

    total, stats = table_stats(args.out / "tables" / SYNTHETIC_VERSION)
    samples = stats["sample"][1]
    print(f"tables: {total / 1e6:.1f} MB of JSON, {samples} samples "
          f"({samples / MINI_SAMPLES:.1f}x v1.0-mini)")  # fmt: skip
    for name, (size, rows) in stats.items():
        print(f"  {name:<18s} {size / 1e6:8.2f} MB {rows:>9d} rows")
    res = run_child(args.out, tracemalloc=False)
    res_tm = run_child(args.out, tracemalloc=True)
    pkl = Path(next(iter(res["paths"].values())))
    rss = res["peak_rss_kb"] / 1024
    base = res["import_rss_kb"] / 1024
    heap = res_tm["tracemalloc_peak"] / 2**20
    print(f"convert: wall {res['wall']:.1f} s, cpu {res['cpu']:.1f} s, peak RSS {rss:.0f} MiB "
          f"(after imports {base:.0f} MiB), tracemalloc peak {heap:.0f} MiB; "
          f"pickle {pkl.stat().st_size / 1e6:.1f} MB")  # fmt: skip
    scale_t = TRAINVAL_JSON_BYTES / total
    scale_m = max(TRAINVAL_ROWS[k] / stats[k][1] for k in ("sample", "sample_annotation"))
    print(f"extrapolated to v1.0-trainval (both splits, x{scale_t:.1f} JSON bytes, "
          f"x{scale_m:.1f} kept records): about {res['cpu'] * scale_t / 60:.0f} min of CPU "
          f"({res['wall'] * scale_t / 60:.0f} min at this run's wall/CPU ratio), "
          f"peak RSS about {(base + (rss - base) * scale_m) / 1024:.1f} GiB, "
          f"pickles about {pkl.stat().st_size * scale_m / 1e6:.0f} MB")  # fmt: skip
    if args.check:
        check(args.out, str(pkl))


if __name__ == "__main__":
    main()
