"""Fingerprints of what made a results folder or a training run, and the output-folder guard.

A resumable output (``occplan eval --out``, ``occplan train --out``) reuses what
is already on disk. That is only right when the inputs are the same: records
computed from other data or another checkpoint must never be mixed in, and a
folder that holds something else must never be overwritten by accident.

:func:`fingerprint` is cheap and stable: SHA-256 of the info pickle's bytes, a
digest of the labels files it names (scene, token, file size: a stat per file,
not a read), SHA-256 of the checkpoint file, the settings, and the resolved
configurations the run plans with (planner, MPC, simulator: their defaults live in code
and YAML, so equal command-line settings do not imply equal plans). It is written to
``FINGERPRINT_FILE`` in the output folder; :func:`guard_output_dir` compares it
on every later run and refuses a difference with one line naming what differs.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from occplan.atomic import atomic_write_text
from occplan.errors import DataError, OccplanError

FINGERPRINT_FILE = "fingerprint.json"
FINGERPRINT_VERSION = 1
_CHUNK = 1 << 20


def sha256_file(path: str | os.PathLike, digest: hashlib._Hash | None = None) -> str:
    """Hex SHA-256 of a file's bytes, or feed them into ``digest`` and return its hex
    (DataError naming the file when it cannot be read)."""
    h = digest if digest is not None else hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err.strerror or err})") from None
    return h.hexdigest()


def labels_digest(data_root: str | os.PathLike, infos: dict[str, list[dict]]) -> str:
    """Hex SHA-256 over (scene, token, size of ``gts/<scene>/<token>/labels.npz``) of every
    sample, in file order (a missing file counts as size -1)."""
    from occplan.data.formats import labels_path

    h = hashlib.sha256()
    for scene, samples in infos.items():
        for s in samples:
            try:
                size = labels_path(data_root, scene, s["token"]).stat().st_size
            except OSError:
                size = -1
            h.update(f"{scene}/{s['token']}:{size}\n".encode())
    return h.hexdigest()


def fingerprint(settings: dict[str, Any], infos_path: str | os.PathLike | None = None,
                data_root: str | os.PathLike | None = None,
                checkpoints: Iterable[str | os.PathLike] = (),
                configs: dict[str, Any] | None = None) -> dict[str, Any]:
    """The fingerprint dict of an output: ``settings`` (JSON-able), and where given the info
    pickle's SHA-256, the labels digest of ``data_root``, each checkpoint's SHA-256 and
    ``configs`` (the resolved configurations, JSON-able: ``occplan.config.to_dict``)."""
    out: dict[str, Any] = {"version": FINGERPRINT_VERSION,
                           "settings": json.loads(json.dumps(settings, default=str))}
    if configs is not None:
        out["configs"] = json.loads(json.dumps(configs, default=str))
    if infos_path is not None:
        from occplan.data.formats import load_infos

        out["infos_sha256"] = sha256_file(infos_path)
        if data_root is not None:
            out["labels_digest"] = labels_digest(data_root, load_infos(infos_path))
    for i, ckpt in enumerate(checkpoints):
        out["checkpoint_sha256" if i == 0 else f"checkpoint{i}_sha256"] = sha256_file(ckpt)
    return out


def differences(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Names of the entries that differ (``settings.<key>`` for settings)."""
    keys = sorted(set(stored) | set(current))
    diff = []
    for k in keys:
        a, b = stored.get(k), current.get(k)
        if k == "settings" and isinstance(a, dict) and isinstance(b, dict):
            diff += [f"settings.{s}" for s in sorted(set(a) | set(b)) if a.get(s) != b.get(s)]
        elif a != b:
            diff.append(k)
    return diff


_WHAT = {"infos_sha256": "the info pickle", "labels_digest": "the labels files",
         "checkpoint_sha256": "the checkpoint",
         "configs": "the planner / MPC / simulator configuration"}


def guard_output_dir(path: str | os.PathLike, current: dict[str, Any], kind: str,
                     owned: Iterable[str], force: bool = False, write: bool = True) -> bool:
    """Check that ``path`` may receive this output; return True when it resumes one.

    * missing or empty: created, the fingerprint written (returns False);
    * holding ``FINGERPRINT_FILE``: the same fingerprint resumes (True); another one is
      refused with one line naming what differs, unless ``force``, which deletes the
      ``owned`` entries (files or folders this kind of output writes) and starts afresh;
    * non-empty without a fingerprint (not an occplan ``kind``, or one written before
      fingerprints): refused unless ``force``, which deletes the ``owned`` entries and
      leaves everything else alone.

    ``kind`` names the output in messages ("results folder", "training run"). DataError
    (one line) for a refusal, or when ``path`` is a file.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DataError(f"{path}: is a file, not a directory (--out must name a folder)")
    fp_path = path / FINGERPRINT_FILE
    try:
        entries = sorted(p.name for p in path.iterdir()) if path.is_dir() else []
    except OSError as err:
        raise DataError(f"{path}: cannot list ({err.strerror or err})") from None
    resumed = False
    if fp_path.is_file():
        try:
            stored = json.loads(fp_path.read_text())
        except (OSError, ValueError) as err:
            raise DataError(f"{fp_path}: unreadable fingerprint ({err}); pass --force to start "
                            "this folder afresh") from None
        diff = differences(stored, current)
        if not diff:
            return True
        if not force:
            named = ", ".join(_WHAT.get(d, d) for d in diff)
            raise DataError(f"{path}: this {kind} holds a run with other settings or inputs "
                            f"({named} differ); use another --out, or --force to discard it "
                            "and start afresh")
        _remove(path, owned)
    elif entries:
        if not force:
            shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
            raise DataError(f"{path}: not empty ({shown}) and not an occplan {kind} (no "
                            f"{FINGERPRINT_FILE}); use another --out, or --force to delete "
                            "occplan's files there and write into it")
        _remove(path, owned)
    if write:
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(fp_path, json.dumps(current, indent=2, sort_keys=True) + "\n")
    return resumed


def guard_on_rank_zero(guard: Callable[[], None]) -> None:
    """Under torch.distributed: run ``guard`` (an output-folder check, which with force
    may also clear the folder) on rank 0 only, and raise its error, if any, on every
    rank, so that one rank touches the folder and all stop with the same line."""
    import torch.distributed as dist

    refusal = [None]
    if dist.get_rank() == 0:
        try:
            guard()
        except OccplanError as err:
            refusal = [(type(err), str(err))]
    dist.broadcast_object_list(refusal, src=0)
    if refusal[0] is not None:
        kind, message = refusal[0]
        raise kind(message)


def claim_dir(path: str | os.PathLike, kind: str, owned: Iterable[str], force: bool,
              hint: str) -> None:
    """Before a fresh (not resumed) output is written to ``path``: refuse unless it is
    missing or empty; ``force`` deletes the ``owned`` entries (this kind's own files) and
    leaves everything else. ``hint`` ends the one-line refusal (e.g. "pass --resume ...")."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DataError(f"{path}: is a file, not a directory (--out must name a folder)")
    try:
        entries = sorted(p.name for p in path.iterdir()) if path.is_dir() else []
    except OSError as err:
        raise DataError(f"{path}: cannot list ({err.strerror or err})") from None
    if not entries:
        return
    if not force:
        shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
        raise DataError(f"{path}: not empty ({shown}); {hint}")
    _remove(path, owned)


def record_fingerprint(path: str | os.PathLike, current: dict[str, Any], kind: str,
                       resume: bool) -> None:
    """Write ``current`` to ``path/FINGERPRINT_FILE``; when resuming, an existing one must
    match (DataError naming what differs)."""
    fp_path = Path(path) / FINGERPRINT_FILE
    if resume and fp_path.is_file():
        try:
            stored = json.loads(fp_path.read_text())
        except (OSError, ValueError) as err:
            raise DataError(f"{fp_path}: unreadable fingerprint ({err})") from None
        diff = differences(stored, current)
        if diff:
            named = ", ".join(_WHAT.get(d, d) for d in diff)
            raise DataError(f"{path}: --resume of a {kind} made from other inputs or settings "
                            f"({named} differ); use another --out")
        return
    atomic_write_text(fp_path, json.dumps(current, indent=2, sort_keys=True) + "\n")


def _remove(path: Path, owned: Iterable[str]) -> None:
    for name in (*owned, FINGERPRINT_FILE):
        p = path / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


__all__ = ["FINGERPRINT_FILE", "claim_dir", "differences", "fingerprint", "guard_output_dir",
           "labels_digest", "record_fingerprint", "sha256_file"]
