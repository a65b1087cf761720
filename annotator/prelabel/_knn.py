"""RangeNet++-style KNN post-processing: per-point labels from a labelled range image.

Every point (hidden ones included) looks at a ``window`` x ``window`` patch of the range
image around its pixel (columns wrap around the 360-degree seam), measures the range
difference to each pixel's owner weighted by (1 - a normalised Gaussian of the pixel offset),
keeps the ``k`` nearest, drops those further than ``cutoff`` metres, and votes. The point's
own pixel counts with distance 0, as in RangeNet++. A point whose neighbours are all cut
keeps its pixel's label.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def _inverse_gaussian(window: int, sigma: float) -> npt.NDArray[np.float32]:
    d = np.arange(window) - (window - 1) / 2
    g = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2 * sigma**2))
    return (1 - g / g.sum()).astype(np.float32).ravel()


def knn_labels(range_image: npt.NDArray[np.float32], label_image: npt.NDArray[np.integer],
               pixel_row: npt.NDArray[np.integer], pixel_col: npt.NDArray[np.integer],
               point_range: npt.NDArray[np.float32], num_classes: int, *, k: int = 5, window: int = 5,
               sigma: float = 1.0, cutoff: float = 1.0) -> npt.NDArray[np.int64]:
    """Labels (N,) for points from the (H, W) image labels.

    Args:
        range_image: (H, W) metres of each pixel's owner, 0 where empty.
        label_image: (H, W) predicted training ids per pixel.
        pixel_row, pixel_col: (N,) pixel of each point, -1 for points without one.
        point_range: (N,) metres of each point.
        num_classes: number of training ids (0 is ignored and never voted for).

    Returns:
        (N,) int64 training ids; 0 for points without a pixel.
    """
    h, w = range_image.shape
    out = np.zeros(len(pixel_row), np.int64)
    idx = np.flatnonzero(pixel_row >= 0)
    if idx.size == 0:
        return out
    r0 = pixel_row[idx].astype(np.int64)
    c0 = pixel_col[idx].astype(np.int64)
    half = window // 2
    dr, dc = np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1), indexing="ij")
    rows = r0[:, None] + dr.ravel()[None, :]  # (M, window^2)
    cols = (c0[:, None] + dc.ravel()[None, :]) % w
    inside = (rows >= 0) & (rows < h)
    rows_c = np.clip(rows, 0, h - 1)
    nrange = range_image[rows_c, cols]
    labels = label_image[rows_c, cols].astype(np.int64)
    dist = np.abs(nrange - point_range[idx, None]) * _inverse_gaussian(window, sigma)[None, :]
    dist[~inside | (nrange <= 0)] = np.inf
    centre = (window * window) // 2
    dist[:, centre] = 0.0  # the point's own pixel, whatever owns it
    kk = min(k, window * window)
    nearest = np.argpartition(dist, kk - 1, axis=1)[:, :kk]
    nd = np.take_along_axis(dist, nearest, axis=1)
    nl = np.take_along_axis(labels, nearest, axis=1)
    vote = (nd <= cutoff) & (nl > 0) & (nl < num_classes)
    m = len(idx)
    counts = np.bincount((np.arange(m)[:, None] * num_classes + nl)[vote], minlength=m * num_classes)
    counts = counts.reshape(m, num_classes)
    counts[:, 0] = 0
    best = counts.argmax(axis=1)
    own = labels[:, centre]
    out[idx] = np.where(counts.max(axis=1) > 0, best, own)
    return out
