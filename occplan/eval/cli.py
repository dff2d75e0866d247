"""``occplan eval``, ``eval-forecast``, ``calibrate``, ``eval-merge`` and ``eval-compare``."""

from __future__ import annotations

import argparse
from pathlib import Path

from occplan.errors import UsageError


def _csv(choices: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(t.strip() for t in text.split(",") if t.strip())
        bad = [t for t in items if t not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"{bad or text!r}: choose from {','.join(choices)}")
        return items

    return parse


def add_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help="directory holding gts/<scene>/<token>/")
    p.add_argument("--infos", default=None, help="info pickle (default: the one "
                   "nuscenes_infos_*.pkl in the data root)")
    p.add_argument("--checkpoint", default="occworld-tiny-synth",
                   help="world-model checkpoint: a shipped name or a path "
                        "(default: %(default)s)")  # fmt: skip
    p.add_argument("--protocol", choices=("clean", "occworld"), default="clean",
                   help="windowing protocol (README: Protocols; default: %(default)s)")
    p.add_argument("--max-samples", type=int, default=None, help="evaluate the first N windows")
    p.add_argument("--device", default="cpu", help="torch device of the world model")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")


def register(sub) -> None:
    from occplan.eval.runner import MPC_BACKENDS, ROW_CONTROLLERS
    from occplan.planner import OCCUPANCY_SOURCES

    p = sub.add_parser("eval", help="planning evaluation: learned vs MPC plans (published "
                                    "protocol + occplan metrics)")  # fmt: skip
    add_data_args(p)
    p.add_argument("--controllers", type=_csv(ROW_CONTROLLERS), default=ROW_CONTROLLERS,
                   help=f"rows, comma-separated from {','.join(ROW_CONTROLLERS)} "
                        "(default: all)")  # fmt: skip
    p.add_argument("--occupancy", type=_csv(OCCUPANCY_SOURCES), default=OCCUPANCY_SOURCES,
                   help=f"cost-map sources, comma-separated from {','.join(OCCUPANCY_SOURCES)} "
                        "(default: all)")  # fmt: skip
    p.add_argument("--no-command", action="store_true",
                   help="withhold the driving command: the planner picks its mode by cost")
    p.add_argument("--mpc-config", default=None, help=f"YAML file of MPCConfig overrides "
                   f"(backends: {', '.join(MPC_BACKENDS)})")  # fmt: skip
    p.add_argument("--planner-config", default=None, help="YAML file of PlannerConfig "
                   "overrides, e.g. one holding 'forecast_gate: {enabled: false}' or "
                   "'static_world: {enabled: false}'")
    p.add_argument("--out", required=True, help="results directory (resumable)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes")
    p.add_argument("--force", action="store_true",
                   help="OUT holds another evaluation (other settings, data or checkpoint), "
                        "or other files: delete the evaluation's files there (records/, "
                        "metrics.json, table.md, per_sample.jsonl, settings.json, plots/) "
                        "and start afresh; other files are kept")
    p.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                   help="write plots into OUT/plots (default: on)")
    p.set_defaults(func=cmd_eval)

    q = sub.add_parser("eval-forecast", help="forecast mIoU / IoU at 1/2/3 s beside "
                                             "Copy & Paste")  # fmt: skip
    add_data_args(q)
    q.add_argument("--out", default=None, help="write forecast_metrics.json / "
                   "forecast_table.md (and reliability.png) here")
    q.add_argument("--samples", type=int, default=None, metavar="K",
                   help="also score the calibration of the occupancy probability of K "
                        "sampled futures (sample 0 the argmax) and of the argmax forecast: "
                        "Brier, ECE, reliability diagram (default: off)")
    q.add_argument("--temperature", type=float, default=1.0,
                   help="code-logit temperature of the samples (default: %(default)s)")
    q.add_argument("--top-k", type=int, default=None,
                   help="draw only among the top-k codes of each latent position (default: all)")
    q.add_argument("--seed", type=int, default=0, help="the samples' seed (default: %(default)s)")
    q.add_argument("--calibration", default=None, metavar="FILE",
                   help="also score the calibrated probability of K = 1 and K with this "
                        "calibration file ('shipped': the shipped checkpoint's; fit one "
                        "with 'occplan calibrate'; default: off)")  # fmt: skip
    q.set_defaults(func=cmd_eval_forecast)

    c = sub.add_parser("calibrate", help="fit the occupancy probability's calibration on a "
                                         "tuning split")  # fmt: skip
    add_data_args(c)
    c.add_argument("--out", required=True, help="calibration file to write (JSON)")
    c.add_argument("--samples", default="1,4,8", metavar="K,K",
                   help="the K values to fit a map for, comma-separated (default: %(default)s)")
    c.add_argument("--every", type=int, default=1, metavar="N",
                   help="use windows 0, N, 2N, ... (one per scene on 2-window scenes: 2; "
                        "default: %(default)s)")  # fmt: skip
    c.add_argument("--temperature", type=float, default=1.0,
                   help="code-logit temperature of the samples (default: %(default)s)")
    c.add_argument("--top-k", type=int, default=None,
                   help="draw only among the top-k codes of each latent position (default: all)")
    c.add_argument("--seed", type=int, default=0, help="the samples' seed (default: %(default)s)")
    c.add_argument("--max-levels", type=int, default=12,
                   help="probability levels of each map (default: %(default)s)")
    c.set_defaults(func=cmd_calibrate)

    m = sub.add_parser("eval-merge", help="pool finished evaluations of several splits into "
                                          "one table")  # fmt: skip
    m.add_argument("--results", nargs="+", required=True, metavar="DIR",
                   help="'occplan eval' results directories (two or more), the same settings "
                        "on different splits")  # fmt: skip
    m.add_argument("--out", required=True, help="write metrics.json, table.md, sources.json "
                   "(and plots) here")
    m.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                   help="write plots into OUT/plots (default: on)")
    m.set_defaults(func=cmd_eval_merge)

    c = sub.add_parser("eval-compare", help="compare two sets of finished evaluations window "
                                            "by window (e.g. a candidate checkpoint vs the "
                                            "shipped one)")  # fmt: skip
    c.add_argument("--base", nargs="+", required=True, metavar="DIR",
                   help="'occplan eval' results directories of the base (one per split)")
    c.add_argument("--candidate", nargs="+", required=True, metavar="DIR",
                   help="results directories of the candidate, on the same splits")
    c.add_argument("--out", required=True, help="write compare.json and compare.md here")
    c.set_defaults(func=cmd_eval_compare)


def infos_path(args) -> str:
    """``--infos``, or the one ``nuscenes_infos_*.pkl`` in ``--data-root``."""
    from occplan.errors import DataError

    if args.infos:
        return str(args.infos)
    found = sorted(Path(args.data_root).glob("nuscenes_infos_*.pkl"))
    if len(found) != 1:
        what = "no" if not found else f"{len(found)}"
        raise DataError(f"{args.data_root}: {what} nuscenes_infos_*.pkl found; pass --infos")
    return str(found[0])


def register_plans(sub) -> None:
    from occplan.eval.runner import MPC_BACKENDS
    from occplan.planner import OCCUPANCY_SOURCES

    def data(p):
        p.add_argument("--plans", required=True, help="plans file: JSON lines keyed by sample "
                       "token (README: Your own planner), or an eval's per_sample.jsonl")
        p.add_argument("--data-root", required=True, help="directory holding gts/<scene>/")
        p.add_argument("--infos", default=None, help="info pickle (default: the one "
                       "nuscenes_infos_*.pkl in the data root)")
        p.add_argument("--protocol", choices=("clean", "occworld"), default="clean",
                       help="windowing protocol the plans were made with (default: "
                            "%(default)s)")  # fmt: skip
        p.add_argument("--out", default=None, help="write metrics.json, table.md, "
                       "per_sample.jsonl here")

    p = sub.add_parser("score", help="score a file of plans from any planner with the "
                                     "evaluation's metrics")  # fmt: skip
    data(p)
    p.add_argument("--row", default="learned", help="row name of a one-plan-a-line file "
                   "(default: %(default)s)")
    p.set_defaults(func=cmd_score)

    r = sub.add_parser("refine", help="refine a file of plans with the MPC on GT / forecast "
                                      "occupancy and score both")  # fmt: skip
    data(r)
    r.add_argument("--row", default=None, help="which planner of a file holding several")
    r.add_argument("--controllers", type=_csv(MPC_BACKENDS), default=("osqp",),
                   help=f"MPC back ends, comma-separated from {','.join(MPC_BACKENDS)} "
                        "(default: osqp)")  # fmt: skip
    r.add_argument("--occupancy", type=_csv(OCCUPANCY_SOURCES), default=("gt", "forecast"),
                   help=f"cost-map sources, comma-separated from {','.join(OCCUPANCY_SOURCES)} "
                        "(default: gt,forecast)")  # fmt: skip
    r.add_argument("--checkpoint", default="occworld-tiny-synth",
                   help="world model of the forecast source (default: %(default)s)")
    r.add_argument("--no-command", action="store_true",
                   help="withhold the driving command from the world model")
    r.add_argument("--mpc-config", default=None, help="YAML file of MPCConfig overrides")
    r.set_defaults(func=cmd_refine)

    g = sub.add_parser("rule-plans", help="write the plans of a rule-based planner (cv-idm, "
                       "pdm-closed) over a split as a plans file")  # fmt: skip
    g.add_argument("--planner", required=True, choices=RULE_PLANNERS,
                   help="cv-idm (constant velocity, IDM braking) or pdm-closed (PDM-Closed-"
                        "style proposals scored on the objects' constant-velocity forecast)")
    g.add_argument("--data-root", required=True, help="directory holding gts/<scene>/")
    g.add_argument("--infos", default=None, help="info pickle (default: the one "
                   "nuscenes_infos_*.pkl in the data root)")
    g.add_argument("--protocol", choices=("clean", "occworld"), default="clean",
                   help="windowing protocol (default: %(default)s)")
    g.add_argument("--max-samples", type=int, default=None, help="the first N windows")
    g.add_argument("--out", required=True, help="plans file to write (JSON lines)")
    g.set_defaults(func=cmd_rule_plans)


RULE_PLANNERS = ("cv-idm", "pdm-closed")


def cmd_rule_plans(args) -> int:
    from occplan.eval.runner import EvalSettings, open_dataset, selected_indices
    from occplan.planners import run_planner, write_plans
    from occplan.rule_planners import IDMPlanner, PDMClosedPlanner

    settings = EvalSettings(data_root=str(args.data_root), infos=infos_path(args),
                            protocol=args.protocol, max_samples=args.max_samples)
    dataset = open_dataset(settings, load_future_occ=False)
    planner = IDMPlanner() if args.planner == "cv-idm" else PDMClosedPlanner()
    samples = (dataset[i] for i in selected_indices(settings, len(dataset)))
    path = write_plans(args.out, run_planner(planner, samples))
    print(f"wrote {path} ({args.planner}); score it: occplan score --plans {path} "
          f"--row {args.planner} --data-root {args.data_root}")
    return 0


def cmd_score(args) -> int:
    from occplan.eval.external import score_plans

    results = score_plans(args.plans, args.data_root, infos_path(args), args.protocol,
                          args.out, row=args.row)  # fmt: skip
    print_summary(results)
    if args.out:
        print(f"wrote {Path(args.out) / 'metrics.json'}, table.md, per_sample.jsonl")
    return 0


def cmd_refine(args) -> int:
    from occplan.config import load_yaml
    from occplan.eval.external import refine_plans
    from occplan.eval.runner import EvalSettings

    settings = EvalSettings(
        data_root=str(args.data_root), infos=infos_path(args), checkpoint=args.checkpoint,
        protocol=args.protocol, controllers=("learned", *args.controllers),
        occupancy=tuple(args.occupancy), use_command=not args.no_command,
        mpc_overrides=load_yaml(args.mpc_config) if args.mpc_config else {},
    )  # fmt: skip
    results = refine_plans(args.plans, settings, args.out, row=args.row)
    print_summary(results)
    if args.out:
        print(f"wrote {Path(args.out) / 'metrics.json'}, table.md, per_sample.jsonl")
    return 0


def register_ablate(sub) -> None:
    p = sub.add_parser("ablate", help="run an ablation grid through the evaluation")
    p.add_argument("--grid", required=True, help="grid YAML (configs/ablations/*.yaml)")
    add_data_args(p)
    p.add_argument("--out", required=True, help="output directory (one sub-directory a variant)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes")
    p.set_defaults(func=cmd_ablate)


def cmd_ablate(args) -> int:
    import torch

    from occplan.eval.ablate import run_ablation
    from occplan.viz import plot_l2_vs_collision
    from occplan.viz.plots import COL_KEY, COL_LABEL, L2_KEY, L2_LABEL, scatter_rows

    if args.threads:
        torch.set_num_threads(args.threads)
    combined = run_ablation(args.grid, args.data_root, infos_path(args), args.out, args.workers,
                            checkpoint=args.checkpoint, protocol=args.protocol,
                            max_samples=args.max_samples)  # fmt: skip
    rows = [r for r in scatter_rows(combined) if not r["variant"].endswith(("cv", "gt"))]
    if rows:
        plot_l2_vs_collision(rows, Path(args.out) / "l2_vs_collision.png", L2_KEY, COL_KEY,
                             xlabel=L2_LABEL, ylabel=COL_LABEL)  # fmt: skip
    print(combined.to_markdown(families=SUMMARY_FAMILIES, horizons=("avg",)))
    print(f"wrote {Path(args.out) / 'ablation.md'}, ablation.json, l2_vs_collision.png")
    return 0


def settings_from_args(args):
    from occplan.config import load_yaml
    from occplan.eval.runner import EvalSettings

    overrides = load_yaml(args.mpc_config) if getattr(args, "mpc_config", None) else {}
    planner = load_yaml(args.planner_config) if getattr(args, "planner_config", None) else {}
    return EvalSettings(
        data_root=str(args.data_root), infos=infos_path(args), checkpoint=str(args.checkpoint),
        protocol=args.protocol, controllers=tuple(args.controllers),
        occupancy=tuple(args.occupancy), use_command=not args.no_command,
        max_samples=args.max_samples, mpc_overrides=overrides, planner_overrides=planner,
    )  # fmt: skip


def cmd_eval(args) -> int:
    import torch

    from occplan.eval.runner import evaluate

    if args.threads:
        torch.set_num_threads(args.threads)
    settings = settings_from_args(args)
    results = evaluate(settings, args.out, workers=args.workers, device=args.device,
                       force=args.force)
    if results is None:  # a non-zero torchrun rank
        return 0
    if args.plots:
        from occplan.viz.plots import write_eval_plots

        write_eval_plots(results, Path(args.out) / "plots")
    print_summary(results)
    print(f"wrote {Path(args.out) / 'metrics.json'}, table.md, per_sample.jsonl")
    return 0


def cmd_eval_forecast(args) -> int:
    import torch

    from occplan.eval.forecast_eval import evaluate_forecast, forecast_markdown

    if args.threads:
        torch.set_num_threads(args.threads)
    sampling = None
    if args.samples is not None:
        from worldmodel import SamplingConfig

        sampling = SamplingConfig(num_samples=args.samples, temperature=args.temperature,
                                  top_k=args.top_k, seed=args.seed, include_argmax=True)
    calibration = None
    if args.calibration is not None:
        from occplan.costmap.calibration import load_calibration

        if sampling is None:
            raise UsageError("eval-forecast: --calibration needs --samples K")
        calibration = load_calibration(args.calibration)
    results = evaluate_forecast(args.data_root, infos_path(args), args.checkpoint, args.protocol,
                                args.max_samples, args.device, out_dir=args.out,
                                sampling=sampling, calibration=calibration)  # fmt: skip
    if args.out and sampling is not None:
        from occplan.eval.forecast_eval import reliability_curves
        from occplan.viz import plot_reliability

        plot_reliability(reliability_curves(results), Path(args.out) / "reliability.png",
                         title=f"Occupancy probability, {results.metadata['samples']} windows "
                               f"of {Path(args.data_root).name}")  # fmt: skip
    print(forecast_markdown(results))
    return 0


def cmd_calibrate(args) -> int:
    import torch

    from occplan.costmap.calibration import save_calibration
    from occplan.eval.forecast_eval import fit_calibration
    from worldmodel import SamplingConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        ks = tuple(int(v) for v in args.samples.split(","))
    except ValueError:
        raise UsageError(f"calibrate: --samples must be comma-separated ints, got "
                         f"{args.samples!r}") from None
    sampling = SamplingConfig(num_samples=max(max(ks), 1), temperature=args.temperature,
                              top_k=args.top_k, seed=args.seed, include_argmax=True)
    calib = fit_calibration(args.data_root, infos_path(args), args.checkpoint, ks, sampling,
                            args.protocol, args.max_samples, args.every, args.device,
                            max_levels=args.max_levels)  # fmt: skip
    path = save_calibration(calib, args.out)
    for m in calib.maps:
        print(f"K = {m.num_samples}: {len(m.levels)} levels {min(m.levels):.3f} .. "
              f"{max(m.levels):.3f} over {m.cells} cells")  # fmt: skip
    print(f"wrote {path}")
    return 0


def cmd_eval_merge(args) -> int:
    from occplan.eval.merge import merge_results

    results = merge_results(args.results, args.out)
    if args.plots:
        from occplan.viz.plots import write_eval_plots

        write_eval_plots(results, Path(args.out) / "plots")
    print(f"{results.metadata['samples']} windows from {len(args.results)} evaluations")
    print_summary(results)
    print(f"wrote {Path(args.out) / 'metrics.json'}, table.md, sources.json")
    return 0


def cmd_eval_compare(args) -> int:
    from occplan.eval.compare import compare_markdown, compare_runs

    result = compare_runs(args.base, args.candidate, args.out)
    print(compare_markdown(result))
    print(f"wrote {Path(args.out) / 'compare.json'}, compare.md")
    return 0


def print_summary(results) -> None:
    """The compact summary (the mean over 1/2/3 s of each column), its legend, then the
    paired changes against the learned plan; table.md has every column."""
    from occplan.metrics.paired import paired_markdown

    print(results.to_markdown(SUMMARY_FAMILIES, horizons=("avg",)))
    print(SUMMARY_LEGEND)
    paired = paired_markdown(results.metadata.get("paired_vs_learned") or {})
    if paired:
        print("\n" + paired)


SUMMARY_FAMILIES = (
    "plan.l2_at_t", "plan.col_box_at_t", "quality.col_footprint_at_t",
    "quality.feasible_rate", "solve.fallback_rate", "solve.time_median_ms",
)
SUMMARY_LEGEND = (
    "avg: mean of the values at 1, 2 and 3 s. Rows: learned = the world model's plan; "
    "<controller>/<source> = the MPC on that occupancy; cv = constant velocity (the "
    "displacement into the current frame repeated, in the current frame: it lags on "
    "curves); gt = the logged trajectory. Every column: table.md.")
