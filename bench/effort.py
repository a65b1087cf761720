"""Whole-scan effort: how many actions a simulated labeller needs to label a scan, against polygons.

The labeller works through ``Session`` and its prompt handles, as the app does. Accuracy is the
share of the ground-truth non-void points whose semantic label is right. Until the target or
the budget (120 actions) it repeats:

1. take the largest connected error region (range image, one ground-truth class, 8-connected,
   across the seam; its size counts the points of that class it holds that are wrong);
2. ``clicks``: click the region's pixel farthest from its boundary, then up to 2 more clicks by
   the standard NoC rule against the ground-truth object holding the first click (stop at IoU
   0.85); accept as the region's class, with "protect labelled points" on or off, whichever the
   preview shows better; when the accept gained less than half the region: undo it and draw a
   polygon (below) instead;
   ``polygons``: the polygon only: at most 10 vertices round the region on the range image, the
   points inside labelled, protection on or off, whichever is better; when that gains less than
   half the region (a winding path that 10 vertices cannot follow), the polygon is undone and the
   region is drawn as two halves (its columns split at the median), each halved once more when
   needed; a region that gains nothing twice is left alone (a person moves on);
3. ``ours``: as ``clicks``, with what the tool adds: after each click the labeller looks at the
   top 4 candidates side by side and picks another when it fits the object better (IoU 0.05 or
   more; one key); a region that is a patch of an object already half right (a fix: a click's
   masks go for the whole object) or that fills 70 % of its bounding box on the range image (a
   thing) gets a SAM box instead of clicks (``Prompt.set_box``: its two corners a pixel round
   the region, 2 actions; the best of the top 4 for the region's wrong points picked as above).
   ``ours`` judges an accept by its preview, as a person does: a click's or a box's mask whose
   preview gains less than half the region is not accepted (no accept, no undo); the region then
   gets a box after its clicks (at once, without refining clicks, when the first click's mask
   gains less than a third of the region), and when the box fails too the labeller moves on to the next region
   (no polygon: ten actions for a region SAM could not get), unless the region holds
   ``POLYGON_WORTH`` (2 %) of the scan: that one first gets one polygon as above (no halves),
   since one region of a fifth of the scan left for good caps the scan. After every accept, when the suggestions
   preview (``Session.suggest()``) is right on at least 80 % of the points it would fill at the
   lowest confidence slider level of 0.3-0.9 that is (moving the slider from where it is: 1),
   it accepts them (one key), else each class of them at its lowest such level (the slider, the
   class's button under "Accept one class": the chosen class stays). As in the app, a mask comes with the class the latest
   suggestions give most of its unlabelled points (``Session.mask_class``): no class action
   when that is the region's. After each region, when the app's button counts strays
   (``Session.strays``: slivers and islands a mask's edge left in another class's surface) of
   ``MIN_STRAYS`` of the scan or more, and that much more than when it last turned them down, it
   shows them (U) and accepts them (U again) when ``STRAYS_PRECISION`` of them would be right.
   When an accept needs another class and that class is on a number key (the ten keys a fresh
   dataset of the scan's ontology gets: ``ClassKeys`` by the ontology's ``content``), ``ours``
   presses Shift and the key: the class and the accept in one action (``--no-shift-keys``: two).

Costs: click 1, accept 1, undo 1, polygon vertex 1, polygon close 1, class change 1, protection
toggle 1, candidate pick 1, box 2 (its corners), confidence slider 1, suggestions accept 1, propagate 1, strays shown 1, strays accepted 1,
Shift + a number key (class and accept) 1.

``--sequence``: a demo sequence (seed 3, held out; ``--frames`` frames) labelled as a person with
keyframes every ``--keyframes`` frames would: keyframe 0 from scratch, each later keyframe
starting from the previous one's labels carried to it (``Workspace.propagate``, one action), both
by the ``ours`` labeller to 95 %; the frames between take the keyframes' labels as batch
propagation does (``annotator.propagation.propagate_scan``, nearer keyframe first, no action) and
the labeller fixes those still below 95 %. With ``--chain`` every frame instead starts from the
one before it, labelled to 95 % and carried with the app's "Propagate to next scan" (one action).
Reported: actions per keyframe and per frame. With ``--model M.pt`` every keyframe instead starts from
the pre-label model's labels ("Pre-label scan", ``Workspace.prelabel``, one action); the frames
between take the keyframes' labels as the app saved them (the pre-labels in them included), and
where those do not reach the pre-labels a keyframe gets, as batch auto-labelling does with
person-labelled keyframes. A missing ``M.pt`` is trained first (``prelabel_model``): SalsaNext on
the fit demo seeds' frames (``splits.PRELABEL_SEEDS``), never on the sequence's own scene.
``--keyframes 1`` with a model pre-labels every frame. ``--learn EPOCHS`` starts without a model and
learns one from the sequence itself, as ``serve --learn`` does in the background: after each
keyframe but the last, SalsaNext trains EPOCHS more epochs on the keyframes labelled so far
(``learn``); every later keyframe is carried from the one before and then pre-labelled where the
carry did not reach (two actions), and the frames between are filled as with ``--model``.

``--dataset``: scans of a dataset labelled one after another without propagation (other scenes, or
frames too far apart): the fit demo frames (seed 0, frames 0 and 1), then the held-out seed 3's
frames 0 and 5, as one workspace, each by the ``ours`` labeller to 95 % or the budget. A frame's
suggestions learn from the labels the labeller left on the labelled frames nearest it
(``Workspace.dataset_samples``), so it looks at them before its first click.

Reported per scan and workflow: actions to 80/90/95 %, accuracy
after 10/30/60 actions (the accuracy is taken after every action), mIoU at the end, and per-class IoU
after 30 actions. Scans and their
roles (fit / report) come from ``bench/splits.py``.

    .venv/bin/python bench/effort.py [--only rellis] [--workflows polygons,clicks,clicks+suggest]
                                     [--budget 120] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

os.environ.setdefault("ANNOTATOR_EMBEDDING_CACHE", str(Path(tempfile.gettempdir()) / "bench-embeddings"))

from _protocol import BenchScan, farthest_from_boundary, load_scans, next_click, point_iou  # noqa: E402
from splits import PRELABEL_SEEDS, role  # noqa: E402

from annotator.app import CLASS_BUTTONS, ClassKeys, Suggested  # noqa: E402
from annotator.core.ontology import load_ontology  # noqa: E402
from annotator.core.geometry import points_in_polygon  # noqa: E402
from annotator.core.errors import AnnotatorError  # noqa: E402
from annotator.core.labels import semantic_of  # noqa: E402
from annotator.regions import mask_components  # noqa: E402
from annotator.segmenter import SamSegmenter, SegmenterConfig  # noqa: E402
from annotator.prepared import default_preset  # noqa: E402
from annotator.session import Edit, Session  # noqa: E402

WORKFLOWS = ("polygons", "clicks", "ours")
CHOICES = 4  # candidates the app shows side by side
TARGETS = (0.80, 0.90, 0.95)
CHECKPOINTS = (10, 30, 60)
MAX_REFINE = 2
STOP_IOU = 0.85
MAX_VERTICES = 10
SUGGEST_LEVELS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)  # where the labeller sets the app's confidence slider (0.3-0.99)
SLIDER_START = 0.6  # the app's
FIX_RIGHT = 0.5  # a region is a fix when its object is this much right already ...
BOX_FILL = 0.7  # ... and a thing when it fills this much of its bounding box: both get a box first (chosen on the fit scans)
HOPELESS_GAIN = 1 / 3  # a first click whose mask gains less than this share of its region: a box, no refining clicks (fit scans)
SUGGEST_PRECISION = 0.8  # the share of a suggestions preview that must be right for ``ours`` to accept it
STRAYS_PRECISION = 0.8  # ... and of the strays preview
POLYGON_WORTH = 0.02  # ``ours`` draws a polygon round a region no click or box gets when it holds this share of the scan
MIN_STRAYS = 0.01  # ``ours`` looks at the strays (U) when the panel counts this share of the scan (0: never)
SHIFT_KEYS = True  # ``ours`` accepts as a keyed class with Shift + its number key (one action, not two)
PRELABEL_FRAMES = 10  # ``--model``: frames of each fit demo seed the missing model trains on ...
PRELABEL_EPOCHS = 20  # ... and its epochs over them


@dataclass
class Run:
    """One simulated labeller on one scan: its actions, accuracy curve and what each step did."""

    scan: str
    workflow: str
    curve: list[tuple[int, float]] = field(default_factory=list)
    steps: list[str] = field(default_factory=list)
    per_class_30: dict[int, float] = field(default_factory=dict)
    miou: float = 0.0
    suggest_s: list[float] = field(default_factory=list)

    def actions_to(self, target: float) -> Optional[int]:
        return next((a for a, acc in self.curve if acc >= target), None)

    def accuracy_after(self, actions: int) -> float:
        return max([acc for a, acc in self.curve if a <= actions], default=0.0)


class Labeller:
    """A simulated person labelling one scan through a ``Session`` (see the module docstring)."""

    def __init__(self, bs: BenchScan, session: Session, workflow: str, budget: int) -> None:
        self.bs, self.session, self.workflow, self.budget = bs, session, workflow, budget
        proj = bs.projection
        self.proj = proj
        self.counted = bs.labelled
        self.gt = np.where(self.counted, bs.gt & 0xFFFF, 0).astype(np.int64)
        self.gt_pix = np.where(proj.filled, self.gt[np.where(proj.filled, proj.owner, 0)], 0)
        self.counted_pix = proj.image_of(self.counted, fill=False)
        self.actions, self.current_class, self.protect, self.confidence = 0, None, False, SLIDER_START
        self.strays_rejected = 0  # strays counted when the labeller last turned them down
        self.given_up = np.zeros(proj.shape, bool)  # pixels of regions that gained nothing twice
        self.failures: dict[tuple, int] = {}
        self.run = Run(bs.name, workflow)
        self.run.curve.append((0, self.accuracy()))
        self.keyed = set(keyed_classes(bs.ontology)) if workflow == "ours" and SHIFT_KEYS else set()

    # -- scoring ------------------------------------------------------------------------
    def right(self, labels: Optional[np.ndarray] = None) -> np.ndarray:
        labels = self.session.labels if labels is None else labels
        return self.counted & (semantic_of(labels).astype(np.int64) == self.gt)

    def accuracy(self) -> float:
        return float(self.right().sum() / max(1, self.counted.sum()))

    def class_ious(self) -> dict[int, float]:
        pred = semantic_of(self.session.labels).astype(np.int64)
        out = {}
        for c in np.unique(self.gt[self.counted]):
            tp = np.sum(self.counted & (pred == c) & (self.gt == c))
            union = np.sum(self.counted & ((pred == c) | (self.gt == c)))
            out[int(c)] = float(tp / union) if union else 0.0
        return out

    def spend(self, n: int, what: str) -> None:
        """Count an action done (its edit made already): the accuracy is recorded after each."""
        self.actions += n
        self.run.steps.append(f"{self.actions:>3} {what}")
        self.record()

    def record(self) -> None:
        self.run.curve.append((self.actions, self.accuracy()))
        if self.actions >= 30 and not self.run.per_class_30:
            self.run.per_class_30 = self.class_ious()

    # -- the loop -----------------------------------------------------------------------
    def label(self, target: float) -> Run:
        if self.workflow == "ours":  # labels carried here, or other frames labelled: suggestions first
            self.maybe_accept_suggestions()
            self.record()
        while self.actions < self.budget and self.accuracy() < target:
            region = self.largest_error_region()
            if region is None:
                break
            pix, cls, size = region
            before = int(self.right().sum())
            if self.workflow == "polygons":
                self.polygons(pix, cls, size)
            elif self.workflow == "ours" and (self.is_fix(pix, cls) or self.fills_box(pix)):  # a box first
                if not self.boxed(pix, cls, size):
                    self.move_on(pix, cls, size)
            else:
                self.clicks(pix, cls, size)
            if self.workflow == "ours":
                self.maybe_accept_suggestions()
                self.maybe_clean_strays()
            if int(self.right().sum()) <= before:
                key = (cls, int(pix.sum()), tuple(np.argwhere(pix)[0]))
                self.failures[key] = self.failures.get(key, 0) + 1
                if self.failures[key] >= 2:
                    self.given_up |= pix
        self.run.miou = float(np.mean(list(self.class_ious().values())))
        wrong = self.counted & ~self.right()
        self.run.steps.append("    left wrong, by class (unlabelled / labelled otherwise): " + ", ".join(
            f"{c}: {int((wrong & (self.gt == c) & (self.session.labels == 0)).sum())}/"
            f"{int((wrong & (self.gt == c) & (self.session.labels != 0)).sum())}" for c in np.unique(self.gt[wrong])))
        if not self.run.per_class_30:
            self.run.per_class_30 = self.class_ious()
        return self.run

    def largest_error_region(self) -> Optional[tuple[np.ndarray, int, int]]:
        """(H, W) pixels, class and wrong-point count of the largest error region."""
        proj = self.proj
        wrong = self.counted & ~self.right()
        wrong_pix = proj.image_of(wrong, fill=False) & self.counted_pix & ~self.given_up
        best = None
        for cls in np.unique(self.gt_pix[wrong_pix]):
            comp = mask_components(wrong_pix & (self.gt_pix == cls), connectivity=8)
            idx = np.flatnonzero(wrong & (self.gt == cls) & proj.projected)
            sizes = np.bincount(comp[proj.pixel_row[idx], proj.pixel_col[idx]], minlength=comp.max() + 1)
            sizes[0] = 0
            k = int(np.argmax(sizes))
            if sizes[k] and (best is None or sizes[k] > best[2]):
                best = (comp == k, int(cls), int(sizes[k]))
        return best

    # -- one region -----------------------------------------------------------------------
    def clicked_object(self, pix: np.ndarray, cls: int) -> tuple[int, int, np.ndarray]:
        """The region's click pixel (row, col: farthest from its boundary) and the (N,) bool
        points of the ground-truth object holding it (the class's 8-connected component)."""
        r, c = farthest_from_boundary(pix)
        comp = mask_components(self.gt_pix == cls, connectivity=8)
        return r, c, self.proj.points_in(comp == comp[r, c]) & (self.gt == cls)

    def clicks(self, pix: np.ndarray, cls: int, size: int) -> None:
        proj, session = self.proj, self.session
        r, c, obj = self.clicked_object(pix, cls)
        obj_pix = proj.image_of(obj, fill=False)
        prompt = session.prompt()
        try:
            mask = prompt.click(int(proj.owner[r, c]))
            self.spend(1, f"click class {cls} at ({r}, {c})")
            mask = self.maybe_choose(prompt, mask, obj)
            hopeless = self.workflow == "ours" and self.preview_gain(mask, cls) < HOPELESS_GAIN * size
            for _ in range(0 if hopeless else MAX_REFINE):  # (a person sees the mask is far off: a box next)
                if point_iou(mask, obj, self.counted) >= STOP_IOU:
                    break
                nxt = next_click(obj_pix, proj.image_of(mask, fill=False), self.counted_pix)
                if nxt is None:
                    break
                (rr, cc), positive = nxt
                mask = prompt.click(int(proj.owner[rr, cc]), positive=positive)
                self.spend(1, f"{'positive' if positive else 'negative'} click")
                mask = self.maybe_choose(prompt, mask, obj)
            if self.workflow == "ours" and self.preview_gain(mask, cls) < 0.5 * size:
                self.run.steps.append("    (the preview gains less than half the region: not accepted)")
                if not self.boxed(pix, cls, size):
                    self.move_on(pix, cls, size)
                return
            before = int(self.right().sum())
            edit = self.assign(mask, cls, "accept")
            gained = int(self.right().sum()) - before
            if gained < 0.5 * size:
                if edit.size:  # (an accept that changed nothing leaves nothing to undo)
                    session.undo()
                    self.spend(1, f"undo (gained {gained} of {size})")
                self.polygons(pix, cls, size)
        finally:
            prompt.close()

    def move_on(self, pix: np.ndarray, cls: int, size: int) -> None:
        """``ours``: leave a region no click or box gets (a polygon round it costs ten actions for a
        few hundred points; the next region is the better use of them), unless it holds
        ``POLYGON_WORTH`` of the scan: a person draws a polygon round that one first, and leaves
        it only when the polygon gets less than half of it too (no halves: ten actions each)."""
        if size >= POLYGON_WORTH * self.counted.sum():
            self.run.steps.append("    (too large to leave: a polygon)")
            before = int(self.right().sum())
            self.polygon(pix, cls)  # kept either way: with the better protection it loses nothing
            if int(self.right().sum()) - before >= 0.5 * size:
                return
        self.given_up |= pix
        self.run.steps.append("    (moved on to the next region)")

    def is_fix(self, pix: np.ndarray, cls: int) -> bool:
        """Whether the region is a patch of an object that is ``FIX_RIGHT`` right already (a click's
        masks go for the whole object: a box suits it better)."""
        _, _, obj = self.clicked_object(pix, cls)
        return bool(self.right()[obj].mean() >= FIX_RIGHT) if obj.any() else False

    @staticmethod
    def fills_box(pix: np.ndarray) -> bool:
        """Whether the region fills ``BOX_FILL`` of its bounding box on the range image (a thing a
        box holds, not a winding stretch of ground)."""
        box = bounding_box(pix)
        return box is not None and pix.sum() >= BOX_FILL * (box[2] - box[0] + 1) * (box[3] - box[1] + 1)

    def boxed(self, pix: np.ndarray, cls: int, size: int) -> bool:
        """``ours``: a SAM box round the region (its two corners on the range image, a pixel out);
        the labeller picks among the top candidates for the region's wrong points (the object's
        right ones do not count) and accepts unless the preview gains less than half the region.
        Returns whether it accepted. A region across the seam gets no box."""
        box = bounding_box(pix)
        if box is None:
            return False
        h, w = pix.shape
        prompt = self.session.prompt()
        try:
            mask = prompt.set_box((max(0, box[0] - 1), max(0, box[1] - 1)), (min(h - 1, box[2] + 1), min(w - 1, box[3] + 1)))
        except AnnotatorError:
            prompt.close()
            return False
        self.spend(2, "box (two corners)")
        try:
            right = self.right()
            todo = self.proj.points_in(pix) & (self.gt == cls) & ~right
            mask = self.maybe_choose(prompt, mask, todo, self.counted & ~((self.gt == cls) & right))
            if self.preview_gain(mask, cls) < 0.5 * size:
                self.run.steps.append("    (the preview gains less than half the region: not accepted)")
                return False
            self.assign(mask, cls, "accept")
            return True
        finally:
            prompt.close()

    def maybe_choose(self, prompt, mask: np.ndarray, obj: np.ndarray, counted: Optional[np.ndarray] = None) -> np.ndarray:
        """``ours``: pick the best of the top candidates when it beats the shown one by 0.05 IoU
        (over the ``counted`` points: default the labelled ones)."""
        if self.workflow != "ours" or len(prompt.candidates) < 2:
            return mask
        counted = self.counted if counted is None else counted
        ious = [point_iou(prompt.candidate_points(k), obj, counted) for k in range(min(CHOICES, len(prompt.candidates)))]
        best = int(np.argmax(ious))
        if best == 0 or ious[best] < ious[0] + 0.05:
            return mask
        self.spend(1, f"pick candidate {best + 1} ({prompt.candidates[best].label}, IoU {ious[0]:.2f} -> {ious[best]:.2f})")
        return prompt.choose(best)

    def preview_scores(self, mask: np.ndarray, cls: int) -> dict[bool, int]:
        """Points right after labelling ``mask`` as ``cls``, with protection off and on (what the preview shows)."""
        labels = self.session.labels
        score = {}
        for protect in (False, True):
            trial = labels.copy()
            take = mask & ((semantic_of(labels) == 0) if protect else True)
            trial[take] = cls
            score[protect] = int(self.right(trial).sum())
        return score

    def preview_gain(self, mask: np.ndarray, cls: int) -> int:
        """Points an accept of ``mask`` as ``cls`` would make right, with the better protection."""
        return max(self.preview_scores(mask, cls).values()) - int(self.right().sum())

    def assign(self, mask: np.ndarray, cls: int, what: str) -> Edit:
        """Label ``mask`` as ``cls`` with protection on or off, whichever leaves more points right;
        returns the session's edit (empty when no label changed)."""
        score = self.preview_scores(mask, cls)
        protect = score[True] > score[False] if score[True] != score[False] else self.protect
        chosen = self.session.mask_class(mask) if self.workflow == "ours" else None
        if chosen is not None and chosen != self.current_class:  # the app chooses the suggestions' class for a mask
            gain = "saved a class action" if chosen == cls else \
                "cost a class action" if self.current_class == cls else "no difference"
            self.run.steps.append(f"    (class {chosen} from the suggestions: {gain})")
            self.current_class = chosen
        shift_key = self.current_class != cls and cls in self.keyed  # the class and the accept in one key
        if self.current_class != cls and not shift_key:
            self.spend(1, f"class {cls}")
        self.current_class = cls
        if protect != self.protect:
            self.protect = protect
            self.spend(1, f"protection {'on' if protect else 'off'}")
        edit = self.session.assign(mask, cls, 0, protect=protect)
        prefix = f"shift + key: class {cls}, " if shift_key else ""
        self.spend(1, f"{prefix}{what} {int(mask.sum())} points")
        return edit

    def polygons(self, pix: np.ndarray, cls: int, size: int, depth: int = 0) -> None:
        """A polygon round the region; when it gains less than half the region, undone and the
        region drawn as two halves (twice at most)."""
        before = int(self.right().sum())
        edit = self.polygon(pix, cls)
        gained = int(self.right().sum()) - before
        if gained >= 0.5 * size or depth >= 2 or pix.sum() < 8:
            return
        if edit.size:  # (a polygon that changed nothing leaves nothing to undo)
            self.session.undo()
            self.spend(1, f"undo polygon (gained {gained} of {size})")
        for half in split_columns(pix):
            wrong = self.counted & ~self.right() & (self.gt == cls) & self.proj.points_in(half)
            if wrong.any():
                self.polygons(half, cls, int(wrong.sum()), depth + 1)

    def polygon(self, pix: np.ndarray, cls: int) -> Edit:
        """At most 10 vertices round the region on the range image; the points inside get ``cls``."""
        vertices = polygon_around(pix)
        self.spend(len(vertices), f"{len(vertices)} polygon vertices")
        proj = self.proj
        rc = np.stack([proj.pixel_row, proj.pixel_col], axis=1).astype(np.float64) + 0.5
        mask = (proj.pixel_row >= 0) & points_in_polygon(rc, vertices)
        return self.assign(mask, cls, "polygon close,")

    def maybe_accept_suggestions(self) -> None:
        """Accept the suggestions when the preview is mostly right: all of them (one key) at the
        lowest confidence of ``SUGGEST_LEVELS`` where at least ``SUGGEST_PRECISION`` of the points
        they fill are right, else each class at the lowest level where its suggestions are (the
        class's button, which leaves the chosen class as it is); moving the confidence slider costs one action."""
        t = time.perf_counter()
        labels, confidence = self.session.suggest()
        self.run.suggest_s.append(time.perf_counter() - t)
        right = semantic_of(labels).astype(np.int64) == self.gt
        open_ = (semantic_of(self.session.labels) == 0) & (labels != 0) & self.counted
        shown = open_ & (confidence >= SUGGEST_LEVELS[0])
        if shown.sum() < 0.01 * self.counted.sum():
            return
        self.run.steps.append(f"    (suggestions: {int(shown.sum())} points, {right[shown].mean():.2f} right, "
                              f"{self.run.suggest_s[-1]:.1f} s)")
        level = self.lowest_level(open_, confidence, right, 0.01)
        if level is not None:
            self.slide_to(level)
            edit = self.session.accept_suggestions(labels, confidence, min_confidence=level)
            self.spend(1, f"accept {edit.size} suggestions at confidence {level}")
            return
        for cls in np.unique(semantic_of(labels[shown])):
            mine = open_ & (semantic_of(labels) == cls)
            level = self.lowest_level(mine, confidence, right, 0.005)
            if level is None:
                continue
            self.slide_to(level)
            if not self.has_button(labels, confidence, int(cls)) and self.current_class != cls:  # then B
                self.current_class = int(cls)
                self.spend(1, f"class {cls}")
            edit = self.session.accept_suggestions(labels, confidence, min_confidence=level, semantic=int(cls))
            self.spend(1, f"accept {edit.size} suggestions of class {cls} at confidence {level}")

    def maybe_clean_strays(self) -> None:
        """``ours``: when the panel counts strays of ``MIN_STRAYS`` of the scan or more (and that much
        more than when it last turned them down), look at them (U, 1 action) and accept them (U again,
        1) when ``STRAYS_PRECISION`` of them would be right; else the next click drops the preview."""
        if not MIN_STRAYS:
            return
        strays = self.session.strays()
        least = MIN_STRAYS * self.counted.sum()
        if len(strays) < least or len(strays) < self.strays_rejected + least:
            return
        self.spend(1, f"show the strays ({len(strays)} points)")
        counted = self.counted[strays.indices]
        right = (semantic_of(strays.after).astype(np.int64) == self.gt[strays.indices])[counted]
        if not right.size or right.mean() < STRAYS_PRECISION:
            self.strays_rejected = len(strays)
            self.run.steps.append(f"    (strays {right.mean() if right.size else 0:.2f} right: not accepted)")
            return
        edit = self.session.accept_strays(strays)
        self.strays_rejected = 0
        self.spend(1, f"accept {edit.size} strays ({right.mean():.2f} right)")

    def has_button(self, labels: np.ndarray, confidence: np.ndarray, cls: int) -> bool:
        """Whether the app's "Accept one class" has a button for ``cls`` at the slider's level (it
        has one for each of the ``CLASS_BUTTONS`` classes suggested most)."""
        suggested = Suggested(self.session.revision, labels, confidence)
        return cls in list(suggested.counts(self.confidence, self.session.labels))[:CLASS_BUTTONS]

    def lowest_level(self, open_: np.ndarray, confidence: np.ndarray, right: np.ndarray, share: float
                     ) -> Optional[float]:
        """The lowest confidence level whose suggestions (of ``open_`` points) fill at least
        ``share`` of the scan and are right on ``SUGGEST_PRECISION`` of them, or None."""
        for level in SUGGEST_LEVELS:
            fill = open_ & (confidence >= level)
            if fill.sum() >= share * self.counted.sum() and right[fill].mean() >= SUGGEST_PRECISION:
                return level
        return None

    def slide_to(self, level: float) -> None:
        if level != self.confidence:
            self.confidence = level
            self.spend(1, f"confidence slider to {level}")


def keyed_classes(ontology: Optional[str]) -> list[int]:
    """The classes on the app's number keys in a fresh dataset of ``ontology`` (none without one)."""
    if ontology is None:
        return []
    o = load_ontology(ontology)
    return list(ClassKeys(list(o.labels), {}, o.content).keys().values())


def bounding_box(pix: np.ndarray) -> Optional[tuple[int, int, int, int]]:
    """(row0, col0, row1, col1) of a pixel region, None when it spans more than half the columns
    (across the seam: no box on the image holds it)."""
    rows, cols = np.nonzero(pix)
    if cols.max() - cols.min() > pix.shape[1] // 2:
        return None
    return int(rows.min()), int(cols.min()), int(rows.max()), int(cols.max())


def _unseamed(pix: np.ndarray) -> int:
    """Column shift that puts an empty column at the left edge (nothing then crosses the seam)."""
    cols = np.flatnonzero(~pix.any(axis=0))
    return 0 if not len(cols) else -int(cols[0])


def split_columns(pix: np.ndarray) -> list[np.ndarray]:
    """The region's two halves, split at the median column of its pixels (seam-aware)."""
    shift = _unseamed(pix)
    rolled = np.roll(pix, shift, axis=1)
    cut = int(np.median(np.nonzero(rolled)[1]))
    left = rolled.copy()
    left[:, cut:] = False
    return [np.roll(part, -shift, axis=1) for part in (left, rolled & ~left)]


def polygon_around(pix: np.ndarray) -> np.ndarray:
    """(K <= 10, 2) (row, col) vertices of a polygon round the largest part of a pixel region, as a
    person would draw it on the range image (a pixel outside the region, rolled off the seam)."""
    h, w = pix.shape
    shift = _unseamed(pix)
    rolled = np.roll(pix, shift, axis=1).astype(np.uint8)
    grown = cv2.dilate(rolled, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(grown, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=cv2.contourArea)
    eps, poly = 0.5, contour
    while len(poly) > MAX_VERTICES:
        poly = cv2.approxPolyDP(contour, eps, True)
        eps *= 1.3
    xy = poly.reshape(-1, 2).astype(np.float64)
    rows, cols_ = xy[:, 1] + 0.5, (xy[:, 0] - shift) % w + 0.5
    if len(xy) < 3:  # a one-pixel region: a small triangle round it
        r, c = rows[0], cols_[0]
        return np.array([[r - 1, c - 1], [r - 1, c + 1], [r + 1, c]])
    return np.stack([rows, cols_], axis=1)


# ---------------------------------------------------------------- reporting
def table(runs: list[Run]) -> str:
    head = ("| scan | split | workflow | to 80 % | to 90 % | to 95 % | after 10 | after 30 | after 60 | mIoU at end |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for r in runs:
        to = [r.actions_to(t) for t in TARGETS]
        rows.append(f"| {r.scan} | {role(r.scan)} | {r.workflow} | " + " | ".join(str(a) if a is not None else "-" for a in to)
                    + " | " + " | ".join(f"{r.accuracy_after(a):.3f}" for a in CHECKPOINTS) + f" | {r.miou:.3f} |")
    return "\n".join([head] + rows)


def class_table(runs: list[Run], names: dict[str, dict[int, str]]) -> str:
    out = []
    for r in runs:
        cells = ", ".join(f"{names.get(r.scan, {}).get(c, c)} {v:.2f}" for c, v in sorted(r.per_class_30.items(), key=lambda kv: -kv[1]))
        out.append(f"- {r.scan} ({role(r.scan)}) {r.workflow}: {cells}")
    return "\n".join(out)


def encoded(segmenter, prepared, preset: str) -> None:
    """Every SAM window of a scan encoded and its geometry prepared, as the app does before a click."""
    for k in segmenter.encode_order(prepared, preset):
        segmenter.encode_view(prepared, preset, k)
    segmenter.prepare_geometry(prepared, preset)


def prelabel_model(path: Path) -> Path:
    """The ``--model`` file; when missing, SalsaNext (``annotator train``'s defaults, ``PRELABEL_EPOCHS``
    epochs, seed 0) trained on every frame of the fit demo seeds (``splits.PRELABEL_SEEDS``) and written there."""
    if path.exists():
        return path
    from annotator.demo import DemoConfig, generate_demo
    from annotator.prelabel import TrainConfig, labelled_frames, train

    onto = load_ontology("rellis")
    frames = []
    for seed in PRELABEL_SEEDS:
        root = Path(tempfile.gettempdir()) / f"effort_prelabel_seed{seed}"
        if not (root / "sequences" / "00" / "velodyne" / f"{PRELABEL_FRAMES - 1:06d}.bin").exists():
            generate_demo(root, DemoConfig(frames=PRELABEL_FRAMES, seed=seed))
        frames += labelled_frames(root, "rxyzn", onto)
    print(f"training {path} on {len(frames)} frames of demo seeds {', '.join(map(str, PRELABEL_SEEDS))}", file=sys.stderr)
    train(frames, [], TrainConfig(epochs=PRELABEL_EPOCHS, seed=0), onto, path,
          log=lambda line: print("  " + line, file=sys.stderr))
    return path


def learn(ws, root: Path, labels_dir: Path, model: Path, epochs: int) -> None:
    """``--learn``: one round of what ``serve --learn`` runs in the background, ``epochs`` more
    epochs (``annotator train``'s defaults, seed 0, resumed) over the frames labelled so far."""
    from annotator.prelabel import TrainConfig, labelled_frames, read_checkpoint, train

    ws.save_all()  # the label files are what the learner reads
    onto = load_ontology("rellis")
    frames = labelled_frames(root, "rxyzn", onto, labels_dir=labels_dir)
    done = int(read_checkpoint(model)["epoch"]) if model.exists() else 0
    print(f"  learning: {len(frames)} labelled frames, epochs {done + 1}-{done + epochs}", file=sys.stderr)
    train(frames, [], TrainConfig(epochs=done + epochs, seed=0), onto, model, resume=model.exists(), log=lambda _: None)


def sequence(args, segmenter) -> None:
    """The ``--sequence`` mode (see the module docstring)."""
    from annotator.cli import main as cli
    from annotator.io import load_scan
    from annotator.propagation import keyframe_points, propagate_scan
    from annotator.workspace import Workspace

    root = Path(tempfile.gettempdir()) / f"effort_seq3_{args.frames}"
    if not (root / "sequences" / "00" / "velodyne" / f"{args.frames - 1:06d}.bin").exists():
        cli(["demo-data", str(root), "--frames", str(args.frames), "--seed", "3"])
    labels_dir = Path(tempfile.mkdtemp(prefix="effort-seq-"))
    model = prelabel_model(Path(args.model)) if args.model else None
    learned = labels_dir.parent / f"{labels_dir.name}-learned.pt"  # --learn: absent until the first round
    ws = Workspace(root, labels_dir=labels_dir, segmenter=segmenter, autosave=True,
                   prelabel_model=model or (learned if args.learn else None))
    keys = list(range(0, len(ws), args.keyframes))
    actions: dict[int, int] = {}
    accuracy: dict[int, float] = {}
    carried_accuracy: dict[int, float] = {}

    def bench_scan(i: int) -> BenchScan:
        truth = semantic_of(load_scan(ws.frames[i].scan_path).labels)
        return BenchScan(f"demo-seq3/{i:06d}", ws.session(i).prepared, truth, ontology="rellis")

    def label(i: int, start: int) -> None:
        s = ws.session(i)
        encoded(segmenter, s.prepared, s.preset)
        labeller = Labeller(bench_scan(i), s, "ours", args.budget + start)
        labeller.actions = start
        run = labeller.label(0.95)
        actions[i], accuracy[i] = run.curve[-1][0], run.curve[-1][1]
        print(f"  frame {i}: {actions[i]} actions, accuracy {accuracy[i]:.3f}", file=sys.stderr)
        if args.steps:
            print("\n".join("      " + step for step in run.steps), file=sys.stderr)

    if args.chain:
        return chain(ws, bench_scan, label, actions, accuracy, carried_accuracy)
    for n, k in enumerate(keys):
        done = []  # the person's actions on this keyframe before the labeller's
        if model is None and n:
            ws.propagate(keys[n - 1], k)  # carry the last keyframe here
            done.append(f"carried from {keys[n - 1]}")
        if ws.prelabeler() is not None:
            ws.prelabel(k)  # "Pre-label scan" (after a carry: what it did not reach)
            done.append("pre-labelled")
        start = len(done)
        if start:
            carried_accuracy[k] = Labeller(bench_scan(k), ws.session(k), "ours", 0).accuracy()
            print(f"  keyframe {k}: {' + '.join(done)}, accuracy {carried_accuracy[k]:.3f}", file=sys.stderr)
        if carried_accuracy.get(k, 0.0) >= 0.95:
            actions[k], accuracy[k] = start, carried_accuracy[k]
        else:
            label(k, start)
        if args.learn and n + 1 < len(keys):
            learn(ws, root, labels_dir, learned, args.learn)
    for i in range(len(ws)):
        if i in keys:
            continue
        nearer = sorted(keys, key=lambda k: abs(k - i))[:2]
        carried = [keyframe_points(ws.session(k).scan.points, ws.session(k).scan.valid, ws.session(k).labels_copy(),
                                   ws.dataset.pose(k)) for k in nearer]
        s = ws.session(i)
        got, _ = propagate_scan(carried, s.scan.points, s.scan.valid, ws.dataset.pose(i))
        s.prelabel(got, description="batch propagation")
        if ws.prelabeler() is not None:  # what no keyframe reaches: the pre-labels a keyframe gets, as batch does
            ws.prelabel(i)
        carried_accuracy[i] = Labeller(bench_scan(i), s, "ours", 0).accuracy()
        print(f"  frame {i}: propagated, accuracy {carried_accuracy[i]:.3f}", file=sys.stderr)
        if carried_accuracy[i] < 0.95:
            label(i, 0)
        else:
            actions[i], accuracy[i] = 0, carried_accuracy[i]
    bound = from_true_keyframes(ws, keys, bench_scan)
    ws.close()
    print_sequence(len(ws), keys, actions, accuracy, carried_accuracy)
    print("| from true keyframes | " + " | ".join(f"{bound[i]:.3f}" if i in bound else "" for i in range(len(ws))) + " | |")


DATASET_SCANS = ((0, 0), (0, 1), (3, 0), (3, 5))  # (demo seed, frame): the fit frames, then held-out ones
DATASET_NAMES = {0: "demo", 3: "demo-seq3"}  # their names in bench/splits.py


def dataset(args, segmenter) -> None:
    """The ``--dataset`` mode (see the module docstring)."""
    import shutil

    from annotator.cli import main as cli
    from annotator.io import load_scan
    from annotator.workspace import Workspace

    root = Path(tempfile.gettempdir()) / "effort_dataset"
    velodyne = root / "sequences" / "00" / "velodyne"
    if not (velodyne / f"{len(DATASET_SCANS) - 1:06d}.bin").exists():
        for seed in sorted({seed for seed, _ in DATASET_SCANS}):
            frames = 1 + max(f for s, f in DATASET_SCANS if s == seed)
            cli(["demo-data", str(root / f"seed{seed}"), "--frames", str(frames), "--seed", str(seed)])
        (root / "sequences" / "00" / "labels").mkdir(parents=True, exist_ok=True)
        velodyne.mkdir(parents=True, exist_ok=True)
        for k, (seed, frame) in enumerate(DATASET_SCANS):
            for kind, ext in (("velodyne", "bin"), ("labels", "label")):
                shutil.copy(root / f"seed{seed}" / "sequences" / "00" / kind / f"{frame:06d}.{ext}",
                            root / "sequences" / "00" / kind / f"{k:06d}.{ext}")
    ws = Workspace(root / "sequences" / "00", labels_dir=tempfile.mkdtemp(prefix="effort-dataset-"),
                   segmenter=segmenter, autosave=True)
    runs = []
    for k, (seed, frame) in enumerate(DATASET_SCANS):
        s = ws.session(k)
        encoded(segmenter, s.prepared, s.preset)
        truth = semantic_of(load_scan(ws.frames[k].scan_path).labels)  # (the demo's, beside its scans)
        name = f"{DATASET_NAMES[seed]}/{frame:06d}"
        run = Labeller(BenchScan(name, s.prepared, truth, ontology="rellis"), s, "ours", args.budget).label(args.target)
        runs.append(run)
        print(f"  {name} ({role(name)}, after {k} labelled): {run.curve[-1][0]} actions, accuracy "
              f"{run.curve[-1][1]:.3f}", file=sys.stderr)
        if args.steps:
            print("\n".join("      " + step for step in run.steps), file=sys.stderr)
    ws.close()
    print(table(runs))


def from_true_keyframes(ws, keys: list[int], bench_scan) -> dict[int, float]:
    """Frame -> the accuracy the same propagation gives it from keyframes labelled exactly
    (their ground truth): what the frames between keyframes cost when the keyframes are right."""
    from annotator.propagation import keyframe_points, propagate_scan

    bound = {}
    for i in range(len(ws)):
        if i not in keys:
            nearer = sorted(keys, key=lambda k: abs(k - i))[:2]
            truth = [keyframe_points(ws.session(k).scan.points, ws.session(k).scan.valid,
                                     bench_scan(k).gt.astype(np.uint32), ws.dataset.pose(k)) for k in nearer]
            s = ws.session(i)
            got, _ = propagate_scan(truth, s.scan.points, s.scan.valid, ws.dataset.pose(i))
            bs = bench_scan(i)
            bound[i] = float(np.mean((semantic_of(got) == bs.gt)[bs.labelled]))
    return bound


def chain(ws, bench_scan, label, actions: dict, accuracy: dict, carried_accuracy: dict) -> None:
    """``--chain``: frame 0 from scratch; every later frame starts from the one before, labelled
    to 95 % and carried with the app's "Propagate to next scan" (``Workspace.propagate_next``, 1 action)."""
    for i in range(len(ws)):
        if i:
            ws.propagate_next(i - 1)
            carried_accuracy[i] = Labeller(bench_scan(i), ws.session(i), "ours", 0).accuracy()
            print(f"  frame {i}: carried from {i - 1}, accuracy {carried_accuracy[i]:.3f}", file=sys.stderr)
        label(i, 1 if i else 0)
    ws.close()
    print_sequence(len(ws), [0], actions, accuracy, carried_accuracy)


def print_sequence(frames: int, keys: list[int], actions: dict, accuracy: dict, carried_accuracy: dict) -> None:
    total = sum(actions.values())
    print(f"| frame | {' | '.join(str(i) for i in range(frames))} | per frame |")
    print(f"|---|{'---|' * frames}---|")
    print("| keyframe | " + " | ".join("yes" if i in keys else "" for i in range(frames)) + " | |")
    print("| actions | " + " | ".join(str(actions[i]) for i in range(frames)) + f" | {total / frames:.2f} |")
    print("| carried | " + " | ".join(f"{carried_accuracy[i]:.3f}" if i in carried_accuracy else ""
                                      for i in range(frames)) + " | |")
    print("| accuracy | " + " | ".join(f"{accuracy[i]:.3f}" for i in range(frames)) + " | |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="substring of the scan names to run")
    ap.add_argument("--workflows", default=",".join(WORKFLOWS))
    ap.add_argument("--budget", type=int, default=120)
    ap.add_argument("--target", type=float, default=0.95, help="stop when the accuracy reaches this")
    ap.add_argument("--demo-frames", type=int, default=2)
    ap.add_argument("--min-strays", type=float, default=MIN_STRAYS,
                    help="ours: the share of the scan the strays must reach for a look (0: never look)")
    ap.add_argument("--no-shift-keys", action="store_true",
                    help="ours: a class change and an accept cost two actions (no Shift + number key)")
    ap.add_argument("--suggest-precision", type=float, default=SUGGEST_PRECISION,
                    help="ours: the share of a suggestions preview that must be right for an accept")
    ap.add_argument("--choices", type=int, default=CHOICES, help="ours: the candidates it looks at side by side")
    ap.add_argument("--json", help="write every run (curves and steps) here")
    ap.add_argument("--steps", action="store_true", help="print each run's steps")
    ap.add_argument("--sequence", action="store_true", help="a demo sequence with keyframes (see above)")
    ap.add_argument("--dataset", action="store_true", help="demo scans of other scenes labelled one after another")
    ap.add_argument("--frames", type=int, default=10, help="with --sequence: frames of the sequence")
    ap.add_argument("--keyframes", type=int, default=5, help="with --sequence: keyframe spacing")
    ap.add_argument("--chain", action="store_true",
                    help="with --sequence: each frame carried from the one before instead (see above)")
    ap.add_argument("--model", help="with --sequence: keyframes start from this pre-label model's labels "
                                    "(trained here first when the file is missing; see above)")
    ap.add_argument("--learn", type=int, default=0, metavar="EPOCHS",
                    help="with --sequence: after each keyframe but the last, a pre-label model learns the "
                         "keyframes labelled so far for EPOCHS more epochs; later frames start from it (see above)")
    args = ap.parse_args()
    if (args.model or args.learn) and (not args.sequence or args.chain):
        ap.error("--model and --learn go with --sequence and its keyframes (not --chain)")
    if args.model and args.learn:
        ap.error("--model or --learn, not both: --learn trains its own model from the sequence's keyframes")
    if args.learn < 0:
        ap.error(f"--learn {args.learn}: want a number of epochs, 1 or more")
    globals()["MIN_STRAYS"] = args.min_strays  # what every Labeller starts with
    globals()["SHIFT_KEYS"] = not args.no_shift_keys
    if not 0 < args.suggest_precision <= 1:
        ap.error(f"--suggest-precision {args.suggest_precision}: want a share in (0, 1]")
    if args.choices < 1:
        ap.error(f"--choices {args.choices}: want 1 or more")
    globals()["SUGGEST_PRECISION"] = args.suggest_precision
    globals()["CHOICES"] = args.choices
    workflows = args.workflows.split(",")
    unknown = set(workflows) - set(WORKFLOWS)
    if unknown:
        ap.error(f"unknown workflow(s) {', '.join(sorted(unknown))}: choose from {', '.join(WORKFLOWS)}")
    segmenter = SamSegmenter(SegmenterConfig())
    if args.sequence:
        return sequence(args, segmenter)
    if args.dataset:
        return dataset(args, segmenter)
    runs: list[Run] = []
    names: dict[str, dict[int, str]] = {}
    for bs in load_scans(args.demo_frames, only=args.only):
        if bs.name.startswith("kitti"):
            continue  # boxes only: no whole-scan labels to reach
        names[bs.name] = load_ontology(bs.ontology).labels if bs.ontology else {}
        preset = default_preset(bs.scan)
        for workflow in workflows:
            session = Session(bs.prepared, label_path=Path(tempfile.gettempdir()) / "effort.label",
                              segmenter=segmenter, preset=preset)
            if workflow != "polygons":
                encoded(segmenter, bs.prepared, preset)
            t = time.perf_counter()
            run = Labeller(bs, session, workflow, args.budget).label(args.target)
            runs.append(run)
            print(f"  {bs.name:<22} {workflow:<15} {run.curve[-1][0]:>3} actions, accuracy {run.curve[-1][1]:.3f} "
                  f"({time.perf_counter() - t:.0f} s)", file=sys.stderr)
            if args.steps:
                print("\n".join("      " + s for s in run.steps), file=sys.stderr)
    print(table(runs))
    print("\nper-class IoU after 30 actions:")
    print(class_table(runs, names))
    if args.json:
        Path(args.json).write_text(json.dumps([r.__dict__ for r in runs], indent=1))


if __name__ == "__main__":
    main()
