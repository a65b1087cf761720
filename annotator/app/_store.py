"""Sessions of a dataset for the app: one ``Session`` per scan, shared by every browser tab.

Opening a scan and encoding its SAM image are slow, so the store opens sessions lazily, keeps
a few in memory and prepares the next scan in a background thread. Every edit goes through the
session's lock (``Session`` is thread-safe); the store adds a per-session prompt lock because a
segmenter serves one prompt at a time.
"""

from __future__ import annotations

import io
import threading
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Optional

from ..io import open_dataset
from ..session import Segmenter, Session

SegmenterFactory = Callable[[Session], Optional[Segmenter]]


class SessionStore:
    """Lazily opened, cached sessions of every frame of a dataset (or of one scan)."""

    def __init__(self, path: str | Path, *, sensor=None, labels_dir: "str | Path | None" = None,
                 channels: str = "rir", segmenter_factory: Optional[SegmenterFactory] = None,
                 keep: int = 4, warm: Optional[Callable[[int], None]] = None) -> None:
        self.dataset = open_dataset(path, sensor, labels_dir=labels_dir)
        self.sensor = sensor
        self.channels = channels
        self.segmenter_factory = segmenter_factory
        self.keep = keep
        self.warm = warm  # called with the frame index in the background, once it is open
        self._sessions: "OrderedDict[int, Session]" = OrderedDict()
        self._prompt_locks: dict[int, threading.Lock] = {}
        self._prepared: dict[int, threading.Event] = {}
        self._lock = threading.RLock()
        self._opening: dict[int, threading.Lock] = {}
        self.prepare_errors: dict[int, str] = {}
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()

    def __len__(self) -> int:
        return len(self.dataset)

    def name(self, i: int) -> str:
        return self.dataset.frames[i].name

    def get(self, i: int) -> Session:
        """The session of frame ``i``, opened on first use (labels from disk when present)."""
        with self._lock:
            if i in self._sessions:
                self._sessions.move_to_end(i)
                return self._sessions[i]
            opening = self._opening.setdefault(i, threading.Lock())
        with opening:  # two tabs asking for the same new frame open it once
            with self._lock:
                if i in self._sessions:
                    return self._sessions[i]
            frame = self.dataset.frames[i]
            session = Session.open(frame.scan_path, channels=self.channels, sensor=self.sensor,
                                   labels=frame.label_path, frame=frame.frame)
            if self.segmenter_factory is not None:
                session.use_segmenter(self.segmenter_factory(session))
            with self._lock:
                self._sessions[i] = session
                self._prompt_locks[i] = threading.Lock()
                self._prepared.setdefault(i, threading.Event())
                self._evict()
            return session

    def prompt_lock(self, i: int) -> threading.Lock:
        self.get(i)
        return self._prompt_locks[i]

    def prepare(self, i: int) -> None:
        """Open frame ``i`` and encode its SAM image (blocking); errors are kept, not raised."""
        session = self.get(i)
        event = self._prepared.setdefault(i, threading.Event())
        try:
            if self.warm is not None:
                self.warm(i)
            with self._prompt_locks[i]:
                session.prepare()
                segmenter = session.segmenter
            views = len(getattr(segmenter, "views", ()))
            if hasattr(segmenter, "encode_view"):  # encode window by window: clicks get their turn
                for k in range(views):
                    if self._closing.is_set():
                        return
                    with self._prompt_locks[i]:
                        segmenter.encode_view(k)
        except Exception as exc:  # no segmenter installed, no model: prompts will say so
            self.prepare_errors[i] = f"{type(exc).__name__}: {exc}"
        finally:
            event.set()

    def prefetch(self, i: int) -> Optional[threading.Thread]:
        """Prepare frame ``i`` in a background thread (no-op when out of range or prepared)."""
        if self._closing.is_set() or not 0 <= i < len(self) or self._prepared.get(i, threading.Event()).is_set():
            return None
        if any(x.name == f"prefetch-{i}" and x.is_alive() for x in self._threads):
            return None
        t = threading.Thread(target=self.prepare, args=(i,), name=f"prefetch-{i}", daemon=True)
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        t.start()
        return t

    def close(self) -> None:
        """Stop background preparation (waits for the view being encoded) and save dirty sessions."""
        self._closing.set()
        for t in self._threads:
            t.join(timeout=30)
        with self._lock:
            for session in self._sessions.values():
                if session.dirty:
                    session.save()

    def is_prepared(self, i: int) -> bool:
        return self._prepared.get(i, threading.Event()).is_set()

    def export_zip(self) -> bytes:
        """SemanticKITTI-layout labels of every labelled frame as a zip (in-memory sessions first).

        A frame is in the zip when its label file exists or its session has unsaved edits.
        """
        from ..labels import read_labels

        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for i, frame in enumerate(self.dataset.frames):
                with self._lock:
                    session = self._sessions.get(i)
                if session is not None and (session.dirty or Path(frame.label_path).exists()):
                    data = session.labels.tobytes()
                elif Path(frame.label_path).exists():
                    data = read_labels(frame.label_path).tobytes()
                else:
                    continue
                seq = frame.sequence or "00"
                zf.writestr(f"sequences/{seq}/labels/{Path(frame.scan_path).stem if not frame.frame else f'{frame.frame:06d}'}.label", data)
        return buf.getvalue()

    def _evict(self) -> None:
        while len(self._sessions) > self.keep:
            old, session = next(iter(self._sessions.items()))
            if session.dirty:
                session.save()
            del self._sessions[old]
            self._prepared.pop(old, None)

