"""How long a frame's look for its nearby labelled frames takes on a long sequence.

Every look of the app at a frame (``Session.suggestion_inputs``: an edit, the slider, the frame
shown) asks ``Workspace.dataset_key`` which labelled frames are nearest. On a SemanticKITTI-long
sequence (4541 frames, sequence 00) with none labelled yet, that walk meets every frame. Timed
here in milliseconds a look (the median of ``--repeat``) for a frame in the middle: no frame
labelled, only the last one labelled, every frame labelled. With ``--repo OLD`` the same runs in
another checkout's ``annotator`` (a subprocess), and the ratios this / OLD are printed.

    .venv/bin/python bench/nearby_labels.py [--frames 4541] [--repo OLD_CHECKOUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CASES = ("none labelled", "the last labelled", "all labelled")


def measure(root: Path, frames: int, repeat: int) -> dict[str, float]:
    """ms a look of ``dataset_key`` at the middle frame, per case, with this process's annotator."""
    from annotator.core.labels import write_labels
    from annotator.workspace import Workspace

    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as labels:
        ws = Workspace(root, labels_dir=Path(labels))
        try:
            for case in CASES:
                todo = {"the last labelled": [frames - 1], "all labelled": range(frames)}.get(case, [])
                for j in todo:
                    path = Path(ws.dataset.frames[j].label_path)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    if not path.exists():
                        write_labels(path, np.ones(10, np.uint32))
                ws.dataset_key(frames // 2)
                times = []
                for _ in range(repeat):
                    start = time.perf_counter()
                    ws.dataset_key(frames // 2)
                    times.append((time.perf_counter() - start) * 1000)
                out[case] = statistics.median(times)
        finally:
            ws.close()
    return out


def scans(frames: int) -> Path:
    """A SemanticKITTI-layout sequence of ``frames`` tiny scans (made once per temp folder)."""
    root = Path(tempfile.gettempdir()) / f"nearby_labels_{frames}"
    velodyne = root / "sequences" / "00" / "velodyne"
    if not (velodyne / f"{frames - 1:06d}.bin").exists():
        velodyne.mkdir(parents=True, exist_ok=True)
        points = np.zeros((10, 4), np.float32)
        points[:, 0] = np.arange(1, 11)
        for i in range(frames):
            points.tofile(velodyne / f"{i:06d}.bin")
    return root


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4541)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--repo", type=Path, default=None, help="another checkout, measured the same way")
    ap.add_argument("--json", action="store_true", help="print this tree's numbers as JSON only (used for --repo)")
    args = ap.parse_args()
    root = scans(args.frames)
    here = measure(root, args.frames, args.repeat)
    if args.json:
        print(json.dumps(here))
        return 0
    old = None
    if args.repo is not None:
        env = dict(os.environ, PYTHONPATH=str(args.repo.resolve()))
        cmd = [sys.executable, str(Path(__file__).resolve()), "--frames", str(args.frames),
               "--repeat", str(args.repeat), "--json"]
        done = subprocess.run(cmd, env=env, cwd=args.repo, capture_output=True, text=True, check=True)
        old = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"dataset_key at frame {args.frames // 2} of {args.frames}, ms a look (median of {args.repeat})")
    print(f"{'case':20s} {'this':>8s}" + (f" {'OLD':>8s} {'this/OLD':>9s}" if old else ""))
    for case in CASES:
        line = f"{case:20s} {here[case]:8.2f}"
        if old:
            line += f" {old[case]:8.2f} {here[case] / old[case]:9.2f}"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
