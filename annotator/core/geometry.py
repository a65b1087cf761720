"""Rigid transforms of point arrays and a point-in-polygon test: the one implementation the
calibration pairing, propagation, the app's polygon tool and the benches share."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def transform_points(points: npt.ArrayLike, m: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(N, 3) float64 points mapped by the (4, 4) transform ``m`` (p' = R p + t).

    Float64 throughout: world coordinates far from the origin keep their centimetres.
    """
    m = np.asarray(m, np.float64)
    assert m.shape == (4, 4), "m must be a (4, 4) transform"
    return np.asarray(points, np.float64) @ m[:3, :3].T + m[:3, 3]


def points_in_polygon(xy: npt.ArrayLike, polygon: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """(N,) True for the (N, 2) points inside the (K, 2) polygon (even-odd rule; any consistent 2D frame)."""
    p = np.asarray(xy, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    inside = np.zeros(len(p), bool)
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0)):  # K edges, each vectorised over the points
        if y0 == y1:
            continue  # a horizontal edge crosses no horizontal ray
        crosses = ((y0 > y) != (y1 > y)) & (x < x0 + (x1 - x0) * (y - y0) / (y1 - y0))
        inside ^= crosses
    return inside
