from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from annotator.core import Scan
from annotator.io import load_scan
from annotator.core.projection import project, spherical_pixels
from annotator.core.sensors import load_profile


def _cloud(points, profile="hdl-64e"):
    pts = np.asarray(points, np.float32)
    return Scan(points=pts, intensity=np.zeros(len(pts), np.float32), valid=np.ones(len(pts), bool),
                sensor=load_profile(profile), format="npy")


def test_rellis_projection_is_lossless(rellis_bin):
    scan = load_scan(rellis_bin)
    proj = project(scan)
    assert proj.shape == (64, 2048)
    # every valid point owns its own pixel; invalid points have none
    assert proj.filled.sum() == scan.num_valid
    assert proj.is_owner[scan.valid].all()
    assert (proj.pixel_row[~scan.valid] == -1).all()
    idx = np.flatnonzero(scan.valid)
    np.testing.assert_array_equal(proj.owner[proj.pixel_row[idx], proj.pixel_col[idx]], idx)
    np.testing.assert_allclose(proj.range_image[proj.filled], scan.range[proj.owner[proj.filled]])


def test_spherical_rows_follow_rellis_rings(rellis_bin):
    """The per-ring altitudes of the os1-64 profile put almost every point on its own ring."""
    scan = load_scan(rellis_bin)
    row, _ = spherical_pixels(scan.points[scan.valid], scan.sensor)
    far = scan.range[scan.valid] > 3.0  # the beam origin offset matters only very near
    assert np.mean(row[far] == scan.ring[scan.valid][far]) > 0.97


def test_nearest_point_owns_the_pixel_and_hidden_points_keep_theirs():
    # three points on one ray: 10 m, 5 m, 20 m; plus one elsewhere
    d = np.array([1.0, 0.2, 0.05])
    d /= np.linalg.norm(d)
    scan = _cloud([d * 10, d * 5, d * 20, [-3, -4, 0]])
    proj = project(scan)
    r, c = proj.pixel_row, proj.pixel_col
    assert len({(r[i], c[i]) for i in range(3)}) == 1
    assert proj.owner[r[0], c[0]] == 1
    assert proj.range_image[r[0], c[0]] == np.float32(5)
    assert proj.is_owner.tolist() == [False, True, False, True]


def test_kitti_reference_formula():
    prof = load_profile("hdl-64e")
    # straight ahead at the horizon: middle column, row for elevation 0 with fov +3/-25
    row, col = spherical_pixels(np.array([[10.0, 0, 0]], np.float32), prof)
    assert col[0] == prof.columns // 2
    assert row[0] == int((1 - 25 / 28) * 64)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-5, 5)), min_size=1, max_size=200))
def test_projection_invariants(pts):
    pts = np.array(pts, np.float32)
    pts = pts[np.linalg.norm(pts, axis=1) > 1.0]
    if len(pts) == 0:
        return
    proj = project(_cloud(pts))
    h, w = proj.shape
    assert (proj.pixel_row >= 0).all() and (proj.pixel_row < h).all()
    assert (proj.pixel_col >= 0).all() and (proj.pixel_col < w).all()
    # each owner is the nearest point among those sharing its pixel
    rng = np.linalg.norm(pts, axis=1)
    lin = proj.pixel_row.astype(int) * w + proj.pixel_col
    assert (lin == proj.lin).all()
    for pix in np.unique(lin):
        members = np.flatnonzero(lin == pix)
        owner = proj.owner.reshape(-1)[pix]
        assert owner in members and rng[owner] <= rng[members].min() + 1e-6
    assert proj.filled.sum() == len(np.unique(lin))


def test_sparse_unorganised_clouds_get_a_narrower_image(kitti_bin):
    from annotator.core.projection import image_columns

    full = load_scan(kitti_bin)
    assert image_columns(full) == 2048  # a whole HDL-64E sweep fills the reference 64x2048 image
    sparse = _cloud(full.points[::3])
    assert image_columns(sparse) == 512
