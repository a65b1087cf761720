"""Objects that one mask holds side by side: its points split where they fall apart in 3D.

A click on one of two parked cars can come back as one mask over both (KITTI 004139: 136 and
76 points, 1.07 m apart, one depth segment), and accepted as one instance the export then holds
one car too many fused. ``split_apart`` finds the parts: points closer than ``gap_m`` are one
part (open3d's DBSCAN with one point a core); parts too small to be an object of their own
(stray points, ``min_points`` / ``min_share``) go to the nearest large part.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

GAP_M = 0.6  # wider than a ring's spacing at 60 m on a 64-beam sensor (0.4 deg: 0.42 m), narrower than two parked cars


def split_apart(points: npt.NDArray[np.floating], *, gap_m: float = GAP_M, min_points: int = 20,
                min_share: float = 0.1) -> npt.NDArray[np.int64]:
    """(K,) part of each of the (K, 3) points (world, metres): 0..P-1, the largest part 0.

    A part needs ``min_points`` points and ``min_share`` of all of them to stand alone; the
    others join the large part nearest to them. Fewer than two large parts: every point is part 0.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) < 2 * min_points:
        return np.zeros(len(pts), np.int64)
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts - pts.mean(axis=0)))
    raw = np.asarray(cloud.cluster_dbscan(eps=float(gap_m), min_points=1), np.int64)
    ids, counts = np.unique(raw, return_counts=True)
    large = ids[(counts >= min_points) & (counts >= min_share * len(pts))]
    if len(large) < 2:
        return np.zeros(len(pts), np.int64)
    large = large[np.argsort(-counts[np.searchsorted(ids, large)], kind="stable")]  # largest first
    part = np.full(len(pts), -1, np.int64)
    for k, cluster in enumerate(large):
        part[raw == cluster] = k
    stray = np.flatnonzero(part < 0)
    if stray.size:  # each stray cluster's points to the large part with the nearest point (a subsample of it)
        rng = np.random.default_rng(0)
        nearest = np.full(stray.size, np.inf)
        for k in range(len(large)):
            own = np.flatnonzero(part == k)
            own = own if own.size <= 512 else rng.choice(own, 512, replace=False)
            d = np.concatenate([np.sqrt(((pts[chunk, None] - pts[None, own]) ** 2).sum(-1)).min(axis=1)
                                for chunk in np.array_split(stray, max(1, stray.size // 2048))])
            better = d < nearest
            nearest[better] = d[better]
            part[stray[better]] = k
    return part
