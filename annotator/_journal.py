"""The edit journal of one label file: undo history that survives a restart.

An append-only file beside the labels (``.NAME.history`` for ``NAME.label``) holds one record
per edit, undo and redo, each with the checksum of the labels after it. Reopening replays the
records up to the last one whose checksum matches the label file on disk, so a crash between
writing the journal and writing the labels, a torn last record, or labels changed by another
tool never give a history that does not fit the labels: the history is cut there instead.

Record: ``<u32 body length><u32 crc32 of body><body>``; body: ``<u8 kind><u32 n><u32 labels
crc><u32 back><u16 text length><text><u16 author length><author><n x u32 indices><n x u32
before><n x u32 after>``. An undo or redo names its edit by ``back``, its distance from the top
of the done or undone stack (each person undoes their own edits, not always the newest), and
holds the points it actually changed. Replay drops old edits exactly as ``History`` did (by
count and bytes), so the history comes back as it was. Compaction writes the done edits as
EDIT records and the redo stack as UNDONE records.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Optional

import numpy as np
import numpy.typing as npt

from .core.atomic import atomic_write_bytes
from .history import Edit, History

MAGIC = b"LAJ2"  # LAJ1 journals (no authors) are started afresh; their labels are untouched
EDIT, UNDO, REDO, UNDONE = 0, 1, 2, 3  # UNDONE: an entry of the redo stack, as a compacted journal lists it
_HEAD = struct.Struct("<II")
_BODY = struct.Struct("<BIII")
_TEXT = struct.Struct("<H")


def journal_path(label_path: Path) -> Path:
    """Where the journal of ``label_path`` lives: a hidden file beside it."""
    return label_path.with_name(f".{label_path.stem}.history")


def labels_crc(labels: npt.NDArray[np.uint32]) -> int:
    return zlib.crc32(np.ascontiguousarray(labels, dtype=np.uint32).tobytes())


def _text(value: str) -> bytes:
    data = value.encode("utf-8")[:0xFFFF]
    return _TEXT.pack(len(data)) + data


def _record(kind: int, edit: "Edit", crc: int, back: int = 0) -> bytes:
    body = (_BODY.pack(kind, edit.size, crc, back) + _text(edit.description) + _text(edit.author)
            + edit.indices.astype("<u4").tobytes() + edit.before.astype("<u4").tobytes()
            + edit.after.astype("<u4").tobytes())
    return _HEAD.pack(len(body), zlib.crc32(body)) + body


def _read_text(body: bytes, off: int) -> tuple[str, int]:
    (size,) = _TEXT.unpack_from(body, off)
    off += _TEXT.size
    return body[off: off + size].decode("utf-8", "replace"), off + size


class Journal:
    """Appends the records of one session's edits; ``load`` rebuilds a ``History`` from it."""

    def __init__(self, label_path: Path) -> None:
        self.path = journal_path(Path(label_path))

    def append(self, kind: int, edit: "Edit", labels: npt.NDArray[np.uint32], back: int = 0) -> None:
        """Record an edit (or an undo/redo ``back`` from its stack's top) and the labels' checksum after it, durably."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists()
        with open(self.path, "ab") as f:
            if new:
                f.write(MAGIC)
            f.write(_record(kind, edit, labels_crc(labels), back))
            f.flush()
            os.fsync(f.fileno())

    def discard(self) -> None:
        """Remove the journal file (after a failed write: a partial journal must not be replayed)."""
        try:
            self.path.unlink()
        except OSError:
            pass

    def load(self, labels: npt.NDArray[np.uint32], history: "History") -> int:
        """Fill ``history`` from the journal, cut at the last record matching ``labels``; returns edits kept.

        The journal is rewritten compactly (done edits only) so it never grows without bound.
        """
        try:
            data = self.path.read_bytes()
        except OSError:  # none yet, or unreadable: no history (an unwritable folder shows on the first save)
            return 0
        if not data.startswith(MAGIC):  # not ours, or emptied: start a fresh journal
            self.rewrite(history, labels)
            return 0
        want = labels_crc(labels)
        replay = History(limit=history.limit, max_bytes=history.max_bytes)  # drops edits as the session did
        best: Optional[tuple[list, list]] = None
        pos = len(MAGIC)
        while pos + _HEAD.size <= len(data):
            size, crc = _HEAD.unpack_from(data, pos)
            body = data[pos + _HEAD.size: pos + _HEAD.size + size]
            if len(body) < size or zlib.crc32(body) != crc:
                break  # a torn last record
            pos += _HEAD.size + size
            kind, n, after_crc, back = _BODY.unpack_from(body)
            off = _BODY.size
            text, off = _read_text(body, off)
            author, off = _read_text(body, off)
            arrays = np.frombuffer(body, "<u4", count=3 * n, offset=off).reshape(3, n)
            edit = Edit(arrays[0].astype(np.int64), arrays[1].astype(np.uint32), arrays[2].astype(np.uint32),
                        text, author)
            if kind == EDIT:
                replay.push(edit)
            elif kind == UNDONE:
                replay.undone.append(edit)
            elif kind == UNDO and back < len(replay.done):  # the record holds the points it reverted
                k = len(replay.done) - 1 - back
                replay.undo_at(k, np.isin(replay.done[k].indices, edit.indices))
            elif kind == REDO and back < len(replay.undone):
                k = len(replay.undone) - 1 - back
                replay.redo_at(k, np.isin(replay.undone[k].indices, edit.indices))
            if after_crc == want:  # copies: later undos rebase the edits in place
                best = ([e.copy() for e in replay.done], [e.copy() for e in replay.undone])
        if best is None:
            best = ([], [])
        history.done[:] = best[0]
        history.undone[:] = best[1]
        self.rewrite(history, labels)
        return len(history.done)

    def rewrite(self, history: "History", labels: npt.NDArray[np.uint32]) -> None:
        """The journal anew: the done edits, their checksums replayed from the current labels."""
        state = labels.copy()
        for edit in reversed(history.done):
            state[edit.indices] = edit.before
        parts = [MAGIC]
        for edit in history.done:
            state[edit.indices] = edit.after
            parts.append(_record(EDIT, edit, labels_crc(state)))
        crc = labels_crc(state)  # == the labels' own: the redo stack changes no label
        parts += [_record(UNDONE, edit, crc) for edit in history.undone]
        atomic_write_bytes(self.path, b"".join(parts))
