"""Helpers shared by the benchmarks: real data paths, a repeat timer, page screenshots."""

from __future__ import annotations

import io
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def require(path: Path) -> Path:
    if not path.exists():
        sys.exit(f"benchmark data not found: {path} (needs ../shared/data)")
    return path


def time_ms(fn, *, repeat: int = 20, warmup: int = 2) -> float:
    """Median wall time of ``fn()`` in milliseconds."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t) * 1000)
    samples.sort()
    return samples[len(samples) // 2]


MAX_PNG = 300_000  # bytes: screenshots stay small enough to commit


def save_png(page, path: Path) -> int:
    """Playwright page screenshot as PNG, colour-quantised when needed to stay under MAX_PNG bytes."""
    from PIL import Image

    raw = page.screenshot()
    if len(raw) > MAX_PNG:
        img = Image.open(io.BytesIO(raw)).convert("RGB")
        for colours in (256, 128, 64):
            buf = io.BytesIO()
            img.quantize(colors=colours, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG", optimize=True)
            raw = buf.getvalue()
            if len(raw) <= MAX_PNG:
                break
    path.write_bytes(raw)
    return len(raw)
