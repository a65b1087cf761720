"""Labels that could not be saved where they belong: kept in a recovery file, offered back later.

When the label folder refuses writes (a read-only or full disk, a conflict with another
writer) the edits live only in memory. So while saves fail, and at shutdown, the workspace
writes their labels into one recovery file per run in the first writable place of
``recovery_dirs()`` (``$ANNOTATOR_RECOVERY_DIR``, the user's state folder, the temp folder);
the CLI names it on stderr. The next start on the same labels finds it (``find``) and offers
to put the labels back (``serve --restore``), as an undoable edit per frame.

File: a compressed numpy archive (no pickles) with ``meta``, a JSON list of one entry per frame
(label path, scan path, point count, labelled points, when), and ``labels_<k>`` (N,) uint32.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
import numpy.typing as npt

from .core.atomic import atomic_write
from .core.errors import SaveError

RECOVERY_ENV = "ANNOTATOR_RECOVERY_DIR"


@dataclass(frozen=True)
class Entry:
    """The labels of one frame that were not saved."""

    label_path: str  # absolute
    scan_path: str
    points: int
    labelled: int
    written: float


def recovery_dirs() -> list[Path]:
    """Where recovery files go, first choice first: ``$ANNOTATOR_RECOVERY_DIR``, else the user's state
    folder (``$XDG_STATE_HOME`` or ``~/.local/state``) and then the temp folder."""
    if os.environ.get(RECOVERY_ENV):
        return [Path(os.environ[RECOVERY_ENV])]
    state = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state")
    return [state / "lidar-annotator" / "recovery",
            Path(tempfile.gettempdir()) / f"lidar-annotator-recovery-{os.getuid()}"]


def new_path() -> str:
    """A file name for this run's recovery file (its folder is chosen when it is written)."""
    return f"recovery-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.npz"


def write(name: str, frames: Iterable[tuple[Path, Path, npt.NDArray[np.uint32]]],
          previous: Optional[Path] = None) -> Path:
    """Write (label path, scan path, labels) of each frame into recovery file ``name`` in the first
    folder of ``recovery_dirs()`` that takes it (``previous``: where it went last time, tried first);
    returns its path. Raises ``SaveError`` when no folder takes it."""
    frames = list(frames)
    entries = [Entry(os.path.abspath(label), os.path.abspath(scan), len(labels), int((labels != 0).sum()), time.time())
               for label, scan, labels in frames]
    arrays = {f"labels_{k}": np.ascontiguousarray(labels, dtype="<u4") for k, (_, _, labels) in enumerate(frames)}
    meta = np.array(json.dumps([asdict(e) for e in entries]))

    def dump(f) -> None:
        np.savez_compressed(f, meta=meta, **arrays)

    folders = ([previous.parent] if previous is not None else []) + recovery_dirs()
    problems = []
    for folder in folders:
        try:
            folder.mkdir(parents=True, exist_ok=True, mode=0o700)  # labels are the user's: not for others
            return atomic_write(folder / name, dump)
        except OSError as exc:
            problems.append(f"{folder}: {exc.strerror or exc}")
    raise SaveError("no recovery file could be written (" + "; ".join(problems) + ")")


def read(path: Path) -> list[tuple[Entry, npt.NDArray[np.uint32]]]:
    """The entries and labels of a recovery file; one that cannot be read gives none."""
    try:
        with np.load(path, allow_pickle=False) as data:
            entries = [Entry(**e) for e in json.loads(str(data["meta"]))]
            return [(e, data[f"labels_{k}"].astype(np.uint32)) for k, e in enumerate(entries)]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def find(label_paths: Iterable[Path]) -> list[Path]:
    """Recovery files, oldest first, holding labels of any of ``label_paths``."""
    wanted = {os.path.abspath(p) for p in label_paths}
    found = []
    for folder in recovery_dirs():
        try:
            files = sorted(folder.glob("recovery-*.npz"))
        except OSError:
            continue
        found += [f for f in files if any(e.label_path in wanted for e, _ in read(f))]
    return found


def remove(path: Optional[Path]) -> None:
    """Delete a recovery file whose labels are all on disk now."""
    if path is None:
        return
    try:
        path.unlink()
    except OSError:
        pass
