"""occplan data: Occ3D / info-pickle I/O, typed containers, windowed dataset, synthetic world.

``WindowDataset`` and ``PlanningSample`` are imported lazily (they pull in torch).
"""

from occplan.data.formats import (
    OccLabels,
    command_from_traj,
    infos_path,
    labels_path,
    load_infos,
    load_labels,
    save_infos,
    save_labels,
)
from occplan.data.types import AgentSet, EgoPose, OccupancySequence, Trajectory

_LAZY = {"WindowDataset", "PlanningSample", "TorchWindowDataset"}


def __getattr__(name: str):
    if name in _LAZY:
        from occplan.data import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module 'occplan.data' has no attribute {name!r}")


__all__ = [
    "AgentSet",
    "EgoPose",
    "OccLabels",
    "OccupancySequence",
    "PlanningSample",
    "TorchWindowDataset",
    "Trajectory",
    "WindowDataset",
    "command_from_traj",
    "infos_path",
    "labels_path",
    "load_infos",
    "load_labels",
    "save_infos",
    "save_labels",
]
