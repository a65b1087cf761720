"""``Workspace``: the sessions of every frame of a dataset (or of one scan), for the app, CLI and batch jobs.

Opening a scan and encoding its SAM windows are slow, so the workspace opens sessions lazily,
keeps a few in memory, prepares frames in background threads and tells listeners when a
frame's labels change::

    ws = Workspace("/data/sequences/00", labels_dir="/tmp/labels")
    s = ws.session(0)                 # opened on first use; edits are saved at once
    ws.prefetch(1)                    # open and encode frame 1 in the background
    ws.on_change(lambda frame, revision: ...)
    ws.prelabel(0)                    # a model's or zero-shot pre-labels into frame 0's unlabelled points
    ws.propagate_next(0)              # frame 0's labels carried to frame 1 (poses needed)
    ws.session(2).suggest()           # suggestions from frame 2's labels and those of the labelled frames nearest it
    data = ws.export_zip()            # SemanticKITTI layout, names as on disk

Eviction never drops work: a session with unsaved edits or an open prompt handle stays, and
an evicted session refuses further edits. Sessions keep their undo history in a journal beside
their labels, so it comes back when a frame is reopened, after eviction or a restart alike.
"""

from __future__ import annotations

import itertools
import os
import threading
import traceback
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Literal, Optional

import numpy as np
import numpy.typing as npt
from sam_adapter import EncodeCancel, EncodeCancelled

from . import _recovery, assist
from .core.atomic import remove_stale_temps
from .core.errors import AnnotatorError, SaveError
from .core.ontology import Ontology
from .core.labels import read_labels
from .io import Frame, open_dataset
from .prepared import PreparedScan, check_preset
from .propagation import keyframe_points, propagate_scan
from .history import Edit
from .session import Segmenter, Session
from .suggest import warm_up

if TYPE_CHECKING:
    from .prelabel import Prelabeler
    from .suggest import TrainingSamples

ChangeListener = Callable[[int, int], None]
DATASET_FRAMES = 3  # labelled frames, the nearest first, whose labels also train a frame's suggestions
_STAT_FRAMES = 16  # the nearest frames' label files are stat'ed, the rest looked up in their folder's listing
Stage = Literal["closed", "opening", "encoding", "ready", "failed"]


@dataclass(frozen=True)
class Preparation:
    """How far a frame is from its first click.

    Attributes:
        stage: ``closed`` (not opened), ``opening`` (loading, projecting, building the image),
            ``encoding`` (SAM windows), ``ready`` or ``failed``.
        encoded, windows: SAM windows encoded so far, of how many (0 of 0 before they are planned).
        error: the one-line reason when ``failed``.
    """

    stage: Stage
    encoded: int = 0
    windows: int = 0
    error: str = ""


@dataclass(frozen=True)
class Prelabelled:
    """What ``Workspace.prelabel`` did: the edit (unlabelled points only), the proposals of unknown
    class left for a person to name (point indices each), where the pre-labels came from."""

    edit: Edit
    to_name: list[npt.NDArray[np.int64]]
    source: str


@dataclass(frozen=True)
class Propagated:
    """What ``Workspace.propagate_next`` did: the pre-label edit on the next frame and the (N,)
    packed labels carried there (0 where no labelled point was near)."""

    edit: Edit
    carried: npt.NDArray[np.uint32]


def _outward(i: int, n: int) -> Iterator[int]:
    """The frames of 0..n-1 other than ``i``, the nearest first (at each distance, the earlier one first)."""
    for d in range(1, max(i + 1, n - i)):
        if i - d >= 0:
            yield i - d
        if i + d < n:
            yield i + d


@dataclass(frozen=True)
class NearbyLabels:
    """The labelled frames near frame ``frame`` of a workspace, as its session's suggestions take
    them (``Session.nearby_labels``): ``key()`` says what their labels are now, cheaply; ``samples()``
    gives (key, their training rows)."""

    workspace: "Workspace"
    frame: int

    def key(self) -> tuple:
        return self.workspace.dataset_key(self.frame)

    def samples(self) -> tuple[tuple, tuple["TrainingSamples", ...]]:
        return self.workspace.dataset_samples(self.frame)


class Workspace:
    """Lazily opened, cached sessions of every frame of a dataset.

    Args:
        path: a scan file, a folder of scans, or a SemanticKITTI / RELLIS-3D layout.
        profile: sensor profile name or object (``--sensor``); default detected per scan.
        labels_dir: where labels are read and written (default: beside the scans).
        preset: pseudo-RGB channels SAM sees; None: each scan's ``annotator.prepared.default_preset``.
        segmenter: the 2D segmenter every session shares; default SAM with ``segmenter_config``,
            made on first use (loading the model takes about a second).
        keep: sessions kept open beyond those that cannot be evicted.
        autosave: sessions write their labels after every edit.
        ontology: when given, sessions refuse class ids it does not define.
        import_labels: with ``labels_dir``, a scan whose labels are not there yet (no label file,
            no journal) starts from the dataset's own labels beside the scans, as one undoable
            edit saved to ``labels_dir``; never over labels already in ``labels_dir``. A demo
            sequence (``demo_truth.json``) is not imported: its labels are the ground truth to
            check against, and the demo is labelled from scratch.
        prelabel_model: a pre-label model file (``annotator train``) for ``prelabel``; without
            one (or while the file does not exist yet) ``prelabel`` makes zero-shot proposals.
        read_only: sessions refuse every edit and nothing is written (another process holds
            the labels: ``serve --read-only``).
        prompt_slots: how many prompts segment at once (``prompt_slot``; default: one per core).

    Temp files that killed writes left in the label folders are removed on opening. A frame
    that fails to open is remembered (``preparation`` says why) and not opened again until its
    scan or label file changes. Labels that cannot be saved (a read-only or full disk, a label
    file changed behind the session's back) are kept in a recovery file (``annotator._recovery``)
    while saves fail and at ``close``.
    """

    def __init__(self, path: str | Path, *, profile=None, labels_dir: "str | Path | None" = None,
                 preset: Optional[str] = None, segmenter: Optional[Segmenter] = None, segmenter_config=None,
                 keep: int = 4, autosave: bool = True, ontology: Optional[Ontology] = None,
                 import_labels: bool = False, prelabel_model: "str | Path | None" = None,
                 read_only: bool = False, prompt_slots: Optional[int] = None) -> None:
        if labels_dir is not None and Path(labels_dir).exists() and not Path(labels_dir).is_dir():
            raise AnnotatorError(f"{labels_dir}: --labels-dir is a file, not a folder")
        self.dataset = open_dataset(path, profile, labels_dir=labels_dir)
        self.ontology = ontology
        self.read_only = read_only
        if not read_only:
            for folder in {Path(f.label_path).parent for f in self.dataset.frames}:
                remove_stale_temps(folder)
        self.profile = profile
        self.preset = check_preset(preset) if preset else None
        self.keep = keep
        self.autosave = autosave
        self._segmenter = segmenter
        self._segmenter_config = segmenter_config
        self._sessions: "OrderedDict[int, Session]" = OrderedDict()
        self._preparation: dict[int, Preparation] = {}
        self._focus: dict[int, float] = {}  # frame -> range image column to encode first (a click)
        self._in_flight: dict[tuple[int, int], EncodeCancel] = {}  # (frame, window) of a background encode under way
        self._prompts_waiting = 0  # clicks waiting for SAM: background encodes hold off meanwhile
        self._prompt_slots = threading.Semaphore(prompt_slots or max(1, os.cpu_count() or 1))
        self._segmenter_lock = threading.Lock()
        self.prelabel_model = Path(prelabel_model) if prelabel_model else None
        self._prelabeler: Optional["Prelabeler"] = None
        self._prelabeler_mtime: Optional[int] = None
        self._prelabeler_lock = threading.Lock()
        self._opening: dict[int, threading.Lock] = {}
        self._samples: dict[int, tuple[tuple, Optional["TrainingSamples"]]] = {}  # frame -> (labels stamp, rows)
        self._samples_lock = threading.Lock()
        self._listeners: list[ChangeListener] = []
        self._threads: dict[int, threading.Thread] = {}
        self._closing = threading.Event()
        self._lock = threading.RLock()
        self._failed: dict[int, tuple[tuple, AnnotatorError]] = {}  # frame -> (its files' stamps, why it failed)
        self._recovery_name = _recovery.new_path()
        self._recovery_lock = threading.Lock()
        self.recovery_path: Optional[Path] = None  # this run's recovery file while it holds unsaved labels
        # where the dataset itself keeps each frame's labels (None: no import)
        self._own_labels: Optional[list[Path]] = None
        self.imported: dict[int, str] = {}  # frame -> what the import did ("imported ... from ...", or why not)
        if labels_dir is not None and import_labels and not read_only:
            own = open_dataset(path, profile).frames
            if len(own) == len(self.dataset.frames):
                self._own_labels = [Path(f.label_path) for f in own]

    # -- frames -----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.dataset)

    @property
    def frames(self) -> list[Frame]:
        return self.dataset.frames

    def name(self, i: int) -> str:
        return self.dataset.frames[i].name

    def class_shares(self, *, sample: int = 24) -> dict[int, float]:
        """Each semantic id's share of the labelled points of up to ``sample`` frames spread over the
        dataset (their label files here, else the dataset's own beside the scans); {} when none is labelled.
        Unreadable label files are left out."""
        frames = self.dataset.frames
        if not frames:
            return {}
        counts = np.zeros(0x10000, np.int64)
        for i in np.unique(np.linspace(0, len(frames) - 1, min(sample, len(frames))).round().astype(int)):
            paths = [Path(frames[i].label_path)] + ([self._own_labels[i]] if self._own_labels is not None else [])
            path = next((p for p in paths if p.is_file()), None)
            if path is None:
                continue
            try:
                labels = read_labels(path)
            except AnnotatorError:
                continue
            counts += np.bincount(labels & 0xFFFF, minlength=0x10000)
        counts[0] = 0
        total = int(counts.sum())
        return {int(k): float(counts[k] / total) for k in np.flatnonzero(counts)} if total else {}

    @property
    def segmenter(self) -> Segmenter:
        """The segmenter every session prompts through (SAM unless one was given)."""
        # Not under self._lock: loading the model takes a second, and a click's marker must not
        # wait for it (add_prompt reads the preparation stage, which takes self._lock).
        with self._segmenter_lock:
            if self._segmenter is None:
                from .segmenter import SamSegmenter, SegmenterConfig

                self._segmenter = SamSegmenter(self._segmenter_config or SegmenterConfig())
            return self._segmenter

    # -- sessions ---------------------------------------------------------------------
    def session(self, i: int) -> Session:
        """The session of frame ``i``, opened on first use (labels from disk when present)."""
        if not 0 <= i < len(self):
            raise AnnotatorError(f"frame {i} out of range 0..{len(self) - 1}")
        with self._lock:
            if i in self._sessions:
                self._sessions.move_to_end(i)
                return self._sessions[i]
            opening = self._opening.setdefault(i, threading.Lock())
        with opening:  # two tabs asking for the same new frame open it once
            with self._lock:
                if i in self._sessions:
                    return self._sessions[i]
                failed = self._failed.get(i)
                if failed is not None and failed[0] == self._stamps(i):
                    raise failed[1]  # the same files fail the same way: not opened (and reported) again
                self._set_stage(i, "opening")
            try:
                session = self._open(i)
            except Exception as exc:
                error = self._fail(i, exc)
                with self._lock:
                    self._failed[i] = (self._stamps(i), error)
                if error is exc:
                    raise
                raise error from exc
            with self._lock:
                self._failed.pop(i, None)
                self._sessions[i] = session
                self._evict(keep_frame=i)
            return session

    def open_sessions(self) -> list[int]:
        """Frames whose sessions are in memory, least recently used first."""
        with self._lock:
            return list(self._sessions)

    def _stamps(self, i: int) -> tuple:
        """(size, mtime, inode) of frame ``i``'s scan, label and journal files: a failed frame is tried
        again when one of them changes."""
        from ._journal import journal_path

        frame = self.dataset.frames[i]
        out = []
        for path in (frame.scan_path, frame.label_path, journal_path(frame.label_path)):
            try:
                st = path.stat()
                out.append((st.st_size, st.st_mtime_ns, st.st_ino))
            except OSError:
                out.append(None)
        return tuple(out)

    def _open(self, i: int) -> Session:
        frame = self.dataset.frames[i]
        scan = self.dataset.load(i)
        session = Session(PreparedScan(scan), label_path=frame.label_path, segmenter_factory=lambda: self.segmenter,
                          preset=self.preset, autosave=self.autosave, journal=True,
                          classes=frozenset(self.ontology.labels) if self.ontology is not None else None,
                          read_only=self.read_only)
        self._import_labels(i, session)
        session.subscribe(lambda revision, i=i: self._notify(i, revision))
        session.nearby_labels = NearbyLabels(self, i)
        return session

    def _import_labels(self, i: int, session: Session) -> None:
        """Start frame ``i`` from the dataset's own labels when ``labels_dir`` has none for it yet."""
        from ._journal import journal_path

        if self._own_labels is None:
            return
        own, mine = self._own_labels[i], Path(self.dataset.frames[i].label_path)
        if own == mine or not own.is_file() or mine.exists() or journal_path(mine).exists():
            return  # nothing to import, or the user's labels (or edits) are there: never overwritten
        if (self.dataset.frames[i].scan_path.parent.parent / "demo_truth.json").is_file():
            self.imported[i] = f"not imported {own.name}: the demo's labels are its ground truth"
            return
        try:
            labels = read_labels(own)
            session.set_labels(labels, description=f"import {own}", author="import")
        except AnnotatorError as exc:
            self.imported[i] = f"labels beside the scan not imported: {exc}"
            return
        self.imported[i] = f"imported {int((labels != 0).sum())} labelled points from {own}; Z undoes"

    def _evict(self, keep_frame: int) -> None:
        """Close the least recently used sessions beyond ``keep``; never ``keep_frame``, nor one
        with unsaved edits or open prompts (``Session.retire`` checks and closes in one step)."""
        for old in list(self._sessions):
            if len(self._sessions) <= self.keep:
                return
            session = self._sessions[old]
            if old == keep_frame or not session.retire():
                continue
            del self._sessions[old]  # its history is in its journal
            self._preparation.pop(old, None)

    # -- preparation ------------------------------------------------------------------
    def preparation(self, i: int) -> Preparation:
        """Where frame ``i`` stands on the way to its first click."""
        with self._lock:
            return self._preparation.get(i, Preparation("closed"))

    def encoding(self) -> bool:
        """Whether some frame's SAM windows are being encoded now (background work should yield)."""
        with self._lock:
            return any(p.stage == "encoding" for p in self._preparation.values())

    def prepare(self, i: int) -> Preparation:
        """Open frame ``i``, build its image and prompt geometry, encode its SAM windows, then
        compute what its first suggestions need (``annotator.suggest.warm_up``) (blocking).

        A failure is kept as the frame's ``Preparation`` (stage ``failed``, one-line error)
        and returned, not raised: the app shows it in the tab.
        """
        try:
            session = self.session(i)
            segmenter = session.segmenter
            encode = getattr(segmenter, "encode_view", None)
            if encode is None:  # a segmenter without windows: nothing to prepare
                self._set_stage(i, "ready")
                return self.preparation(i)
            views = segmenter.windows(session.prepared, session.preset).views
            geometry = getattr(segmenter, "prepare_geometry", None)
            if geometry is not None:  # what a click would otherwise compute first (~0.2 s)
                geometry(session.prepared, session.preset)
            self._set_stage(i, "encoding", 0, len(views))
            done: set[int] = set()
            while len(done) < len(views) and not self._closing.is_set():
                # asked again after every window: a click (focus) moves its window to the front
                order = segmenter.encode_order(session.prepared, session.preset, near_column=self._focus.get(i))
                k = next(k for k in order if k not in done)
                cancel = self._start_background_encode(i, k)
                if cancel is None:
                    continue  # a click is waiting for SAM: asked again in a moment
                try:
                    encode(session.prepared, session.preset, k, cancel=cancel)
                except EncodeCancelled:
                    continue  # a click needed the cores: window k was not cached and stays in the queue
                finally:
                    with self._lock:
                        self._in_flight.pop((i, k), None)
                done.add(k)
                n = len(done)
                self._set_stage(i, "encoding" if n < len(views) else "ready", n, len(views))
            if not self._closing.is_set():  # then what the first suggestions would wait for
                self._warm_suggestions(session)
        except Exception as exc:  # shown to the user, never swallowed
            self._fail(i, exc)
        return self.preparation(i)

    @staticmethod
    def _warm_suggestions(session: Session) -> None:
        """``annotator.suggest.warm_up`` for a prepared frame; a failure there is not the frame's
        (it is ready to label): it is logged, and the suggestions' own round reports it when asked."""
        try:
            warm_up(session.prepared)
        except Exception:
            traceback.print_exc()

    def focus(self, i: int, column: float) -> None:
        """Encode next the SAM window of frame ``i`` holding range image ``column`` (where a person clicked)."""
        with self._lock:
            self._focus[i] = float(column)

    @contextmanager
    def prompt_slot(self) -> Iterator[None]:
        """Hold one of the ``prompt_slots`` places of the prompts that segment at once (first come,
        first served). Ten tabs clicking at once on two cores made ten SAM runs share them (each one
        slower) and hold ten clicks' temporaries at once (``bench/load.py``, bench/RESULTS.md)."""
        with self._prompt_slots:
            yield

    @contextmanager
    def prompt_waiting(self, i: int, column: float) -> Iterator[None]:
        """While a click on frame ``i`` at range image ``column`` waits for SAM: the background encodes
        in flight are cancelled (their windows go back in the queue), none starts until the block
        ends, and then the click's window comes first (``focus``). The click's own encode gets the cores.
        When that window is encoded already, only ``focus``: the background work goes on."""
        self.focus(i, column)
        window = self._missing_window(i, column)
        if window is None:
            yield
            return
        # the click's own window, under way, goes on: the click waits for it (cache key lock), not for a new one
        with self.encoding_paused(keep=(i, window)):
            yield

    @contextmanager
    def encoding_paused(self, *, keep: Optional[tuple[int, int]] = None) -> Iterator[None]:
        """No background encode starts while the block runs; those in flight, but for ``keep`` (frame,
        window), are cancelled and go back in the queue. Prompts still encode what they need."""
        with self._lock:
            self._prompts_waiting += 1
            for key, cancel in self._in_flight.items():
                if key != keep:
                    cancel.cancel()
        try:
            yield
        finally:
            with self._lock:
                self._prompts_waiting -= 1

    def _missing_window(self, i: int, column: float) -> Optional[int]:
        """The SAM window of frame ``i`` holding ``column`` when it still has to be encoded (-1 when
        unknown: the scan is still opening), None when it is encoded."""
        with self._lock:
            session = self._sessions.get(i)
        segmenter = self._segmenter
        if session is None or segmenter is None or not hasattr(segmenter, "is_encoded"):
            return -1
        k = next(iter(segmenter.encode_order(session.prepared, session.preset, near_column=column)))
        return None if segmenter.is_encoded(session.prepared, session.preset, k) else k

    def _start_background_encode(self, i: int, k: int) -> Optional[EncodeCancel]:
        """A cancel handle for the background encode of frame ``i``'s window ``k``, registered as in
        flight; None (after a short wait) while a click waits for SAM."""
        with self._lock:
            if not self._prompts_waiting:
                cancel = EncodeCancel()
                self._in_flight[(i, k)] = cancel
                return cancel
        self._closing.wait(0.05)
        return None

    def prefetch(self, i: int) -> Optional[threading.Thread]:
        """Prepare frame ``i`` in a background thread (no-op when out of range, prepared or under way)."""
        if self._closing.is_set() or not 0 <= i < len(self):
            return None
        with self._lock:
            if self._closing.is_set() or self.preparation(i).stage in ("ready", "failed"):
                return None
            running = self._threads.get(i)
            if running is not None and running.is_alive():
                return None
            t = threading.Thread(target=self.prepare, args=(i,), name=f"prepare-{i}", daemon=True)
            # Started under the lock: close() must never see (and join) a thread that is not yet started,
            # and a second prefetch must see this one alive.
            t.start()
            self._threads[i] = t
        return t

    def _set_stage(self, i: int, stage: Stage, encoded: int = 0, windows: int = 0) -> None:
        with self._lock:
            self._preparation[i] = Preparation(stage, encoded, windows)

    def _fail(self, i: int, exc: Exception) -> AnnotatorError:
        """Keep frame ``i``'s failure as its preparation; returns it as a one-line ``AnnotatorError``."""
        if isinstance(exc, AnnotatorError):
            error = exc
        else:  # a bug, or a file the loaders did not foresee: in the server log once, one line in the tab
            traceback.print_exception(exc)
            error = AnnotatorError(f"{self.name(i)}: cannot open ({type(exc).__name__}: {exc})")
        with self._lock:
            self._preparation[i] = Preparation("failed", error=str(error))
        return error

    # -- the other frames' labels for a frame's suggestions --------------------------
    def dataset_key(self, i: int) -> tuple:
        """What the other frames' labels behind frame ``i``'s suggestions are now: ((frame, stamp), ...)
        of its ``DATASET_FRAMES`` nearest labelled frames. Cheap (a file's stat, a session's
        revision; nothing read), so a frame's suggestions can be judged stale on the UI path."""
        with self._lock:
            sessions = dict(self._sessions)
        return tuple(itertools.islice(self._nearest_labelled(i, sessions), DATASET_FRAMES))

    def dataset_samples(self, i: int) -> tuple[tuple, tuple["TrainingSamples", ...]]:
        """(key, samples): training rows of the ``DATASET_FRAMES`` labelled frames nearest to frame
        ``i`` (their labels in memory when open, else their label files), for ``Session.suggest``;
        the key is ``dataset_key(i)`` after their rows were read. A frame that cannot be read is
        left out (and the next one taken)."""
        with self._lock:
            sessions = dict(self._sessions)  # (the sessions' locks are taken without the workspace's)
        key, samples = [], []
        for j, stamp in self._nearest_labelled(i, sessions):
            if len(samples) >= DATASET_FRAMES:
                break
            got = self._frame_samples(j, stamp, sessions.get(j))
            if got is not None:
                key.append((j, stamp))
                samples.append(got)
        return tuple(key), tuple(samples)

    def _nearest_labelled(self, i: int, sessions: dict) -> Iterator[tuple[int, tuple]]:
        """(frame, labels stamp) of the labelled frames other than ``i``, the nearest first, without
        those known to fail to read with the labels they have now."""
        listings: dict[str, frozenset[str]] = {}
        for step, j in enumerate(_outward(i, len(self))):
            # near frames are stat'ed; far ones looked up in one listing per label folder, not a stat each
            stamp = self._labels_stamp(j, sessions.get(j), listings if step >= _STAT_FRAMES else None)
            if stamp is None:
                continue
            with self._samples_lock:
                cached = self._samples.get(j)
            if cached is not None and cached[0] == stamp and cached[1] is None:
                continue
            yield j, stamp

    def _labels_stamp(self, j: int, session: Optional[Session],
                      listings: Optional[dict[str, frozenset[str]]]) -> Optional[tuple]:
        """What frame ``j``'s labels are now (None: it has none): an open session's revision, else
        its label file's size and mtime. ``listings``, when given, caches the names in each label
        folder, and a file not listed there is not stat'ed."""
        if session is not None:
            return ("session", id(session), session.revision) if session.labels.any() else None
        path = os.fspath(self.dataset.frames[j].label_path)  # strings: pathlib costs more than the stat
        if listings is not None:
            folder, name = os.path.split(path)
            if folder not in listings:
                try:
                    listings[folder] = frozenset(os.listdir(folder or "."))
                except OSError:
                    listings[folder] = frozenset()
            if name not in listings[folder]:
                return None
        try:
            st = os.stat(path)
        except OSError:
            return None
        return ("file", st.st_size, st.st_mtime_ns) if st.st_size else None

    def _frame_samples(self, j: int, stamp: tuple, session: Optional[Session]) -> Optional["TrainingSamples"]:
        from .suggest import training_samples

        with self._samples_lock:
            cached = self._samples.get(j)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        try:
            if session is not None:
                prepared, labels = session.prepared, session.labels_copy()
            else:
                scan = self.dataset.load(j)
                prepared, labels = PreparedScan(scan), scan.labels
            got = training_samples(prepared, labels) if labels is not None and labels.any() else None
        except AnnotatorError:
            got = None
        with self._samples_lock:
            self._samples[j] = (stamp, got)
        return got

    # -- pre-labels and propagation ---------------------------------------------------
    def prelabeler(self) -> Optional["Prelabeler"]:
        """The pre-label model, loaded again whenever its file changed (background training); None without one."""
        if self.prelabel_model is None or not self.prelabel_model.exists():
            return None
        mtime = self.prelabel_model.stat().st_mtime_ns
        with self._prelabeler_lock:
            if self._prelabeler is None or mtime != self._prelabeler_mtime:
                from .prelabel import Prelabeler

                self._prelabeler, self._prelabeler_mtime = Prelabeler(self.prelabel_model, threads=1), mtime
            return self._prelabeler

    def prelabel(self, i: int, *, author: str = "") -> Prelabelled:
        """Pre-label frame ``i`` (``assist.prelabels``: the model's labels, else zero-shot proposals)
        as one undoable edit into its unlabelled points; proposals of unknown class are returned to name."""
        session, model = self.session(i), self.prelabeler()
        found = assist.prelabels(session, ontology=self.ontology, model=model,
                          model_name=self.prelabel_model.name if model is not None else "")
        edit = session.prelabel(found.labels, description=f"pre-label ({found.source})", author=author)
        return Prelabelled(edit, found.to_name, found.source)

    def propagate_next(self, i: int, *, author: str = "") -> Propagated:
        """Carry frame ``i``'s labels to the next frame of its sequence (``propagate``)."""
        if i + 1 >= len(self) or self.frames[i + 1].sequence != self.frames[i].sequence:
            raise AnnotatorError("this is the last scan of its sequence: nothing to propagate to")
        return self.propagate(i, i + 1, author=author)

    def propagate(self, i: int, there: int, *, author: str = "") -> Propagated:
        """Carry frame ``i``'s labels to frame ``there`` of the same sequence through their poses
        (``annotator.propagation``), as one pre-label edit there (its unlabelled points only)."""
        if not 0 <= there < len(self) or there == i or self.frames[there].sequence != self.frames[i].sequence:
            raise AnnotatorError(f"frame {there} is not another frame of frame {i}'s sequence")
        pose_here, pose_there = self.dataset.pose(i), self.dataset.pose(there)
        if pose_here is None or pose_there is None:
            raise AnnotatorError("the sequence has no poses.txt: labels cannot be carried between scans")
        source, target = self.session(i), self.session(there)
        key = keyframe_points(source.scan.points, source.scan.valid, source.labels_copy(), pose_here)
        if not len(key[1]):
            raise AnnotatorError("this scan has no labels to propagate yet")
        carried, _ = propagate_scan([key], target.scan.points, target.scan.valid, pose_there)
        edit = target.prelabel(carried, description=f"propagated from {self.name(i)}", author=author)
        return Propagated(edit, carried)

    def carried_objects(self, i: int, carried: npt.NDArray[np.uint32]) -> list[assist.Offer]:
        """The things of ``carried`` (``Propagated.carried``) found again by SAM on frame ``i``
        (``assist.carried_objects``): each offered with its class and instance, for a person to accept."""
        return assist.carried_objects(self.session(i), carried, ontology=self.ontology)

    # -- changes ----------------------------------------------------------------------
    def on_change(self, listener: ChangeListener) -> None:
        """Call ``listener(frame_index, revision)`` after every change of a frame's labels."""
        with self._lock:
            self._listeners.append(listener)

    def _notify(self, i: int, revision: int) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                listener(i, revision)
            except Exception:  # one broken listener must not stop the others
                traceback.print_exc()

    # -- export and shutdown ----------------------------------------------------------
    def export_zip(self, *, submission: bool = False) -> bytes:
        """SemanticKITTI-layout labels of every labelled frame as a zip, named and checked against
        their scans and the ontology as ``annotator export`` does (``annotator.export``).

        A frame is in the zip when its label file exists or its open session has edits; open
        sessions give their labels from memory. ``submission``: the ``predictions/`` layout, every frame.
        """
        from .export import export_entries, zip_bytes

        def session_of(i: int) -> Optional[Session]:
            with self._lock:
                return self._sessions.get(i)

        def labels_of(i: int):
            frame, session = self.dataset.frames[i], session_of(i)
            on_disk = Path(frame.label_path).exists()
            if session is not None and (session.revision or on_disk):
                return session.labels_copy()
            return read_labels(frame.label_path) if on_disk else None

        def point_count(i: int) -> int:
            session = session_of(i)
            return len(session.scan) if session is not None else len(self.dataset.load(i, labels=False))

        return zip_bytes(export_entries(self.dataset, labels_of, self.ontology, submission=submission,
                                        point_count=point_count))

    def unsaved(self) -> list[int]:
        """Frames whose open sessions hold edits not yet on disk (a save failed)."""
        with self._lock:
            return [i for i, s in self._sessions.items() if s.dirty]

    def save_all(self) -> list[str]:
        """Save every session with unsaved edits (each one, even when another fails); returns the failures.

        While some fail, their labels are kept in this run's recovery file (written anew each
        time, ``recovery_path``); once all are saved it is removed. A failure to write the
        recovery file too is among the failures returned.
        """
        with self._lock:
            sessions = [(i, s) for i, s in self._sessions.items() if s.dirty]
        errors, failed = [], []
        for i, session in sessions:
            try:
                session.save()
            except AnnotatorError as exc:
                errors.append(str(exc))
                failed.append(session)
            else:
                self._notify(i, session.revision)  # tabs drop their unsaved warning
        try:
            self._keep_for_recovery(failed)
        except SaveError as exc:
            errors.append(str(exc))
        return errors

    def _keep_for_recovery(self, failed: list[Session]) -> None:
        """Write the labels of ``failed`` sessions to the recovery file (remove it when there are none)."""
        with self._recovery_lock:  # the retry thread and close() may both get here
            if not failed:
                _recovery.remove(self.recovery_path)
                self.recovery_path = None
                return
            frames = [(s.label_path, s.scan.path or s.label_path, s.labels_copy()) for s in failed]
            self.recovery_path = _recovery.write(self._recovery_name, frames, self.recovery_path)

    def recoveries(self) -> list[tuple[Path, list[tuple[int, "_recovery.Entry", np.ndarray]]]]:
        """Recovery files of earlier runs holding labels of this workspace's frames: (file, [(frame,
        entry, labels)]), oldest first; entries whose point count no longer fits the scan are left out."""
        by_path = {os.path.abspath(f.label_path): f.index for f in self.frames}
        out = []
        for path in _recovery.find(by_path):
            if path == self.recovery_path:
                continue
            hits = [(by_path[e.label_path], e, labels) for e, labels in _recovery.read(path)
                    if e.label_path in by_path and len(labels) == e.points]
            if hits:
                out.append((path, hits))
        return out

    def restore(self) -> list[str]:
        """Put back the labels of every recovery file of this workspace (``recoveries``), each frame as
        one undoable edit, saved; a file all of whose frames were restored is removed. Returns one line
        per frame, what was done or why not."""
        lines = []
        for path, hits in self.recoveries():
            done = 0
            for i, entry, labels in hits:
                try:
                    session = self.session(i)
                    if len(labels) != len(session.labels):
                        raise AnnotatorError(f"has {len(labels)} labels, the scan now {len(session.labels)} points")
                    edit = session.set_labels(labels, f"restore unsaved labels from {path.name}", author="recovery")
                except AnnotatorError as exc:
                    lines.append(f"{self.name(i)}: not restored from {path}: {exc}")
                    continue
                done += 1
                lines.append(f"{self.name(i)}: restored {edit.size} changed points from {path} (Z undoes)")
            if done == len(hits):
                _recovery.remove(path)
        return lines

    def check_disk(self) -> dict[int, int]:
        """Frames whose open sessions find their label or scan file changed behind their back
        (``Session.disk_conflict``), each with its count of such changes (a new change, a new count)."""
        with self._lock:
            sessions = list(self._sessions.items())
        return {i: s.conflicts_found for i, s in sessions if s.disk_conflict() is not None}

    def close(self) -> None:
        """Stop background preparation (the window being encoded is cancelled) and save every dirty session.

        Raises ``SaveError`` naming every frame whose edits could not be written, and the
        recovery file that holds them (``recovery_path``).
        """
        self._closing.set()
        with self._lock:
            threads = list(self._threads.values())
            for cancel in self._in_flight.values():  # no need to finish a window nobody will click
                cancel.cancel()
        for t in threads:
            t.join(timeout=30)
        errors = self.save_all()
        if errors:
            kept = (f"; their labels are kept in {self.recovery_path} (the next start offers them back: "
                    "serve --restore)") if self.recovery_path is not None else ""
            raise SaveError(f"{len(errors)} frame(s) have edits that are not on disk: " + "; ".join(errors) + kept)
