"""First-click masks in the real app (real server, Debian chromium through Playwright), with counts.

Three objects, one click each, where a person would click (issue #10, "What must be shown" 3):
  rellis-person  RELLIS-3D 000104, the person (class 17) nearest the sensor: the object is its
                 range-image component (bench/_protocol.py's objects_of), the click its pixel
                 farthest from the boundary (farthest_from_boundary); IoU over non-void points
                 as the protocol, and over all points.
  ouster-car     OS-1-128 pcap frame 0, the dark sedan parked along the left kerb (about 11 m away):
                 no ground truth, so the car is the points in a hand-checked box (CAR_BOX, drawn
                 from top and side views of the scan); the click is the box's pixel farthest
                 from its boundary; "IoU" is against the box.
  ouster-road    the same frame, the road point nearest (ROAD_AT) a few metres ahead of the
                 sensor; no ground truth: the mask's share of the scan's points is given.

Each click is made on the 3D canvas at the screen position of the intended point; the status
says which point the click ray hit and which candidate is shown. The same intended point is
then clicked through ``Session.prompt()`` directly, so the browser and the core can be compared.
Screenshots (3D view with the mask, then the range image view zoomed 2x on the clicked column)
go to ``--out`` as PNG < 300 kB.

    .venv/bin/python bench/click_screenshots.py --out docs/screenshots [--only car]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import SHARED, save_png
from _protocol import BenchScan, farthest_from_boundary, objects_of, point_iou
from annotator.app import browser as B

RELLIS = SHARED / "rellis" / "000104.bin"
PCAP = SHARED / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
PERSON = 17
# the sedan: x along the kerb, y its near side, z from above the road (the road there is at z -2.2 to -2.4) to its roof
CAR_BOX = ((-1.6, 2.6), (10.5, 11.6), (-2.1, -0.7))
ROAD_AT = (6.0, 0.0)  # metres ahead of the sensor, on its axis
IMAGE_ZOOM = 2.0


def _region(proj, member: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of the member points."""
    region = np.zeros(proj.shape, bool)
    idx = np.flatnonzero(member & proj.projected)
    region[proj.pixel_row[idx], proj.pixel_col[idx]] = True
    return region


def _centre_click(proj, member: np.ndarray) -> int:
    """The point of the member pixel farthest from the region's boundary (a person's click)."""
    r, c = farthest_from_boundary(_region(proj, member))
    return int(proj.owner[r, c])


def person_case(session) -> dict:
    from annotator.core.labels import read_labels, semantic_of

    gt = semantic_of(read_labels(RELLIS.with_suffix(".label")))
    bs = BenchScan("rellis/000104", session.prepared, gt, ontology="rellis")
    persons = [m for cls, m in objects_of(bs) if cls == PERSON]
    member = min(persons, key=lambda m: float(np.linalg.norm(session.scan.points[m], axis=1).mean()))
    return {"member": member, "target": _centre_click(session.projection, member), "labelled": bs.labelled,
            "object": f"person component nearest the sensor ({int(member.sum())} of {int((gt == PERSON).sum())} person points)"}


def car_case(session) -> dict:
    p, valid = session.scan.points, session.scan.valid
    member = valid.copy()
    for axis, (lo, hi) in enumerate(CAR_BOX):
        member &= (p[:, axis] >= lo) & (p[:, axis] <= hi)
    return {"member": member, "target": _centre_click(session.projection, member),
            "object": f"points in box x{CAR_BOX[0]} y{CAR_BOX[1]} z{CAR_BOX[2]} m"}


def road_case(session) -> dict:
    p, proj = session.scan.points, session.projection
    road = proj.is_owner & (p[:, 2] < -1.7)  # the road ahead lies at z -1.9 to -1.8 (the sensor ~1.9 m above it)
    d = np.hypot(p[:, 0] - ROAD_AT[0], p[:, 1] - ROAD_AT[1])
    target = int(np.flatnonzero(road)[np.argmin(d[road])])
    return {"member": None, "target": target, "object": "no ground truth"}


CASES = {"person": (RELLIS, person_case), "car": (PCAP, car_case), "road": (PCAP, road_case)}


def _camera_for(point: np.ndarray, back: float, up: float) -> np.ndarray:
    """Behind the sensor on the line to ``point`` and a little above, as a person would look at it."""
    away = point[:2] / (np.linalg.norm(point[:2]) or 1.0)
    return np.array([point[0] - back * away[0], point[1] - back * away[1], point[2] + up])


def run_case(name: str, out: Path) -> dict:
    from annotator.app import AnnotationApp

    path, make = CASES[name]
    labels = Path(tempfile.mkdtemp(prefix="click-shots-"))
    app = AnnotationApp(path, labels_dir=labels, import_labels=False, blink=False)
    port = app.start(port=0)
    try:
        t0 = time.time()
        while app.workspace.preparation(0).stage not in ("ready", "failed") and time.time() - t0 < 300:
            time.sleep(0.2)
        assert app.workspace.preparation(0).stage == "ready", app.workspace.preparation(0)
        with B.browser_page(f"http://127.0.0.1:{port}") as page:
            ui = app.clients[-1]
            B.wait_camera(ui, (-22.0, 0.0, 18.0))
            s = ui.session
            case = make(s)
            member, target = case["member"], case["target"]
            pts = s.scan.points
            look = pts[member].mean(axis=0) if member is not None else pts[target]
            back, up = {"person": (5.0, 2.5), "car": (6.0, 4.0), "road": (6.0, 5.0)}[name]
            pos = _camera_for(look, np.linalg.norm(look[:2]) + back if name == "road" else back, up)
            ui.client.camera.position, ui.client.camera.look_at = tuple(pos), tuple(look)
            B.wait_camera(ui, pos)
            if not B.on_canvas(page, ui, target):
                raise RuntimeError(f"{name}: the intended point {target} is not on the canvas")
            st = B.click_point(page, ui, target)
            page.mouse.move(5, 5)  # the pointer off the canvas: no hover in the screenshot
            hit = st["hit"]
            mask = ui.mask.copy()
            page.wait_for_timeout(1500)  # the mask cloud drawn
            row = {"case": name, "scan": str(path.relative_to(SHARED)), "object": case["object"],
                   "target": target, "hit": hit, "hit_distance_m": float(np.linalg.norm(pts[hit] - pts[target])),
                   "mask_points": int(mask.sum()), "status": st["message"],
                   "candidate": st["candidate"], "candidates": st["candidates"],
                   "valid_points": int(s.scan.valid.sum()), "camera": [round(float(v), 2) for v in pos]}
            shot = out / f"click_{name}_3d.png"
            row["png_3d"] = [shot.name, save_png(page, shot)]
            ui.view_image()
            # zoomed in on the clicked column (as a person zooms with the wheel), at the image's
            # middle row, so every row stays in view
            proj = s.projection
            world = ui.pixel_world((proj.shape[0] - 1) / 2, float(proj.pixel_col[target]))
            cam = ui.client.camera
            cam_dist = 0.5 * ui.image_size_m()[0] / (np.tan(cam.fov / 2) * cam.aspect)  # view_image's distance
            zoomed = world - np.array([cam_dist / IMAGE_ZOOM, 0.0, 0.0])
            ui.client.camera.position, ui.client.camera.look_at = tuple(zoomed), tuple(world)
            B.wait_camera(ui, zoomed)
            page.wait_for_timeout(3000)  # the range image PNG with the mask drawn
            shot = out / f"click_{name}_image.png"
            row["png_image"] = [shot.name, save_png(page, shot)]
            # the same intended click through the core, no browser
            prompt = s.prompt()
            direct = prompt.click(target)
            row["session_mask_points"] = int(direct.sum())
            row["session_candidate"] = f"{prompt.shown + 1}/{len(prompt.candidates)}: {prompt.candidates[prompt.shown].label}"
            row["browser_equals_session"] = bool(np.array_equal(direct, mask))
            # every candidate of that click, in rank order: (label, points, IoU with the object)
            row["all_candidates"] = [(c.label, int(m.sum()), round(point_iou(m, member), 3) if member is not None else None)
                                     for c in prompt.candidates for m in [s.to_points(c.mask)]]
            prompt.close()
            if member is not None:
                row["object_points"] = int(member.sum())
                row["hit_on_object"] = bool(member[hit])
                row["mask_in_object"] = int((mask & member).sum())
                row["iou"] = point_iou(mask, member)
                row["session_iou"] = point_iou(direct, member)
                if "labelled" in case:  # the protocol's IoU: void points count neither way
                    row["mask_void_points"] = int((mask & s.scan.valid & ~case["labelled"]).sum())
                    row["iou_non_void"] = point_iou(mask, member, case["labelled"])
                    row["session_iou_non_void"] = point_iou(direct, member, case["labelled"])
            row["mask_share_of_scan"] = float(mask.sum() / s.scan.valid.sum())
            return row
    finally:
        app.stop()
        shutil.rmtree(labels, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/screenshots"))
    ap.add_argument("--only", choices=sorted(CASES), help="one case only")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args()
    if not RELLIS.exists() or not PCAP.exists():
        print(f"skipped: shared data not found ({SHARED}); needs rellis/000104.bin and the OS-1-128 pcap")
        return 0
    reason = B.missing_requirements()
    if reason:
        print(f"skipped: {reason}")
        return 0
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [run_case(name, args.out) for name in ([args.only] if args.only else list(CASES))]
    for row in rows:
        print(json.dumps(row))
    print(f"\n{'case':7} {'mask':>7} {'object':>7} {'IoU':>6} {'IoU nv':>6} {'share':>6} {'hit=target':>10}  candidate")
    for r in rows:
        obj = r.get("object_points", "-")
        iou = f"{r['iou']:.3f}" if "iou" in r else "-"
        nv = f"{r['iou_non_void']:.3f}" if "iou_non_void" in r else "-"
        print(f"{r['case']:7} {r['mask_points']:>7} {obj:>7} {iou:>6} {nv:>6} {r['mask_share_of_scan']:>6.1%} "
              f"{r['hit'] == r['target']!s:>10}  {r['status']}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
