"""Session core without SAM: editing, undo/redo, saving; back-projection on constructed scenes."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.backprojection import backproject, largest_components
from annotator.core.errors import AnnotatorError
from annotator.core import Scan
from annotator.core.labels import instance_of, read_labels, semantic_of
from annotator.core.projection import project
from annotator.core.sensors import load_profile
from annotator.session import Session


def _scan_file(tmp_path, points):
    data = np.zeros((len(points), 4), np.float32)
    data[:, :3] = points
    path = tmp_path / "scan.bin"
    data.tofile(path)
    return path


@pytest.fixture
def session(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (500, 3)).astype(np.float32)
    pts[:, 2] = rng.uniform(-2, 1, 500)
    return Session.open(_scan_file(tmp_path, pts))


def test_assign_undo_redo_save_round_trip(session, tmp_path):
    a = np.zeros(500, bool)
    a[:100] = True
    e1 = session.assign(a, semantic=17)  # next free instance: 1
    e2 = session.assign(np.arange(50, 150), semantic=4, instance=0)
    assert e1.size == 100 and e2.size == 100
    assert semantic_of(session.labels[:50]).tolist() == [17] * 50
    assert set(instance_of(session.labels[:50])) == {1}
    assert semantic_of(session.labels[50:150]).tolist() == [4] * 100
    assert session.next_instance() == 2
    session.undo()
    assert semantic_of(session.labels[50:100]).tolist() == [17] * 50 and not session.labels[100:150].any()
    session.redo()
    after = session.labels.copy()
    path = session.save()
    assert path == tmp_path / "scan.label" and not session.dirty
    np.testing.assert_array_equal(read_labels(path, 500), after)
    reopened = Session.open(tmp_path / "scan.bin")
    np.testing.assert_array_equal(reopened.labels, after)
    # redo stack clears on a new edit; undo everything returns to zeros
    session.undo()
    session.erase(np.arange(10))
    assert session.redo() is None
    while session.undo():
        pass
    assert not session.labels.any()


def test_protect_keeps_accepted_labels(session):
    session.assign(np.arange(20), semantic=3, instance=0)
    edit = session.assign(np.arange(40), semantic=19, protect=True)
    assert edit.size == 20
    assert semantic_of(session.labels[:20]).tolist() == [3] * 20


def test_bad_edits(session):
    with pytest.raises(AnnotatorError):
        session.assign(np.zeros(3, bool), semantic=1)
    with pytest.raises(AnnotatorError):
        session.assign([10_000], semantic=1)
    with pytest.raises(AnnotatorError, match="outside 0..65535"):
        session.assign([1], semantic=70_000)


def _organised_scene():
    """A 64x2048 organised-like scan built by hand: a box 'object' at 5 m in front of a wall at 15 m."""
    prof = load_profile("hdl-64e")
    pts = []
    obj = []
    for elev in np.radians(np.linspace(-4, 2, 24)):
        for az in np.radians(np.linspace(-10, 10, 115)):
            d = np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
            on_object = abs(np.degrees(az)) < 3 and np.degrees(elev) < 0
            pts.append(d * (5.0 if on_object else 15.0))
            obj.append(on_object)
    pts = np.array(pts, np.float32)
    return Scan(points=pts, intensity=np.ones(len(pts), np.float32), valid=np.ones(len(pts), bool),
                sensor=prof, format="npy"), np.array(obj)


def test_backprojection_keeps_background_behind_object_out():
    scan, obj = _organised_scene()
    # Background points hidden exactly behind object pixels (another return through the same pixel)
    hidden_bg = scan.points[obj] * 3.0  # 15 m, same rays
    hidden_obj = scan.points[obj] * 1.02  # object's own back surface, 10 cm behind
    pts = np.concatenate([scan.points, hidden_bg, hidden_obj]).astype(np.float32)
    full = Scan(points=pts, intensity=np.ones(len(pts), np.float32), valid=np.ones(len(pts), bool),
                sensor=scan.sensor, format="npy")
    proj = project(full, columns=2048)
    n0, nh = len(scan.points), int(obj.sum())
    # the 2D mask: every pixel owned by an object point
    mask2d = np.zeros(proj.shape, bool)
    owners = proj.owner[proj.filled]
    mask2d[proj.filled] = (owners < n0) & obj[np.minimum(owners, n0 - 1)] | (owners >= n0 + nh)
    got = backproject(mask2d, proj, full.range)
    truth = np.concatenate([obj, np.zeros(nh, bool), np.ones(nh, bool)])
    assert got[n0 + nh:].all(), "hidden points of the object itself must be labelled"
    assert not got[n0:n0 + nh].any(), "background behind the object must stay out"
    assert (got == truth).mean() > 0.99


def test_components_drop_a_leak_onto_the_wall():
    scan, obj = _organised_scene()
    proj = project(scan, columns=2048)
    leak = obj.copy()
    wall = np.flatnonzero(~obj)
    leak[wall[:200]] = True  # the 2D mask spilled onto part of the wall
    seed = np.flatnonzero(obj)[:1]
    kept = largest_components(leak, proj, seed)
    assert kept[obj].mean() > 0.95 and kept[~obj].mean() < 0.01


def test_prelabels_never_overwrite_labels_accepted_meanwhile(session):
    session.assign(np.arange(10), semantic=3, instance=0)
    edit = session.prelabel(np.full(len(session.labels), 9, np.uint32))
    assert edit.size == len(session.labels) - 10
    assert (session.labels[:10] == 3).all() and (session.labels[10:] == 9).all()
    session.undo()
    assert (session.labels[:10] == 3).all() and not session.labels[10:].any()
    with pytest.raises(AnnotatorError):
        session.prelabel(np.zeros(3, np.uint32))


def test_history_is_bounded_in_bytes_not_only_in_edits(session):
    session.history.max_bytes = 3 * 16 * 300  # three edits of 300 points (int64 index + 2 x uint32)
    for k in range(6):
        session.assign(np.arange(300), semantic=3 + k, instance=0)
    assert len(session.history.done) == 3 and session.history.nbytes <= session.history.max_bytes
    while session.undo() is not None:
        pass
    assert (semantic_of(session.labels[:300]) == 5).all(), "the three newest edits undo; older ones dropped off"
    session.history.max_bytes = 10
    session.assign(np.arange(400), semantic=20, instance=0)
    assert len(session.history.done) == 1, "the newest edit always stays undoable"


def test_objects_side_by_side_in_one_mask_get_an_instance_each(session):
    from annotator.instances import split_apart

    rng = np.random.default_rng(0)
    a = rng.normal([10.0, 0.0, 0.5], 0.3, (200, 3))  # two 'cars' 2 m apart, and a few stray points near one
    b = rng.normal([10.0, 3.0, 0.5], 0.3, (120, 3))
    stray = rng.normal([10.0, 1.3, 0.5], 0.05, (5, 3))
    part = split_apart(np.vstack([a, b, stray]))
    assert set(part[:200]) == {0} and set(part[200:320]) == {1}, "the larger part first, each its own"
    assert set(part[320:]) == {0}, "stray points join the nearest large part"
    assert not split_apart(a).any(), "one object: one part"
    s = session
    idx = np.flatnonzero(s.scan.valid)[:400]
    edit = s.assign_instances(idx, 8, description="two objects")
    assert s.revision == 1 and len(s.history.done) == 1 and set(np.unique(instance_of(s.labels[edit.indices]))) <= {1, 2}
    s.undo()
    assert not s.labels.any()


def test_two_parked_kitti_cars_in_one_mask_become_two_instances(kitti_bin, tmp_path):
    objects = kitti_bin.with_name("004139_objects.label")
    truth = read_labels(objects)
    s = Session.open(kitti_bin, labels=tmp_path / "k.label")
    cars = (instance_of(truth) == 6) | (instance_of(truth) == 7)  # 76 and 136 points, 1.07 m apart
    edit = s.assign_instances(cars, 10)
    got = instance_of(s.labels)
    assert edit.size == int(cars.sum())
    for k in (6, 7):
        ids = np.unique(got[instance_of(truth) == k])
        assert len(ids) == 1, (k, ids)
    assert got[instance_of(truth) == 6][0] != got[instance_of(truth) == 7][0]


@pytest.mark.slow
def test_rellis_concrete_and_tree_masks_do_not_end_at_a_sam_window_edge(rellis_bin, tmp_path, sam_model):
    """A click deep inside RELLIS 000104's concrete and its tree line: where the class goes on past
    an edge of the window the click was decoded in, the mask goes on too."""
    truth = semantic_of(read_labels(rellis_bin.with_suffix(".label")))
    s = Session.open(rellis_bin, labels=tmp_path / "r.label")
    proj = s.projection
    views = s.segmenter.windows(s.prepared, s.preset).views
    edges = sorted({v.x0 for v in views if v.x0} | {v.x0 + v.width for v in views if v.x0 + v.width < proj.shape[1]})
    cut = []
    for cls in (23, 4):  # concrete, tree
        member = (truth == cls) & proj.is_owner
        cols = proj.pixel_col[member]
        for q in (0.2, 0.5, 0.8):
            point = int(np.flatnonzero(member)[np.argsort(cols)[int(q * (len(cols) - 1))]])
            mask = s.prompt().click(point) & proj.is_owner
            got = np.unique(proj.pixel_col[mask])
            for e in edges:
                for inside, outside in ((e - 1, e), (e, e - 1)):
                    goes_on = int((member & (proj.pixel_col == outside)).sum())
                    if (got == inside).any() and not (got == outside).any() and goes_on > 3:
                        cut.append((cls, int(proj.pixel_col[point]), e, goes_on))
    assert not cut, f"masks end at SAM window edges (class, clicked column, edge, class pixels just past it): {cut}"
