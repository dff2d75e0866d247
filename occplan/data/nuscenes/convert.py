"""nuScenes tables -> the VAD / OccWorld info pickle, with numpy and the standard library only.

The definitions are those of VAD's ``tools/data_converter/vad_nuscenes_converter.py``
(``shared``: ``data-format.md``), which used nuscenes-devkit:

* poses: the LIDAR_TOP keyframe ``sample_data`` of each sample gives its
  ``ego_pose`` (ego -> global) and ``calibrated_sensor`` (lidar -> ego).
* agents: the sample's ``sample_annotation`` rows, in table order, as boxes
  (x, y, z, w, l, h, -yaw - pi/2) in the sample's lidar frame; names through
  mmdet3d's NameMapping (others keep the category name); ``valid_flag`` =
  lidar + radar points > 0; velocity as ``NuScenes.box_velocity`` (centre
  difference of the previous and next annotation of the track, NaN for a
  track of one annotation), rotated into the lidar frame; futures follow the
  track's ``next`` links for 6 keyframes; the type in ``gt_agent_lcf_feat`` is
  the lidarseg index of the category (``category.index``).
* ego: the LIDAR_TOP origin over the next 6 keyframes in this lidar frame,
  rows after the scene's end repeat the last position (displacement 0,
  mask 0); ``pose_mode`` from the step-6 position (x >= 2 m right, <= -2 m left).

Deviation from VAD, on purpose: per-step yaw changes are wrapped to [-pi, pi)
(VAD's raw differences jump by 2 pi where a heading crosses +-pi). Where a
track has no velocity, ``gt_velocity`` holds NaN (as in VAD) and
``gt_agent_lcf_feat`` holds 0 (occplan requires it finite). Ego status from the
CAN bus (``can_bus``, and the acceleration, speed and curvature entries of
``gt_ego_lcf_feat``) is 0 without the CAN bus expansion. ``cams`` is left
empty: occplan reads occupancy, not images.
"""

from __future__ import annotations

import hashlib
import json
import os
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occplan.constants import EGO_LENGTH, EGO_WHEELBASE, EGO_WIDTH, NUM_FUTURE
from occplan.data.formats import agent_goal, command_from_traj, infos_path, labels_path, save_infos
from occplan.data.nuscenes.splits import PICKLE_SPLIT, VERSION_SPLITS, version_scenes
from occplan.data.nuscenes.tables import LIDARSEG_ORDER, iter_records, read_table, version_dir
from occplan.data.safe_pickle import safe_load
from occplan.errors import DataError
from occplan.geometry import invert_se3, pose_matrix, quat_to_matrix, wrap_angle

CONVERTER_VERSION = "occplan-nuscenes-1"
LIDAR_CHANNEL = "LIDAR_TOP"
MAX_VELOCITY_DT = 1.5  # [s] devkit box_velocity: no velocity from annotations further apart
# mmdet3d NuScenesDataset.NameMapping: nuScenes category -> detection name
NAME_MAPPING: dict[str, str] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
CAN_BUS_SIZE = (
    18  # VAD's can_bus vector: pos 3, orientation 4, accel 3, rotation_rate 3, vel 3, 0, 0
)


# --- reading --------------------------------------------------------------------------


@dataclass
class AnnotationStore:
    """The kept ``sample_annotation`` rows as arrays (N rows; about 100 B a row, not 1.5 kB).

    center / size / rotation: (N, 3) / (N, 3) / (N, 4) float64, global frame,
    size (w, l, h) [m], quaternion (w, x, y, z); num_lidar / num_radar: int64 (N,);
    prev / next: int64 (N,) row of the neighbouring annotation of the track (-1:
    none, or outside the requested scenes); time_us: int64 (N,) timestamp of the
    row's sample; category: the category name of each row; by_sample: sample
    token -> its rows in table order.
    """

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    num_lidar: np.ndarray
    num_radar: np.ndarray
    prev: np.ndarray
    next: np.ndarray
    time_us: np.ndarray
    category: list[str]
    by_sample: dict[str, list[int]]


class _AnnotationBuilder:
    """Accumulates annotation rows compactly while the table streams past."""

    def __init__(self, samples: dict[str, dict]) -> None:
        self.samples = samples
        self.index: dict[str, int] = {}
        self.values = array("d")  # per row: centre 3, size 3, rotation 4
        self.ints = array("q")  # per row: num_lidar, num_radar, time_us
        self.links: list[tuple[str, str]] = []  # (prev token, next token), resolved at the end
        self.category: list[str] = []
        self.by_sample: dict[str, list[int]] = {t: [] for t in samples}

    def add(self, rec: dict, category: str, where: Path) -> None:
        try:
            vals = [float(v) for v in (*rec["translation"], *rec["size"], *rec["rotation"])]
            ints = (int(rec["num_lidar_pts"]), int(rec["num_radar_pts"]))
        except (TypeError, ValueError):
            raise DataError(
                f"{where}: record {rec['token']}: non-numeric box or point count"
            ) from None
        if len(vals) != 10:
            raise DataError(
                f"{where}: record {rec['token']}: translation / size / rotation "
                "are not 3 / 3 / 4 numbers"
            )
        self.index[rec["token"]] = len(self.category)
        self.values.extend(vals)
        self.ints.extend((*ints, int(self.samples[rec["sample_token"]]["timestamp"])))
        self.links.append((rec["prev"], rec["next"]))
        self.category.append(category)
        self.by_sample[rec["sample_token"]].append(len(self.category) - 1)

    def build(self) -> AnnotationStore:
        n = len(self.category)
        vals = np.frombuffer(self.values, dtype=np.float64).reshape(n, 10).copy()
        ints = np.frombuffer(self.ints, dtype=np.int64).reshape(n, 3).copy()
        get = self.index.get
        prev = np.array([get(p, -1) if p else -1 for p, _ in self.links], dtype=np.int64)
        nxt = np.array([get(q, -1) if q else -1 for _, q in self.links], dtype=np.int64)
        return AnnotationStore(
            center=vals[:, 0:3],
            size=vals[:, 3:6],
            rotation=vals[:, 6:10],
            num_lidar=ints[:, 0],
            num_radar=ints[:, 1],
            prev=prev.reshape(n),
            next=nxt.reshape(n),
            time_us=ints[:, 2],
            category=self.category,
            by_sample=self.by_sample,
        )


@dataclass
class Tables:
    """The records of one nuScenes version that the requested scenes need (token -> record)."""

    folder: Path
    version: str
    scenes: dict[str, dict]  # scene name -> scene record, in table order
    samples: dict[str, dict]
    lidar: dict[str, dict]  # sample token -> its LIDAR_TOP keyframe sample_data
    ego_pose: dict[str, dict]
    calibrated_sensor: dict[str, dict]
    annotations: AnnotationStore
    instance_category: dict[str, str]  # instance token -> category name
    category_index: dict[str, int]  # category name -> lidarseg index (-1 unknown)
    location: dict[str, str]  # scene name -> log location


def resolve_splits(folder: Path, version: str, splits: list[str] | None) -> dict[str, list[str]]:
    """Split name -> scene names: the published lists, or the version folder's ``splits.json``.

    ``splits=None`` takes every split of the version. A devkit-style
    ``<version>/splits.json`` (``{split: [scene names]}``) supplies the splits of
    versions other than v1.0-trainval / v1.0-mini (for those, the published lists
    are used whatever the folder holds).
    """
    available = {k: list(v) for k, v in VERSION_SPLITS.get(version, {}).items()}
    custom = folder / "splits.json"
    if not available and custom.is_file():  # official versions always use the published lists
        try:
            data = json.loads(custom.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise DataError(f"{custom}: not readable JSON ({err})") from None
        if not isinstance(data, dict) or not all(
            isinstance(v, list) and all(isinstance(n, str) for n in v) for v in data.values()
        ):
            raise DataError(f"{custom}: expected {{split name: [scene name, ...]}}")
        available = dict(data)
    if not available:
        raise DataError(
            f"{folder}: version {version} has no published split and no splits.json; "
            f"expected one of {sorted(VERSION_SPLITS)}"
        )
    names = sorted(available) if splits is None else splits
    for name in names:
        if name not in available:
            raise DataError(f"version {version} has splits {sorted(available)}, not {name!r}")
        if PICKLE_SPLIT.get(name, name) not in ("train", "val"):
            raise DataError(f"split {name!r}: only train / val info pickles can be written")
    return {name: available[name] for name in names}


def load_tables(
    tables_dir: str | os.PathLike,
    version: str,
    scene_names: set[str],
    progress: Callable[[str, int, int], None] | None = None,
) -> Tables:
    """Read and cross-check what ``scene_names`` need from the tables; DataError on a fault.

    The big tables are streamed and filtered on the way in, so memory grows with the
    requested scenes, not with the file sizes. ``progress(stage, done, total)``
    reports the characters read of each big table.
    """
    folder = version_dir(tables_dir, version)
    report = progress or (lambda *_a: None)

    def say(table: str) -> Callable[[int, int], None]:
        stage = f"read {table}.json"
        report(stage, 0, (folder / f"{table}.json").stat().st_size)
        return lambda done, total: report(stage, min(done, total), total)

    # small tables, read whole
    scenes_by_token = read_table(folder, "scene")
    names = {r["name"]: r for r in scenes_by_token.values()}
    if version in VERSION_SPLITS:
        foreign = sorted(set(names) - version_scenes(version))
        if foreign:
            raise DataError(
                f"{folder / 'scene.json'}: holds {len(foreign)} scene(s) not in {version} "
                f"(e.g. {foreign[0]}): a table of another version"
            )
    absent = sorted(scene_names - set(names))
    if absent:
        raise DataError(
            f"{folder / 'scene.json'}: lacks {len(absent)} of the {len(scene_names)} requested "
            f"scene(s) (e.g. {absent[0]}): a table of another version?"
        )
    wanted = {r["token"]: r for n, r in names.items() if n in scene_names}
    logs = read_table(folder, "log")
    sensors = read_table(folder, "sensor")
    calib = read_table(folder, "calibrated_sensor")
    categories = read_table(folder, "category")
    for table in ("attribute", "visibility", "map"):
        read_table(folder, table)  # validated, not used
    for rec in calib.values():
        if rec["sensor_token"] not in sensors:
            raise _foreign(folder, "calibrated_sensor", rec["token"], "sensor", rec["sensor_token"])
    lidar_calib = {
        t for t, r in calib.items() if sensors[r["sensor_token"]]["channel"] == LIDAR_CHANNEL
    }
    instances = read_table(
        folder, "instance", fields=("token", "category_token"), on_read=say("instance")
    )
    instance_category = {}
    for tok, rec in instances.items():
        cat = categories.get(rec["category_token"])
        if cat is None:
            raise _foreign(folder, "instance", tok, "category", rec["category_token"])
        instance_category[tok] = cat["name"]
    category_index = {}
    for rec in categories.values():
        idx = rec.get("index")
        if not isinstance(idx, int):
            idx = LIDARSEG_ORDER.index(rec["name"]) if rec["name"] in LIDARSEG_ORDER else -1
        category_index[rec["name"]] = idx
    # samples of the requested scenes
    all_samples = read_table(folder, "sample", on_read=say("sample"))
    samples = {}
    for tok, rec in all_samples.items():
        if rec["scene_token"] not in scenes_by_token:
            raise _foreign(folder, "sample", tok, "scene", rec["scene_token"])
        if rec["scene_token"] in wanted:
            samples[tok] = rec
    del all_samples
    for rec in wanted.values():
        if rec["first_sample_token"] not in samples:
            raise _foreign(folder, "scene", rec["token"], "sample", rec["first_sample_token"])
    # LIDAR_TOP keyframes of those samples, then their ego poses
    lidar: dict[str, dict] = {}
    keep_fields = ("token", "ego_pose_token", "calibrated_sensor_token", "filename", "timestamp")
    for rec in iter_records(folder / "sample_data.json", "sample_data", say("sample_data")):
        if not rec["is_key_frame"] or rec["sample_token"] not in samples:
            continue
        cs = rec["calibrated_sensor_token"]
        if cs not in calib:
            raise _foreign(folder, "sample_data", rec["token"], "calibrated_sensor", cs)
        if cs in lidar_calib:
            lidar[rec["sample_token"]] = {k: rec[k] for k in keep_fields}
    lacking = [t for t in samples if t not in lidar]
    if lacking:
        scene = scenes_by_token[samples[lacking[0]]["scene_token"]]["name"]
        raise DataError(
            f"{folder / 'sample_data.json'}: {len(lacking)} sample(s) have no {LIDAR_CHANNEL} "
            f"keyframe (e.g. sample {lacking[0]} of {scene})"
        )
    pose_tokens = {r["ego_pose_token"] for r in lidar.values()}
    poses = read_table(
        folder, "ego_pose", keep=lambda r: r["token"] in pose_tokens, on_read=say("ego_pose")
    )
    if len(poses) != len(pose_tokens):
        miss = next(iter(pose_tokens - set(poses)))
        raise DataError(
            f"{folder / 'ego_pose.json'}: lacks ego pose {miss} of a {LIDAR_CHANNEL} keyframe"
        )
    anns = _AnnotationBuilder(samples)
    path = folder / "sample_annotation.json"
    for rec in iter_records(path, "sample_annotation", say("sample_annotation")):
        if rec["sample_token"] not in samples:
            continue
        category = instance_category.get(rec["instance_token"])
        if category is None:
            raise _foreign(
                folder, "sample_annotation", rec["token"], "instance", rec["instance_token"]
            )
        anns.add(rec, category, path)
    return Tables(
        folder=folder,
        version=version,
        scenes={r["name"]: r for r in wanted.values()},
        samples=samples,
        lidar=lidar,
        ego_pose=poses,
        calibrated_sensor=calib,
        annotations=anns.build(),
        instance_category=instance_category,
        category_index=category_index,
        location={
            r["name"]: logs.get(r["log_token"], {}).get("location", "") for r in wanted.values()
        },
    )


def _foreign(folder: Path, table: str, tok: str, other: str, ref: str) -> DataError:
    return DataError(
        f"{folder / (table + '.json')}: record {tok} refers to {other} {ref}, which "
        f"{other}.json does not hold: a table of another version"
    )


# --- CAN bus ---------------------------------------------------------------------------


def load_can_bus(can_dir: Path, scene: str) -> tuple[list[dict], list[dict]] | None:
    """The scene's ``pose`` and ``steeranglefeedback`` messages (time order), None if absent."""
    pose_path = can_dir / f"{scene}_pose.json"
    if not pose_path.is_file():
        return None  # nuScenes lacks CAN data for a few scenes; VAD writes zeros for them
    out = []
    for path in (pose_path, can_dir / f"{scene}_steeranglefeedback.json"):
        if not path.is_file():
            out.append([])
            continue
        try:
            msgs = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise DataError(f"{path}: not readable JSON ({err})") from None
        if not isinstance(msgs, list) or not all(
            isinstance(m, dict) and "utime" in m for m in msgs
        ):
            raise DataError(f"{path}: expected a list of CAN bus messages with 'utime'")
        out.append(sorted(msgs, key=lambda m: m["utime"]))
    return out[0], out[1]


def _nearest(msgs: list[dict], utime: int) -> dict:
    times = np.array([m["utime"] for m in msgs])
    i = int(np.searchsorted(times, utime))
    if i == len(times) or (i > 0 and utime - times[i - 1] < times[i] - utime):
        i -= 1
    return msgs[i]


def can_bus_vector(pose_msgs: list[dict], utime: int) -> np.ndarray:
    """VAD's 18-vector from the last CAN ``pose`` message at or before ``utime`` [us].

    pos (3) [m], orientation (4, w x y z), accel (3) [m/s^2], rotation_rate (3)
    [rad/s], vel (3) [m/s] in the ego frame, then two zeros (VAD fills them later).
    """
    last = pose_msgs[0]
    for m in pose_msgs:
        if m["utime"] > utime:
            break
        last = m
    try:
        v = [
            *last["pos"],
            *last["orientation"],
            *last["accel"],
            *last["rotation_rate"],
            *last["vel"],
        ]
    except (KeyError, TypeError) as err:
        raise DataError(f"CAN bus pose message at utime {last['utime']}: lacks {err}") from None
    out = np.zeros(CAN_BUS_SIZE)
    out[: len(v)] = v
    return out


# --- conversion ------------------------------------------------------------------------


def _yaw(R: np.ndarray) -> np.ndarray:
    """Heading [rad] in [-pi, pi) of (..., 3, 3) rotations (yaw of yaw-pitch-roll)."""
    return wrap_angle(np.arctan2(R[..., 1, 0], R[..., 0, 0]))


def _lidar_pose(tab: Tables, sample_token: str) -> tuple[np.ndarray, dict, dict]:
    sd = tab.lidar[sample_token]
    pose = tab.ego_pose[sd["ego_pose_token"]]
    cs = tab.calibrated_sensor[sd["calibrated_sensor_token"]]
    T = pose_matrix(pose["translation"], pose["rotation"]) @ pose_matrix(
        cs["translation"], cs["rotation"]
    )
    return T, pose, cs


def box_velocity(store: AnnotationStore, rows: np.ndarray) -> np.ndarray:
    """Global velocity (N, 3) [m/s] of annotation ``rows`` as ``NuScenes.box_velocity``.

    The centre difference of the previous and next annotation of the track over
    their time difference (the current one standing in for a missing neighbour);
    NaN for a track of one annotation or neighbours more than 1.5 s (3 s for
    both) apart.
    """
    prev, nxt = store.prev[rows], store.next[rows]
    has_prev, has_next = prev >= 0, nxt >= 0
    first = np.where(has_prev, prev, rows)
    last = np.where(has_next, nxt, rows)
    dt = 1e-6 * (store.time_us[last] - store.time_us[first])
    limit = MAX_VELOCITY_DT * np.where(has_prev & has_next, 2.0, 1.0)
    ok = (has_prev | has_next) & (dt > 0) & (dt <= limit)
    vel = np.full((len(rows), 3), np.nan)
    vel[ok] = (store.center[last[ok]] - store.center[first[ok]]) / dt[ok, None]
    return vel


def scene_samples(tab: Tables, scene: dict) -> list[dict]:
    """The scene's samples in time order, following ``next`` from the first."""
    out, tok = [], scene["first_sample_token"]
    while tok:
        rec = tab.samples.get(tok)
        if rec is None or rec["scene_token"] != scene["token"]:
            raise DataError(
                f"{tab.folder / 'sample.json'}: scene {scene['name']}: broken next link to {tok}"
            )
        out.append(rec)
        tok = rec["next"]
        if len(out) > len(tab.samples):
            raise DataError(f"{tab.folder / 'sample.json'}: scene {scene['name']}: next links loop")
    return out


def convert_scene(
    tab: Tables, name: str, can: tuple[list[dict], list[dict]] | None = None
) -> list[dict]:
    """The info samples of scene ``name`` (time order), in the keys of ``data-format.md``."""
    scene = tab.scenes[name]
    samples = scene_samples(tab, scene)
    frames = [_lidar_pose(tab, s["token"]) for s in samples]
    T_gl = np.stack([f[0] for f in frames])  # (F, 4, 4) lidar -> global
    T_lg = invert_se3(T_gl)
    origin_g = T_gl[:, :3, 3]  # (F, 3) lidar origins, global
    n = len(samples)
    infos = []
    for t, s in enumerate(samples):
        _, pose, cs = frames[t]
        R_lg, p_lg = T_lg[t, :3, :3], T_lg[t, :3, 3]
        # --- ego future: lidar origin of the next 6 keyframes, this lidar frame
        cum = np.zeros((NUM_FUTURE + 1, 3))
        mask = np.zeros(NUM_FUTURE + 1, dtype=np.float32)
        for k in range(NUM_FUTURE + 1):
            if t + k < n:
                cum[k] = R_lg @ origin_g[t + k] + p_lg
                mask[k] = 1.0
            else:
                cum[k] = cum[k - 1]
        disp = np.diff(cum[:, :2], axis=0)
        pose_mode = command_from_traj(cum[1:, :2])
        # --- agents
        store = tab.annotations
        rows = np.array(store.by_sample[s["token"]], dtype=np.int64)
        m = len(rows)
        sizes = store.size[rows]
        p_l = store.center[rows] @ R_lg.T + p_lg
        yaw_l = _yaw(R_lg @ quat_to_matrix(store.rotation[rows])) if m else np.zeros(0)
        vel_g = box_velocity(store, rows)
        vel_g[:, 2] = 0.0  # VAD rotates (vx, vy, 0)
        vel_l = (vel_g @ R_lg.T)[:, :2]
        fut = np.zeros((m, NUM_FUTURE, 2))
        fut_yaw = np.zeros((m, NUM_FUTURE))
        fut_mask = np.zeros((m, NUM_FUTURE), dtype=np.float32)
        cur, cur_xy, cur_yaw = rows, p_l[:, :2], yaw_l
        alive = np.ones(m, dtype=bool)
        for k in range(NUM_FUTURE):  # follow each track's next links
            nxt = store.next[cur]
            alive &= nxt >= 0
            if not alive.any():
                break
            nxt = np.where(alive, nxt, cur)
            xy = (store.center[nxt] @ R_lg.T + p_lg)[:, :2]
            yaw = _yaw(R_lg @ quat_to_matrix(store.rotation[nxt]))
            fut[alive, k] = (xy - cur_xy)[alive]
            fut_yaw[alive, k] = wrap_angle(yaw - cur_yaw)[alive]
            fut_mask[alive, k] = 1.0
            cur, cur_xy, cur_yaw = nxt, xy, yaw
        cats = [store.category[r] for r in rows.tolist()]
        n_lidar, n_radar = store.num_lidar[rows], store.num_radar[rows]
        w, l, h = sizes[:, 0], sizes[:, 1], sizes[:, 2]
        lcf = np.concatenate(
            [
                p_l[:, :2],
                yaw_l[:, None],
                np.nan_to_num(vel_l, nan=0.0),
                sizes,
                np.array([tab.category_index.get(c, -1) for c in cats], dtype=np.float64)[:, None],
            ],
            axis=1,
        )
        can_vec, ego_lcf = _ego_status(tab, samples, frames, t, s, can, name)
        infos.append(
            {
                "token": s["token"],
                "prev": s["prev"],
                "next": s["next"],
                "scene_token": scene["token"],
                "scene_name": name,
                "frame_idx": t,
                "timestamp": int(s["timestamp"]),
                "lidar_path": tab.lidar[s["token"]]["filename"],
                "map_location": tab.location[name],
                "can_bus": can_vec,
                "fut_valid_flag": bool(t + NUM_FUTURE < n),
                "gt_ego_fut_trajs": disp.astype(np.float32),
                "gt_ego_fut_masks": mask[1:],
                "pose_mode": pose_mode,
                "gt_ego_fut_cmd": pose_mode.copy(),
                "gt_ego_lcf_feat": ego_lcf.astype(np.float32),
                "gt_boxes": np.stack(
                    [p_l[:, 0], p_l[:, 1], p_l[:, 2], w, l, h, -yaw_l - np.pi / 2], 1
                )
                if m
                else np.zeros((0, 7)),
                "gt_names": np.array([NAME_MAPPING.get(c, c) for c in cats], dtype=str).reshape(m),
                "valid_flag": (n_lidar + n_radar) > 0,
                "num_lidar_pts": n_lidar,
                "num_radar_pts": n_radar,
                "gt_velocity": vel_l.astype(np.float64),
                "gt_agent_fut_trajs": fut.reshape(m, 2 * NUM_FUTURE).astype(np.float32),
                "gt_agent_fut_masks": fut_mask,
                "gt_agent_fut_yaw": fut_yaw.astype(np.float32),
                "gt_agent_fut_goal": agent_goal(fut).astype(np.float64),
                "gt_agent_lcf_feat": lcf.reshape(m, 9).astype(np.float32),
                "ego2global_translation": [float(v) for v in pose["translation"]],
                "ego2global_rotation": [float(v) for v in pose["rotation"]],
                "lidar2ego_translation": [float(v) for v in cs["translation"]],
                "lidar2ego_rotation": [float(v) for v in cs["rotation"]],
                "cams": {},
            }
        )
    return infos


def _ego_status(tab, samples, frames, t, s, can, name) -> tuple[np.ndarray, np.ndarray]:
    """(can_bus (18,), gt_ego_lcf_feat (9,)) as VAD writes them; CAN entries 0 without CAN.

    gt_ego_lcf_feat = (vx, vy, ax, ay, yaw rate, length, width, speed, curvature):
    vx, vy [m/s] and the yaw rate [rad/s] from the ego poses of this and the
    previous (else next) keyframe, in VAD's convention; ax, ay from CAN accel;
    speed [m/s] from CAN vel[0]; curvature [1/m] = 2 * steering / wheelbase from CAN
    (steering negated in Singapore, left-hand traffic).
    """
    pose = frames[t][1]
    j = t - 1 if t > 0 else t + 1
    lcf = np.zeros(9)
    if 0 <= j < len(samples):
        other = frames[j][1]
        yaw = float(_yaw(quat_to_matrix(np.asarray(pose["rotation"], float))))
        yaw_o = float(_yaw(quat_to_matrix(np.asarray(other["rotation"], float))))
        dt = 1e-6 * abs(samples[t]["timestamp"] - samples[j]["timestamp"]) or 0.5
        step = np.asarray(pose["translation"][:2], float) - np.asarray(
            other["translation"][:2], float
        )
        speed = float(np.linalg.norm(step)) / dt
        lcf[4] = float(wrap_angle(yaw - yaw_o if j < t else yaw_o - yaw)) / dt
        lcf[0], lcf[1] = speed * np.cos(yaw + np.pi / 2), speed * np.sin(yaw + np.pi / 2)
    lcf[5], lcf[6] = EGO_LENGTH, EGO_WIDTH
    vec = np.zeros(CAN_BUS_SIZE)
    if can is not None and can[0]:
        vec = can_bus_vector(can[0], int(s["timestamp"]))
        lcf[2:4] = vec[7:9]
        lcf[7] = float(_nearest(can[0], int(s["timestamp"]))["vel"][0])
        if can[1]:
            steering = float(_nearest(can[1], int(s["timestamp"]))["value"])
            if tab.location[name].startswith("singapore"):
                steering = -steering
            lcf[8] = 2 * steering / EGO_WHEELBASE
    return vec, lcf


# --- Occ3D coverage and the whole run --------------------------------------------------------


def occ3d_root(occ3d: str | os.PathLike) -> Path:
    """The data root whose ``gts/`` holds the Occ3D frames: ``occ3d`` or its parent."""
    path = Path(occ3d)
    if (path / "gts").is_dir():
        return path
    if path.name == "gts" and path.is_dir():
        return path.parent
    raise DataError(
        f"{path}: no Occ3D-nuScenes gts/ folder here (expected {path}/gts/<scene>/<token>/)"
    )


def check_occ3d(root: Path, infos: dict[str, list[dict]], split: str) -> None:
    """DataError unless every sample of ``infos`` has ``gts/<scene>/<token>/labels.npz``."""
    missing = [
        (scene, s["token"])
        for scene, samples in infos.items()
        for s in samples
        if not labels_path(root, scene, s["token"]).is_file()
    ]
    if missing:
        scenes = sorted({m[0] for m in missing})
        total = sum(len(v) for v in infos.values())
        raise DataError(
            f"{root / 'gts'}: does not cover the {split} split: {len(missing)} of {total} samples "
            f"in {len(scenes)} scene(s) lack labels.npz (e.g. {scenes[0]}/{missing[0][1]})"
        )


def tables_fingerprint(folder: Path, can_dir: Path | None) -> str:
    """A hash of the table files' names, sizes and modification times (and the CAN folder's)."""
    h = hashlib.sha1()
    paths = sorted(folder.glob("*.json"))
    if can_dir is not None:
        paths.append(can_dir)
    for p in paths:
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def _up_to_date(path: Path, meta: dict) -> bool:
    """True if ``path`` is an info pickle this converter wrote from the same inputs."""
    if not path.is_file():
        return False
    try:
        return safe_load(path).get("metadata") == meta  # plain data only, as every reader
    except Exception:  # noqa: BLE001 - an unreadable pickle is rewritten
        return False


def convert(
    tables_dir: str | os.PathLike,
    version: str,
    occ3d: str | os.PathLike,
    out_dir: str | os.PathLike,
    splits: list[str] | None = None,
    can_bus: str | os.PathLike | None = None,
    force: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Path]:
    """Convert the requested splits; return split name -> written info pickle path.

    Writes ``<out_dir>/nuscenes_infos_{train,val}_temporal_v3_scene.pkl``
    atomically (mini_train / mini_val are written as train / val, as VAD does),
    and links ``<out_dir>/gts`` to the Occ3D frames if ``out_dir`` has none. A
    pickle already written from the same tables, split and options is kept
    (``force`` rewrites it), so an interrupted run resumes with the next split.
    ``progress(stage, done, total)`` reports table reading (characters) and scenes converted.
    """
    report = progress or (lambda *_a: None)
    folder = version_dir(tables_dir, version)
    chosen = resolve_splits(folder, version, splits)
    occ_root = occ3d_root(occ3d)
    can_dir = None
    if can_bus is not None:
        can_dir = Path(can_bus)
        if (can_dir / "can_bus").is_dir():
            can_dir = can_dir / "can_bus"
        if not can_dir.is_dir() or not any(can_dir.glob("*_pose.json")):
            raise DataError(
                f"{can_bus}: no CAN bus expansion here (expected can_bus/scene-*_pose.json)"
            )
    out = Path(out_dir)
    fingerprint = tables_fingerprint(folder, can_dir)
    targets = {}
    for name, scenes in chosen.items():
        pickle_split = PICKLE_SPLIT.get(name, name)
        meta = {
            "version": version,
            "converter": CONVERTER_VERSION,
            "split": name,
            "scenes": len(scenes),
            "can_bus": can_dir is not None,
            "tables": fingerprint,
        }
        path = infos_path(out, pickle_split)
        if any(p == path for p, _m in targets.values()):
            raise DataError(
                f"splits {sorted(chosen)} would both write {path.name}: convert one at a time"
            )
        targets[name] = (path, meta)
    todo = {n: v for n, v in targets.items() if force or not _up_to_date(*v)}
    if todo:
        scene_names = {s for n in todo for s in chosen[n]}
        tab = load_tables(folder, version, scene_names, progress=report)
        for name, (path, meta) in todo.items():
            infos: dict[str, list[dict]] = {}
            members = set(chosen[name])
            ordered = [s for s in tab.scenes if s in members]
            for i, scene in enumerate(ordered):
                can = load_can_bus(can_dir, scene) if can_dir is not None else None
                infos[scene] = convert_scene(tab, scene, can)
                report(f"convert {name}", i + 1, len(ordered))
            check_occ3d(occ_root, infos, name)
            save_infos(path, infos, metadata=meta)
    _link_gts(out, occ_root)
    return {n: p for n, (p, _m) in targets.items()}


def _link_gts(out: Path, occ_root: Path) -> None:
    """Make ``<out>/gts`` point at the Occ3D frames (atomically) unless it exists."""
    link = out / "gts"
    if link.exists() or link.is_symlink() or out.resolve() == occ_root.resolve():
        return
    tmp = out / ".gts.link.tmp"
    tmp.unlink(missing_ok=True)
    os.symlink((occ_root / "gts").resolve(), tmp, target_is_directory=True)
    os.replace(tmp, link)


__all__ = ["Tables", "check_occ3d", "convert", "convert_scene", "load_tables", "resolve_splits"]
