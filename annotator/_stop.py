"""SIGINT and SIGTERM as a request to stop, from the first line the process runs.

A Ctrl-C raised as ``KeyboardInterrupt`` lands wherever the main thread happens to be: in an
import, in a thread's start, between a label file's write and its journal, or while daemon
threads still run onnxruntime (whose teardown then aborts the process). So ``python -m
annotator`` installs ``STOP`` before it imports anything heavy: a signal only sets a flag.
``serve`` waits on it and stops cleanly at any moment; every other command gets the usual
``KeyboardInterrupt`` back (``to_default``), raised at once for a signal that came during start-up.
"""

from __future__ import annotations

import signal
import sys
import threading


class StopSignals:
    """The stop request (``requested``, ``wait``) that SIGINT and SIGTERM make while installed."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self._event = threading.Event()
        self.installed = False

    def install(self) -> "StopSignals":
        """Catch the signals from now on (main thread only; idempotent)."""
        if not self.installed and threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                signal.signal(sig, self._handle)
            self.installed = True
        return self

    def to_default(self) -> None:
        """Give the signals their usual meaning back; one already received becomes a KeyboardInterrupt now."""
        if self.installed:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            self.installed = False
        if self._event.is_set():
            raise KeyboardInterrupt

    def ignore(self) -> None:
        """Ignore the signals from now on (the stop is done; the interpreter's teardown would otherwise
        give them their default action back, and a late Ctrl-C would kill the process)."""
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                signal.signal(sig, signal.SIG_IGN)
            self.installed = False

    def _handle(self, signum, frame) -> None:
        if self._event.is_set():
            print("annotator: stopping: the labels are saved first", file=sys.stderr, flush=True)
        self._event.set()

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    def wait(self) -> None:
        """Block until a stop is requested."""
        while not self._event.wait(0.5):  # timed: the main thread runs signal handlers between waits
            pass


STOP = StopSignals()
