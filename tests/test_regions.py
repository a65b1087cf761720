"""Geometric regions: ground and depth-connected regions on ray-cast scenes and on RELLIS-3D."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.core.errors import AnnotatorError
from annotator.io import load_scan
from annotator.core.projection import RangeProjection, project
from annotator.regions import (close_holes, connected_region, depth_links, ground_pixels, mask_components,
                               region_labels, row_elevation_steps, segment_extents, similar_regions,
                               surface_features)

H, W = 32, 512
SENSOR_HEIGHT = 1.7


def _rays(rows: int = H, cols: int = W, up_deg: float = 5.0, down_deg: float = -25.0) -> np.ndarray:
    """(rows, cols, 3) unit rays of an organised sensor with the SemanticKITTI column convention."""
    elev = np.radians(np.linspace(up_deg, down_deg, rows))
    azim = np.pi * (1.0 - 2.0 * (np.arange(cols) + 0.5) / cols)  # col = 0.5 (1 - atan2 / pi) W
    e, a = np.meshgrid(elev, azim, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)


def _box_hit(rays: np.ndarray, lo, hi) -> np.ndarray:
    """Ray parameter where each ray enters the axis-aligned box [lo, hi] (inf on a miss)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (np.asarray(lo) - 0.0) / rays
        t1 = (np.asarray(hi) - 0.0) / rays
    near = np.nanmax(np.minimum(t0, t1), axis=-1)
    far = np.nanmin(np.maximum(t0, t1), axis=-1)
    return np.where((far >= near) & (near > 0), near, np.inf)


def _scene(boxes, *, max_range: float = 60.0, slope_deg: float = 0.0, rows: int = H, up_deg: float = 5.0,
           down_deg: float = -25.0):
    """Ray-cast a ground plane at z = -1.7 m (rising ``slope_deg`` along +x, so a hill ahead and
    a valley behind) plus boxes, seen by ``rows`` beams from ``up_deg`` to ``down_deg``; returns
    (projection, points, box id image).

    Every pixel with a hit owns one point (an organised, lossless range image); box id 0 is
    the ground, -1 empty, k >= 1 the k-th box.
    """
    rays = _rays(rows, W, up_deg, down_deg)
    dz = rays[..., 2] - np.tan(np.radians(slope_deg)) * rays[..., 0]  # z - s x along the ray
    with np.errstate(divide="ignore"):
        t_ground = np.where(dz < 0, -SENSOR_HEIGHT / dz, np.inf)
    hits = [t_ground] + [_box_hit(rays, lo, hi) for lo, hi in boxes]
    t = np.min(hits, axis=0)
    which = np.argmin(hits, axis=0)
    ok = t < max_range
    which = np.where(ok, which, -1)
    points = (rays * np.where(ok, t, 0)[..., None]).reshape(-1, 3).astype(np.float32)
    owner = np.where(ok.ravel(), np.arange(rows * W), -1).reshape(rows, W)
    rr, cc = np.indices((rows, W))
    proj = RangeProjection(
        range_image=np.where(ok, t, 0).astype(np.float32), owner=owner.astype(np.int64),
        pixel_row=np.where(ok, rr, -1).ravel().astype(np.int32), pixel_col=np.where(ok, cc, -1).ravel().astype(np.int32),
        lin=np.where(ok.ravel(), np.arange(rows * W), -1).astype(np.int64))
    return proj, points, which


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


# A 2 m cube standing on the ground 8 m ahead (+x: the middle column), and one behind the seam (-x).
FRONT = ((7.0, -1.0, -SENSOR_HEIGHT), (9.0, 1.0, 0.3))
SEAM = ((-9.0, -1.0, -SENSOR_HEIGHT), (-7.0, 1.0, 0.3))


def test_ground_and_box_separate():
    proj, points, which = _scene([FRONT])
    ground = ground_pixels(proj, points)
    assert _iou(ground, which == 0) > 0.97
    box = which == 1
    bottom = box & ~np.roll(box, -1, axis=0)  # its lowest pixel per column, where it meets the ground
    assert not ground[box & ~bottom].any()
    seed = tuple(np.argwhere(box)[box.sum() // 2])
    region = connected_region(proj, points, seed, ground)
    assert _iou(region, box) > 0.9
    assert not (region & (which == 0) & ground).any()  # never spills onto the ground


def test_ground_near_a_sensor_whose_rows_are_finer_than_a_step():
    """128 beams over +45 to -45 deg (an OS0-128's field of view): near the sensor they hit the
    ground under 5 cm apart (``min_step_m``), and that ground is still ground; a wall there is not."""
    wall = ((3.0, -1.0, -SENSOR_HEIGHT), (3.2, 1.0, 1.0))
    proj, points, which = _scene([wall], rows=128, up_deg=45.0, down_deg=-45.0)
    ground = ground_pixels(proj, points)
    near = (which == 0) & (proj.range_image < 3.0)
    assert near.sum() > 1000 and ground[near].mean() > 0.98
    assert _iou(ground, which == 0) > 0.97
    box = which == 1
    assert box.sum() > 1000 and ground[box].mean() < 0.03  # its foot at most


def test_segment_extents_tell_a_thing_from_the_ground():
    proj, points, which = _scene([FRONT])
    labels = region_labels(proj, points)
    extents = segment_extents(labels, proj, points)
    assert extents.shape == (labels.max() + 1,) and extents[0] == 0
    box = np.bincount(labels[which == 1]).argmax()
    # the cube's visible faces: 2 m wide, 2 m tall and 2 m deep at most, so a diagonal under 2 sqrt(3) m
    assert 2.0 < extents[box] <= 2 * np.sqrt(3) + 1e-3
    ground = np.bincount(labels[which == 0]).argmax()
    assert extents[ground] > 50  # the ground patch runs out to the 60 m range limit on both sides


def test_region_on_ground_is_the_ground_component():
    proj, points, which = _scene([FRONT])
    ground = ground_pixels(proj, points)
    seed = tuple(np.argwhere(ground)[0])
    region = connected_region(proj, points, seed, ground)
    assert _iou(region, ground) > 0.99 and not (region & ~ground).any()
    assert (region & (which == 1)).sum() <= (which == 1).any(axis=0).sum()  # the box: its bottom row at most


def test_region_wraps_round_the_seam():
    proj, points, which = _scene([SEAM])
    box = which == 1
    assert box[:, 0].any() and box[:, -1].any(), "the box must straddle the seam"
    rows = np.flatnonzero(box[:, 0])
    region = connected_region(proj, points, (int(rows[len(rows) // 2]), 0))
    assert region[:, -1].any() and _iou(region, box) > 0.9
    # without wrapping, the box splits in two at the seam
    cut = connected_region(proj, points, (int(rows[len(rows) // 2]), 0), wrap=False)
    assert not cut[:, -1].any()


def test_depth_jump_splits_touching_objects():
    near = ((5.0, -2.0, -SENSOR_HEIGHT), (5.5, 0.0, 0.3))  # left half in the image (y < 0)
    far = ((12.0, -0.2, -SENSOR_HEIGHT), (12.5, 3.0, 0.3))
    proj, points, which = _scene([near, far])
    a, b = which == 1, which == 2
    # the two boxes are neighbours in the image: some column pair has one on each side
    assert (a[:, :-1] & b[:, 1:]).any() or (b[:, :-1] & a[:, 1:]).any()
    ground = ground_pixels(proj, points)
    labels = region_labels(proj, points, ground)
    la, lb = set(np.unique(labels[a & ~ground])), set(np.unique(labels[b & ~ground]))
    assert len(la) == 1 and len(lb) == 1 and not la & lb


def test_ground_follows_a_hill():
    proj, points, which = _scene([], slope_deg=12.0)
    assert (which == 0).sum() > 0.4 * H * W
    assert _iou(ground_pixels(proj, points), which == 0) > 0.97
    # the slope limit is what lets it pass: at 8 degrees the hill straight ahead is not ground
    ahead = np.zeros((H, W), bool)
    ahead[:, W // 2 - 8:W // 2 + 8] = True
    far_up = ahead & (which == 0) & (points[:, 0] > 6).reshape(H, W)
    assert far_up.sum() > 20 and ground_pixels(proj, points, max_slope_deg=8.0)[far_up].mean() < 0.2


def _grow_inputs(proj, points, reflectivity=None):
    from calibration import range_image_normals

    filled = proj.filled
    xyz = np.where(filled[None], points[np.where(filled, proj.owner, 0)].transpose(2, 0, 1), 0).astype(np.float32)
    normals, ok = range_image_normals(xyz)
    right, down = depth_links(proj.range_image, filled, row_elevation_steps(proj, points))
    return surface_features(proj, normals, ok, reflectivity), right, down


def test_like_surface_stays_on_its_plane_and_splits_by_reflectivity():
    proj, points, which = _scene([FRONT])
    box, ground = which == 1, which == 0
    features, right, down = _grow_inputs(proj, points)
    filled = proj.filled
    # from the box's face: its face, never the ground it stands on (the normals differ by 90 degrees)
    seed = tuple(int(v) for v in np.argwhere(box)[box.sum() // 2])
    region = similar_regions(features, seed, (0.3,), filled, right, down)[0]
    assert region[seed] and (region & box).sum() > 0.5 * box.sum() and not (region & ground).any()
    # the ground in two halves of different reflectivity: a low tolerance keeps to the seed's half,
    # a high one takes both; an allowed mask bounds the region
    left = (points[:, 1] > 0).reshape(H, W)
    reflectivity = np.where(left.ravel(), 0.1, 0.4).astype(np.float32)
    features, right, down = _grow_inputs(proj, points, reflectivity)
    everywhere = np.ones((H, W), bool)
    right[:], down[:] = True, True  # the ground is one 4-connected patch (as the segmenter links it)
    row = int(np.flatnonzero(ground[:, W // 4] & (proj.range_image[:, W // 4] < 15))[0])
    seed = (row, W // 4)  # the middle of the left half (the halves meet at columns 0 and W / 2)
    assert left[seed]
    near, wide = similar_regions(features, seed, (0.2, 3.0), ground, right, down)
    assert (near & ground & left).sum() > 0.8 * (ground & left).sum() and (near & ~left).sum() < 0.05 * near.sum()
    assert (wide & ~left & ground).sum() > 0.8 * (ground & ~left).sum()
    assert not similar_regions(features, seed, (0.2,), everywhere & ~ground, right, down)[0].any()  # seed not allowed


def test_depth_links_angle_criterion():
    w = 2048  # 0.18 degrees between columns
    rng = np.full((1, w), 10.0, np.float32)
    rng[0, 50:] = 10.05  # 0.5 % farther: the same surface
    rng[0, 100:200] = 20.0  # a jump to a wall twice as far
    right, down = depth_links(rng, np.ones_like(rng, bool), np.zeros(0), angle_deg=10.0, wrap=True)
    assert right[0, 49] and not right[0, 99] and right[0, 150] and not right[0, 199]
    assert right[0, -1]  # column W - 1 links to column 0 across the seam
    assert not depth_links(rng, np.ones_like(rng, bool), np.zeros(0), wrap=False)[0][0, -1]
    assert down.shape == (0, w)


def test_small_holes_close_and_open_borders_do_not():
    valid = np.ones((3, 8), bool)
    valid[1, 3:5] = False  # a 2-pixel hole inside a row
    valid[0, 0] = False  # on the seam: closes across it (columns 7 and 1)
    valid[2, :] = True
    holes, rows, cols = close_holes(valid, 2)
    assert holes.sum() == 3 and holes[1, 3] and holes[1, 4] and holes[0, 0]
    src = {(int(r), int(c)): (int(a), int(b)) for r, c, a, b in zip(*np.nonzero(holes), rows, cols)}
    assert src[(1, 3)] == (1, 2) and src[(1, 4)] == (1, 5)
    assert src[(0, 0)] == (0, 7)  # across the seam: column 7 is as near as column 1
    assert not close_holes(valid, 2, wrap=False)[0][0, 0]  # without wrap the hole is open to one side
    long_run = np.ones((2, 8), bool)
    long_run[:, 4:7] = False  # three empty columns: longer than max_hole, they stay open
    assert not close_holes(long_run, 2)[0].any()
    assert close_holes(long_run, 3)[0][:, 4:7].all()


def test_mask_components_join_across_the_seam():
    m = np.zeros((4, 10), bool)
    m[1, :2] = True
    m[1, -2:] = True
    m[3, 4] = True
    lab = mask_components(m, connectivity=8)
    assert lab[1, 0] == lab[1, -1] and lab[3, 4] != lab[1, 0] and lab.max() == 2
    assert mask_components(m, wrap=False).max() == 3


def test_bad_input_is_one_clear_error():
    proj, points, which = _scene([FRONT])
    with pytest.raises(AnnotatorError, match="outside"):
        connected_region(proj, points, (H, 0))
    empty = tuple(np.argwhere(which == -1)[0])
    with pytest.raises(AnnotatorError, match="empty"):
        connected_region(proj, points, empty)
    with pytest.raises(AnnotatorError, match=r"\(N, 3\)"):
        ground_pixels(proj, points[:, :2])
    with pytest.raises(AnnotatorError, match="points but"):
        ground_pixels(proj, points[:10])
    with pytest.raises(AnnotatorError, match="exclude mask"):
        region_labels(proj, points, np.zeros((2, 2), bool))


RELLIS_GROUND = (1, 3, 10, 23, 31, 33)


def test_rellis_ground_and_person(rellis_bin):
    scan = load_scan(rellis_bin)
    proj = project(scan)
    sem = scan.labels & 0xFFFF
    ground = ground_pixels(proj, scan.points)
    labelled = scan.valid & (sem > 0)
    pred, gt = proj.points_in(ground), np.isin(sem, RELLIS_GROUND)
    assert _iou(pred & labelled, gt & labelled) > 0.88
    # the person (1,310 points) is one depth-connected region, cut from the ground it stands on
    person = sem == 17
    pix = np.zeros(proj.shape, bool)
    pix[proj.pixel_row[person], proj.pixel_col[person]] = True
    seed = tuple(np.argwhere(pix)[pix.sum() // 2])
    region = proj.points_in(connected_region(proj, scan.points, seed, ground)) & labelled
    assert (region & person).sum() > 0.97 * region.sum()  # no grass or bush leaks in
    assert (region & person).sum() > 0.8 * person.sum()


# ---------------------------------------------------------------- candidate features and the ranking rule
def _context(segments, solid, *, clicked=None, kept=None, positive=((1, 1),), negative=(), newest=None, spacing=0.1):
    """A prompt context on a flat synthetic image whose pixels lie ``spacing`` metres apart."""
    from annotator.candidates import PromptContext
    from annotator.regions import segment_areas
    from annotator.scan_geometry import DepthSegments

    pos = np.array(positive, np.int64).reshape(-1, 2)
    depth = DepthSegments(segments, segment_areas(segments), np.asarray(solid))
    rows, cols = np.indices(segments.shape)
    xyz = np.stack([cols * spacing, np.zeros_like(rows, float), -rows * spacing], axis=-1).astype(np.float32)
    return PromptContext(depth, pos, np.array(negative, np.int64).reshape(-1, 2), clicked, kept, newest, False,
                         xyz, np.zeros(segments.shape, bool))


def test_the_shipped_rule_names_features_only():
    from annotator.ranking import FEATURES, shipped_rule

    rule = shipped_rule()
    for stage in ("first_click", "refining"):
        assert set(rule[stage]) <= set(FEATURES), set(rule[stage]) - set(FEATURES)
        assert all(np.isfinite(v) for v in rule[stage].values())
    assert len(set(FEATURES)) == len(FEATURES) <= 20, "a few features, not many weights"


def test_features_of_whole_and_cut_segments():
    from annotator.ranking import describe

    segments = np.zeros((6, 12), np.int32)
    segments[1:4, 1:5] = 1  # an object, 4 pixels (0.3 m) wide
    segments[4:, :] = 2  # ground
    ctx = _context(segments, [False, True, False], clicked=segments == 1)
    whole = describe(ctx, segments == 1, source="segment")
    assert whole.consistency == 1.0 and whole.edges_on_segments == 1.0 and whole.clicked_iou == 1.0
    assert whole.from_geometry == 1.0 and whole.from_sam == 0.0 and whole.previous_iou == 0.0
    assert whole.log_extent == pytest.approx(np.log1p(np.hypot(0.3, 0.2)), rel=1e-5)  # metres, not pixels
    half = np.zeros_like(segments, dtype=bool)
    half[1:4, 1:3] = True  # SAM cutting the object in two
    g = describe(ctx, half, source="sam", sam_score=0.9)
    assert g.consistency == 0.0 and g.edges_on_segments < 1.0 and g.sam_score == 0.9 and g.from_sam == 1.0
    refining = describe(_context(segments, [False, True, False], kept=segments == 1), half, source="sam", sam_score=0.9)
    assert refining.previous_iou == 0.5


def test_newest_click_agreement_counts_the_points_within_metres():
    from annotator.candidates import AROUND_M, NEAR_M, Click
    from annotator.ranking import describe

    segments = np.ones((30, 80), np.int32)
    segments[:, 60:] = 0  # empty columns do not count
    ctx = _context(segments, [False, True], newest=Click(15, 40, False))  # a negative click
    assert NEAR_M < AROUND_M
    mask = np.zeros(segments.shape, bool)
    mask[:, :10] = True  # 3 m and more from the click: everything near it outside the mask
    f = describe(ctx, mask, source="sam")
    assert f.agrees_near == 1.0 and f.agrees_around == 1.0
    mask[:, 30:] = True  # now the click's surroundings lie inside, but for 0.4 m round it
    mask[11:20, 36:45] = False
    f = describe(ctx, mask, source="previous")
    near = [(r, c) for r in range(30) for c in range(60) if np.linalg.norm(ctx.xyz[r, c] - ctx.xyz[15, 40]) <= NEAR_M]
    assert f.agrees_near == pytest.approx(np.mean([not mask[r, c] for r, c in near]))
    assert 0 < f.agrees_around < f.agrees_near
    assert describe(_context(segments, [False, True]), mask, source="sam").agrees_near == 0.0  # no click


def test_candidates_are_distinct():
    from annotator.candidates import Candidate
    from annotator.ranking import distinct

    a = np.zeros((10, 40), bool)
    a[2:8, 5:25] = True  # 120 pixels
    b = a.copy()
    b[2, 5:10] = False  # 5 pixels fewer: IoU 0.96, a near-duplicate
    c = a.copy()
    c[2:4, 5:25] = False  # IoU 0.67: another candidate
    kept = distinct([Candidate(a, 3.0, "sam"), Candidate(b, 2.0, "sam+snap"), Candidate(c, 1.0, "segment")])
    assert [k.source for k in kept] == ["sam", "segment"]


def test_repair_adds_a_positive_clicks_segment_unless_the_mask_cut_it():
    from annotator.candidates import repair

    segments = np.zeros((30, 60), np.int32)
    segments[5:25, 10:40] = 1  # an object segment (say a tree merged with the bush beside it)
    solid = np.array([False, True])
    empty, click = np.zeros(segments.shape, bool), np.array([[15, 20]])
    none = np.zeros((0, 2), np.int64)
    assert (repair(empty, segments, solid, click, none) == (segments == 1)).all()
    assert (repair(empty, segments, solid, click, none, keep_cuts=True) == (segments == 1)).all()  # untouched
    tree = np.zeros(segments.shape, bool)
    tree[5:25, 30:40] = True  # the kept mask holds the tree's part of the segment: it was cut there
    assert (repair(tree, segments, solid, click, none) == (segments == 1)).all()
    cut = repair(tree, segments, solid, click, none, keep_cuts=True)  # the click adds its patch only
    assert (cut & ~tree).sum() == 25 and cut[13:18, 18:23].all()
    # a negative click takes its object segment out, unless a positive click is in it: then its patch
    whole = segments == 1
    assert not repair(whole, segments, solid, none, click).any()
    kept = repair(whole, segments, solid, np.array([[6, 11]]), click)
    assert kept[6, 11] and not kept[13:18, 18:23].any() and kept.sum() == whole.sum() - 25


def test_a_refining_click_edits_only_the_error_region_it_sits_in():
    from annotator.candidates import local_edit

    a, b, c = (np.zeros((20, 60), bool) for _ in range(3))
    a[5:15, 10:20] = True  # the mask kept so far
    b[5:15, 20:30] = True  # missed, next to it
    c[5:15, 45:50] = True  # somewhere else
    b_seam = np.zeros_like(a)
    b_seam[2:6, 55:] = True
    b_seam[2:6, :3] = True  # an error region across the seam
    # positive click in b: the candidate's b joins, its c does not
    out = local_edit(a, a | b | c, (10, 25), True)
    assert (out == (a | b)).all()
    out = local_edit(a, a | b_seam | c, (3, 1), True)  # click at columns 0..2: the part beyond the seam comes too
    assert (out == (a | b_seam)).all()
    # negative click in b: only b goes, c stays though the candidate lacks it too
    out = local_edit(a | b | c, a, (10, 25), False)
    assert (out == (a | c)).all()
    # a candidate that changes nothing near the click changes nothing
    assert (local_edit(a, a | c, (10, 25), True) == a).all()


def test_a_negative_click_never_takes_out_what_is_nearer_a_positive_click():
    """A candidate that drops the whole kept mask (object and the false positive joined to it):
    the negative click in the false positive takes out its own side only, the object stays."""
    from annotator.candidates import click_territory, local_edit

    kept = np.zeros((20, 80), bool)
    kept[5:15, 10:30] = True  # the object, clicked at (10, 15)
    kept[5:15, 30:50] = True  # a false positive joined to it, clicked negative at (10, 45)
    positive, negative = np.array([[10, 15]]), (10, 45)
    territory = click_territory(kept.shape, negative, positive)
    assert territory[10, 31] and not territory[10, 29] and territory[10, 60] and not territory[10, 79]
    out = local_edit(kept, np.zeros_like(kept), negative, False, territory=territory)
    assert out[5:15, 10:30].all() and not out[5:15, 31:50].any()
    assert not local_edit(kept, np.zeros_like(kept), negative, False).any()  # unbounded: everything goes
    # across the seam: a click at column 2 is nearer column 78 than one at column 60
    seam = click_territory((4, 80), (1, 2), np.array([[1, 60]]))
    assert seam[1, 78] and not seam[1, 62]
    assert click_territory((4, 8), (1, 2), np.zeros((0, 2), np.int64)).all()


def test_the_rule_prefers_the_object_to_the_whole_scan_and_the_mask_kept_to_a_jump():
    from annotator.candidates import Click
    from annotator.ranking import describe, score, shipped_rule

    rule = shipped_rule()
    segments = np.zeros((64, 1024), np.int32)  # a scan-sized image: a car-sized object on the ground
    segments[20:40, 100:140] = 1
    segments[40:, :] = 2
    car = segments == 1
    everything = segments > 0  # SAM taking the whole scan
    ctx = _context(segments, [False, True, False], clicked=car, positive=((30, 110),), newest=Click(30, 110, True))
    ctx = type(ctx)(**{**ctx.__dict__, "clicked_extent": 4.0})
    assert (score(describe(ctx, car, source="sam+snap", raw=car, sam_score=0.8), rule["first_click"])
            > score(describe(ctx, everything, source="sam", sam_score=0.9), rule["first_click"]))
    ctx = _context(segments, [False, True, False], clicked=car, kept=car, positive=((30, 110), (35, 130)),
                   newest=Click(35, 130, True))
    assert (score(describe(ctx, car, source="previous"), rule["refining"])
            > score(describe(ctx, everything, source="sam", sam_score=0.9), rule["refining"]))
