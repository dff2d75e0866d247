"""Read and write the on-disk formats: Occ3D ``labels.npz`` and the VAD/OccWorld info pickle.

Layout (``docs/data.md``)::

    <data_root>/gts/<scene_name>/<sample_token>/labels.npz   semantics, mask_lidar, mask_camera
    <data_root>/nuscenes_infos_{split}_temporal_v3_scene.pkl  {'infos': {scene: [sample, ...]}}

Every reader validates what it returns and raises :class:`occplan.errors.DataError`
with a message naming the file, the key and what was expected. Every writer is
atomic (:mod:`occplan.atomic`).
"""

from __future__ import annotations

import os
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from occplan.atomic import atomic_path
from occplan.constants import (
    CMD_LEFT,
    CMD_RIGHT,
    CMD_STRAIGHT,
    COMMAND_LATERAL_THRESHOLD,
    FREE,
    GRID_SHAPE,
    NUM_FUTURE,
)
from occplan.data.safe_pickle import safe_load
from occplan.errors import DataError

LABEL_KEYS: tuple[str, ...] = ("semantics", "mask_lidar", "mask_camera")
INFOS_FILENAME = "nuscenes_infos_{split}_temporal_v3_scene.pkl"
SPLITS: tuple[str, ...] = ("train", "val")
STATIC_GOAL = 9  # gt_agent_fut_goal of an agent that moves < 1 m over the horizon (VAD)


# --- occupancy labels ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class OccLabels:
    """One Occ3D frame in its own EGO frame (x forward, y left, z up), grid (X, Y, Z).

    semantics: uint8 (200, 200, 16), class ids 0..17 (17 = free).
    mask_lidar, mask_camera: uint8 (200, 200, 16), 0/1 visibility.
    """

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray

    def __post_init__(self) -> None:
        check_labels(self.semantics, self.mask_lidar, self.mask_camera, where="OccLabels")


def check_labels(
    semantics: np.ndarray, mask_lidar: np.ndarray, mask_camera: np.ndarray, where: str
) -> None:
    """Raise DataError unless the three arrays are uint8 (200, 200, 16) with valid values."""
    for name, arr in zip(LABEL_KEYS, (semantics, mask_lidar, mask_camera), strict=True):
        if not isinstance(arr, np.ndarray):
            raise DataError(f"{where}: '{name}' must be a numpy array, got {type(arr).__name__}")
        if arr.shape != GRID_SHAPE:
            raise DataError(f"{where}: '{name}' has shape {arr.shape}, expected {GRID_SHAPE}")
        if arr.dtype != np.uint8:
            raise DataError(f"{where}: '{name}' has dtype {arr.dtype}, expected uint8")
    top = int(semantics.max())
    if top > FREE:
        raise DataError(f"{where}: 'semantics' holds class id {top}, expected ids 0..{FREE}")
    for name, arr in (("mask_lidar", mask_lidar), ("mask_camera", mask_camera)):
        if int(arr.max()) > 1:
            raise DataError(f"{where}: '{name}' holds value {int(arr.max())}, expected 0/1")


def labels_path(data_root: str | os.PathLike, scene: str, token: str) -> Path:
    """``<data_root>/gts/<scene>/<token>/labels.npz``."""
    return Path(data_root) / "gts" / scene / token / "labels.npz"


def load_labels(path: str | os.PathLike) -> OccLabels:
    """Read and validate one ``labels.npz``; DataError names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: occupancy file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in LABEL_KEYS if k not in npz.files]
            if missing:
                raise DataError(
                    f"{path}: missing array(s) {missing}; expected {list(LABEL_KEYS)}, "
                    f"found {sorted(npz.files)}"
                )
            arrays = {k: npz[k] for k in LABEL_KEYS}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        if isinstance(err, DataError):
            raise
        raise DataError(f"{path}: not a readable .npz file ({err})") from None
    check_labels(arrays["semantics"], arrays["mask_lidar"], arrays["mask_camera"], where=str(path))
    return OccLabels(**arrays)


def save_labels(path: str | os.PathLike, labels: OccLabels) -> None:
    """Write ``labels`` as a compressed ``labels.npz`` (atomically, without an fsync of its
    own; parents are created)."""
    if not isinstance(labels, OccLabels):
        raise TypeError(f"save_labels expects OccLabels, got {type(labels).__name__}")
    path = Path(path)
    # no fsync per frame (it doubled the generation time): a caller writing many frames
    # flushes them at once (occplan.atomic.atomic_dir, as the generator's scenes do)
    with atomic_path(path, fsync=False) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(
                f,
                semantics=labels.semantics,
                mask_lidar=labels.mask_lidar,
                mask_camera=labels.mask_camera,
            )


# --- driving command ----------------------------------------------------------------


def command_from_traj(cum_xy_lidar: np.ndarray) -> np.ndarray:
    """One-hot command [right, left, straight] (float32 (3,)) from the step-6 position.

    cum_xy_lidar: (6, 2) cumulative lidar-origin positions [m] in the current lidar
    frame (x right, y forward). x >= 2 m -> right, x <= -2 m -> left, else straight.
    """
    x = float(np.asarray(cum_xy_lidar)[-1, 0])
    cmd = np.zeros(3, dtype=np.float32)
    if x >= COMMAND_LATERAL_THRESHOLD:
        cmd[CMD_RIGHT] = 1.0
    elif x <= -COMMAND_LATERAL_THRESHOLD:
        cmd[CMD_LEFT] = 1.0
    else:
        cmd[CMD_STRAIGHT] = 1.0
    return cmd


def agent_goal(fut: np.ndarray) -> np.ndarray:
    """VAD's goal class (N,) of agent futures ``fut`` (N, 6, 2) [m] per-step displacements.

    From the motion between the first and the last future position: 9 (static)
    where no component of it reaches 1 m, else its direction binned in 8 sectors
    of pi/4 counted from -pi (0..7; 8 only at exactly +pi). Float64 (N,).
    The motion is rounded to 1 um first (and -0 made +0): motion along an axis
    lies on a sector boundary, and without the rounding the float noise of two
    equivalent frame transforms would pick either side of it.
    """
    cum = np.cumsum(np.asarray(fut, dtype=np.float64), axis=1)
    diff = np.round(cum[:, -1] - cum[:, 0], 6) + 0.0
    static = diff.max(axis=1) < 1.0
    sector = (np.arctan2(diff[:, 1], diff[:, 0]) + np.pi) // (np.pi / 4)
    return np.where(static, STATIC_GOAL, sector)


# --- info pickle --------------------------------------------------------------------

# key -> (number of dims, trailing shape or None for "any"), per agent count N.
_AGENT_KEYS: dict[str, tuple[int, ...]] = {
    "gt_boxes": (7,),
    "gt_agent_fut_trajs": (2 * NUM_FUTURE,),
    "gt_agent_fut_masks": (NUM_FUTURE,),
    "gt_agent_fut_yaw": (NUM_FUTURE,),
    "gt_agent_lcf_feat": (9,),
    "gt_velocity": (2,),
    "gt_names": (),
    "valid_flag": (),
    "num_lidar_pts": (),
}
_OPTIONAL_AGENT_KEYS = ("gt_agent_fut_goal",)
REQUIRED_SAMPLE_KEYS: tuple[str, ...] = (
    "token",
    "gt_ego_fut_trajs",
    "gt_ego_fut_masks",
    "pose_mode",
    "ego2global_translation",
    "ego2global_rotation",
    "lidar2ego_translation",
    "lidar2ego_rotation",
    *_AGENT_KEYS,
)


def _array(sample: dict, key: str, where: str, shape: tuple, dtype_kind: str) -> np.ndarray:
    """Fetch ``sample[key]`` as an array of the given shape (None = any) and dtype kind."""
    try:
        arr = np.asarray(sample[key])
    except Exception as err:  # noqa: BLE001 - any conversion failure is a data error
        raise DataError(f"{where}: key '{key}' cannot be read as an array ({err})") from None
    bad = arr.ndim != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)
    )
    if bad:
        want = tuple("N" if s is None else s for s in shape)
        raise DataError(f"{where}: key '{key}' has shape {arr.shape}, expected {want}")
    if arr.dtype.kind not in dtype_kind and arr.size > 0:  # empty arrays may be float64
        raise DataError(f"{where}: key '{key}' has dtype {arr.dtype}, expected kind '{dtype_kind}'")
    return arr


def validate_sample(sample: Any, where: str) -> None:
    """Raise DataError unless ``sample`` is a complete, well-formed info sample dict."""
    if not isinstance(sample, dict):
        raise DataError(f"{where}: sample must be a dict, got {type(sample).__name__}")
    missing = [k for k in REQUIRED_SAMPLE_KEYS if k not in sample]
    if missing:
        raise DataError(f"{where}: missing required key(s) {missing}")
    if not isinstance(sample["token"], str) or not sample["token"]:
        raise DataError(f"{where}: key 'token' must be a non-empty str")
    where = f"{where} (token {sample['token']})"
    fut = _array(sample, "gt_ego_fut_trajs", where, (NUM_FUTURE, 2), "f")
    mask = _array(sample, "gt_ego_fut_masks", where, (NUM_FUTURE,), "fiub")
    if not np.all(np.isfinite(fut)):
        raise DataError(f"{where}: key 'gt_ego_fut_trajs' holds non-finite values")
    if not np.all((mask == 0) | (mask == 1)):
        raise DataError(f"{where}: key 'gt_ego_fut_masks' must hold only 0/1")
    cmd = _array(sample, "pose_mode", where, (3,), "fiub")
    if not (np.all((cmd == 0) | (cmd == 1)) and cmd.sum() == 1):
        raise DataError(
            f"{where}: key 'pose_mode' = {cmd.tolist()} is not one-hot "
            "(expected exactly one 1 in [right, left, straight])"
        )
    for key, n in (
        ("ego2global_translation", 3),
        ("ego2global_rotation", 4),
        ("lidar2ego_translation", 3),
        ("lidar2ego_rotation", 4),
    ):
        v = _array(sample, key, where, (n,), "fiu")
        if not np.all(np.isfinite(v)):
            raise DataError(f"{where}: key '{key}' holds non-finite values {v.tolist()}")
        if n == 4 and abs(float(np.linalg.norm(v)) - 1.0) > 1e-3:
            raise DataError(
                f"{where}: key '{key}' is not a unit quaternion (norm {np.linalg.norm(v):.4f})"
            )
    n_agents = None
    for key, trailing in _AGENT_KEYS.items():
        kinds = {"gt_names": "UO", "valid_flag": "b", "num_lidar_pts": "iu"}.get(key, "f")
        arr = _array(sample, key, where, (None, *trailing), kinds)
        if n_agents is None:
            n_agents = arr.shape[0]
        elif arr.shape[0] != n_agents:
            raise DataError(
                f"{where}: key '{key}' has {arr.shape[0]} rows, but 'gt_boxes' has {n_agents}"
            )
        if key != "gt_velocity" and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            # gt_velocity may hold NaN in real infos (read as 0, data-format.md)
            raise DataError(f"{where}: key '{key}' holds non-finite values")
    for key in _OPTIONAL_AGENT_KEYS:
        if key in sample:
            arr = _array(sample, key, where, (n_agents,), "fiu")
            if not np.all(np.isfinite(arr)):
                raise DataError(f"{where}: key '{key}' holds non-finite values")


def validate_infos(data: Any, where: str) -> dict[str, list[dict]]:
    """Validate a loaded info pickle; return its ``infos`` mapping ``{scene: [sample, ...]}``."""
    if not isinstance(data, dict) or "infos" not in data:
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise DataError(f"{where}: expected a dict with key 'infos', got {got}")
    infos = data["infos"]
    if not isinstance(infos, dict):
        raise DataError(
            f"{where}: 'infos' must map scene name -> list of samples, got {type(infos).__name__}"
        )
    if not infos:
        raise DataError(f"{where}: 'infos' holds no scenes")
    seen: dict[str, str] = {}
    for scene, samples in infos.items():
        if not isinstance(scene, str) or not isinstance(samples, list) or not samples:
            raise DataError(f"{where}: scene {scene!r} must be a str mapped to a non-empty list")
        for i, sample in enumerate(samples):
            validate_sample(sample, f"{where}: infos[{scene!r}][{i}]")
            token = sample["token"]
            if token in seen:
                raise DataError(f"{where}: infos[{scene!r}][{i}] (token {token}): the token is "
                                f"used more than once (also in scene {seen[token]!r})")
            seen[token] = scene
        validate_scene_order(samples, f"{where}: scene {scene!r}")
    return infos


def validate_scene_order(samples: list[dict], where: str) -> None:
    """Raise DataError unless a scene's samples are in time order: ``timestamp`` and
    ``frame_idx`` strictly increasing where present, and ``prev`` / ``next`` (where present)
    linking each sample to its neighbours ('' at the scene's ends)."""
    for key in ("timestamp", "frame_idx"):
        if not all(key in s for s in samples):
            continue
        values = [s[key] for s in samples]
        for i in range(1, len(values)):
            try:
                ok = float(values[i]) > float(values[i - 1])
            except (TypeError, ValueError):
                raise DataError(f"{where}: [{i}] (token {samples[i]['token']}): '{key}' "
                                f"{values[i]!r} is not a number") from None
            if not ok:
                raise DataError(f"{where}: [{i}] (token {samples[i]['token']}): '{key}' "
                                f"{values[i]} does not increase (previous {values[i - 1]}): "
                                "the samples are not in time order")
    for i, s in enumerate(samples):
        for key, j in (("prev", i - 1), ("next", i + 1)):
            if key not in s:
                continue
            want = samples[j]["token"] if 0 <= j < len(samples) else ""
            if s[key] != want:
                raise DataError(f"{where}: [{i}] (token {s['token']}): '{key}' is {s[key]!r}, "
                                f"but the neighbouring sample is {want!r}: links inconsistent")


def load_infos_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate an info pickle; return the whole top-level dict (``infos`` + extras)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: info pickle not found")
    data = safe_load(path)  # admits plain data only: a pickle can run code (docs/data.md)
    validate_infos(data, str(path))
    return data


def scene_kinds(data: dict[str, Any]) -> dict[str, str]:
    """{scene name: scenario kind} of a loaded info pickle (:func:`load_infos_file`).

    Synthetic datasets record each scene's kind in ``metadata["scenarios"]``
    (``occplan data synth``); real data (nuScenes) records none, and the result is empty.
    Raises DataError when the record is there but is not a mapping of strings.
    """
    meta = data.get("metadata")
    kinds = meta.get("scenarios") if isinstance(meta, dict) else None
    if kinds is None:
        return {}
    if not isinstance(kinds, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in kinds.items()
    ):
        raise DataError("info pickle: metadata['scenarios'] must map scene names to kind names")
    return dict(kinds)


def load_infos(path: str | os.PathLike) -> dict[str, list[dict]]:
    """Read and validate an info pickle; return ``{scene_name: [sample, ...]}`` in time order."""
    return load_infos_file(path)["infos"]


def save_infos(
    path: str | os.PathLike, infos: dict[str, list[dict]], metadata: dict | None = None
) -> None:
    """Validate and write ``{'infos': infos, 'metadata': metadata}`` atomically."""
    data: dict[str, Any] = {"infos": infos}
    if metadata is not None:
        data["metadata"] = metadata
    validate_infos(data, str(path))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            pickle.dump(data, f, protocol=pickle.HIGHEST_PROTOCOL)


def infos_path(data_root: str | os.PathLike, split: str) -> Path:
    """``<data_root>/nuscenes_infos_{split}_temporal_v3_scene.pkl``."""
    if split not in SPLITS:
        raise DataError(f"split must be one of {SPLITS}, got {split!r}")
    return Path(data_root) / INFOS_FILENAME.format(split=split)


def one_hot_index(cmd: np.ndarray) -> int:
    """Index (0 right, 1 left, 2 straight) of a one-hot command."""
    return int(np.argmax(np.asarray(cmd)))


__all__ = [
    "CMD_STRAIGHT",
    "LABEL_KEYS",
    "OccLabels",
    "agent_goal",
    "check_labels",
    "command_from_traj",
    "infos_path",
    "labels_path",
    "load_infos",
    "load_infos_file",
    "load_labels",
    "one_hot_index",
    "save_infos",
    "save_labels",
    "validate_infos",
    "validate_sample",
    "validate_scene_order",
]
