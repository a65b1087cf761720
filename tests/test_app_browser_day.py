"""A day of labelling in a real headless chromium (Playwright + Debian chromium), real server, real SAM.

What issue 29 asked to be shown through the page: a class reached by the search box, an accept
without a class that asks, message counts with "Protect labelled points", a polygon on the
range image's bottom row, a small mask filled on the range image, zoom towards the pointer, a
ctrl-drag stroke that registers every step with the thinned clouds on; and issue 25's keys:
a click's candidates picked with H J K L, a SAM box drawn on the range image, the suggestions
shown (G) and accepted (V); and the
page saying "Server stopped" when the server goes. Skips without chromium, Playwright or the
SAM model.
"""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest

from annotator.app._browser import missing_requirements

pytestmark = [pytest.mark.browser, pytest.mark.slow]
PERSON, VEHICLE, GRASS = 17, 8, 3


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

    shutil.rmtree(demo / "labels", ignore_errors=True)
    app = AnnotationApp(demo / "data", labels_dir=demo / "labels")
    app.port = app.start(port=0)
    t0 = time.time()
    while app.workspace.preparation(0).stage not in ("ready", "failed") and time.time() - t0 < 180:
        time.sleep(0.2)
    yield app
    app.stop()


@pytest.fixture
def page(app):
    from annotator.app import _browser as B

    before = list(app.clients)
    with B.browser_page(f"http://127.0.0.1:{app.port}") as page:
        ui = B.newest_tabs(app, before)[0]
        B.wait_camera(ui, ui.home[0], page=page)
        page.wait_for_function("() => window.__annPage && window.__annPage.state.installed", timeout=30000)
        yield page, ui
        ui.session.set_labels(np.zeros(len(ui.session.scan), np.uint32), author=ui.author)  # the next test starts clean


def _truth(demo):
    from annotator.core.labels import read_labels

    return read_labels(demo / "data" / "sequences" / "00" / "labels" / "000000.label")


def _centre_points(ui, member, n=80):
    s = ui.session
    idx = np.flatnonzero(member & s.projection.is_owner)
    centre = np.median(s.scan.points[idx], axis=0)
    return idx[np.argsort(np.linalg.norm(s.scan.points[idx] - centre, axis=1))][:n]


def _click_object(page, ui, member):
    from annotator.app import _browser as B

    target = B.clickable_point(ui, _centre_points(ui, member), member, page=page)
    assert target is not None, "no visible point of the object to click"
    return B.click_point(page, ui, target)


def test_a_class_by_search_an_accept_that_asks_and_counts_with_protection(page, app, demo):
    from annotator.app import _browser as B
    from annotator.core.labels import semantic_of

    page, ui = page
    s = ui.session
    truth = semantic_of(_truth(demo))
    vehicles = np.unique((_truth(demo) >> 16)[truth == VEHICLE])
    vehicle = ((_truth(demo) >> 16) == vehicles[0]) & (truth == VEHICLE)
    _click_object(page, ui, vehicle)
    assert ui.mask is not None and ui.mask.any()
    rev = s.revision
    page.keyboard.press("Enter")  # no class chosen yet: it asks, and labels nothing
    st = B.wait_status(page, lambda st: "choose a class" in st["message"])
    assert st["revision"] == rev and st["class"] is None and st["mask_points"] > 0
    page.keyboard.press("/")  # the search box: a few letters, Enter
    page.keyboard.type("veh")
    page.keyboard.press("Enter")
    st = B.wait_status(page, lambda st: "found by 'veh'" in st["message"])
    assert st["class"] == VEHICLE
    assert page.evaluate("() => document.activeElement.tagName") != "INPUT", "Enter gives the keys back"
    mask = ui.mask.copy()
    protected = np.flatnonzero(mask)[::3]
    s.assign(protected, PERSON, author="another-tab")  # labelled before: "Protect labelled points" keeps them
    rev = s.revision
    page.keyboard.press("Enter")
    st = B.wait_status(page, lambda st: st["revision"] > rev and st["message"].startswith("accept:"))
    changed = int((mask & (semantic_of(s.labels) == VEHICLE)).sum())
    assert changed == int(mask.sum()) - len(protected)
    assert f"accept: {changed} points labelled vehicle" in st["message"], st["message"]
    assert f"{len(protected)} labelled points kept (Protect labelled points)" in st["message"], st["message"]
    assert (semantic_of(s.labels[protected]) == PERSON).all()


def test_a_polygon_on_the_range_images_bottom_row_and_a_small_mask_filled(page, app, demo):
    import cv2

    from annotator.app import _browser as B
    from annotator.app import _colors as colors
    from annotator.core.labels import semantic_of

    page, ui = page
    s = ui.session
    proj = s.projection
    h, w = proj.shape
    page.keyboard.press("r")
    B.wait_status(page, lambda st: st["view"] == "image")
    B.wait_camera(ui, ui.client.camera.position, page=page)
    # a small mask: a person clicked on the range image, every one of its pixels filled on the page
    truth = semantic_of(_truth(demo))
    inst = _truth(demo) >> 16
    persons = [k for k in np.unique(inst[truth == PERSON]) if 30 < ((inst == k) & proj.is_owner).sum() < 400]
    person = (inst == persons[0]) & (truth == PERSON)
    idx = _centre_points(ui, person, 1)[0]
    r, c = int(proj.pixel_row[idx]), int(proj.pixel_col[idx])
    on_screen = lambda r, c: B.screen_of(page, ui, ui.pixel_world(r, c))  # noqa: E731 (a pixel's centre)
    ui.mask = person  # F: fly to it on the image (then every pixel of it is several screen pixels)
    page.keyboard.press("f")
    B.wait_status(page, lambda st: "showing the mask" in st["message"])
    ui.mask = None
    B.wait_camera(ui, ui.client.camera.position, page=page)
    x, y = on_screen(r, c)
    seq = B.status(page)["mask_seq"]
    page.mouse.click(x, y)
    B.wait_status(page, lambda st: st["mask_seq"] > seq)
    page.wait_for_timeout(1500)  # the range image follows the mask a moment later
    shot = cv2.cvtColor(cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    own = ui.mask & proj.is_owner
    pix = [on_screen(int(proj.pixel_row[i]), int(proj.pixel_col[i])) for i in np.flatnonzero(own)]
    rgb = np.array([shot[int(round(py)), int(round(px))] for px, py in pix], float)
    olive = np.linalg.norm(colors.lab(rgb) - colors.lab(colors.MASK_RGB), axis=1) < 30
    clicked = [k for k, i in enumerate(np.flatnonzero(own)) if i == ui.prompt.clicks[0][0]]
    olive[clicked] = True  # the click's own pixel shows the click (green)
    assert own.sum() < 600 and olive.mean() >= 0.9, (int(own.sum()), float(olive.mean()))  # an outline only: few
    page.keyboard.press("Escape")
    # a polygon whose last two vertices are on the bottom row: the bottom row is inside
    B.choose(page, "Click tool (T)", "polygon", ui._gui_tool)
    key = app.class_keys.key_of(GRASS)
    page.keyboard.press(key)
    B.wait_status(page, lambda st: st["class"] == GRASS)
    page.keyboard.press("r")  # back to 3D and to the range image again: its opening view, the bottom row in it
    B.wait_status(page, lambda st: st["view"] == "3d")
    page.keyboard.press("r")
    B.wait_status(page, lambda st: st["view"] == "image")
    B.wait_camera(ui, ui.client.camera.position, page=page)
    _, mid = ui.image_pixel_of_ray(ui.client.camera.position, B.ray_of(ui, 0.4, 0.5))
    c0 = int(np.clip(mid - 20, 0, w - 60))
    corners = [(h - 8, c0), (h - 8, c0 + 40), (h - 1, c0 + 40), (h - 1, c0)]  # the bottom row's pixels
    for k, (rr, cc) in enumerate(corners, start=1):
        x, y = on_screen(rr, cc)
        page.mouse.click(x, y + 0.3 * (on_screen(rr, cc)[1] - on_screen(rr - 1, cc)[1]))  # low in the pixel
        B.wait_status(page, lambda st: st["polygon"] == k)
    assert [v[0] for v in ui.polygon[2:]] == [float(h), float(h)], ui.polygon  # snapped to the edge
    rev = s.revision
    page.keyboard.press("Enter")
    st = B.wait_status(page, lambda st: st["revision"] > rev)
    bottom = proj.is_owner & (proj.pixel_row == h - 1) & (proj.pixel_col > c0 + 1) & (proj.pixel_col < c0 + 39)
    assert bottom.any() and (semantic_of(s.labels[bottom]) == GRASS).all(), st["message"]
    page.keyboard.press("r")
    B.wait_status(page, lambda st: st["view"] == "3d")


def test_a_sam_box_drawn_on_the_range_image(page, app, demo):
    """Two corners clicked on the page's range image: SAM's mask stays inside the box; Enter labels it."""
    from annotator.app import _browser as B
    from annotator.core.labels import semantic_of

    page, ui = page
    s = ui.session
    proj = s.projection
    vehicle = semantic_of(_truth(demo)) == VEHICLE
    page.keyboard.press("r")
    B.wait_status(page, lambda st: st["view"] == "image")
    ui.mask = vehicle  # F: fly to it on the image
    page.keyboard.press("f")
    B.wait_status(page, lambda st: "showing the mask" in st["message"])
    ui.mask = None
    B.wait_camera(ui, ui.client.camera.position, page=page)
    B.choose(page, "Click tool (T)", "SAM box", ui._gui_tool)
    page.keyboard.press(app.class_keys.key_of(VEHICLE))
    B.wait_status(page, lambda st: st["class"] == VEHICLE)
    rows, cols = proj.pixel_row[vehicle & proj.is_owner], proj.pixel_col[vehicle & proj.is_owner]
    corner, other = (int(rows.min()) - 1, int(cols.min()) - 1), (int(rows.max()) + 1, int(cols.max()) + 1)
    seq = B.status(page)["mask_seq"]
    for rr, cc in (corner, other):
        page.mouse.click(*B.screen_of(page, ui, ui.pixel_world(rr, cc)))  # the pixel's centre
    st = B.wait_status(page, lambda st: st["mask_seq"] > seq and st["box"] is not None)
    assert st["box"] == [*corner, *other], st
    inside = np.zeros(proj.shape, bool)
    inside[corner[0]:other[0] + 1, corner[1]:other[1] + 1] = True
    in_box = proj.points_in(inside)
    assert ui.mask.any() and not (ui.mask & ~in_box).any()
    rev = s.revision
    page.keyboard.press("Enter")
    B.wait_status(page, lambda st: st["revision"] > rev)
    labelled = semantic_of(s.labels) == VEHICLE
    assert (labelled & vehicle).sum() >= 0.6 * vehicle.sum() and not (labelled & ~in_box).any()
    s.undo()
    page.keyboard.press("r")
    B.wait_status(page, lambda st: st["view"] == "3d")


def test_the_wheel_zooms_towards_the_pointer(page, app):
    from annotator.app import _browser as B

    page, ui = page
    s = ui.session
    box = B.canvas_box(page)
    cam = ui.client.camera
    # a scan point on screen, off the middle (the orbit centre): the wheel there keeps it under the pointer
    uv, front = B.project_to_screen(s.scan.points, cam.position, cam.wxyz, cam.fov, cam.aspect)
    off = front & s.scan.valid & (uv[:, 0] > 0.2) & (uv[:, 0] < 0.35) & (uv[:, 1] > 0.55) & (uv[:, 1] < 0.75)
    target = B.clickable_point(ui, np.flatnonzero(off)[::50], s.scan.valid, page=page)
    assert target is not None
    point = s.scan.points[target]
    x, y = B.screen_of(page, ui, point)
    before = np.linalg.norm(np.asarray(cam.position) - point)
    page.mouse.move(x, y)
    for _ in range(4):
        page.mouse.wheel(0, -240)
        page.wait_for_timeout(150)
    page.wait_for_timeout(800)
    after = np.linalg.norm(np.asarray(ui.client.camera.position) - point)
    x2, y2 = B.screen_of(page, ui, point)
    assert after < 0.8 * before, (before, after)
    centre = (box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    drift = np.hypot(x2 - x, y2 - y)
    assert drift < 0.25 * np.hypot(x - centre[0], y - centre[1]), (drift, (x, y), (x2, y2))  # orbit-centre zoom pushes it out


def test_a_stroke_registers_every_step_with_thinned_clouds(page, app, demo):
    from annotator.app import _browser as B
    from annotator.app._picking import nearest_to_ray
    from annotator.core.labels import semantic_of

    page, ui = page
    s = ui.session
    page.evaluate("() => { window.__annPage.forceThin = true; }")  # as on a slow page, whatever this machine is
    truth = semantic_of(_truth(demo))
    B.choose(page, "Click tool (T)", "brush", ui._gui_tool)
    ui._gui_radius.value = 0.5
    page.keyboard.press(app.class_keys.key_of(GRASS))
    B.wait_status(page, lambda st: st["class"] == GRASS)
    ground = np.flatnonzero((truth == GRASS) & s.projection.is_owner)
    near = ground[np.argsort(np.linalg.norm(s.scan.points[ground, :2] - np.asarray(ui.home[1][:2]), axis=1))]
    a = B.clickable_point(ui, near, truth == GRASS, page=page)
    far = near[np.linalg.norm(s.scan.points[near] - s.scan.points[a], axis=1) > 6.0]
    b = B.clickable_point(ui, far, truth == GRASS, page=page)
    (xa, ya), (xb, yb) = B.screen_of(page, ui, s.scan.points[a]), B.screen_of(page, ui, s.scan.points[b])
    thinned = page.evaluate("() => window.__annPage.state.thinned")
    rev = s.revision
    steps = 20
    t0 = time.time()
    page.keyboard.down("Control")
    try:
        page.mouse.move(xa, ya)
        page.mouse.down()
        page.mouse.move(xb, yb, steps=steps)
        page.mouse.up()
    finally:
        page.keyboard.up("Control")
    st = B.wait_status(page, lambda st: st["revision"] > rev and "brush stroke" in st["message"])
    took = time.time() - t0
    assert page.evaluate("() => window.__annPage.state.thinned") > thinned, "the clouds were thinned while stroking"
    painted = s.labels != 0
    cam = np.asarray(ui.client.camera.position)
    box = B.canvas_box(page)
    missed = []
    for k in range(1, steps + 1):  # where the pointer was at each step (within the pixel the page rounds it to)
        x, y = xa + (xb - xa) * k / steps, ya + (yb - ya) * k / steps
        hits = [nearest_to_ray(s.scan.points, ui._shown_set, cam,
                               B.ray_of(ui, (x + dx - box["x"]) / box["width"], (y + dy - box["y"]) / box["height"]),
                               tolerance_rad=app.click_tolerance_rad)
                for dx in (-0.5, 0.0, 0.5) for dy in (-0.5, 0.0, 0.5)]
        if not any(h is not None and painted[h] for h in hits):
            missed.append(k)
    assert not missed, f"steps {missed} of {steps} left unpainted ({st['message']}; {took:.1f} s)"
    print(f"20-step stroke: {took:.1f} s, {st['message']}")
    page.evaluate("() => { window.__annPage.forceThin = false; }")
    B.choose(page, "Click tool (T)", "SAM click", ui._gui_tool)


def test_candidate_keys_and_the_suggestions_through_the_page(page, app, demo):
    from annotator.app import _browser as B
    from annotator.core.labels import semantic_of

    page, ui = page
    s = ui.session
    truth = semantic_of(_truth(demo))
    inst = _truth(demo) >> 16
    vehicle = (inst == np.unique(inst[truth == VEHICLE])[0]) & (truth == VEHICLE)
    _click_object(page, ui, vehicle)
    st = B.wait_status(page, lambda st: len(st["previews"]) >= 2, timeout=30)
    assert page.locator("#ann-candidates").first.get_attribute("data-count") == str(len(st["previews"]))
    seq = st["mask_seq"]
    page.keyboard.press("j")  # candidate 2
    st = B.wait_status(page, lambda st: st["mask_seq"] > seq)
    assert st["candidate"] == 1 and st["mask_points"] == st["previews"][1]
    seq = st["mask_seq"]
    page.keyboard.press("h")
    st = B.wait_status(page, lambda st: st["mask_seq"] > seq and st["candidate"] == 0)
    assert st["mask_points"] == st["previews"][0]
    page.keyboard.press("Escape")
    for cls in (GRASS, VEHICLE):  # part of two classes labelled: the suggestions have something to learn from
        idx = np.flatnonzero((truth == cls) & s.scan.valid)
        s.assign(idx[: len(idx) // 3], cls, author=ui.author)
    labelled = s.labels.copy()
    page.keyboard.press("g")
    st = B.wait_status(page, lambda st: st["suggestions"]["points"] > 0 and st["suggestions"]["revision"] == s.revision,
                       timeout=120)  # (those of an older revision, made after the first edit, may come first)
    got = ui.suggested
    grass = got.above(ui.threshold(), s.labels) & (semantic_of(got.labels) == GRASS)
    rev = s.revision
    page.get_by_role("button", name=f"grass {int(grass.sum())}", exact=True).click()  # that class's button
    B.wait_status(page, lambda st: st["revision"] > rev and "labelled as suggested" in st["message"])
    added = (s.labels != 0) & (labelled == 0)
    assert added.any() and (semantic_of(s.labels[added]) == GRASS).all(), "the button accepts its class only"
    page.evaluate("() => document.activeElement && document.activeElement.blur()")  # hotkeys go to the page again
    rev = s.revision
    page.keyboard.press("v")
    # the edit's own refresh can show the new revision a moment before its message: wait for both
    B.wait_status(page, lambda st: st["revision"] > rev and "labelled as suggested" in st["message"])
    assert (s.labels[labelled != 0] == labelled[labelled != 0]).all(), "suggestions never overwrite accepted labels"
    assert (s.labels != 0).sum() > (labelled != 0).sum()
    page.keyboard.press("g")
    B.wait_status(page, lambda st: not st["suggestions"]["shown"])


def test_the_page_says_server_stopped(demo, tmp_path):
    from annotator.app import AnnotationApp
    from annotator.app import _browser as B

    app = AnnotationApp(demo / "data", labels_dir=tmp_path / "labels")
    port = app.start(port=0)
    stopped = False
    try:
        with B.browser_page(f"http://127.0.0.1:{port}") as page:
            page.wait_for_function("() => window.__annPage && window.__annPage.state.installed", timeout=30000)
            assert not page.locator("#ann-disconnected").count()
            app.stop()
            stopped = True
            page.wait_for_selector("#ann-disconnected", timeout=30000)
            text = page.locator("#ann-disconnected").inner_text()
            assert "server stopped" in text.lower() and "saved" in text and "annotator serve" in text
            assert page.get_by_text("Server stopped", exact=True).count() >= 1
            assert not page.get_by_text("Connecting...", exact=True).count()
    finally:
        if not stopped:
            app.stop()
