"""Does an evaluation's outcome depend on the machine's load? A small split evaluated on a
quiet machine and again under a parallel CPU hog must give the same per-sample records.

    python benchmarks/bench_eval_load.py --data-root DATA [--infos PKL] [--max-samples 6]
        [--hogs 2] [--controllers learned,osqp,casadi] [--out DIR]

The planner's defaults bound the MPC by iterations only (``configs/planner.yaml``:
``time_limit: null``), so every solve, and with it every record, should be the same bits
whatever else runs. The script evaluates the first ``--max-samples`` windows twice, one
process each time, the second while ``--hogs`` busy-looping processes load the CPU,
then compares ``per_sample.jsonl`` line by line with the timing fields left out
(``solve_time`` of each row and the sample's ``timings``): it prints the load average of
both runs and each differing field, and exits 1 when any record differs. Not a test: it
takes minutes and needs the CPU to itself apart from its own hog.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

from _common import load_text  # puts the repository on the import path

TIMING_FIELDS = ("solve_time",)  # per row; the sample's "timings" are dropped as a whole


def hog(stop) -> None:
    """Busy loop until ``stop`` is set (a process of the parallel CPU load)."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) & 0xFFFFFFFF


def stripped(line: str) -> dict:
    """One per_sample.jsonl record without its timing fields."""
    rec = json.loads(line)
    rec.pop("timings", None)
    for row in rec.get("rows", {}).values():
        for name in TIMING_FIELDS:
            row.pop(name, None)
    return rec


def differences(a: dict, b: dict, where: str = "") -> list[str]:
    """Paths of the fields where two records differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            out += differences(a.get(key), b.get(key), f"{where}.{key}" if where else key)
        return out
    return [] if a == b else [f"{where}: {a!r} vs {b!r}"]


def run_eval(settings, out: Path) -> tuple[float, str]:
    from occplan.eval.runner import evaluate

    t0 = time.perf_counter()
    evaluate(settings, out, workers=1, progress=False, force=True)
    return time.perf_counter() - t0, load_text()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", required=True, help="split's data root")
    ap.add_argument("--infos", default=None,
                    help="info pickle (default: the one nuscenes_infos_*.pkl in the data root)")
    ap.add_argument("--max-samples", type=int, default=6, help="windows evaluated")
    ap.add_argument("--hogs", type=int, default=os.cpu_count() or 2,
                    help="busy-looping processes of the second run (default: one per core)")
    ap.add_argument("--controllers", default="learned,osqp,casadi", help="eval rows")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--out", default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args(argv)

    from occplan import threads

    threads.prepare_environment()
    threads.set_threads(args.threads)
    from occplan.eval.cli import infos_path
    from occplan.eval.runner import EvalSettings

    infos = infos_path(args)
    settings = EvalSettings(data_root=args.data_root, infos=infos,
                            controllers=tuple(args.controllers.split(",")),
                            max_samples=args.max_samples)
    out = Path(args.out or tempfile.mkdtemp(prefix="occplan_eval_load_"))
    idle_s, idle_load = run_eval(settings, out / "idle")
    stop = mp.Event()
    hogs = [mp.Process(target=hog, args=(stop,), daemon=True) for _ in range(args.hogs)]
    for p in hogs:
        p.start()
    try:
        time.sleep(2.0)  # let the load build up
        hog_s, hog_load = run_eval(settings, out / "hog")
    finally:
        stop.set()
        for p in hogs:
            p.join()
    print(f"{args.max_samples} windows, rows {args.controllers}, {threads.thread_settings()}")
    print(f"  quiet: {idle_s:.1f} s, after it {idle_load}")
    print(f"  {args.hogs} hogs: {hog_s:.1f} s, after it {hog_load}")
    a = (out / "idle" / "per_sample.jsonl").read_text().splitlines()
    b = (out / "hog" / "per_sample.jsonl").read_text().splitlines()
    if len(a) != len(b):
        print(f"  DIFFERENT: {len(a)} vs {len(b)} records")
        return 1
    bad = 0
    for la, lb in zip(a, b, strict=True):
        diff = differences(stripped(la), stripped(lb))
        if diff:
            bad += 1
            print(f"  record {json.loads(la).get('index')}: " + "; ".join(diff[:5]))
    print(f"  {len(a) - bad} of {len(a)} records identical (timing fields left out)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
