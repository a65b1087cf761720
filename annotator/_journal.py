"""The edit journal of one label file: undo history that survives a restart.

An append-only file beside the labels (``.NAME.history`` for ``NAME.label``) holds one record
per edit, undo and redo, each with the checksum of the labels after it. Reopening replays the
records up to the last one whose checksum matches the label file on disk, so a crash between
writing the journal and writing the labels, a torn last record, or labels changed by another
tool never give a history that does not fit the labels: the history is cut there instead.
Every record is checked before use (``parse_record``: a valid CRC does not make valid
contents); the first bad or torn one ends the replay, and when no record before it fits the
labels (the journal was cut short, its later records lost) the history up to it is kept, with
one bridging edit to the labels on disk, so undo still walks back exactly.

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
from .core.errors import FileAccessError
from .history import Edit, History

MAGIC = b"LAJ2"  # LAJ1 journals (no authors) are started afresh; their labels are untouched
EDIT, UNDO, REDO, UNDONE = 0, 1, 2, 3  # UNDONE: an entry of the redo stack, as a compacted journal lists it
_HEAD = struct.Struct("<II")
_BODY = struct.Struct("<BIII")
_TEXT = struct.Struct("<H")
COMPACT_FACTOR = 2  # a journal holding more than twice its history (plus the slack) is rewritten
COMPACT_SLACK = 1 << 20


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


class BadRecord(ValueError):
    """A record whose checksum is right but whose contents cannot be an edit of this scan."""


def _read_text(body: bytes, off: int) -> tuple[str, int]:
    if off + _TEXT.size > len(body):
        raise BadRecord("text length past the record's end")
    (size,) = _TEXT.unpack_from(body, off)
    off += _TEXT.size
    if off + size > len(body):
        raise BadRecord("text past the record's end")
    return body[off: off + size].decode("utf-8", "replace"), off + size


def parse_record(body: bytes, num_points: int) -> tuple[int, int, int, "Edit"]:
    """(kind, labels crc after it, back, edit) of one record body; ``BadRecord`` unless every field
    fits: a known kind, a body exactly as long as its point count says, point indices inside
    ``0..num_points-1`` and strictly increasing (as every edit's are)."""
    if len(body) < _BODY.size:
        raise BadRecord("record shorter than its fixed fields")
    kind, n, after_crc, back = _BODY.unpack_from(body)
    if kind not in (EDIT, UNDO, REDO, UNDONE):
        raise BadRecord(f"unknown record kind {kind}")
    text, off = _read_text(body, _BODY.size)
    author, off = _read_text(body, off)
    if len(body) - off != 12 * n:
        raise BadRecord(f"{n} points do not fit the record's {len(body) - off} bytes of arrays")
    arrays = np.frombuffer(body, "<u4", count=3 * n, offset=off).reshape(3, n)
    indices = arrays[0].astype(np.int64)
    if n and (indices[-1] >= num_points or (n > 1 and not (np.diff(indices) > 0).all())):
        raise BadRecord("point indices outside the scan or not increasing")
    edit = Edit(indices, arrays[1].astype(np.uint32), arrays[2].astype(np.uint32), text, author)
    return kind, after_crc, back, edit


def _replay(replay: "History", kind: int, back: int, edit: "Edit") -> None:
    """Apply one parsed record to the stacks; ``BadRecord`` when it names an edit that is not there."""
    if kind == EDIT:
        replay.push(edit)
    elif kind == UNDONE:
        replay.undone.append(edit)
    else:
        stack = replay.done if kind == UNDO else replay.undone
        if back >= len(stack):
            raise BadRecord(f"an {'undo' if kind == UNDO else 'redo'} of an edit that is not in the history")
        k = len(stack) - 1 - back
        part = np.isin(stack[k].indices, edit.indices)  # the record holds the points it reverted (re-applied)
        if int(part.sum()) != edit.size:
            raise BadRecord("an undo or redo of points its edit does not hold")
        (replay.undo_at if kind == UNDO else replay.redo_at)(k, part)


def _bridge(done: list["Edit"], labels: npt.NDArray[np.uint32]) -> Optional["Edit"]:
    """The edit from the labels the ``done`` edits leave to ``labels``, on the points they touch (None
    when they agree): what records lost past a tear did, so that undoing through the history stays exact."""
    if not done:
        return None
    idx = np.concatenate([e.indices for e in done])[::-1]
    after = np.concatenate([e.after for e in done])[::-1]
    idx, first = np.unique(idx, return_index=True)  # the newest edit of each point
    left = after[first]
    differ = labels[idx] != left
    if not differ.any():
        return None
    return Edit(idx[differ], left[differ], labels[idx[differ]].copy(), "changes whose journal records were lost", "")


class Journal:
    """Appends the records of one session's edits; ``load`` rebuilds a ``History`` from it.

    The file is compacted (rewritten from the history) when it holds more than
    ``COMPACT_FACTOR`` times what the history needs: edits dropped from the history, and undone
    pairs, are not kept for ever.
    """

    def __init__(self, label_path: Path) -> None:
        self.path = journal_path(Path(label_path))
        self.size = 0  # bytes in the file, as this process wrote or read it

    def check(self) -> None:
        """Refuse a journal path that is not a regular file, or a journal that cannot be read
        (its history would be silently lost): a one-line ``AnnotatorError``."""
        if os.path.lexists(self.path) and (self.path.is_symlink() or not self.path.is_file()):
            raise FileAccessError(self.path, "the undo journal's path is taken by a folder or another non-file: "
                                  "move it away (the labels' history is kept there)")

    def append(self, kind: int, edit: "Edit", labels: npt.NDArray[np.uint32], back: int = 0) -> None:
        """Record an edit (or an undo/redo ``back`` from its stack's top) and the labels' checksum after it, durably."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists()
        record = _record(kind, edit, labels_crc(labels), back)
        with open(self.path, "ab") as f:
            if new:
                f.write(MAGIC)
                self.size = len(MAGIC)
            f.write(record)
            f.flush()
            os.fsync(f.fileno())
        self.size += len(record)

    def outgrown(self, history: "History") -> bool:
        """Whether the file holds much more than the history it keeps (compact it with ``rewrite``)."""
        need = sum(_HEAD.size + _BODY.size + 4 + 12 * e.size for e in history.done + history.undone)
        return self.size > COMPACT_FACTOR * need + COMPACT_SLACK

    def discard(self) -> None:
        """Remove the journal file (after a failed write: a partial journal must not be replayed)."""
        try:
            self.path.unlink()
        except OSError:
            pass
        self.size = 0

    def load(self, labels: npt.NDArray[np.uint32], history: "History", *, write: bool = True) -> int:
        """Fill ``history`` from the journal; returns edits kept.

        Records are replayed up to the first that is torn or invalid (``parse_record``); a bad
        record never raises. The history kept is the one at the last record whose checksum
        matches ``labels``; when none does and the replay stopped at a bad record, the history up
        to it, with one edit bridging to ``labels`` (``_bridge``). A clean journal that does not
        fit the labels (another tool wrote them) gives no history. With ``write`` the journal is
        then rewritten compactly; a journal that cannot be read raises ``FileAccessError``.
        """
        self.check()
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:  # none yet
            return 0
        except OSError as exc:
            raise FileAccessError(self.path, f"cannot read the undo journal ({exc.strerror or exc})", exc.errno) from None
        self.size = len(data)
        if not data.startswith(MAGIC):  # not ours, or emptied: start a fresh journal
            if write:
                self.rewrite(history, labels)
            return 0
        want = labels_crc(labels)
        replay = History(limit=history.limit, max_bytes=history.max_bytes)  # drops edits as the session did
        best: Optional[tuple[list, list]] = None
        pos, torn = len(MAGIC), False
        while pos < len(data):
            if pos + _HEAD.size > len(data):
                torn = True
                break
            size, crc = _HEAD.unpack_from(data, pos)
            body = data[pos + _HEAD.size: pos + _HEAD.size + size]
            try:
                if len(body) < size or zlib.crc32(body) != crc:
                    raise BadRecord("torn record")
                kind, after_crc, back, edit = parse_record(body, len(labels))
                _replay(replay, kind, back, edit)
            except BadRecord:
                torn = True
                break
            pos += _HEAD.size + size
            if after_crc == want:  # copies: later undos rebase the edits in place
                best = ([e.copy() for e in replay.done], [e.copy() for e in replay.undone])
        if best is None and torn:
            bridge = _bridge(replay.done, labels)
            if bridge is not None:
                replay.done.append(bridge)
            best = (replay.done, replay.undone)
        best = best or ([], [])
        history.done[:] = best[0]
        history.undone[:] = best[1]
        if write:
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
        data = b"".join(parts)
        atomic_write_bytes(self.path, data)
        self.size = len(data)
