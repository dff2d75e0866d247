"""Single occupancy frames of a split, for the tokenizer stage and the token cache.

A split is an info pickle plus its ``gts/`` tree (``docs/data.md``).
:func:`list_frames` enumerates every keyframe once, in scene / time order;
:class:`FrameDataset` loads one ``labels.npz`` per item as an int64
(X, Y, Z) tensor of class ids (ego frame of that sample).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from occplan.data.formats import labels_path, load_infos, load_labels
from occplan.errors import DataError


@dataclass(frozen=True)
class FrameRef:
    """One keyframe: its scene, sample token and labels file."""

    scene: str
    token: str
    path: Path

    @property
    def key(self) -> str:
        """``scene/token``: the frame's identity in caches."""
        return f"{self.scene}/{self.token}"


def list_frames(data_root: str | os.PathLike, infos_path: str | os.PathLike) -> list[FrameRef]:
    """Every keyframe of the info pickle, scenes in file order, samples in time order."""
    infos = load_infos(infos_path)
    frames = [
        FrameRef(scene, sample["token"], labels_path(data_root, scene, sample["token"]))
        for scene, samples in infos.items()
        for sample in samples
    ]
    missing = [f.path for f in frames if not f.path.is_file()]
    if missing:
        raise DataError(
            f"{infos_path}: {len(missing)} of {len(frames)} occupancy files are missing under "
            f"data root {data_root} (first: {missing[0]}); do --data-root and --infos match?"
        )
    return frames


def check_frames_match(
    frames: list[FrameRef], grid_shape: tuple[int, int, int], num_classes: int, where: str
) -> None:
    """Raise DataError when the data's grid or class ids do not fit the model config."""
    if not frames:
        raise DataError(f"{where}: the split holds no frames")
    labels = load_labels(frames[0].path).semantics
    if tuple(labels.shape) != tuple(grid_shape):
        raise DataError(
            f"{frames[0].path}: grid {tuple(labels.shape)} does not match the model config's "
            f"tokenizer.grid_shape {tuple(grid_shape)}"
        )
    if int(labels.max()) >= num_classes:
        raise DataError(
            f"{frames[0].path}: class id {int(labels.max())} is outside the model config's "
            f"{num_classes} classes"
        )


class FrameDataset(Dataset):
    """``dataset[i]`` = (X, Y, Z) int64 class ids of ``frames[i]``."""

    def __init__(self, frames: list[FrameRef]) -> None:
        if not frames:
            raise DataError("FrameDataset: no frames")
        self.frames = list(frames)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> torch.Tensor:
        sem = load_labels(self.frames[i].path).semantics
        return torch.from_numpy(sem.astype(np.int64))
