"""A one-line progress bar on stderr for a run of stages: frames done, rate and ETA of the stage
under way (a stage's rate says nothing about the next one), and messages printed above it."""

from __future__ import annotations

import sys
import time


class Progress:
    """``Progress([("keyframes", 6), ("propagated", 24)])``; ``start(k)`` before stage k, ``step()`` per frame."""

    def __init__(self, stages: list[tuple[str, int]], *, enabled: bool = True, width: int = 30) -> None:
        self.stages = stages
        self.enabled = enabled and sum(n for _, n in stages) > 0
        self.width = width
        self.stage, self.done, self.t0 = 0, 0, time.perf_counter()
        self._shown = False

    def start(self, stage: int) -> None:
        if self._shown:
            sys.stderr.write("\n")
            self._shown = False
        self.stage, self.done, self.t0 = stage, 0, time.perf_counter()

    def step(self) -> None:
        self.done += 1
        if self.enabled:
            self._draw()

    def message(self, line: str) -> None:
        """Print ``line`` on its own line (above the bar when one is showing)."""
        sys.stderr.write(("\r\033[K" if self._shown else "") + f"annotator: {line}\n")
        sys.stderr.flush()
        if self._shown:
            self._draw()

    def _draw(self) -> None:
        name, total = self.stages[self.stage]
        elapsed = time.perf_counter() - self.t0
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = f"{(total - self.done) / rate:.0f} s" if rate > 0 else "?"
        filled = int(self.width * self.done / max(total, 1))
        later = [f"{n} {label}" for label, n in self.stages[self.stage + 1:] if n]
        tail = f", then {', '.join(later)}" if later else ""
        sys.stderr.write(f"\rautolabel {name} [{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{total} "
                         f"{rate * 60:.1f} scans/min, {name} ETA {eta}{tail} ")
        sys.stderr.flush()
        self._shown = True

    def close(self) -> None:
        if self._shown:
            sys.stderr.write("\n")
            self._shown = False
