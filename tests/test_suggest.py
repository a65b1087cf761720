"""Suggestions for the rest of a scan (``Session.suggest``) and the ground split by surface."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.core.labels import semantic_of
from annotator.io import load_scan
from annotator.prepared import PreparedScan
from annotator.regions import mask_components
from annotator.session import Session

GRASS, TREE, CONCRETE = 3, 4, 23


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A demo frame as a session without labels, and its ground truth."""
    from annotator.cli import main

    out = tmp_path_factory.mktemp("demo")
    assert main(["demo-data", str(out), "--frames", "1"]) == 0
    scan = load_scan(out / "sequences" / "00" / "velodyne" / "000000.bin")
    truth = semantic_of(scan.labels).astype(np.int64)
    scan.labels = None
    return PreparedScan(scan), truth, out


def _regions(prepared, truth, cls):
    """(N,) point masks of the connected regions of class ``cls`` on the range image, largest first."""
    proj = prepared.projection
    pix = np.where(proj.filled, truth[np.where(proj.filled, proj.owner, 0)], 0) == cls
    comp = mask_components(pix, connectivity=8)
    sizes = np.bincount(comp.ravel())
    sizes[0] = 0
    return [proj.points_in(comp == k) & (truth == cls) for k in np.argsort(sizes)[::-1] if sizes[k]]


def test_suggest_predicts_a_third_regions_class(demo, tmp_path):
    """Two classes labelled (a grass field and a tree); another grass region and another tree,
    never labelled, are suggested as grass and tree, with confidence, in a couple of seconds' work."""
    prepared, truth, _ = demo
    s = Session(prepared, label_path=tmp_path / "a.label", segmenter=object())
    grass, tree = _regions(prepared, truth, GRASS), _regions(prepared, truth, TREE)
    s.assign(grass[0], GRASS, 0)
    s.assign(tree[0], TREE, 1)
    labels, confidence = s.suggest()
    assert labels.shape == confidence.shape == (len(prepared.scan),) and labels.dtype == np.uint32
    for cls, region in ((GRASS, grass[1]), (TREE, tree[1])):
        assert region.sum() > 200
        assert np.mean(labels[region] == cls) > 0.9, (cls, np.mean(labels[region] == cls))
        assert np.mean(confidence[region]) > 0.5
    assert not labels[~prepared.scan.valid].any() and not confidence[~prepared.scan.valid].any()
    assert set(np.unique(labels)) <= {0, GRASS, TREE}  # only classes a person labelled


def test_suggestions_never_overwrite_accepted_labels(demo, tmp_path):
    prepared, truth, _ = demo
    s = Session(prepared, label_path=tmp_path / "b.label", segmenter=object())
    grass, tree = _regions(prepared, truth, GRASS), _regions(prepared, truth, TREE)
    s.assign(grass[0], GRASS, 0)
    s.assign(tree[0], TREE, 1)
    s.assign(grass[1], CONCRETE, 0)  # a person's label, even a wrong one, stays
    before = s.labels_copy()
    labels, confidence = s.suggest()
    assert not labels[before != 0].any() and not confidence[before != 0].any()
    edit = s.accept_suggestions(labels, confidence, min_confidence=0.5)
    after = s.labels_copy()
    assert edit.size > 0 and (after[before != 0] == before[before != 0]).all()
    assert ((after != before) == np.isin(np.arange(len(after)), edit.indices)).all()
    written = after[edit.indices]
    assert (confidence[edit.indices] >= 0.5).all() and (written == labels[edit.indices]).all()
    s.undo()
    assert (s.labels_copy() == before).all()
    # one class only
    edit = s.accept_suggestions(labels, confidence, semantic=TREE)
    assert edit.size and (semantic_of(s.labels_copy()[edit.indices]) == TREE).all()


def test_a_masks_class_is_the_suggestion_of_most_of_its_unlabelled_points(demo, tmp_path):
    """``Session.mask_class``: None before any suggestions; then the class of a never-labelled
    grass region; labelled points have no vote, and a mask split half and half has no class."""
    from annotator.suggest import majority_class

    prepared, truth, _ = demo
    s = Session(prepared, label_path=tmp_path / "m.label", segmenter=object())
    grass, tree = _regions(prepared, truth, GRASS), _regions(prepared, truth, TREE)
    s.assign(grass[0], GRASS, 0)
    s.assign(tree[0], TREE, 1)
    assert s.mask_class(grass[1]) is None, "no suggestions made yet"
    labels, _ = s.suggest()
    assert s.mask_class(grass[1]) == GRASS and s.mask_class(tree[1]) == TREE
    assert s.mask_class(grass[0]) is None, "labelled points do not vote"
    assert s.mask_class(grass[0] | tree[1]) == TREE
    s.assign(tree[1], TREE, 2)  # after an edit the latest suggestions still count, for the points still open
    assert s.mask_class(grass[1] | tree[1]) == GRASS
    assert majority_class(np.array([GRASS, GRASS, TREE, 0], np.uint32), np.arange(4)) is None
    assert majority_class(np.array([GRASS, GRASS, TREE, 0], np.uint32), np.array([True, True, True, False])) == GRASS
    assert majority_class(np.zeros(3, np.uint32), np.zeros(3, bool)) is None


def test_no_suggestions_from_one_class(demo, tmp_path):
    prepared, truth, _ = demo
    s = Session(prepared, label_path=tmp_path / "c.label", segmenter=object())
    labels, confidence = s.suggest()
    assert not labels.any() and not confidence.any()
    s.assign(_regions(prepared, truth, GRASS)[0], GRASS, 0)
    labels, confidence = s.suggest()
    assert not labels.any()  # a model needs two classes to tell apart


def test_the_ground_splits_by_surface(demo):
    """Without any label, the demo's ground splits into kinds of surface: its concrete path (smooth,
    brighter) is mostly one region of its own, not part of the grass around it. (Its mud and
    puddles, as rough and dark as the grass here, may share the grass's kind.)"""
    from annotator.scan_geometry import ScanGeometry

    prepared, truth, _ = demo
    stuff = ScanGeometry.of(prepared).stuff
    proj = prepared.projection
    truth_pix = np.where(proj.filled, truth[np.where(proj.filled, proj.owner, 0)], 0)
    assert 2 <= stuff.kinds.max() <= 4
    for cls in (CONCRETE,):
        patch = truth_pix == cls
        ids, counts = np.unique(stuff.regions[patch], return_counts=True)
        best = ids[np.argmax(counts)]
        region = stuff.regions == best
        assert best > 0 and (region & patch).sum() / region.sum() > 0.9, cls  # the region is that class
        assert (region & patch).sum() / patch.sum() > 0.5, cls  # and holds most of it


def test_warm_up_computes_what_the_first_suggestions_read(demo):
    """After ``warm_up`` a scan's features and affinities are there: the first ``suggest`` computes neither."""
    from annotator.scan_geometry import pixel_affinity, point_features
    from annotator.suggest import warm_up

    _, _, out = demo
    scan = load_scan(out / "sequences" / "00" / "velodyne" / "000000.bin")
    prepared = PreparedScan(scan)
    warm_up(prepared)
    for what in (point_features, pixel_affinity):
        prepared.derived((what,), lambda: pytest.fail(f"{what.__name__} computed again after warm_up"))


def test_point_features_hold_each_points_own_reflectivity_beside_the_mean_round_it(demo, tmp_path):
    """``point_log_reflectivity`` is the point's log near-range reflectivity, not the 5 x 5 mean
    (which crosses a change of surface two pixels early); a scan without intensity has neither."""
    from annotator.scan_geometry import ScanGeometry

    prepared, truth, out = demo
    features = ScanGeometry.of(prepared).point_features
    names = list(features.names)
    own = features.values[:, names.index("point_log_reflectivity")]
    mean = features.values[:, names.index("log_reflectivity")]
    r = prepared.values("near_range_reflectivity")
    have = prepared.scan.valid & np.isfinite(r) & (r > 0)
    np.testing.assert_allclose(own[have], np.log(r[have]), rtol=1e-5, atol=1e-5)
    # On the pixels where grass meets concrete, a cut between the two classes' medians tells them
    # apart by the point's own value, hardly better than a coin by the mean round it.
    proj = prepared.projection
    image = np.where(proj.filled, truth[np.where(proj.filled, proj.owner, 0)], 0)
    meets = np.zeros(image.shape, bool)
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        shifted = np.roll(np.roll(image, dr, 0), dc, 1)
        meets |= ((image == GRASS) & (shifted == CONCRETE)) | ((image == CONCRETE) & (shifted == GRASS))
    edge = proj.is_owner & have & meets[proj.pixel_row, proj.pixel_col]
    assert edge.sum() > 200

    def right_at_edge(v):
        g, c = np.median(v[have & (truth == GRASS)]), np.median(v[have & (truth == CONCRETE)])
        says_grass = (v < (g + c) / 2) == (g < (g + c) / 2)
        return float(np.mean(says_grass[edge] == (truth[edge] == GRASS)))

    assert right_at_edge(own) > 0.7 and right_at_edge(own) > right_at_edge(mean) + 0.15

    xyz_path = tmp_path / "xyz.npy"
    np.save(xyz_path, prepared.scan.points[:, :3])
    bare = ScanGeometry.of(PreparedScan(load_scan(xyz_path))).point_features
    assert "point_log_reflectivity" not in bare.names and "log_reflectivity" not in bare.names


def test_the_perceptrons_gradients_match_finite_differences():
    """The suggestion model's hand-written backward pass against central differences of its loss."""
    from annotator.suggest import _forward, _gradients

    rng = np.random.default_rng(3)
    shapes = [(3, 5), (5,), (5, 4), (4,), (4, 3), (3,)]
    params = [rng.normal(size=shape) for shape in shapes]
    x, y = rng.normal(size=(7, 3)), rng.integers(0, 3, 7)

    def loss(ps):
        return -np.mean(np.log(_forward(ps, x)[2][np.arange(len(y)), y]))

    for k, grad in enumerate(_gradients(params, x, y)):
        numeric = np.zeros_like(params[k])
        for i in np.ndindex(params[k].shape):
            for sign in (1, -1):
                shifted = [p.copy() for p in params]
                shifted[k][i] += sign * 1e-6
                numeric[i] += sign * loss(shifted) / 2e-6
        np.testing.assert_allclose(grad, numeric, atol=1e-6, err_msg=f"parameter {k}")


def test_a_frame_without_labels_gets_suggestions_from_the_labelled_frames_near_it(tmp_path):
    """A workspace's suggestions for a frame are trained on the other frames' labels too: the
    nearest labelled ones, read again when their labels change."""
    from annotator.cli import main
    from annotator.workspace import Workspace

    assert main(["demo-data", str(tmp_path / "data"), "--frames", "3"]) == 0
    ws = Workspace(tmp_path / "data", labels_dir=tmp_path / "labels", autosave=True)
    try:
        truth = [semantic_of(load_scan(f.scan_path).labels) for f in ws.frames]  # (the demo's, beside its scans)
        assert ws.dataset_samples(2) == ((), ()), "no frame is labelled yet"
        s0 = ws.session(0)
        for cls in (GRASS, TREE, CONCRETE):  # part of three classes of frame 0
            idx = np.flatnonzero((truth[0] == cls) & s0.scan.valid)
            s0.assign(idx[: len(idx) // 2], cls)
        s2 = ws.session(2)
        labels, confidence = s2.suggest()
        assert not s2.labels.any(), "suggestions change nothing"
        known = np.isin(truth[2], (GRASS, TREE, CONCRETE)) & s2.scan.valid
        assert (labels[known] != 0).mean() > 0.9, "frame 2 has suggestions without a label of its own"
        assert (semantic_of(labels[known]) == truth[2][known]).mean() > 0.7
        key, samples = ws.dataset_samples(2)
        assert [j for j, _ in key] == [0] and ws.dataset_key(2) == key
        inputs = s2.suggestion_inputs()
        assert inputs == (s2.revision, key)
        fresh = Workspace(tmp_path / "data", labels_dir=tmp_path / "labels", read_only=True)
        try:  # nothing open there: frame 0's label file is read
            on_disk = fresh.dataset_samples(2)[1]
            assert len(on_disk) == 1 and np.array_equal(on_disk[0].semantic, samples[0].semantic)
        finally:
            fresh.close()
        s1 = ws.session(1)
        idx = np.flatnonzero((truth[1] == GRASS) & s1.scan.valid)
        s1.assign(idx[:100], GRASS)
        assert [j for j, _ in ws.dataset_samples(2)[0]] == [1, 0], "the nearest labelled frame first"
        assert s2.suggestion_inputs() != inputs and s2.revision == inputs[0], "another frame's labels: new inputs"
        again, _ = s2.suggest()
        assert not np.array_equal(again, labels), "other frames' new labels make new suggestions"
    finally:
        ws.close()
