"""Per-scan preparation in `serve`, before and after the core redesign, in one run.

What a tab waits for between opening a scan and its first click: load, project, calibrate,
build the pseudo-RGB image, encode the first SAM window, and the colours of the reflectivity
mode. The old code (commit c01d506, checked out into a git worktree under /tmp) is run
through its own serve path: ``SessionStore`` opened the session, ``SamSegmenter.set_scan``
calibrated and built SAM's image, the app built the range image again (a second calibration)
and the reflectivity colours again (a third). The new code goes through ``Workspace`` and one
``PreparedScan``. Each version runs in its own process, ``--repeat`` times per scan (median),
with the disk embedding cache off; SAM's encoder is timed separately because it dominates
(the encoder code did not change: its ratio shows the machine's noise).

    .venv/bin/python bench/prepare.py [--repeat 3] [--old-commit c01d506]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, SHARED

SCANS = ("rellis/000104.bin", "kitti/004139.bin")
STAGES = ("load+project", "calibrate+image", "range image (app)", "reflectivity colours", "first window")


def _old(path: str) -> dict[str, float]:
    """The serve path of commit c01d506, stage by stage (its own module names)."""
    from annotator.app import _colors as colors  # noqa: PLC0415 - the old tree
    from annotator.segmenter import SamSegmenter, SegmenterConfig
    from annotator.session import Session

    t = {}
    t0 = time.perf_counter()
    s = Session.open(path, channels="rir")
    t["load+project"] = time.perf_counter() - t0
    seg = SamSegmenter("rir", config=SegmenterConfig(disk_cache=None))
    t0 = time.perf_counter()
    seg.set_scan(s.scan, s.projection)  # calibrate + SAM's image
    t["calibrate+image"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    colors.range_image_rgb(s.scan, s.projection, "rir")  # the app's copy: calibrates again
    t["range image (app)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    colors.scalar_colors(s.scan, "reflectivity", reflectivity=colors.reflectivity_of(s.scan))
    t["reflectivity colours"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg.encode_view(0)
    t["first window"] = time.perf_counter() - t0
    return t


def _new(path: str) -> dict[str, float]:
    """The same stages through ``Workspace`` and its ``PreparedScan``."""
    from annotator.app import colors
    from annotator.segmenter import SamSegmenter, SegmenterConfig
    from annotator.workspace import Workspace

    t = {}
    seg = SamSegmenter(SegmenterConfig(disk_cache=None))
    ws = Workspace(path, labels_dir=tempfile.mkdtemp(), segmenter=seg)
    t0 = time.perf_counter()
    prepared = ws.session(0).prepared
    prepared.projection
    t["load+project"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg.windows(prepared, "rin")  # calibrate + the image
    t["calibrate+image"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    prepared.pseudo_rgb("rin")  # the app reads the same image
    t["range image (app)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    colors.scalar_colors(prepared, "reflectivity")
    t["reflectivity colours"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg.encode_view(prepared, "rin", next(seg.encode_order(prepared, "rin")))
    t["first window"] = time.perf_counter() - t0
    assert prepared.computed["calibration"] == 1
    return t


def _worker(version: str, path: str) -> None:
    os.environ["ANNOTATOR_EMBEDDING_CACHE"] = ""
    print(json.dumps((_old if version == "old" else _new)(path)))


def _run(tree: Path, version: str, path: Path) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree), ANNOTATOR_EMBEDDING_CACHE="")
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", version, str(path)],
                         cwd=tree, env=env, capture_output=True, text=True, check=False)
    if out.returncode:
        sys.exit(f"{version} worker failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _old_tree(commit: str) -> Path:
    tree = Path(tempfile.gettempdir()) / f"annotator-{commit}"
    if not (tree / "annotator").exists():
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-f", str(tree), commit],
                       check=True, capture_output=True)
    return tree


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--old-commit", default="c01d506")
    ap.add_argument("--worker", nargs=2, metavar=("VERSION", "SCAN"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(*args.worker)
        return
    old_tree = _old_tree(args.old_commit)
    print(f"old: {args.old_commit} at {old_tree}; new: {REPO}; median of {args.repeat} fresh processes per scan")
    print(f"{'scan':<20} {'stage':<22} {'old s':>7} {'new s':>7} {'old/new':>8}")
    for rel in SCANS:
        path = SHARED / rel
        if not path.exists():
            print(f"{rel}: not found ({path}); skipped")
            continue
        runs: dict[str, list] = {"old": [], "new": []}
        for _ in range(args.repeat):  # interleaved, so load from other processes hits both alike
            runs["old"].append(_run(old_tree, "old", path))
            runs["new"].append(_run(REPO, "new", path))
        med = {v: {k: sorted(r[k] for r in rs)[len(rs) // 2] for k in STAGES} for v, rs in runs.items()}
        for k in STAGES + ("total",):
            o = sum(med["old"].values()) if k == "total" else med["old"][k]
            n = sum(med["new"].values()) if k == "total" else med["new"][k]
            ratio = f"{o / n:>8.2f}" if n >= 1e-3 else f"{'reused':>8}"
            print(f"{rel:<20} {k:<22} {o:>7.3f} {n:>7.3f} {ratio}")
        o_pre = sum(med["old"][k] for k in STAGES if k != "first window")
        n_pre = sum(med["new"][k] for k in STAGES if k != "first window")
        print(f"{rel:<20} {'all but the encoder':<22} {o_pre:>7.3f} {n_pre:>7.3f} {o_pre / max(n_pre, 1e-6):>8.2f}")


if __name__ == "__main__":
    main()
