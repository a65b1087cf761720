"""Rigid transforms of point arrays: the one implementation the calibration pairing, propagation
and the app share."""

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
