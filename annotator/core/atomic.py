"""Atomic file writes: a temp file in the same folder, fsync, then rename over the target."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Callable, IO

from .errors import FileAccessError, os_problem

# mkstemp creates 0600 files; give ours the permissions a plain open() would (0666 minus umask).
_UMASK = os.umask(0)
os.umask(_UMASK)
_FILE_MODE = 0o666 & ~_UMASK


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], None]) -> Path:
    """Write ``path`` through ``write(fileobj)`` so readers see the old or the new file, never half.

    A target that is a folder or not a regular file, a parent that is a file, or a failed write
    (full disk, read-only folder) raise ``FileAccessError`` (an ``AnnotatorError`` and an
    ``OSError`` with its errno), and no temp file is left behind.
    """
    path = check_output_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise FileAccessError(path, _write_problem(exc), exc.errno) from None
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_folder(path.parent)  # the rename itself survives a power cut
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, FileAccessError):
            raise FileAccessError(path, _write_problem(exc), exc.errno) from None
        raise
    return path


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:  # a file system without directory handles: the rename is as durable as it gets
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def remove_stale_temps(folder: str | Path, older_than_s: float = 600.0) -> int:
    """Delete the temp files ``atomic_write`` left in ``folder`` when killed mid-write; returns how many.

    Only files older than ``older_than_s``: a younger one may be another process's write in flight.
    """
    removed, now = 0, time.time()
    try:
        candidates = list(Path(folder).glob(".*.tmp"))
    except OSError:
        return 0
    for tmp in candidates:
        try:
            if tmp.is_file() and not tmp.is_symlink() and now - tmp.stat().st_mtime > older_than_s:
                tmp.unlink()
                removed += 1
        except OSError:
            pass
    return removed


def check_output_path(path: str | Path) -> Path:
    """Refuse an output path that is a folder, a FIFO or a device, or whose parent is a file (before any work)."""
    path = Path(path)
    if path.is_dir():
        raise FileAccessError(path, "is a folder: give a file path to write")
    if os.path.lexists(path) and not path.is_file() and not path.is_symlink():
        raise FileAccessError(path, "exists and is not a regular file (a FIFO or a device?): will not write over it")
    parent = next((p for p in path.parents if os.path.lexists(p)), None)
    if parent is not None and not parent.is_dir():
        raise FileAccessError(path, f"cannot write there: {parent} is a file, not a folder")
    return path


def _write_problem(exc: OSError) -> str:
    return f"cannot write: {exc.strerror or exc}" if exc.strerror else os_problem(exc, "output")


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Atomically replace ``path`` with ``data``."""
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Atomically replace ``path`` with UTF-8 ``text``."""
    return atomic_write_bytes(path, text.encode("utf-8"))
