"""Headroom: what a better first mask would buy in the whole-scan effort (an upper bound, not a method).

The ``ours`` labeller of ``bench/effort.py``, except on the first region holding at least
``--min-points`` wrong points (on the real scans: the largest stuff region, e.g. RELLIS's grass).
There, after its click and one candidate pick (2 actions), it accepts a mask made from the
ground truth: the object holding the click (the class's 8-connected region on the range image),
with a band of errors along its boundary, as a mask's edge errs:

- ``perfect``: the object itself;
- ``spill:q``: plus the counted points nearest outside it, ``q`` times its points;
- ``shrink:q``: less its points nearest its edge, ``q`` times its points.

Everything after that region is the shipped labeller. So each row says how exact that one mask
must be for a target (e.g. RELLIS to 90 % in 40 actions), with the rest of the tool as it is::

    .venv/bin/python bench/headroom.py [--only rellis] [--masks perfect,spill:0.05,shrink:0.1]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

import effort
from _protocol import point_iou
from splits import role

from annotator.prepared import default_preset
from annotator.segmenter import SamSegmenter, SegmenterConfig
from annotator.session import Session

MASKS = ("none",  # the shipped labeller, the baseline in the same run
         "perfect", "spill:0.05", "spill:0.1", "spill:0.2", "shrink:0.1", "shrink:0.2")
KINDS = ("none", "perfect", "spill", "shrink")


def parse_mask(text: str) -> tuple[str, float]:
    """``"spill:0.1"`` -> ("spill", 0.1); ValueError for anything but ``KINDS`` with a share in [0, 1]."""
    kind, _, share = text.partition(":")
    q = float(share or 0)
    if kind not in KINDS or not 0 <= q <= 1 or (kind in ("spill", "shrink")) != bool(share):
        raise ValueError(text)
    return kind, q


class HeadroomLabeller(effort.Labeller):
    """``ours`` with the first large region's mask given (see the module docstring)."""

    def __init__(self, *args, mask: str, min_points: int, **kw) -> None:
        super().__init__(*args, **kw)
        self.kind, self.share = parse_mask(mask)
        self.min_points = min_points
        self.given = self.kind == "none"
        self.given_iou: Optional[float] = None  # the given mask's IoU with its object

    def clicks(self, pix: np.ndarray, cls: int, size: int) -> None:
        if self.given or size < self.min_points:
            return super().clicks(pix, cls, size)
        self.given = True
        r, c, obj = self.clicked_object(pix, cls)
        mask = self.banded(obj)
        self.given_iou = point_iou(mask, obj, self.counted)
        self.spend(1, f"click class {cls} at ({r}, {c})")
        self.spend(1, f"pick the {self.kind} mask ({int(mask.sum())} points, IoU {self.given_iou:.2f})")
        self.assign(mask, cls, "accept")

    def banded(self, obj: np.ndarray) -> np.ndarray:
        """``obj`` ((N,) bool) with its boundary band spilled or shrunk by ``share`` of its points."""
        if self.kind == "perfect":
            return obj.copy()
        proj = self.proj
        inside = proj.image_of(obj, fill=False).astype(np.uint8)
        seen = proj.pixel_row >= 0
        band = np.full(len(obj), np.inf)  # pixels from the object's edge, on the side that errs
        if self.kind == "spill":
            image, pool = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 3), ~obj & self.counted & seen
        else:  # shrink
            image, pool = cv2.distanceTransform(inside, cv2.DIST_L2, 3), obj & seen
        band[seen] = image[proj.pixel_row[seen], proj.pixel_col[seen]]
        candidates = np.flatnonzero(pool)
        nearest = candidates[np.argsort(band[candidates], kind="stable")[: int(self.share * obj.sum())]]
        mask = obj.copy()
        mask[nearest] = self.kind == "spill"
        return mask


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", default="rellis", help="substring of the scan names to run")
    ap.add_argument("--masks", default=",".join(MASKS), help="the first large region's masks (see above)")
    ap.add_argument("--min-points", type=int, default=5000, help="the first region with this many wrong points gets the mask")
    ap.add_argument("--budget", type=int, default=120)
    ap.add_argument("--steps", action="store_true", help="print each run's steps")
    args = ap.parse_args()
    for mask in args.masks.split(","):
        try:
            parse_mask(mask)
        except ValueError:
            ap.error(f"--masks: {mask!r} is not none, perfect, spill:Q or shrink:Q with Q from 0 to 1")
    segmenter = SamSegmenter(SegmenterConfig())
    print("| scan | split | first mask | IoU | to 80 % | to 90 % | to 95 % | after 10 | after 30 | after 60 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for bs in effort.load_scans(2, only=args.only):
        if bs.name.startswith("kitti"):
            continue  # boxes only: no whole-scan labels to reach
        preset = default_preset(bs.scan)
        for mask in args.masks.split(","):
            session = Session(bs.prepared, label_path=Path(tempfile.gettempdir()) / "headroom.label",
                              segmenter=segmenter, preset=preset)
            effort.encoded(segmenter, bs.prepared, preset)
            labeller = HeadroomLabeller(bs, session, "ours", args.budget, mask=mask, min_points=args.min_points)
            run = labeller.label(0.95)
            iou = "-" if labeller.given_iou is None else f"{labeller.given_iou:.2f}"
            if args.steps:
                print("\n".join("      " + s for s in run.steps), file=sys.stderr)
            reached = [run.actions_to(t) for t in effort.TARGETS]
            print(f"| {bs.name} | {role(bs.name)} | {mask} | {iou} | "
                  + " | ".join("-" if a is None else str(a) for a in reached) + " | "
                  + " | ".join(f"{run.accuracy_after(n):.3f}" for n in effort.CHECKPOINTS) + " |", flush=True)


if __name__ == "__main__":
    main()
