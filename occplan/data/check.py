"""Validate a dataset (real or synthetic) and summarise it."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occplan.constants import CLASS_NAMES, COMMAND_NAMES, KEYFRAME_DT, NUM_CLASSES
from occplan.data.dataset import CLEAN_WINDOW, OCCWORLD_WINDOW
from occplan.data.formats import labels_path, load_infos_file, load_labels
from occplan.errors import DataError

# [m/s] lower edges of the ego speed histogram bins; the last bin is open-ended
SPEED_BIN_EDGES = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0)
ALL_SCENES = "all"  # speed-histogram key of scenes without a scenario kind (real data)


@dataclass
class DatasetSummary:
    """What ``check_dataset`` found; histograms are counts."""

    num_scenes: int
    num_samples: int
    windows_clean: int
    windows_occworld: int
    class_voxels: np.ndarray  # int64 (18,) voxels per class over all checked frames
    commands: np.ndarray  # int64 (3,) samples per command [right, left, straight]
    agents: Counter = field(default_factory=Counter)  # annotated boxes per gt_name
    scenarios: Counter = field(default_factory=Counter)  # scenes per scenario kind (synthetic)
    layouts: Counter = field(default_factory=Counter)
    attempts: Counter = field(default_factory=Counter)  # scenes per number of expert draws
    frames_checked: int = 0
    mask_lidar_share: float = 0.0  # mean share of voxels visible to the lidar
    mask_camera_share: float = 0.0
    bytes_on_disk: int = 0  # sum of file sizes under gts/ and the info pickle
    # scenario kind (ALL_SCENES without one) -> int64 (len(SPEED_BIN_EDGES),) samples per
    # ego speed bin; speed = first future displacement / 0.5 s, samples with a valid one
    speeds: dict = field(default_factory=dict)


def check_dataset(
    data_root: str | os.PathLike,
    infos_path: str | os.PathLike,
    every: int = 1,
    progress: Callable[[int], None] | None = None,
) -> DatasetSummary:
    """Validate the info pickle and every ``every``-th labels file; DataError on the first fault."""
    data_root, infos_path = Path(data_root), Path(infos_path)
    if every < 1:
        raise DataError(f"every must be >= 1, got {every}")
    data = load_infos_file(infos_path)
    infos = data["infos"]
    meta = data.get("metadata") or {}
    # one validation for the check and the dataset: load_infos_file (formats.validate_infos)
    classes = np.zeros(NUM_CLASSES, dtype=np.int64)
    commands = np.zeros(3, dtype=np.int64)
    kinds = meta.get("scenarios") or {}
    speeds: dict[str, np.ndarray] = {}
    agents: Counter = Counter()
    n_checked, lidar_share, camera_share, size = 0, 0.0, 0.0, infos_path.stat().st_size
    k = 0
    for scene, samples in infos.items():
        hist = speeds.setdefault(
            str(kinds.get(scene, ALL_SCENES)), np.zeros(len(SPEED_BIN_EDGES), dtype=np.int64)
        )
        for s in samples:
            commands[int(np.argmax(s["pose_mode"]))] += 1
            if float(np.asarray(s["gt_ego_fut_masks"]).reshape(-1)[0]) > 0:
                step = np.asarray(s["gt_ego_fut_trajs"], dtype=np.float64).reshape(-1, 2)[0]
                v = float(np.hypot(*step)) / KEYFRAME_DT
                hist[int(np.searchsorted(SPEED_BIN_EDGES, v, side="right")) - 1] += 1
            agents.update(str(n) for n in np.asarray(s["gt_names"]).reshape(-1))
            path = labels_path(data_root, scene, s["token"])
            if k % every == 0:
                lab = load_labels(path)
                classes += np.bincount(lab.semantics.ravel(), minlength=NUM_CLASSES)
                lidar_share += float(lab.mask_lidar.mean())
                camera_share += float(lab.mask_camera.mean())
                n_checked += 1
            elif not path.is_file():
                raise DataError(f"{path}: occupancy file not found")
            size += path.stat().st_size
            k += 1
            if progress is not None:
                progress(k)
    lengths = [len(v) for v in infos.values()]
    return DatasetSummary(
        num_scenes=len(infos),
        num_samples=sum(lengths),
        windows_clean=sum(max(0, n - CLEAN_WINDOW + 1) for n in lengths),
        windows_occworld=sum(max(0, n - OCCWORLD_WINDOW + 1) for n in lengths),
        class_voxels=classes,
        commands=commands,
        agents=agents,
        scenarios=Counter((meta.get("scenarios") or {}).values()),
        layouts=Counter((meta.get("layouts") or {}).values()),
        attempts=Counter((meta.get("attempts") or {}).values()),
        frames_checked=n_checked,
        mask_lidar_share=lidar_share / max(n_checked, 1),
        mask_camera_share=camera_share / max(n_checked, 1),
        bytes_on_disk=size,
        speeds=speeds,
    )


def format_summary(s: DatasetSummary) -> str:
    """Human-readable multi-line summary."""
    lines = [
        f"scenes: {s.num_scenes}  samples: {s.num_samples}  frames checked: {s.frames_checked}",
        f"windows: clean {s.windows_clean}  occworld {s.windows_occworld}",
        f"size: {s.bytes_on_disk / 1e6:.1f} MB (labels.npz files + info pickle)",
        f"visible voxels: mask_lidar {100 * s.mask_lidar_share:.1f}%  "
        f"mask_camera {100 * s.mask_camera_share:.1f}%",
        "class histogram (voxels, % of all; % of occupied):",
    ]
    total = max(int(s.class_voxels.sum()), 1)
    occupied = max(int(s.class_voxels[:-1].sum()), 1)
    for c, name in enumerate(CLASS_NAMES):
        n = int(s.class_voxels[c])
        occ = f"{100 * n / occupied:6.2f}%" if c < len(CLASS_NAMES) - 1 else "      -"
        lines.append(f"  {c:2d} {name:<21s} {n:>12d} {100 * n / total:7.3f}% {occ}")
    absent = [CLASS_NAMES[c] for c in range(NUM_CLASSES) if s.class_voxels[c] == 0]
    lines.append(f"  classes absent: {absent if absent else 'none'}")
    n = max(int(s.commands.sum()), 1)
    lines.append(
        "command histogram: "
        + "  ".join(
            f"{c} {int(v)} ({100 * v / n:.1f}%)"
            for c, v in zip(COMMAND_NAMES, s.commands, strict=True)
        )
    )
    if s.scenarios:
        m = sum(s.scenarios.values())
        lines.append(
            "scenario histogram: "
            + "  ".join(f"{k} {v} ({100 * v / m:.1f}%)" for k, v in sorted(s.scenarios.items()))
        )
    if s.layouts:
        lines.append("layouts: " + "  ".join(f"{k} {v}" for k, v in sorted(s.layouts.items())))
    if s.attempts:
        lines.append(
            "expert draws per scene (1 = first draw passed every check): "
            + "  ".join(f"{k}: {v}" for k, v in sorted(s.attempts.items()))
        )
    if s.speeds:
        edges = SPEED_BIN_EDGES
        labels = [f"{lo:g}-{hi:g}" for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
        labels.append(f">={edges[-1]:g}")
        width = max(len(k) for k in s.speeds)
        lines.append("ego speed histogram (samples per speed bin [m/s], per scenario kind):")
        lines.append(f"  {'kind':<{width}s} " + " ".join(f"{lab:>6s}" for lab in labels))
        for kind, hist in sorted(s.speeds.items()):
            lines.append(f"  {kind:<{width}s} " + " ".join(f"{int(n):>6d}" for n in hist))
    lines.append("annotated boxes: " + "  ".join(f"{k} {v}" for k, v in sorted(s.agents.items())))
    return "\n".join(lines)
