"""``bench/suggest.py --boundary``'s boundary points are the points of a counted class whose pixel
touches a pixel of another counted class (4-connected, columns wrapping round the seam, rows not)."""

from __future__ import annotations

import dataclasses

import numpy as np

from conftest import bench_module


def _touches_another_class(classes: np.ndarray) -> np.ndarray:
    """(H, W) bool, by the definition: each pixel against each of its 4 neighbours in turn."""
    h, w = classes.shape
    out = np.zeros((h, w), bool)
    for r in range(h):
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            rr = r + dr
            if not 0 <= rr < h:
                continue
            other = classes[rr, (np.arange(w) + dc) % w]
            out[r] |= (classes[r] > 0) & (other > 0) & (other != classes[r])
    return out


def _rolled(proj, shift: int):
    """The same projection with its columns turned by ``shift`` (what was column c is c + shift)."""
    w = proj.shape[1]
    col = np.where(proj.pixel_col >= 0, (proj.pixel_col + shift) % w, -1).astype(proj.pixel_col.dtype)
    lin = np.where(proj.pixel_row >= 0, proj.pixel_row.astype(np.int64) * w + col, -1)
    return dataclasses.replace(proj, range_image=np.roll(proj.range_image, shift, axis=1),
                               owner=np.roll(proj.owner, shift, axis=1), pixel_col=col, lin=lin)


def test_boundary_points_are_the_points_touching_another_class():
    boundary_points = bench_module("suggest").boundary_points
    (bs,) = bench_module("_protocol").load_scans(1, only="demo/000000")
    classes = np.where(bs.labelled, bs.gt & 0xFFFF, 0).astype(np.int64)
    image = bs.projection.image_of(classes)
    across = (image[:, :-1] > 0) & (image[:, 1:] > 0) & (image[:, :-1] != image[:, 1:])
    col = int(np.argmax(across.sum(axis=0)))  # the column with the most boundaries on its right
    w = image.shape[1]
    for proj in (bs.projection, _rolled(bs.projection, w - 1 - col)):  # as it is, and that boundary on the seam
        band = boundary_points(proj, classes)
        expected = proj.points_in(_touches_another_class(proj.image_of(classes))) & (classes > 0)
        assert np.array_equal(band, expected)
        assert 0.05 < band.sum() / (classes > 0).sum() < 0.3  # a real scan's boundaries, not none or all
    seam = proj.image_of(classes)[:, [0, -1]]
    assert ((seam > 0).all(axis=1) & (seam[:, 0] != seam[:, 1])).sum() >= 3  # the wrap was tested
