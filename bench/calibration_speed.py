"""Calibration speed: ours against the authors' pipeline, measured in the same run.

Both calibrate RELLIS-3D frame 000104 (Ouster OS1-64, 131,072 slots, 77,708 returns):

- authors: open3d hybrid KNN normals (radius 0.5 m, 30 neighbours) on the valid points, then
  I R^2 / cos(alpha) (their released pipeline, without its learned-angle net);
- ours: ``calibration.calibrate`` in full (destaggered range-image normals, incidence,
  reflectivity with and without the near-range model, scaling), every output array included.

Run:
    .venv/bin/python bench/calibration_speed.py [--repeat 15]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from _common import SHARED, require
from annotator.io import load_scan
from calibration import calibrate


def authors_pipeline(points: np.ndarray, raw_intensity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Open3D hybrid KNN normals (0.5 m, 30 NN), then I R^2 / cos(alpha) on the valid points."""
    import open3d as o3d

    p = points[valid]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.5, max_nn=30))
    n = np.asarray(pc.normals)
    r = np.linalg.norm(p, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", n, p)) / r
    return raw_intensity[valid] * r * r / np.maximum(cos, 1e-3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=15, help="timed runs of ours (the authors' get a third)")
    args = ap.parse_args()
    scan = load_scan(require(SHARED / "rellis" / "000104.bin"))
    raw = scan.raw_intensity
    for _ in range(2):  # warm-up: imports, open3d, workspace buffers
        calibrate(scan)
        authors_pipeline(scan.points, raw, scan.valid)
    ours, theirs = [], []
    for i in range(args.repeat):  # interleaved, so both see the same machine load
        t = time.perf_counter()
        calibrate(scan)
        ours.append((time.perf_counter() - t) * 1e3)
        if i % 3 == 0:
            t = time.perf_counter()
            authors_pipeline(scan.points, raw, scan.valid)
            theirs.append((time.perf_counter() - t) * 1e3)
    o, a = float(np.median(ours)), float(np.median(theirs))
    print(f"RELLIS-3D 000104 ({len(scan)} points, {scan.num_valid} valid), {os.cpu_count()} CPU cores, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"authors (open3d KNN normals r=0.5 m, 30 NN + I R^2/cos): {a:8.1f} ms per scan (median of {len(theirs)})")
    print(f"ours (calibration.calibrate, full):                      {o:8.1f} ms per scan (median of {len(ours)})")
    print(f"speed-up: {a / o:.1f}x")


if __name__ == "__main__":
    main()
