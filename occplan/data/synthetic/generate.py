"""Generate synthetic scenes and write them in the real Occ3D / VAD info format.

``generate_scene`` draws one scene (deterministic in ``seed``, ``split`` and the
scene index), simulates it with the expert ego (re-drawing from the next
deterministic attempt seed if an expert check fails) and renders its frames.
``generate_dataset`` writes ``<out>/gts/<scene>/<token>/labels.npz`` for every
frame and ``<out>/nuscenes_infos_{split}_temporal_v3_scene.pkl``. Each scene
directory is written atomically, with a per-scene record under
``<out>/.synth/``; re-running with the same arguments skips complete scenes and
rewrites the same bytes otherwise (idempotent).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occplan.atomic import atomic_dir, atomic_path
from occplan.constants import (
    DETECTION_NAME_TO_LIDARSEG,
    KEYFRAME_DT,
    LIDAR2EGO_TRANSLATION,
    LIDAR2EGO_YAW,
    NUM_FUTURE,
)
from occplan.data.formats import (
    OccLabels,
    agent_goal,
    command_from_traj,
    infos_path,
    labels_path,
    save_infos,
    save_labels,
)
from occplan.data.safe_pickle import safe_load
from occplan.data.synthetic.config import (
    DEFAULT_KINDS,
    SCENARIO_KINDS,
    TRAFFIC_KINDS,
    SynthConfig,
    TrafficConfig,
)
from occplan.data.synthetic.render import FrameRenderer, build_static_map
from occplan.data.synthetic.sim import ExpertCheckError, SimResult, simulate
from occplan.data.synthetic.traffic import HIGHWAY_KINDS, build_highway_scene
from occplan.data.synthetic.world import SceneLayout, build_scene
from occplan.errors import ConfigError, DataError
from occplan.geometry import invert_se3, lidar2ego_matrix, se3, wrap_angle, yaw_to_quat

GENERATOR_VERSION = "occplan-synthetic-2"  # 2: agent velocity / futures follow the tracks
DEFAULT_CONFIG = SynthConfig()
DEFAULT_TRAFFIC = TrafficConfig()
ANNOTATION_RANGE = 50.0  # [m] |x|, |y| bound (lidar frame) of annotated agents
POINTS_PER_VOXEL = 4  # num_lidar_pts = visible voxels of the box x this
SPLIT_IDS = {"train": 0, "val": 1}
MIN_FRAMES = 2
BASE_TIMESTAMP = 1_533_000_000_000_000  # [us]


@dataclass
class FrameAnnotations:
    """The agents annotated in one keyframe, GLOBAL frame: what nuScenes' sample_annotation holds.

    agent: int (N,) index into ``SimResult.agents``; center: (N, 3) box centre [m];
    yaw: (N,) heading [rad] about +z; num_lidar_pts: int64 (N,).
    """

    agent: np.ndarray
    center: np.ndarray
    yaw: np.ndarray
    num_lidar_pts: np.ndarray


@dataclass
class GeneratedScene:
    """One scene in memory: its info samples and Occ3D frames (time order)."""

    name: str
    kind: str
    layout: str
    attempts: int  # number of draws until every expert check passed
    infos: list[dict]
    labels: list[OccLabels]
    sim: SimResult
    annotations: list[FrameAnnotations]  # per keyframe, global frame (for the nuScenes tables)


def scene_name(split: str, seed: int, index: int) -> str:
    return f"synth-{split}-s{seed}-{index:04d}"


def _token(name: str, frame: int) -> str:
    return hashlib.sha1(f"{name}/{frame}".encode()).hexdigest()[:32]


def _check_kinds(kinds: tuple[str, ...]) -> tuple[str, ...]:
    kinds = tuple(kinds)
    bad = [k for k in kinds if k not in SCENARIO_KINDS]
    if not kinds or bad:
        raise ConfigError(
            f"scenario kinds must be a non-empty list of {list(SCENARIO_KINDS)}, got {list(kinds)}"
        )
    return kinds


def build_layout(
    kind: str,
    rng: np.random.Generator,
    cfg: SynthConfig,
    traffic: TrafficConfig,
    duration: float,
) -> SceneLayout:
    """Draw the layout and agents of one scene of ``kind`` lasting ``duration`` [s]."""
    if kind in HIGHWAY_KINDS:
        return build_highway_scene(kind, rng, cfg, traffic, duration)
    return build_scene(kind, rng, cfg, duration)


def generate_scene(
    index: int,
    seed: int,
    split: str,
    num_frames: int,
    cfg: SynthConfig = DEFAULT_CONFIG,
    kinds: tuple[str, ...] = DEFAULT_KINDS,
    traffic: TrafficConfig = DEFAULT_TRAFFIC,
) -> GeneratedScene:
    """Draw, simulate and render scene ``index`` of a dataset (kind = kinds[index % len(kinds)]).

    ``kinds`` is the dataset's round-robin list of scenario kinds (``SCENARIO_KINDS``
    names, see ``config.MIXES``); ``traffic`` parametrises the ``TRAFFIC_KINDS``.
    """
    if split not in SPLIT_IDS:
        raise DataError(f"split must be one of {sorted(SPLIT_IDS)}, got {split!r}")
    if num_frames < MIN_FRAMES:
        raise DataError(f"num_frames must be >= {MIN_FRAMES}, got {num_frames}")
    kinds = _check_kinds(kinds)
    kind = kinds[index % len(kinds)]
    name = scene_name(split, seed, index)
    duration = (num_frames - 1) * KEYFRAME_DT
    errors = []
    for attempt in range(cfg.max_attempts):
        rng = np.random.default_rng([seed, SPLIT_IDS[split], index, attempt])
        sc = build_layout(kind, rng, cfg, traffic, duration)
        try:
            sim = simulate(sc, cfg, num_frames)
        except ExpertCheckError as err:
            errors.append(str(err))
            continue
        infos, labels, annotations = _render_scene(sc, sim, name, rng)
        return GeneratedScene(name, kind, sc.layout, attempt + 1, infos, labels, sim, annotations)
    raise RuntimeError(
        f"scene {name}: every one of {cfg.max_attempts} draws failed an expert check: {errors}"
    )


def _render_scene(
    sc: SceneLayout, sim: SimResult, name: str, rng: np.random.Generator
) -> tuple[list[dict], list[OccLabels], list[FrameAnnotations]]:
    num_frames = len(sim.ego)
    smap = build_static_map(sc, sim.ego[:, :2])
    renderer = FrameRenderer(smap)
    # world -> global offset (random, per scene)
    g_yaw = float(rng.uniform(-np.pi, np.pi))
    g_t = np.array([rng.uniform(300.0, 2000.0), rng.uniform(300.0, 2000.0), 0.0])
    T_global_world = se3(_rot_z(g_yaw), g_t)
    T_world_ego = np.stack([se3(_rot_z(yaw), np.array([x, y, 0.0])) for x, y, yaw, _ in sim.ego])
    T_ego_lidar = lidar2ego_matrix()
    T_world_lidar = T_world_ego @ T_ego_lidar
    T_lidar_world = invert_se3(T_world_lidar)
    lidar_origin_world = T_world_lidar[:, :3, 3]  # (F, 3)
    agents = sim.agents
    dims = np.array([[a.l, a.w, a.h] for a in agents]).reshape(-1, 3)
    cls = np.array([a.cls for a in agents], dtype=np.uint8)
    lidarseg = np.array([DETECTION_NAME_TO_LIDARSEG[a.name] for a in agents], dtype=np.int64)
    names = np.array([a.name for a in agents], dtype=str)
    agent_world = np.concatenate(  # (F, A, 3) box centres, z = h / 2
        [
            sim.agent_pose[..., :2],
            np.broadcast_to(dims[None, :, 2:3] / 2, sim.agent_pose.shape[:2] + (1,)),
        ],
        axis=-1,
    )
    # --- which agents are annotated in which keyframe, as sample_annotation rows would be
    agent_lidar = np.stack(  # (F, A, 3)
        [
            agent_world[t] @ T_lidar_world[t, :3, :3].T + T_lidar_world[t, :3, 3]
            for t in range(num_frames)
        ]
    )
    annotated = (np.abs(agent_lidar[..., 0]) <= ANNOTATION_RANGE) & (
        np.abs(agent_lidar[..., 1]) <= ANNOTATION_RANGE
    )  # (F, A): one track per run of consecutive annotated keyframes
    times = np.array([_timestamp(t) for t in range(num_frames)], dtype=np.int64)
    infos, labels, annotations = [], [], []
    for t in range(num_frames):
        # --- occupancy
        R_ew = T_world_ego[t, :2, :2].T
        rel = (sim.agent_pose[t, :, :2] - T_world_ego[t, :2, 3]) @ R_ew.T
        yaw_e = wrap_angle(sim.agent_pose[t, :, 2] - sim.ego[t, 2])
        boxes_ego = (
            np.concatenate([rel, yaw_e[:, None], dims], axis=1) if len(agents) else np.zeros((0, 6))
        )
        sem, inst = renderer.render(tuple(sim.ego[t, :3]), boxes_ego, cls)
        mask_lidar, mask_camera = renderer.visibility(sem)
        labels.append(OccLabels(sem, mask_lidar, mask_camera))
        # --- ego future (lidar origin) in this lidar frame
        cum = np.zeros((NUM_FUTURE, 2))
        mask = np.zeros(NUM_FUTURE, dtype=np.float32)
        for k in range(1, NUM_FUTURE + 1):
            if t + k < num_frames:
                p = T_lidar_world[t, :3, :3] @ lidar_origin_world[t + k] + T_lidar_world[t, :3, 3]
                cum[k - 1] = p[:2]
                mask[k - 1] = 1.0
            else:
                cum[k - 1] = cum[k - 2] if k > 1 else 0.0
        disp = np.diff(np.concatenate([np.zeros((1, 2)), cum]), axis=0) * mask[:, None]
        # --- agents in this lidar frame; velocity and futures follow each agent's track
        p_l = agent_lidar[t]
        idx = np.flatnonzero(annotated[t])
        lidar_yaw_world = sim.ego[t, 2] + LIDAR2EGO_YAW
        yaw_l = wrap_angle(sim.agent_pose[t, idx, 2] - lidar_yaw_world)
        vel_l = _track_velocity(agent_world, annotated, times, t, idx, T_lidar_world[t, :3, :3])
        fut = np.zeros((len(idx), NUM_FUTURE, 2))
        fut_mask = np.zeros((len(idx), NUM_FUTURE), dtype=np.float32)
        fut_yaw = np.zeros((len(idx), NUM_FUTURE))
        prev_xy, prev_yaw = p_l[idx, :2], sim.agent_pose[t, idx, 2]
        alive = np.ones(len(idx), dtype=bool)  # the track still goes on at step k
        for k in range(1, NUM_FUTURE + 1):
            if t + k >= num_frames:
                break
            alive &= annotated[t + k, idx]
            q = agent_world[t + k, idx] @ T_lidar_world[t, :3, :3].T + T_lidar_world[t, :3, 3]
            fut[:, k - 1] = np.where(alive[:, None], q[:, :2] - prev_xy, 0.0)
            fut_yaw[:, k - 1] = np.where(
                alive, wrap_angle(sim.agent_pose[t + k, idx, 2] - prev_yaw), 0.0
            )
            fut_mask[:, k - 1] = alive
            prev_xy, prev_yaw = q[:, :2], sim.agent_pose[t + k, idx, 2]
        goal = agent_goal(fut)
        vis_vox = np.zeros(len(agents))
        if len(agents):
            col_vis = mask_lidar[:, :, 3:].sum(axis=-1)
            np.add.at(vis_vox, inst[inst >= 0], col_vis[inst >= 0])
        n_pts = (vis_vox[idx] * POINTS_PER_VOXEL).astype(np.int64)
        w, l, h = dims[idx, 1], dims[idx, 0], dims[idx, 2]
        gt_boxes = np.stack(
            [p_l[idx, 0], p_l[idx, 1], p_l[idx, 2], w, l, h, -yaw_l - np.pi / 2], axis=1
        )
        ego_q = _quat_global(T_global_world @ T_world_ego[t])
        annotations.append(
            FrameAnnotations(
                agent=idx,
                center=agent_world[t, idx] @ T_global_world[:3, :3].T + T_global_world[:3, 3],
                yaw=wrap_angle(sim.agent_pose[t, idx, 2] + g_yaw),
                num_lidar_pts=n_pts,
            )
        )
        infos.append(
            {
                "token": _token(name, t),
                "scene_token": hashlib.sha1(name.encode()).hexdigest()[:32],
                "scene_name": name,
                "frame_idx": t,
                "timestamp": int(times[t]),
                "gt_ego_fut_trajs": disp.astype(np.float32),
                "gt_ego_fut_masks": mask,
                "pose_mode": command_from_traj(np.cumsum(disp, axis=0)),
                "gt_boxes": gt_boxes.astype(np.float64),
                "gt_names": np.array(names[idx].tolist(), dtype=str),
                "valid_flag": n_pts > 0,
                "num_lidar_pts": n_pts,
                "gt_velocity": vel_l.astype(np.float64),
                "gt_agent_fut_trajs": fut.reshape(len(idx), 2 * NUM_FUTURE).astype(np.float32),
                "gt_agent_fut_masks": fut_mask,
                "gt_agent_fut_yaw": fut_yaw.astype(np.float32),
                "gt_agent_fut_goal": goal.astype(np.float64),
                "gt_agent_lcf_feat": np.concatenate(
                    [
                        p_l[idx, :2],
                        yaw_l[:, None],
                        np.nan_to_num(vel_l, nan=0.0),  # no velocity for a one-frame track
                        w[:, None],
                        l[:, None],
                        h[:, None],
                        lidarseg[idx, None].astype(np.float64),
                    ],
                    axis=1,
                ).astype(np.float32),
                "ego2global_translation": (T_global_world @ T_world_ego[t])[:3, 3].tolist(),
                "ego2global_rotation": ego_q,
                "lidar2ego_translation": list(LIDAR2EGO_TRANSLATION),
                "lidar2ego_rotation": yaw_to_quat(LIDAR2EGO_YAW).tolist(),
                "cams": {},
            }
        )
    return infos, labels, annotations


def _timestamp(frame: int) -> int:
    """Keyframe time [us] of frame ``frame`` (2 Hz from BASE_TIMESTAMP)."""
    return BASE_TIMESTAMP + int(round(frame * KEYFRAME_DT * 1e6))


def _track_velocity(
    agent_world: np.ndarray,
    annotated: np.ndarray,
    times_us: np.ndarray,
    t: int,
    idx: np.ndarray,
    R_lidar_world: np.ndarray,
) -> np.ndarray:
    """Velocity (N, 2) [m/s] of agents ``idx`` at frame t, lidar frame, as the devkit defines it.

    nuScenes has no velocity field: ``NuScenes.box_velocity`` differences the box
    centres of the previous and next annotation of the same track (or of the
    current one where a neighbour is missing) over their time difference; a track
    of one annotation has no velocity (NaN). ``agent_world`` (F, A, 3) box centres [m],
    ``annotated`` (F, A) bool, ``times_us`` (F,) keyframe times [us].
    """
    num_frames = len(times_us)
    has_prev = annotated[t - 1, idx] if t > 0 else np.zeros(len(idx), dtype=bool)
    has_next = annotated[t + 1, idx] if t + 1 < num_frames else np.zeros(len(idx), dtype=bool)
    first = np.where(has_prev, t - 1, t)
    last = np.where(has_next, t + 1, t)
    dt = (times_us[last] - times_us[first]) * 1e-6
    diff = agent_world[last, idx] - agent_world[first, idx]  # (N, 3)
    vel = np.full((len(idx), 3), np.nan)
    ok = has_prev | has_next
    vel[ok] = diff[ok] / dt[ok, None]
    vel[:, 2] = 0.0  # VAD rotates (vx, vy, 0) into the lidar frame
    return vel @ R_lidar_world.T[:, :2] if len(idx) else np.zeros((0, 2))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_global(T: np.ndarray) -> list[float]:
    return yaw_to_quat(float(np.arctan2(T[1, 0], T[0, 0]))).tolist()


# --- writing ------------------------------------------------------------------------


def _scene_record_path(out_dir: Path, name: str) -> Path:
    return out_dir / ".synth" / f"{name}.pkl"


def write_scene(out_dir: Path, scene: GeneratedScene, params: dict) -> None:
    """Write the scene's frames (one atomic directory) and then its record."""
    with atomic_dir(out_dir / "gts" / scene.name) as tmp:
        for info, lab in zip(scene.infos, scene.labels, strict=True):
            save_labels(tmp / info["token"] / "labels.npz", lab)
    record = {
        "params": params,
        "kind": scene.kind,
        "layout": scene.layout,
        "attempts": scene.attempts,
        "infos": scene.infos,
    }
    with atomic_path(_scene_record_path(out_dir, scene.name)) as tmp:
        tmp.write_bytes(pickle.dumps(record, protocol=pickle.HIGHEST_PROTOCOL))


def _load_record(out_dir: Path, name: str, params: dict) -> dict | None:
    path = _scene_record_path(out_dir, name)
    if not path.is_file() or not (out_dir / "gts" / name).is_dir():
        return None
    try:
        record = safe_load(path)
    except Exception:  # noqa: BLE001 - a damaged record is regenerated
        return None
    if record.get("params") != params:
        return None
    if not all(
        (out_dir / "gts" / name / s["token"] / "labels.npz").is_file() for s in record["infos"]
    ):
        return None
    return record


def generate_dataset(
    out_dir: str | os.PathLike,
    num_scenes: int,
    num_frames: int,
    seed: int,
    split: str,
    cfg: SynthConfig = DEFAULT_CONFIG,
    progress: Callable[[int], None] | None = None,
    kinds: tuple[str, ...] = DEFAULT_KINDS,
    traffic: TrafficConfig = DEFAULT_TRAFFIC,
) -> Path:
    """Write a synthetic dataset; return the info pickle path.

    Writes ``<out_dir>/gts/<scene>/<token>/labels.npz`` and
    ``<out_dir>/nuscenes_infos_{split}_temporal_v3_scene.pkl``. Scene i has kind
    ``kinds[i % len(kinds)]``. Scenes already complete with the same arguments are
    kept. ``progress(n)`` is called after each scene with the number of scenes done.

    The recorded generator parameters name the kinds (and the ``traffic`` config
    when a traffic kind is used) only when they differ from ``DEFAULT_KINDS``: a
    default dataset records what it recorded before the kinds were selectable, so
    its bytes are unchanged and earlier datasets are reused.
    """
    kinds = _check_kinds(kinds)
    if num_scenes < 1:
        raise DataError(f"num_scenes must be >= 1, got {num_scenes}")
    if num_frames < MIN_FRAMES:
        raise DataError(f"num_frames must be >= {MIN_FRAMES}, got {num_frames}")
    if split not in SPLIT_IDS:
        raise DataError(f"split must be one of {sorted(SPLIT_IDS)}, got {split!r}")
    out = Path(out_dir)
    params = {
        "version": GENERATOR_VERSION,
        "seed": int(seed),
        "split": split,
        "num_frames": int(num_frames),
        "config": dataclasses.asdict(cfg),
    }
    if kinds != DEFAULT_KINDS:
        params["kinds"] = list(kinds)
    if set(kinds) & set(TRAFFIC_KINDS):
        params["traffic"] = dataclasses.asdict(traffic)
    path = infos_path(out, split)
    previous = _previous_dataset(path, params)
    infos: dict[str, list[dict]] = {}
    scenarios: dict[str, str] = {}
    layouts: dict[str, str] = {}
    attempts: dict[str, int] = {}
    for i in range(num_scenes):
        name = scene_name(split, seed, i)
        record = previous.get(name) or _load_record(out, name, params)
        if record is None:
            scene = generate_scene(i, seed, split, num_frames, cfg, kinds, traffic)
            write_scene(out, scene, params)
            record = {
                "kind": scene.kind,
                "layout": scene.layout,
                "attempts": scene.attempts,
                "infos": scene.infos,
            }
        infos[name] = record["infos"]
        scenarios[name] = record["kind"]
        layouts[name] = record["layout"]
        attempts[name] = record["attempts"]
        if progress is not None:
            progress(i + 1)
    metadata = {
        "version": GENERATOR_VERSION,
        "generator": params,
        "num_scenes": num_scenes,
        "scenarios": scenarios,
        "layouts": layouts,
        "attempts": attempts,
    }
    save_infos(path, infos, metadata=metadata)
    # the info pickle now records every scene: drop the per-scene records
    for name in infos:
        _scene_record_path(out, name).unlink(missing_ok=True)
    try:
        (out / ".synth").rmdir()
    except OSError:
        pass
    return path


def _previous_dataset(path: Path, params: dict) -> dict[str, dict]:
    """Scenes of an existing info pickle written with ``params`` whose frames are all on disk."""
    if not path.is_file():
        return {}
    try:
        data = safe_load(path)
        meta = data["metadata"]
        if meta.get("generator") != params:
            return {}
        out = {}
        for name, samples in data["infos"].items():
            if all(labels_path(path.parent, name, s["token"]).is_file() for s in samples):
                out[name] = {
                    "kind": meta["scenarios"][name],
                    "layout": meta["layouts"][name],
                    "attempts": meta["attempts"][name],
                    "infos": samples,
                }
        return out
    except Exception:  # noqa: BLE001 - an unreadable or foreign pickle is simply regenerated
        return {}


__all__ = [
    "FrameAnnotations",
    "GeneratedScene",
    "build_layout",
    "generate_dataset",
    "generate_scene",
    "scene_name",
    "write_scene",
]
