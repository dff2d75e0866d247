"""Time the world-model forecast (5 history -> 6 future frames) on CPU.

    .venv/bin/python benchmarks/bench_forecast.py --config configs/worldmodel/occworld.yaml \
        --threads 2 --repeats 5 [--wait-policy passive] [--reference-seconds 95.0]

Random-init weights and random inputs (timing does not depend on the values). Prints the
median and best of ``--repeats`` calls, the peak resident memory of the process, the
thread settings and the load average (the machine may be shared) and, given
``--reference-seconds`` (the reference's autoregressive evaluation measured separately on
the same machine, see docs/worldmodel.md), the speed-up. Each call is a fresh window (a
new random history), so the frame-code cache does not help; ``--no-frame-cache`` turns
it off altogether.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from occplan import threads  # noqa: E402

if "--wait-policy" in sys.argv[1:-1]:  # the OpenMP runtime reads it when torch loads
    os.environ["OCCPLAN_WAIT_POLICY"] = sys.argv[sys.argv.index("--wait-policy") + 1]
threads.prepare_environment()

import torch  # noqa: E402

from worldmodel import Forecaster, build_occworld, load_occworld_config  # noqa: E402
from worldmodel.forecast import DEFAULT_FRAME_CACHE_SIZE  # noqa: E402


def peak_rss_gib() -> float:
    """Peak resident set size of this process [GiB] (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def make_inputs(config, batch: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n = config.num_history
    occ = torch.randint(0, config.tokenizer.num_classes, (batch, n, *config.tokenizer.grid_shape),
                        generator=g, dtype=torch.int64).to(torch.uint8)
    disp = torch.randn(batch, n, 2, generator=g)
    cmd = torch.zeros(batch, n, 3)
    cmd[..., 2] = 1
    return occ, disp, cmd


def time_forecast(config_path: str, num_threads: int, repeats: int, batch: int = 1,
                  use_cache: bool = True, seed: int = 0, bf16: bool = False,
                  frame_cache: bool = True) -> dict:  # fmt: skip
    """Wall times [s] of ``repeats`` ``Forecaster.forecast`` calls, each on new inputs."""
    threads.set_threads(num_threads)
    torch.manual_seed(seed)
    config = load_occworld_config(config_path)
    model = build_occworld(config).eval()
    forecaster = Forecaster(model, use_cache=use_cache,
                            autocast_dtype=torch.bfloat16 if bf16 else None,
                            frame_cache_size=DEFAULT_FRAME_CACHE_SIZE if frame_cache else 0)
    times = []
    for r in range(repeats):
        occ, disp, cmd = make_inputs(config, batch, seed + r)
        t0 = time.perf_counter()
        out = forecaster.forecast(occ, disp, cmd, steps=config.num_future)
        times.append(time.perf_counter() - t0)
    assert out.occ.shape[1] == config.num_future
    return {"best_s": min(times), "median_s": statistics.median(times), "times_s": times,
            "peak_rss_gib": peak_rss_gib(), "frames": config.num_future * batch}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/worldmodel/occworld.yaml",
                   help="world-model YAML (default: the paper configuration)")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--repeats", type=int, default=5,
                   help="timed calls (median and best are reported)")
    p.add_argument("--wait-policy", choices=("passive", "active"), default=None,
                   help="OpenMP wait policy (default: OCCPLAN_WAIT_POLICY, else passive)")
    p.add_argument("--no-frame-cache", action="store_true", help="Forecaster frame_cache_size=0")
    p.add_argument("--batch", type=int, default=1, help="samples per forecast")
    p.add_argument("--no-cache", action="store_true",
                   help="recompute every frame at every step (the reference's procedure)")
    p.add_argument("--bf16", action="store_true",
                   help="opt-in bfloat16 autocast (outputs differ from the fp32 default)")
    p.add_argument("--reference-seconds", type=float, default=None,
                   help="reference autoregressive evaluation time measured on this machine")
    args = p.parse_args(argv)
    load0 = os.getloadavg()[0]
    r = time_forecast(args.config, args.threads, args.repeats, args.batch, not args.no_cache,
                      bf16=args.bf16, frame_cache=not args.no_frame_cache)
    print(f"config={args.config} batch={args.batch} cache={not args.no_cache} "
          f"bf16={args.bf16} {threads.thread_settings()} load average 1-min "
          f"{load0:.2f} -> {os.getloadavg()[0]:.2f}")
    fps = r["frames"] / r["median_s"]
    print(f"forecast: median {r['median_s']:.2f} s, best {r['best_s']:.2f} s of "
          f"{[round(t, 2) for t in r['times_s']]} ({fps:.2f} future frames/s); "
          f"peak RSS {r['peak_rss_gib']:.2f} GiB")
    if args.reference_seconds:
        print(f"reference {args.reference_seconds:.2f} s -> speed-up "
              f"{args.reference_seconds / r['median_s']:.1f}x (median)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
