"""Per-sample evaluation records: what one sample's planning produced, on disk.

A record is the expensive part of an evaluation (the forecast and every MPC
solve) reduced to plain numbers: for each row (a controller x occupancy source,
or a baseline) the planned trajectory and the solver's status. Metrics are
computed from records and the sample's ground truth, so an interrupted run
resumes by re-scoring the records already on disk (cheap) and computing only
the missing ones, and sharded runs (``--workers``, ``torchrun``) write disjoint
record files.

Layout under ``RESULTS_DIR``: ``records/<index:06d>.json``, one file per sample,
each written atomically (it exists complete or not at all); ``per_sample.jsonl``
is assembled from them at the end.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.errors import DataError

RECORD_VERSION = 1


@dataclass(frozen=True)
class RowRecord:
    """One row's plan for one sample.

    traj_lidar: (6, 2) [m] lidar-origin waypoints, current lidar frame.
    heading_ego: (6,) [rad] ego-frame heading of the plan (MPC state), or None (from the path).
    status / solve_time [s] / slack_max [m] / fallback / iterations: solver outcome (MPC rows).
    reference: the candidate the MPC refined (``PlanResult.reference``), MPC rows only.
    """

    traj_lidar: np.ndarray
    heading_ego: np.ndarray | None = None
    status: str = "ok"
    solve_time: float | None = None
    slack_max: float | None = None
    fallback: str | None = None
    iterations: int | None = None
    limit_hit: bool = False
    selected_mode: int | None = None
    reference: str | None = None  # the candidate an MPC row refined (PlanResult.reference)

    def __post_init__(self):
        traj = np.asarray(self.traj_lidar, dtype=np.float64)
        if traj.shape != (6, 2) or not np.all(np.isfinite(traj)):
            raise DataError(f"RowRecord.traj_lidar: expected finite (6, 2), got {traj.shape} "
                            f"(finite: {bool(np.all(np.isfinite(traj)))})")  # fmt: skip
        object.__setattr__(self, "traj_lidar", traj)
        if self.heading_ego is not None:
            h = np.asarray(self.heading_ego, dtype=np.float64)
            if h.shape != (6,) or not np.all(np.isfinite(h)):
                raise DataError(f"RowRecord.heading_ego: expected finite (6,), got {h.shape}")
            object.__setattr__(self, "heading_ego", h)

    def to_dict(self) -> dict[str, Any]:
        d = {
            "traj_lidar": self.traj_lidar.tolist(),
            "heading_ego": None if self.heading_ego is None else self.heading_ego.tolist(),
            "status": self.status, "solve_time": self.solve_time, "slack_max": self.slack_max,
            "fallback": self.fallback, "iterations": self.iterations,
            "limit_hit": self.limit_hit, "selected_mode": self.selected_mode,
            "reference": self.reference,
        }  # fmt: skip
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RowRecord:
        return cls(**{**d, "traj_lidar": np.asarray(d["traj_lidar"]),
                      "heading_ego": None if d.get("heading_ego") is None
                      else np.asarray(d["heading_ego"])})  # fmt: skip


@dataclass(frozen=True)
class SampleRecord:
    index: int
    scene: str
    token: str
    rows: dict[str, RowRecord]
    timings: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": RECORD_VERSION, "index": self.index, "scene": self.scene,
            "token": self.token, "rows": {k: r.to_dict() for k, r in self.rows.items()},
            "timings": {k: float(v) for k, v in self.timings.items()},
        }  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SampleRecord:
        if d.get("version") != RECORD_VERSION:
            raise DataError(f"record version {d.get('version')!r}, expected {RECORD_VERSION}")
        return cls(index=int(d["index"]), scene=d["scene"], token=d["token"],
                   rows={k: RowRecord.from_dict(v) for k, v in d["rows"].items()},
                   timings=dict(d.get("timings", {})))  # fmt: skip


def record_path(results_dir: Path, index: int) -> Path:
    return Path(results_dir) / "records" / f"{index:06d}.json"


def write_record(results_dir: Path, record: SampleRecord) -> None:
    atomic_write_text(record_path(results_dir, record.index), json.dumps(record.to_dict()))


def read_record(results_dir: Path, index: int) -> SampleRecord | None:
    """The record of sample ``index``, or None where none is on disk."""
    path = record_path(results_dir, index)
    if not path.is_file():
        return None
    try:
        return SampleRecord.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise DataError(f"{path}: unreadable evaluation record ({err}); delete it to recompute"
                        ) from None  # fmt: skip


def write_per_sample(results_dir: Path, indices: list[int]) -> Path:
    """Assemble ``per_sample.jsonl`` (one record a line, in sample order), atomically."""
    lines = []
    for i in indices:
        path = record_path(results_dir, i)
        if path.is_file():
            lines.append(json.dumps(json.loads(path.read_text()), allow_nan=False))
    out = Path(results_dir) / "per_sample.jsonl"
    atomic_write_text(out, "\n".join(lines) + ("\n" if lines else ""))
    return out


def finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)
