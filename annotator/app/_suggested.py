"""The suggestions of each frame (``Session.suggest``), made in the background for the tabs that show
them or take a mask's class from them (``_choices``).

``SuggestionJobs.get(frame)`` returns the frame's latest suggestions at once (possibly made for an
older revision of its labels, or None before the first) and, when they are older than its labels
or than the other frames' labels they learn from (``Session.suggestion_inputs``), makes new ones
(and counts the strays, ``Session.strays``) on a thread of their own, never on a browser event's
thread. Each result goes to ``ready(frame, suggested)``, which the app passes on to the tabs on
that frame. One job per frame, whatever the number of tabs; an edit made while it runs starts
one more round when it ends.
"""

from __future__ import annotations

import threading
import traceback
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np
import numpy.typing as npt

from ..core.labels import semantic_of

if TYPE_CHECKING:
    from ..workspace import Workspace


@dataclass(frozen=True)
class Suggested:
    """A frame's suggestions, made from its labels at ``revision``.

    Attributes:
        inputs: ``Session.suggestion_inputs()`` when they were made (the revision first).
        labels: (N,) uint32 suggested semantic ids, 0 where none (labelled points have none).
        confidence: (N,) float32 in [0, 1].
        strays: how many stray labels at class edges the labels had (``Session.strays``, found in
            the same round: U then shows them at once).
    """

    inputs: tuple
    labels: npt.NDArray[np.uint32]
    confidence: npt.NDArray[np.float32]
    strays: int = 0

    @property
    def revision(self) -> int:
        return self.inputs[0]

    def above(self, threshold: float, labels_now: npt.NDArray[np.uint32]) -> npt.NDArray[np.bool_]:
        """(N,) the points a suggestion would label now: suggested at ``threshold`` or above, still unlabelled."""
        return (self.labels != 0) & (self.confidence >= threshold) & (labels_now == 0)

    def counts(self, threshold: float, labels_now: npt.NDArray[np.uint32]) -> dict[int, int]:
        """Class -> points ``above`` would label, most first."""
        ids, n = np.unique(semantic_of(self.labels[self.above(threshold, labels_now)]), return_counts=True)
        return {int(i): int(c) for i, c in sorted(zip(ids, n), key=lambda t: -t[1])}


class SuggestionJobs:
    """Background suggestions per frame (see the module)."""

    def __init__(self, workspace: "Workspace", ready: Callable[[int, Optional[Suggested]], None]) -> None:
        self.workspace = workspace
        self._ready = ready
        self._latest: dict[int, Suggested] = {}
        self._running: dict[int, threading.Thread] = {}
        self._lock = threading.Lock()
        self.failed: dict[int, str] = {}  # frame -> why its last round failed (shown in the tabs)

    def get(self, frame: int) -> Optional[Suggested]:
        """The frame's latest suggestions (None before the first); a new round starts when they are stale."""
        inputs = self.workspace.session(frame).suggestion_inputs()
        with self._lock:
            latest = self._latest.get(frame)
            stale = latest is None or latest.inputs != inputs
            if stale and frame not in self._running:
                job = threading.Thread(target=self._run, args=(frame,), name=f"suggest-{frame}", daemon=True)
                self._running[frame] = job
                job.start()
        return latest

    def busy(self, frame: int) -> bool:
        with self._lock:
            return frame in self._running

    def _run(self, frame: int) -> None:
        try:
            while True:
                session = self.workspace.session(frame)
                inputs = session.suggestion_inputs()  # (taken first: a change meanwhile makes one round more)
                labels, confidence = session.suggest()
                done = Suggested(inputs, labels, confidence, len(session.strays()))
                again = session.suggestion_inputs() != inputs  # labels changed meanwhile: one more round
                with self._lock:  # (the inputs taken outside it: they take the workspace's lock)
                    self._latest[frame] = done
                    self.failed.pop(frame, None)
                    if not again:
                        del self._running[frame]
                self._ready(frame, done)
                if not again:
                    return
        except Exception as exc:  # a failed round is said in the tabs; the next edit tries again
            traceback.print_exc()
            with self._lock:
                self._running.pop(frame, None)
                self.failed[frame] = f"{type(exc).__name__}: {exc}"
                latest = self._latest.get(frame)
            self._ready(frame, latest)

    def close(self, timeout_s: float = 60.0) -> None:
        """Wait for the rounds under way (a thread cut off inside torch at exit aborts the process)."""
        with self._lock:
            jobs = list(self._running.values())
        for job in jobs:
            job.join(timeout_s)

    def forget(self, frame: int) -> None:
        """Drop a frame's suggestions (its session was closed)."""
        with self._lock:
            self._latest.pop(frame, None)
