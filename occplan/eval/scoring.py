"""Score evaluation records: the published metrics plus occplan's quality metrics per row.

A :class:`RowScorer` holds, for one row, the streaming accumulators of
:mod:`occplan.metrics.planning` (published L2 / box collision) and
:mod:`occplan.metrics.quality` (footprint collision and off-road against the GT
future occupancy warped into the current frame, feasibility, comfort,
progress), plus the solver outcomes of MPC rows. Scorers of disjoint shards
merge exactly.

Each row also breaks its L2 at t and its published box collision at t down by group
(:func:`sample_groups`): the window's driving command (``command.right`` /
``command.left`` / ``command.straight``, from the sample's one-hot command) and, where the
info pickle records it (synthetic data), the scene's scenario kind (``kind.highway``,
...). The keys are ``breakdown.<group>.plan.l2_at_t.<horizon>`` [m] and
``breakdown.<group>.plan.col_box_at_t.<horizon>`` [%] with the group's scored windows in
``breakdown.<group>.plan.num_samples``; real data has no kind, so only the command groups
and the row's own (all-window) value exist there.
"""

from __future__ import annotations

import numpy as np

from occplan.constants import COMMAND_NAMES
from occplan.costmap import CostMapConfig, build_costmaps
from occplan.eval.records import RowRecord
from occplan.machine import describe_machine
from occplan.metrics.collision_detail import CollisionDetailAccumulator
from occplan.metrics.paired import SampleScore, paired_markdown, paired_vs_reference
from occplan.metrics.planning import PlanningMetricAccumulator
from occplan.metrics.quality import QualityAccumulator
from occplan.metrics.results import (
    AVG,
    HORIZON_KEYS,
    EvalResults,
    at_t,
    format_cell,
    markdown_table,
)
from occplan.planner import plan_beyond_grid
from occplan.proposals import CANDIDATE_FAMILIES, candidate_family

GT_MAP_CONFIG = CostMapConfig()
"""GT obstacle / drivable masks for the quality metrics: the default class grouping."""
GRID_EXTENT = (*GT_MAP_CONFIG.x_range, *GT_MAP_CONFIG.y_range)
"""[m] the current frame's observed area, the +-40 m grid (planning frame): a plan beyond it
is counted in ``plan.beyond_grid_rate`` (cost maps that reach further ahead, an option,
hold only the future frames' occupancy there)."""


BREAKDOWN = "breakdown"
"""Key prefix of the per-group metrics (module docstring)."""
BREAKDOWN_L2 = "plan.l2_at_t"
"""The metric families broken down by group: L2 [m] and published box collision [%]."""
BREAKDOWN_COL = "plan.col_box_at_t"


def sample_groups(sample, scene_kinds: dict[str, str]) -> tuple[str, ...]:
    """The breakdown groups of one window: ``command.<name>`` of its one-hot command
    [right, left, straight] and, when ``scene_kinds`` names its scene, ``kind.<kind>``."""
    groups = [f"command.{COMMAND_NAMES[int(np.argmax(sample.command))]}"]
    kind = scene_kinds.get(sample.scene)
    if kind is not None:
        groups.append(f"kind.{kind}")
    return tuple(groups)


def breakdown_key(group: str, horizon: str = AVG, family: str = BREAKDOWN_L2) -> str:
    """Flat key of a group's L2 at t (``family`` :data:`BREAKDOWN_COL`: box collision at
    t), e.g. ``breakdown.command.left.plan.l2_at_t.avg``."""
    return f"{BREAKDOWN}.{group}.{family}.{horizon}"


def breakdown_count_key(group: str) -> str:
    """Flat count key of a group's scored windows."""
    return f"{BREAKDOWN}.{group}.plan.num_samples"


class RowScorer:
    def __init__(self, name: str):
        self.name = name
        self.group_l2: dict[str, np.ndarray] = {}  # group -> (6,) summed L2 [m] per step
        self.group_col: dict[str, np.ndarray] = {}  # group -> (6,) colliding windows per step
        self.group_count: dict[str, int] = {}  # group -> scored windows
        self.planning = PlanningMetricAccumulator()
        self.quality = QualityAccumulator()
        self.detail = CollisionDetailAccumulator()  # at-fault collision, raster-edge share
        self.scores: list[SampleScore] = []  # per scored window, for occplan.metrics.paired
        self.solve_times: list[float] = []
        self.limit_hits = 0
        self.slack_positive = 0
        self.fallbacks = 0
        self.solves = 0
        self.beyond_grid = 0  # plans whose ego box leaves the current frame's grid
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

    def add(self, sample, row: RowRecord, gt_maps, groups: tuple[str, ...] = ()) -> None:
        """Score one window's plan; ``groups`` (:func:`sample_groups`) get its L2 too."""
        published = self.planning.add_sample(row.traj_lidar, sample)
        if published.scored:
            self.scores.append(SampleScore(
                sample.scene, sample.token, at_t(published.l2)[AVG],
                at_t(100.0 * published.collision.astype(float))[AVG]))
            for g in groups:
                l2 = np.asarray(published.l2, dtype=np.float64)
                self.group_l2[g] = self.group_l2.get(g, 0.0) + l2
                self.group_col[g] = self.group_col.get(g, 0.0) + np.asarray(
                    published.collision, dtype=np.float64)
                self.group_count[g] = self.group_count.get(g, 0) + 1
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
        for g, total in sorted(self.group_l2.items()):
            per_step = at_t(total / self.group_count[g])
            out |= {breakdown_key(g, h): per_step[h] for h in HORIZON_KEYS}
            col = at_t(100.0 * self.group_col[g] / self.group_count[g])
            out |= {breakdown_key(g, h, BREAKDOWN_COL): col[h] for h in HORIZON_KEYS}
        return out

    def counts(self) -> dict[str, int]:
        groups = {breakdown_count_key(g): n for g, n in sorted(self.group_count.items())}
        return (self.planning.counts() | self.quality.counts() | self.detail.counts()
                | {"solve.count": self.solves} | groups)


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
    for g, total in b.group_l2.items():
        a.group_l2[g] = a.group_l2.get(g, 0.0) + total
        a.group_col[g] = a.group_col.get(g, 0.0) + b.group_col[g]
        a.group_count[g] = a.group_count.get(g, 0) + b.group_count[g]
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
    the paired changes against the learned plan, then L2 and box collision at t avg per
    command and kind."""
    paired = paired_markdown(results.metadata.get("paired_vs_learned") or {})
    won = reference_markdown(results.metadata.get("reference_candidates") or {})
    breakdown = breakdown_markdown(results)
    return (results.to_markdown(families) + "\n" + (f"\n{paired}\n" if paired else "")
            + (f"\n{won}\n" if won else "") + (f"\n{breakdown}" if breakdown else ""))  # fmt: skip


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


def breakdown_groups(results: EvalResults) -> list[str]:
    """The groups any row of ``results`` breaks its L2 down by: commands in
    [right, left, straight] order, then kinds in the generator's order (others by name)."""
    from occplan.data.synthetic.config import SCENARIO_KINDS

    head, tail = f"{BREAKDOWN}.", f".{BREAKDOWN_L2}.{AVG}"
    present = {k[len(head):-len(tail)] for r in results.rows for k in r.metrics
               if k.startswith(head) and k.endswith(tail)}  # fmt: skip
    order = [f"command.{c}" for c in COMMAND_NAMES] + [f"kind.{k}" for k in SCENARIO_KINDS]
    return [g for g in order if g in present] + sorted(present - set(order))


def breakdown_markdown(results: EvalResults, digits: int = 2) -> str:
    """L2 at t avg (m), then published box collision at t avg (%), of every row per
    command and scenario kind (windows per group in the header); empty when no row has a
    breakdown."""
    groups = breakdown_groups(results)
    if not groups:
        return ""

    def count(g: str) -> str:
        ns = {r.counts.get(breakdown_count_key(g)) for r in results.rows} - {None}
        return str(ns.pop()) if len(ns) == 1 else "/".join(str(n) for n in sorted(ns))

    header = ["Controller", "Occupancy", "all"] + [
        f"{g.partition('.')[2]} (n={count(g)})" for g in groups]
    tables = []
    for family, what in ((BREAKDOWN_L2, "L2 at t avg (m)"),
                         (BREAKDOWN_COL, "Col. box at t avg (%)")):  # fmt: skip
        body = [[r.controller, r.occupancy_source,
                 format_cell(r.metrics.get(f"{family}.{AVG}"), digits)]
                + [format_cell(r.metrics.get(breakdown_key(g, AVG, family)), digits)
                   for g in groups]
                for r in results.rows]  # fmt: skip
        tables.append(f"{what} per command (the window's driving command) and per scenario "
                      f"kind (synthetic data):\n\n" + markdown_table(header, body, labels=2))
    return "\n\n".join(tables)
