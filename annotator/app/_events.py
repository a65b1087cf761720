"""One tab's events, one at a time, in order: a tab can hold at most one of viser's threads.

viser runs every browser event (a click, a button, a hotkey) on one shared pool of 32 threads.
An event of a tab that waits for SAM holds the tab's lock for seconds, so 300 quick clicks
from one tab filled the pool with threads waiting for that lock, and every other tab's events,
its connection among them, waited behind them (``bench/load.py --flood``). Here an event of a busy tab is only
queued, and the thread already running that tab's events runs it next; so the pool serves the
other tabs. Clicks that prompt SAM coalesce: a queued one is replaced by a newer one (the newest
click wins), so a flood of clicks costs a few SAM runs, not one each. The queue is bounded:
beyond ``LIMIT`` events waiting, new ones are dropped and the tab is told.
"""

from __future__ import annotations

import threading
import traceback
from collections import deque
from typing import Callable, Hashable, Optional

LIMIT = 64  # events waiting per tab


class TabEvents:
    """The event queue of one tab.

    Args:
        dropped: called (outside the queue's lock) with how many events were dropped so far,
            when one is (the tab says so in its status line).
        gone: whether the tab has left (an event it cut short is not a bug to print).
    """

    def __init__(self, dropped: Callable[[int], None] = lambda n: None,
                 gone: Callable[[], bool] = lambda: False) -> None:
        self._waiting: deque[tuple[Optional[Hashable], Callable, tuple]] = deque()
        self._running = False
        self._closed = False
        self._lock = threading.Lock()
        self._dropped = dropped
        self._gone = gone
        self.dropped = 0
        self.coalesced = 0

    def submit(self, fn: Callable, *args, key: Optional[Hashable] = None) -> None:
        """Run ``fn(*args)`` now on this thread when the tab is idle, else after the events before it.

        ``key``: an event waiting last in the queue with the same key is replaced by this one.
        Exceptions of ``fn`` are printed, never raised (handlers report their own failures).
        """
        with self._lock:
            if self._closed:
                return
            if self._running:
                if key is not None and self._waiting and self._waiting[-1][0] == key:
                    self._waiting[-1] = (key, fn, args)
                    self.coalesced += 1
                    return
                if len(self._waiting) < LIMIT:
                    self._waiting.append((key, fn, args))
                    return
                self.dropped += 1
                dropped = self.dropped
            else:
                self._running = True
                dropped = 0
        if dropped:
            self._dropped(dropped)
            return
        self._drain(fn, args)

    def _drain(self, fn: Callable, args: tuple) -> None:
        while True:
            try:
                fn(*args)
            except Exception:  # a handler's own bug: in the log, and the tab's next events still run
                if not self._gone():  # not an event cut short by the tab leaving
                    traceback.print_exc()
            with self._lock:
                if not self._waiting or self._closed:
                    self._waiting.clear()
                    self._running = False
                    return
                _, fn, args = self._waiting.popleft()

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._waiting)

    def close(self) -> None:
        """Drop the waiting events and take no more (the tab left); the running one finishes."""
        with self._lock:
            self._closed = True
            self._waiting.clear()
