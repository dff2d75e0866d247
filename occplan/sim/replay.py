"""Log replay (non-reactive): a real-format scene (Occ3D gts + info pickle) as a world.

* The ego's log: the keyframe ego poses (``ego2global``, rear axle, the planar global
  frame as the world frame), interpolated linearly to the 0.1 s steps (heading along the
  shortest arc); replaying it reproduces the logged poses at every keyframe exactly.
* The other road users: the annotated boxes of each keyframe (``AgentSet``), linked into
  tracks from frame to frame by their logged future (the first step of
  ``gt_agent_fut_trajs`` predicts where each box is 0.5 s later; the nearest box of the
  same name and size there continues its track) and interpolated between keyframes.
  They are replayed: they do not react to the ego.
* What the ego sees: the logged occupancy of the current keyframe with the voxels of the
  annotated agents removed (the static scene), moved into the ego's simulated pose (each
  column taken from the nearest logged column; columns the log did not cover are free),
  and the agent boxes at the current step painted on top by the synthetic renderer's
  :func:`occplan.data.synthetic.render.paint_boxes`.
* The route is the logged ego path (rear axle), extended straight. The drivable area is
  the road the log shows (:meth:`LogReplayWorld.drivable_raster`: every keyframe's
  driveable-surface columns, the ground under its annotated vehicles and the logged ego's
  own footprint, as a world raster), so drivable compliance is scored; the map has no
  lanes (driving-direction compliance is not scored) and no speed limit.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from occplan.constants import (
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONSTRUCTION_VEHICLE,
    DRIVEABLE_SURFACE,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WHEELBASE,
    EGO_WIDTH,
    FREE,
    GRID_MIN,
    GRID_SHAPE,
    KEYFRAME_DT,
    MOTORCYCLE,
    NUM_HISTORY,
    PEDESTRIAN,
    TRAFFIC_CONE,
    TRAILER,
    TRUCK,
    VOXEL_SIZE,
)
from occplan.data.formats import labels_path, load_infos, load_labels
from occplan.data.synthetic.render import OBJECT_BOTTOM, paint_boxes
from occplan.data.types import AgentSet, TrackedObjects
from occplan.errors import ConfigError, DataError
from occplan.geometry import invert_se3, pose_matrix, voxel_centers, wrap_angle
from occplan.metrics.episode import DrivableRaster, EpisodeMap
from occplan.sim.world import World

NAME_TO_CLASS = {"barrier": BARRIER, "bicycle": BICYCLE, "bus": BUS, "car": CAR,
                 "construction_vehicle": CONSTRUCTION_VEHICLE, "motorcycle": MOTORCYCLE,
                 "pedestrian": PEDESTRIAN, "traffic_cone": TRAFFIC_CONE, "trailer": TRAILER,
                 "truck": TRUCK}  # fmt: skip
"""Occ3D class of each mmdet3d box name (the class its voxels are painted with)."""
REMOVE_MARGIN = 0.3  # [m] beyond a box, its voxels count as the agent's (removed)
TRACK_LINK = 1.0  # [m] largest distance from a box's predicted to its next position
SUB = 5  # 0.1 s steps per keyframe
FUTURE_KEYS = ("gt_agent_fut_trajs", "gt_agent_fut_masks", "gt_agent_fut_yaw")
ROAD_VEHICLES = ("bus", "car", "construction_vehicle", "trailer", "truck")
"""Box names whose ground is road (Occ3D leaves the ground under a car unlabelled)."""


def _planar(T: np.ndarray) -> tuple[float, float, float]:
    return float(T[0, 3]), float(T[1, 3]), float(math.atan2(T[1, 0], T[0, 0]))


class LogReplayWorld(World):
    """Scene ``scene`` of a real-format dataset, ``duration`` [s] of closed loop after the
    2 s of logged history."""

    def __init__(self, data_root: str | Path, infos_path: str | Path, scene: str,
                 duration: float = 8.0) -> None:  # fmt: skip
        self.data_root, infos_path = Path(data_root), Path(infos_path)
        infos = load_infos(infos_path)
        if scene not in infos:
            raise DataError(f"{infos_path}: no scene {scene!r}")
        frames = infos[scene]
        self.name, self.kind, self.dt = scene, "log", KEYFRAME_DT / SUB
        need = NUM_HISTORY + int(math.ceil(duration / KEYFRAME_DT - 1e-9))
        if not (math.isfinite(duration) and duration > 0):
            raise ConfigError(f"episode duration must be positive [s], got {duration}")
        if len(frames) < need:
            raise DataError(f"{infos_path}: scene {scene} has {len(frames)} keyframes; "
                            f"{duration:g} s of closed loop after 2 s of history needs {need}")
        for k, f in enumerate(frames[:need]):
            missing = [key for key in FUTURE_KEYS if key not in f]
            if missing:
                raise DataError(f"{infos_path}: scene {scene} frame {k} has no agent futures "
                                f"({', '.join(missing)}); log replay links the agents' "
                                "tracks with them")  # fmt: skip
        self.frames = frames[:need]
        self.takeover_step = (NUM_HISTORY - 1) * SUB
        self.num_steps = (need - 1) * SUB
        self.T_ego = [pose_matrix(f["ego2global_translation"], f["ego2global_rotation"])
                      for f in self.frames]  # fmt: skip
        self.lidar2ego = [pose_matrix(f["lidar2ego_translation"], f["lidar2ego_rotation"])
                          for f in self.frames]  # fmt: skip
        self.ego_log = np.array([_planar(T) for T in self.T_ego])  # (F, 3) rear axle
        self.agents = [AgentSet.from_info(f) for f in self.frames]
        self._tracks()
        self._static = [None] * len(self.frames)
        self.cx, self.cy = voxel_centers(0), voxel_centers(1)
        route = self.ego_log[:, :2]
        keep = np.concatenate([[True], np.linalg.norm(np.diff(route, axis=0), axis=1) > 0.05])
        route = route[keep]
        if len(route) < 2:  # a standing log: the route points along the ego's heading
            yaw = self.ego_log[0, 2]
            route = np.stack([route[0], route[0] + [math.cos(yaw), math.sin(yaw)]])
        self.route = route
        self._drivable: DrivableRaster | None = None
        self.reset()

    # --- the log -------------------------------------------------------------------------
    def _global_boxes(self, k: int) -> np.ndarray:
        """(N, 3) global x, y, yaw of frame k's boxes."""
        T = self.T_ego[k] @ self.lidar2ego[k]
        a = self.agents[k]
        xy = a.boxes[:, :2] @ T[:2, :2].T + T[:2, 3]
        yaw = wrap_angle(a.yaw_lidar + math.atan2(T[1, 0], T[0, 0]))
        return np.concatenate([xy, yaw[:, None]], axis=1)

    def _tracks(self) -> None:
        """Link boxes into tracks: ``self.track_pose`` (F, N, 3) global box poses, ``valid``
        (F, N), sizes (N, 2) length, width, names, classes and lidarseg types."""
        F = len(self.frames)
        tracks: list[dict[int, int]] = []
        open_: dict[int, int] = {}  # box index in the previous frame -> track
        for k in range(F):
            a = self.agents[k]
            here = self._global_boxes(k)
            now: dict[int, int] = {}
            if k > 0 and open_:
                prev = self.agents[k - 1]
                T = self.T_ego[k - 1] @ self.lidar2ego[k - 1]
                prev_xy = (prev.boxes[:, :2] + prev.fut_trajs[:, 0]) @ T[:2, :2].T + T[:2, 3]
                taken: set[int] = set()
                for i, tr in sorted(open_.items()):
                    if prev.fut_masks[i, 0] <= 0:
                        continue
                    d = np.linalg.norm(here[:, :2] - prev_xy[i], axis=1)
                    size_gap = np.abs(a.boxes[:, 3:5] - prev.boxes[i, 3:5]).max(axis=1)
                    same = (a.names == prev.names[i]) & (size_gap < 0.05)
                    d[~same] = np.inf
                    for j in taken:
                        d[j] = np.inf
                    if len(d) and d.min() < TRACK_LINK:
                        j = int(np.argmin(d))
                        taken.add(j)
                        now[j] = tr
                        tracks[tr][k] = j
            for j in range(len(a)):
                if j not in now:
                    now[j] = len(tracks)
                    tracks.append({k: j})
            open_ = now
        n = len(tracks)
        self.track_pose = np.zeros((F, n, 3))
        self.track_valid = np.zeros((F, n), dtype=bool)
        self.sizes = np.zeros((n, 3))
        self.names = np.empty(n, dtype=object)
        self.types = np.zeros(n, dtype=np.int64)
        glob = [self._global_boxes(k) for k in range(F)]
        for t, tr in enumerate(tracks):
            for k, j in tr.items():
                self.track_pose[k, t] = glob[k][j]
                self.track_valid[k, t] = True
            k0, j0 = next(iter(tr.items()))
            b = self.agents[k0].boxes[j0]
            self.sizes[t] = b[4], b[3], b[5]  # length, width, height
            self.names[t] = str(self.agents[k0].names[j0])
            self.types[t] = self.agents[k0].lidarseg_type[j0]
        self.classes = np.array([NAME_TO_CLASS.get(nm, 0) for nm in self.names], dtype=np.uint8)

    def _boxes_ego_frame(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame k's annotated boxes in its ego frame: centres (N, 2) [m], yaws (N,) [rad]."""
        l2e = self.lidar2ego[k]
        xy = self.agents[k].boxes[:, :2] @ l2e[:2, :2].T + l2e[:2, 3]
        return xy, self.agents[k].yaw_lidar + math.atan2(l2e[1, 0], l2e[0, 0])

    def _static_frame(self, k: int) -> np.ndarray:
        """Frame k's logged semantics with the annotated agents' voxels removed (ego frame)."""
        if self._static[k] is None:
            sem = load_labels(labels_path(self.data_root, self.name,
                                          self.frames[k]["token"])).semantics.copy()
            xy, yaw = self._boxes_ego_frame(k)
            ex, ey = np.meshgrid(self.cx, self.cy, indexing="ij")
            for (bx, by), byaw, (w, ln) in zip(xy, yaw, self.agents[k].boxes[:, 3:5],
                                               strict=True):  # fmt: skip
                inside = _in_box(ex, ey, bx, by, byaw, ln, w, margin=REMOVE_MARGIN)
                sem[inside, OBJECT_BOTTOM:] = FREE
            self._static[k] = sem
        return self._static[k]

    # --- the World interface -----------------------------------------------------------
    def reset(self) -> None:
        self.step_idx = 0

    def _interp(self, step: int) -> tuple[int, float]:
        k = min(step // SUB, len(self.frames) - 2)
        return k, (step - k * SUB) / SUB

    def expert_state(self, step: int) -> np.ndarray:
        k, u = self._interp(step)
        a, b = self.ego_log[k], self.ego_log[k + 1]
        dyaw = float(wrap_angle(b[2] - a[2]))
        x, y = a[:2] + u * (b[:2] - a[:2])
        v = float(np.linalg.norm(b[:2] - a[:2])) / KEYFRAME_DT
        steer = math.atan(dyaw / KEYFRAME_DT * EGO_WHEELBASE / v) if v > 0.5 else 0.0
        yaw = float(wrap_angle(a[2] + u * dyaw))
        if u == 0.0:  # a keyframe: exactly the log
            x, y, yaw = a
        elif u >= 1.0:  # the last keyframe: exactly the log
            x, y, yaw = b
        return np.array([x, y, yaw, v, steer])

    def step(self, ego: np.ndarray, replay_expert: bool = False) -> None:
        if self.step_idx >= self.num_steps:
            raise DataError(f"{self.name}: stepped past the log's last step {self.num_steps}")
        self.step_idx += 1

    def _agent_now(self) -> tuple[np.ndarray, np.ndarray]:
        """Box-centre (N, 4) global x, y, yaw, speed and valid (N,) at the current step."""
        k, u = self._interp(self.step_idx)
        p0, p1 = self.track_pose[k], self.track_pose[k + 1]
        v0, v1 = self.track_valid[k], self.track_valid[k + 1]
        both = v0 & v1
        pose = p0.copy()
        if u > 0:
            pose[both, :2] += u * (p1[both, :2] - p0[both, :2])
            pose[both, 2] = wrap_angle(p0[both, 2] + u * wrap_angle(p1[both, 2] - p0[both, 2]))
        speed = np.where(both, np.linalg.norm(p1[:, :2] - p0[:, :2], axis=1) / KEYFRAME_DT, 0.0)
        valid = both if u > 0 else v0
        if u >= 1.0:  # the last keyframe: exactly its boxes
            pose, valid = p1.copy(), v1
        return np.concatenate([pose, speed[:, None]], axis=1), valid

    def render(self, ego: np.ndarray) -> np.ndarray:
        k = min(self.step_idx // SUB, len(self.frames) - 1)
        static = self._static_frame(k)
        # simulated ego columns -> the logged ego frame of keyframe k (nearest column)
        T = invert_se3(np.asarray(self.T_ego[k])) @ _se3(ego)
        ex, ey = np.meshgrid(self.cx, self.cy, indexing="ij")
        lx = T[0, 0] * ex + T[0, 1] * ey + T[0, 3]
        ly = T[1, 0] * ex + T[1, 1] * ey + T[1, 3]
        i = np.floor((lx - GRID_MIN[0]) / VOXEL_SIZE).astype(np.int64)
        j = np.floor((ly - GRID_MIN[1]) / VOXEL_SIZE).astype(np.int64)
        inside = (i >= 0) & (i < GRID_SHAPE[0]) & (j >= 0) & (j < GRID_SHAPE[1])
        sem = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
        sem[inside] = static[i[inside], j[inside]]
        states, valid = self._agent_now()
        boxes = self._boxes_ego(ego, states[valid], self.sizes[valid])
        paint_boxes(sem, boxes, self.classes[valid], self.cx, self.cy)
        return sem

    @staticmethod
    def _boxes_ego(ego, states, sizes) -> np.ndarray:
        c, s = math.cos(ego[2]), math.sin(ego[2])
        dx, dy = states[:, 0] - ego[0], states[:, 1] - ego[1]
        rel = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)
        yaw = wrap_angle(states[:, 2] - ego[2])
        return np.concatenate([rel, yaw[:, None], sizes], axis=1).reshape(-1, 6)

    def agent_states(self) -> tuple[np.ndarray, np.ndarray]:
        states, valid = self._agent_now()
        return np.where(valid[:, None], states, 0.0), valid

    def agent_info(self) -> tuple[np.ndarray, np.ndarray]:
        return self.sizes[:, :2].copy(), self.types.copy()

    def objects(self, ego: np.ndarray) -> TrackedObjects:
        states, valid = self._agent_now()
        T_wl = _se3(ego) @ self.lidar2ego[min(self.step_idx // SUB, len(self.frames) - 1)]
        T = invert_se3(T_wl)
        st, sz = states[valid], self.sizes[valid]
        xy = st[:, :2] @ T[:2, :2].T + T[:2, 3]
        yaw_l = wrap_angle(st[:, 2] + math.atan2(T[1, 0], T[0, 0]))
        heading = np.stack([np.cos(st[:, 2]), np.sin(st[:, 2])], axis=1) * st[:, 3:4]
        boxes = np.stack([xy[:, 0], xy[:, 1], sz[:, 2] / 2 + T[2, 3], sz[:, 1], sz[:, 0],
                          sz[:, 2], -yaw_l - np.pi / 2], axis=1).reshape(-1, 7)  # fmt: skip
        return TrackedObjects(boxes.astype(np.float64), (heading @ T[:2, :2].T).reshape(-1, 2),
                              self.types[valid].copy())  # fmt: skip

    def episode_map(self) -> EpisodeMap:
        return EpisodeMap(route=self.route, drivable=self.drivable_raster())

    def drivable_raster(self) -> DrivableRaster:
        """The road the log shows, as a world raster at the voxel size (0.4 m): a cell is
        drivable when, in some keyframe of the episode, its nearest logged column holds
        driveable surface (any height) or lies under an annotated road vehicle's box
        (:data:`ROAD_VEHICLES`), or the logged ego's box covers its centre at some 0.1 s
        step (where the log drove is road, so the replayed expert complies by
        construction). Computed once per world."""
        if self._drivable is not None:
            return self._drivable
        res = VOXEL_SIZE
        half = np.abs(np.asarray(GRID_MIN[:2], dtype=np.float64)).max() + res
        lo = np.floor((self.ego_log[:, :2].min(axis=0) - half) / res) * res
        hi = np.ceil((self.ego_log[:, :2].max(axis=0) + half) / res) * res
        shape = tuple(np.round((hi - lo) / res).astype(np.int64))
        gx, gy = np.meshgrid(lo[0] + res * (np.arange(shape[0]) + 0.5),
                             lo[1] + res * (np.arange(shape[1]) + 0.5),
                             indexing="ij")  # fmt: skip
        mask = np.zeros(shape, dtype=bool)
        ex, ey = np.meshgrid(self.cx, self.cy, indexing="ij")
        for k, frame in enumerate(self.frames):
            sem = load_labels(labels_path(self.data_root, self.name, frame["token"])).semantics
            road = (sem == DRIVEABLE_SURFACE).any(axis=2)
            a = self.agents[k]
            xy, yaw = self._boxes_ego_frame(k)
            for n in np.flatnonzero(np.isin(a.names, ROAD_VEHICLES)):
                road |= _in_box(ex, ey, *xy[n], yaw[n], a.boxes[n, 4], a.boxes[n, 3])
            T = invert_se3(np.asarray(self.T_ego[k]))
            lx = T[0, 0] * gx + T[0, 1] * gy + T[0, 3]
            ly = T[1, 0] * gx + T[1, 1] * gy + T[1, 3]
            i = np.floor((lx - GRID_MIN[0]) / res).astype(np.int64)
            j = np.floor((ly - GRID_MIN[1]) / res).astype(np.int64)
            inside = (i >= 0) & (i < GRID_SHAPE[0]) & (j >= 0) & (j < GRID_SHAPE[1])
            mask[inside] |= road[i[inside], j[inside]]
        for step in range(self.num_steps + 1):
            x, y, yaw = self.expert_state(step)[:3]
            cx = x + EGO_REAR_AXLE_TO_CENTER * math.cos(yaw)
            cy = y + EGO_REAR_AXLE_TO_CENTER * math.sin(yaw)
            mask |= _in_box(gx, gy, cx, cy, yaw, EGO_LENGTH, EGO_WIDTH)
        self._drivable = DrivableRaster(mask, (float(lo[0]), float(lo[1])), res)
        return self._drivable

    def speed_limit(self) -> float | None:
        return None

    def predict_occupancy(self, ego: np.ndarray, num: int, every: int) -> np.ndarray:
        """The log's own future (the agents are replayed, so it is exact), rendered in the
        current ego frame; beyond the log the last keyframe holds."""
        here = self.step_idx
        frames = []
        try:
            for k in range(1, num + 1):
                self.step_idx = min(here + k * every, self.num_steps)
                frames.append(self.render(ego))
        finally:
            self.step_idx = here
        return np.stack(frames)


def _in_box(px: np.ndarray, py: np.ndarray, bx: float, by: float, yaw: float,
            length: float, width: float, margin: float = 0.0) -> np.ndarray:  # fmt: skip
    """Whether the points (px, py) lie in the box of centre (bx, by), heading ``yaw``,
    grown by ``margin`` [m] on every side."""
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = c * (px - bx) + s * (py - by), -s * (px - bx) + c * (py - by)
    return (np.abs(u) <= length / 2 + margin) & (np.abs(v) <= width / 2 + margin)


def _se3(ego: np.ndarray) -> np.ndarray:
    c, s = math.cos(ego[2]), math.sin(ego[2])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = ego[0], ego[1]
    return T


__all__ = ["LogReplayWorld"]
