"""Screenshots of a day of labelling in the real app (real server, Debian chromium through Playwright).

Issue 29's closing shots and issue 25's app ones, written to ``--out`` as PNG (< 300 kB each):

  day_rellis_default_3d     RELLIS-3D 000104 as it opens: the camera over the sensor, towards the densest quarter
  day_kitti_default_3d      KITTI 004139 (objects-only labels not imported) as it opens
  day_kitti_range_image     KITTI 004139's range image view (per-channel contrast, one pixel per column)
  day_rellis_labelled_3d    RELLIS 000104 after a person labelled person, grass, tree, bush and concrete
  day_rellis_labelled_image ... the same labels on the range image
  suggest_rellis_one_click  RELLIS with grass and concrete labelled by one click each (accepted as the mask came)
  suggest_rellis_preview    ... then G: the suggestions for the rest, dimmed class colours, in 3D
  suggest_rellis_preview_image ... and on the range image
  candidates_rellis_tree    a click on the tree line: its top candidates side by side in the panel (H J K L)
  box_rellis_image          ... then a SAM box on the range image round the largest part of the grass not labelled grass

A "person" here clicks each class's largest region (bench/_protocol.py's objects_of) at its pixel
farthest from the boundary, once, and accepts it as that class, with "Protect labelled points" on.
The counts are printed; the images are for a person to look at.

    python bench/day_screenshots.py --out docs/screenshots [--only day_kitti_default_3d ...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import SHARED, save_png
from _protocol import BenchScan, farthest_from_boundary, objects_of
from annotator.app import browser as B

RELLIS = SHARED / "rellis" / "000104.bin"
KITTI = SHARED / "kitti" / "004139.bin"
PERSON, GRASS, TREE, BUSH, CONCRETE = 17, 3, 4, 19, 23


class Shots:
    """One app on one scan, one browser page on it."""

    def __init__(self, scan: Path, out: Path, only: set[str], *, ontology: str = "rellis") -> None:
        self.scan, self.out, self.only, self.ontology = scan, out, only, ontology

    def __enter__(self):
        from annotator.app import AnnotationApp

        self.app = AnnotationApp(self.scan, labels_dir=Path(tempfile.mkdtemp(prefix="day-shots-")), import_labels=False,
                                 blink=False, ontology=self.ontology)
        port = self.app.start(port=0)
        t0 = time.time()
        while self.app.workspace.preparation(0).stage not in ("ready", "failed") and time.time() - t0 < 400:
            time.sleep(0.3)
        self._page = B.browser_page(f"http://127.0.0.1:{port}")
        self.page = self._page.__enter__()
        self.ui = self.app.clients[-1]
        B.wait_camera(self.ui, self.ui.home[0])
        self.page.wait_for_function("() => window.__annPage && window.__annPage.state.installed", timeout=30000)
        return self

    def __exit__(self, *exc) -> None:
        self._page.__exit__(*exc)
        self.app.stop()

    def shot(self, name: str, settle_s: float = 2.5) -> None:
        if self.only and name not in self.only:
            return
        B.wait_scene(self.page, self.ui, timeout=120)
        time.sleep(settle_s)
        size = save_png(self.page, self.out / f"{name}.png")
        print(f"  {name}.png: {size // 1000} kB; {B.status(self.page)['message']}")

    def label_once(self, cls: int, member: np.ndarray) -> str:
        """One click at the deepest pixel of ``member``'s region, accepted as ``cls``."""
        ui, s = self.ui, self.ui.session
        proj = s.projection
        region = np.zeros(proj.shape, bool)
        on = member & proj.is_owner
        region[proj.pixel_row[on], proj.pixel_col[on]] = True
        r, c = farthest_from_boundary(region)
        ui.add_prompt(int(proj.owner[r, c]))
        iou = float((ui.mask & member).sum() / max(1, (ui.mask | member).sum()))
        ui.choose_class(cls)
        ui.accept()
        return f"{self.app.ontology.labels[cls]}: one click, mask IoU {iou:.2f}; {ui.message}"


def rellis_objects(session) -> dict[int, np.ndarray]:
    from annotator.core.labels import read_labels, semantic_of

    gt = semantic_of(read_labels(RELLIS.with_suffix(".label")))
    bs = BenchScan("rellis/000104", session.prepared, gt, ontology="rellis")
    largest: dict[int, np.ndarray] = {}
    for cls, member in objects_of(bs):  # largest first
        largest.setdefault(int(cls), member)
    return largest


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--only", nargs="*", default=[])
    args = ap.parse_args()
    reason = B.missing_requirements()
    if reason or not RELLIS.exists() or not KITTI.exists():
        sys.exit(f"day_screenshots: cannot run: {reason or 'the shared RELLIS / KITTI scans are absent'}")
    args.out.mkdir(parents=True, exist_ok=True)
    only = set(args.only)
    print("KITTI 004139")
    with Shots(KITTI, args.out, only, ontology="semantic-kitti") as k:
        k.shot("day_kitti_default_3d")
        k.page.keyboard.press("r")
        B.wait_status(k.page, lambda st: st["view"] == "image")
        k.shot("day_kitti_range_image")
    print("RELLIS 000104: the classes a person labels")
    with Shots(RELLIS, args.out, only) as r:
        r.shot("day_rellis_default_3d")
        objects = rellis_objects(r.ui.session)
        for cls in (PERSON, GRASS, TREE, BUSH, CONCRETE):
            print("  " + r.label_once(cls, objects[cls]))
        r.ui.view_3d(home=True)
        r.shot("day_rellis_labelled_3d")
        r.page.keyboard.press("r")
        B.wait_status(r.page, lambda st: st["view"] == "image")
        r.shot("day_rellis_labelled_image")
    print("RELLIS 000104: one click on grass and concrete, then the suggestions")
    with Shots(RELLIS, args.out, only) as r:
        objects = rellis_objects(r.ui.session)
        for cls in (GRASS, CONCRETE):
            print("  " + r.label_once(cls, objects[cls]))
        r.shot("suggest_rellis_one_click")
        r.page.keyboard.press("g")
        B.wait_status(r.page, lambda st: st["suggestions"]["points"] > 0, timeout=180)
        r.shot("suggest_rellis_preview")
        print(f"    {r.ui._gui_suggest_text.content}")
        r.page.keyboard.press("r")
        B.wait_status(r.page, lambda st: st["view"] == "image")
        r.shot("suggest_rellis_preview_image")
        r.page.keyboard.press("r")
        B.wait_status(r.page, lambda st: st["view"] == "3d")
        r.page.keyboard.press("g")
        tree = objects[TREE]
        proj = r.ui.session.projection
        region = np.zeros(proj.shape, bool)
        on = tree & proj.is_owner
        region[proj.pixel_row[on], proj.pixel_col[on]] = True
        row, col = farthest_from_boundary(region)
        r.ui.add_prompt(int(proj.owner[row, col]))
        B.wait_status(r.page, lambda st: len(st["previews"]) >= 2, timeout=30)
        r.shot("candidates_rellis_tree")
        print(f"    candidates: {B.status(r.page)['previews']} points, {B.status(r.page)['candidates'][:4]}")
        r.ui.discard()
        print("  " + sam_box(r, GRASS, objects[GRASS]))
        r.shot("box_rellis_image")
    return 0


def sam_box(r: Shots, cls: int, member: np.ndarray) -> str:
    """A SAM box on the range image, a pixel round the largest part of ``member`` not labelled ``cls`` yet."""
    from annotator.core.labels import semantic_of
    from annotator.regions import mask_components

    ui, s = r.ui, r.ui.session
    proj = s.projection
    h, w = proj.shape
    todo = member & (semantic_of(s.labels) != cls)
    parts = mask_components(proj.image_of(todo, fill=False), connectivity=8)
    sizes = np.bincount(parts.ravel())
    sizes[0] = 0
    rows, cols = np.nonzero(parts == sizes.argmax())
    r.page.keyboard.press("r")
    B.wait_status(r.page, lambda st: st["view"] == "image")
    ui._gui_tool.value = "SAM box"
    cam = np.asarray(ui.client.camera.position, float)
    for corner in ((max(rows.min() - 1, 0), max(cols.min() - 1, 0)), (min(rows.max() + 1, h - 1), min(cols.max() + 1, w - 1))):
        ui.add_box_corner(cam, ui.pixel_world(*corner) - cam)
    r.page.keyboard.press("f")  # fly to the mask
    B.wait_status(r.page, lambda st: "showing the mask" in st["message"])
    name = r.app.ontology.labels[cls]
    return (f"{name}: a SAM box round its largest part not labelled {name} ({int(sizes.max())} pixels): the mask "
            f"holds {int((ui.mask & todo).sum())} of its points, {int((ui.mask & ~member).sum())} others")


if __name__ == "__main__":
    raise SystemExit(main())
