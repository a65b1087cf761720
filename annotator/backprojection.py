"""From a 2D mask on the range image back to 3D point labels, occlusion-aware.

A point is in the 3D mask when its pixel lies in the 2D mask *and* its range agrees with the
masked surface at that pixel: points hidden behind an object pixel that belong to the object
(same depth) are taken, background seen through the same pixel (much farther) is left alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .core.projection import RangeProjection


@dataclass(frozen=True)
class BackProjectionConfig:
    """Depth agreement: |R_point - R_surface| <= max(abs_tol, rel_tol * R_surface)."""

    abs_tol: float = 0.4
    rel_tol: float = 0.04


def backproject(
    mask2d: npt.NDArray[np.bool_],
    projection: RangeProjection,
    ranges: npt.NDArray[np.float32],
    config: BackProjectionConfig = BackProjectionConfig(),
) -> npt.NDArray[np.bool_]:
    """(N,) bool: points whose pixel is in ``mask2d`` (H, W) and whose range matches its owner's.

    Args:
        mask2d: (H, W) bool mask on the range image.
        projection: the scan's projection (pixel of every point, owner of every pixel).
        ranges: (N,) float32 range of every point in metres.
    """
    assert mask2d.shape == projection.shape, f"mask {mask2d.shape} != image {projection.shape}"
    in_pixel = projection.points_in(mask2d)
    idx = np.flatnonzero(in_pixel)
    surface = projection.range_image[projection.pixel_row[idx], projection.pixel_col[idx]]
    tol = np.maximum(np.float32(config.abs_tol), np.float32(config.rel_tol) * surface)
    keep = np.abs(ranges[idx] - surface) <= tol
    out = np.zeros(len(ranges), dtype=bool)
    out[idx[keep]] = True
    return out


def largest_components(
    mask3d: npt.NDArray[np.bool_],
    projection: RangeProjection,
    seeds: npt.ArrayLike = (),
    *,
    depth_jump: float = 0.08,
) -> npt.NDArray[np.bool_]:
    """Keep the depth-connected parts of a mask that hold a seed point (or the largest part).

    Connectivity runs over 4-neighbouring image pixels whose ranges differ by less than
    ``depth_jump`` relative to the nearer one, so a mask that leaked onto a wall behind the
    object splits there. Hidden points follow the component of their pixel's owner.
    """
    import cv2

    h, w = projection.shape
    pix = np.zeros((h, w), dtype=bool)
    vis = mask3d & projection.is_owner
    pix[projection.pixel_row[vis], projection.pixel_col[vis]] = True
    if not pix.any():
        return mask3d
    rimg = projection.range_image
    # Cut edges across depth jumps by labelling on a mask that drops pixels on the far side.
    grad = np.zeros((h, w), dtype=bool)
    near = np.minimum(rimg[:, 1:], rimg[:, :-1])
    jump = np.abs(rimg[:, 1:] - rimg[:, :-1]) > depth_jump * np.maximum(near, 1e-3)
    both = pix[:, 1:] & pix[:, :-1] & jump
    grad[:, 1:] |= both & (rimg[:, 1:] > rimg[:, :-1])
    grad[:, :-1] |= both & (rimg[:, :-1] >= rimg[:, 1:])
    near_v = np.minimum(rimg[1:], rimg[:-1])
    jump_v = np.abs(rimg[1:] - rimg[:-1]) > depth_jump * np.maximum(near_v, 1e-3)
    both_v = pix[1:] & pix[:-1] & jump_v
    grad[1:] |= both_v & (rimg[1:] > rimg[:-1])
    grad[:-1] |= both_v & (rimg[:-1] >= rimg[1:])
    core = pix & ~grad
    n, comp = cv2.connectedComponents(core.astype(np.uint8), connectivity=4)
    if n <= 1:
        return mask3d
    seeds = np.asarray(seeds, dtype=np.int64)
    keep_ids = set()
    for s in seeds:
        r, c = projection.pixel_row[s], projection.pixel_col[s]
        if r >= 0 and comp[r, c] > 0:
            keep_ids.add(int(comp[r, c]))
    if not keep_ids:
        sizes = np.bincount(comp.ravel(), minlength=n)
        sizes[0] = 0
        keep_ids = {int(sizes.argmax())}
    keep_pix = np.isin(comp, list(keep_ids))
    # Re-attach the far-side edge pixels that touch a kept component (dilate by one pixel).
    grown = cv2.dilate(keep_pix.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    keep_pix |= grad & grown
    return mask3d & projection.points_in(keep_pix)
