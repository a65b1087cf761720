"""Browser-measured latency of the annotation app (headless chromium, software WebGL).

Prints the median time from a click on the canvas to the mask's colours arriving (the status
element is sent right after the colours on the same websocket, so its arrival bounds them),
and the time of a scan switch whose embedding was prefetched. Usage::

    python bench/app_latency.py [--clicks 12] [--data DEMO_DIR] [--sam-threads 1]

``--sam-threads 1`` (default) leaves the second core of a 2-core machine to chromium, whose
software WebGL renders on the CPU; 0 lets onnxruntime use every core.

Also printed: ``Session.prompt`` time and the server's click-event-to-mask-sent time. The rest
is the browser: the click itself makes viser draw a frame (camera controls), and on software
WebGL one frame of the scan costs ~20-200 ms of CPU (its point count and size), which the
status update and the mask wait behind. Clicks are aimed at points on the canvas itself, not
under the control panel (a click there never reaches the scene).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clicks", type=int, default=12)
    ap.add_argument("--data", type=Path, default=None, help="demo folder (default: generate 2 frames)")
    ap.add_argument("--sam-threads", type=int, default=1, help="onnxruntime threads (0: every core)")
    ap.add_argument("--point-size", type=float, default=None, help="drawn point size, metres (default: the app's)")
    args = ap.parse_args()

    from annotator.app import AnnotationApp
    from annotator.app import _browser as B
    from annotator.core.labels import read_labels

    tmp = Path(tempfile.mkdtemp(prefix="app-bench-"))
    data = args.data
    if data is None:
        from annotator.demo import DemoConfig, generate_demo

        data = tmp / "demo"
        generate_demo(data, DemoConfig(frames=2))
    gt = read_labels(data / "sequences" / "00" / "labels" / "000000.label")
    extra = {} if args.point_size is None else {"point_size": args.point_size}
    app = AnnotationApp(data, labels_dir=tmp / "labels", sam_threads=args.sam_threads or None, **extra)
    port = app.start(port=0)
    try:
        while not (app.workspace.preparation(0).stage in ("ready", "failed")):
            time.sleep(0.2)
        with B.browser_page(f"http://127.0.0.1:{port}") as page:
            ui = app.clients[-1]
            B.wait_camera(ui, (-22.0, 0.0, 18.0))
            while not app.workspace.preparation(1).stage in ("ready", "failed"):  # the next scan's embedding, prefetched in the background
                time.sleep(0.2)
            inst = gt >> 16
            objects = [k for k in np.unique(inst) if k and (inst == k).sum() > 60]
            lat, server, total, missed = [], [], [], 0
            seen = []  # server-side click events, to tell a lost click from a slow one
            on_click = ui.on_click
            ui.on_click = lambda o, d: (seen.append(time.time()), on_click(o, d))
            for k in (objects * 3)[: args.clicks]:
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
                    print(f"lost click: server saw {len(seen)} clicks of {len(lat) + missed} sent")
                    continue
                ms = B.last_latency_ms(page)
                if ms is not None:
                    lat.append(ms)
                    st = B.status(page)
                    server.append(st["prompt_ms"])
                    total.append(st["server_ms"])
                ui.discard()
                time.sleep(0.3)
            # scan switch with a prefetched embedding: hotkey -> the new scan's status in the DOM
            page.mouse.move(5, 400)
            t0 = page.evaluate("performance.now()")
            page.keyboard.press("PageDown")
            B.wait_status(page, lambda st: st["frame"] == 1 and st["prepared"])
            t_switch = page.evaluate("""(t0) => { for (const [t, s] of window.__ann.status)
                 if (t >= t0 && s.frame === 1) return t - t0; return null; }""", t0)
            print(f"click -> mask colours (browser): median {statistics.median(lat):.0f} ms, "
                  f"p90 {np.percentile(lat, 90):.0f} ms over {len(lat)} clicks "
                  f"(server: Session.prompt median {statistics.median(server):.0f} ms, click event to mask sent "
                  f"{statistics.median(total):.0f} ms; {missed} clicks lost; "
                  f"sam threads {args.sam_threads or 'all'}, point size {app.point_size} m)")
            print(f"scan switch with prefetched embedding (browser): {t_switch:.0f} ms")
    finally:
        app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
