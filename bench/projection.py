"""Projection speed: ours against the SemanticKITTI reference projection, measured in the same run.

The reference is the numpy code of the SemanticKITTI API / RangeNet++ ``LaserScan``
(spherical formula for every scan, depth sort, fancy assignment). Run:
    .venv/bin/python bench/projection.py
"""

from __future__ import annotations

import numpy as np

from _common import SHARED, require, time_ms
from annotator.io import load_scan
from annotator.core.projection import project


def reference_projection(points: np.ndarray, h: int, w: int, fov_up: float, fov_down: float):
    fov_up, fov_down = np.radians(fov_up), np.radians(fov_down)
    fov = abs(fov_down) + abs(fov_up)
    depth = np.linalg.norm(points, 2, axis=1)
    yaw = -np.arctan2(points[:, 1], points[:, 0])
    pitch = np.arcsin(points[:, 2] / depth)
    proj_x = np.clip(np.floor(0.5 * (yaw / np.pi + 1.0) * w), 0, w - 1).astype(np.int32)
    proj_y = np.clip(np.floor((1.0 - (pitch + abs(fov_down)) / fov) * h), 0, h - 1).astype(np.int32)
    order = np.argsort(depth)[::-1]
    image = np.full((h, w), -1, dtype=np.float32)
    idx = np.full((h, w), -1, dtype=np.int32)
    image[proj_y[order], proj_x[order]] = depth[order]
    idx[proj_y[order], proj_x[order]] = np.arange(len(points))[order]
    return image, idx


def main() -> None:
    print(f"{'scan':<34} {'points':>8} {'ours ms':>8} {'ref ms':>8} {'ref/ours':>8} {'owned by ours':>14} {'by ref':>8}")
    for rel in ("rellis/000104.bin", "kitti/004139.bin", "rellis/vel000104.bin"):
        scan = load_scan(require(SHARED / rel))
        p = scan.sensor
        pts = scan.points[scan.valid]
        ours = time_ms(lambda: project(scan))
        ref = time_ms(lambda: reference_projection(pts, p.rows, p.columns, p.fov_up_deg, p.fov_down_deg))
        owned = int(project(scan).filled.sum())
        ref_owned = int((reference_projection(pts, p.rows, p.columns, p.fov_up_deg, p.fov_down_deg)[1] >= 0).sum())
        print(f"{rel:<34} {scan.num_valid:>8} {ours:>8.2f} {ref:>8.2f} {ref / ours:>8.2f} {owned:>14} {ref_owned:>8}")


if __name__ == "__main__":
    main()
