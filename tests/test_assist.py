"""Pre-labels and propagation as core calls (``Workspace.prelabel``, ``propagate_next``,
``carried_objects``), without the app: what the app's Pre-label and Propagate buttons run."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import web_assets
from annotator.batch import AutolabelConfig, Labeler
from annotator.core.errors import AnnotatorError
from annotator.core.labels import read_labels, semantic_of
from annotator.core.ontology import load_ontology
from annotator.propagation import keyframe_points, propagate, propagate_scan, to_world
from annotator.workspace import Workspace
from test_workspace import DiskSegmenter, _scans

PERSON, VEHICLE, GRASS = 17, 8, 3
RELLIS = load_ontology("rellis")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("assist_demo")
    generate_demo(root / "data", DemoConfig(frames=3, seed=0))
    return root / "data"


def _truth(demo, i):
    return read_labels(demo / "sequences" / "00" / "labels" / f"{i:06d}.label")


def _workspace(demo, tmp_path, **kw):
    """The demo with a geometry-only stand-in segmenter (no SAM: proposals are not trimmed)."""
    return Workspace(demo, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter(), ontology=RELLIS, **kw)


def test_prelabel_fills_unlabelled_points_only_and_leaves_unknown_proposals_to_name(demo, tmp_path):
    spec = json.loads((Path(web_assets.__file__).parent / "ontologies" / "rellis.json").read_text())
    spec["ground"] = [GRASS]  # one ground class: the ground proposal is named, the clusters wait
    (tmp_path / "grass.json").write_text(json.dumps(spec))
    ws = Workspace(demo, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter(),
                   ontology=load_ontology(str(tmp_path / "grass.json")))
    s = ws.session(0)
    person = semantic_of(_truth(demo, 0)) == PERSON
    s.assign(person, semantic=PERSON, author="tab-1")  # accepted before pre-labelling
    accepted = s.labels_copy()
    done = ws.prelabel(0, author="tab-1")
    assert done.source == "zero-shot proposals"
    assert done.edit.author == "tab-1" and done.edit.description == "pre-label (zero-shot proposals)"
    changed = s.labels != accepted
    assert changed.sum() == done.edit.size > 1000 and (semantic_of(s.labels[changed]) == GRASS).all()
    assert not (changed & (accepted != 0)).any(), "accepted labels are never overwritten"
    assert len(done.to_name) >= 2
    for idx in done.to_name:  # point indices (the app's P offers their still unnamed points)
        assert idx.dtype.kind == "i" and idx.size and 0 <= idx.min() and idx.max() < len(s.scan)
    s.undo()
    np.testing.assert_array_equal(s.labels, accepted)
    ws.close()


def test_prelabel_with_a_model_uses_it_and_reloads_it_when_its_file_changes(demo, tmp_path):
    from annotator.prelabel import TrainConfig, labelled_frames, train

    frames = labelled_frames(demo, "rxyzn", RELLIS)
    model = tmp_path / "model.pt"
    cfg = TrainConfig(config="rxyzn", width=8, epochs=1, crop_width=256, batch_size=2, lr=1e-2, threads=1)
    train(frames[:1], frames[1:2], cfg, RELLIS, model, log=lambda _: None)
    ws = _workspace(demo, tmp_path, prelabel_model=tmp_path / "missing.pt")
    assert ws.prelabeler() is None  # not trained yet: zero-shot proposals
    ws = _workspace(demo, tmp_path, prelabel_model=model)
    first = ws.prelabeler()
    assert first is not None and ws.prelabeler() is first  # loaded once while the file stays
    done = ws.prelabel(1)
    assert done.source == "model model.pt" and done.to_name == []
    s = ws.session(1)
    guess = first.predict(s.prepared)
    assert ((s.labels != 0) == (guess != 0)).all()  # frame 1 had no labels: the model's points, all of them
    (tmp_path / "nobody").mkdir()  # not the workspace's folder: it holds the pre-labels just saved
    batch = Labeler(str(demo), str(tmp_path / "auto"), AutolabelConfig(model=str(model)),  # SAM on: not with a model
                    labels_dir=str(tmp_path / "nobody")).keyframe(1)
    np.testing.assert_array_equal(s.labels, batch.labels)  # one rule: the app's button = batch with a model
    stat = model.stat()
    os.utime(model, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))  # background training wrote it
    assert ws.prelabeler() is not first
    ws.close()


def test_propagate_next_carries_labels_as_one_undoable_edit_the_way_batch_does(demo, tmp_path):
    ws = _workspace(demo, tmp_path)
    truth0, truth1 = _truth(demo, 0), _truth(demo, 1)
    ws.session(0).set_labels(truth0)
    target = ws.session(1)
    with pytest.raises(AnnotatorError, match="no labels to propagate yet"):
        ws.propagate_next(1)
    vehicle = semantic_of(truth1) == VEHICLE
    target.assign(vehicle, semantic=PERSON)  # labelled before: propagation leaves it alone
    before = target.labels_copy()
    done = ws.propagate_next(0, author="tab-1")
    assert done.edit.description == f"propagated from {ws.name(0)}" and done.edit.author == "tab-1"
    # the carried labels are the batch runner's (keyframe_points + propagate_scan), written as pre-labels
    scan0, scan1 = ws.session(0).scan, target.scan
    pose0, pose1 = ws.dataset.pose(0), ws.dataset.pose(1)
    by_hand, _ = propagate([(to_world(scan0.points[scan0.valid & (semantic_of(truth0) != 0)], pose0),
                             truth0[scan0.valid & (semantic_of(truth0) != 0)])],
                           to_world(scan1.points[scan1.valid], pose1), np.linalg.norm(scan1.points[scan1.valid], axis=1))
    np.testing.assert_array_equal(done.carried[scan1.valid], by_hand)
    assert not done.carried[~scan1.valid].any()
    got = target.labels
    assert (got[vehicle] == before[vehicle]).all()
    labelled = (semantic_of(truth1) != 0) & ~vehicle
    reached = labelled & (semantic_of(got) != 0)
    assert reached.sum() / labelled.sum() > 0.9 and (semantic_of(got[reached]) == semantic_of(truth1[reached])).mean() > 0.97
    target.undo()
    np.testing.assert_array_equal(target.labels, before)
    with pytest.raises(AnnotatorError, match="last scan of its sequence"):
        ws.propagate_next(len(ws) - 1)
    ws.close()


def test_propagate_next_needs_poses(tmp_path):
    ws = Workspace(_scans(tmp_path / "scans", n=2), labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    ws.session(0).assign(np.ones(len(ws.session(0).scan), bool), semantic=3)
    with pytest.raises(AnnotatorError, match="no poses.txt"):
        ws.propagate_next(0)
    ws.close()


def test_keyframe_points_and_propagate_scan_are_propagate_on_a_scans_returns():
    rng = np.random.default_rng(0)
    points = rng.uniform(-20, 20, (500, 3)).astype(np.float32)
    valid = rng.random(500) > 0.2
    labels = np.where(rng.random(500) > 0.5, (2 << 16) | 8, 0).astype(np.uint32)
    pose = np.eye(4)
    pose[:3, 3] = (5.0, -2.0, 0.5)
    key_points, key_labels = keyframe_points(points, valid, labels, pose)
    keep = valid & (labels != 0)
    np.testing.assert_allclose(key_points, points[keep].astype(np.float64) + pose[:3, 3], atol=1e-5)
    np.testing.assert_array_equal(key_labels, labels[keep])
    carried, confidence = propagate_scan([(key_points, key_labels)], points, valid, pose)
    assert carried.shape == confidence.shape == (500,) and confidence.dtype == np.float32
    np.testing.assert_array_equal(carried[keep], labels[keep])  # each labelled return finds itself
    assert not carried[~valid].any() and not confidence[~valid].any()


def test_carried_objects_offer_each_thing_with_its_class_and_instance(demo, tmp_path):
    ws = _workspace(demo, tmp_path)
    truth0 = _truth(demo, 0)
    ws.session(0).set_labels(truth0)
    done = ws.propagate_next(0)
    offers = ws.carried_objects(1, done.carried)
    things = {(int(v & 0xFFFF), int(v >> 16)) for v in np.unique(done.carried)
              if v >> 16 and not RELLIS.is_stuff(int(v & 0xFFFF))}
    assert things and {(o.semantic, o.instance) for o in offers} == things
    labels = ws.session(1).labels
    for idx, semantic, instance in offers:  # no SAM here: each thing's carried points, still carried
        np.testing.assert_array_equal(idx, np.flatnonzero(labels == ((instance << 16) | semantic)))
    ws.close()
