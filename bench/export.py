"""Export memory and time: peak RSS of ``annotator export`` on 30 and 300 demo frames, against the
same process's floor (``annotator export --help``: Python, numpy and our imports) measured in
the same run, for this checkout and optionally another one.

    python bench/export.py [--data DEMO_300] [--frames 30,300] [--compare OTHER_CHECKOUT]

``--data``: a demo sequence with at least the largest frame count (``annotator demo-data OUT
--frames 300``); the smaller sets are links to its first frames. Each export runs in a fresh
process; its peak RSS is the kernel's ``ru_maxrss`` of that child.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
MEASURE = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
           "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True); "
           "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, time.perf_counter() - t, r.returncode, "
           "(r.stderr.strip().splitlines() or [''])[-1][:200].replace(' ', '_'))")


def measure(repo: Path, *args) -> tuple[float, float, int, str]:
    """(peak RSS in MB, seconds, exit code, last stderr line) of ``annotator ARGS`` from ``repo``."""
    out = subprocess.run([sys.executable, "-c", MEASURE, sys.executable, "-m", "annotator", *map(str, args)],
                         capture_output=True, text=True, cwd=repo, env={"PYTHONPATH": str(repo), "PATH": "/usr/bin:/bin"},
                         check=True).stdout.split()
    return int(out[0]) / 1024, float(out[1]), int(out[2]), out[3] if len(out) > 3 else ""


def subset(data: Path, n: int, root: Path) -> Path:
    """A demo sequence of the first ``n`` frames of ``data`` (links, and the first ``n`` poses)."""
    src, dst = data / "sequences" / "00", root / f"demo{n}" / "sequences" / "00"
    for folder in ("velodyne", "labels"):
        (dst / folder).mkdir(parents=True)
        for k in range(n):
            name = f"{k:06d}{'.bin' if folder == 'velodyne' else '.label'}"
            (dst / folder / name).symlink_to(src / folder / name)
    (dst / "poses.txt").write_text("".join((src / "poses.txt").read_text().splitlines(keepends=True)[:n]))
    return root / f"demo{n}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="a demo sequence with at least max(--frames) frames")
    ap.add_argument("--frames", default="30,300")
    ap.add_argument("--compare", default=None, help="another checkout to measure the same way (e.g. the one before)")
    args = ap.parse_args()
    counts = [int(v) for v in args.frames.split(",")]
    root = Path(tempfile.mkdtemp(prefix="bench-export-"))
    data = Path(args.data) if args.data else root / "full"
    if not args.data:
        subprocess.run([sys.executable, "-m", "annotator", "demo-data", data, "--frames", str(max(counts))],
                       cwd=HERE, check=True, capture_output=True)
    repos = [("this", HERE)] + ([("compare", Path(args.compare).resolve())] if args.compare else [])
    print(f"{'checkout':<9} {'frames':>6} {'options':<12} {'peak RSS MB':>11} {'floor MB':>8} {'ratio':>6} {'s':>6}  rc")
    for label, repo in repos:
        floor = measure(repo, "export", "--help")[0]
        for n in counts:
            dataset = subset(data, n, root / label)
            for options in ([], ["--no-scans"]) if label == "this" else ([],):
                out = root / label / f"out{n}{''.join(options)}"
                rss, seconds, rc, err = measure(repo, "export", dataset, "--out", out, "--ontology", "rellis", *options)
                print(f"{label:<9} {n:>6} {' '.join(options) or 'default':<12} {rss:11.0f} {floor:8.0f} "
                      f"{rss / floor:6.2f} {seconds:6.1f}  {rc} {err if rc else ''}", flush=True)
                shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
