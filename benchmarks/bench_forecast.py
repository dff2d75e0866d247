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

Sampled futures (``worldmodel.forecast.SamplingConfig``), one real window and a trained
checkpoint::

    .venv/bin/python benchmarks/bench_forecast.py --samples 1 4 8 --threads 1 --repeats 3 \
        --checkpoint occplan/checkpoints/occworld-tiny-synth.safetensors \
        --data DATA_ROOT --infos INFOS.pkl [--window 0] [--temperature 1.0]

times the argmax rollout and then K sampled futures per call for each K on window
``--window`` of the split (one untimed call first fills the frame-code cache, so every
timed call encodes nothing: the figures are the transformer and decoder work that K
changes), medians of ``--repeats`` calls, and the ratio to K argmax calls;
``--sequential`` also times, for each K > 1, K one-sample calls (what the batched rollout
replaces), alternating with the batched call.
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


def time_sampled(checkpoint: str, data_root: str, infos: str, window: int, samples: list[int],
                 num_threads: int, repeats: int, temperature: float,
                 sequential: bool = False) -> list[dict]:  # fmt: skip
    """Median wall times [s] of the argmax forecast and of K sampled futures per K, all on
    one window of a split, each after one untimed call (frame-code cache filled); with
    ``sequential`` also of K one-sample calls per K > 1."""
    from occplan.data.dataset import WindowDataset
    from worldmodel import load_checkpoint
    from worldmodel.forecast import SamplingConfig

    threads.set_threads(num_threads)
    model, _, _ = load_checkpoint(checkpoint, map_location="cpu")
    forecaster = Forecaster(model)
    s = WindowDataset(data_root, infos, load_future_occ=False)[window]
    occ = torch.from_numpy(s.history_occ.astype("int64"))[None]
    disp = torch.from_numpy(s.history_disp)[None]
    cmd = torch.from_numpy(s.history_command)[None]
    runs = [("argmax", None)] + [(f"K={k}", SamplingConfig(num_samples=k, temperature=temperature))
                                 for k in samples]
    rows = []
    for name, sampling in runs:
        forecaster.forecast(occ, disp, cmd, sampling=sampling)  # fills the frame-code cache
        k = 1 if sampling is None else sampling.num_samples
        times, seq_times = [], []
        for r in range(repeats):
            if sampling is not None:
                sampling = SamplingConfig(num_samples=k, temperature=temperature, seed=r)
            t0 = time.perf_counter()
            out = forecaster.forecast(occ, disp, cmd, sampling=sampling)
            times.append(time.perf_counter() - t0)
            if sequential and k > 1:
                t0 = time.perf_counter()
                for j in range(k):
                    forecaster.forecast(occ, disp, cmd, sampling=SamplingConfig(
                        temperature=temperature, seed=r * k + j))
                seq_times.append(time.perf_counter() - t0)
        assert out.occ.shape[0] == 1 and (sampling is None or out.occ.shape[1] == k)
        rows.append({"name": name, "k": k, "median_s": statistics.median(times),
                     "times_s": times, "load": os.getloadavg()[0],
                     "seq_median_s": statistics.median(seq_times) if seq_times else None})
    return rows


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
    p.add_argument("--samples", type=int, nargs="+", default=None, metavar="K",
                   help="time K sampled futures per call for each K (needs --checkpoint, "
                        "--data, --infos)")
    p.add_argument("--checkpoint", default=None, help="trained checkpoint (--samples)")
    p.add_argument("--data", default=None, help="split's data root (--samples)")
    p.add_argument("--infos", default=None, help="split's info pickle (--samples)")
    p.add_argument("--window", type=int, default=0, help="window index of the split (--samples)")
    p.add_argument("--temperature", type=float, default=1.0,
                   help="sampling temperature (--samples)")
    p.add_argument("--sequential", action="store_true",
                   help="also time K one-sample calls per K > 1 (--samples)")
    args = p.parse_args(argv)
    load0 = os.getloadavg()[0]
    if args.samples:
        if not (args.checkpoint and args.data and args.infos):
            p.error("--samples needs --checkpoint, --data and --infos")
        rows = time_sampled(args.checkpoint, args.data, args.infos, args.window, args.samples,
                            args.threads, args.repeats, args.temperature, args.sequential)
        print(f"checkpoint={args.checkpoint} window={args.window} "
              f"temperature={args.temperature} {threads.thread_settings()} "
              f"load average 1-min {load0:.2f} -> {os.getloadavg()[0]:.2f}")
        base = rows[0]["median_s"]
        for row in rows:
            print(f"{row['name']:>7}: median {row['median_s']:.2f} s of "
                  f"{[round(t, 2) for t in row['times_s']]}, {row['median_s'] / base:.2f}x "
                  f"argmax ({row['median_s'] / (row['k'] * base):.2f}x K argmax calls); "
                  f"load {row['load']:.2f}")
            if row["seq_median_s"] is not None:
                print(f"{'':>7}  {row['k']} one-sample calls: median {row['seq_median_s']:.2f} s "
                      f"(batched / sequential {row['median_s'] / row['seq_median_s']:.2f})")
        return 0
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
