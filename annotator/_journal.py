"""The edit journal of one label file: undo history that survives a restart.

An append-only file beside the labels (``.NAME.history`` for ``NAME.label``) holds one record
per edit, undo and redo, each with the checksum of the labels after it. Reopening replays the
records up to the last one whose checksum matches the label file on disk, so a crash between
writing the journal and writing the labels, a torn last record, or labels changed by another
tool never give a history that does not fit the labels: the history is cut there instead.

Record: ``<u32 body length><u32 crc32 of body><body>``; body: ``<u8 kind><u32 n><u32 labels
crc><u16 text length><text><n x u32 indices><n x u32 before><n x u32 after>``.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import numpy as np
import numpy.typing as npt

from .core.atomic import atomic_write_bytes

if TYPE_CHECKING:
    from .session import Edit, History

MAGIC = b"LAJ1"
EDIT, UNDO, REDO = 0, 1, 2
_HEAD = struct.Struct("<II")
_BODY = struct.Struct("<BIIH")


def journal_path(label_path: Path) -> Path:
    """Where the journal of ``label_path`` lives: a hidden file beside it."""
    return label_path.with_name(f".{label_path.stem}.history")


def labels_crc(labels: npt.NDArray[np.uint32]) -> int:
    return zlib.crc32(np.ascontiguousarray(labels, dtype=np.uint32).tobytes())


def _record(kind: int, edit: "Edit", crc: int) -> bytes:
    text = edit.description.encode("utf-8")[:0xFFFF]
    n = edit.size
    body = (_BODY.pack(kind, n, crc, len(text)) + text + edit.indices.astype("<u4").tobytes()
            + edit.before.astype("<u4").tobytes() + edit.after.astype("<u4").tobytes())
    return _HEAD.pack(len(body), zlib.crc32(body)) + body


class Journal:
    """Appends the records of one session's edits; ``load`` rebuilds a ``History`` from it."""

    def __init__(self, label_path: Path) -> None:
        self.path = journal_path(Path(label_path))

    def append(self, kind: int, edit: "Edit", labels: npt.NDArray[np.uint32]) -> None:
        """Record an edit (or its undo/redo) and the checksum of the labels after it, durably."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists()
        with open(self.path, "ab") as f:
            if new:
                f.write(MAGIC)
            f.write(_record(kind, edit, labels_crc(labels)))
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
        from .session import Edit

        try:
            data = self.path.read_bytes()
        except OSError:  # none yet, or unreadable: no history (an unwritable folder shows on the first save)
            return 0
        if not data.startswith(MAGIC):  # not ours, or emptied: start a fresh journal
            self.rewrite(history, labels)
            return 0
        want = labels_crc(labels)
        done: list[Edit] = []
        undone: list[Edit] = []
        best: Optional[tuple[list, list]] = None
        pos = len(MAGIC)
        while pos + _HEAD.size <= len(data):
            size, crc = _HEAD.unpack_from(data, pos)
            body = data[pos + _HEAD.size: pos + _HEAD.size + size]
            if len(body) < size or zlib.crc32(body) != crc:
                break  # a torn last record
            pos += _HEAD.size + size
            kind, n, after_crc, tlen = _BODY.unpack_from(body)
            off = _BODY.size
            text = body[off: off + tlen].decode("utf-8", "replace")
            off += tlen
            arrays = np.frombuffer(body, "<u4", count=3 * n, offset=off).reshape(3, n)
            if kind == EDIT:
                done.append(Edit(arrays[0].astype(np.int64), arrays[1].astype(np.uint32),
                                 arrays[2].astype(np.uint32), text))
                del done[: max(0, len(done) - history.limit)]  # as History.push drops them: undo ends alike
                undone.clear()
            elif kind == UNDO and done:
                undone.append(done.pop())
            elif kind == REDO and undone:
                done.append(undone.pop())
            if after_crc == want:
                best = (list(done), list(undone))
        if best is None:
            best = ([], [])
        history.done[:] = best[0][-history.limit:]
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
        for edit in reversed(history.undone):  # keep redo: undo records after re-applying
            state[edit.indices] = edit.after
            parts.append(_record(EDIT, edit, labels_crc(state)))
        for edit in history.undone:
            state[edit.indices] = edit.before
            parts.append(_record(UNDO, edit, labels_crc(state)))
        atomic_write_bytes(self.path, b"".join(parts))
