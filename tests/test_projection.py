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
    # three points on one ray: 10 m, 5 m, 20 m; plus one elsewhere (beams from the origin: with
    # the HDL-64E's beam heights, points on one ray from the origin lie on different beams)
    d = np.array([1.0, 0.2, 0.05])
    d /= np.linalg.norm(d)
    uniform = load_profile("hdl-64e").replace(beam_altitudes_deg=None, beam_heights_m=None)
    scan = _cloud([d * 10, d * 5, d * 20, [-3, -4, 0]], uniform)
    proj = project(scan)
    r, c = proj.pixel_row, proj.pixel_col
    assert len({(r[i], c[i]) for i in range(3)}) == 1
    assert proj.owner[r[0], c[0]] == 1
    assert proj.range_image[r[0], c[0]] == np.float32(5)
    assert proj.is_owner.tolist() == [False, True, False, True]


def test_kitti_reference_formula():
    prof = load_profile("hdl-64e").replace(beam_altitudes_deg=None, beam_heights_m=None)  # uniform field of view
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


def _ring_ordered_cloud(rows=16, cols=360, bottom_first=False, start_deg=0.0):
    """A synthetic sweep stored ring by ring, each ring a full turn from ``start_deg``."""
    elev = np.radians(np.linspace(2.0, -24.0, rows))
    if bottom_first:
        elev = elev[::-1]
    az = np.radians(start_deg) + 2 * np.pi * np.arange(cols) / cols
    e, a = np.meshgrid(elev, az, indexing="ij")
    r = 5.0 + 10.0 * np.random.default_rng(0).random(e.shape)
    pts = np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], -1)
    return pts.reshape(-1, 3).astype(np.float32)


def test_hdl64e_beam_model_recovers_kitti_rings_without_the_file_order(kitti_bin):
    """Shuffled (or subsampled) HDL-64E clouds lose the file order; the profile's per-ring
    altitudes and laser-block heights still put each point on its ring. Without the heights,
    the few-centimetre origin offsets move near points by whole rings."""
    from annotator.core.projection import rings_from_order

    scan = load_scan(kitti_bin)
    ring = rings_from_order(scan.points, scan.valid, 64)
    prof = scan.sensor
    row, _ = spherical_pixels(scan.points, prof)
    assert np.mean(row == ring) > 0.99
    no_heights, _ = spherical_pixels(scan.points, prof.replace(beam_heights_m=None))
    assert np.mean(no_heights == ring) < 0.5


def test_rings_from_file_order():
    from annotator.core.projection import rings_from_order, rows_of_rings

    pts = _ring_ordered_cloud()
    valid = np.ones(len(pts), bool)
    ring = rings_from_order(pts, valid, 16)
    np.testing.assert_array_equal(ring, np.repeat(np.arange(16), 360))
    # a sweep that starts mid-turn still splits at the wrap, and bottom-first files flip
    flipped = _ring_ordered_cloud(bottom_first=True, start_deg=-90.0)
    ring = rings_from_order(flipped, valid, 16)
    assert ring is not None
    np.testing.assert_array_equal(rows_of_rings(flipped, ring, valid, 16), 15 - np.repeat(np.arange(16), 360))
    # shuffled, or the wrong number of rings: no rings
    shuffled = pts[np.random.default_rng(1).permutation(len(pts))]
    assert rings_from_order(shuffled, valid, 16) is None
    assert rings_from_order(pts, valid, 64) is None


def test_rows_of_rings_rank_by_elevation_whatever_the_numbering():
    from annotator.core.projection import rows_of_rings

    pts = _ring_ordered_cloud(rows=8, cols=90)
    valid = np.ones(len(pts), bool)
    interleaved = np.array([0, 4, 1, 5, 2, 6, 3, 7])  # Velodyne-style laser ids, top beam first
    ring = np.repeat(interleaved, 90)
    rows = rows_of_rings(pts, ring, valid, 8)
    np.testing.assert_array_equal(rows, np.repeat(np.arange(8), 90))
    assert rows_of_rings(pts, ring, valid, 16) is None  # 8 rings cannot fill 16 rows


def test_kitti_rows_come_from_the_laser_rings(kitti_bin):
    """A KITTI .bin is stored ring by ring: each laser gets its own row, so far fewer points
    hide behind another in their pixel than with rows from a uniform field of view."""
    from annotator.core.projection import rings_from_order

    scan = load_scan(kitti_bin)
    ring = rings_from_order(scan.points, scan.valid, 64)
    assert ring is not None and ring.max() == 63
    proj = project(scan)
    assert np.array_equal(proj.pixel_row[scan.valid], ring[scan.valid])  # ring 0 is the top laser
    elev = np.degrees(np.arcsin(scan.points[:, 2] / np.maximum(scan.range, 1e-6)))
    far = scan.valid & (scan.range > 5)
    means = np.array([elev[far & (ring == k)].mean() for k in range(32)])  # the upper block reaches far
    assert (np.diff(means) < 0).all()
    assert proj.is_owner.sum() > 0.9 * scan.num_valid
    shuffled = _cloud(scan.points[np.random.default_rng(0).permutation(len(scan))])
    assert rings_from_order(shuffled.points, shuffled.valid, 64) is None
