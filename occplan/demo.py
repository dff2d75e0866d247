"""``occplan demo``: the whole stack on a synthetic split, in a few minutes on a laptop.

1. generates a small synthetic val split (a seed the shipped model never saw) if absent;
2. loads the shipped world-model checkpoint;
3. evaluates the raw learned plan against the OSQP and CasADi MPC plans on the
   world model's forecast occupancy (and the GT oracle), published protocol +
   occplan's metrics, and prints the table;
4. renders pictures of the samples where the MPC changed the plan most;
5. drives a few closed-loop episodes (``occplan sim``: the expert, the learned plan, the
   learned plan refined by OSQP), prints their scores and writes the GIF of the episode
   where the learned plan alone collides and the MPC does not (else of the first), and
   says where everything is.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occplan.data.synthetic import generate_dataset
from occplan.eval.runner import EvalSettings, evaluate
from occplan.viz.plots import write_eval_plots
from occplan.viz.render import render_results_sample

DEMO_SEED = 1234
"""Synthetic val seed of the demo split (the shipped model trained on other seeds)."""


@dataclass(frozen=True)
class DemoSettings:
    out_dir: str = "demo_out"
    """Where the data, results and pictures go."""
    scenes: int = 6
    """Synthetic scenes generated."""
    frames: int = 24
    """Frames per scene (each scene gives frames - 11 windows)."""
    max_samples: int = 48
    """Windows evaluated."""
    checkpoint: str = "occworld-tiny-synth"
    """World-model checkpoint (shipped name or path)."""
    controllers: tuple[str, ...] = ("learned", "osqp", "casadi")
    occupancy: tuple[str, ...] = ("forecast", "gt")
    pictures: int = 3
    """Samples rendered (those the MPC moved most)."""
    workers: int = 1
    sim_kinds: tuple[str, ...] = ("stopped_vehicle", "cut_in")
    """Closed-loop episodes, one per kind (none: no closed loop)."""
    sim_duration: float = 8.0
    """[s] of closed loop per episode."""
    sim_rows: tuple[str, ...] = ("expert", "learned", "learned+osqp")


QUICK = DemoSettings(scenes=1, frames=14, max_samples=2, pictures=1,
                     occupancy=("forecast",), sim_kinds=("stopped_vehicle",),
                     sim_duration=1.0, sim_rows=("expert", "cv"))  # fmt: skip
"""The test suite's quick mode: one tiny scene, two windows, one picture."""


def run_demo(settings: DemoSettings, progress: bool = True) -> dict:
    t0 = time.perf_counter()
    out = Path(settings.out_dir)
    data_root = out / "data"
    print(f"[1/5] synthetic val split: {settings.scenes} scenes x {settings.frames} frames "
          f"(seed {DEMO_SEED}) -> {data_root}")  # fmt: skip
    infos = generate_dataset(data_root, settings.scenes, settings.frames, DEMO_SEED, "val")
    results_dir = out / "results"
    print(f"[2/5] world model: {settings.checkpoint}; [3/5] evaluating "
          f"{', '.join(settings.controllers)} on {', '.join(settings.occupancy)} occupancy")
    eval_settings = EvalSettings(
        data_root=str(data_root), infos=str(infos), checkpoint=settings.checkpoint,
        controllers=settings.controllers, occupancy=settings.occupancy,
        max_samples=settings.max_samples,
    )  # fmt: skip
    results = evaluate(eval_settings, results_dir, workers=settings.workers, progress=progress)
    from occplan.eval.cli import SUMMARY_FAMILIES

    print(results.to_markdown(families=SUMMARY_FAMILIES, horizons=("avg",)))
    plots = write_eval_plots(results, results_dir / "plots")
    print(f"[4/5] pictures of the {settings.pictures} samples the MPC changed most")
    pictures = []
    for token in most_changed_samples(results_dir, settings.pictures):
        pictures += render_results_sample(results_dir, token)
    sim = closed_loop(settings, out / "sim", progress) if settings.sim_kinds else {}
    summary = {
        "results": str(results_dir / "metrics.json"), "table": str(results_dir / "table.md"),
        "per_sample": str(results_dir / "per_sample.jsonl"),
        "plots": [str(p) for p in plots], "pictures": [str(p) for p in pictures],
        **sim, "wall_time_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    print("\nwritten:")
    for key in ("results", "table", "per_sample", "sim_table"):
        if key in summary:
            print(f"  {summary[key]}")
    for p in summary["plots"] + summary["pictures"] + summary.get("sim_gifs", []):
        print(f"  {p}")
    print(f"demo finished in {summary['wall_time_s']} s")
    return summary


def closed_loop(settings: DemoSettings, sim_dir: Path, progress: bool) -> dict:
    """Step 5: the closed-loop episodes, their table and one GIF (:func:`telling_episode`)."""
    from occplan.sim.records import load_trace
    from occplan.sim.runner import SimSettings, run_sim
    from occplan.viz.sim_gif import render_episode_gif

    rows = settings.sim_rows
    print(f"[5/5] closed loop: {len(settings.sim_kinds)} episodes of {settings.sim_duration:g} s "
          f"({', '.join(settings.sim_kinds)}), rows {', '.join(rows)}")  # fmt: skip
    sim = SimSettings(seed=DEMO_SEED, scenes=len(settings.sim_kinds), kinds=settings.sim_kinds,
                      duration=settings.sim_duration, rows=rows,
                      checkpoint=settings.checkpoint)  # fmt: skip
    records = run_sim(sim, sim_dir, workers=settings.workers, progress=progress)
    print((sim_dir / "table.md").read_text(), end="")
    episode, row = telling_episode(records, rows)
    gif = render_episode_gif(load_trace(sim_dir, episode, row), sim_dir / f"{episode}__{row}.gif")
    return {"sim_table": str(sim_dir / "table.md"), "sim_gifs": [str(gif)]}


def telling_episode(records: list[dict], rows: tuple[str, ...]) -> tuple[str, str]:
    """(episode, row) worth a GIF: an episode where the learned plan alone collides at
    fault and an MPC row does not (that MPC row), else the first episode's last row."""
    fault = {(r["episode"], r["planner"]): any(c["at_fault"] for c in r["scores"]["collisions"])
             for r in records}  # fmt: skip
    mpc_rows = [r for r in rows if "+" in r]
    for episode in dict.fromkeys(r["episode"] for r in records):
        if fault.get((episode, "learned")):
            for row in mpc_rows:
                if not fault[(episode, row)]:
                    return episode, row
    return records[0]["episode"], rows[-1]


def most_changed_samples(results_dir: Path, n: int) -> list[str]:
    """Tokens of the n samples where an MPC plan moved farthest from the learned plan."""
    scored = []
    with open(Path(results_dir) / "per_sample.jsonl") as f:
        for line in f:
            rec = json.loads(line)
            rows = rec["rows"]
            learned = [v for k, v in rows.items() if k.startswith("learned")]
            mpc = [v for k, v in rows.items() if k.startswith(("osqp", "casadi"))]
            if not learned or not mpc:
                continue
            base = np.asarray(learned[0]["traj_lidar"])
            change = max(float(np.abs(np.asarray(m["traj_lidar"]) - base).max()) for m in mpc)
            scored.append((change, rec["token"]))
    scored.sort(reverse=True)
    return [token for _, token in scored[:n]]


def register(sub) -> None:
    p = sub.add_parser("demo", help="the whole stack on a synthetic split (the README's first "
                                    "command)")  # fmt: skip
    p.add_argument("--out", default=DemoSettings.out_dir, help="output directory "
                   "(default: %(default)s)")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="a tiny run (tests, smoke checks)")
    p.add_argument("--checkpoint", default=DemoSettings.checkpoint,
                   help="world-model checkpoint: shipped name or path (default: %(default)s)")
    p.add_argument("--max-samples", type=int, default=None, help="windows evaluated")
    p.add_argument("--workers", type=int, default=1, help="evaluation worker processes")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    import dataclasses

    base = QUICK if args.quick else DemoSettings()
    changes = {"out_dir": args.out, "checkpoint": args.checkpoint, "workers": args.workers}
    if args.max_samples is not None:
        changes["max_samples"] = args.max_samples
    run_demo(dataclasses.replace(base, **changes))
    return 0
