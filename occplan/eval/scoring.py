"""Score evaluation records: the published metrics plus occplan's quality metrics per row.

A :class:`RowScorer` holds, for one row, the streaming accumulators of
:mod:`occplan.metrics.planning` (published L2 / box collision) and
:mod:`occplan.metrics.quality` (footprint collision and off-road against the GT
future occupancy warped into the current frame, feasibility, comfort,
progress), plus the solver outcomes of MPC rows. Scorers of disjoint shards
merge exactly.
"""

from __future__ import annotations

import numpy as np

from occplan.costmap import CostMapConfig, build_costmaps
from occplan.eval.records import RowRecord
from occplan.machine import describe_machine
from occplan.metrics.collision_detail import CollisionDetailAccumulator
from occplan.metrics.paired import SampleScore, paired_markdown, paired_vs_reference
from occplan.metrics.planning import PlanningMetricAccumulator
from occplan.metrics.quality import QualityAccumulator
from occplan.metrics.results import AVG, EvalResults, at_t, markdown_table
from occplan.planner import plan_beyond_grid
from occplan.proposals import CANDIDATE_FAMILIES, candidate_family

GT_MAP_CONFIG = CostMapConfig()
"""GT obstacle / drivable masks for the quality metrics: the default class grouping."""
GRID_EXTENT = (*GT_MAP_CONFIG.x_range, *GT_MAP_CONFIG.y_range)
"""[m] the planner's observed area (planning frame): a plan beyond it is counted in
``plan.beyond_grid_rate``."""


class RowScorer:
    def __init__(self, name: str):
        self.name = name
        self.planning = PlanningMetricAccumulator()
        self.quality = QualityAccumulator()
        self.detail = CollisionDetailAccumulator()  # at-fault collision, raster-edge share
        self.scores: list[SampleScore] = []  # per scored window, for occplan.metrics.paired
        self.solve_times: list[float] = []
        self.limit_hits = 0
        self.slack_positive = 0
        self.fallbacks = 0
        self.solves = 0
        self.beyond_grid = 0  # plans whose ego box leaves the planner's grid
        self.plans = 0
        self.references: dict[str, int] = {}  # candidate family -> MPC solves it won

    @staticmethod
    def gt_maps(sample):
        """GT future obstacle / drivable masks in the current ego frame (6 steps)."""
        if sample.future_occ is None:
            return None
        times = 0.5 * np.arange(1, len(sample.future_occ) + 1)
        return build_costmaps(np.asarray(sample.future_occ), np.asarray(sample.future_poses),
                              GT_MAP_CONFIG, times)  # fmt: skip

    def add(self, sample, row: RowRecord, gt_maps) -> None:
        published = self.planning.add_sample(row.traj_lidar, sample)
        if published.scored:
            self.scores.append(SampleScore(
                sample.scene, sample.token, at_t(published.l2)[AVG],
                at_t(100.0 * published.collision.astype(float))[AVG]))
        quality = self.quality.add_sample(row.traj_lidar, sample, gt_maps,
                                          heading_ego=row.heading_ego)
        offroad = None if gt_maps is None else \
            np.nan_to_num(quality.offroad_share) > self.quality.config.offroad_threshold
        self.detail.add_sample(row.traj_lidar, sample, published, offroad)
        self.plans += 1
        self.beyond_grid += int(plan_beyond_grid(row.traj_lidar, GRID_EXTENT))
        if row.reference is not None:
            family = candidate_family(row.reference) if row.reference != "given" else "given"
            self.references[family] = self.references.get(family, 0) + 1
        if row.solve_time is not None:
            self.solves += 1
            self.solve_times.append(row.solve_time)
            self.limit_hits += int(row.limit_hit)
            self.slack_positive += int((row.slack_max or 0.0) > 1e-6)
            self.fallbacks += int(row.fallback is not None)

    def summary(self) -> dict[str, float]:
        out = self.planning.summary() | self.quality.summary() | self.detail.summary()
        if self.plans:
            out["plan.beyond_grid_rate"] = 100.0 * self.beyond_grid / self.plans
        if self.solves:
            times = 1000.0 * np.asarray(self.solve_times)
            out["solve.time_median_ms"] = float(np.median(times))
            out["solve.time_p95_ms"] = float(np.percentile(times, 95))
            out["solve.limit_or_fail_rate"] = 100.0 * self.limit_hits / self.solves
            out["solve.slack_rate"] = 100.0 * self.slack_positive / self.solves
            out["solve.fallback_rate"] = 100.0 * self.fallbacks / self.solves
        return out

    def counts(self) -> dict[str, int]:
        return (self.planning.counts() | self.quality.counts() | self.detail.counts()
                | {"solve.count": self.solves})


def merge_scorers(a: RowScorer, b: RowScorer) -> RowScorer:
    a.planning.merge(b.planning)
    a.quality.merge(b.quality)
    a.detail.merge(b.detail)
    a.scores += b.scores
    a.solve_times += b.solve_times
    a.limit_hits += b.limit_hits
    a.slack_positive += b.slack_positive
    a.fallbacks += b.fallbacks
    a.solves += b.solves
    a.beyond_grid += b.beyond_grid
    a.plans += b.plans
    for family, n in b.references.items():
        a.references[family] = a.references.get(family, 0) + n
    return a


def split_row_name(name: str) -> tuple[str, str]:
    """'osqp/forecast' -> ('osqp', 'forecast'); 'learned' / 'cv' / 'gt' -> (name, '-')."""
    controller, _, source = name.partition("/")
    return controller, source or "-"


def summarize(scorers, settings=None, metadata: dict | None = None) -> EvalResults:
    """EvalResults of merged scorers, rows in the scorers' order, with metadata: the
    evaluation ``settings`` (an ``EvalSettings``) or, for plans scored from a file, any
    ``metadata``."""
    import dataclasses

    meta = {} if settings is None else {"settings": dataclasses.asdict(settings)}
    meta |= (metadata or {}) | {"samples": scorers.samples}
    if settings is not None:
        meta["command"] = "given" if settings.use_command else "withheld (mode chosen by cost)"
    results = EvalResults(metadata=meta | {"machine": describe_machine()})
    for name, scorer in scorers.rows.items():
        controller, source = split_row_name(name)
        results.add_row(controller, source, scorer.summary(), scorer.counts())
    paired = paired_vs_reference({name: s.scores for name, s in scorers.rows.items()})
    if paired:
        results.metadata["paired_vs_learned"] = paired
    won = {name: dict(s.references) for name, s in scorers.rows.items() if s.references}
    if won:
        results.metadata["reference_candidates"] = won
    return results


def table_markdown(results: EvalResults, families=None) -> str:
    """table.md: the metric table (``families`` as in ``EvalResults.to_markdown``), then
    the paired changes against the learned plan."""
    paired = paired_markdown(results.metadata.get("paired_vs_learned") or {})
    won = reference_markdown(results.metadata.get("reference_candidates") or {})
    return (results.to_markdown(families) + "\n" + (f"\n{paired}\n" if paired else "")
            + (f"\n{won}\n" if won else ""))  # fmt: skip


def reference_markdown(won: dict[str, dict[str, int]]) -> str:
    """Which candidate each MPC row refined, how often (% of its solves): the
    ``reference_candidates`` of metrics.json (``PlannerConfig.reference``)."""
    if not won or all(set(c) == {"learned"} for c in won.values()):
        return ""
    families = [f for f in (*CANDIDATE_FAMILIES, "given") if any(f in c for c in won.values())]
    body = []
    for row, counts in won.items():
        total = sum(counts.values())
        body.append([row, *(f"{100.0 * counts.get(f, 0) / total:.1f}" for f in families),
                     str(total)])  # fmt: skip
    return ("MPC reference: the candidate each row refined (% of its solves)\n\n"
            + markdown_table(["row", *families, "solves"], body))
