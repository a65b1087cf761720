"""Stray labels at class edges (``annotator.strays``, ``Session.strays`` / ``accept_strays``)."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.core.labels import instance_of, pack_labels, semantic_of
from annotator.core.scan import Scan
from annotator.core.sensors import load_profile
from annotator.io import load_scan
from annotator.prepared import PreparedScan
from annotator.session import Session
from annotator.strays import StrayConfig, find_strays

GRASS, CONCRETE = 3, 23


def _ground(step: float = 0.1, half: float = 10.0) -> np.ndarray:
    """(N, 3) a flat grid of points ``step`` apart, x and y in [-half, half)."""
    g = np.arange(-half, half, step)
    x, y = np.meshgrid(g, g, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def _scene():
    """Grass left of x = 0, concrete right of it (instance 7); as a mask's leaks would leave them, a
    concrete sliver 0.15 m wide and 5 m long in the grass, and a concrete island of 0.15 m round
    (-5, -5) (the grid is 0.1 m: each is a point or two across, as a mask errs by pixels). Also a
    concrete patch 2 m square of its own at (-6, 5), labelled right, and concrete 0.3 m into the
    grass all along y in [-8, -6) (the edge of the concrete's own surface, drawn too far)."""
    pts = _ground()
    x, y = pts[:, 0], pts[:, 1]
    truth = np.where(x < 0, GRASS, CONCRETE)
    patch = (np.abs(x + 6) < 1) & (np.abs(y - 5) < 1)
    truth[patch] = CONCRETE
    labels = np.where(truth == CONCRETE, pack_labels(CONCRETE, 7), pack_labels(GRASS, 0)).astype(np.uint32)
    sliver = (x >= -2.15) & (x < -2.0) & (y >= 0) & (y < 5)
    island = np.hypot(x + 5, y + 5) < 0.15
    too_far = (x < 0) & (x >= -0.3) & (y >= -8) & (y < -6)
    labels[sliver | island | too_far] = pack_labels(CONCRETE, 7)
    return pts, truth, labels, sliver | island, patch | too_far


def test_slivers_and_islands_take_the_class_round_them():
    pts, truth, labels, wrong, own = _scene()
    strays = find_strays(pts, np.ones(len(pts), bool), labels)
    fixed = np.zeros(len(pts), bool)
    fixed[strays.indices] = True
    assert fixed[wrong].mean() > 0.9, fixed[wrong].mean()  # the sliver and the island go back to grass
    assert (semantic_of(strays.after) == truth[strays.indices]).mean() > 0.95
    assert (strays.before == labels[strays.indices]).all()
    assert not fixed[own].any()  # a surface of its own class keeps its label, its edge too (even drawn too far)
    assert not fixed[(pts[:, 0] >= 0)].any()  # the concrete's edge at x = 0
    assert strays.by_class() == {GRASS: len(strays)}
    assert (instance_of(strays.after) == 0).all()  # the label of the nearest grass: its instance too


def test_strays_take_the_instance_of_the_surface_round_them():
    pts, _, labels, _, _ = _scene()
    grass_in_concrete = np.hypot(pts[:, 0] - 5, pts[:, 1] + 5) < 0.15
    labels = labels.copy()
    labels[grass_in_concrete] = pack_labels(GRASS, 0)
    strays = find_strays(pts, np.ones(len(pts), bool), labels)
    taken = np.isin(strays.indices, np.flatnonzero(grass_in_concrete))
    assert taken.sum() == grass_in_concrete.sum()
    assert (strays.after[taken] == pack_labels(CONCRETE, 7)).all()


def test_no_strays_without_two_classes_or_away_from_other_classes():
    pts, _, labels, _, _ = _scene()
    valid = np.ones(len(pts), bool)
    one_class = np.where(labels != 0, pack_labels(GRASS, 0), 0).astype(np.uint32)
    assert len(find_strays(pts, valid, one_class)) == 0
    assert len(find_strays(pts, valid, np.zeros(len(pts), np.uint32))) == 0
    # a small cluster of concrete 30 m away from everything: no core of any class round it
    far = np.concatenate([pts, _ground(0.1, 0.3) + [40.0, 0.0, 0.0]])
    lab = np.concatenate([labels, np.full(len(far) - len(pts), pack_labels(CONCRETE, 7), np.uint32)])
    assert not (find_strays(far, np.ones(len(far), bool), lab).indices >= len(pts)).any()
    # invalid points are not strays: with the sliver and the island invalid, none are left
    wrong = _scene()[3]
    assert len(find_strays(pts, ~wrong, labels)) == 0


def test_the_band_and_the_reach_are_the_configs():
    pts, _, labels, _, _ = _scene()
    valid = np.ones(len(pts), bool)
    narrow = find_strays(pts, valid, labels, StrayConfig(band_m=0.05))  # under the point spacing: no edges
    assert len(narrow) == 0
    assert len(find_strays(pts, valid, labels, StrayConfig(reach_m=0.05))) == 0  # no core point that near: none
    assert len(find_strays(pts, valid, labels)) > 0


def _session(tmp_path) -> tuple[Session, np.ndarray, np.ndarray]:
    pts, truth, labels, wrong, _ = _scene()
    pts = pts + [0.0, 0.0, -1.7]  # the ground under a sensor
    scan = Scan(points=pts.astype(np.float32), intensity=np.ones(len(pts), np.float32), valid=np.ones(len(pts), bool),
                sensor=load_profile("hdl-64e"), format="npy")
    s = Session(PreparedScan(scan), label_path=tmp_path / "s.label", segmenter=object())
    for cls, inst in ((GRASS, 0), (CONCRETE, 7)):
        s.assign(semantic_of(labels) == cls, cls, inst)
    return s, truth, wrong


def test_accepting_strays_is_one_undoable_edit_that_keeps_labels_made_since(tmp_path):
    s, truth, wrong = _session(tmp_path)
    before = s.labels_copy()
    strays = s.strays()
    assert s.strays() is strays  # the same labels: the same strays
    assert len(strays) and (s.labels_copy() == before).all()  # finding them changes nothing
    later = strays.indices[:10]
    s.assign(later, CONCRETE, 9)  # labelled since the strays were found
    edit = s.accept_strays(strays)
    after = s.labels_copy()
    assert edit.size == len(strays) - 10
    assert (after[later] == pack_labels(CONCRETE, 9)).all()
    assert (semantic_of(after[strays.indices[10:]]) == GRASS).all()
    assert s.strays() is not strays  # new labels: found anew
    s.undo()
    assert (s.labels_copy()[strays.indices[10:]] == before[strays.indices[10:]]).all()
    assert (semantic_of(s.labels_copy()[wrong]) == CONCRETE).mean() > 0.9


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from annotator.cli import main

    out = tmp_path_factory.mktemp("demo")
    assert main(["demo-data", str(out), "--frames", "1"]) == 0
    scan = load_scan(out / "sequences" / "00" / "velodyne" / "000000.bin")
    return scan.points, scan.valid, semantic_of(scan.labels).astype(np.uint32)


def test_islands_a_mask_left_on_a_demo_scan_are_put_right(demo):
    """On the demo's scene, labelled right but for 15 islands of 9 points in another class (each the
    class of a point 3-6 m away, as a mask's leak would leave; within 20 m of the sensor, where 9
    points span less than ``band_m``), the strays put most of the islands right, and change few
    other points than those they would change on the truth itself (the scene's own small
    fragments: a preview shows them before an accept)."""
    points, valid, truth = demo
    rng = np.random.default_rng(0)
    labels = np.where(valid, truth, 0).astype(np.uint32)
    wrong = np.zeros(len(labels), bool)
    islands = 0
    near = np.linalg.norm(points[:, :3], axis=1) < 20
    for seed in rng.choice(np.flatnonzero(valid & (truth != 0) & near), 300, replace=False):
        d = np.linalg.norm(points[:, :3] - points[seed, :3], axis=1)
        other = np.flatnonzero(valid & (d > 3) & (d < 6) & (truth != truth[seed]) & (truth != 0))
        if not len(other) or (wrong & (d < 6)).any():  # no other class near, or too near another island
            continue
        island = np.argsort(np.where(valid & (truth == truth[seed]), d, np.inf))[:9]
        labels[island] = truth[other[0]]
        wrong[island] = True
        islands += 1
        if islands == 15:
            break
    assert islands == 15
    strays = find_strays(points, valid, labels)
    after = labels.copy()
    after[strays.indices] = strays.after
    fixed = int((wrong & (after == truth)).sum())
    broken = int((~wrong & valid & (labels == truth) & (after != truth)).sum())
    on_truth = len(find_strays(points, valid, np.where(valid, truth, 0).astype(np.uint32)))
    assert fixed > 0.8 * wrong.sum(), (fixed, int(wrong.sum()))
    assert broken < on_truth + 0.1 * fixed, (broken, on_truth, fixed)
