"""The closed-loop episode: the planner under test drives the ego in a :class:`World`.

Timeline (steps of ``world.dt`` = 0.1 s): the expert drives the first
``world.takeover_step`` steps (2 s: the five keyframes of history the planner needs);
from then on, every 0.5 s (each keyframe) the planner gets an :class:`EgoObservation`
built from the ego's OWN history: the last 5 occupancy frames it observed (rendered at
its simulated poses), its displacements into each (``history_disp``, the dataset's
convention), the heading change over the last step, the route command of each frame (from
the route ahead, as ``command_from_traj`` defines it on the dataset's future: the route
points the ego would reach at its current speed over 3 s), the road users it perceives
(:class:`TrackedObjects`), the route centreline ahead and the speed limit. Between
replans the ego follows the plan through the kinematic bicycle model
(:mod:`occplan.sim.tracking`): the planner's controls where it returns them (and says
their step, ``control_dt``), else pure pursuit + speed control. The expert row replays the
expert over the same steps. Each replan's plan, fallback flag and, where the planner
returns them (``PlannerOutput.costmaps``), its cost maps' obstacles are kept in the
trace for plots.

A planner that raises or returns a non-finite plan stops the episode with one
:class:`PlannerFailure` line naming the planner and the episode; nothing is recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controllers.reference import lidar_waypoints_to_rear_axle
from controllers.vehicle import VehicleLimits
from occplan.constants import (
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    KEYFRAME_DT,
    NUM_FUTURE,
    NUM_HISTORY,
)
from occplan.costmap.maps import CostMaps
from occplan.data.formats import command_from_traj
from occplan.errors import ConfigError, OccplanError
from occplan.geometry import wrap_angle
from occplan.metrics.episode import EpisodeTrace, ReplanObstacles
from occplan.planners import AbstractPlanner, EgoObservation, PlannerOutput
from occplan.sim.frames import (
    LIDAR2EGO,
    box_centre,
    disp_into,
    from_frame,
    to_frame,
    world_ego,
    world_lidar,
)
from occplan.sim.tracking import TrackerConfig, drive, plan_reference, track_step
from occplan.sim.world import World

EXPERT = "expert"
ROUTE_AHEAD = 80.0  # [m] of route centreline given to the planner
ROUTE_SPACING = 1.0  # [m]
ROUTE_TAIL = 200.0  # [m] the route continues straight beyond its last point


class PlannerFailure(OccplanError, RuntimeError):
    """A planner raised or returned an unusable plan during an episode (one line)."""


@dataclass(frozen=True)
class SimConfig:
    """How an episode is driven."""

    duration: float = 8.0  # [s] closed loop after the takeover (at most the world's length)
    limits: VehicleLimits = field(default_factory=VehicleLimits)  # the simulated vehicle
    tracker: TrackerConfig = field(default_factory=TrackerConfig)  # plans without controls

    def __post_init__(self):
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"SimConfig.duration must be positive [s], got {self.duration}")


class PrivilegedPlanner(AbstractPlanner):
    """A planner that also receives the world's own prediction of the scene (the oracle):
    ``future_occ`` (6, X, Y, Z) at 0.5 .. 3.0 s, rendered in the current ego frame."""

    @property
    def future_every(self) -> float:
        return KEYFRAME_DT

    def compute_plan_privileged(self, observation: EgoObservation,
                                future_occ: np.ndarray) -> PlannerOutput:  # fmt: skip
        raise NotImplementedError

    def compute_plan(self, observation: EgoObservation) -> PlannerOutput:
        raise PlannerFailure(f"{self.name}: needs the world's prediction (run it in the sim)")


class Route:
    """The route centreline (world frame) with projection and resampling."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float64)
        d = pts[-1] - pts[-2]
        d = d / max(np.linalg.norm(d), 1e-9)
        self.points = np.concatenate([pts, pts[-1] + ROUTE_TAIL * d[None]])
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0),
                                                                 axis=1))])  # fmt: skip
        self.last = 0.0

    def project(self, xy: np.ndarray) -> float:
        """[m] arc length of the nearest route point (searched near the last projection)."""
        lo = max(0, int(np.searchsorted(self.s, self.last - 20.0)) - 1)
        hi = min(len(self.points) - 1, int(np.searchsorted(self.s, self.last + 60.0)) + 1)
        a, b = self.points[lo:hi], self.points[lo + 1 : hi + 1]
        seg = b - a
        n2 = np.maximum((seg**2).sum(axis=1), 1e-12)
        u = np.clip(((xy - a) * seg).sum(axis=1) / n2, 0.0, 1.0)
        dist = np.linalg.norm(a + u[:, None] * seg - xy, axis=1)
        i = int(np.argmin(dist))
        self.last = float(self.s[lo + i] + u[i] * np.sqrt(n2[i]))
        return self.last

    def at(self, s: np.ndarray) -> np.ndarray:
        s = np.clip(s, 0.0, self.s[-1])
        return np.stack([np.interp(s, self.s, self.points[:, 0]),
                         np.interp(s, self.s, self.points[:, 1])], axis=-1)  # fmt: skip


def route_command(route: Route, ego: np.ndarray) -> np.ndarray:
    """(3,) one-hot command from the route points the lidar origin reaches over 3 s at the
    current speed, in the current lidar frame (``command_from_traj``)."""
    T = world_lidar(*ego[:3])
    s0 = route.project(T[:2, 3])
    ahead = route.at(s0 + float(ego[3]) * KEYFRAME_DT * np.arange(1, NUM_FUTURE + 1))
    return command_from_traj(to_frame(T, ahead))


def route_ahead(route: Route, ego: np.ndarray) -> np.ndarray:
    """(M, 2) the route centreline ahead of the ego, current lidar frame [m]."""
    T = world_lidar(*ego[:3])
    s0 = route.project(T[:2, 3])
    return to_frame(T, route.at(s0 + np.arange(0.0, ROUTE_AHEAD + 1e-9, ROUTE_SPACING)))


def _plan_world(ego: np.ndarray, traj_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lidar-origin waypoints (6, 2) and rear-axle waypoints (6, 2) in the world frame."""
    T_lidar = world_lidar(*ego[:3])
    rear = lidar_waypoints_to_rear_axle(traj_lidar, LIDAR2EGO)
    return from_frame(T_lidar, traj_lidar), from_frame(world_ego(*ego[:3]), rear[:, :2])


def run_episode(world: World, planner: AbstractPlanner | None,
                config: SimConfig | None = None) -> EpisodeTrace:  # fmt: skip
    """Drive one episode of ``config.duration`` seconds after the takeover (at most what
    the world was built for); ``planner=None`` replays the expert (the ``expert`` row)."""
    config = config or SimConfig()
    name = EXPERT if planner is None else planner.name
    world.reset()
    dt, sub = world.dt, int(round(KEYFRAME_DT / world.dt))
    route = Route(world.episode_map().route)
    agent_size, agent_type = world.agent_info()
    kf_pose, kf_occ, kf_cmd = [], [], []
    ego_rec, agent_rec, valid_rec, expert_rec = [], [], [], []
    plans, plan_steps, fallback, seen = [], [], [], []
    last = min(world.num_steps, world.takeover_step + int(round(config.duration / dt)))
    ego = world.expert_state(0)
    controls = control_dt = None
    ref = None
    t_plan = travelled = 0.0
    for step in range(last + 1):
        replay = planner is None or step < world.takeover_step
        if step % sub == 0 and planner is not None:
            kf_pose.append(ego[:3].copy())
            kf_occ.append(world.render(ego))
            kf_cmd.append(route_command(route, ego))
        if step >= world.takeover_step:
            ego_rec.append(box_centre(ego))
            states, valid = world.agent_states()
            agent_rec.append(states)
            valid_rec.append(valid)
            expert_rec.append(box_centre(world.expert_state(step)))
            if planner is not None and (step - world.takeover_step) % sub == 0 \
                    and step < last:  # fmt: skip
                out = _plan(world, planner, ego, route, kf_pose, kf_occ, kf_cmd, step)
                lidar_world, rear_world = _plan_world(ego, out.trajectory.xy)
                plans.append(lidar_world)
                plan_steps.append(step - world.takeover_step)
                fallback.append(bool(getattr(planner, "last_fallback", False)))
                seen.append((ego[:3].copy(), out.costmaps))
                control_dt = getattr(planner, "control_dt", None)
                controls = None if control_dt is None else out.controls
                ref = plan_reference(ego, rear_world)
                t_plan = travelled = 0.0
        if step == last:
            break
        if replay:
            world.step(ego, replay_expert=True)
            ego = world.expert_state(step + 1)
            continue
        if controls is not None:
            k = min(int(t_plan / control_dt + 1e-9), len(controls) - 1)
            control = controls[k]
        else:
            control = track_step(ego, ref[0], ref[1], t_plan, travelled, config.limits,
                                 config.tracker, dt)  # fmt: skip
        world.step(ego)
        nxt = drive(ego, control, config.limits, dt)
        travelled += float(np.hypot(*(nxt[:2] - ego[:2])))
        t_plan += dt
        ego = nxt
    return EpisodeTrace(
        episode=world.name, kind=world.kind, planner=name, dt=dt,
        ego=np.stack(ego_rec), ego_length=EGO_LENGTH, ego_width=EGO_WIDTH,
        ego_rear_axle_offset=EGO_REAR_AXLE_TO_CENTER,
        agents=np.stack(agent_rec), agent_valid=np.stack(valid_rec),
        agent_size=agent_size, agent_type=agent_type, map=world.episode_map(),
        expert=np.stack(expert_rec),
        plans=np.array(plans).reshape(-1, NUM_FUTURE, 2),
        plan_steps=np.array(plan_steps, dtype=np.int64), fallback=np.array(fallback, dtype=bool),
        obstacles=replan_obstacles(seen),
    )  # fmt: skip


def replan_obstacles(seen: list[tuple[np.ndarray, CostMaps | None]]) -> ReplanObstacles | None:
    """The obstacles of each replan's cost maps (``(rear-axle pose, maps)`` per replan)
    as :class:`ReplanObstacles`, or None when no replan returned cost maps. A replan
    without maps, or with maps of another grid than the first one's, is left empty."""
    ref = next((m for _, m in seen if m is not None), None)
    if ref is None:
        return None
    shape = ref.obstacle.shape
    first = np.zeros((len(seen),) + shape[1:], dtype=np.uint8)
    for i, (_, m) in enumerate(seen):
        if m is None or m.obstacle.shape != shape or m.origin != ref.origin \
                or m.resolution != ref.resolution:  # fmt: skip
            continue
        hit = m.obstacle.any(axis=0)
        first[i][hit] = 1 + np.argmax(m.obstacle, axis=0)[hit]
    return ReplanObstacles(first=first, times=np.asarray(ref.times, dtype=np.float64),
                           pose=np.array([p for p, _ in seen]).reshape(-1, 3),
                           origin=tuple(float(v) for v in ref.origin),
                           resolution=float(ref.resolution))  # fmt: skip


def _observation(world: World, ego: np.ndarray, route: Route, kf_pose, kf_occ, kf_cmd,
                 step: int) -> EgoObservation:  # fmt: skip
    poses = kf_pose[-NUM_HISTORY:]
    disp = np.zeros((NUM_HISTORY, 2))
    first = len(kf_pose) - NUM_HISTORY  # index of the oldest history frame
    for i in range(NUM_HISTORY):
        if first + i > 0:
            disp[i] = disp_into(kf_pose[first + i - 1], poses[i])
    return EgoObservation(
        token=f"{world.name}/{step}", history_occ=np.stack(kf_occ[-NUM_HISTORY:]),
        history_disp=disp, command=kf_cmd[-1], history_command=np.stack(kf_cmd[-NUM_HISTORY:]),
        yaw_change=float(wrap_angle(poses[-1][2] - poses[-2][2])),
        objects=world.objects(ego), route=route_ahead(route, ego),
        speed_limit=world.speed_limit(),
    )  # fmt: skip


def _plan(world, planner, ego, route, kf_pose, kf_occ, kf_cmd, step) -> PlannerOutput:
    where = f"planner {planner.name!r} in episode {world.name} at {step * world.dt:.1f} s"
    obs = _observation(world, ego, route, kf_pose, kf_occ, kf_cmd, step)
    try:
        if isinstance(planner, PrivilegedPlanner):
            every = int(round(planner.future_every / world.dt))
            future = world.predict_occupancy(ego, NUM_FUTURE, every)
            out = planner.compute_plan_privileged(obs, future)
        else:
            out = planner.compute_plan(obs)
    except PlannerFailure:
        raise
    except Exception as err:  # a plug-in's error of any type: name it in one line
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise PlannerFailure(f"{where}: raised {type(err).__name__}: {msg}") from None
    if not isinstance(out, PlannerOutput):
        raise PlannerFailure(f"{where}: returned {type(out).__name__}, not a PlannerOutput")
    try:
        xy = np.asarray(out.trajectory.xy, dtype=np.float64)
    except (AttributeError, TypeError, ValueError):
        xy = np.full(0, np.nan)
    if xy.shape != (NUM_FUTURE, 2) or not np.all(np.isfinite(xy)):
        raise PlannerFailure(f"{where}: returned a non-finite or mis-shaped plan {xy.shape}")
    return out
