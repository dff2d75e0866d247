"""Offline planning evaluation: learned vs optimized plans over a split, streamed.

For every sample of a :class:`occplan.data.dataset.WindowDataset` the world
model forecasts once; each occupancy source (``forecast`` / ``gt`` / ``copy``)
gives cost maps; the learned plan and every MPC back end's plan on those maps
become rows, beside two baselines: ``cv`` (constant velocity: the displacement
into the current frame repeated) and ``gt`` (the GT trajectory: 0 L2; its
collision rate shows the metric's own noise). Row names: ``learned`` (with the
command given, the learned plan does not depend on the source; withheld, the
mode is chosen on each source's maps: ``learned/<source>``),
``<controller>/<source>``, ``cv``, ``gt``.

Samples are processed in shards (``--workers K`` processes on one machine, or
the ranks of a ``torchrun`` launch); each sample's record is written
atomically to ``records/``; every shard scores its records into metric
accumulators that are merged at the end, so the result does not depend on how
the split was sharded. A run that is interrupted continues where it stopped:
records on disk are re-scored, never recomputed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.config import to_dict
from occplan.errors import DataError
from occplan.eval.records import (
    RowRecord,
    SampleRecord,
    finite_or_none,
    read_record,
    write_per_sample,
    write_record,
)
from occplan.eval.scoring import (
    RowScorer,
    merge_scorers,
    sample_groups,
    summarize,
    table_markdown,
)
from occplan.fingerprint import fingerprint, guard_on_rank_zero, guard_output_dir
from occplan.geometry import protocol_trajectory_rule
from occplan.planner import (
    LEARNED,
    OCCUPANCY_SOURCES,
    Planner,
    PlannerConfig,
    PlanResult,
    constant_velocity_lidar,
    default_mpc_config,
    default_planner_config,
    make_controller,
)
from worldmodel.checkpoint import resolve_checkpoint

MPC_BACKENDS: tuple[str, ...] = ("osqp", "casadi")
ROW_CONTROLLERS: tuple[str, ...] = ("learned", *MPC_BACKENDS)
BASELINES: tuple[str, ...] = ("cv", "gt")


@dataclass(frozen=True)
class EvalSettings:
    """One evaluation: what to read, which rows to produce."""

    data_root: str
    """Directory holding ``gts/<scene>/<token>/labels.npz``."""
    infos: str
    """Info pickle path."""
    checkpoint: str = "occworld-tiny-synth"
    """World-model checkpoint: a shipped name or a path."""
    protocol: str = "clean"
    """'clean' (past-only inputs, default) or 'occworld' (the reference's windows)."""
    controllers: tuple[str, ...] = ROW_CONTROLLERS
    """Rows: 'learned' and/or MPC back ends 'osqp', 'casadi'."""
    occupancy: tuple[str, ...] = OCCUPANCY_SOURCES
    """Cost-map sources: 'forecast', 'gt', 'copy'."""
    use_command: bool = True
    """Give the planner the driving command (route); False: modes are chosen by cost."""
    max_samples: int | None = None
    """Evaluate the first N windows only (None: all)."""
    mpc_overrides: dict = field(default_factory=dict)
    """Overrides of the planner's :func:`occplan.planner.default_mpc_config` (nested dicts),
    e.g. from ablations or ``--mpc-config``."""
    planner_overrides: dict = field(default_factory=dict)
    """Overrides of :class:`occplan.planner.PlannerConfig` fields."""

    def __post_init__(self):
        if self.protocol not in ("clean", "occworld"):
            raise DataError(f"protocol: {self.protocol!r} is not 'clean' or 'occworld'")
        bad = [c for c in self.controllers if c not in ROW_CONTROLLERS]
        if bad or not self.controllers:
            raise DataError(f"controllers: {bad or 'none given'}; choose from {ROW_CONTROLLERS}")
        bad = [o for o in self.occupancy if o not in OCCUPANCY_SOURCES]
        if bad or not self.occupancy:
            raise DataError(f"occupancy: {bad or 'none given'}; choose from {OCCUPANCY_SOURCES}")
        if self.max_samples is not None and self.max_samples < 1:
            raise DataError(f"max_samples: expected >= 1, got {self.max_samples}")

    def row_names(self) -> list[str]:
        rows = []
        if "learned" in self.controllers:
            rows += ["learned"] if self.use_command else [f"learned/{o}" for o in self.occupancy]
        rows += [f"{c}/{o}" for c in self.controllers if c in MPC_BACKENDS for o in self.occupancy]
        return rows + list(BASELINES)


def settings_from_dict(data: dict, where: str) -> EvalSettings:
    """:class:`EvalSettings` from its JSON form (``settings.json``, or the ``settings`` of a
    ``metrics.json``'s metadata); ``where`` names the file in the errors."""
    if not isinstance(data, dict):
        raise DataError(f"{where}: the evaluation settings are missing: not written by "
                        "'occplan eval'")
    unknown = sorted(set(data) - {f.name for f in dataclasses.fields(EvalSettings)})
    if unknown:
        raise DataError(f"{where}: unknown evaluation settings {unknown}")
    values = dict(data)
    for key in ("controllers", "occupancy"):
        if key in values:
            values[key] = tuple(values[key])
    try:
        return EvalSettings(**values)
    except TypeError as err:
        raise DataError(f"{where}: evaluation settings: {err}") from None


def configs_of(settings: EvalSettings):
    """(PlannerConfig, MPCConfig) of an evaluation: the planner's defaults
    (``configs/planner.yaml``, whose MPC is bounded by iterations only, so a table does not
    change with the machine's load), the protocol's trajectory rule, then the settings'
    overrides (ConfigError naming the bad key)."""
    from controllers import MPCConfig
    from occplan.config import from_dict

    rule = {"trajectory_rule": protocol_trajectory_rule(settings.protocol)}  # overridable
    pcfg = _merge(to_dict(default_planner_config()) | rule, settings.planner_overrides)
    mcfg = _merge(to_dict(default_mpc_config()), settings.mpc_overrides)
    return from_dict(PlannerConfig, pcfg, "planner"), from_dict(MPCConfig, mcfg, "mpc")


class SampleEvaluator:
    """Builds the planner of one evaluation once and turns samples into records: plan
    (:meth:`occplan.planner.Planner.plan_sample_sources`), then one row per plan."""

    def __init__(self, settings: EvalSettings, device: str = "cpu"):
        from worldmodel import Forecaster, load_checkpoint

        self.settings = settings
        model, _, _ = load_checkpoint(resolve_checkpoint(settings.checkpoint), map_location=device)
        pcfg, mcfg = configs_of(settings)
        self.planner = Planner(Forecaster(model.to(device)), None, pcfg)
        self.controllers = tuple(make_controller(c, mcfg) for c in settings.controllers
                                 if c in MPC_BACKENDS)  # fmt: skip

    def plan(self, sample) -> dict[str, dict[str, PlanResult]]:
        """The plans of one window, ``plans[source][controller]`` (``"none"``: learned)."""
        s = self.settings
        return self.planner.plan_sample_sources(sample, s.occupancy, s.use_command,
                                                self.controllers)  # fmt: skip

    def __call__(self, index: int, sample) -> SampleRecord:
        t0 = time.perf_counter()
        plans = self.plan(sample)
        rows = rows_of_plans(self.settings, plans) | baseline_rows(sample)
        results = [r for by_name in plans.values() for r in by_name.values()]
        timings = {
            "forecast": results[0].timings["forecast"],
            "costmaps": sum(by_name[LEARNED].timings["costmaps"]
                            + by_name[LEARNED].timings["mode_selection"]
                            for by_name in plans.values()),
            "mpc": sum(r.timings.get("mpc", 0.0) for r in results),
            "total": time.perf_counter() - t0,
        }  # fmt: skip
        return SampleRecord(index, sample.scene, sample.token, rows, timings)


def baseline_rows(sample) -> dict[str, RowRecord]:
    """The ``cv`` and ``gt`` rows of a window: constant velocity (docs/metrics.md) and the
    logged future (0 where unlogged)."""
    return {"cv": RowRecord(constant_velocity_lidar(sample.history_disp)),
            "gt": RowRecord(np.where(np.asarray(sample.gt_traj_mask)[:, None] > 0,
                                     sample.gt_traj, 0.0))}  # fmt: skip


def rows_of_plans(settings: EvalSettings, plans: dict[str, dict[str, PlanResult]]
                  ) -> dict[str, RowRecord]:  # fmt: skip
    """The planner rows of one window (``EvalSettings.row_names`` without the baselines)."""
    rows: dict[str, RowRecord] = {}
    if "learned" in settings.controllers and settings.use_command:
        first = next(iter(plans.values()))[LEARNED]
        rows["learned"] = RowRecord(first.learned_lidar, selected_mode=first.selected_mode)
    for src, by_name in plans.items():
        if "learned" in settings.controllers and not settings.use_command:
            r = by_name[LEARNED]
            rows[f"learned/{src}"] = RowRecord(r.learned_lidar, selected_mode=r.selected_mode)
        for name, r in by_name.items():
            if name == LEARNED:
                continue
            res = r.mpc
            rows[f"{name}/{src}"] = RowRecord(
                r.optimized_lidar, heading_ego=r.optimized_poses_ego[:, 2], status=str(res.status),
                solve_time=finite_or_none(res.solve_time),
                slack_max=finite_or_none(res.slack_max), fallback=res.fallback,
                iterations=int(res.iterations), limit_hit=_limit_hit(res),
                selected_mode=r.selected_mode, reference=r.reference,
            )  # fmt: skip
    return rows


def _limit_hit(res) -> bool:
    return (not res.success) or res.fallback is not None or "limit" in str(res.status).lower()


def _merge(base: dict, overrides: dict) -> dict:
    out = dict(base)
    for k, v in overrides.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# --- shards ---------------------------------------------------------------------------


def open_dataset(settings: EvalSettings, load_future_occ: bool = True):
    from occplan.data.dataset import WindowDataset

    return WindowDataset(settings.data_root, settings.infos, protocol=settings.protocol,
                         load_future_occ=load_future_occ)  # fmt: skip


def selected_indices(settings: EvalSettings, dataset_len: int) -> list[int]:
    n = dataset_len if settings.max_samples is None else min(settings.max_samples, dataset_len)
    return list(range(n))


def shard_indices(indices: list[int], shard: int, num_shards: int) -> list[int]:
    """Shard ``shard`` of ``num_shards``: a contiguous block of ``indices``, so each worker
    walks its windows in scene order and the Forecaster's frame-code cache encodes one new
    frame per window (every n-th window would share only 5 - n frames with the previous)."""
    n = len(indices)
    return indices[shard * n // num_shards:(shard + 1) * n // num_shards]


def run_shard(settings: EvalSettings, results_dir: str, shard: int, num_shards: int,
              device: str = "cpu", progress: bool = True, threads: int | None = None
              ) -> RowScorerSet:  # fmt: skip
    """Evaluate the samples of :func:`shard_indices`: compute missing records, score all."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    results_dir = Path(results_dir)
    dataset = open_dataset(settings)
    indices = shard_indices(selected_indices(settings, len(dataset)), shard, num_shards)
    scorers = RowScorerSet(settings.row_names(), dataset.scene_kinds)
    evaluator = None
    bar = _progress(len(indices), f"eval shard {shard}/{num_shards}" if num_shards > 1 else "eval",
                    progress)  # fmt: skip
    for i in indices:
        sample = dataset[i]
        record = read_record(results_dir, i)
        if record is None:
            if evaluator is None:
                evaluator = SampleEvaluator(settings, device)
            record = evaluator(i, sample)
            write_record(results_dir, record)
        scorers.add(sample, record)
        bar.update(1)
    bar.close()
    return scorers


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="sample", disable=not enabled, dynamic_ncols=True)


class RowScorerSet:
    """One :class:`RowScorer` per row; picklable and mergeable across shards.

    ``scene_kinds`` ({scene: scenario kind}, the dataset's ``scene_kinds``) adds the
    per-kind L2 breakdown (:func:`occplan.eval.scoring.sample_groups`)."""

    def __init__(self, rows: list[str], scene_kinds: dict[str, str] | None = None):
        self.rows = {name: RowScorer(name) for name in rows}
        self.scene_kinds = dict(scene_kinds or {})
        self.samples = 0
        self.stage_times: dict[str, list[float]] = {}  # [s] per window: forecast, total

    def add(self, sample, record: SampleRecord) -> None:
        missing = set(self.rows) - set(record.rows)
        if missing:
            raise DataError(f"record {record.index} ({record.token}) lacks rows {sorted(missing)}: "
                            "it was written by an evaluation with other settings; use another "
                            "--out or delete its records/")  # fmt: skip
        gt_maps = RowScorer.gt_maps(sample)
        groups = sample_groups(sample, self.scene_kinds)
        for name, scorer in self.rows.items():
            scorer.add(sample, record.rows[name], gt_maps, groups)
        self.samples += 1
        for stage in ("forecast", "total"):
            if stage in record.timings:
                self.stage_times.setdefault(stage, []).append(float(record.timings[stage]))

    def merge(self, other: RowScorerSet) -> RowScorerSet:
        for name, scorer in self.rows.items():
            merge_scorers(scorer, other.rows[name])
        self.scene_kinds |= other.scene_kinds
        self.samples += other.samples
        for stage, times in getattr(other, "stage_times", {}).items():
            self.stage_times.setdefault(stage, []).extend(times)
        return self

    def timing_summary(self) -> dict[str, float]:
        """[s] median per window of the forecast stage and of the whole window (every
        source and controller), from the records (what the rows cost in time)."""
        return {f"{stage}_median_s": float(np.median(times))
                for stage, times in getattr(self, "stage_times", {}).items() if times}


def evaluate(settings: EvalSettings, results_dir: str | os.PathLike, workers: int = 1,
             device: str = "cpu", progress: bool = True, force: bool = False):  # fmt: skip
    """Run (or resume) an evaluation; write metrics.json, table.md, per_sample.jsonl.

    ``results_dir`` must be new, empty, or a results folder of the same settings, data and
    checkpoint (its ``fingerprint.json``, :func:`guard_results_dir`); ``force`` discards a
    mismatching one, or writes into a foreign non-empty folder.

    Under ``torchrun`` (WORLD_SIZE > 1 in the environment) each rank evaluates its
    shard and rank 0 merges and writes; ``workers`` > 1 runs that many local
    processes instead. Returns the :class:`occplan.metrics.results.EvalResults`.
    """
    results_dir = Path(results_dir)
    preflight(settings)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        return _evaluate_distributed(settings, results_dir, device, progress, force)
    guard_results_dir(settings, results_dir, force)
    if workers > 1:
        import torch.multiprocessing as mp

        ctx = mp.get_context("spawn")
        threads = max(1, (os.cpu_count() or 1) // workers)
        with ctx.Pool(workers) as pool:
            parts = pool.starmap(
                run_shard,
                [(settings, str(results_dir), w, workers, device, False, threads)
                 for w in range(workers)],
            )  # fmt: skip
            pool.close()  # let the workers exit: terminate() (the with's exit) leaks semaphores
            pool.join()
        scorers = parts[0]
        for p in parts[1:]:
            scorers.merge(p)
    else:
        scorers = run_shard(settings, str(results_dir), 0, 1, device, progress)
    return _finish(settings, results_dir, scorers)


def preflight(settings: EvalSettings) -> None:
    """Fail fast, before any work or output: planner / MPC overrides, checkpoint, info
    pickle, data grid vs model grid."""
    from worldmodel.checkpoint import read_checkpoint

    configs_of(settings)

    _, config, _ = read_checkpoint(resolve_checkpoint(settings.checkpoint))
    dataset = open_dataset(settings, load_future_occ=False)
    grid = tuple(np.asarray(dataset[0].history_occ).shape[1:])
    model_grid = tuple(config.tokenizer.grid_shape)
    if grid != model_grid:
        raise DataError(f"{settings.data_root}: occupancy grid {grid} does not match the "
                        f"checkpoint's grid {model_grid} ({settings.checkpoint})")  # fmt: skip


def _evaluate_distributed(settings, results_dir, device, progress, force=False):
    import torch.distributed as dist

    backend = "nccl" if device.startswith("cuda") else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend)
    rank, world = dist.get_rank(), dist.get_world_size()
    guard_on_rank_zero(lambda: guard_results_dir(settings, results_dir, force))
    scorers = run_shard(settings, str(results_dir), rank, world, device, progress and rank == 0)
    gathered = [None] * world if rank == 0 else None
    dist.gather_object(scorers, gathered, dst=0)
    result = None
    if rank == 0:
        merged = gathered[0]
        for p in gathered[1:]:
            merged.merge(p)
        result = _finish(settings, results_dir, merged)
    dist.barrier()
    return result


def _finish(settings: EvalSettings, results_dir: Path, scorers: RowScorerSet):
    results = summarize(scorers, settings)
    results.metadata["timings"] = scorers.timing_summary()
    results.to_json(results_dir / "metrics.json")
    atomic_write_text(results_dir / "table.md", table_markdown(results))
    n = len(selected_indices(settings, len(open_dataset(settings, load_future_occ=False))))
    write_per_sample(results_dir, list(range(n)))
    return results


RESULTS_FILES = ("records", "per_sample.jsonl", "metrics.json", "table.md", "settings.json",
                 "plots")
"""What an evaluation writes into its results folder (``--force`` removes these only)."""


def guard_results_dir(settings: EvalSettings, results_dir: Path, force: bool = False) -> None:
    """Refuse a results folder that holds anything but this evaluation: its fingerprint
    (settings but ``max_samples``, SHA-256 of the info pickle, the labels digest, SHA-256 of
    the checkpoint, the resolved planner and MPC configs of :func:`configs_of`, which the
    settings' overrides alone do not fix; :mod:`occplan.fingerprint`) must match
    ``fingerprint.json`` there."""
    pcfg, mcfg = configs_of(settings)
    current = dataclasses.asdict(settings)
    current.pop("max_samples")  # resuming with more samples is fine
    fp = fingerprint(current, settings.infos, settings.data_root,
                     [resolve_checkpoint(settings.checkpoint)],
                     configs={"planner": to_dict(pcfg), "mpc": to_dict(mcfg)})
    guard_output_dir(results_dir, fp, "results folder", RESULTS_FILES, force)
    _check_settings_file(results_dir, settings)


def _check_settings_file(results_dir: Path, settings: EvalSettings) -> None:
    """Records of another configuration must not be mixed in: keep settings.json beside them."""
    path = results_dir / "settings.json"
    current = dataclasses.asdict(settings)
    current.pop("max_samples")  # resuming with more samples is fine
    if path.is_file():
        stored = json.loads(path.read_text())
        stored.pop("max_samples", None)
        if json.loads(json.dumps(current)) != stored:
            raise DataError(f"{path}: this results directory holds an evaluation with other "
                            "settings; use another --out (or delete the directory)")  # fmt: skip
    else:
        atomic_write_text(path, json.dumps(current, indent=2))
