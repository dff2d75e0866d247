"""The reactive synthetic world: a synthetic scene stepped against an ego driven from outside.

A scene is drawn exactly as ``occplan data synth`` draws it (same seed, split, index and
kinds give the same layout, the same expert and the same traffic), for a duration long
enough for the episode. The road users are stepped by the generator's own traffic code
(:class:`occplan.data.synthetic.sim.Traffic`) against where the ego really is: the ego is
projected onto the scene's ego path every step, so followers brake for it (IDM), cut-ins
wait for their gap in front of it, crossing pedestrians and waiting cars trigger on its
distance. Vehicles on other paths (oncoming traffic, crossing turns) follow their own
schedule: they do not yield to an ego that did not yield to them. Occupancy is rendered by
the dataset's renderer (:class:`occplan.data.synthetic.render.FrameRenderer`, visibility
masks included via :meth:`ReactiveSynthWorld.render_labels`).
"""

from __future__ import annotations

import math

import numpy as np

from occplan.constants import (
    DETECTION_NAME_TO_LIDARSEG,
    EGO_WHEELBASE,
    KEYFRAME_DT,
    NUM_FUTURE,
    NUM_HISTORY,
)
from occplan.data.formats import OccLabels
from occplan.data.synthetic.config import DEFAULT_KINDS, SynthConfig, TrafficConfig
from occplan.data.synthetic.generate import (
    ANNOTATION_RANGE,
    DEFAULT_CONFIG,
    DEFAULT_TRAFFIC,
    SPLIT_IDS,
    _check_kinds,
    build_layout,
    scene_name,
)
from occplan.data.synthetic.render import FrameRenderer, build_static_map
from occplan.data.synthetic.sim import EgoOnPath, ExpertCheckError, Traffic, simulate
from occplan.data.synthetic.world import SceneLayout
from occplan.data.types import TrackedObjects
from occplan.errors import ConfigError, DataError
from occplan.geometry import invert_se3, wrap_angle
from occplan.metrics.episode import EpisodeMap, Lane
from occplan.sim.frames import world_lidar
from occplan.sim.world import World

ROUTE_EXTENSION = 60.0  # [m] route beyond the expert's last position (along the ego path)
PROJECT_BEHIND, PROJECT_AHEAD = 10.0, 25.0  # [m] search window of the ego's path projection


class ReactiveSynthWorld(World):
    """Scene ``index`` of the synthetic split (``seed``, ``split``, ``kinds`` round robin as
    the generator's), long enough for ``duration`` [s] of closed loop after the takeover.

    The first ``NUM_HISTORY - 1`` keyframes (2 s) are the expert's (the planner's
    history); the planner takes over at that keyframe. ``cfg.sim_dt`` is the step (0.1 s).
    """

    def __init__(self, index: int, seed: int, split: str = "val",
                 kinds: tuple[str, ...] | None = None, duration: float = 8.0,
                 cfg: SynthConfig = DEFAULT_CONFIG,
                 traffic: TrafficConfig = DEFAULT_TRAFFIC) -> None:  # fmt: skip
        if split not in SPLIT_IDS:
            raise ConfigError(f"split must be one of {sorted(SPLIT_IDS)}, got {split!r}")
        if not (math.isfinite(duration) and duration > 0):
            raise ConfigError(f"episode duration must be a positive number of seconds, "
                              f"got {duration}")  # fmt: skip
        kinds = _check_kinds(DEFAULT_KINDS if kinds is None else kinds)
        self.index, self.seed, self.split = index, seed, split
        self.kind = kinds[index % len(kinds)]
        self.name = f"{scene_name(split, seed, index)}-{self.kind}"
        self.cfg, self.traffic_cfg = cfg, traffic
        self.dt = cfg.sim_dt
        sub = int(round(KEYFRAME_DT / self.dt))
        self.sub = sub
        self.takeover_step = (NUM_HISTORY - 1) * sub
        episode_steps = int(math.ceil(duration / self.dt - 1e-9))
        # frames: history, the episode, and the oracle's 3 s look-ahead beyond its end
        num_frames = NUM_HISTORY + int(math.ceil(episode_steps / sub)) + NUM_FUTURE
        self.num_steps = self.takeover_step + episode_steps
        scene_duration = (num_frames - 1) * KEYFRAME_DT
        errors = []
        for attempt in range(cfg.max_attempts):
            layout = self._layout(attempt, scene_duration)
            trace: list = []
            try:
                self.expert = simulate(layout, cfg, num_frames, trace=trace)
            except ExpertCheckError as err:
                errors.append(str(err))
                continue
            self.attempt, self._duration, self._trace = attempt, scene_duration, trace
            break
        else:
            raise DataError(f"scene {self.name}: every one of {cfg.max_attempts} draws failed "
                            f"an expert check: {errors[-1]}")  # fmt: skip
        expert_xy = np.array([p[:2] for _, p in trace])
        self.route = self._route(layout, expert_xy)
        self.smap = build_static_map(layout, self.expert.ego[:, :2], cover=self.route)
        self.renderer = FrameRenderer(self.smap, beyond_map="terrain")
        self.reset()

    # --- scene -------------------------------------------------------------------------
    def _layout(self, attempt: int, duration: float) -> SceneLayout:
        rng = np.random.default_rng([self.seed, SPLIT_IDS[self.split], self.index, attempt])
        return build_layout(self.kind, rng, self.cfg, self.traffic_cfg, duration)

    def _route(self, layout: SceneLayout, expert_xy: np.ndarray) -> np.ndarray:
        """(M, 2) the expert's driven rear-axle path, then the ego path at its last offset."""
        last, _ = self._trace[-1]
        s = last.s + np.arange(1.0, ROUTE_EXTENSION + 1.0)
        s = s[s <= layout.ego_path.length]
        x, y, _ = layout.ego_path.pose(s, 0.5 * (last.d_lo + last.d_hi))
        pts = np.concatenate([expert_xy, np.stack([x, y], axis=1)])
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0.05])
        return pts[keep]

    def reset(self) -> None:
        self.layout = self._layout(self.attempt, self._duration)
        self.traffic = Traffic(self.layout)
        self.step_idx = 0
        self._last_s = self._trace[0][0].s
        visible = self.traffic.visible
        self._dims = np.array([[a.l, a.w, a.h] for a in visible]).reshape(-1, 3)
        self._cls = np.array([a.cls for a in visible], dtype=np.uint8)
        self._type = np.array([DETECTION_NAME_TO_LIDARSEG[a.name] for a in visible],
                              dtype=np.int64)  # fmt: skip

    # --- the World interface -----------------------------------------------------------
    def expert_state(self, step: int) -> np.ndarray:
        on_path, (x, y, yaw) = self._trace[step]
        steer = 0.0
        if step + 1 < len(self._trace):
            nxt, (_, _, yaw1) = self._trace[step + 1]
            v_mid = 0.5 * (on_path.v + nxt.v)
            if v_mid > 0.5:
                rate = float(wrap_angle(yaw1 - yaw)) / self.dt
                steer = math.atan(rate * EGO_WHEELBASE / v_mid)
        return np.array([x, y, yaw, on_path.v, steer])

    def _on_path(self, ego: np.ndarray) -> EgoOnPath:
        s, d, _ = self.layout.ego_path.project(np.asarray(ego[:2])[None],
                                               s_min=self._last_s - PROJECT_BEHIND,
                                               s_max=self._last_s + PROJECT_AHEAD)  # fmt: skip
        self._last_s = float(s[0])
        return EgoOnPath(float(s[0]), float(ego[3]), float(d[0]), float(d[0]))

    def step(self, ego: np.ndarray, replay_expert: bool = False) -> None:
        if self.step_idx >= self.num_steps:
            raise DataError(f"{self.name}: stepped past the scene's last step {self.num_steps}")
        t = self.step_idx * self.dt
        if replay_expert:
            on_path = self._trace[self.step_idx][0]
            self._last_s = on_path.s
        else:
            on_path = self._on_path(ego)
        self.traffic.step(t, self.dt, on_path)
        self.step_idx += 1

    def _visible_poses(self, traffic: Traffic | None = None) -> np.ndarray:
        traffic = self.traffic if traffic is None else traffic
        return traffic.poses()[traffic.vis_idx]  # (N, 5) x, y, yaw, vx, vy

    def _boxes_ego(self, ego: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(N, 6) box centre x, y, yaw, length, width, height in the ego frame of ``ego``."""
        if not len(poses):
            return np.zeros((0, 6))
        c, s = math.cos(ego[2]), math.sin(ego[2])
        dx, dy = poses[:, 0] - ego[0], poses[:, 1] - ego[1]
        rel = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)
        yaw = wrap_angle(poses[:, 2] - ego[2])
        return np.concatenate([rel, yaw[:, None], self._dims], axis=1)

    def render(self, ego: np.ndarray) -> np.ndarray:
        boxes = self._boxes_ego(ego, self._visible_poses())
        sem, _ = self.renderer.render((float(ego[0]), float(ego[1]), float(ego[2])), boxes,
                                      self._cls)  # fmt: skip
        return sem

    def render_labels(self, ego: np.ndarray) -> OccLabels:
        """The frame with its visibility masks, as the dataset stores it."""
        sem = self.render(ego)
        return OccLabels(sem, *self.renderer.visibility(sem))

    def agent_states(self) -> tuple[np.ndarray, np.ndarray]:
        p = self._visible_poses()
        states = np.stack([p[:, 0], p[:, 1], p[:, 2], np.hypot(p[:, 3], p[:, 4])], axis=1)
        return states, np.ones(len(p), dtype=bool)

    def agent_info(self) -> tuple[np.ndarray, np.ndarray]:
        return self._dims[:, :2].copy(), self._type.copy()

    def objects(self, ego: np.ndarray) -> TrackedObjects:
        p = self._visible_poses()
        T = invert_se3(world_lidar(*ego[:3]))
        xy = p[:, :2] @ T[:2, :2].T + T[:2, 3]
        keep = (np.abs(xy[:, 0]) <= ANNOTATION_RANGE) & (np.abs(xy[:, 1]) <= ANNOTATION_RANGE)
        lidar_yaw = float(np.arctan2(T[1, 0], T[0, 0]))  # world -> lidar rotation
        yaw_l = wrap_angle(p[keep, 2] + lidar_yaw)
        dims = self._dims[keep]
        z = dims[:, 2] / 2 + T[2, 3]
        boxes = np.stack([xy[keep, 0], xy[keep, 1], z, dims[:, 1], dims[:, 0], dims[:, 2],
                          -yaw_l - np.pi / 2], axis=1)  # fmt: skip
        vel = p[keep, 3:5] @ T[:2, :2].T
        return TrackedObjects(boxes.astype(np.float64), vel.astype(np.float64),
                              self._type[keep].copy())  # fmt: skip

    def lanes(self) -> tuple[Lane, ...]:
        """Every straight-through lane of the scene's roads (turn paths are not lanes)."""
        out = []
        limit = self.speed_limit()
        for road in self.layout.roads:
            w, m = road.lane_width, road.median
            for i in range(road.n_fwd):
                poly = road.band(-(m + (i + 1) * w), -(m + i * w))
                out.append(Lane(poly, road.centre.offset(road.fwd_offset(i)).points, limit))
            back = road.centre.reversed()
            for i in range(road.n_back):
                poly = road.band(m + i * w, m + (i + 1) * w)
                out.append(Lane(poly, back.offset(road.back_offset(i)).points, limit))
        return tuple(out)

    def episode_map(self) -> EpisodeMap:
        return EpisodeMap(route=self.route, drivable=self.layout.drivable, lanes=self.lanes(),
                          speed_limit=self.speed_limit())  # fmt: skip

    def speed_limit(self) -> float | None:
        """The expert's desired speed on this scene stands for the road's limit [m/s]."""
        return float(self.layout.ego_v_des)

    def predict_occupancy(self, ego: np.ndarray, num: int, every: int) -> np.ndarray:
        traffic = self.traffic.copy()
        x, y, yaw, v = (float(e) for e in ego[:4])
        last_s = self._last_s
        frames = []
        step = self.step_idx
        pose = (x, y, yaw)
        for k in range(1, num * every + 1):
            xk = x + v * (k - 1) * self.dt * math.cos(yaw)
            yk = y + v * (k - 1) * self.dt * math.sin(yaw)
            s, d, _ = self.layout.ego_path.project(np.array([[xk, yk]]),
                                                   s_min=last_s - PROJECT_BEHIND,
                                                   s_max=last_s + PROJECT_AHEAD)  # fmt: skip
            last_s = float(s[0])
            traffic.step((step + k - 1) * self.dt, self.dt, EgoOnPath(last_s, v, float(d[0]),
                                                                      float(d[0])))  # fmt: skip
            if k % every == 0:
                boxes = self._boxes_ego(np.array(pose), self._visible_poses(traffic))
                sem, _ = self.renderer.render(pose, boxes, self._cls)
                frames.append(sem)
        return np.stack(frames)

