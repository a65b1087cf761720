"""The app's event-to-core mapping, fast: fake viser tabs (no browser), the real SAM model.

What a tab's clicks, hotkeys and buttons do to the workspace's sessions, what the tab is told,
and that serving computes each scan's calibration and pseudo-RGB image once.
"""

from __future__ import annotations

from types import SimpleNamespace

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


def test_every_packaged_class_colour_reads_apart_from_the_others_the_greys_and_the_mask():
    from annotator.app import _colors as colors
    from annotator.core.ontology import available_ontologies, load_ontology

    names = available_ontologies()
    assert {"rellis", "semantic-kitti"} <= set(names), names
    for name in names:
        onto = load_ontology(name)
        ids = [k for k in onto.labels if k != 0]
        lab = colors.lab(onto.colors(ids))
        pair = np.linalg.norm(lab[:, None] - lab[None], axis=2) + np.eye(len(ids)) * 1e9
        i, j = np.unravel_index(np.argmin(pair), pair.shape)
        assert pair.min() >= colors.CLASS_DISTANCE - 1e-6, (name, ids[i], ids[j], pair.min())
        chroma = np.hypot(lab[:, 1], lab[:, 2])  # the delta E to the nearest grey
        assert chroma.min() >= colors.GREY_DISTANCE - 1e-6, (name, ids[int(np.argmin(chroma))], chroma.min())
        to_mask = np.linalg.norm(lab - colors.lab(colors.MASK_RGB), axis=1)
        to_grey = np.linalg.norm(lab - colors.lab(colors.UNLABELLED_RGB), axis=1)
        to_canvas = np.linalg.norm(lab - colors.lab(colors.BACKGROUND_RGB), axis=1)
        assert to_mask.min() >= colors.MASK_DISTANCE, (name, ids[int(np.argmin(to_mask))], to_mask.min())
        assert to_grey.min() >= colors.UNLABELLED_DISTANCE, (name, ids[int(np.argmin(to_grey))], to_grey.min())
        assert to_canvas.min() >= colors.GREY_DISTANCE, (name, ids[int(np.argmin(to_canvas))], to_canvas.min())
    for other in (colors.UNLABELLED_RGB, colors.BACKGROUND_RGB):  # the grey and viser's dark canvas
        assert np.linalg.norm(colors.lab(colors.MASK_RGB) - colors.lab(other)) >= colors.MASK_DISTANCE
    assert np.linalg.norm(colors.lab(colors.UNLABELLED_RGB) - colors.lab(colors.BACKGROUND_RGB)) >= 40, \
        "unlabelled points are plain to see on the canvas"
    # the Lab conversion itself: white, black and a pure red at their textbook values
    np.testing.assert_allclose(colors.lab([[255, 255, 255], [0, 0, 0], [255, 0, 0]]),
                               [[100, 0, 0], [0, 0, 0], [53.24, 80.09, 67.20]], atol=0.3)


def test_scalar_modes_keep_labels_and_show_a_legend(app, demo):
    from annotator.app import _colors as colors

    client, ui = connect(app)
    s = ui.session
    grass = np.flatnonzero((semantic_of(_truth(demo)) == GRASS) & s.scan.valid)[:300]
    s.assign(np.isin(np.arange(len(s.scan)), grass), GRASS, author=ui.author)
    for mode in ("reflectivity", "intensity", "range", "height"):
        ui._set_mode(mode)
        shown = ui.point_colors()
        assert (shown[grass] == app.ontology.colors([GRASS])[0]).all(), mode
        other = s.scan.valid & (s.labels == 0)
        assert np.array_equal(shown[other], colors.scalar_colors(s.prepared, mode)[other]), mode
        legend = ui._gui_legend.content
        lo, hi, unit = colors.scalar_legend(s.prepared, mode)
        values = s.prepared.values(colors.MODE_CHANNELS[mode])[s.scan.valid]
        assert f'data-mode="{mode}"' in legend and unit in legend and lo < hi
        assert np.mean(values < lo) < 0.05 and np.mean(values > hi) < 0.05, mode
    ui._gui_overlay.value = False
    ui.refresh_colors(image=False)
    assert np.array_equal(ui.point_colors()[grass], colors.scalar_colors(s.prepared, "height")[grass])
    ui._set_mode("labels")
    assert ui._gui_legend.content == ""
    assert (ui.point_colors()[s.scan.valid & (s.labels == 0)] == colors.UNLABELLED_RGB).all()


def test_unlabelled_points_are_drawn_smaller_and_move_cloud_when_labelled(app, demo):
    """No class looks like unlabelled points: they are pale and smaller (a cloud of their own)."""
    client, ui = connect(app)
    s = ui.session
    labelled, unlabelled = client.scene.nodes["/scan"], client.scene.nodes["/scan_unlabelled"]
    assert unlabelled.point_size < labelled.point_size
    assert len(unlabelled.points) == int(s.scan.valid.sum()) and not labelled.visible
    grass = (semantic_of(_truth(demo)) == GRASS) & s.scan.valid
    s.assign(grass, GRASS, author=ui.author)
    ui.labels_changed()
    labelled, unlabelled = client.scene.nodes["/scan"], client.scene.nodes["/scan_unlabelled"]
    assert len(labelled.points) == int(grass.sum()) and labelled.visible
    assert len(unlabelled.points) == int((s.scan.valid & ~grass).sum())
    assert (ui.point_colors()[grass] == app.ontology.colors([GRASS])[0]).all()
    ui.undo()
    assert len(client.scene.nodes["/scan_unlabelled"].points) == int(s.scan.valid.sum())


def test_reflectivity_legend_says_unscaled_unless_the_profile_has_a_scale(demo):
    """The packaged os1-64 has no reflectivity_scale: its values are I R^2 / cos / eta (~1e5), not unitless."""
    from annotator.app import _colors as colors
    from annotator.io import open_dataset
    from annotator.prepared import PreparedScan

    scan = open_dataset(demo / "data").load(0)
    raw = PreparedScan(scan)
    lo, hi, unit = colors.scalar_legend(raw, "reflectivity")
    assert raw.profile.reflectivity_scale is None and hi > 1e3
    assert unit.startswith("unscaled") and "os1-64" in unit and "calibrated" not in unit
    assert "unscaled" in colors.legend_html(raw, "reflectivity")
    scaled = PreparedScan(scan, raw.profile.replace(reflectivity_scale=(lo, hi)))
    lo_s, hi_s, unit_s = colors.scalar_legend(scaled, "reflectivity")
    assert unit_s == "calibrated, unitless" and hi_s == pytest.approx(1.0, rel=1e-3)


def test_brush_and_eraser_paint_within_the_radius_one_undoable_edit_each(app, demo, tmp_path):
    client, ui = connect(app)
    s = ui.session
    sem = semantic_of(_truth(demo))
    centre = _inside(ui, sem == GRASS)
    ui._gui_class.value = f"{GRASS} grass"
    ui._gui_radius.value = 1.5
    # the click path: a ray from the camera through the point, with the brush tool
    ui._gui_tool.value = "brush"
    cam = np.asarray(ui.client.camera.position, float)
    ui.on_click(cam, s.scan.points[centre] - cam)
    near = s.scan.valid & (np.linalg.norm(s.scan.points - s.scan.points[centre], axis=1) <= 1.5)
    painted = semantic_of(s.labels) == GRASS
    assert near.sum() > 20
    assert _iou(painted, near) > 0.9 and "brush" in ui.message  # centred on the point the ray hit (near it)
    on_disk = read_labels(tmp_path / "labels" / "00" / "000000.label")
    assert np.array_equal(semantic_of(on_disk) == GRASS, painted)
    ui._gui_tool.value = "eraser"
    ui._gui_radius.value = 0.5
    ui.brush(centre, erase=True)
    small = s.scan.valid & (np.linalg.norm(s.scan.points - s.scan.points[centre], axis=1) <= 0.5)
    assert not s.labels[small].any() and (semantic_of(s.labels) == GRASS).sum() == painted.sum() - (painted & small).sum()
    client.press("Z")
    assert np.array_equal(semantic_of(s.labels) == GRASS, painted)
    client.press("Z")
    assert not s.labels.any()


def _iou(a, b) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def _drag(client, ui, targets) -> None:
    """A ctrl-drag through the world points ``targets`` (start, updates, end), as viser sends it,
    handled in order on the tab's stroke worker as in the app."""
    import asyncio

    catcher = client.scene.nodes["/stroke_catcher"]
    (callback,) = catcher._callbacks["drag:left:cmd/ctrl"]
    phases = ["start"] + ["update"] * (len(targets) - 2) + ["end"]
    for phase, target in zip(phases, targets):
        asyncio.run(callback(SimpleNamespace(phase=phase, end_position=tuple(target))))
    ui._stroke_worker.submit(lambda: None).result(timeout=30)  # the stroke is applied


def test_a_ctrl_drag_paints_a_stroke_one_undoable_edit_and_erases_with_the_eraser(app, demo):
    client, ui = connect(app)
    s = ui.session
    sem = semantic_of(_truth(demo))
    ui._gui_class.value = f"{GRASS} grass"
    ui._gui_radius.value = 1.0
    catcher = client.scene.nodes["/stroke_catcher"]
    assert not catcher.visible, "with the SAM click tool the catcher is not drawn (it costs every frame)"
    ui._gui_tool.value = "brush"
    ui._gui_tool.fire("update")
    assert catcher.visible
    cam = np.asarray(ui.client.camera.position, float)
    ground = np.flatnonzero((sem == GRASS) & s.projection.is_owner)
    # a stroke through grass points: each drag event's ray from the camera through one of them
    path = ground[np.argsort(np.linalg.norm(s.scan.points[ground, :2] - [6.0, 0.0], axis=1))][:400:100]
    targets = [cam + 0.5 * (s.scan.points[i] - cam) for i in path]  # anywhere on the ray (the drag plane)
    rev = s.revision
    _drag(client, ui, targets)
    assert s.revision == rev + 1, "one stroke, one edit"
    assert _in_order(path, ui.last_stroke), "every drag event's point is painted, in order"
    steps = np.linalg.norm(np.diff(s.scan.points[ui.last_stroke], axis=0), axis=1)
    assert np.mean(steps <= 1.0) >= 0.9, "the path between two events is painted too (the dabs overlap)"
    expected = np.zeros(len(s.labels), bool)
    for hit in ui.last_stroke:
        expected |= ui._shown_set & (np.linalg.norm(s.scan.points - s.scan.points[hit], axis=1) <= 1.0)
    np.testing.assert_array_equal(semantic_of(s.labels) == GRASS, expected)
    assert "brush stroke" in ui.message and "/stroke" in client.scene.nodes and client.scene.nodes["/stroke"].removed
    # the eraser tool: a stroke unlabels
    ui._gui_tool.value = "eraser"
    ui._gui_tool.fire("update")
    _drag(client, ui, targets[:2])
    erased = np.zeros(len(s.labels), bool)
    for hit in ui.last_stroke:
        erased |= ui._shown_set & (np.linalg.norm(s.scan.points - s.scan.points[hit], axis=1) <= 1.0)
    assert erased.any() and not s.labels[erased].any()
    np.testing.assert_array_equal(semantic_of(s.labels) == GRASS, expected & ~erased)
    client.press("Z")
    np.testing.assert_array_equal(semantic_of(s.labels) == GRASS, expected)
    client.press("Z")
    assert not s.labels.any()
    # in the range image view a stroke hits pixels: the same brush round each pixel's point
    client.press("R")
    ui._gui_tool.value = "brush"
    proj = s.projection
    middle = ground[(proj.pixel_col[ground] > 900) & (proj.pixel_col[ground] < 1100)]  # a drag along the image
    path = middle[np.argsort(proj.pixel_col[middle])][:: max(1, len(middle) // 4)][:4]
    rows, cols = proj.pixel_row[path], proj.pixel_col[path]
    _drag(client, ui, [ui.pixel_world(r, c) for r, c in zip(rows, cols)])
    assert _in_order(path, ui.last_stroke)
    hit_rows, hit_cols = s.projection.pixel_row[ui.last_stroke], s.projection.pixel_col[ui.last_stroke]
    gaps = np.hypot(np.diff(hit_rows), np.diff(hit_cols))
    assert np.mean(gaps <= 4) >= 0.9, "on the image too, the path between events is painted"
    painted = np.zeros(len(s.labels), bool)
    for hit in ui.last_stroke:
        painted |= ui._shown_set & (np.linalg.norm(s.scan.points - s.scan.points[hit], axis=1) <= 1.0)
    np.testing.assert_array_equal(semantic_of(s.labels) == GRASS, painted)


def _in_order(wanted, got) -> bool:
    """Whether ``wanted`` is a subsequence of ``got``."""
    it = iter(int(g) for g in got)
    return all(any(int(w) == g for g in it) for w in wanted)


def test_polygon_on_the_range_image_labels_the_points_inside(app, demo):
    client, ui = connect(app)
    s = ui.session
    client.press("R")
    assert ui.view == "image" and ui._image.visible and not ui._cloud.visible
    client.press("T")
    client.press("T")
    client.press("T")
    assert ui._gui_tool.value == "polygon"
    ui._gui_class.value = f"{VEHICLE} vehicle"
    proj = s.projection
    h, w = proj.shape
    r0, r1, c0, c1 = h // 3, 2 * h // 3, w // 4, w // 2
    cam = np.asarray(ui.client.camera.position, float)
    for r, c in ((r0, c0), (r0, c1), (r1, c1), (r1, c0)):  # pixel corners: their centres are (r + .5, c + .5)
        ui.on_click(cam, ui.pixel_world(r - 0.5, c - 0.5) - cam)
    assert ui.status()["polygon"] == 4
    client.press("enter")
    row, col = proj.pixel_row, proj.pixel_col
    inside = s.scan.valid & (row >= r0) & (row < r1) & (col >= c0) & (col < c1)
    assert inside.sum() > 100
    np.testing.assert_array_equal(semantic_of(s.labels) == VEHICLE, inside)
    assert ui.status()["polygon"] == 0
    img = ui.image_pixels()  # the labels are drawn on the range image
    vehicle_pix = np.zeros(proj.shape, bool)
    vehicle_pix[row[inside & proj.is_owner], col[inside & proj.is_owner]] = True
    assert not np.array_equal(img[vehicle_pix], ui._image_rgb[vehicle_pix])
    client.press("Z")
    assert not s.labels.any()


def test_hidden_classes_and_the_height_filter_hide_points_from_view_and_clicks(app, demo):
    client, ui = connect(app)
    s = ui.session
    sem = semantic_of(_truth(demo))
    vehicle = (sem == VEHICLE) & s.scan.valid
    s.assign(vehicle, VEHICLE, author=ui.author)
    box = client.gui.handles[f"Show {VEHICLE} vehicle"]
    box.value = False
    box.fire("update")
    assert VEHICLE in ui.hidden_classes
    assert not ui._shown_set[vehicle].any() and ui._shown_set[s.scan.valid & ~vehicle].all()
    assert ui._shown.size == int((s.scan.valid & ~vehicle).sum())
    assert len(client.scene.nodes["/scan_unlabelled"].points) == int((s.scan.valid & (s.labels == 0)).sum())
    proj = s.projection
    hidden_pix = (proj.owner >= 0) & vehicle[np.maximum(proj.owner, 0)]
    img = client.scene.nodes["/range_image"].image[::-1]  # as sent (upside down: see _draw_image)
    assert hidden_pix.any() and not img[hidden_pix].any() and img[proj.filled & ~hidden_pix].any()
    cam = np.asarray(ui.client.camera.position, float)
    target = _inside(ui, vehicle)
    ui.on_click(cam, s.scan.points[target] - cam)
    assert ui.prompt.clicks == [] or not vehicle[ui.prompt.clicks[-1][0]], "a hidden point took a click"
    ui.view_image()  # nor in the range image view
    cam = np.asarray(ui.client.camera.position, float)
    pixel = ui.pixel_world(s.projection.pixel_row[target], s.projection.pixel_col[target])
    clicks = list(ui.prompt.clicks)
    ui.on_click(cam, pixel - cam)
    assert ui.prompt.clicks == clicks and "hidden" in ui.message, ui.message
    ui.view_3d()
    ui._gui_protect.value = False  # an accepted mask that reaches under a hidden class leaves it alone
    ui.mask = vehicle | ((sem == GRASS) & s.scan.valid)
    ui._gui_class.value = f"{GRASS} grass"
    ui.accept()
    assert (semantic_of(s.labels[vehicle]) == VEHICLE).all() and (semantic_of(s.labels[(sem == GRASS) & s.scan.valid]) != 0).all()
    ui.set_class_shown(VEHICLE, True)
    assert ui._shown_set[vehicle].all()
    ui.set_max_height(0.5)
    assert not ui._shown_set[s.scan.points[:, 2] > 0.5].any()
    assert ui._shown_set[s.scan.valid & (s.scan.points[:, 2] <= 0.5)].all()
    ui.set_max_height(None)
    assert ui._shown_set.sum() == s.scan.valid.sum()


def test_backspace_takes_back_the_last_click_and_keeps_the_mask_of_the_others(app, demo):
    client, ui = connect(app)
    gt = _truth(demo)
    vehicle = semantic_of(gt) == VEHICLE
    v = _inside(ui, vehicle)
    ui.add_prompt(v)
    first = ui.mask.copy()
    ground = np.flatnonzero((semantic_of(gt) == GRASS) & ui.session.projection.is_owner)
    ui.add_prompt(int(ground[0]))
    assert len(ui.prompt.clicks) == 2
    client.press("backspace")
    assert ui.prompt.clicks == [(v, True)] and np.array_equal(ui.mask, first)
    client.press("backspace")
    assert ui.prompt.clicks == [] and ui.mask is None
    assert ui.status()["markers"] == 0


def test_labels_beside_the_scans_are_imported_once_and_never_over_the_users(demo, sam_model, tmp_path):
    import shutil

    from annotator.app import AnnotationApp
    from annotator.core.labels import write_labels

    data = tmp_path / "data"
    shutil.copytree(demo / "data", data)
    (data / "sequences" / "00" / "demo_truth.json").unlink()  # a dataset with labels of its own, not the demo
    labels = tmp_path / "labels"
    truth0 = read_labels(data / "sequences" / "00" / "labels" / "000000.label")
    truth1 = read_labels(data / "sequences" / "00" / "labels" / "000001.label")
    mine = np.zeros_like(truth1)
    mine[:10] = GRASS
    write_labels(labels / "00" / "000001.label", mine)  # a user's labels of frame 1 are there already
    app = AnnotationApp(data, labels_dir=labels)
    try:
        client, ui = connect(app)
        assert np.array_equal(ui.session.labels, truth0) and ui.message.startswith("imported"), ui.message
        assert np.array_equal(read_labels(labels / "00" / "000000.label"), truth0), "the import is saved"
        client.press("Z")  # the import is one undoable edit
        assert not ui.session.labels.any() and not read_labels(labels / "00" / "000000.label").any()
        client.press("pagedown")
        assert np.array_equal(ui.session.labels, mine) and not ui.message.startswith("imported")
        assert not np.array_equal(mine, truth1)
    finally:
        app.stop()
    app = AnnotationApp(data, labels_dir=labels)  # again: frame 0 has labels in labels_dir now (empty)
    try:
        _, ui = connect(app)
        assert not ui.session.labels.any() and ui.message == ""
    finally:
        app.stop()
    app = AnnotationApp(demo / "data", labels_dir=tmp_path / "demo-labels")  # the demo: labelled from scratch
    try:
        _, ui = connect(app)
        assert not ui.session.labels.any() and "ground truth" in ui.message, ui.message
    finally:
        app.stop()


def test_a_click_moves_its_window_to_the_front_of_the_scan_encoding(app):
    """Workspace.focus (what a click on a scan still encoding calls): its window is encoded next."""
    import threading

    from sam_adapter._pseudo_rgb import pick_view

    ws = app.workspace
    seg = ws.segmenter
    s = ws.session(1)
    views = seg.windows(s.prepared, s.preset).views
    last = len(views) - 1
    col = (views[last].x0 + views[last].width / 2) % s.projection.shape[1]
    assert pick_view(views, col) == last and last >= 2
    order, first_done, go = [], threading.Event(), threading.Event()
    real = seg.encode_view

    def encode_view(prepared, preset, k, **kw):  # the real encoder, the order recorded; waits after the first
        order.append(k)
        out = real(prepared, preset, k, **kw)
        if len(order) == 1:
            first_done.set()
            go.wait(60)
        return out

    seg.encode_view = encode_view
    try:
        job = threading.Thread(target=ws.prepare, args=(1,))
        job.start()
        assert first_done.wait(120)
        assert ws.preparation(1).stage == "encoding" and ws.preparation(1).encoded == 0
        ws.focus(1, col)  # a click on the last window while the first is encoding
        go.set()
        job.join(300)
    finally:
        del seg.encode_view
    assert order[0] == 0 and order[1] == last, order
    assert sorted(order) == list(range(len(views))) and ws.preparation(1).stage == "ready"


def test_the_window_the_camera_looks_towards_encodes_first(app):
    """Opening a scan focuses the encoding on the window in view; moving the camera moves it."""
    fake, ui = connect(app)
    ws, s = app.workspace, ui.session
    azimuths = s.projection.column_azimuths(s.scan.points)
    seen = lambda: float(azimuths[int(ws._focus[ui.frame])])  # noqa: E731  (the column focused, as an azimuth)
    ahead = float(np.arctan2(ui.home[1][1], ui.home[1][0]))  # the start view looks towards the densest quarter
    assert abs(np.angle(np.exp(1j * (seen() - ahead)))) < 0.02
    fake.move_camera((0.0, -20.0, 15.0), (0.0, 8.0, 0.0))  # orbit centre to the left of the sensor
    assert abs(seen() - np.pi / 2) < 0.02
    fake.move_camera((0.0, 0.0, 20.0), (0.0, 0.0, 0.0))  # straight down on the sensor: focus stays
    assert abs(seen() - np.pi / 2) < 0.02
    fake.move_camera((3.0, 3.0, 2.0), (0.0, 0.0, 0.0))  # orbiting the sensor, looking back towards -x -y
    assert abs(seen() + 3 * np.pi / 4) < 0.02
    seg = ws.segmenter
    views = seg.windows(s.prepared, s.preset).views
    first = next(iter(seg.encode_order(s.prepared, s.preset, near_column=ws._focus[ui.frame])))
    assert views[first].contains(np.array([float(ws._focus[ui.frame])]))[0]


def test_a_click_during_a_background_encode_cancels_it_and_gets_its_window_first(app):
    """Workspace.prompt_waiting (what a click on a scan still encoding uses): the background encode in
    flight is cancelled (nothing cached, its window requeued), none starts while the click's own encode
    runs, then the rest are encoded, the cancelled window again, and every embedding is whole."""
    import threading
    import time

    from sam_adapter import EncodeCancelled

    ws = app.workspace
    seg = ws.segmenter
    s = ws.session(1)
    views = seg.windows(s.prepared, s.preset).views
    last = len(views) - 1
    col = (views[last].x0 + views[last].width / 2) % s.projection.shape[1]
    seg.cache.clear(disk=True)  # the session's disk cache may hold frame 1 from an earlier test
    log, started, lock = [], threading.Event(), threading.Lock()
    real = seg.encode_view

    def encode_view(prepared, preset, k, *, cancel=None, prompt=False, **kw):  # the real encoder, calls logged
        with lock:
            log.append(("start", k, prompt))
        if cancel is not None and not started.is_set():
            started.set()
            for _ in range(600):  # the first background encode stays in flight until the click cancels it
                if cancel.cancelled:
                    break
                time.sleep(0.1)
        try:
            out = real(prepared, preset, k, cancel=cancel, prompt=prompt, **kw)
        except EncodeCancelled:
            with lock:
                log.append(("cancelled", k, prompt))
            raise
        with lock:
            log.append(("done", k, prompt))
        return out

    seg.encode_view = encode_view
    try:
        job = threading.Thread(target=ws.prepare, args=(1,))
        job.start()
        assert started.wait(120)
        with ws.prompt_waiting(1, col):  # a click on the last window while window 0 encodes
            seg.encode_view(s.prepared, s.preset, last, prompt=True)  # the click's own encode
            assert seg.is_encoded(s.prepared, s.preset, last) and not seg.is_encoded(s.prepared, s.preset, 0)
            with lock:
                during = list(log)
        job.join(300)
    finally:
        del seg.encode_view
    # window 0 was cancelled, the click's window encoded, and no other background encode started meanwhile
    assert during[0] == ("start", 0, False), during
    assert sorted(during) == sorted([("start", 0, False), ("cancelled", 0, False), ("start", last, True),
                                     ("done", last, True)]), during
    background = [k for what, k, prompt in log[4:] if what == "done" and not prompt]
    assert background[0] == last and sorted(background) == list(range(len(views))), log  # last: a cache hit
    assert ws.preparation(1).stage == "ready" and all(seg.is_encoded(s.prepared, s.preset, k) for k in range(len(views)))
    fresh = seg.backend.encode(views[0].crop(seg.windows(s.prepared, s.preset).image)).features
    np.testing.assert_allclose(seg.encode_view(s.prepared, s.preset, 0).features, fresh, rtol=0, atol=1e-5)


def test_a_click_on_the_window_being_encoded_waits_for_that_encode(app):
    """Workspace.prompt_waiting on the window whose background encode is under way: that encode is
    not cancelled, the click gets its result, and the window is encoded once."""
    import threading

    from annotator.segmenter import shared_backend

    ws = app.workspace
    seg = ws.segmenter
    s = ws.session(1)
    views = seg.windows(s.prepared, s.preset).views
    col = (views[0].x0 + views[0].width / 2) % s.projection.shape[1]
    seg.cache.clear(disk=True)  # the session's disk cache may hold frame 1 from an earlier test
    backends = {id(b): b for b in (seg.backend, shared_backend(seg.config.model, None))}.values()
    runs = sum(b.encode_calls for b in backends)
    log, started, lock = [], threading.Event(), threading.Lock()
    real = seg.encode_view

    def encode_view(prepared, preset, k, *, cancel=None, prompt=False, **kw):
        if cancel is not None:
            started.set()
        try:
            out = real(prepared, preset, k, cancel=cancel, prompt=prompt, **kw)
        except Exception as exc:
            with lock:
                log.append((type(exc).__name__, k, prompt))
            raise
        with lock:
            log.append(("done", k, prompt))
        return out

    seg.encode_view = encode_view
    try:
        job = threading.Thread(target=ws.prepare, args=(1,))
        job.start()
        assert started.wait(120)
        with ws.prompt_waiting(1, col):  # a click on window 0, whose background encode just started
            mine = seg.encode_view(s.prepared, s.preset, 0, prompt=True)
        job.join(300)
    finally:
        del seg.encode_view
    assert ("done", 0, False) in log and ("done", 0, True) in log, log
    assert not [e for e in log if e[0] != "done"], f"nothing is cancelled: {log}"
    assert sum(b.encode_calls for b in backends) == runs + len(views), "window 0 encoded once, not twice"
    assert seg.encode_view(s.prepared, s.preset, 0) is mine and ws.preparation(1).stage == "ready"


def test_no_default_class_an_accept_asks_and_messages_count_what_changed(app, demo):
    client, ui = connect(app)
    s = ui.session
    sem = semantic_of(_truth(demo))
    vehicle = (sem == VEHICLE) & s.scan.valid
    assert ui.chosen_class() is None, "no class is chosen before the person picks one"
    ui.mask = vehicle.copy()
    client.press("enter")
    assert not s.labels.any() and "choose a class" in ui.message and ui.mask is not None, ui.message
    half = np.flatnonzero(vehicle)[: vehicle.sum() // 2]
    s.assign(half, PERSON, author="someone")  # labelled before: protection keeps them
    key = app.class_keys.key_of(VEHICLE)
    client.press(key)  # the number key of the class
    assert ui.chosen_class() == VEHICLE and f"(key {key})" in ui.message
    client.press("enter")
    changed = int(vehicle.sum()) - len(half)
    assert f"accept: {changed} points labelled vehicle" in ui.message and f"{len(half)} labelled points kept" in ui.message
    ui.mask = vehicle.copy()
    client.press("enter")  # everything has a label now: nothing changes, and it says so
    assert "nothing changed" in ui.message and "kept" in ui.message, ui.message


def test_shift_and_a_number_key_accept_the_mask_or_polygon_as_that_class_in_one_key(app, demo):
    """Shift + a class's number key does what its number key and Enter do: one keystroke, one edit.
    With nothing to accept it only chooses the class; the strays U shows keep the classes round them."""
    from annotator.app._panel import keys_html

    assert "Shift + 1-9, 0" in keys_html()  # the Keys folder lists them
    client, ui = connect(app)
    s = ui.session
    sem = semantic_of(_truth(demo))
    vehicle = (sem == VEHICLE) & s.scan.valid
    vkey, pkey = app.class_keys.key_of(VEHICLE), app.class_keys.key_of(PERSON)
    assert vkey and pkey and ui.chosen_class() is None
    rev = s.revision
    client.press(f"shift+{pkey}")  # no mask: the class only
    assert ui.chosen_class() == PERSON and s.revision == rev and not s.labels.any(), ui.message
    ui.mask = vehicle.copy()
    client.press(f"shift+{vkey}")
    assert ui.chosen_class() == VEHICLE and s.revision == rev + 1 and ui.mask is None
    np.testing.assert_array_equal(semantic_of(s.labels) == VEHICLE, vehicle)
    assert f"accept: {int(vehicle.sum())} points labelled vehicle" in ui.message, ui.message
    client.press("Z")
    assert not s.labels.any()

    client.press("R")  # the polygon tool on the range image: Shift + the key labels the polygon
    while ui._gui_tool.value != "polygon":
        client.press("T")
    proj = s.projection
    h, w = proj.shape
    r0, r1, c0, c1 = h // 3, 2 * h // 3, w // 4, w // 2
    cam = np.asarray(ui.client.camera.position, float)
    for r, c in ((r0, c0), (r0, c1), (r1, c1), (r1, c0)):
        ui.on_click(cam, ui.pixel_world(r - 0.5, c - 0.5) - cam)
    client.press(f"shift+{pkey}")
    inside = s.scan.valid & (proj.pixel_row >= r0) & (proj.pixel_row < r1) & (proj.pixel_col >= c0) & (proj.pixel_col < c1)
    np.testing.assert_array_equal(semantic_of(s.labels) == PERSON, inside)
    assert ui.status()["polygon"] == 0
    client.press("Z")
    while ui._gui_tool.value != "SAM click":
        client.press("T")
    client.press("R")

    s.assign(vehicle, VEHICLE, author=ui.author)
    s.assign((sem == GRASS) & s.scan.valid, GRASS, author=ui.author)
    grass = np.flatnonzero((sem == GRASS) & s.scan.valid & (np.linalg.norm(s.scan.points, axis=1) < 15))
    seed = grass[len(grass) // 2]
    island = grass[np.argsort(np.linalg.norm(s.scan.points[grass] - s.scan.points[seed], axis=1))[:9]]
    s.assign(island, VEHICLE, 5, author=ui.author)
    before = s.labels.copy()
    client.press("U")
    assert ui.showing_strays()
    client.press(f"shift+{pkey}")  # the strays stay shown, nothing is labelled person
    assert ui.showing_strays() and "U or Enter accepts them" in ui.message, ui.message
    np.testing.assert_array_equal(s.labels, before)


def test_the_number_keys_follow_the_classes_used_and_a_pin_moves_a_class(app, demo, tmp_path):
    from annotator.app._keys import ClassKeys, find_classes

    client, ui = connect(app)
    truth = semantic_of(_truth(demo))
    ids, counts = np.unique(truth[truth != 0], return_counts=True)
    most = [int(i) for i in ids[np.argsort(-counts, kind="stable")]]
    keys = app.class_keys.keys()
    assert [keys[k] for k in "1234567890"[: len(most)]] == most[:10], "the classes the dataset uses most, first"
    assert f'data-class="{most[0]}" data-key="1"' in app.palette_html(0), "the class table shows the keys"
    ui._gui_class.value = f"{PERSON} person"
    ui.pin_class("1")  # the pin dropdown: the chosen class on key 1, for every tab
    assert app.class_keys.keys()["1"] == PERSON and app.class_keys.key_of(most[0]) != "1"
    other_client, other = connect(app)
    other_client.press("1")
    assert other.chosen_class() == PERSON
    pins = ClassKeys(list(app.ontology.labels), {}, {}, pins_path=app.class_keys.pins_path)
    assert pins.keys()["1"] == PERSON, "pins are kept beside the labels"
    # the search box: a few letters find the class
    assert find_classes("bu", app.ontology.labels)[0] == 19 and find_classes("con", app.ontology.labels)[0] == 23
    ui.find_class("bu")
    assert ui.chosen_class() == 19 and "found by 'bu'" in ui.message
    ui.find_class("zzq")
    assert "no class matches" in ui.message and ui.chosen_class() == 19


def test_h_j_k_l_pick_the_candidates_shown_side_by_side(app, demo):
    client, ui = connect(app)
    vehicle = (_truth(demo) & 0xFFFF) == VEHICLE
    ui.add_prompt(_inside(ui, vehicle))
    p = ui.prompt
    assert len(p.candidates) >= 2
    ui.show_previews()  # (the tab shows them a moment after the mask)
    n = min(4, len(p.candidates))
    assert ui.preview_points == [int(p.candidate_points(k).sum()) for k in range(n)]
    assert ui._gui_previews.visible and ui._gui_previews.image.shape[1] == n * 132 + (n - 1) * 6
    assert f'data-count="{n}"' in ui._gui_preview_text.content and "<kbd>H</kbd>" in ui._gui_preview_text.content
    client.press("J")
    assert p.shown == 1 and np.array_equal(ui.mask, p.candidate_points(1)) and 'data-shown="1"' in ui._gui_preview_text.content
    client.press("H")
    assert p.shown == 0
    if len(p.candidates) < 4:
        client.press("L")
        assert "candidates only" in ui.message
    client.press("M")  # M still cycles
    assert p.shown == 1
    ui.discard()
    client.press("J")
    assert "no candidates" in ui.message


def test_suggestions_preview_and_the_keys_that_accept_them(app, demo):
    import time

    from annotator.app._choices import NO_SUGGESTED_CLASS

    client, ui = connect(app)
    s = ui.session
    truth = semantic_of(_truth(demo))
    valid = s.scan.valid
    for cls in (GRASS, VEHICLE):  # two classes labelled, in part
        idx = np.flatnonzero((truth == cls) & valid)
        s.assign(idx[: len(idx) // 3], cls, author=ui.author)
    labelled = s.labels.copy()
    client.press("G")
    t0 = time.time()  # (those of an older revision, made after the first edit, may come first)
    while (ui.suggested is None or ui.suggested.revision != s.revision) and time.time() - t0 < 120:
        time.sleep(0.2)
    with ui.lock:  # the suggestions with the colours drawn for them (the worker sets both under it)
        got = ui.suggested
        shown = ui.point_colors()
    assert got is not None and got.revision == s.revision
    take = got.above(ui.threshold(), s.labels)
    assert take.any()
    k = np.flatnonzero(take)[0]
    assert (shown[k] == colors_dimmed(app, got.labels[k])).all(), "a suggestion is drawn in its class colour, dimmed"
    assert ui.status()["suggestions"]["points"] == int(take.sum())
    img = ui.image_pixels()
    row, col = s.projection.pixel_row[k], s.projection.pixel_col[k]
    if s.projection.is_owner[k]:
        assert not np.array_equal(img[row, col], ui.image_pixels()[row, col] * 0), "on the range image too"
    ui._gui_class.value = f"{VEHICLE} vehicle"
    client.press("B")  # only the chosen class's
    only = take & (semantic_of(got.labels) == VEHICLE)
    assert (semantic_of(s.labels[only]) == VEHICLE).all() and (s.labels[take & ~only] == 0).all()
    assert f"{int(only.sum())} points labelled as suggested" in ui.message or not only.any(), ui.message
    assert (s.labels[labelled != 0] == labelled[labelled != 0]).all()
    client.press("V")  # the rest above the confidence
    assert (semantic_of(s.labels[take]) == semantic_of(got.labels[take])).all()
    assert (s.labels[labelled != 0] == labelled[labelled != 0]).all(), "suggestions never overwrite accepted labels"
    assert "points labelled as suggested" in ui.message and "Z undoes" in ui.message
    t0 = time.time()  # after the edit, new suggestions are made in the background
    while (ui.suggested is None or ui.suggested.revision != s.revision) and time.time() - t0 < 120:
        time.sleep(0.2)
    assert ui.suggested.revision == s.revision
    client.press("Z")  # V undone: the rest open again, and suggested anew
    t0 = time.time()
    while (ui.suggested is None or ui.suggested.revision != s.revision) and time.time() - t0 < 120:
        time.sleep(0.2)
    now = ui.suggested
    ui._suggest_summary()
    buttons = client.gui.handles["Accept one class"]
    counts = now.counts(ui.threshold(), s.labels)
    assert GRASS in counts and buttons.visible and buttons.options == tuple(
        f"{app.ontology.labels[k]} {n}" for k, n in list(counts.items())[:6]), "a button per class, its count on it"
    grass = now.above(ui.threshold(), s.labels) & (semantic_of(now.labels) == GRASS)
    buttons.value = f"grass {int(grass.sum())}"  # (viser sets the clicked button's text as the value)
    buttons.fire("click")  # that class only
    assert (semantic_of(s.labels[grass]) == GRASS).all() and ui.chosen_class() == VEHICLE, "the chosen class stays"
    assert f"{int(grass.sum())} points labelled as suggested" in ui.message, ui.message
    buttons.value = NO_SUGGESTED_CLASS
    buttons.fire("click")
    assert "no suggestions to accept" in ui.message
    client.press("Z")
    client.press("Z")
    np.testing.assert_array_equal(s.labels, labelled)
    client.press("G")
    assert ui.suggested is None and ui.status()["suggestions"]["points"] == 0
    assert not buttons.visible, "hidden suggestions: no class buttons"


def test_a_mask_takes_the_suggestions_class_unless_one_was_chosen_by_hand(app, demo):
    """Suggestions made after an edit (hidden or not) give a clicked mask its class; a class the
    person chose since the last accept stays; after the accept the next mask takes theirs again."""
    import time

    client, ui = connect(app)
    s = ui.session
    truth = semantic_of(_truth(demo))

    def suggestions_made() -> None:
        t0 = time.time()
        while (app.suggestions(ui.frame) is None or app.suggestions(ui.frame).revision != s.revision) \
                and time.time() - t0 < 120:
            time.sleep(0.2)

    for cls in (GRASS, VEHICLE):  # two classes labelled, in part
        idx = np.flatnonzero((truth == cls) & s.scan.valid)
        s.assign(idx[: len(idx) // 3], cls, author="another-tab")
    assert not ui.suggestions_shown()
    suggestions_made()
    grass = (truth == GRASS) & (s.labels == 0) & s.scan.valid
    ui._gui_mask_class.value = False  # off: no class chosen for the mask
    ui.add_prompt(_inside(ui, grass))
    assert s.mask_class(ui.mask) is not None and ui.chosen_class() is None
    ui.discard()
    ui._gui_mask_class.value = True
    ui.add_prompt(_inside(ui, grass))
    expected = s.mask_class(ui.mask)
    assert expected in (GRASS, VEHICLE), "the mask's points are mostly suggested as one class"
    assert ui.chosen_class() == expected and "the suggestions' for most of it" in ui.message, ui.message
    ui.discard()
    other = VEHICLE if expected == GRASS else GRASS
    ui.choose_class(other)  # by hand: the next mask keeps it
    ui.add_prompt(_inside(ui, grass))
    assert ui.chosen_class() == other and "suggestions'" not in ui.message
    ui.accept()
    assert ui.class_by_hand is False
    ui.choose_class(other)  # chosen by hand for B: after that accept too, masks take the suggestions' class
    assert ui.class_by_hand is True
    ui._gui_confidence.value = 0.3
    client.press("G")  # shown first, as a person looks before accepting
    suggestions_made()
    t0 = time.time()
    while (ui.suggested is None or ui.suggested.revision != s.revision) and time.time() - t0 < 120:
        time.sleep(0.2)
    ui.accept_class_suggestions()
    assert "labelled as suggested" in ui.message and ui.class_by_hand is False, ui.message
    suggestions_made()
    ui.add_prompt(_inside(ui, (truth == GRASS) & (s.labels == 0) & s.scan.valid))
    assert ui.chosen_class() == s.mask_class(ui.mask) or s.mask_class(ui.mask) is None


def test_a_new_frame_takes_its_suggestions_from_the_labelled_frame_before_it(app, demo):
    """With frame 0 labelled, frame 1's suggestions are made once it is ready, before any label of
    its own: G shows them and its first mask comes with a class."""
    import time

    client, ui = connect(app)
    s0 = ui.session
    truth0 = semantic_of(_truth(demo))
    for cls in (GRASS, VEHICLE):
        idx = np.flatnonzero((truth0 == cls) & s0.scan.valid)
        s0.assign(idx[: len(idx) // 2], cls, author=ui.author)
    client.press("pagedown")  # the next scan
    assert ui.frame == 1
    s1 = ui.session
    truth1 = semantic_of(read_labels(demo / "data" / "sequences" / "00" / "labels" / "000001.label"))
    grass = (truth1 == GRASS) & s1.scan.valid
    t0 = time.time()  # (mask_class reads what a round left; it starts none itself)
    while s1.mask_class(grass) is None and time.time() - t0 < 120:
        time.sleep(0.2)
    got = app.suggestions(1)
    assert got is not None and not s1.labels.any() and (got.labels != 0).any(), "suggestions before any label here"
    ui.add_prompt(_inside(ui, grass))
    assert ui.chosen_class() == s1.mask_class(ui.mask) == GRASS, ui.message
    client.press("G")
    assert ui.suggested is got and ui.status()["suggestions"]["points"] > 0

    # Back on frame 0 a person labels a third class; on frame 1 again (its own labels unchanged)
    # the suggestions are made anew and know it.
    client.press("G")  # hidden again: the round below is the one a mask's class asks for
    assert PERSON not in set(np.unique(got.labels)), "no person labelled anywhere yet"
    client.press("pageup")
    assert ui.frame == 0
    person = np.flatnonzero((truth0 == PERSON) & s0.scan.valid)
    s0.assign(person, PERSON, author=ui.author)
    client.press("pagedown")
    assert ui.frame == 1 and s1.revision == got.revision
    t0 = time.time()
    while (app.suggestions(1) is got or app.suggestions_busy(1)) and time.time() - t0 < 120:
        time.sleep(0.2)
    again = app.suggestions(1)
    assert again is not got and PERSON in set(np.unique(again.labels)), "frame 0's new class reached frame 1"


def colors_dimmed(app, semantic):
    from annotator.app import _colors as colors

    return colors.dimmed(app.ontology.colors([semantic]))[0]


def test_the_range_image_fills_small_masks_snaps_polygons_to_its_edges_and_says_the_last_scan(app, demo):
    from annotator.app import _colors as colors

    client, ui = connect(app)
    s = ui.session
    proj = s.projection
    small = np.zeros(len(s.scan), bool)
    small[np.flatnonzero(proj.is_owner)[1000:1004]] = True  # a mask of a few pixels
    ui.mask = small
    img = ui.image_pixels()
    pix = img[proj.pixel_row[small], proj.pixel_col[small]].astype(float)
    mask_rgb = colors.MASK_RGB
    assert (np.linalg.norm(pix - mask_rgb, axis=1) < 60).all(), "every pixel of a small mask is filled"
    ui.mask = None
    client.press("R")
    client.press("T"), client.press("T"), client.press("T")
    assert ui._gui_tool.value == "polygon"
    h, w = proj.shape
    cam = np.asarray(ui.client.camera.position, float)
    c0 = 1000
    for r, c in ((h - 6.0, c0), (h - 6.0, c0 + 40), (h - 0.4, c0 + 40), (h - 0.4, c0)):  # the last two on the bottom row
        ui.on_click(cam, ui.pixel_world(r - 0.5, c - 0.5) - cam)
    assert ui.polygon[2][0] == h and ui.polygon[3][0] == h, ui.polygon
    ui._gui_class.value = f"{GRASS} grass"
    client.press("enter")
    bottom = proj.is_owner & (proj.pixel_row == h - 1) & (proj.pixel_col >= c0) & (proj.pixel_col < c0 + 40)
    assert bottom.any() and (semantic_of(s.labels[bottom]) == GRASS).all(), "the polygon takes in the bottom row"
    client.press("pagedown")
    assert ui.frame == 1
    client.press("pagedown")
    assert ui.frame == 1 and "last scan" in ui.message
    client.press("pageup"), client.press("pageup")
    assert ui.frame == 0 and "first scan" in ui.message


def test_f_flies_to_the_mask_and_a_things_mask_is_split_into_instances(app, demo):
    client, ui = connect(app)
    s = ui.session
    truth = _truth(demo)
    sem, inst = semantic_of(truth), instance_of(truth)
    vehicle = (sem == VEHICLE) & s.scan.valid
    ui.mask = vehicle.copy()
    client.press("F")
    cam = ui.client.camera
    centre = s.scan.points[vehicle].mean(axis=0)
    assert np.linalg.norm(np.asarray(cam.look_at) - centre) < 3.0 and "the mask" in ui.message
    assert np.linalg.norm(np.asarray(cam.position) - centre) < 40.0
    persons = [k for k in np.unique(inst[sem == PERSON]) if (inst == k).sum() > 50][:2]
    two = np.isin(inst, persons) & s.scan.valid
    if len(persons) == 2:
        ui.mask = two
        ui._gui_class.value = f"{PERSON} person"
        client.press("enter")
        got = instance_of(s.labels)
        assert len({int(np.unique(got[inst == k])[0]) for k in persons}) == 2 and "2 instances" in ui.message, ui.message


def test_a_sam_box_on_the_range_image_bounds_the_mask_and_enter_accepts_it(app, demo):
    client, ui = connect(app)
    s = ui.session
    vehicle = (_truth(demo) & 0xFFFF) == VEHICLE
    for _ in range(4):
        client.press("T")
    assert ui._gui_tool.value == "SAM box"
    cam = np.asarray(ui.client.camera.position, float)
    ui.on_click(cam, np.array([1.0, 0.0, 0.0]))
    assert "range image" in ui.status()["message"] and ui.box_corner is None, "the box is drawn on the range image"
    client.press("R")
    proj = s.projection
    rows, cols = proj.pixel_row[vehicle & proj.is_owner], proj.pixel_col[vehicle & proj.is_owner]
    corner, other = (rows.min() - 1, cols.min() - 1), (rows.max() + 1, cols.max() + 1)
    cam = np.asarray(ui.client.camera.position, float)
    ui.on_click(cam, ui.pixel_world(*corner) - cam)  # the pixel's centre
    assert ui.box_corner == corner and "opposite corner" in ui.status()["message"]
    client.press("escape")
    assert ui.box_corner is None and ui.status()["box"] is None
    ui.on_click(cam, ui.pixel_world(*corner) - cam)
    ui.on_click(cam, ui.pixel_world(*other) - cam)
    assert ui.status()["box"] == [*corner, *other]
    inside = np.zeros(proj.shape, bool)
    inside[corner[0]:other[0] + 1, corner[1]:other[1] + 1] = True
    in_box = proj.points_in(inside)
    assert ui.mask is not None and ui.mask.any() and not (ui.mask & ~in_box).any()
    assert (ui.mask & vehicle).sum() / (ui.mask | vehicle).sum() >= 0.6
    from annotator.app._view import POLYGON_RGB

    img = ui.image_pixels()  # the box's outline on the range image
    (r0, c0), (r1, c1) = corner, other
    for edge in (img[[r0, r1], c0:c1 + 1], img[r0:r1 + 1, [c0, c1]]):
        assert (edge == POLYGON_RGB).all()
    ui._gui_class.value = f"{VEHICLE} vehicle"
    client.press("enter")
    labelled = semantic_of(s.labels) == VEHICLE
    assert labelled.any() and not (labelled & ~in_box).any()
    assert ui.status()["box"] is None, "an accept ends the prompt and its box"


def test_u_shows_the_strays_as_the_mask_and_u_again_gives_them_the_class_round_them(app, demo):
    """An island of vehicle points left in the grass (as a mask's leak leaves one): the panel's
    button counts the strays after the edit, U shows them as the mask, Esc drops them, U shows them
    again and U (Enter alike) accepts them as grass, one undoable edit."""
    import time

    from annotator.app._choices import STRAYS_BUTTON

    client, ui = connect(app)
    s = ui.session
    truth = semantic_of(_truth(demo))
    valid = s.scan.valid
    for cls in (GRASS, VEHICLE):
        s.assign((truth == cls) & valid, cls, author=ui.author)
    grass = np.flatnonzero((truth == GRASS) & valid & (np.linalg.norm(s.scan.points, axis=1) < 15))
    seed = grass[len(grass) // 2]
    island = grass[np.argsort(np.linalg.norm(s.scan.points[grass] - s.scan.points[seed], axis=1))[:9]]
    s.assign(island, VEHICLE, 5, author=ui.author)
    before = s.labels.copy()
    t0 = time.time()
    while (ui.app.suggestions(ui.frame) is None or ui.app.suggestions(ui.frame).revision != s.revision) \
            and time.time() - t0 < 120:
        ui.make_suggestions_for_masks()
        time.sleep(0.2)
    counted = ui.app.suggestions(ui.frame).strays
    assert counted >= 9 and client.gui.handles[STRAYS_BUTTON].label == f"Clean up strays: {counted} (U)"
    client.press("U")
    assert ui.mask is not None and ui.mask[island].all() and int(ui.mask.sum()) == counted
    assert "stray labels at class edges" in ui.message and "grass" in ui.message, ui.message
    np.testing.assert_array_equal(s.labels, before)  # shown, not changed
    client.press("escape")
    assert ui.mask is None and not ui.showing_strays()
    client.press("U")
    client.press("U")
    grass_labels = set(before[np.setdiff1d(grass, island)].tolist())
    assert (semantic_of(s.labels[island]) == GRASS).all() and set(s.labels[island].tolist()) <= grass_labels
    assert "clean up strays" in ui.message and "Z undoes" in ui.message and ui.mask is None, ui.message
    client.press("Z")
    np.testing.assert_array_equal(s.labels, before)
    client.press("U")
    client.press("enter")  # Enter accepts the strays shown, not the mask as the chosen class
    assert (semantic_of(s.labels[island]) == GRASS).all()
