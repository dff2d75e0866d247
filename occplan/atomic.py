"""Atomic writes: a file or directory appears complete or not at all.

The temporary file is flushed to disk (``fsync``) before it is renamed onto the
target, and the directory entry after, so that a crash leaves the old file or
the new one, never a torn or empty one. Files and directories get the mode an
ordinary ``open`` / ``mkdir`` would give them under the process umask (0644 /
0755 by default), not the private 0600 / 0700 of ``tempfile``: datasets and
results are meant to be read by collaborators.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def current_umask() -> int:
    """The process umask (read from /proc where it can be, without changing it)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore at once
    os.umask(mask)
    return mask


def _fsync_dir(path: Path) -> None:
    """Persist a directory entry (a rename into ``path``); a no-op where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary file path beside ``path``; rename it onto ``path`` on success.

    The file gets mode 0666 minus the umask; with ``fsync`` its bytes reach the disk
    before the rename. On an exception the temporary file is removed and ``path`` is
    left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, 0o666 & ~current_umask())
            if fsync:
                _fsync_file(tmp_path)
        os.replace(tmp_path, path)
        if fsync:
            _fsync_dir(path.parent)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def flush_to_disk(tree: Path) -> None:
    """fsync every file and directory under ``tree``: one pass over a directory whose
    files were written without an fsync of their own, far cheaper than an fsync and a
    directory fsync at each file's rename."""
    for p in sorted(tree.rglob("*")):
        if p.is_file():
            _fsync_file(p)
        elif p.is_dir():
            _fsync_dir(p)
    _fsync_dir(tree)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary directory beside ``path``; rename it onto ``path`` on success.

    The directory gets mode 0777 minus the umask. An existing ``path`` is replaced only
    after the new directory is complete; with ``fsync`` its files reach the disk before
    the rename (:func:`flush_to_disk`), so a crash never leaves the new name on torn files
    written without an fsync of their own.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        if fsync:
            flush_to_disk(tmp)
        os.chmod(tmp, 0o777 & ~current_umask())
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
