"""Drive the app in a real headless chromium (Playwright) for tests and benchmarks.

Uses the system Debian ``chromium`` (never ``playwright install``). The helpers find where a
scan point lands on the canvas from the camera the browser reports, click it and wait for the
app's status element (``#ann-status``, JSON in ``data-json``) to show the result.
"""

from __future__ import annotations

import json
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ._picking import nearest_to_ray, project_to_screen, quat_matrix

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]
# In-page timing: pointerdown time and the time each new status (mask_seq / frame) arrives.
TIMING_JS = """
() => {
  window.__ann = {down: [], status: []};
  document.addEventListener('pointerdown', () => window.__ann.down.push(performance.now()), true);
  const el0 = document.querySelector('#ann-status');
  const seen = {v: el0 ? el0.getAttribute('data-json') : ''};
  if (seen.v) window.__ann.status.push([performance.now(), JSON.parse(seen.v)]);
  const obs = new MutationObserver(() => {
    const el = document.querySelector('#ann-status');
    if (!el) return;
    const j = el.getAttribute('data-json');
    if (j && j !== seen.v) { seen.v = j; window.__ann.status.push([performance.now(), JSON.parse(j)]); }
  });
  obs.observe(document.body, {subtree: true, childList: true, attributes: true, characterData: true});
}
"""


def missing_requirements() -> Optional[str]:
    """Why a browser run cannot happen here (no Debian chromium, no Playwright, no SAM model), or None."""
    if not Path("/usr/bin/chromium").exists():
        return "chromium not installed (apt-get install -y chromium)"
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "playwright not installed (pip install playwright)"
    try:
        from sam_adapter import locate_model

        locate_model(None, verify=False)
    except Exception as exc:
        return f"SAM model unavailable: {exc}"
    return None


@contextmanager
def browser_page(url: str, *, width: int = 1280, height: int = 800, tabs: int = 1) -> Iterator:
    """A Playwright page on ``url`` (a list of ``tabs`` pages when > 1) in a fresh headless chromium profile."""
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="ann-chromium-") as profile, sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                    headless=True, viewport={"width": width, "height": height})
        try:
            pages = list(ctx.pages[:1]) or [ctx.new_page()]
            pages += [ctx.new_page() for _ in range(tabs - 1)]
            for page in pages:
                page.goto(url)
                page.wait_for_selector("#ann-status", timeout=60000)
                page.evaluate(TIMING_JS)
            yield pages[0] if tabs == 1 else pages
        finally:
            ctx.close()


def status(page) -> dict:
    return json.loads(page.locator("#ann-status").first.get_attribute("data-json"))


def wait_status(page, pred, timeout: float = 30.0) -> dict:
    """Poll the status element until ``pred(status)`` holds; returns it."""
    t0 = time.time()
    while True:
        st = status(page)
        if pred(st):
            return st
        if time.time() - t0 > timeout:
            raise TimeoutError(f"status never matched; last: {st}")
        time.sleep(0.02)


PAGE_CAMERA_JS = ("() => { const M = window.__viserMutable; if (!M || !M.camera) return null; "
                  "return [M.messageQueue.length].concat(M.camera.position.toArray(), M.camera.quaternion.toArray()); }")


def newest_tabs(app, before, count: int = 1, timeout: float = 30.0) -> list:
    """The ``count`` tabs that connected to ``app`` since ``before`` (its tabs then), once all have:
    a page shows its status a moment before the app lists its tab."""
    t0 = time.time()
    while True:
        new = [ui for ui in list(app.clients) if ui not in before and not ui.gone()]
        if len(new) >= count:
            return new[-count:]
        if time.time() - t0 > timeout:
            raise TimeoutError(f"{len(new)} of {count} new tabs connected")
        time.sleep(0.05)


def wait_camera(ui, position, timeout: float = 10.0, page=None) -> None:
    """Wait until the server's camera is at ``position`` (after the app set it) and, with ``page``,
    until the page has applied it: no message queued and its camera still over two looks 0.15 s apart
    (the server's value changes at once; the page's when it has drawn it)."""
    t0 = time.time()
    while np.linalg.norm(np.asarray(ui.client.camera.position) - np.asarray(position)) > 1e-2:
        if time.time() - t0 > timeout:
            raise TimeoutError("browser camera never reached the requested pose")
        time.sleep(0.05)
    if page is None:
        time.sleep(0.3)
        return
    last = None
    while True:
        now = page.evaluate(PAGE_CAMERA_JS)
        if now is not None and now[0] == 0 and now == last:
            return
        if time.time() - t0 > timeout:
            raise TimeoutError(f"the page's camera never came to rest: {now}")
        last = now
        time.sleep(0.15)


def ray_of(ui, u: float, v: float) -> np.ndarray:
    """(3,) world direction of the ray through canvas position (u, v) in [0, 1] with the browser's camera."""
    cam = ui.client.camera
    t = np.tan(cam.fov / 2)
    return quat_matrix(cam.wxyz) @ np.array([(u - 0.5) * 2 * t * cam.aspect, (v - 0.5) * 2 * t, 1.0])


def wait_scene(page, ui, timeout: float = 30.0) -> None:
    """Wait until the page has applied every scene message the server sent: nothing queued, and
    a mask preview drawn exactly when the tab has one (a software-WebGL page under load lags seconds)."""
    t0 = time.time()
    while True:
        state = page.evaluate("() => { const M = window.__viserMutable; return M ? [M.messageQueue.length, "
                              "!!M.nodeRefFromName['/mask']] : [1, false]; }")
        if state == [0, ui._mask_cloud is not None]:
            return
        if time.time() - t0 > timeout:
            raise TimeoutError(f"the page never caught up with the scene: {state}")
        time.sleep(0.1)


def canvas_box(page) -> dict:
    boxes = [c.bounding_box() for c in page.locator("canvas").all()]
    boxes = [b for b in boxes if b]
    return max(boxes, key=lambda b: b["width"] * b["height"])


def screen_of(page, ui, point) -> tuple[float, float]:
    """Page pixel (x, y) where the 3D ``point`` appears with the browser's current camera."""
    cam = ui.client.camera
    uv, front = project_to_screen(np.asarray(point, np.float32)[None], cam.position, cam.wxyz, cam.fov, cam.aspect)
    assert front[0], "point is behind the camera"
    box = canvas_box(page)
    return box["x"] + uv[0, 0] * box["width"], box["y"] + uv[0, 1] * box["height"]


def clickable_point(ui, candidates: np.ndarray, wanted: np.ndarray, *, jitter: float = 0.5,
                    page=None) -> Optional[int]:
    """First candidate point index whose camera ray hits a point with ``wanted[hit]`` True (not hidden).

    The rays a little beside it (``jitter`` times the click tolerance, four directions) must hit
    wanted points too, so a click rounded to the pixel still lands on the object. With ``page``,
    the point must also be on screen and not under the control panel (the click would miss).
    """
    s = ui.session
    cam = np.asarray(ui.client.camera.position, float)
    tol = ui.app.click_tolerance_rad
    for idx in candidates:
        d = s.scan.points[idx] - cam
        d = d / np.linalg.norm(d)
        a = np.cross(d, [0.0, 0.0, 1.0])
        a = a / (np.linalg.norm(a) or 1.0)
        b = np.cross(d, a)
        rays = [d] + [d + jitter * np.tan(tol) * e for e in (a, -a, b, -b)]
        hits = [nearest_to_ray(s.scan.points, s.projection.projected, cam, r, tolerance_rad=tol) for r in rays]
        if all(h is not None and wanted[h] for h in hits) and (page is None or on_canvas(page, ui, idx)):
            return int(idx)
    return None


def on_canvas(page, ui, idx: int) -> bool:
    """Whether scan point ``idx`` appears on the 3D canvas itself (not off screen, not under the panel)."""
    try:
        x, y = screen_of(page, ui, ui.session.scan.points[idx])
    except AssertionError:  # behind the camera
        return False
    return bool(page.evaluate("([x, y]) => { const e = document.elementFromPoint(x, y); return !!e && e.tagName === 'CANVAS'; }",
                              [x, y]))


def click_point(page, ui, idx: int, *, timeout: float = 30.0) -> dict:
    """Click scan point ``idx`` on the canvas; wait for the new mask (or the tab saying it hit no
    point: the status line is cleared first, so an earlier miss's words do not count); returns the status."""
    ui.set_message("", palette=False)
    seq = wait_status(page, lambda st: st["message"] == "")["mask_seq"]
    x, y = screen_of(page, ui, ui.session.scan.points[idx])
    page.mouse.click(x, y)
    return wait_status(page, lambda st: st["mask_seq"] > seq or (st["message"] and "no point" in st["message"]),
                       timeout=timeout)


def last_latency_ms(page) -> Optional[float]:
    """Browser-side ms from the last pointerdown to the first status with a newer mask after it."""
    return page.evaluate("""() => {
      const a = window.__ann; if (!a.down.length) return null;
      const t0 = a.down[a.down.length - 1];
      let seq0 = null;
      for (const [t, s] of a.status) { if (t < t0) seq0 = s.mask_seq; }
      for (const [t, s] of a.status) { if (t >= t0 && s.mask_seq !== seq0) return t - t0; }
      return null; }""")


def choose(page, label: str, option: str, ui_handle=None, *, timeout: float = 10.0) -> None:
    """Pick ``option`` in the GUI dropdown labelled ``label`` by clicking it, as a person would.

    With ``ui_handle`` (the viser dropdown handle), waits until the server has the new value.
    """
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()
    page.evaluate("() => document.activeElement && document.activeElement.blur()")  # hotkeys go to the page again
    t0 = time.time()
    while ui_handle is not None and ui_handle.value != option:
        if time.time() - t0 > timeout:
            raise TimeoutError(f"dropdown {label!r} never reached {option!r} on the server")
        time.sleep(0.05)


def shift_drag(page, start: tuple[float, float], end: tuple[float, float], *, steps: int = 8) -> None:
    """Shift-drag a rectangle on the page from ``start`` to ``end`` (page pixels)."""
    page.keyboard.down("Shift")
    try:
        page.mouse.move(*start)
        page.mouse.down()
        page.mouse.move(*end, steps=steps)
        page.mouse.up()
    finally:
        page.keyboard.up("Shift")


def canvas_fraction(page, xy: tuple[float, float]) -> tuple[float, float]:
    """Page pixel -> (u, v) in [0, 1] of the 3D canvas (viser's screen coordinates)."""
    box = canvas_box(page)
    return (xy[0] - box["x"]) / box["width"], (xy[1] - box["y"]) / box["height"]
