"""Write the synthetic world's scenes as nuScenes metadata tables (the v1.0 JSON schema).

The thirteen tables of a nuScenes download (``scene``, ``sample``,
``sample_data``, ``ego_pose``, ``calibrated_sensor``, ``sensor``,
``sample_annotation``, ``instance``, ``category``, ``attribute``,
``visibility``, ``log``, ``map``; field names and types as in nuscenes-devkit's
``docs/schema_nuscenes.md``) go to ``<out>/<version>/``, with a devkit-style
``splits.json`` naming the scenes of the split. Sample tokens are the info
pickle's tokens, so the Occ3D ``gts/<scene>/<token>/`` folders of the same
dataset serve both. Poses are GLOBAL, quaternions (w, x, y, z), box sizes
(w, l, h) [m], timestamps [us], as in the real tables.

What the synthetic world has no counterpart for is written with fixed, plausible
values: camera and radar extrinsics, camera intrinsics, one log per scene in
``boston-seaport`` (right-hand traffic), visibility level 4. A track (one
``instance``) is a run of consecutive keyframes in which an agent is annotated,
so ``prev`` / ``next`` always link neighbouring keyframes. Optional non-key
``sample_data`` sweeps (ego poses interpolated between keyframes) give the
tables the row counts of a real download for benchmarks.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

import numpy as np

from occplan.atomic import atomic_dir
from occplan.constants import KEYFRAME_DT
from occplan.data.nuscenes.tables import LIDARSEG_ORDER, TABLE_NAMES
from occplan.data.synthetic.generate import GeneratedScene
from occplan.errors import DataError
from occplan.geometry import quat_yaw, wrap_angle, yaw_to_quat

SYNTHETIC_VERSION = "v1.0-synthetic"
# synthetic agent name (mmdet3d detection name) -> the nuScenes category it is written as
AGENT_CATEGORY: dict[str, str] = {
    "pedestrian": "human.pedestrian.adult",
    "barrier": "movable_object.barrier",
    "traffic_cone": "movable_object.trafficcone",
    "bicycle": "vehicle.bicycle",
    "bus": "vehicle.bus.rigid",
    "car": "vehicle.car",
    "construction_vehicle": "vehicle.construction",
    "motorcycle": "vehicle.motorcycle",
    "trailer": "vehicle.trailer",
    "truck": "vehicle.truck",
}
ATTRIBUTES: tuple[str, ...] = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider",
    "cycle.without_rider", "pedestrian.sitting_lying_down", "pedestrian.standing",
    "pedestrian.moving",
)  # fmt: skip
VISIBILITY: tuple[tuple[str, str], ...] = (
    ("v0-40", "visibility of whole object is between 0 and 40%"),
    ("v40-60", "visibility of whole object is between 40 and 60%"),
    ("v60-80", "visibility of whole object is between 60 and 80%"),
    ("v80-100", "visibility of whole object is between 80 and 100%"),
)
MOVING_SPEED = 0.5  # [m/s] an agent faster than this gets a '.moving' attribute
# channel -> (modality, translation [m] in the ego frame, yaw [rad] of the mount, sweeps per 0.5 s)
SENSORS: dict[str, tuple[str, tuple[float, float, float], float, int]] = {
    "LIDAR_TOP": ("lidar", (0.943713, 0.0, 1.84023), -np.pi / 2, 10),
    "CAM_FRONT": ("camera", (1.70, 0.0, 1.51), 0.0, 6),
    "CAM_FRONT_RIGHT": ("camera", (1.55, -0.49, 1.49), -0.96, 6),
    "CAM_FRONT_LEFT": ("camera", (1.52, 0.49, 1.51), 0.96, 6),
    "CAM_BACK": ("camera", (0.03, 0.0, 1.57), np.pi, 6),
    "CAM_BACK_LEFT": ("camera", (1.04, 0.48, 1.56), 1.92, 6),
    "CAM_BACK_RIGHT": ("camera", (1.03, -0.48, 1.59), -1.92, 6),
    "RADAR_FRONT": ("radar", (3.41, 0.0, 0.50), 0.0, 6),
    "RADAR_FRONT_LEFT": ("radar", (2.42, 0.80, 0.78), 1.54, 6),
    "RADAR_FRONT_RIGHT": ("radar", (2.42, -0.80, 0.78), -1.54, 6),
    "RADAR_BACK_LEFT": ("radar", (-0.56, 0.61, 0.53), 3.05, 6),
    "RADAR_BACK_RIGHT": ("radar", (-0.56, -0.61, 0.53), -3.05, 6),
}
CAMERA_INTRINSIC = [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]
IMAGE_SIZE = (1600, 900)  # width, height [px]
LOCATION = "boston-seaport"


def token(*parts: object) -> str:
    """A 32-hex-digit token, deterministic in ``parts`` (nuScenes tokens are 32 hex digits)."""
    return hashlib.sha1("/".join(str(p) for p in parts).encode()).hexdigest()[:32]


def _camera_rotation(yaw: float) -> list[float]:
    """Quaternion (w, x, y, z) of a camera (optical frame x right, y down, z forward) in the ego
    frame, looking along ego heading ``yaw`` [rad]: rotation about +z by yaw after the fixed
    optical -> ego mapping (z_opt -> x_ego, x_opt -> -y_ego, y_opt -> -z_ego)."""
    base = np.array([0.5, -0.5, 0.5, -0.5])  # the fixed mapping: 120 deg about (-1, 1, -1)
    qz = yaw_to_quat(yaw)
    w0, x0, y0, z0 = qz
    w1, x1, y1, z1 = base
    q = np.array(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ]
    )
    return q.tolist()


class _TableWriter:
    """Streams the rows of one JSON table (a list of objects) to a file."""

    def __init__(self, f: IO[str]) -> None:
        self.f, self.n = f, 0
        f.write("[")

    def write(self, row: dict) -> None:
        self.f.write(",\n" if self.n else "\n")
        self.f.write(json.dumps(row))
        self.n += 1

    def close(self) -> None:
        self.f.write("\n]\n")


def write_tables(
    out_dir: str | os.PathLike,
    scenes: Iterable[GeneratedScene],
    splits: dict[str, list[str]],
    version: str = SYNTHETIC_VERSION,
    sweeps: bool = False,
) -> Path:
    """Write ``scenes`` as the nuScenes tables ``<out_dir>/<version>/*.json``; return that folder.

    ``splits`` maps split name -> scene names (written as ``splits.json``).
    ``sweeps``: also write the non-key sample_data of every channel (the real
    rates: lidar 20 Hz, cameras 12 Hz, radars 13 Hz) with interpolated ego poses.
    The folder appears complete or not at all.
    """
    out = Path(out_dir) / version
    with atomic_dir(out) as tmp:
        files = {n: open(tmp / f"{n}.json", "w", encoding="utf-8") for n in TABLE_NAMES}
        try:
            w = {n: _TableWriter(f) for n, f in files.items()}
            _write_static(w)
            names = []
            for sc in scenes:
                _write_scene(w, sc, sweeps)
                names.append(sc.name)
            w["map"].write(
                {
                    "token": token("map", LOCATION),
                    "log_tokens": [token("log", n) for n in names],
                    "category": "semantic_prior",
                    "filename": f"maps/{token('map', LOCATION)}.png",
                }
            )
            for t in w.values():
                t.close()
        finally:
            for f in files.values():
                f.close()
        unknown = sorted({n for v in splits.values() for n in v} - set(names))
        if unknown:
            raise DataError(f"splits name scene(s) {unknown[:3]} that were not written")
        (tmp / "splits.json").write_text(json.dumps(splits, indent=1), encoding="utf-8")
    return out


def _write_static(w: dict[str, _TableWriter]) -> None:
    for i, name in enumerate(LIDARSEG_ORDER):
        w["category"].write(
            {"token": token("category", name), "name": name, "description": name, "index": i}
        )
    for name in ATTRIBUTES:
        w["attribute"].write({"token": token("attribute", name), "name": name, "description": ""})
    for i, (level, text) in enumerate(VISIBILITY):
        w["visibility"].write({"token": str(i + 1), "level": level, "description": text})
    for channel, (modality, *_rest) in SENSORS.items():
        w["sensor"].write(
            {"token": token("sensor", channel), "channel": channel, "modality": modality}
        )


def _interp_pose(t0: dict, t1: dict, u: float) -> tuple[list[float], list[float]]:
    """Ego pose a fraction ``u`` of the way from keyframe pose t0 to t1 (linear, yaw-only)."""
    p = (1 - u) * np.asarray(t0["translation"]) + u * np.asarray(t1["translation"])
    y0, y1 = float(quat_yaw(t0["rotation"])), float(quat_yaw(t1["rotation"]))
    yaw = y0 + u * float(wrap_angle(y1 - y0))
    return p.tolist(), yaw_to_quat(yaw).tolist()


def _write_scene(w: dict[str, _TableWriter], sc: GeneratedScene, sweeps: bool) -> None:
    name, infos = sc.name, sc.infos
    scene_token = infos[0]["scene_token"]
    log_token = token("log", name)
    w["log"].write(
        {
            "token": log_token,
            "logfile": f"{name}-log",
            "vehicle": "synthetic",
            "date_captured": "2018-08-01",
            "location": LOCATION,
        }
    )
    w["scene"].write(
        {
            "token": scene_token,
            "log_token": log_token,
            "nbr_samples": len(infos),
            "first_sample_token": infos[0]["token"],
            "last_sample_token": infos[-1]["token"],
            "name": name,
            "description": f"synthetic {sc.kind} ({sc.layout})",
        }
    )
    calib = {}
    for channel, (modality, trans, yaw, _n) in SENSORS.items():
        calib[channel] = token("calibrated_sensor", name, channel)
        if channel == "LIDAR_TOP":  # the info pickle's extrinsics, exactly
            trans_l = [float(v) for v in infos[0]["lidar2ego_translation"]]
            rot_l = [float(v) for v in infos[0]["lidar2ego_rotation"]]
        else:
            trans_l = list(trans)
            rot_l = _camera_rotation(yaw) if modality == "camera" else yaw_to_quat(yaw).tolist()
        w["calibrated_sensor"].write(
            {
                "token": calib[channel],
                "sensor_token": token("sensor", channel),
                "translation": trans_l,
                "rotation": rot_l,
                "camera_intrinsic": CAMERA_INTRINSIC if modality == "camera" else [],
            }
        )
    poses = [
        {
            "translation": [float(v) for v in s["ego2global_translation"]],
            "rotation": [float(v) for v in s["ego2global_rotation"]],
        }
        for s in infos
    ]
    n = len(infos)
    for t, s in enumerate(infos):
        w["sample"].write(
            {
                "token": s["token"],
                "timestamp": int(s["timestamp"]),
                "prev": infos[t - 1]["token"] if t > 0 else "",
                "next": infos[t + 1]["token"] if t + 1 < n else "",
                "scene_token": scene_token,
            }
        )
    # --- sample_data + ego_pose, one chain per channel
    for channel, (modality, _trans, _yaw, per_key) in SENSORS.items():
        rows = []  # (token, sample index, timestamp, is_key, pose)
        for t, s in enumerate(infos):
            ts = int(s["timestamp"])
            rows.append((token("sd", name, channel, t, 0), t, ts, True, poses[t]))
            if sweeps and t + 1 < n:
                for k in range(1, per_key):
                    u = k / per_key
                    tr, rot = _interp_pose(poses[t], poses[t + 1], u)
                    ts_k = ts + int(round(u * KEYFRAME_DT * 1e6))
                    rows.append(
                        (
                            token("sd", name, channel, t, k),
                            t + 1,
                            ts_k,
                            False,
                            {"translation": tr, "rotation": rot},
                        )
                    )
        ext = {"lidar": "pcd.bin", "radar": "pcd", "camera": "jpg"}[modality]
        for i, (tok, t, ts, key, pose) in enumerate(rows):
            pose_token = token("ego_pose", tok)
            w["ego_pose"].write(
                {
                    "token": pose_token,
                    "timestamp": ts,
                    "rotation": pose["rotation"],
                    "translation": pose["translation"],
                }
            )
            folder = "samples" if key else "sweeps"
            width, height = IMAGE_SIZE if modality == "camera" else (0, 0)
            w["sample_data"].write(
                {
                    "token": tok,
                    "sample_token": infos[t]["token"],
                    "ego_pose_token": pose_token,
                    "calibrated_sensor_token": calib[channel],
                    "timestamp": ts,
                    "fileformat": ext.split(".")[0],
                    "is_key_frame": key,
                    "height": height,
                    "width": width,
                    "filename": f"{folder}/{channel}/{name}__{channel}__{ts}.{ext}",
                    "prev": rows[i - 1][0] if i > 0 else "",
                    "next": rows[i + 1][0] if i + 1 < len(rows) else "",
                }
            )
    _write_annotations(w, sc)


def _tracks(sc: GeneratedScene) -> Iterator[tuple[int, list[int]]]:
    """(agent index, keyframes) for every run of consecutive keyframes an agent is annotated in."""
    runs: dict[int, list[int]] = {}
    for t, ann in enumerate(sc.annotations):
        for a in ann.agent.tolist():
            run = runs.get(a)
            if run is not None and run[-1] == t - 1:
                run.append(t)
            else:
                if run is not None:
                    yield a, run
                runs[a] = [t]
    yield from runs.items()


def _write_annotations(w: dict[str, _TableWriter], sc: GeneratedScene) -> None:
    """instance rows per track, then sample_annotation rows keyframe by keyframe (agent order)."""
    name, infos, agents = sc.name, sc.infos, sc.sim.agents
    links: dict[
        tuple[int, int], tuple[str, str, str]
    ] = {}  # (frame, agent) -> instance, prev, next
    for a, frames in _tracks(sc):
        inst = token("instance", name, a, frames[0])
        toks = [token("ann", name, a, t) for t in frames]
        w["instance"].write(
            {
                "token": inst,
                "category_token": token("category", AGENT_CATEGORY[agents[a].name]),
                "nbr_annotations": len(frames),
                "first_annotation_token": toks[0],
                "last_annotation_token": toks[-1],
            }
        )
        for j, t in enumerate(frames):
            prev = toks[j - 1] if j > 0 else ""
            links[t, a] = (inst, prev, toks[j + 1] if j + 1 < len(frames) else "")
    for t, ann in enumerate(sc.annotations):
        for i, a in enumerate(ann.agent.tolist()):
            ag = agents[a]
            inst, prev, nxt = links[t, a]
            speed = float(np.linalg.norm(sc.sim.agent_vel[t, a]))
            w["sample_annotation"].write(
                {
                    "token": token("ann", name, a, t),
                    "sample_token": infos[t]["token"],
                    "instance_token": inst,
                    "visibility_token": str(len(VISIBILITY)),
                    "attribute_tokens": _attributes(ag.name, speed),
                    "translation": [float(v) for v in ann.center[i]],
                    "size": [float(ag.w), float(ag.l), float(ag.h)],
                    "rotation": yaw_to_quat(float(ann.yaw[i])).tolist(),
                    "prev": prev,
                    "next": nxt,
                    "num_lidar_pts": int(ann.num_lidar_pts[i]),
                    "num_radar_pts": 0,
                }
            )


def _attributes(name: str, speed: float) -> list[str]:
    """Attribute tokens of an agent moving at ``speed`` [m/s] (none for barriers and cones)."""
    moving = speed > MOVING_SPEED
    if name == "pedestrian":
        attr = "pedestrian.moving" if moving else "pedestrian.standing"
    elif name in ("bicycle", "motorcycle"):
        attr = "cycle.with_rider"
    elif name in ("barrier", "traffic_cone"):
        return []
    else:
        attr = "vehicle.moving" if moving else "vehicle.parked"
    return [token("attribute", attr)]


def write_can_bus(out_dir: str | os.PathLike, scenes: Iterable[GeneratedScene]) -> Path:
    """Write the CAN bus expansion's ``pose`` and ``steeranglefeedback`` messages of ``scenes``.

    ``<out_dir>/can_bus/<scene>_pose.json``: one message per keyframe (the real
    bus runs at 50 Hz) with utime [us], pos [m] and orientation (w, x, y, z) of the
    ego, vel [m/s], accel [m/s^2] and rotation_rate [rad/s] in the ego frame;
    ``<scene>_steeranglefeedback.json``: utime and value, written so that VAD's
    curvature rule (2 * value / wheelbase) gives the ego's path curvature [1/m].
    Returns the ``can_bus`` folder; each file is written atomically.
    """
    from occplan.atomic import atomic_write_text
    from occplan.constants import EGO_WHEELBASE

    out = Path(out_dir) / "can_bus"
    for sc in scenes:
        ego = sc.sim.ego  # (F, 4) x, y, yaw, speed, world frame
        speed = ego[:, 3]
        yaw_rate = np.gradient(np.unwrap(ego[:, 2]), KEYFRAME_DT) if len(ego) > 1 else ego[:, 2] * 0
        accel = np.gradient(speed, KEYFRAME_DT) if len(ego) > 1 else speed * 0
        pose, steer = [], []
        for t, s in enumerate(sc.infos):
            utime = int(s["timestamp"])
            pose.append(
                {
                    "utime": utime,
                    "pos": [float(v) for v in s["ego2global_translation"]],
                    "orientation": [float(v) for v in s["ego2global_rotation"]],
                    "vel": [float(speed[t]), 0.0, 0.0],
                    "accel": [float(accel[t]), float(speed[t] * yaw_rate[t]), 9.81],
                    "rotation_rate": [0.0, 0.0, float(yaw_rate[t])],
                }
            )
            kappa = float(yaw_rate[t] / speed[t]) if speed[t] > 0.1 else 0.0
            steer.append({"utime": utime, "value": kappa * EGO_WHEELBASE / 2})
        atomic_write_text(out / f"{sc.name}_pose.json", json.dumps(pose))
        atomic_write_text(out / f"{sc.name}_steeranglefeedback.json", json.dumps(steer))
    return out


__all__ = ["SYNTHETIC_VERSION", "write_can_bus", "write_tables"]
