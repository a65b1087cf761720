"""Browser-measured latency of the annotation app (headless chromium, software WebGL), before and after.

Per source tree (this one, and with ``--repo DIR`` an older checkout, e.g. main at 9d267dd
made with ``git archive 9d267dd | tar -x -C DIR``), in a fresh process each, without the disk
embedding cache:

- cold first click: the page is opened as soon as the server runs and a vehicle is clicked at
  once, while SAM still encodes the scan: pointerdown to the first status that shows the click's
  marker (trees without a pending marker draw it with the mask: then it is the mask time), and
  to the mask (the first mask of a freshly opened scan), and how much of the wait to the marker
  the page's main thread was blocked (stalls of over 25 ms between 5 ms timer ticks: rendering a
  frame of the scan in software WebGL blocks it, and the marker needs the next frame);
- idle frames: viser renders a frame every second even when nothing changes; the median stall
  of the page's main thread per frame, over 5 idle seconds (what any click may have to wait for);
- warm clicks, once the scan and the next one are encoded (nothing left in the background): the median time from a click on the canvas to the
  mask's status arriving (the status element is sent right after the mask's points on the same
  websocket, so its arrival bounds them);
- a stroke: a 20-step ctrl-drag with the brush across the ground, as Playwright moves the mouse
  (each step waits for the page to take it): how long the drag took, and how many of the 20
  pointer positions ended up painted (the point under each, as a click there would hit it;
  within the pixel the page rounds the position to, since at a grazing angle half a pixel is
  another ring of the ground);
- idle, how long per second the page's main thread is blocked by frames (the frames drawn
  while nothing changes times what each costs).

Usage::

    python bench/app_latency.py [--repo BEFORE_DIR] [--clicks 12] [--sam-threads 1] [--cold-target largest|ahead|unencoded]

``--sam-threads 1`` (default) leaves the second core of a 2-core machine to chromium, whose
software WebGL renders on the CPU. Ratios after/before are printed when ``--repo`` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# In-page stall detector: a 5 ms timer; a gap of over 25 ms between ticks is the main thread blocked.
STALLS_JS = """() => { window.__stalls = []; let last = performance.now();
  setInterval(() => { const now = performance.now(); if (now - last > 25) window.__stalls.push([last, now - last]); last = now; }, 5); }"""


def measure(data: Path, clicks: int, sam_threads: int, cold_target: str = "largest") -> dict:
    """Cold first click and warm click latencies of the tree on ``sys.path`` (run in a fresh process).

    ``cold_target``: the first click goes to the largest object (``largest``), to the object most
    nearly straight ahead of the start view (``ahead``: the smallest |azimuth| of its centre), or to
    the largest object whose SAM window is not encoded yet at the click (``unencoded``: the worst
    case); each time the first such object the start view shows.
    """
    from annotator.app import AnnotationApp

    try:
        from annotator.app import browser as B
    except ImportError:  # an older tree (--repo) has it under its private name only
        from annotator.app import _browser as B
    from annotator.core.labels import read_labels
    from sam_adapter import pick_view

    gt = read_labels(data / "sequences" / "00" / "labels" / "000000.label")
    inst = gt >> 16
    objects = [k for k in np.unique(inst) if k and (inst == k).sum() > 60]
    tmp = Path(tempfile.mkdtemp(prefix="app-bench-"))
    app = AnnotationApp(data, labels_dir=tmp / "labels", sam_threads=sam_threads or None)
    port = app.start(port=0)
    out: dict = {}
    try:
        with B.browser_page(f"http://127.0.0.1:{port}") as page:
            page.evaluate(STALLS_JS)
            ui = app.clients[-1]
            B.wait_camera(ui, getattr(ui, "home", ((-22.0, 0.0, 18.0),))[0], timeout=60)  # older trees: a fixed start view
            out["stage_at_first_click"] = app.workspace.preparation(0).stage
            s = ui.session
            pts = s.scan.points
            can_tell = hasattr(s.segmenter, "is_encoded")  # older trees' segmenters cannot say

            def encoded(k) -> Optional[bool]:
                """Whether object k's SAM window is encoded already (None when the tree cannot say)."""
                if not can_tell:
                    return None
                col = float(np.median(s.projection.pixel_col[(inst == k) & s.projection.is_owner]))
                view = pick_view(s.segmenter.windows(s.prepared, s.preset).views, col)
                return bool(s.segmenter.is_encoded(s.prepared, s.preset, view))

            if cold_target == "ahead":
                ranked = sorted(objects, key=lambda k: abs(np.arctan2(*pts[inst == k].mean(0)[[1, 0]])))
            elif cold_target == "unencoded":  # the worst case: the click's window still to encode, the largest such object
                if not can_tell:
                    raise RuntimeError("--cold-target unencoded: this tree's segmenter cannot say what is encoded")
                ranked = sorted(objects, key=lambda k: (encoded(k), -int((inst == k).sum())))
            else:
                ranked = sorted(objects, key=lambda k: -int((inst == k).sum()))
            for first in ranked:  # the first of them the start view shows (a point the click can hit)
                vehicle = inst == first
                idx = np.flatnonzero(vehicle & s.projection.is_owner)
                target = B.clickable_point(ui, idx[:: max(1, len(idx) // 40)], vehicle, page=page)
                if target is not None:
                    break
            else:
                raise RuntimeError("the start view shows no object to click")
            out["cold_target_azimuth_deg"] = float(np.degrees(np.arctan2(*pts[vehicle].mean(0)[[1, 0]])))
            out["cold_window_encoded"] = encoded(first)
            x, y = B.screen_of(page, ui, pts[target])
            page.mouse.click(x, y)
            st = B.wait_status(page, lambda st: st["mask_seq"] > 0, timeout=180)
            out["cold_server_marker_ms"] = st.get("marker_ms")  # click event -> marker sent (trees that send one)
            out["cold_server_mask_ms"] = st["server_ms"]
            out["cold_marker_ms"], out["cold_mask_ms"] = page.evaluate("""() => {
              const a = window.__ann, t0 = a.down[a.down.length - 1];
              let marker = null, mask = null;
              for (const [t, s] of a.status) {
                if (t < t0) continue;
                if (marker === null && ((s.markers || 0) >= 1 || s.mask_seq > 0)) marker = t - t0;
                if (mask === null && s.mask_seq > 0) mask = t - t0;
              }
              return [marker, mask]; }""")
            out["cold_marker_stalled_ms"] = page.evaluate("""(end) => {
              const t0 = window.__ann.down[window.__ann.down.length - 1];
              let ms = 0;
              for (const [t, d] of window.__stalls) ms += Math.max(0, Math.min(t + d, t0 + end) - Math.max(t, t0));
              return ms; }""", out["cold_marker_ms"])
            ui.discard()
            t0 = time.time()  # warm: this scan and the next one (prefetched) encoded, nothing in the background
            while any(app.workspace.preparation(k).stage not in ("ready", "failed") for k in (0, 1)) and time.time() - t0 < 300:
                time.sleep(0.2)
            lat, prompt_ms, missed = [], [], 0
            for k in (objects * 3)[:clicks]:
                member = inst == k
                s = ui.session
                idx = np.flatnonzero(member & s.projection.is_owner)
                target = B.clickable_point(ui, idx[:: max(1, len(idx) // 40)], member, page=page)
                if target is None:
                    continue
                try:
                    B.click_point(page, ui, target, timeout=10)
                except TimeoutError:  # the click never reached the server (seen under heavy load)
                    missed += 1
                    continue
                ms = B.last_latency_ms(page)
                if ms is not None:
                    lat.append(ms)
                    prompt_ms.append(B.status(page)["prompt_ms"])
                ui.discard()
                time.sleep(0.3)
            time.sleep(1.0)
            page.evaluate("() => { window.__stalls = []; }")
            time.sleep(5.0)
            stalls = [d for _, d in page.evaluate("() => window.__stalls")]
            out["idle_frame_stall_ms"] = statistics.median(stalls) if stalls else 0.0
            out["idle_blocked_ms_per_s"] = sum(stalls) / 5.0
            out.update(warm_median_ms=statistics.median(lat), warm_p90_ms=float(np.percentile(lat, 90)),
                       warm_prompt_ms=statistics.median(prompt_ms), warm_clicks=len(lat), missed=missed)
            out.update(stroke(page, ui, gt & 0xFFFF, B))
    finally:
        app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def stroke(page, ui, semantic: np.ndarray, B, steps: int = 20) -> dict:
    """A ``steps``-step ctrl-drag with the brush (0.5 m) across the ground of the start view: its time
    and how many of the steps' pointer positions were painted."""
    from annotator.app._picking import nearest_to_ray

    s = ui.session
    ui._gui_class.value = next(n for n in ui._gui_class.options if n.startswith("3 "))  # grass
    ui._gui_tool.value = "brush"
    ui._gui_radius.value = 0.5
    time.sleep(1.0)
    grass = np.flatnonzero((semantic == 3) & s.projection.is_owner & (s.labels == 0))
    look = np.asarray(ui.client.camera.look_at, float)
    near = grass[np.argsort(np.linalg.norm(s.scan.points[grass, :2] - look[:2], axis=1))]
    a = B.clickable_point(ui, near, semantic == 3, page=page)
    b = B.clickable_point(ui, near[np.linalg.norm(s.scan.points[near] - s.scan.points[a], axis=1) > 6.0],
                          semantic == 3, page=page)
    (xa, ya), (xb, yb) = B.screen_of(page, ui, s.scan.points[a]), B.screen_of(page, ui, s.scan.points[b])
    before = s.labels.copy()
    rev = s.revision
    t0 = time.perf_counter()
    page.keyboard.down("Control")
    try:
        page.mouse.move(xa, ya)
        page.mouse.down()
        page.mouse.move(xb, yb, steps=steps)
        page.mouse.up()
    finally:
        page.keyboard.up("Control")
    drag_s = time.perf_counter() - t0
    t1 = time.time()
    while s.revision == rev and time.time() - t1 < 60:
        time.sleep(0.05)
    applied_s = time.perf_counter() - t0
    painted = s.labels != before
    cam, box = np.asarray(ui.client.camera.position, float), B.canvas_box(page)
    wxyz, fov, aspect = ui.client.camera.wxyz, ui.client.camera.fov, ui.client.camera.aspect
    from annotator.app._picking import quat_matrix

    rot, t = quat_matrix(wxyz), np.tan(fov / 2)
    hit_steps = 0
    for k in range(1, steps + 1):  # the page rounds a pointer position to its pixel: any ray within it counts
        x, y = xa + (xb - xa) * k / steps, ya + (yb - ya) * k / steps
        hits = []
        for dx in (-0.5, 0.0, 0.5):
            for dy in (-0.5, 0.0, 0.5):
                u, v = (x + dx - box["x"]) / box["width"], (y + dy - box["y"]) / box["height"]
                d = rot @ np.array([(u - 0.5) * 2 * t * aspect, (v - 0.5) * 2 * t, 1.0])
                hits.append(nearest_to_ray(s.scan.points, s.scan.valid, cam, d, tolerance_rad=ui.app.click_tolerance_rad))
        hit_steps += any(h is not None and painted[h] for h in hits)
    ui._gui_tool.value = "SAM click"
    return {"stroke_s": drag_s, "stroke_applied_s": applied_s, "stroke_steps_painted": hit_steps, "stroke_steps": steps}


def run_tree(tree: Path, data: Path, args) -> dict:
    """``measure`` in a fresh python process importing ``annotator`` from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree), ANNOTATOR_EMBEDDING_CACHE="", OMP_NUM_THREADS="1",
               OMP_WAIT_POLICY="PASSIVE")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--data", str(data),
           "--clicks", str(args.clicks), "--sam-threads", str(args.sam_threads), "--cold-target", args.cold_target]
    done = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        sys.exit(f"the run in {tree} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", type=Path, default=None, help="the 'before' source tree (e.g. main at 9d267dd)")
    ap.add_argument("--clicks", type=int, default=12)
    ap.add_argument("--data", type=Path, default=None, help="demo folder (default: generate 2 frames)")
    ap.add_argument("--sam-threads", type=int, default=1, help="onnxruntime threads (0: every core)")
    ap.add_argument("--cold-target", choices=("largest", "ahead", "unencoded"), default="largest",
                    help="the cold click's object: the largest, the one straight ahead of the start view, "
                         "or the largest whose SAM window is still to encode (the worst case)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.data, args.clicks, args.sam_threads, args.cold_target)))
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="app-bench-data-"))
    try:
        data = args.data
        if data is None:
            sys.path.insert(0, str(REPO))
            from annotator.demo import DemoConfig, generate_demo

            data = tmp / "demo"
            generate_demo(data, DemoConfig(frames=2))
        trees = ([("before", args.repo.resolve())] if args.repo else []) + [("after", REPO)]
        results = {name: run_tree(tree, data, args) for name, tree in trees}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for name, r in results.items():
        marker = r.get("cold_server_marker_ms")
        print(f"{name:6s}: cold first click -> marker {r['cold_marker_ms']:.0f} ms (the page's main thread stalled "
              f"{r['cold_marker_stalled_ms']:.0f} ms of it; idle, each frame stalls it {r['idle_frame_stall_ms']:.0f} ms, "
              f"{r['idle_blocked_ms_per_s']:.0f} ms per second), -> mask {r['cold_mask_ms']:.0f} ms "
              f"(server: event -> marker sent {'-' if marker is None else f'{marker:.0f}'} ms, -> mask sent "
              f"{r['cold_server_mask_ms']:.0f} ms; scan {r['stage_at_first_click']} at the click, its window "
              f"{ {True: 'encoded', False: 'not encoded yet'}.get(r.get('cold_window_encoded'), 'unknown')}; target at "
              f"{r['cold_target_azimuth_deg']:.0f} deg); warm click -> mask "
              f"median {r['warm_median_ms']:.0f} ms, p90 {r['warm_p90_ms']:.0f} ms over {r['warm_clicks']} clicks "
              f"(Session.prompt median {r['warm_prompt_ms']:.0f} ms; {r['missed']} lost); a {r['stroke_steps']}-step stroke "
              f"took {r['stroke_s']:.1f} s ({r['stroke_applied_s']:.1f} s to its edit) and painted "
              f"{r['stroke_steps_painted']}/{r['stroke_steps']} of its steps; sam threads {args.sam_threads or 'all'}")
    if "before" in results:
        b, a = results["before"], results["after"]
        print("after/before: " + ", ".join(f"{k} {a[k] / b[k]:.2f}" for k in
                                           ("cold_marker_ms", "cold_mask_ms", "warm_median_ms", "idle_frame_stall_ms", "idle_blocked_ms_per_s", "stroke_s")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
