"""``Session``: the labels and edit history of one scan, and prompt handles on it.

The UI-free core that the web app, the CLI and batch jobs drive::

    s = Session.open("scan.bin", preset="rin")   # labels loaded if present
    p = s.prompt()                                # one person's (or worker's) clicks
    p.click(12345)                                # point index -> p.mask, (N,) bool, via SAM
    p.click(678, positive=False)                  # refines p's own mask
    s.assign(p.mask, semantic=17)                 # instance None: next free id (autosave=True: saved at once)
    s.undo(); s.redo()

Every public method of ``Session`` takes its lock, so several tabs and threads can edit one
scan. Each prompt handle owns its clicks and SAM's refinement state: two tabs refining masks
on the same scan never see each other's clicks.
"""

from __future__ import annotations

import functools
import os
import threading
import traceback
import weakref
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Collection, Optional, Protocol

import numpy as np
import numpy.typing as npt

from ._journal import EDIT, REDO, UNDO, Journal, labels_crc
from .backprojection import backproject
from .candidates import Click
from .core.errors import AnnotatorError, SaveError
from .core.labels import instance_of, pack_labels, read_labels, semantic_of, write_labels
from .core.scan import Scan
from .history import Edit, History  # re-exported: `from annotator.session import Edit, History` stays
from .io import default_label_path, load_scan
from .prepared import PreparedScan, check_preset, default_preset

if TYPE_CHECKING:
    from .segmenter import Segmentation
    from .strays import Strays


@dataclass(frozen=True)
class DiskStamp:
    """What a file was: size, mtime and inode (``exists`` False: no file), and the checksum of its labels when known."""

    size: int
    mtime_ns: int
    inode: int
    crc: Optional[int] = None

    @classmethod
    def of(cls, path: Path, crc: Optional[int]) -> "DiskStamp":
        try:
            st = os.stat(path)
        except OSError:
            return cls(-1, 0, 0, crc)
        return cls(st.st_size, st.st_mtime_ns, st.st_ino, crc)

    @property
    def exists(self) -> bool:
        return self.size >= 0

    def same_file(self, other: "DiskStamp") -> bool:
        return (self.size, self.mtime_ns, self.inode) == (other.size, other.mtime_ns, other.inode)


def _file_crc(path: Path) -> Optional[int]:
    """The labels checksum of a label file's bytes, None when it cannot be read."""
    try:
        return zlib.crc32(Path(path).read_bytes())
    except OSError:
        return None


class Segmenter(Protocol):
    """What a prompt needs from an interactive 2D segmenter (``annotator.segmenter.SamSegmenter``)."""

    def predict(self, prepared: PreparedScan, preset: str, positive: npt.ArrayLike, negative: npt.ArrayLike = (), *,
                new: Optional[Click] = None, box: Optional[tuple[int, int, int, int]] = None,
                state=None, suggested: Optional[npt.NDArray[np.int32]] = None) -> "Segmentation":
        """Ranked (H, W) candidate masks from (K, 2) (row, col) pixel prompts (``Segmentation``);
        with ``state`` (the previous prompt's), ``new`` is the click this prompt adds to it;
        ``suggested``: (H, W) suggested class of the unlabelled pixels, when known."""


class DatasetLabels(Protocol):
    """Other scans' labels a session's suggestions learn from (``annotator.workspace.NearbyLabels``)."""

    def key(self) -> tuple:
        """What those labels are now; cheap (nothing read)."""

    def samples(self) -> tuple[tuple, tuple]:
        """(the key, ``annotator.suggest.TrainingSamples`` of those scans)."""


def _edit(method):
    """Run an editing method under the session's lock, then tell the listeners (outside it) if anything changed."""

    @functools.wraps(method)
    def wrapper(self: "Session", *args, **kwargs):
        error: Optional[BaseException] = None
        with self._lock:
            if self._retired:
                raise AnnotatorError(f"{self.label_path.name}: this session was closed to free memory; "
                                     "open the frame again to edit it")
            if self.read_only:
                raise AnnotatorError(f"{self.label_path.name}: opened read-only; edits are not possible")
            before = self.revision
            try:
                result = method(self, *args, **kwargs)
            except BaseException as exc:  # e.g. the autosave failed: the labels in memory did change
                error = exc
            revision = self.revision
            listeners = list(self._listeners) if revision != before else []
        for listener in listeners:
            try:
                listener(revision)
            except Exception:  # one broken listener must not hide the edit, nor the others
                traceback.print_exc()
        if error is not None:
            raise error
        return result

    return wrapper


class Session:
    """Labels, history and prompts of one scan; thread-safe.

    Args:
        prepared: the scan with its derived arrays (projection, calibration, images).
        label_path: where labels are saved (default: the scan's label file or beside it).
        segmenter: the 2D segmenter of prompts; or ``segmenter_factory`` makes it on the first
            click (default: a new SAM segmenter).
        preset: pseudo-RGB channels SAM sees (default ``annotator.prepared.default_preset``: ``"rin"``,
            range, intensity, near-range reflectivity; ``"rrr"`` for a scan without intensity).
        autosave: write the labels (atomically) after every edit, so none is ever lost.
        journal: keep the undo history in a journal beside the labels (``annotator._journal``),
            so undo works across restarts and after a workspace closed the session; read back here.
        classes: the semantic ids ``assign`` accepts (an ontology's); None: any 16-bit id.
        read_only: every edit is refused and nothing is written (not even the journal's compaction).

    Saving never writes blindly over a change made behind the session's back: before each write
    the label file is compared with what the session last read or wrote (size, mtime, inode,
    then checksum) and the scan file with what it opened (``disk_conflict``). A change makes the
    save fail with the reason in ``conflict`` (the edits stay in memory) until
    ``resolve_conflict`` reloads the file or keeps these labels.
    """

    def __init__(self, prepared: PreparedScan, *, label_path: Optional[Path] = None,
                 segmenter: Optional[Segmenter] = None, segmenter_factory: Optional[Callable[[], Segmenter]] = None,
                 preset: Optional[str] = None, autosave: bool = False,
                 journal: bool = False, classes: Optional[frozenset[int]] = None,
                 read_only: bool = False) -> None:
        scan = prepared.scan
        self.prepared = prepared
        self.preset = check_preset(preset) if preset else default_preset(scan)
        if label_path is None and scan.path is None:
            raise AnnotatorError("scan has no path: pass label_path to save its labels")
        self.label_path = Path(label_path) if label_path else (scan.label_path or default_label_path(scan.path))
        self.labels: npt.NDArray[np.uint32] = (
            scan.labels.copy() if scan.labels is not None else np.zeros(len(scan), dtype=np.uint32)
        )
        self.history = History()
        self.journal = Journal(self.label_path) if journal else None
        self.classes = classes
        self.read_only = read_only
        # what the label and scan files were when read: a save compares the disk with these first
        self._disk: Optional[DiskStamp] = DiskStamp.of(self.label_path, labels_crc(self.labels)) \
            if scan.labels is not None else DiskStamp.of(self.label_path, None)
        self._scan_stamp = DiskStamp.of(scan.path, None) if scan.path is not None else None
        self.conflict: Optional[str] = None  # why the disk holds something else than the session expects
        self.conflicts_found = 0  # counts the changes found behind the session's back (each one is told once)
        self._conflict_seen: Optional[DiskStamp] = None
        if self.journal is not None:
            self.journal.load(self.labels, self.history, write=not read_only)
        self.revision = 0  # bumped on every change; clients compare it to know they are stale
        self.saved_revision = 0
        self.save_error: Optional[str] = None  # why the last save of the labels failed; None once saved
        self._journal_stale = False  # a journal append failed: rewritten from the history on the next save
        self.autosave = autosave
        self._lock = threading.RLock()
        self._segmenter = segmenter
        self._segmenter_factory = segmenter_factory
        self._listeners: list[Callable[[int], None]] = []
        self._prompts: "weakref.WeakSet[Prompt]" = weakref.WeakSet()
        self._retired = False
        self._suggestions = None  # (revision, annotator.suggest.Suggestions, dataset key) of the last suggest()
        self._strays = None  # (revision, annotator.strays.Strays) of the last strays()
        # other scans' labels for the suggestions (a Workspace sets it)
        self.nearby_labels: Optional[DatasetLabels] = None

    @classmethod
    def open(cls, path: str | Path, *, preset: Optional[str] = None, sensor=None, labels: "str | Path | None" = None,
             segmenter: Optional[Segmenter] = None, recording_frame: int = 0, **kwargs) -> "Session":
        """Load a scan (sensor auto-detected) with its labels when a label file exists.

        ``labels`` is where labels are read from (when it exists) and saved to; default: the
        scan's matching ``.label`` file. ``recording_frame`` picks a frame of a pcap/osf file.
        """
        path = Path(path)
        if labels:
            label_path = Path(labels)
        elif path.suffix.lower() in (".pcap", ".osf"):  # one label file per frame, named as a dataset lists them
            label_path = path.with_name(f"{path.stem}_{recording_frame:06d}.label")
        else:
            label_path = default_label_path(path)
        scan = load_scan(path, sensor, labels=label_path if label_path.exists() else False, frame=recording_frame)
        return cls(PreparedScan(scan), label_path=label_path, segmenter=segmenter, preset=preset, **kwargs)

    @property
    def scan(self) -> Scan:
        return self.prepared.scan

    @property
    def projection(self):
        """The scan's range-image grid (``PreparedScan.projection``)."""
        return self.prepared.projection

    # -- prompting ----------------------------------------------------------------------
    @property
    def segmenter(self) -> Segmenter:
        if self._segmenter is None:  # made outside the lock: the factory may take a workspace's lock
            if self._segmenter_factory is not None:
                made = self._segmenter_factory()
            else:
                from .segmenter import SamSegmenter

                made = SamSegmenter()
            with self._lock:
                if self._segmenter is None:
                    self._segmenter = made
        return self._segmenter

    def subscribe(self, listener: Callable[[int], None]) -> None:
        """Call ``listener(revision)`` after every change of the labels (outside the lock)."""
        with self._lock:
            self._listeners.append(listener)

    def prompt(self) -> "Prompt":
        """A new prompt handle: its own clicks, mask and refinement state on this scan."""
        handle = Prompt(self)
        with self._lock:
            self._prompts.add(handle)
        return handle

    def retire(self) -> bool:
        """Close the session for good if nothing would be lost: no unsaved edits, no open prompt.

        Returns False (and changes nothing) otherwise. Later edits raise; the history stays in
        the journal, if the session keeps one.
        """
        with self._lock:
            if self.revision != self.saved_revision or any(not p.closed for p in self._prompts):
                return False
            self._retired = True
            return True

    @property
    def open_prompts(self) -> int:
        """Prompt handles not yet closed (a workspace never evicts a scan that has some)."""
        with self._lock:
            return sum(1 for p in self._prompts if not p.closed)

    def pixels_of(self, indices: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """(K, 2) (row, col) pixels of point indices; invalid points raise an error."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self.scan)):
            raise AnnotatorError(f"point index out of range 0..{len(self.scan) - 1}")
        proj = self.projection
        rows, cols = proj.pixel_row[idx], proj.pixel_col[idx]
        if (rows < 0).any():
            raise AnnotatorError(f"point(s) {idx[rows < 0].tolist()} are no-returns and cannot be prompted")
        return np.stack([rows, cols], axis=1).astype(np.int64)

    def segment(self, positive: npt.ArrayLike, negative: npt.ArrayLike = (), *, new: Optional[Click] = None,
                box: Optional[tuple[int, int, int, int]] = None, state=None) -> "Segmentation":
        """Ranked candidates of (K, 2) (row, col) pixel prompts; ``to_points`` makes one a 3D mask.

        ``state``: the refinement state of the previous prompt (``Segmentation.state``), which
        this one extends by the click ``new``. When suggestions for the current labels are at
        hand (``suggest()`` ran since the last edit), the segmenter sees them too."""
        suggested = self.suggested_image()
        extra = {"suggested": suggested} if suggested is not None else {}
        return self.segmenter.predict(self.prepared, self.preset, positive, negative, new=new, box=box, state=state,
                                      **extra)

    def suggested_image(self) -> Optional[npt.NDArray[np.int32]]:
        """(H, W) int32 suggested semantic id of each unlabelled pixel owner (0 elsewhere), from the
        suggestions of the current labels; None when ``suggest()`` has not run since the last edit."""
        with self._lock:
            cached, revision = self._suggestions, self.revision
            if cached is None or cached[0] != revision:
                return None
            labels = self.labels
            proj = self.projection
            owner = np.where(proj.filled, proj.owner, 0)
            take = proj.filled & (labels[owner] == 0)
            return np.where(take, cached[1].labels[owner], 0).astype(np.int32)

    def mask_class(self, mask: npt.ArrayLike) -> Optional[int]:
        """The class the suggestions give most of the mask's unlabelled points (more than half of
        them), from the latest ``suggest()``, also one made before the last edits; None without
        suggestions or such a class. What the app chooses for a mask before the person does."""
        from .suggest import majority_class

        with self._lock:
            cached, labels = self._suggestions, self.labels
            if cached is None:
                return None
            open_ = self._indices(mask)
            return majority_class(cached[1].labels, open_[labels[open_] == 0])

    def to_points(self, mask2d: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
        """(N,) points of an (H, W) range-image mask, occlusion-aware (``backproject``)."""
        return backproject(mask2d, self.projection, self.prepared.ranges)

    # -- editing ------------------------------------------------------------------------
    def next_instance(self) -> int:
        """The smallest instance id above every id in use."""
        with self._lock:
            return int(instance_of(self.labels).max()) + 1

    @_edit
    def assign(self, mask: npt.ArrayLike, semantic: int, instance: Optional[int] = None, *,
               protect: bool = False, description: str = "", author: str = "") -> Edit:
        """Label the masked points (bool (N,) or indices); ``protect`` leaves labelled points alone.

        ``instance=None`` takes the next free instance id; pass 0 for stuff classes.
        """
        self._check_class(semantic)
        if instance is not None and (isinstance(instance, bool) or not isinstance(instance, (int, np.integer))
                                     or not 0 <= instance <= 0xFFFF):
            raise AnnotatorError(f"instance id {instance!r} outside 0..65535")
        with self._lock:
            idx = self._indices(mask)
            if protect:
                idx = idx[semantic_of(self.labels[idx]) == 0]
            inst = self.next_instance() if instance is None else int(instance)
            new = pack_labels(np.full(len(idx), semantic), np.full(len(idx), inst))
            return self._apply(idx, new, description or f"assign {semantic}/{inst}", author)

    @_edit
    def assign_instances(self, mask: npt.ArrayLike, semantic: int, *, protect: bool = False, description: str = "",
                         author: str = "") -> Edit:
        """``assign`` with new instance ids, one per object the masked points hold side by side
        (``annotator.instances.split_apart``: parts more than 0.6 m apart), as one undoable edit."""
        from .instances import split_apart

        self._check_class(semantic)
        with self._lock:
            idx = self._indices(mask)
            if protect:
                idx = idx[semantic_of(self.labels[idx]) == 0]
            part = split_apart(self.scan.points[idx])
            first, last = self.next_instance(), self.next_instance() + (int(part.max()) if part.size else 0)
            if last > 0xFFFF:
                raise AnnotatorError("no instance ids left (65535 in use)")
            new = pack_labels(np.full(len(idx), semantic), first + part)
            return self._apply(idx, new, description or f"assign {semantic}/{first}-{last}", author)

    def _check_class(self, semantic: int) -> None:
        if isinstance(semantic, bool) or not isinstance(semantic, (int, np.integer)):
            raise AnnotatorError(f"semantic id {semantic!r} is not an integer")
        if not 0 <= semantic <= 0xFFFF:
            raise AnnotatorError(f"semantic id {semantic} outside 0..65535")
        if self.classes is not None and semantic not in self.classes:
            raise AnnotatorError(f"semantic id {semantic} is not a class of the ontology")

    @_edit
    def erase(self, mask: npt.ArrayLike, *, author: str = "") -> Edit:
        """Set the masked points back to unlabelled (0)."""
        with self._lock:
            idx = self._indices(mask)
            return self._apply(idx, np.zeros(len(idx), dtype=np.uint32), "erase", author)

    @_edit
    def set_labels(self, labels: npt.ArrayLike, description: str = "replace labels", *, author: str = "") -> Edit:
        """Replace every label (e.g. with pre-labels) as one undoable edit."""
        labels = np.asarray(labels, dtype=np.uint32)
        with self._lock:
            if labels.shape != self.labels.shape:
                raise AnnotatorError(f"labels have {labels.shape[0]} entries, the scan {len(self.labels)} points")
            return self._apply(np.arange(len(labels)), labels, description, author)

    @_edit
    def prelabel(self, labels: npt.ArrayLike, *, description: str = "pre-labels", author: str = "") -> Edit:
        """Write pre-labels (N,) into the unlabelled points only, as one undoable edit.

        Points labelled meanwhile (another tab accepted a mask while the model ran) keep their label.
        """
        labels = np.asarray(labels, dtype=np.uint32)
        with self._lock:
            if labels.shape != self.labels.shape:
                raise AnnotatorError(f"pre-labels have {labels.shape[0]} entries, the scan {len(self.labels)} points")
            idx = np.flatnonzero((self.labels == 0) & (labels != 0))
            return self._apply(idx, labels[idx], description, author)

    @_edit
    def undo(self, *, others: Collection[str] = ()) -> Optional[Edit]:
        """Revert the newest edit not made by one of ``others`` (the other people editing now).

        Points someone relabelled since keep that label: only those still as the edit left
        them go back. Returns what was reverted, or None when there is nothing to undo.
        """
        with self._lock:
            k = self.history.latest(self.history.done, others)
            if k is None:
                return None
            back = len(self.history.done) - 1 - k
            full = self.history.done[k]
            edit = self.history.undo_at(k, self.labels[full.indices] == full.after)
            self.labels[edit.indices] = edit.before
            self._changed(UNDO, edit, back)
            return edit

    @_edit
    def redo(self, *, others: Collection[str] = ()) -> Optional[Edit]:
        """Re-apply the newest undone edit not made by one of ``others``; returns it, or None.

        As with undo, points relabelled since the undo keep their label.
        """
        with self._lock:
            k = self.history.latest(self.history.undone, others)
            if k is None:
                return None
            back = len(self.history.undone) - 1 - k
            undone = self.history.undone[k]
            edit = self.history.redo_at(k, self.labels[undone.indices] == undone.before)
            self.labels[edit.indices] = edit.after
            self._changed(REDO, edit, back)
            return edit

    @property
    def dirty(self) -> bool:
        with self._lock:
            return self.revision != self.saved_revision

    def save(self, path: str | Path | None = None) -> Path:
        """Write the labels atomically as a SemanticKITTI ``.label`` file; returns its path.

        A failed write of the session's own file raises ``SaveError`` and leaves the session
        dirty, with the reason in ``save_error``, so the next edit or ``save()`` retries it.
        """
        with self._lock:
            own = path is None or Path(path) == self.label_path
            target = Path(path) if path else self.label_path
            if own:
                if self.read_only:
                    raise SaveError(f"{target}: opened read-only; labels not saved")
                conflict = self.disk_conflict()
                if conflict is not None:
                    self.save_error = conflict
                    raise SaveError(conflict + "; the edits are kept in memory")
            try:
                out = write_labels(target, self.labels)
            except OSError as exc:
                reason = f"{target}: labels not saved ({exc.strerror or exc})"
                if not own:
                    raise SaveError(reason) from None
                self.save_error = reason
                raise SaveError(reason + "; the edits are kept in memory and saving is retried") from None
            if own:
                self._disk = DiskStamp.of(target, labels_crc(self.labels))
                self.saved_revision = self.revision
                self.save_error = None
                if self._journal_stale and self.journal is not None:  # written again now that the disk takes writes
                    try:
                        self.journal.rewrite(self.history, self.labels)
                        self._journal_stale = False
                    except OSError:
                        pass
            return out

    def disk_conflict(self) -> Optional[str]:
        """Why writing the label file now would overwrite something this session never saw, or None.

        The scan file changed since it was opened (its labels would not fit it), or the label file
        changed since it was read or written (another server, ``autolabel``, a script): a changed
        size, mtime or inode, and then a changed checksum (a file touched but not changed is fine).
        Sets ``conflict``; a change is read once, not on every retry.
        """
        with self._lock:
            if self._scan_stamp is not None and DiskStamp.of(self.scan.path, None) != self._scan_stamp:
                self.conflict = (f"{self.scan.path}: the scan changed on disk since it was opened; its labels are "
                                 "not written over it (unsaved edits go to the recovery file at shutdown)")
                return self.conflict
            now = DiskStamp.of(self.label_path, None)
            if not now.exists and not self.label_path.parent.is_dir():
                self.conflict = None  # the folder is gone, not the file: the write says why it fails
                return None
            if self._disk is not None and now.same_file(self._disk):
                self.conflict = None
                return None
            if self._conflict_seen is not None and now.same_file(self._conflict_seen):
                return self.conflict
            crc = _file_crc(self.label_path) if now.exists else None
            if now.exists and crc is not None and self._disk is not None and crc == self._disk.crc:
                self._disk = DiskStamp(now.size, now.mtime_ns, now.inode, crc)  # touched, not changed
                self.conflict = None
                return None
            self._conflict_seen = now
            self.conflicts_found += 1
            what = "was deleted" if not now.exists else "changed on disk"
            self.conflict = (f"{self.label_path}: {what} since this server read it (another server, autolabel or a "
                             "script?); not overwritten: reload it, or keep these labels")
            return self.conflict

    @_edit
    def resolve_conflict(self, *, keep_mine: bool, author: str = "") -> str:
        """End a label file ``conflict``: ``keep_mine`` writes these labels over the file (the file's
        contents are kept beside it first, ``.NAME.label.replaced``); else the file's labels become
        the session's, as one undoable edit (undo brings these back). Returns what was done."""
        with self._lock:
            if self.disk_conflict() is None:
                return "no conflict: the label file is as this server last saw it"
            if self._scan_stamp is not None and DiskStamp.of(self.scan.path, None) != self._scan_stamp:
                raise AnnotatorError(self.conflict)
            exists = os.path.lexists(self.label_path)
            disk = read_labels(self.label_path, len(self.labels)) if exists else np.zeros_like(self.labels)
            self._disk = DiskStamp.of(self.label_path, labels_crc(disk))
            self.conflict, self._conflict_seen = None, None
            if keep_mine:
                kept = ""
                if exists:
                    backup = self.label_path.with_name(f".{self.label_path.name}.replaced")
                    write_labels(backup, disk)
                    kept = f"; the file's labels are kept in {backup}"
                self.saved_revision = self.revision - 1  # marks the labels unsaved: written now, or by the next retry
                if self.autosave:
                    self.save()
                return f"kept these labels, written over the file{kept}"
            edit = self._apply(np.arange(len(disk)), disk, "reload the label file from disk", author)
            return f"reloaded the label file from disk ({edit.size} points changed; Z undoes)"

    def labels_copy(self) -> npt.NDArray[np.uint32]:
        """(N,) a consistent copy of the labels (taken under the lock)."""
        with self._lock:
            return self.labels.copy()

    def progress(self) -> dict[int, int]:
        """Labelled valid points per semantic id (0 = unlabelled)."""
        with self._lock:
            sem = semantic_of(self.labels[self.scan.valid])
        ids, counts = np.unique(sem, return_counts=True)
        return {int(i): int(c) for i, c in zip(ids, counts)}

    # -- suggestions --------------------------------------------------------------------
    def suggest(self, *, extra: tuple = ()) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.float32]]:
        """(N,) uint32 suggested semantic ids and (N,) float32 confidences for the unlabelled points,
        from a model of this scan's labels and the other scans' of ``nearby_labels`` (or of
        ``extra`` ``annotator.suggest.TrainingSamples`` when given); 0 where there is none. Changes
        nothing; the model is trained outside the lock and kept until the labels (this scan's or
        the other scans') change."""
        from .suggest import suggest

        with self._lock:
            labels, revision = self.labels.copy(), self.revision
            cached = self._suggestions
        if extra:
            result = suggest(self.prepared, labels, extra=extra)
            return result.labels, result.confidence
        key, samples = self.nearby_labels.samples() if self.nearby_labels is not None else ((), ())
        if cached is not None and cached[0] == revision and cached[2] == key:
            return cached[1].labels, cached[1].confidence
        result = suggest(self.prepared, labels, extra=samples)
        with self._lock:
            self._suggestions = (revision, result, key)
        return result.labels, result.confidence

    def suggestion_inputs(self) -> tuple:
        """What ``suggest()`` would be made from now: this scan's label revision and the other
        scans' labels (``nearby_labels.key()``). Cheap: equal inputs, equal suggestions."""
        return self.revision, (self.nearby_labels.key() if self.nearby_labels is not None else ())

    @_edit
    def accept_suggestions(self, suggested: npt.ArrayLike, confidence: npt.ArrayLike, *, min_confidence: float = 0.5,
                           semantic: Optional[int] = None, author: str = "") -> Edit:
        """Label the unlabelled points whose suggestion (``suggest()``) reaches ``min_confidence``
        (only those of class ``semantic`` when given) as one undoable edit; labelled points, also
        those labelled since the suggestion was made, keep their label."""
        suggested = np.asarray(suggested, np.uint32)
        confidence = np.asarray(confidence, np.float32)
        if suggested.shape != self.labels.shape or confidence.shape != self.labels.shape:
            raise AnnotatorError(f"suggestions have {suggested.shape[0]} entries, the scan {len(self.labels)} points")
        take = (suggested != 0) & (confidence >= min_confidence)
        if semantic is not None:
            take &= semantic_of(suggested) == semantic
        if self.classes is not None:
            take &= np.isin(semantic_of(suggested), list(self.classes))
        what = "suggestions" if semantic is None else f"suggestions of class {semantic}"
        with self._lock:
            idx = np.flatnonzero(take & (self.labels == 0))
            return self._apply(idx, suggested[idx], f"accept {what}", author)

    def strays(self) -> "Strays":
        """The stray labels at class edges of the labels now (``annotator.strays``): slivers and
        islands of a class in another's surface, with the class round them. Changes nothing; cached
        until the labels change."""
        from .strays import find_strays

        with self._lock:
            revision, cached = self.revision, self._strays
            if cached is not None and cached[0] == revision:
                return cached[1]
            labels = self.labels.copy()
        found = find_strays(self.scan.points, self.scan.valid, labels)
        with self._lock:
            self._strays = (revision, found)
        return found

    @_edit
    def accept_strays(self, strays: "Strays", *, author: str = "") -> Edit:
        """Relabel ``strays`` (``strays()``) as proposed, one undoable edit; a point whose label
        changed since they were found keeps its label."""
        if len(strays) and int(strays.indices.max()) >= len(self.labels):
            raise AnnotatorError(f"strays index {int(strays.indices.max())} is past the scan's {len(self.labels)} points")
        still = self.labels[strays.indices] == strays.before
        return self._apply(strays.indices[still], strays.after[still], "clean up strays", author)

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

    def _apply(self, idx: npt.NDArray[np.int64], new: npt.NDArray[np.uint32], description: str,
               author: str) -> Edit:
        before = self.labels[idx].copy()
        changed = before != new
        edit = Edit(idx[changed], before[changed], new[changed], description, author)
        if edit.size:
            self.labels[edit.indices] = edit.after
            self.history.push(edit)
            self._changed(EDIT, edit)
        return edit

    def _changed(self, kind: int, edit: Edit, back: int = 0) -> None:
        self.revision += 1
        if self.journal is not None and not self._journal_stale:
            # before the labels: a crash in between cuts the history, never corrupts it
            try:
                self.journal.append(kind, edit, self.labels, back)
                if self.journal.outgrown(self.history):  # old edits dropped off the history: not kept for ever
                    self.journal.rewrite(self.history, self.labels)
            except OSError:  # a partial journal must not be replayed; the next good save rewrites it
                self.journal.discard()
                self._journal_stale = True
        if self.autosave:
            self.save()


class Prompt:
    """One person's clicks on a scan and the mask they give; made by ``Session.prompt()``.

    Attributes:
        clicks: (point index, positive) in the order they were made.
        mask: (N,) bool of the candidate shown; None before any click, all False after
            negative clicks only.
        candidates: the ranked candidates of the last decode (``annotator.candidates.Candidate``).
        shown: index of the candidate ``mask`` shows (0: the best; ``cycle()`` moves on).
        box: (row0, col0, row1, col1) range-image pixels, corners included, that bound the
            prompt (``set_box``), or None.
    """

    def __init__(self, session: Session) -> None:
        self.session = session
        self.clicks: list[tuple[int, bool]] = []
        self.box: Optional[tuple[int, int, int, int]] = None
        self.mask: Optional[npt.NDArray[np.bool_]] = None
        self.candidates: list = []
        self.shown = 0
        self.closed = False
        self._segmentation = None
        self._lock = threading.Lock()

    @property
    def positive(self) -> list[int]:
        return [i for i, pos in self.clicks if pos]

    @property
    def negative(self) -> list[int]:
        return [i for i, pos in self.clicks if not pos]

    def click(self, point: int, *, positive: bool = True) -> npt.NDArray[np.bool_]:
        """Add a click on point ``point`` (file order) and return the new (N,) mask.

        When segmenting fails, this click is taken back (whichever kind it was) and the
        error is raised: the handle stays as it was before the click.
        """
        with self._lock:
            self.session.pixels_of([point])  # a no-return or bad index fails before anything changes
            self.clicks.append((int(point), bool(positive)))
            try:
                return self._run()
            except BaseException:
                self.clicks.pop()
                raise

    def set_box(self, corner: tuple[int, int], other: tuple[int, int]) -> npt.NDArray[np.bool_]:
        """Bound the prompt by the box between two range-image pixels (row, col), both included, and
        return the new (N,) mask. SAM takes the box with the clicks and every candidate is clipped
        to it; a box alone is a prompt. SAM sees the box in the window of its centre (or of the last
        positive click): a box wider than a window (``SegmenterConfig.window_width``) is cut to it.
        A new box replaces the last one and starts the refinement afresh (the clicks stay). When
        segmenting fails, the prompt stays as it was."""
        h, w = self.session.projection.shape
        (ra, ca), (rb, cb) = (int(corner[0]), int(corner[1])), (int(other[0]), int(other[1]))
        if not (0 <= min(ra, rb) and max(ra, rb) < h and 0 <= min(ca, cb) and max(ca, cb) < w):
            raise AnnotatorError(f"box corners ({ra}, {ca}), ({rb}, {cb}) lie outside the {h} x {w} range image")
        with self._lock:
            before = (self.box, self._segmentation)
            self.box, self._segmentation = (min(ra, rb), min(ca, cb), max(ra, rb), max(ca, cb)), None
            try:
                return self._run()
            except BaseException:
                self.box, self._segmentation = before
                raise

    def cycle(self) -> Optional[npt.NDArray[np.bool_]]:
        """Show the next candidate of the last click (wrapping round); returns its (N,) mask."""
        with self._lock:
            if not self.candidates:
                return None
            self._show((self.shown + 1) % len(self.candidates))
            return self.mask

    def choose(self, k: int) -> npt.NDArray[np.bool_]:
        """Show candidate ``k`` of the last click (0 = the best; the candidates are distinct, IoU
        <= 0.95 between any two); the next click refines it. Returns its (N,) mask."""
        with self._lock:
            if not 0 <= k < len(self.candidates):
                raise AnnotatorError(f"no candidate {k + 1}: the last click gave {len(self.candidates)}")
            self._show(k)
            return self.mask

    def candidate_points(self, k: int) -> npt.NDArray[np.bool_]:
        """(N,) points of candidate ``k`` (for previews; what is shown does not change)."""
        with self._lock:
            if not 0 <= k < len(self.candidates):
                raise AnnotatorError(f"no candidate {k + 1}: the last click gave {len(self.candidates)}")
            return self.session.to_points(self.candidates[k].mask)

    def undo_click(self) -> Optional[npt.NDArray[np.bool_]]:
        """Take the last click back (decoded afresh); returns the mask, None when no positive is left."""
        with self._lock:
            before = (list(self.clicks), self.mask, self.candidates, self.shown, self._segmentation)
            if self.clicks:
                self.clicks.pop()
            self._segmentation = None
            if not self.positive and self.box is None:
                self.mask, self.candidates = None, []
                return None
            try:
                return self._run()
            except BaseException:  # the handle stays as it was
                self.clicks, self.mask, self.candidates, self.shown, self._segmentation = before
                raise

    def clear(self) -> None:
        """Forget every click, the box and the mask."""
        with self._lock:
            self.clicks, self.mask, self.candidates, self._segmentation, self.box = [], None, [], None, None

    def close(self) -> None:
        """Release the handle (its scan may then be evicted from a workspace)."""
        self.clear()
        self.closed = True

    def _run(self) -> npt.NDArray[np.bool_]:
        if self.closed:
            raise AnnotatorError("this prompt was closed; ask the session for a new one")
        if not self.positive and self.box is None:
            if self.clicks:  # negatives alone select nothing
                self.mask, self.candidates = np.zeros(len(self.session.scan), bool), []
                return self.mask
            raise AnnotatorError("a prompt needs at least one positive click")
        s = self.session
        previous = self._segmentation.state(self.shown) if self._segmentation is not None else None
        new = None
        if previous is not None:  # the click this prompt adds to the previous one
            point, positive = self.clicks[-1]
            (row, col), = s.pixels_of([point])
            new = Click(int(row), int(col), positive)
        segmentation = s.segment(s.pixels_of(self.positive), s.pixels_of(self.negative), new=new,
                                 box=self.box, state=previous)
        if not segmentation.candidates:  # a box over no returns
            raise AnnotatorError("nothing to select in this box: it holds no returns")
        self._segmentation = segmentation
        self.candidates = segmentation.candidates
        self._show(0)
        return self.mask

    def _show(self, k: int) -> None:
        self.shown = k
        self.mask = self.session.to_points(self.candidates[k].mask)
