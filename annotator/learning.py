"""Background fine-tuning: the pre-label model learns from the labels a person accepts, while they work.

``BackgroundLearner`` runs ``annotator train --resume`` in a child process, a few minutes at
a time, after labels changed: one torch thread, nice 19, and stopped (SIGSTOP) whenever the
caller says SAM is encoding, so the person's clicks never wait for it::

    learner = BackgroundLearner(dataset, model="model.pt", labels_dir="labels")
    learner.labels_changed()          # from the workspace's change listener
    learner.pause(); learner.resume() # around SAM encodes
    learner.stop()

A process, not a thread: it can be niced, stopped and killed without touching the server, and
a crash in training never takes the server down. The model file is replaced atomically after
each epoch (``annotator train``), so a reader always sees a whole checkpoint.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from .core.errors import AnnotatorError


@dataclass(frozen=True)
class LearnerConfig:
    """How the background learner trains.

    Attributes:
        config, width: the model's inputs and width when it is trained from scratch.
        round_minutes: training minutes added per round.
        settle_s: a round starts this long after the last label change (a burst of edits: one round).
        ontology: the labels' ontology.
    """

    config: str = "rxyzn"
    width: int = 8
    round_minutes: float = 2.0
    settle_s: float = 20.0
    ontology: str = "rellis"


class BackgroundLearner:
    """Fine-tunes ``model`` on the labelled frames of ``dataset`` in a niced one-thread child process."""

    def __init__(self, dataset: str | Path, model: str | Path, *, labels_dir: "str | Path | None" = None,
                 config: LearnerConfig = LearnerConfig(), log: Optional[Path] = None) -> None:
        self.dataset, self.model = str(dataset), Path(model)
        self.labels_dir = str(labels_dir) if labels_dir else None
        self.config = config
        self.log_path = log or self.model.with_suffix(".learn.log")
        self.rounds = 0
        self.last_error = ""
        self._changed_at: Optional[float] = None
        self._process: Optional[subprocess.Popen] = None
        self._paused = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="learner", daemon=True)

    def start(self) -> "BackgroundLearner":
        self._thread.start()
        return self

    def labels_changed(self) -> None:
        """Accepted labels changed: train again once they settle."""
        with self._lock:
            self._changed_at = time.monotonic()

    @property
    def training(self) -> bool:
        with self._lock:
            return self._process is not None and self._process.poll() is None

    def pause(self) -> None:
        """Stop the training process where it is (SIGSTOP): SAM needs the cores."""
        with self._lock:
            if self._process is not None and self._process.poll() is None and not self._paused:
                self._process.send_signal(signal.SIGSTOP)
                self._paused = True

    def resume(self) -> None:
        """Let a paused training process go on."""
        with self._lock:
            self._paused = False
            if self._process is not None and self._process.poll() is None:
                self._process.send_signal(signal.SIGCONT)

    def stop(self) -> None:
        """End the learner; a round in progress is killed (its last whole epoch stays in the model file)."""
        self._stop.set()
        with self._lock:
            process = self._process
        if process is not None and process.poll() is None:
            process.send_signal(signal.SIGCONT)
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    # -- internals ----------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.wait(1.0):
            with self._lock:
                due = (self._changed_at is not None and self._process is None
                       and time.monotonic() - self._changed_at >= self.config.settle_s)
                if due:
                    self._changed_at = None
            if due:
                self._round()

    def command(self) -> list[str]:
        """The ``annotator train`` command of the next round (its minutes: what the model has, plus a round)."""
        minutes = self.config.round_minutes
        resume = self.model.exists()
        if resume:
            from .prelabel import read_checkpoint

            minutes += float(read_checkpoint(self.model).get("elapsed_s", 0.0)) / 60.0
        cmd = [sys.executable, "-m", "annotator", "train", self.dataset, "--out", str(self.model),
               "--minutes", f"{minutes:.2f}", "--threads", "1", "--ontology", self.config.ontology]
        cmd += ["--resume"] if resume else ["--config", self.config.config, "--width", str(self.config.width)]
        if self.labels_dir:
            cmd += ["--labels-dir", self.labels_dir]
        return cmd

    def _round(self) -> None:
        try:
            cmd = self.command()
        except AnnotatorError as exc:
            self.last_error = str(exc)
            return
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
        with open(self.log_path, "ab") as log:
            with self._lock:
                if self._stop.is_set():
                    return
                # `nice` rather than a preexec_fn: forking a threaded server with one is unsafe
                niced = ["nice", "-n", "19", *cmd] if shutil.which("nice") else cmd
                self._process = subprocess.Popen(niced, stdout=log, stderr=subprocess.STDOUT, env=env)
                if self._paused:
                    self._process.send_signal(signal.SIGSTOP)
            code = self._process.wait()
        with self._lock:
            self._process = None
        self.rounds += 1
        self.last_error = "" if code == 0 else f"training round ended with code {code}: see {self.log_path}"
