"""Poses for a sequence that has none: KISS-ICP LiDAR odometry over its scans, in order.

KISS-ICP (PRBonn, ``pip install kiss-icp``) registers each scan against a local voxel map in
0.04-0.12 s on 2 cores; its poses are sensor-to-world transforms of the first scan's frame,
what propagation needs. Deskewing is off: our loaders keep no per-point timestamps.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import numpy.typing as npt

from .core.errors import AnnotatorError


def kiss_icp_poses(scans: Iterable[npt.NDArray[np.floating]], *, max_range_m: float = 100.0,
                   min_range_m: float = 0.5) -> npt.NDArray[np.float64]:
    """(F, 4, 4) poses of a sequence of (N, 3) point arrays (valid points only), by KISS-ICP."""
    try:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        raise AnnotatorError("the sequence has no poses.txt, and computing them needs KISS-ICP: "
                             "pip install kiss-icp") from None
    config = load_config(None)
    config.data.max_range, config.data.min_range, config.data.deskew = float(max_range_m), float(min_range_m), False
    config.mapping.voxel_size = float(max_range_m / 100.0)
    config.registration.max_num_threads = 1
    odometry = KissICP(config)
    poses = []
    for points in scans:
        points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        odometry.register_frame(points, np.zeros(len(points)))
        poses.append(odometry.last_pose.copy())
    return np.array(poses, np.float64).reshape(-1, 4, 4)
