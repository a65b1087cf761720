"""The app's event-to-core mapping, fast: fake viser tabs (no browser), the real SAM model.

What a tab's clicks, hotkeys and buttons do to the workspace's sessions, what the tab is told,
and that serving computes each scan's calibration and pseudo-RGB image once.
"""

from __future__ import annotations

import numpy as np
import pytest

from _fake_viser import connect
from annotator.core.labels import instance_of, read_labels, semantic_of

PERSON, VEHICLE, GRASS = 17, 8, 3


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("demo")
    generate_demo(root / "data", DemoConfig(frames=2, seed=0))
    return root


@pytest.fixture
def app(demo, sam_model, tmp_path):
    from annotator.app import AnnotationApp

    app = AnnotationApp(demo / "data", labels_dir=tmp_path / "labels")
    yield app
    app.stop()


def _truth(demo):
    return read_labels(demo / "data" / "sequences" / "00" / "labels" / "000000.label")


def _inside(ui, member):
    """A point of the object near its middle that owns its pixel."""
    s = ui.session
    idx = np.flatnonzero(member & s.projection.is_owner)
    centre = np.median(s.scan.points[idx], axis=0)
    return int(idx[np.argmin(np.linalg.norm(s.scan.points[idx] - centre, axis=1))])


def _status(ui) -> dict:
    return ui.status()


def test_serving_computes_calibration_and_image_once_per_scan(app, demo):
    client, ui = connect(app)
    gt = _truth(demo)
    vehicle = (gt & 0xFFFF) == VEHICLE
    ui.add_prompt(_inside(ui, vehicle))
    for _ in range(5):
        client.press("C")  # every colour mode, reflectivity included, then labels again
    client.press("pagedown")
    ui.add_prompt(int(np.flatnonzero(ui.session.projection.is_owner)[500]))
    client.press("pageup")
    client.press("enter")
    for k in range(2):
        app.workspace.prepare(k)  # the background work of both scans, done
        prepared = app.workspace.session(k).prepared
        assert prepared.computed["calibration"] == 1, prepared.computed
        assert prepared.computed["pseudo_rgb:rin"] == 1, prepared.computed
        assert prepared.computed["projection"] == 1, prepared.computed
    # the range image shown is the very array SAM encodes
    s = app.workspace.session(0)
    assert ui._image_rgb is s.prepared.pseudo_rgb("rin")
    assert ui._image_rgb is app.workspace.segmenter.windows(s.prepared, "rin").image


def test_hotkeys_drive_the_session_and_the_disk(app, demo, tmp_path):
    client, ui = connect(app)
    gt = _truth(demo)
    inst = instance_of(gt)
    sem = semantic_of(gt)
    person = inst == max(np.unique(inst[sem == PERSON]), key=lambda k: int((inst == k).sum()))
    ui.add_prompt(_inside(ui, person))
    assert ui.mask is not None and ui.mask[_inside(ui, person)]
    shown = ui.mask.copy()
    ui._gui_class.value = f"{PERSON} person"
    client.press("enter")
    label_file = tmp_path / "labels" / "00" / "000000.label"
    on_disk = read_labels(label_file)
    assert np.array_equal(semantic_of(on_disk) == PERSON, shown), "what was shown is what was saved"
    assert set(np.unique(instance_of(on_disk)[shown])) == {1}, "a thing gets an instance"
    assert ui.mask is None and ui.prompt.clicks == []
    client.press("Z")
    assert not read_labels(label_file).any() and "undid" in ui.message
    client.press("Y")
    assert np.array_equal(read_labels(label_file), on_disk)
    # a stuff class (from the ontology file) is accepted with instance 0
    grass = sem == GRASS
    ui.add_prompt(_inside(ui, grass))
    ui._gui_class.value = f"{GRASS} grass"
    client.press("enter")
    saved = read_labels(label_file)
    assert (semantic_of(saved) == GRASS).any()
    assert not instance_of(saved)[semantic_of(saved) == GRASS].any()


def test_errors_reach_the_status_line(app):
    client, ui = connect(app)
    client.press("enter")
    assert "nothing to accept" in ui.message
    no_return = np.flatnonzero(~ui.session.scan.valid)
    if no_return.size:
        ui.add_prompt(int(no_return[0]))
        assert ui.message.startswith("error:") and "no-returns" in ui.message
        assert ui.prompt.clicks == []


def test_two_tabs_refine_on_one_scan_without_cross_talk(app, demo):
    gt = _truth(demo)
    sem, inst = semantic_of(gt), instance_of(gt)
    vehicle = inst == int(np.unique(inst[sem == VEHICLE])[0])
    person = inst == max(np.unique(inst[sem == PERSON]), key=lambda k: int((inst == k).sum()))
    _, a = connect(app)
    _, b = connect(app)
    v, p = _inside(a, vehicle), _inside(a, person)
    ground = np.flatnonzero((sem == GRASS) & a.session.projection.is_owner)
    near = int(ground[np.argmin(np.linalg.norm(a.session.scan.points[ground] - a.session.scan.points[v], axis=1))])
    a.add_prompt(v)
    b.add_prompt(p)  # another person's click on the same scan, between a's two clicks
    a.add_prompt(near, negative=True)
    # a solo handle with a's clicks gives a's mask: b's click did not leak into a's refinement
    solo = app.workspace.session(0).prompt()
    solo.click(v)
    expected = solo.click(near, positive=False)
    assert np.array_equal(a.mask, expected)
    assert a.prompt.clicks == [(v, True), (near, False)] and b.prompt.clicks == [(p, True)]
    assert b.mask[p] and not b.mask[v]


def test_m_cycles_the_candidates_of_the_last_click(app, demo):
    client, ui = connect(app)
    vehicle = (_truth(demo) & 0xFFFF) == VEHICLE
    ui.add_prompt(_inside(ui, vehicle))
    labels = [c.label for c in ui.prompt.candidates]
    assert len(labels) > 1 and "candidate 1/" in ui.message
    first = ui.mask.copy()
    client.press("M")
    assert ui.prompt.shown == 1 and f"candidate 2/{len(labels)}: {labels[1]}" in ui.message
    assert np.array_equal(ui.mask, ui.session.to_points(ui.prompt.candidates[1].mask))
    for _ in range(len(labels) - 1):
        client.press("M")
    assert ui.prompt.shown == 0 and np.array_equal(ui.mask, first)


def test_prelabel_button_fills_only_unlabelled_points_and_p_walks_the_proposals(app, demo):
    client, ui = connect(app)
    gt = _truth(demo)
    person = (gt & 0xFFFF) == PERSON
    s = ui.session
    s.assign(person, semantic=PERSON, author=ui.author)  # accepted before pre-labelling
    accepted = s.labels.copy()
    ui.prelabel_scan(wait=True)
    st = ui.status()
    assert "pre-labelled" in st["message"] and "press P" in st["message"], st["message"]
    assert len(ui.proposals) >= 3  # RELLIS has several ground classes: even the ground waits to be named
    changed = s.labels != accepted
    assert not (changed & (accepted != 0)).any(), "accepted labels are never overwritten"
    named = 0
    for cls in (GRASS, VEHICLE):
        client.press("P")
        assert ui.mask is not None and ui.mask.any()
        assert not (semantic_of(s.labels[ui.mask]) != 0).any(), "a proposal only holds unnamed points"
        ui._gui_class.value = next(n for n in ui._gui_class.options if n.startswith(f"{cls} "))
        client.press("enter")
        named += 1
    assert (semantic_of(s.labels) == GRASS).sum() > 1000
    assert ((s.labels != 0) >= (accepted != 0)).all() and (s.labels[accepted != 0] == accepted[accepted != 0]).all()
    for _ in range(named + (1 if changed.any() else 0)):
        client.press("Z")
    np.testing.assert_array_equal(s.labels, accepted)



def test_propagate_to_next_carries_labels_as_one_undoable_edit(app, demo):
    client, ui = connect(app)
    truth0 = _truth(demo)
    ui.session.set_labels(truth0, author=ui.author)
    ui.propagate_next()
    assert ui.frame == 1 and ui.status()["message"].startswith("propagated"), ui.status()["message"]
    truth1 = read_labels(demo / "data" / "sequences" / "00" / "labels" / "000001.label")
    got = semantic_of(ui.session.labels)
    labelled = semantic_of(truth1) != 0
    carried = labelled & (got != 0)
    assert carried.sum() / labelled.sum() > 0.9 and (got[carried] == semantic_of(truth1)[carried]).mean() > 0.97
    client.press("Z")
    assert not ui.session.labels.any()
    ui.propagate_next()
    assert "last scan" in ui.status()["message"]


def test_propagated_objects_come_back_as_sam_prompts_with_their_class_and_instance(app, demo):
    client, ui = connect(app)
    truth0 = _truth(demo)
    ui.session.set_labels(truth0, author=ui.author)
    ui.propagate_next()
    import time

    t0 = time.time()
    while "to confirm" not in ui.status()["message"] and time.time() - t0 < 180:  # SAM encodes the new scan
        time.sleep(0.2)
    assert "carried objects to confirm" in ui.status()["message"], ui.status()["message"]
    things = {(int(v & 0xFFFF), int(v >> 16)) for v in np.unique(truth0) if v >> 16 and not app.ontology.is_stuff(int(v & 0xFFFF))}
    offered = {(sem, inst) for _, sem, inst in ui.proposals}
    assert offered and offered <= things
    client.press("P")
    sem, inst = int(ui._gui_class.value.split(" ", 1)[0]), ui.instance
    assert (sem, inst) in things and ui.mask.any()
    client.press("enter")
    got = ui.session.labels[ui.session.labels >> 16 == inst]
    assert (got & 0xFFFF == sem).all()
    truth1 = read_labels(demo / "data" / "sequences" / "00" / "labels" / "000001.label")
    member = truth1 == ((inst << 16) | sem)
    mine = ui.session.labels == ((inst << 16) | sem)
    if member.any():  # SAM's mask grows the carried object towards the whole object in the new scan
        assert (mine & member).sum() / max(1, (mine | member).sum()) > 0.5
