"""Validated, streaming reading of the nuScenes metadata tables (JSON), without nuscenes-devkit.

A nuScenes version folder (``<dataroot>/v1.0-trainval/``) holds one JSON file per
table, each a list of records (``docs/schema_nuscenes.md`` of nuscenes-devkit).
The large ones (``sample_data``, ``ego_pose``, ``sample_annotation``: about
1.2 GB of the 1.3 GB of v1.0-trainval) are parsed one record at a time by
:func:`iter_records`, so a caller keeps only the records and fields it needs.
Every fault is a :class:`occplan.errors.DataError` of one line naming the file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from occplan.errors import DataError

TABLE_NAMES: tuple[str, ...] = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
# the nuScenes-lidarseg category list (index = position: category.json's 'index' field, and the
# order of tables written before that field existed)
LIDARSEG_ORDER: tuple[str, ...] = (
    "noise", "animal", "human.pedestrian.adult", "human.pedestrian.child",
    "human.pedestrian.construction_worker", "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone",
    "static_object.bicycle_rack", "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid",
    "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
    "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
    "static.other", "static.vegetation", "vehicle.ego",
)  # fmt: skip
# table -> the fields the converter reads (a record lacking one is from another schema)
REQUIRED_FIELDS: dict[str, tuple[str, ...]] = {
    "attribute": ("token", "name"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation"),
    "category": ("token", "name"),
    "ego_pose": ("token", "timestamp", "rotation", "translation"),
    "instance": ("token", "category_token"),
    "log": ("token", "location"),
    "map": ("token",),
    "sample": ("token", "timestamp", "prev", "next", "scene_token"),
    "sample_annotation": (
        "token",
        "sample_token",
        "instance_token",
        "translation",
        "size",
        "rotation",
        "prev",
        "next",
        "num_lidar_pts",
        "num_radar_pts",
    ),
    "sample_data": (
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "timestamp",
        "is_key_frame",
        "filename",
    ),
    "scene": ("token", "log_token", "name", "first_sample_token", "nbr_samples"),
    "sensor": ("token", "channel"),
    "visibility": ("token", "level"),
}
CHUNK = 1 << 20  # [bytes] read size of the streaming parser


def version_dir(tables: str | os.PathLike, version: str) -> Path:
    """The folder holding ``version``'s tables: ``<tables>/<version>/`` or ``<tables>`` itself.

    Raises DataError naming the missing tables when some are absent.
    """
    root = Path(tables)
    if not root.is_dir():
        raise DataError(f"{root}: tables folder not found")
    folder = root / version if (root / version).is_dir() else root
    missing = [f"{n}.json" for n in TABLE_NAMES if not (folder / f"{n}.json").is_file()]
    if len(missing) == len(TABLE_NAMES):
        others = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir())
        hint = f" (found {others}: pass that --version)" if others else ""
        raise DataError(f"{root}: no nuScenes {version} tables here or in {version}/{hint}")
    if missing:
        raise DataError(f"{folder}: missing table(s) {missing} of the nuScenes {version} metadata")
    return folder


def iter_records(
    path: str | os.PathLike,
    table: str | None = None,
    on_read: Callable[[int, int], None] | None = None,
) -> Iterator[dict]:
    """Yield the records of a JSON table (a top-level list of objects) one at a time.

    Memory is bounded by the largest record plus :data:`CHUNK`, whatever the file
    size. ``table`` (default: the file stem) selects the fields each record must hold.
    ``on_read(chars_read, file_bytes)`` is called after each chunk (for a progress bar).
    """
    path = Path(path)
    table = table or path.stem
    fields = REQUIRED_FIELDS.get(table, ())
    decoder = json.JSONDecoder()
    size = path.stat().st_size
    with open(path, encoding="utf-8") as f:
        buf, pos, n, offset = f.read(CHUNK), 0, 0, 0
        eof = len(buf) < CHUNK
        consumed = len(buf)

        def more() -> bool:
            nonlocal buf, pos, eof, offset, consumed
            if eof:
                return False
            chunk = f.read(CHUNK)
            eof = len(chunk) < CHUNK
            offset += pos
            buf, pos = buf[pos:] + chunk, 0
            consumed += len(chunk)
            if on_read is not None:
                on_read(consumed, size)
            return bool(chunk)

        def skip_ws() -> None:
            nonlocal pos
            while True:
                while pos < len(buf) and buf[pos] in " \t\r\n":
                    pos += 1
                if pos < len(buf) or not more():
                    return

        def bad(what: str) -> DataError:
            return DataError(f"{path}: not a nuScenes table ({what} at byte {offset + pos})")

        skip_ws()
        if pos >= len(buf) or buf[pos] != "[":
            raise bad("expected a JSON list '['")
        pos += 1
        skip_ws()
        if pos < len(buf) and buf[pos] == "]":
            return
        while True:
            skip_ws()
            while True:
                try:
                    record, end = decoder.raw_decode(buf, pos)
                    break
                except json.JSONDecodeError as err:
                    if not more():
                        raise bad(f"invalid JSON: {err.msg}") from None
            pos = end
            if not isinstance(record, dict):
                raise bad(f"record {n} is a {type(record).__name__}, expected an object")
            lacking = [k for k in fields if k not in record]
            if lacking:
                raise DataError(
                    f"{path}: record {n} lacks field(s) {lacking} "
                    f"(not the nuScenes v1.0 schema of table '{table}')"
                )
            yield record
            n += 1
            skip_ws()
            if pos >= len(buf):
                raise bad("unterminated list")
            if buf[pos] == "]":
                return
            if buf[pos] != ",":
                raise bad(f"expected ',' or ']' after record {n - 1}")
            pos += 1


def read_table(
    folder: Path,
    table: str,
    keep: Callable[[dict], bool] | None = None,
    fields: tuple[str, ...] | None = None,
    on_read: Callable[[int, int], None] | None = None,
) -> dict[str, dict]:
    """``{token: record}`` of a table, only records where ``keep(record)``, only ``fields``."""
    out: dict[str, dict] = {}
    path = folder / f"{table}.json"
    for rec in iter_records(path, table, on_read):
        if keep is not None and not keep(rec):
            continue
        tok = rec["token"]
        if tok in out:
            raise DataError(f"{path}: token {tok} appears twice")
        out[tok] = rec if fields is None else {k: rec[k] for k in fields if k in rec}
    return out


__all__ = [
    "LIDARSEG_ORDER", "REQUIRED_FIELDS", "TABLE_NAMES", "iter_records", "read_table", "version_dir",
]
