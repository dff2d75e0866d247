"""What the published box collision does not say about an open-loop plan: whose fault a
contact is, and whether it is an artefact of the metric's raster edge.

Both are reported beside the published ``plan.col_box_*`` columns, which stay unchanged
(``docs/metrics.md``, "At-fault box collision and raster-edge clipping").

* **At-fault box collision** (``quality.col_at_fault_*``): the closed-loop at-fault rule
  (:func:`occplan.metrics.at_fault.is_at_fault`) applied at every future step of the plan to
  the GT agent boxes of that step (the published metric's agents: valid vehicles and humans
  whose future mask is 1, placed by their logged future), all in the current LIDAR frame
  (x right, y forward) [m]. The ego is an oriented 4.084 x 1.85 m box centred 0.5 m ahead of
  the waypoint (the published offset) along its heading; heading and speed come from the
  plan's waypoint differences (the step into the waypoint, 0.5 s), the heading held while the
  step is shorter than ``MIN_STEP_M`` (a plan that stops keeps its last direction). An
  agent's speed is its logged displacement into that step along its heading, over 0.5 s.
  "Changing lanes" has no lane polygons to go by in open-loop logs: the ego counts as
  changing lanes while its waypoint is more than (3.5 m - ego width) / 2 from the logged ego
  path (origin + GT waypoints), i.e. while it reaches into the lane next to the one the
  logged driver drove (:func:`occplan.metrics.at_fault.off_corridor`); "off the drivable
  area" is the quality metric's off-road step where given. A contact is judged at its first
  step and keeps that verdict while it lasts (nuPlan classifies a collision once, at its
  onset: a logged follower that drives through the ego's planned position stays the
  follower's fault). A step is an at-fault collision if any contact at it is; as in the
  published metric, steps where the GT trajectory's own box touches an agent (label noise:
  the logged ego did not crash) add 0 and stay in the denominator, and samples with an
  incomplete GT trajectory are not scored.
* **Raster-edge share** (``plan.col_box_edge_share_*``): among the steps the published
  metric counts as colliding, the share at which its ego box reaches beyond the +-50 m grid
  and is tested on the edge row / column (:func:`occplan.metrics.planning.ego_box_clipped`):
  such a "collision" is with whatever lies on the edge, often cars about 10 m away.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from occplan.constants import (
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    KEYFRAME_DT,
    METRIC_EGO_BOX_OFFSET,
    NUM_FUTURE,
)
from occplan.errors import DataError
from occplan.metrics.at_fault import (
    BoxState,
    box_corners,
    boxes_overlap,
    is_at_fault,
    off_corridor,
)
from occplan.metrics.planning import (
    OBSTACLE_LIDARSEG,
    AgentsLidar,
    PlanningSampleMetrics,
    PublishedPlanningConfig,
    ego_box_cells,
    ego_box_clipped,
    validate_trajectory,
)
from occplan.metrics.results import AVG, HORIZON_STEPS, HORIZONS, at_t, avg_up_to_t, expand

MIN_STEP_M = 1e-3  # [m] a step shorter than this keeps the previous heading
FORWARD_LIDAR = np.pi / 2  # [rad] heading of the lidar +y axis (straight ahead) in the frame
_OBSTACLE = np.isin(np.arange(32), sorted(OBSTACLE_LIDARSEG))


def plan_states(traj: np.ndarray, dt: float = KEYFRAME_DT) -> np.ndarray:
    """(T, 4) ego box states x, y, yaw, speed [m, rad, m/s] of waypoints (T, 2) [m] (lidar
    frame): heading and speed of the step into each waypoint (from the origin for the first),
    the heading held over steps shorter than ``MIN_STEP_M``; the box centre
    ``METRIC_EGO_BOX_OFFSET`` ahead of the waypoint along that heading."""
    steps = np.diff(np.vstack([np.zeros((1, 2)), traj]), axis=0)  # (T, 2)
    length = np.hypot(steps[:, 0], steps[:, 1])
    yaw = np.empty(len(traj))
    prev = FORWARD_LIDAR
    for k, (d, n) in enumerate(zip(steps, length, strict=True)):
        prev = float(np.arctan2(d[1], d[0])) if n >= MIN_STEP_M else prev
        yaw[k] = prev
    centre = traj + METRIC_EGO_BOX_OFFSET * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    return np.column_stack([centre, yaw, length / dt])


def agent_states(agents: AgentsLidar, dt: float = KEYFRAME_DT) -> tuple[np.ndarray, ...]:
    """The published metric's obstacle agents at each future step: states (T, n, 4) x, y,
    yaw, speed (speed: the logged step into t along the heading, over dt), present (T, n)
    bool, size (n, 2) length, width [m], in the current lidar frame."""
    sel = agents.valid & _OBSTACLE[agents.lidarseg_type]
    boxes = agents.boxes[sel]
    fut = agents.fut_trajs[sel]  # (n, T, 2) per-step displacements
    pos = np.cumsum(fut, axis=1) + boxes[:, None, 0:2]
    yaw = np.cumsum(agents.fut_yaw[sel], axis=1) - (boxes[:, 6:7] + np.pi / 2)
    speed = (fut[..., 0] * np.cos(yaw) + fut[..., 1] * np.sin(yaw)) / dt
    states = np.concatenate([pos, yaw[..., None], speed[..., None]], axis=-1)  # (n, T, 4)
    present = agents.fut_masks[sel] == 1
    return states.transpose(1, 0, 2), present.T, boxes[:, [4, 3]]


def at_fault_steps(traj: np.ndarray, gt_path: np.ndarray, agents: AgentsLidar,
                   offroad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(at fault (T,), any contact (T,)) of the plan ``traj`` (T, 2) [m] against the agents'
    logged futures (module docstring); ``gt_path`` (P, 2) [m] the logged ego path the lane
    is centred on; ``offroad`` (T,) bool: the plan is off the drivable area at that step."""
    t_steps = len(traj)
    ego = plan_states(traj)
    states, present, size = agent_states(agents)
    fault = np.zeros(t_steps, dtype=bool)
    touch = np.zeros(t_steps, dtype=bool)
    if states.shape[1] == 0:
        return fault, touch
    ego_c = box_corners(ego[:, 0], ego[:, 1], ego[:, 2], EGO_LENGTH, EGO_WIDTH)  # (T, 4, 2)
    ag_c = box_corners(states[..., 0], states[..., 1], states[..., 2], size[:, 0], size[:, 1])
    contact = boxes_overlap(ego_c[:, None], ag_c) & present  # (T, n)
    if not contact.any():
        return fault, touch
    changing = off_corridor(traj, gt_path, EGO_WIDTH)
    verdict = np.zeros(contact.shape[1], dtype=bool)  # blame of each agent's ongoing contact
    for k in range(t_steps):
        for n in np.flatnonzero(contact[k]):
            if k == 0 or not contact[k - 1, n]:  # a contact is judged at its onset (nuPlan)
                e = BoxState(*ego[k, :3], EGO_LENGTH, EGO_WIDTH, ego[k, 3],
                             EGO_REAR_AXLE_TO_CENTER)
                a = BoxState(*states[k, n, :3], float(size[n, 0]), float(size[n, 1]),
                             states[k, n, 3])
                on_drivable = True if offroad is None else not bool(offroad[k])
                verdict[n] = is_at_fault(e, a, bool(changing[k]), on_drivable)
            fault[k] |= verdict[n]
        touch[k] = contact[k].any()
    return fault, touch


class CollisionDetailAccumulator:
    """Streaming at-fault box collision and raster-edge share over a split (module
    docstring); ``merge`` of disjoint shards is exact (integer counts)."""

    def __init__(self, config: PublishedPlanningConfig | None = None):
        config = PublishedPlanningConfig() if config is None else config
        if config.num_steps != NUM_FUTURE:
            raise DataError(f"CollisionDetailAccumulator needs {NUM_FUTURE} steps")
        self.config = config
        self._cells = ego_box_cells(config)
        t = config.num_steps
        self.num_samples = 0
        self.at_fault_count = np.zeros(t, dtype=np.int64)  # at-fault steps (GT-clean)
        self.contact_count = np.zeros(t, dtype=np.int64)  # any oriented-box contact
        self.gt_contact_count = np.zeros(t, dtype=np.int64)  # the GT box's own contacts
        self.col_count = np.zeros(t, dtype=np.int64)  # published collisions
        self.col_edge_count = np.zeros(t, dtype=np.int64)  # ... with the ego box clipped

    def add(self, pred_traj, gt_traj, gt_traj_mask, agents: AgentsLidar,
            published: PlanningSampleMetrics, offroad=None) -> np.ndarray | None:
        """Score one plan; ``published`` is what the published accumulator's ``add`` returned
        for it (unscored samples are skipped likewise). Returns the at-fault flags (T,)."""
        if not published.scored:
            return None
        t = self.config.num_steps
        pred = validate_trajectory("pred_traj", pred_traj, t)
        gt = validate_trajectory("gt_traj", gt_traj, t)
        path = np.vstack([np.zeros((1, 2)), gt[np.asarray(gt_traj_mask) == 1]])
        off = None if offroad is None else np.asarray(offroad, dtype=bool).reshape(t)
        fault, touch = at_fault_steps(pred, path, agents, off)
        _, gt_touch = at_fault_steps(gt, path, agents)
        fault &= ~gt_touch
        col = np.asarray(published.collision, dtype=bool)
        self.num_samples += 1
        self.at_fault_count += fault
        self.contact_count += touch & ~gt_touch
        self.gt_contact_count += gt_touch
        self.col_count += col
        self.col_edge_count += col & ego_box_clipped(pred, self._cells, self.config)
        return fault

    def add_sample(self, pred_traj, sample: Any, published: PlanningSampleMetrics,
                   offroad=None) -> np.ndarray | None:
        """``add`` with GT and agents from a PlanningSample-like object (duck-typed)."""
        try:
            agents = AgentsLidar.from_sample_agents(sample.agents, self.config.num_steps)
            return self.add(pred_traj, sample.gt_traj, sample.gt_traj_mask, agents, published,
                            offroad)  # fmt: skip
        except AttributeError as err:
            raise DataError(f"sample: missing PlanningSample field ({err})") from None

    def merge(self, other: CollisionDetailAccumulator) -> CollisionDetailAccumulator:
        if not isinstance(other, CollisionDetailAccumulator) or other.config != self.config:
            raise DataError("merge: expected a CollisionDetailAccumulator with the same config")
        self.num_samples += other.num_samples
        for name in ("at_fault_count", "contact_count", "gt_contact_count", "col_count",
                     "col_edge_count"):  # fmt: skip
            setattr(self, name, getattr(self, name) + getattr(other, name))
        return self

    def summary(self) -> dict[str, float]:
        """``quality.col_at_fault_{at_t,avg_up_to_t}.*`` [% of samples] and
        ``plan.col_box_edge_share_{at_t,avg_up_to_t}.*`` [% of the published collisions in
        those steps; ``avg``: pooled over the three horizons; NaN where none collided]."""
        n = self.num_samples
        rate = 100.0 * self.at_fault_count / n if n else np.full(self.config.num_steps, np.nan)
        out = expand("quality.col_at_fault_at_t", at_t(rate))
        out |= expand("quality.col_at_fault_avg_up_to_t", avg_up_to_t(rate))
        at = {h: [HORIZON_STEPS[h] - 1] for h in HORIZONS}
        upto = {h: list(range(HORIZON_STEPS[h])) for h in HORIZONS}
        for family, steps in (("plan.col_box_edge_share_at_t", at),
                              ("plan.col_box_edge_share_avg_up_to_t", upto)):  # fmt: skip
            share = {h: self._share(s) for h, s in steps.items()}
            share[AVG] = self._share([k for s in steps.values() for k in s])
            out |= expand(family, share)
        return out

    def _share(self, steps: list[int]) -> float:
        col = int(self.col_count[steps].sum())
        return 100.0 * int(self.col_edge_count[steps].sum()) / col if col else float("nan")

    def counts(self) -> dict[str, int]:
        return {"quality.at_fault_steps": int(self.at_fault_count.sum()),
                "quality.oriented_contact_steps": int(self.contact_count.sum()),
                "quality.gt_oriented_contact_steps": int(self.gt_contact_count.sum()),
                "plan.col_box_steps": int(self.col_count.sum()),
                "plan.col_box_edge_steps": int(self.col_edge_count.sum())}  # fmt: skip


__all__ = ["CollisionDetailAccumulator", "agent_states", "at_fault_steps", "plan_states"]
