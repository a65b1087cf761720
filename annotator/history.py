"""``Edit`` and ``History``: one reversible change of a scan's labels, and the undo / redo stacks.

``Session`` keeps a ``History`` of its edits and ``_journal`` writes them beside the labels,
so both import them from here (``from annotator.session import Edit, History`` works too).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Collection, Optional

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Edit:
    """One reversible change: the points it touched, their labels before and after, who made it."""

    indices: npt.NDArray[np.int64]
    before: npt.NDArray[np.uint32]
    after: npt.NDArray[np.uint32]
    description: str = ""
    author: str = ""  # "" for edits of the API and CLI; the app names each tab

    @property
    def size(self) -> int:
        return len(self.indices)

    @property
    def nbytes(self) -> int:
        return self.indices.nbytes + self.before.nbytes + self.after.nbytes

    def copy(self) -> "Edit":
        return Edit(self.indices.copy(), self.before.copy(), self.after.copy(), self.description, self.author)

    def only(self, keep: npt.NDArray[np.bool_]) -> "Edit":
        """This edit restricted to the points where ``keep`` is True."""
        return Edit(self.indices[keep], self.before[keep], self.after[keep], self.description, self.author)


@dataclass
class History:
    """Undo and redo stacks of edits, bounded in count and in bytes: the oldest edits drop off.

    Several people may edit one scan: each undoes and redoes their own edits (``latest``),
    and a new edit ends only its author's redo. The byte bound matters on big scans: one
    accept on a 2 M-point scan can change 1.2 M points, 19 MB of history.
    """

    limit: int = 500
    max_bytes: int = 256 << 20
    done: list[Edit] = field(default_factory=list)
    undone: list[Edit] = field(default_factory=list)

    def push(self, edit: Edit) -> None:
        self.done.append(edit)
        self.undone[:] = [e for e in self.undone if e.author != edit.author]
        self.trim()

    def trim(self) -> None:
        """Drop the oldest done edits beyond ``limit`` or ``max_bytes`` (the newest always stays)."""
        del self.done[: max(0, len(self.done) - self.limit)]
        total = self.nbytes
        drop = 0
        while total > self.max_bytes and drop < len(self.done) - 1:
            total -= self.done[drop].nbytes
            drop += 1
        del self.done[:drop]
        while total > self.max_bytes and len(self.undone) > 1:  # redo goes too, oldest first
            total -= self.undone.pop(0).nbytes

    @property
    def nbytes(self) -> int:
        """Bytes the edits of both stacks hold."""
        return sum(e.nbytes for e in self.done) + sum(e.nbytes for e in self.undone)

    def undo_at(self, k: int, reverted: npt.NDArray[np.bool_]) -> Edit:
        """Move ``done[k]`` to the redo stack, reverted on the ``reverted`` of its points; returns that part.

        Its other points were relabelled by later edits: the first of those now starts from
        the label before ``done[k]``, so undoing it later never brings this edit back.
        """
        full = self.done.pop(k)
        part = full.only(reverted)
        remaining, values = full.indices[~reverted], full.before[~reverted]  # sorted, as edits' indices are
        for later in self.done[k:]:
            if not remaining.size:
                break
            hit = np.isin(later.indices, remaining)
            if hit.any():
                later.before[hit] = values[np.searchsorted(remaining, later.indices[hit])]
                rest = ~np.isin(remaining, later.indices[hit])
                remaining, values = remaining[rest], values[rest]
        self.undone.append(part)
        return part

    def redo_at(self, k: int, applied: npt.NDArray[np.bool_]) -> Edit:
        """Move ``undone[k]`` back to the top of the done stack, kept on its ``applied`` points; returns that part."""
        part = self.undone.pop(k).only(applied)
        self.done.append(part)
        return part

    @staticmethod
    def latest(stack: list[Edit], others: Collection[str]) -> Optional[int]:
        """Index of the newest edit in ``stack`` not made by one of ``others``, or None."""
        for k in range(len(stack) - 1, -1, -1):
            if stack[k].author not in others:
                return k
        return None
