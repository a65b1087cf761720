"""The annotation app in a real headless chromium (Playwright): prompts, accept, undo/redo,
reload, labels on disk, and the <= 3 clicks per object promise on the synthetic demo; the
class dropdown, shift-drag box and export button through the page; a person on a real
RELLIS-3D scan (skipped when the shared data is absent).

Needs the Debian ``chromium`` package, Playwright (test extras) and the fetched SAM model;
skips with the reason otherwise. Screenshots go to ``artifacts/``.
"""

from __future__ import annotations

import contextlib

import re
import shutil
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from annotator.app._browser import missing_requirements

pytestmark = [pytest.mark.browser, pytest.mark.slow]
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
PERSON, VEHICLE, GRASS = 17, 8, 3
RELLIS_SCAN = Path(__file__).resolve().parents[2] / "shared" / "data" / "rellis" / "000104.bin"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    reason = missing_requirements()
    if reason:
        pytest.skip(reason)
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("demo")
    generate_demo(root / "data", DemoConfig(frames=2, seed=0))
    return root


@pytest.fixture(scope="module")
def app(demo):
    from annotator.app import AnnotationApp

    labels_dir = demo / "labels"
    shutil.rmtree(labels_dir, ignore_errors=True)
    app = AnnotationApp(demo / "data", labels_dir=labels_dir)
    app.port = app.start(port=0)
    t0 = time.time()
    while not app.workspace.preparation(0).stage in ("ready", "failed") and time.time() - t0 < 120:
        time.sleep(0.2)
    yield app
    app.stop()


def _truth(demo):
    from annotator.core.labels import read_labels

    return read_labels(demo / "data" / "sequences" / "00" / "labels" / "000000.label")


def _instance_candidates(ui, member: np.ndarray) -> np.ndarray:
    s = ui.session
    idx = np.flatnonzero(member & s.projection.is_owner)
    centre = np.median(s.scan.points[idx], axis=0)
    return idx[np.argsort(np.linalg.norm(s.scan.points[idx] - centre, axis=1))][:80]


def _iou(a, b) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def _label_object(page, ui, member: np.ndarray, *, max_clicks: int = 3) -> tuple[int, float]:
    """Click like a person would: centre first, then fix the worst error; returns (clicks, IoU)."""
    from annotator.app import _browser as B

    s = ui.session
    clicks, iou = 0, 0.0
    ui._gui_negative.value = False
    for _ in range(max_clicks):
        if clicks == 0:
            target = B.clickable_point(ui, _instance_candidates(ui, member), member, page=page)
        else:
            mask = ui.mask if ui.mask is not None else np.zeros(len(member), bool)
            fp, fn = mask & ~member, member & ~mask
            negative = fp.sum() > fn.sum()
            wrong = fp if negative else fn
            pool = np.flatnonzero(wrong & s.projection.is_owner)
            centre = np.median(s.scan.points[pool], axis=0) if pool.size else None
            pool = pool[np.argsort(np.linalg.norm(s.scan.points[pool] - centre, axis=1))][:80] if pool.size else pool
            target = B.clickable_point(ui, pool, wrong, page=page)
            ui._gui_negative.value = bool(negative)
            time.sleep(0.2)
        assert target is not None or clicks, "no visible point of the object to click"
        if target is None:  # nothing visible left to correct: a person would stop here too
            break
        B.click_point(page, ui, target)
        clicks += 1
        iou = _iou(ui.mask, member)
        if iou >= 0.8:
            break
    ui._gui_negative.value = False
    return clicks, iou


def _assert_drawn_the_right_way_round(page, image: np.ndarray) -> None:
    """The range image in the page (shown whole) is the image of the scan, not upside down or
    mirrored: the brightness profiles of its rows and columns match the image's, not the reversed ones."""
    import cv2

    from annotator.app import _colors as colors

    shot = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
    canvas = shot[:, : shot.shape[1] * 2 // 3]  # left of the docked panel; the canvas is dark
    background = float(np.mean(colors.BACKGROUND_RGB))
    drawn_px = np.abs(canvas - background) > 12
    rows = np.flatnonzero(drawn_px.mean(axis=1) > 0.5)
    cols = np.flatnonzero(drawn_px[rows].mean(axis=0) > 0.5)
    drawn = canvas[rows[0]: rows[-1] + 1, cols[0]: cols[-1] + 1]
    ref = cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32), drawn.shape[::-1],
                     interpolation=cv2.INTER_AREA)
    for axis, name in ((1, "rows"), (0, "columns")):
        a, b = drawn.mean(axis=axis), ref.mean(axis=axis)
        assert np.corrcoef(a, b)[0, 1] > np.corrcoef(a, b[::-1])[0, 1], f"the range image's {name} are drawn reversed"


def test_click_accept_undo_redo_reload(app, demo):
    from annotator.app import _browser as B
    from annotator.core.labels import read_labels

    ARTIFACTS.mkdir(exist_ok=True)
    gt = _truth(demo)
    sem, inst = gt & 0xFFFF, gt >> 16
    label_file = demo / "labels" / "00" / "000000.label"
    url = f"http://127.0.0.1:{app.port}"
    before = list(app.clients)
    with B.browser_page(url) as page:
        ui = B.newest_tabs(app, before)[0]
        B.wait_camera(ui, ui.home[0], page=page)
        # the person nearest the sensor: click it, the mask covers it
        persons = [k for k in np.unique(inst[sem == PERSON])]
        k = max(persons, key=lambda k: int((inst == k).sum()))
        member = inst == k
        clicks, iou = _label_object(page, ui, member)
        assert iou >= 0.8 and clicks <= 3, (clicks, iou)
        page.screenshot(path=str(ARTIFACTS / "app_mask.png"))
        B.choose(page, "Class", f"{PERSON} person", ui._gui_class)  # the dropdown, clicked
        rev = B.status(page)["revision"]
        page.mouse.move(5, 400)
        camera = np.array(ui.client.camera.position)
        page.keyboard.press("Enter")  # accept hotkey
        B.wait_status(page, lambda st: st["revision"] > rev)
        time.sleep(0.5)  # a held camera key would have moved the view by now
        assert np.linalg.norm(np.array(ui.client.camera.position) - camera) < 1e-3, "accepting moved the camera"
        on_disk = read_labels(label_file)
        assert _iou((on_disk & 0xFFFF) == PERSON, member) >= 0.8
        page.keyboard.press("z")  # undo
        B.wait_status(page, lambda st: st["revision"] > rev + 1)
        assert not ((read_labels(label_file) & 0xFFFF) == PERSON).any()
        page.keyboard.press("y")  # redo
        B.wait_status(page, lambda st: st["revision"] > rev + 2)
        assert np.array_equal(read_labels(label_file), on_disk)

        # the vehicle: <= 3 clicks to IoU >= 0.8, accepted as vehicle
        vmember = inst == int(np.unique(inst[sem == VEHICLE])[0])
        clicks, iou = _label_object(page, ui, vmember)
        assert iou >= 0.8 and clicks <= 3, (clicks, iou)
        keys = ui.app.palette_html(0)  # the class table shows each number key beside its class
        digit = ui.app.class_keys.key_of(VEHICLE)
        assert f'data-class="{VEHICLE}" data-key="{digit}"><td><kbd>{digit}</kbd>' in keys
        page.keyboard.press(digit)  # the number key picks the class
        B.wait_status(page, lambda st: st["message"].startswith(f"class {VEHICLE} "))
        assert ui._gui_class.value == f"{VEHICLE} vehicle"
        rev = B.status(page)["revision"]
        page.keyboard.press("Enter")
        B.wait_status(page, lambda st: st["revision"] > rev)
        saved = read_labels(label_file)

        # reload: a new tab state, same labels in the view and on disk
        before = list(app.clients)
        page.reload()
        page.wait_for_selector("#ann-status", timeout=60000)
        ui2 = B.newest_tabs(app, before)[0]
        B.wait_status(page, lambda st: st["revision"] == rev + 1)
        colors = ui2.point_colors()
        person_rgb = app.ontology.colors([PERSON])[0]
        on_person = (saved & 0xFFFF) == PERSON
        assert (colors[on_person] == person_rgb).all()
        assert np.array_equal(read_labels(label_file), saved)
        B.wait_camera(ui2, ui2.home[0], page=page)
        page.screenshot(path=str(ARTIFACTS / "app_labels.png"))
        ui2._set_mode("reflectivity")
        time.sleep(1.5)
        page.screenshot(path=str(ARTIFACTS / "app_reflectivity.png"))
        ui2.view_image()
        ui2.frame_selection()  # F in the range image view, no mask, no class: the whole image
        time.sleep(1.5)
        page.screenshot(path=str(ARTIFACTS / "app_range_image.png"))
        _assert_drawn_the_right_way_round(page, ui2.image_pixels())
        # a click on the range image at a vehicle pixel prompts SAM through that pixel (the scene's
        # click handler hits the image plane: the image itself takes no clicks, so no hover wash)
        assert not ui2._cloud.visible and ui2._image.visible, "the range image view shows the image alone"
        proj = ui2.session.projection
        vpix = np.flatnonzero(vmember & proj.is_owner)
        r, c = int(proj.pixel_row[vpix[len(vpix) // 2]]), int(proj.pixel_col[vpix[len(vpix) // 2]])
        world = ui2.pixel_world(r, c)
        cam = np.asarray(ui2.client.camera.position)
        ui2.on_click(tuple(cam), tuple(world - cam))
        assert _iou(ui2.mask, vmember) >= 0.8
        page.wait_for_timeout(1200)
        page.screenshot(path=str(ARTIFACTS / "app_range_image_mask.png"))
        ui2.discard()


def test_shift_and_a_number_key_accept_the_mask_as_that_class(app, demo):
    """A real keyboard's Shift + 1 sends "!" (US layout): the page script hands the app Shift + the
    digit, and the mask is accepted as the class on that key in one keystroke. The number keys go by
    their position on other layouts too."""
    from annotator.app import _browser as B
    from annotator.core.labels import read_labels, semantic_of

    gt = _truth(demo)
    sem, inst = gt & 0xFFFF, gt >> 16
    label_file = demo / "labels" / "00" / "000000.label"
    before = list(app.clients)
    with B.browser_page(f"http://127.0.0.1:{app.port}") as page:
        ui = B.newest_tabs(app, before)[0]
        B.wait_camera(ui, ui.home[0], page=page)
        open_ = semantic_of(ui.session.labels) == 0
        things = [k for k in np.unique(inst[np.isin(sem, (PERSON, VEHICLE))]) if k]
        k = max(things, key=lambda k: int(((inst == k) & open_).sum()))
        member = inst == k
        cls = int(np.bincount(sem[member]).argmax())
        clicks, iou = _label_object(page, ui, member)
        assert iou >= 0.8, (clicks, iou)
        digit = app.class_keys.key_of(cls)
        rev = B.status(page)["revision"]
        page.mouse.move(5, 400)
        page.keyboard.press(f"Shift+Digit{digit}")  # the key as a keyboard sends it ("!" for 1), not "Shift+1"
        B.wait_status(page, lambda st: st["revision"] > rev)
        assert page.evaluate("() => window.__annPage.state.digitsMapped") >= 1
        assert ui.chosen_class() == cls and ui.mask is None
        assert _iou(((read_labels(label_file) & 0xFFFF) == cls) & open_, member & open_) >= 0.8
        # a French (AZERTY) keyboard sends "&", "é", ... for the number keys unshifted: by its position the key picks its class
        other = app.class_keys.key_of(GRASS)
        azerty = dict(zip("1234567890", "&é\"'(-è_çà"))[other]
        page.evaluate("([key, code]) => document.body.dispatchEvent(new KeyboardEvent('keydown', "
                      "{key, code, bubbles: true, cancelable: true}))", [azerty, f"Digit{other}"])
        B.wait_status(page, lambda st: st["message"].startswith(f"class {GRASS} "))
        assert ui.chosen_class() == GRASS and B.status(page)["revision"] == rev + 1
        # a German keyboard types "/" with Shift + 7: that stays the class search, not an accept
        page.evaluate("() => document.body.dispatchEvent(new KeyboardEvent('keydown', "
                      "{key: '/', code: 'Digit7', shiftKey: true, bubbles: true, cancelable: true}))")
        assert page.evaluate("() => document.activeElement.tagName") == "INPUT"
        page.keyboard.press("Escape")  # the keys go back to the page
        assert B.status(page)["revision"] == rev + 1


def test_two_tabs_see_each_others_edits_and_undo_their_own(app, demo):
    from annotator.app import _browser as B

    url = f"http://127.0.0.1:{app.port}"
    before = list(app.clients)
    with B.browser_page(url, tabs=2) as (page_a, page_b):
        ui_a, ui_b = B.newest_tabs(app, before, 2)
        s = ui_a.session
        rev = s.revision
        pick = np.flatnonzero(s.scan.valid & ((s.labels & 0xFFFF) == 0))[:500]
        s_mask = np.zeros(len(s.labels), bool)
        s_mask[pick] = True
        ui_a._gui_box.value = "assign"
        ui_a._gui_class.value = "3 grass"
        ui_a.assign_box(s_mask)  # as a shift-drag box would
        st = B.wait_status(page_b, lambda st: st["revision"] > rev)
        assert st["revision"] == s.revision
        assert (ui_b.point_colors()[pick] == app.ontology.colors([3])[0]).all()
        ui_b.set_message("")
        page_b.keyboard.press("z")  # tab B's undo leaves tab A's edit alone (it may undo earlier tests' edits)
        st = B.wait_status(page_b, lambda st: st["message"].startswith(("nothing to undo", "undid")))
        assert "box assign" not in st["message"] and ((s.labels[pick] & 0xFFFF) == 3).all()
        rev = s.revision
        page_a.keyboard.press("z")  # tab A undoes its own edit; tab B sees it
        B.wait_status(page_b, lambda st: st["revision"] > rev)
        assert ((s.labels[pick] & 0xFFFF) == 0).all()


def test_shift_drag_box_assigns_and_export_matches_disk(app, demo):
    from annotator.app import _browser as B
    from annotator.app._picking import points_in_rect
    from annotator.core.labels import read_labels

    ARTIFACTS.mkdir(exist_ok=True)
    label_file = demo / "labels" / "00" / "000000.label"
    before = list(app.clients)
    with B.browser_page(f"http://127.0.0.1:{app.port}") as page:
        ui = B.newest_tabs(app, before)[0]
        B.wait_camera(ui, ui.home[0], page=page)
        B.choose(page, "Class", f"{GRASS} grass", ui._gui_class)
        B.choose(page, "Shift-drag box", "assign", ui._gui_box)
        s = ui.session
        before, rev = s.labels.copy(), s.revision
        box = B.canvas_box(page)
        start = (box["x"] + 0.08 * box["width"], box["y"] + 0.62 * box["height"])
        end = (box["x"] + 0.38 * box["width"], box["y"] + 0.92 * box["height"])
        B.shift_drag(page, start, end)
        B.wait_status(page, lambda st: st["revision"] > rev and st["message"].startswith("box:"))  # (then coloured)
        cam = ui.client.camera
        inside = points_in_rect(s.scan.points, s.projection.projected, cam.position, cam.wxyz, cam.fov, cam.aspect,
                                B.canvas_fraction(page, start), B.canvas_fraction(page, end))
        expected = inside & ((before & 0xFFFF) == 0)  # "protect labelled points" is on
        on_disk = read_labels(label_file)
        changed = on_disk != before
        assert expected.sum() > 200, "the box should hold ground points"
        assert ((on_disk[changed] & 0xFFFF) == GRASS).all()
        assert _iou(changed, expected) >= 0.97, _iou(changed, expected)
        assert (ui.point_colors()[changed] == app.ontology.colors([GRASS])[0]).all()
        page.wait_for_timeout(800)
        page.screenshot(path=str(ARTIFACTS / "app_box.png"))

        # the export button: a SemanticKITTI-layout zip equal to the label files on disk
        with page.expect_download(timeout=30000) as download:
            page.get_by_role("button", name="Export labels (.zip)").click()
        with zipfile.ZipFile(download.value.path()) as zf:
            names = [n for n in zf.namelist() if not n.endswith("/")]  # files; folder entries aside
            assert "sequences/00/labels/000000.label" in names, names
            for name in names:
                m = re.fullmatch(r"sequences/(\d{2})/labels/(\d{6})\.label", name)
                assert m, f"not SemanticKITTI layout: {name}"
                disk = demo / "labels" / m.group(1) / f"{m.group(2)}.label"
                assert disk.exists(), f"{name} exported but {disk} not on disk"
                assert zf.read(name) == read_labels(disk).tobytes()


def test_rellis_person_click_accept(tmp_path):
    reason = missing_requirements()
    if reason:
        pytest.skip(reason)
    if not RELLIS_SCAN.exists():
        pytest.skip(f"RELLIS-3D scan not found at {RELLIS_SCAN} (shared data absent)")
    from annotator.app import AnnotationApp
    from annotator.app import _browser as B
    from annotator.core.labels import read_labels

    ARTIFACTS.mkdir(exist_ok=True)
    truth = read_labels(RELLIS_SCAN.with_suffix(".label"))
    member = (truth & 0xFFFF) == PERSON
    assert member.sum() > 100, "RELLIS frame 104 has a person (raw id 17)"
    # the shared folder is read-only; the scan's own labels are not imported: the person is clicked from scratch
    app = AnnotationApp(RELLIS_SCAN, labels_dir=tmp_path / "labels", import_labels=False)
    port = app.start(port=0)
    try:
        t0 = time.time()
        while not app.workspace.preparation(0).stage in ("ready", "failed") and time.time() - t0 < 180:
            time.sleep(0.2)
        assert app.workspace.preparation(0).stage == "ready", app.workspace.preparation(0)
        before = list(app.clients)
        with B.browser_page(f"http://127.0.0.1:{port}") as page:
            ui = B.newest_tabs(app, before)[0]
            B.wait_camera(ui, ui.home[0], page=page)
            # look at the person (2.5 m from the sensor) from behind the sensor, a little above; aim at
            # it alone: another person 10-15 m off pulls the mean of all class-17 points aside, and from
            # there an unlabelled object beside the near person hides most of its body (the mask then
            # looked like head and shoulders only, bench/click_screenshots.py)
            pts = ui.session.scan.points
            centre = pts[member & (np.linalg.norm(pts, axis=1) < 5.0)].mean(axis=0)
            away = centre[:2] / np.linalg.norm(centre[:2])
            pos = centre + np.array([-5.0 * away[0], -5.0 * away[1], 2.5])
            ui.client.camera.position, ui.client.camera.look_at = tuple(pos), tuple(centre)
            B.wait_camera(ui, pos, page=page)
            clicks, iou = _label_object(page, ui, member)
            page.screenshot(path=str(ARTIFACTS / "app_rellis_person.png"))
            # IoU here is over every class-17 point (the far person too) and counts void points in the
            # mask as errors, so it stays below the protocol's (void ignored, near person only).
            # The app's part is asserted exactly: what was shown is what gets saved.
            print(f"RELLIS person: IoU {iou:.2f} after {clicks} clicks")
            assert iou >= 0.1, (clicks, iou)
            accepted = ui.mask.copy()
            B.choose(page, "Class", f"{PERSON} person", ui._gui_class)
            rev = B.status(page)["revision"]
            page.keyboard.press("Enter")
            B.wait_status(page, lambda st: st["revision"] > rev)
            saved = read_labels(tmp_path / "labels" / "000104.label")
            assert len(saved) == len(truth)
            person = (saved & 0xFFFF) == PERSON
            assert np.array_equal(person, accepted), "the saved person is the accepted mask"
            assert _iou(person, member) == pytest.approx(iou)
            assert ((saved[~person] & 0xFFFF) == 0).all(), "only the accepted mask is labelled"
            page.wait_for_timeout(800)
            page.screenshot(path=str(ARTIFACTS / "app_rellis_labelled.png"))
    finally:
        app.stop()


def test_brush_polygon_hide_class_and_undo_through_the_page(app, demo):
    from annotator.app import _browser as B
    from annotator.app._picking import project_to_screen
    from annotator.core.geometry import points_in_polygon
    from annotator.core.labels import read_labels

    ARTIFACTS.mkdir(exist_ok=True)
    label_file = demo / "labels" / "00" / "000000.label"
    sem = _truth(demo) & 0xFFFF
    before = list(app.clients)
    with B.browser_page(f"http://127.0.0.1:{app.port}") as page:
        ui = B.newest_tabs(app, before)[0]
        B.wait_camera(ui, ui.home[0], page=page)
        s = ui.session
        start = s.labels.copy()
        # a brush stroke: three dabs on the ground with the grass class (number key), radius 1 m
        B.choose(page, "Click tool (T)", "brush", ui._gui_tool)
        ui._gui_radius.value = 1.0
        digit = app.class_keys.key_of(GRASS)
        page.keyboard.press(digit)
        B.wait_status(page, lambda st: st["message"].startswith(f"class {GRASS} "))
        ground = np.flatnonzero((sem == GRASS) & s.projection.is_owner & (s.labels == 0))
        near = ground[np.argsort(np.linalg.norm(s.scan.points[ground, :2] - [6.0, 0.0], axis=1))]
        painted = np.zeros(len(s.labels), bool)
        for dab in range(3):
            target = B.clickable_point(ui, near[dab * 40:], (sem == GRASS), page=page)
            assert target is not None, "no visible grass to brush"
            before, rev = s.labels.copy(), s.revision
            x, y = B.screen_of(page, ui, s.scan.points[target])
            page.mouse.click(x, y)
            st = B.wait_status(page, lambda st: st["revision"] > rev)
            hit = st["hit"]
            d = np.linalg.norm(s.scan.points - s.scan.points[hit], axis=1)
            expected = ui._shown_set & (d <= 1.0) & (before == 0)  # protect labelled points is on
            got = s.labels != before
            np.testing.assert_array_equal(got, expected)
            assert ((s.labels[got] & 0xFFFF) == GRASS).all()
            painted |= got
        assert painted.sum() > 30
        assert np.array_equal(read_labels(label_file) != start, painted), "the stroke is on disk"
        page.wait_for_timeout(600)
        page.screenshot(path=str(ARTIFACTS / "app_brush.png"))
        for _ in range(3):  # each dab is its own edit
            rev = s.revision
            page.keyboard.press("z")
            B.wait_status(page, lambda st: st["revision"] > rev)
        np.testing.assert_array_equal(s.labels, start)

        # a ctrl-drag stroke across the grass: the brush along the path, one edit, the camera still
        a = B.clickable_point(ui, near, (sem == GRASS), page=page)
        b = B.clickable_point(ui, near[np.linalg.norm(s.scan.points[near] - s.scan.points[a], axis=1) > 3.0],
                              (sem == GRASS), page=page)
        assert a is not None and b is not None, "no visible grass to stroke across"
        (xa, ya), (xb, yb) = B.screen_of(page, ui, s.scan.points[a]), B.screen_of(page, ui, s.scan.points[b])
        camera = tuple(ui.client.camera.position)
        rev = s.revision
        page.keyboard.down("Control")
        try:
            page.mouse.move(xa, ya)
            page.mouse.down()
            page.mouse.move(xb, yb, steps=12)
            page.wait_for_timeout(600)
            page.screenshot(path=str(ARTIFACTS / "app_stroke.png"))  # the stroke's points shown as it goes
            page.mouse.up()
        finally:
            page.keyboard.up("Control")
        B.wait_status(page, lambda st: st["revision"] > rev and "brush stroke" in st["message"])
        assert s.revision == rev + 1, "one stroke, one edit"
        assert np.allclose(ui.client.camera.position, camera, atol=1e-6), "a stroke never moves the camera"
        assert len(ui.last_stroke) >= 3
        expected = np.zeros(len(s.labels), bool)
        for hit in ui.last_stroke:
            expected |= ui._shown_set & (np.linalg.norm(s.scan.points - s.scan.points[hit], axis=1) <= 1.0)
        np.testing.assert_array_equal(s.labels != start, expected & (start == 0))
        assert ((s.labels[expected & (start == 0)] & 0xFFFF) == GRASS).all()
        page.keyboard.press("z")
        B.wait_status(page, lambda st: st["revision"] > rev + 1)
        np.testing.assert_array_equal(s.labels, start)

        # a polygon from four clicked vertices, Enter labels what is inside
        B.choose(page, "Click tool (T)", "polygon", ui._gui_tool)
        box = B.canvas_box(page)
        corners = [(0.10, 0.62), (0.40, 0.60), (0.42, 0.90), (0.08, 0.92)]
        for k, (u, v) in enumerate(corners, start=1):
            page.mouse.click(box["x"] + u * box["width"], box["y"] + v * box["height"])
            B.wait_status(page, lambda st: st["polygon"] == k)
        vertices = np.array(ui.polygon)  # where the page put them: on the clicked pixels
        px = np.array([box["width"], box["height"]])
        assert (np.abs(vertices - corners) * px).max() <= 1.5, (vertices, corners)
        rev = s.revision
        page.keyboard.press("Enter")
        B.wait_status(page, lambda st: st["revision"] > rev and st["polygon"] == 0)
        cam = ui.client.camera
        uv, front = project_to_screen(s.scan.points, cam.position, cam.wxyz, cam.fov, cam.aspect)
        expected = front & points_in_polygon(uv, vertices) & ui._shown_set & (start == 0)
        got = s.labels != start
        assert expected.sum() > 200, "the polygon should hold ground points"
        np.testing.assert_array_equal(got, expected)
        assert ((s.labels[got] & 0xFFFF) == GRASS).all()
        rev = s.revision
        page.keyboard.press("z")
        B.wait_status(page, lambda st: st["revision"] > rev)
        np.testing.assert_array_equal(s.labels, start)

        # hide a class: its points leave the view (and the clicks), showing it brings them back
        labelled = int(np.flatnonzero(start)[0]) if start.any() else None
        hide = int(start[labelled] & 0xFFFF) if labelled is not None else 0  # unlabelled when nothing is labelled
        name = f"Show {hide} {app.ontology.labels[hide]}" if hide else "Show unlabelled"
        page.get_by_text("Show classes", exact=True).click()
        page.get_by_label(name, exact=True).click()
        B.wait_status(page, lambda st: hide in st["hidden"] and st["message"].startswith("hiding"))  # (then drawn)
        members = s.scan.valid & ((s.labels & 0xFFFF) == hide)
        assert not ui._shown_set[members].any() and ui._shown_set[s.scan.valid & ~members].all()
        assert B.status(page)["shown_points"] == int((s.scan.valid & ~members).sum())
        page.get_by_label(name, exact=True).click()
        B.wait_status(page, lambda st: hide not in st["hidden"] and st["message"].startswith("showing"))
        assert ui._shown_set[s.scan.valid].all()
        B.choose(page, "Click tool (T)", "SAM click", ui._gui_tool)


def test_cold_first_click_marks_at_once_and_the_busy_indicator_says_ready(demo, tmp_path, monkeypatch):
    from annotator.app import AnnotationApp
    from annotator.app import _browser as B

    ARTIFACTS.mkdir(exist_ok=True)
    monkeypatch.setenv("ANNOTATOR_EMBEDDING_CACHE", "")  # no disk cache: this app encodes from scratch
    app = AnnotationApp(demo / "data", labels_dir=tmp_path / "labels")
    # the scan must still be encoding when the click comes, however fast this machine encodes:
    # background encodes wait until the click's mask is there (the click encodes its own window)
    paused = contextlib.ExitStack()
    paused.enter_context(app.workspace.encoding_paused())
    port = app.start(port=0)
    try:
        before = list(app.clients)
        with B.browser_page(f"http://127.0.0.1:{port}") as page:
            ui = B.newest_tabs(app, before)[0]
            B.wait_camera(ui, ui.home[0], page=page)
            st = B.status(page)
            busy = page.locator("#ann-busy").first.inner_text()
            assert st["stage"] in ("opening", "encoding"), f"the scan was ready before the page: {st}"
            assert "encoding window" in busy or "opening" in busy, busy
            sem = _truth(demo) & 0xFFFF
            target = B.clickable_point(ui, _instance_candidates(ui, sem == VEHICLE), sem == VEHICLE, page=page)
            x, y = B.screen_of(page, ui, ui.session.scan.points[target])
            page.mouse.click(x, y)
            B.wait_status(page, lambda st: st["markers"] >= 1)
            page.screenshot(path=str(ARTIFACTS / "app_busy.png"))
            st = B.wait_status(page, lambda st: st["mask_seq"] > 0, timeout=120)
            paused.close()  # now the other windows encode, and the bar ends at "ready"
            assert st["busy"] in ("ready", "") or "encoding window" in st["busy"], st["busy"]
            seen = page.evaluate("() => window.__ann.status.map(([t, s]) => [s.markers, s.mask_seq, s.busy])")
            first_marker = next(k for k, (m, seq, _) in enumerate(seen) if m >= 1)
            first_mask = next(k for k, (_, seq, _) in enumerate(seen) if seq > 0)
            assert first_marker < first_mask, "the click's marker came after its mask"
            assert "segmenting the click" in seen[first_marker][2], seen[first_marker]
            assert any("encoding window" in b for _, _, b in seen), "the encoding progress was never shown"
            B.wait_status(page, lambda st: st["busy"] == "ready", timeout=180)
            assert page.locator("#ann-busy").first.inner_text().strip().endswith("ready")
            assert ui.mask[target]
            # a second click, then Backspace: the second is taken back, the first click's mask stays
            hit = ui.prompt.clicks[0][0]  # the point the page's click hit (a neighbour of target, maybe)
            solo = app.workspace.session(0).prompt()
            first = solo.click(hit)  # the first click alone, now that every window is encoded
            solo.close()
            ground = np.flatnonzero((sem == GRASS) & ui.session.projection.is_owner)
            other = B.clickable_point(ui, ground[::50], sem == GRASS, page=page)
            B.click_point(page, ui, other)
            assert B.status(page)["positive"] == 2
            seq = B.status(page)["mask_seq"]
            page.keyboard.press("Backspace")
            st = B.wait_status(page, lambda st: st["mask_seq"] > seq)
            assert st["positive"] == 1 and st["markers"] == 1 and np.array_equal(ui.mask, first)
    finally:
        paused.close()
        app.stop()
