"""``Session``: the UI-free annotation core that the web app, the CLI and the batch runner drive.

One session holds one scan, its projection, its labels and the edit history::

    s = Session.open("scan.bin", channels="rir")
    mask = s.prompt(positive=[12345], negative=[678])   # point indices -> (N,) bool
    s.assign(mask, semantic=17)                          # instance None: next free id
    s.undo(); s.redo(); s.save()
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Protocol, Sequence

import numpy as np
import numpy.typing as npt

from .errors import AnnotatorError
from .io import Scan, default_label_path, load_scan
from .labels import instance_of, pack_labels, semantic_of, write_labels
from .projection import RangeProjection, image_columns, project


class Segmenter(Protocol):
    """What ``Session.prompt`` needs from an interactive 2D segmenter (SAM behind ONNX)."""

    def set_scan(self, scan: Scan, projection: RangeProjection) -> None:
        """Prepare (encode, or fetch from cache) the image of a scan."""

    def predict(self, positive: npt.NDArray[np.int64], negative: npt.NDArray[np.int64], *,
                box: Optional[tuple[int, int, int, int]] = None) -> npt.NDArray[np.bool_]:
        """(H, W) mask from pixel prompts: (K, 2) arrays of (row, col), box (r0, c0, r1, c1)."""


@dataclass(frozen=True)
class Edit:
    """One reversible change: the points it touched and their labels before and after."""

    indices: npt.NDArray[np.int64]
    before: npt.NDArray[np.uint32]
    after: npt.NDArray[np.uint32]
    description: str = ""

    @property
    def size(self) -> int:
        return len(self.indices)


@dataclass
class History:
    """Undo and redo stacks of edits (bounded: the oldest edits drop off)."""

    limit: int = 500
    done: list[Edit] = field(default_factory=list)
    undone: list[Edit] = field(default_factory=list)

    def push(self, edit: Edit) -> None:
        self.done.append(edit)
        self.undone.clear()
        del self.done[: max(0, len(self.done) - self.limit)]


class Session:
    """Annotation state of one scan: labels, history, prompts; thread-safe for several clients."""

    def __init__(self, scan: Scan, *, label_path: Optional[Path] = None, segmenter: Optional[Segmenter] = None,
                 channels: str = "rir") -> None:
        self.scan = scan
        self.channels = channels
        self.projection = project(scan, columns=image_columns(scan))
        self.ranges = scan.range
        if label_path is None and scan.path is None:
            raise AnnotatorError("scan has no path: pass label_path to save its labels")
        self.label_path = Path(label_path) if label_path else (scan.label_path or default_label_path(scan.path))
        self.labels: npt.NDArray[np.uint32] = (
            scan.labels.copy() if scan.labels is not None else np.zeros(len(scan), dtype=np.uint32)
        )
        self.history = History()
        self.revision = 0  # bumped on every change; clients compare it to know they are stale
        self.saved_revision = 0
        self._lock = threading.RLock()
        self._segmenter = segmenter
        self._segmenter_ready = False

    # -- construction -------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, *, channels: str = "rir", sensor=None, labels: "str | Path | None" = None,
             segmenter: Optional[Segmenter] = None, frame: int = 0) -> "Session":
        """Load a scan (sensor auto-detected) with its labels when a label file exists.

        ``labels`` is where labels are read from (when it exists) and saved to; default: the
        scan's matching ``.label`` file.
        """
        label_path = Path(labels) if labels else default_label_path(Path(path))
        scan = load_scan(path, sensor, labels=label_path if label_path.exists() else False, frame=frame)
        return cls(scan, label_path=label_path, segmenter=segmenter, channels=channels)

    # -- prompting ----------------------------------------------------------------------
    @property
    def segmenter(self) -> Segmenter:
        if self._segmenter is None:
            from .segmenter import SamSegmenter

            self._segmenter = SamSegmenter(channels=self.channels)
        if not self._segmenter_ready:
            self._segmenter.set_scan(self.scan, self.projection)
            self._segmenter_ready = True
        return self._segmenter

    def use_segmenter(self, segmenter: Segmenter) -> None:
        """Prompt through ``segmenter`` from now on (it is given the scan on first use)."""
        self._segmenter = segmenter
        self._segmenter_ready = False

    def prepare(self) -> None:
        """Encode the scan's image now (the app calls this off the UI thread)."""
        _ = self.segmenter

    def pixels_of(self, indices: Sequence[int]) -> npt.NDArray[np.int64]:
        """(K, 2) (row, col) pixels of point indices; invalid points raise an error."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self.scan)):
            raise AnnotatorError(f"point index out of range 0..{len(self.scan) - 1}")
        rows, cols = self.projection.pixel_row[idx], self.projection.pixel_col[idx]
        if (rows < 0).any():
            raise AnnotatorError(f"point(s) {idx[rows < 0].tolist()} are no-returns and cannot be prompted")
        return np.stack([rows, cols], axis=1).astype(np.int64)

    def prompt(self, positive: Sequence[int] = (), negative: Sequence[int] = (), *,
               box: Optional[tuple[int, int, int, int]] = None, clean: bool = False) -> npt.NDArray[np.bool_]:
        """3D mask (N,) from point prompts (indices in file order) and/or a pixel box (r0, c0, r1, c1).

        ``clean`` keeps only the depth-connected parts of the mask that hold a clicked point
        (off by default: on foliage it cut trees apart, see bench/clicks.py).
        """
        if not len(positive) and box is None:
            raise AnnotatorError("a prompt needs at least one positive point or a box")
        pos, neg = self.pixels_of(positive), self.pixels_of(negative)
        return self.prompt_pixels(pos, neg, box=box, clean=clean, seeds=positive)

    def prompt_pixels(self, positive: npt.ArrayLike, negative: npt.ArrayLike = (), *,
                      box: Optional[tuple[int, int, int, int]] = None, clean: bool = False,
                      seeds: Sequence[int] = ()) -> npt.NDArray[np.bool_]:
        """3D mask (N,) from pixel prompts: (K, 2) (row, col) arrays on the range image."""
        from .backprojection import backproject, largest_components

        pos = np.asarray(positive, dtype=np.int64).reshape(-1, 2)
        neg = np.asarray(negative, dtype=np.int64).reshape(-1, 2)
        mask2d = self.segmenter.predict(pos, neg, box=box)
        mask = backproject(mask2d, self.projection, self.ranges)
        if clean and mask.any():
            if not len(seeds) and len(pos):
                seeds = self.projection.owner[pos[:, 0], pos[:, 1]]
                seeds = seeds[seeds >= 0]
            mask = largest_components(mask, self.projection, seeds)
        return mask

    # -- editing ------------------------------------------------------------------------
    def next_instance(self) -> int:
        """The smallest instance id above every id in use."""
        return int(instance_of(self.labels).max()) + 1

    def assign(self, mask: npt.ArrayLike, semantic: int, instance: Optional[int] = None, *,
               protect: bool = False, description: str = "") -> Edit:
        """Label the masked points (bool (N,) or indices); ``protect`` leaves labelled points alone.

        ``instance=None`` takes the next free instance id; pass 0 for stuff classes.
        """
        with self._lock:
            idx = self._indices(mask)
            if protect:
                idx = idx[semantic_of(self.labels[idx]) == 0]
            if not 0 <= semantic <= 0xFFFF:
                raise AnnotatorError(f"semantic id {semantic} outside 0..65535")
            inst = self.next_instance() if instance is None else int(instance)
            new = pack_labels(np.full(len(idx), semantic), np.full(len(idx), inst))
            return self._apply(idx, new, description or f"assign {semantic}/{inst}")

    def erase(self, mask: npt.ArrayLike) -> Edit:
        """Set the masked points back to unlabelled (0)."""
        with self._lock:
            idx = self._indices(mask)
            return self._apply(idx, np.zeros(len(idx), dtype=np.uint32), "erase")

    def set_labels(self, labels: npt.ArrayLike, description: str = "replace labels") -> Edit:
        """Replace every label (e.g. with pre-labels) as one undoable edit."""
        with self._lock:
            labels = np.asarray(labels, dtype=np.uint32)
            if labels.shape != self.labels.shape:
                raise AnnotatorError(f"labels have {labels.shape[0]} entries, the scan {len(self.labels)} points")
            return self._apply(np.arange(len(labels)), labels, description)

    def undo(self) -> Optional[Edit]:
        """Revert the last edit; returns it, or None when there is nothing to undo."""
        with self._lock:
            if not self.history.done:
                return None
            edit = self.history.done.pop()
            self.labels[edit.indices] = edit.before
            self.history.undone.append(edit)
            self.revision += 1
            return edit

    def redo(self) -> Optional[Edit]:
        """Re-apply the last undone edit; returns it, or None."""
        with self._lock:
            if not self.history.undone:
                return None
            edit = self.history.undone.pop()
            self.labels[edit.indices] = edit.after
            self.history.done.append(edit)
            self.revision += 1
            return edit

    @property
    def dirty(self) -> bool:
        return self.revision != self.saved_revision

    def save(self, path: str | Path | None = None) -> Path:
        """Write the labels atomically as a SemanticKITTI ``.label`` file; returns its path."""
        with self._lock:
            out = write_labels(Path(path) if path else self.label_path, self.labels)
            self.saved_revision = self.revision
            return out

    def progress(self) -> dict[int, int]:
        """Labelled valid points per semantic id (0 = unlabelled)."""
        ids, counts = np.unique(semantic_of(self.labels[self.scan.valid]), return_counts=True)
        return {int(i): int(c) for i, c in zip(ids, counts)}

    # -- internals ----------------------------------------------------------------------
    def _indices(self, mask: npt.ArrayLike) -> npt.NDArray[np.int64]:
        arr = np.asarray(mask)
        if arr.dtype == bool:
            if arr.shape != (len(self.scan),):
                raise AnnotatorError(f"mask has shape {arr.shape}, expected ({len(self.scan)},)")
            return np.flatnonzero(arr)
        idx = np.unique(arr.astype(np.int64).reshape(-1))
        if idx.size and (idx[0] < 0 or idx[-1] >= len(self.scan)):
            raise AnnotatorError(f"point index out of range 0..{len(self.scan) - 1}")
        return idx

    def _apply(self, idx: npt.NDArray[np.int64], new: npt.NDArray[np.uint32], description: str) -> Edit:
        before = self.labels[idx].copy()
        changed = before != new
        edit = Edit(idx[changed], before[changed], new[changed], description)
        if edit.size:
            self.labels[edit.indices] = edit.after
            self.history.push(edit)
            self.revision += 1
        return edit

