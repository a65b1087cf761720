"""Candidate masks of one prompt, from SAM and from the scan's geometry, and the rule that ranks them.

SAM proposes up to four masks per decode; the range image proposes the depth-connected segment
of the click (``annotator.regions``: an object up to its depth jumps, or the ground patch it is
on) and the regions of like surface grown from the newest click (``similar_regions``: alike
normals, and reflectivity where the preset shows it; they span the whole image, so they have
no window seams); a refining click also proposes the mask kept so far, corrected by the click,
and (the segmenter's ``monotone`` edits) turns every other candidate into an edit of that mask
in the click's direction and in its error region only (``local_edit``): what the candidate adds
there for a positive click, what it leaves out there for a negative one, and never past the
clicks of the other sign (``click_territory``). Every candidate is

1. *snapped* (optionally, as a second candidate beside SAM's own): a SAM mask becomes the union
   of the depth segments it covers for the most part, so it ends where the surface ends, not at
   a window edge or mid-surface;
2. *repaired*: each positive click's segment is added and each negative click's segment taken
   out (only a small patch around a negative that sits in a positive's own segment), so a
   positive click is never outside its mask and a negative never inside;
3. *described* by a few numbers (``describe``: SAM's predicted IoU, how cleanly it follows the
   depth segments, agreement with the clicked segment and with the previous mask, where its
   boundary runs, whether it agrees with the newest click around it, how deep the click sits in
   its error region, its size, its source) and *scored* by a linear rule over them (``score``;
   one set of weights for first clicks, one for the clicks after), fitted on labelled scans by
   ``bench/fit_ranker.py``.

All masks are (H, W) bool on the range image; ``segments`` is the scan's (H, W) int32 segment
map (``annotator.regions.region_labels``, 0 = empty pixel) and ``solid`` (S + 1,) bool says
which segments are objects (True) and which are ground patches (False). A ground patch is
often several ground classes in one (grass running into a concrete path), so only object
segments are snapped, added or taken out whole; on the ground, SAM's own boundary stands and
a click corrects a small patch around itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Mapping, Optional

import numpy as np
import numpy.typing as npt

from .regions import mask_components

BoolImage = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Candidate:
    """One proposed 2D mask of a prompt.

    Attributes:
        mask: (H, W) bool on the range image.
        score: the ranking score (higher first).
        source: ``"sam"`` (token ``token``), ``"sam+snap"``, ``"segment"`` / ``"ground"`` / ``"grow"``
            (geometry) or ``"previous"`` (the mask kept before this click, corrected by it).
        token: SAM's mask token (0-3), -1 for geometry.
        low_res: (256, 256) float32 SAM logits to refine from on the next click, or None.
        window: the SAM window it was decoded in, -1 for geometry.
        image: for SAM's masks of a prompt's second image (``SamSegmenter.second_image``), that image's preset.
    """

    mask: BoolImage
    score: float
    source: str
    token: int = -1
    low_res: Optional[npt.NDArray[np.float32]] = None
    window: int = -1
    features: Optional[npt.NDArray[np.float64]] = field(default=None, repr=False)  # ``describe``, for the ranking
    edit: str = ""  # "+" / "-": the mask kept so far with this candidate added / only its part inside kept
    image: str = ""

    @property
    def label(self) -> str:
        """Short text for the app's panel, e.g. ``"SAM mask 2"`` or ``"previous mask + depth segment"``."""
        if self.source == "previous":
            return "previous mask, corrected"
        if self.source == "segment":
            what = "depth segment"
        elif self.source == "ground":
            what = "ground patch"
        elif self.source == "grow":
            what = "like surface"
        else:
            what = (f"SAM mask {self.token}" + (f" of the {self.image} image" if self.image else "")
                    + (" (snapped)" if self.source == "sam+snap" else ""))
        if self.edit == "+":
            return f"previous mask + {what}"
        if self.edit == "-":
            return f"previous mask, only its part in {what}"
        return what


def segment_areas(segments: npt.NDArray[np.int32]) -> npt.NDArray[np.int64]:
    """(S + 1,) pixel count of every segment id."""
    return np.bincount(segments.ravel(), minlength=int(segments.max()) + 1)


def _overlaps(mask: BoolImage, segments: npt.NDArray[np.int32], n: int) -> npt.NDArray[np.int64]:
    return np.bincount(segments[mask], minlength=n)


def consistency(mask: BoolImage, segments: npt.NDArray[np.int32], areas: npt.NDArray[np.int64],
                solid: npt.NDArray[np.bool_]) -> float:
    """1 - (pixels on the wrong side of an object-segment cut) / |mask|: 1 for whole object segments.

    For every object segment the mask touches, the smaller of (its part inside, its part
    outside) counts as cut; ground patches count as mask, never as cut; empty pixels do not count.
    """
    inside = _overlaps(mask, segments, len(areas))
    size = int(inside[1:].sum())
    cut = np.minimum(inside, areas - inside)[solid].sum()
    return 1.0 - float(cut) / size if size else 0.0


def snap(mask: BoolImage, segments: npt.NDArray[np.int32], areas: npt.NDArray[np.int64],
         solid: npt.NDArray[np.bool_], *, min_share: float = 0.5) -> BoolImage:
    """The object segments the mask covers at least ``min_share`` of, whole; on the ground, the mask as it is."""
    inside = _overlaps(mask, segments, len(areas))
    keep = solid & (inside >= min_share * np.maximum(areas, 1))
    keep[0] = False
    return keep[segments] | (mask & ~solid[segments])


def _patch(out: BoolImage, r: int, c: int, patch: int, value: bool) -> None:
    h, w = out.shape
    out[max(0, r - patch): min(h, r + patch + 1), np.arange(c - patch, c + patch + 1) % w] = value


def repair(mask: BoolImage, segments: npt.NDArray[np.int32], solid: npt.NDArray[np.bool_],
           positive: npt.NDArray[np.int64], negative: npt.NDArray[np.int64], *, patch: int = 2,
           keep_cuts: bool = False) -> BoolImage:
    """The mask with every positive click inside and every negative click outside.

    A positive click outside the mask adds its object segment (on the ground, or with
    ``keep_cuts`` when the mask already holds part of that segment, so it was cut there: the
    patch of (2 patch + 1)^2 pixels around it); a negative one takes its object segment out (on
    the ground, or in a positive click's own segment: the patch around it).

    Args:
        positive, negative: (K, 2) (row, col) click pixels.
    """
    out = mask.copy()
    pos_ids = {int(segments[r, c]) for r, c in positive}
    for r, c in positive:
        sid = int(segments[r, c])
        if not out[r, c]:
            own = segments == sid if sid and solid[sid] else None
            if own is not None and not (keep_cuts and (own & mask).any()):
                out |= own
            else:
                _patch(out, r, c, patch, True)
    for r, c in negative:
        sid = int(segments[r, c])
        if sid and solid[sid] and sid not in pos_ids:
            out &= segments != sid
        _patch(out, r, c, patch, False)
    for r, c in positive:  # a negative patch never takes a positive click's own pixel
        out[r, c] = True
    return out


def local_edit(kept: BoolImage, mask: BoolImage, click: tuple[int, int], positive: bool, *, reach: int = 2,
               territory: Optional[BoolImage] = None) -> BoolImage:
    """The kept mask changed by ``mask`` only where the click points: a positive click adds the
    part of ``mask`` outside ``kept`` that is connected (8-neighbours, across the seam) to the
    click's (2 reach + 1)^2 patch, a negative click takes out the part of ``kept`` outside ``mask``
    connected to it. A click fixes the error region it sits in, and nothing far away changes.

    ``territory`` (``click_territory``) bounds the change further: a negative click never takes
    out what lies nearer an earlier positive click than itself, nor a positive one adds what lies
    nearer a negative click. (Bounding only the changes that reach such a click was tried: worse
    on RELLIS-3D and SemanticKITTI alike.)"""
    change = mask & ~kept if positive else kept & ~mask
    if territory is not None:
        change &= territory
    r, c = click
    near = np.zeros(kept.shape, bool)
    _patch(near, r, c, reach, True)
    parts = mask_components(change | near, connectivity=8)
    part = change & (parts == parts[r, c])
    return kept | part if positive else kept & ~part


def click_territory(shape: tuple[int, int], click: tuple[int, int], others: npt.NDArray[np.int64],
                    *, row_weight: float = 1.0) -> BoolImage:
    """(H, W) pixels nearer ``click`` than every click in ``others`` ((K, 2) rows, cols), in pixel
    distance with the columns wrapping round the 360° seam: the part of the image a click speaks for."""
    h, w = shape
    out = np.ones(shape, bool)
    if not len(others):
        return out
    rows = np.arange(h, dtype=np.float32)[:, None]
    cols = np.arange(w, dtype=np.float32)[None, :]

    def dist2(r, c):
        dc = np.abs(cols - c)
        dc = np.minimum(dc, w - dc)
        return (row_weight * (rows - r)) ** 2 + dc ** 2

    own = dist2(*click)
    for r, c in np.asarray(others).reshape(-1, 2):
        out &= own < dist2(r, c)
    return out


def rank(candidates: list[Candidate]) -> list[Candidate]:
    """Best first; ties keep the given order."""
    return sorted(candidates, key=lambda c: -c.score)


# ---------------------------------------------------------------- the ranking rule
DEPTH_CAP = 20  # pixels: PromptContext.click_depth saturates here
COMPACT_EXTENT = 10.0  # metres, set by hand (not tuned): a car spans about 5, a person 2; a wall or a tree line tens
SOURCES = ("sam", "sam+snap", "segment", "ground", "grow", "previous")
FEATURES = (("sam_score", "consistency", "clicked_iou", "size_to_clicked", "size_off_clicked", "log_area",
             "area_share", "ground_share", "ground_click_x_ground_share", "previous_iou", "refining_x_sam_score", "positives_in_raw",
             "negatives_in_raw", "boundary_on_segment_edges", "boundary_gradient", "boundary_on_window_edges",
             "newest_agrees_7", "newest_agrees_21", "click_depth_x_previous_iou", "click_depth_x_newest_agrees_21",
             "compact_x_clicked_iou", "compact_x_size_off_clicked", "compact_x_sam_score", "token_0", "token_1", "token_2", "token_3")
            + tuple(f"source_{s}" for s in SOURCES) + tuple(f"refining_x_source_{s}" for s in SOURCES)
            + tuple(f"ground_click_x_source_{s}" for s in SOURCES))


@dataclass(frozen=True)
class PromptContext:
    """What one prompt's candidates are described against (``describe``).

    Attributes:
        segments, areas, solid: the scan's depth segments (see the module docstring).
        clicked: (H, W) bool, the object segments under the positive clicks, or None.
        kept: (H, W) bool, the mask kept before this click, corrected by it; None on a first click.
        positive, negative: (K, 2) (row, col) click pixels.
        ground_click: the newest click is on a ground patch.
        segment_edges: (H, W) bool, pixels with a 4-neighbour in another depth segment.
        gradient: (H, W) float32, the pseudo-RGB image's gradient magnitude, about 0..1.
        window_edges: (H, W) bool, the first and last columns of the window SAM decoded in.
        newest: (row, col, positive) of the click this prompt adds (a first prompt: its last positive).
        clicked_extent: metres, the 3D bounding-box diagonal of the widest clicked object segment (0: none).
    """

    segments: npt.NDArray[np.int32]
    areas: npt.NDArray[np.int64]
    solid: npt.NDArray[np.bool_]
    clicked: Optional[BoolImage]
    kept: Optional[BoolImage]
    positive: npt.NDArray[np.int64]
    negative: npt.NDArray[np.int64]
    ground_click: bool
    segment_edges: BoolImage
    gradient: npt.NDArray[np.float32]
    window_edges: BoolImage
    newest: Optional[tuple[int, int, bool]] = None
    clicked_extent: float = 0.0

    @property
    def compactness(self) -> float:
        """1 for a clicked depth segment of a point's size, falling to 0 at ``COMPACT_EXTENT`` metres
        (0 without one): how much the segment looks like a whole thing (a car, a person, a pole)."""
        if self.clicked is None:
            return 0.0
        return float(np.clip(1.0 - self.clicked_extent / COMPACT_EXTENT, 0.0, 1.0))

    @cached_property
    def ground(self) -> BoolImage:
        """(H, W) bool: pixels of ground patches (computed once per prompt, not per candidate)."""
        return ground_of(self.segments, self.solid)

    @cached_property
    def click_depth(self) -> float:
        """How deep the newest refining click sits in its error region, as far as the kept mask
        tells: its distance in pixels to the nearest filled pixel on the mask's other side (for a
        negative click, outside the mask; for a positive one, inside), past its own patch, over
        ``DEPTH_CAP`` (0..1; 0 on a first click). A deep click asks for a large edit."""
        if self.kept is None or self.newest is None:
            return 0.0
        r, c, positive = self.newest
        h, w = self.kept.shape
        rows = np.arange(max(0, r - DEPTH_CAP), min(h, r + DEPTH_CAP + 1))
        cols = np.arange(c - DEPTH_CAP, c + DEPTH_CAP + 1)
        other = (self.kept if positive else ~self.kept)[rows][:, cols % w] & (self.segments[rows][:, cols % w] > 0)
        dr, dc = np.meshgrid(rows - r, cols - c, indexing="ij")
        other &= (np.abs(dr) > 2) | (np.abs(dc) > 2)  # the click's own patch was flipped by repair
        if not other.any():
            return 1.0
        return float(min(np.sqrt(dr[other] ** 2 + dc[other] ** 2).min(), DEPTH_CAP) / DEPTH_CAP)


def ground_of(segments: npt.NDArray[np.int32], solid: npt.NDArray[np.bool_]) -> BoolImage:
    """(H, W) bool: the pixels of ground patches (segments that are not ``solid``)."""
    return ~solid[segments] & (segments > 0)


def _iou(a: BoolImage, b: BoolImage) -> float:
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0


def _share_inside(mask: BoolImage, clicks: npt.NDArray[np.int64]) -> float:
    return float(mask[clicks[:, 0], clicks[:, 1]].mean()) if len(clicks) else 0.0


def boundary(mask: BoolImage) -> BoolImage:
    """Pixels of the mask with a 4-neighbour outside it (rows end at the image, columns wrap round)."""
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner &= np.roll(mask, 1, axis=1) & np.roll(mask, -1, axis=1)
    return mask & ~inner


def segment_edges(segments: npt.NDArray[np.int32]) -> BoolImage:
    """(H, W) bool: pixels with a 4-neighbour in another segment (empty pixels count as a segment)."""
    out = np.zeros(segments.shape, bool)
    out[1:] |= segments[1:] != segments[:-1]
    out[:-1] |= segments[:-1] != segments[1:]
    out |= (segments != np.roll(segments, 1, axis=1)) | (segments != np.roll(segments, -1, axis=1))
    return out


def _agrees_near(ctx: PromptContext, mask: BoolImage, radius: int) -> float:
    """Share of the filled pixels within ``radius`` of the newest click on its side of the mask
    (inside for a positive click, outside for a negative one): a candidate that fixes the error
    the click points at scores high, one that flips the click's own patch only scores low."""
    if ctx.newest is None:
        return 0.0
    r, c, positive = ctx.newest
    h, w = mask.shape
    rows = slice(max(0, r - radius), min(h, r + radius + 1))
    cols = np.arange(c - radius, c + radius + 1) % w
    filled = ctx.segments[rows][:, cols] > 0
    near = mask[rows][:, cols][filled]
    return float(np.mean(near == positive)) if near.size else 0.0


def describe(ctx: PromptContext, mask: BoolImage, *, source: str, raw: Optional[BoolImage] = None,
             sam_score: float = 0.0, token: int = -1) -> npt.NDArray[np.float64]:
    """The feature vector (``FEATURES``) of one candidate: ``mask`` as proposed, ``raw`` SAM's own mask."""
    raw = mask if raw is None else raw
    area = np.count_nonzero(mask)
    filled = max(1, int(ctx.areas[1:].sum()))
    ground_share = np.count_nonzero(mask & ctx.ground) / area if area else 0.0
    if ctx.clicked is not None:
        clicked_iou = _iou(mask, ctx.clicked)
        size = float(np.clip(np.log((area + 1) / (np.count_nonzero(ctx.clicked) + 1)), -5, 5))
    else:
        clicked_iou, size = 0.0, 0.0
    refining = ctx.kept is not None
    is_sam = source in ("sam", "sam+snap")
    edge = boundary(mask)
    n_edge = max(1, np.count_nonzero(edge))
    kinds = [source == s for s in SOURCES]
    previous_iou, agrees_21 = _iou(mask, ctx.kept) if refining else 0.0, _agrees_near(ctx, mask, 10)
    out = ([sam_score, consistency(raw, ctx.segments, ctx.areas, ctx.solid) if is_sam else 1.0, clicked_iou, size,
            abs(size), np.log10(area + 1), area / filled, ground_share, ground_share * ctx.ground_click,
            previous_iou, sam_score * refining,
            _share_inside(raw, ctx.positive), _share_inside(raw, ctx.negative),
            np.count_nonzero(edge & ctx.segment_edges) / n_edge, float(ctx.gradient[edge].sum()) / n_edge,
            np.count_nonzero(edge & ctx.window_edges) / n_edge, _agrees_near(ctx, mask, 3), agrees_21,
            ctx.click_depth * previous_iou, ctx.click_depth * agrees_21,
            ctx.compactness * clicked_iou, ctx.compactness * abs(size), ctx.compactness * sam_score]
           + [is_sam and token == t for t in range(4)]
           + kinds + [k and refining for k in kinds] + [k and ctx.ground_click for k in kinds])
    return np.asarray(out, np.float64)


# Two rules: RANK_WEIGHTS for the clicks after the first, FIRST_CLICK_WEIGHTS for a first click,
# both fitted by ``bench/fit_ranker.py --min-points 100`` (a listwise loss within each prompt,
# ``fit_listwise``) on two sensors, RELLIS-3D 000104 (OS1-64, rin and rrr) and SemanticKITTI 000750
# (HDL-64E, rrr); the demo and KITTI 004139 only report them (``bench/clicks.py``).
# - FIRST_CLICK_WEIGHTS: on the 65 first prompts, with the compactness features (the clicked depth
#   segment's 3D extent). A first prompt does not depend on the rule, so this fit is exact
#   off-policy: IoU@1 RELLIS rin 0.544 -> 0.601, rrr 0.536 -> 0.591, SemanticKITTI 0.337 -> 0.338,
#   held out: demo rin 0.734 -> 0.759, rrr 0.734 -> 0.730, KITTI 0.734 -> 0.734. The ridge fit
#   before it (no compactness) preferred large masks (held-out demo vehicle 0.99 -> 0.48).
# - RANK_WEIGHTS: on the 2,274 refining prompts of two DAgger rounds (``--rounds 2``) started from
#   this first-click rule and the ridge rule before (the second round ran the first's ridge refit).
#   One more round, started from these, was worse on-policy (IoU@5 RELLIS rin 0.735 -> 0.687,
#   SemanticKITTI 0.562 -> 0.513), as was the ridge fit of the same prompts (0.684 / 0.524), so
#   these stay.
# Tried and dropped before: a +0.1 bonus for the kept mask ("previous": on-policy IoU@5 RELLIS rrr
# 0.609 -> 0.576, SemanticKITTI 0.495 -> 0.450); fitting on KITTI 004139's five cars and people too
# (worse on the rest), so KITTI stays held out; extra first clicks per object at random deep pixels
# (worse first-click fits on every scan: RELLIS rin 0.601 -> 0.568, demo rin 0.759 -> 0.704); the
# candidate's own compactness (the extent of the object segments it holds; first-click IoU@1 RELLIS
# rin 0.601 -> 0.591, demo rin 0.759 -> 0.722: a KITTI car split into depth segments stayed split).
RANK_WEIGHTS: Mapping[str, float] = {
    "sam_score": 0.0562,
    "consistency": -0.1097,
    "clicked_iou": -1.1899,
    "size_to_clicked": -0.6664,
    "size_off_clicked": 0.0282,
    "log_area": -0.4645,
    "area_share": -3.9226,
    "ground_share": 0.2663,
    "ground_click_x_ground_share": 1.7743,
    "previous_iou": 1.7123,
    "refining_x_sam_score": 0.0562,
    "positives_in_raw": 0.1227,
    "negatives_in_raw": -0.199,
    "boundary_on_segment_edges": 1.8517,
    "boundary_gradient": -0.0093,
    "boundary_on_window_edges": 1.1206,
    "newest_agrees_7": 0.8464,
    "newest_agrees_21": -1.0243,
    "click_depth_x_previous_iou": -2.6504,
    "click_depth_x_newest_agrees_21": 1.081,
    "compact_x_clicked_iou": 1.0355,
    "compact_x_size_off_clicked": -0.3137,
    "compact_x_sam_score": -0.0135,
    "token_0": -0.0401,
    "token_1": 0.0359,
    "token_2": -0.0459,
    "token_3": -0.0234,
    "source_sam": -0.0022,
    "source_sam+snap": -0.0426,
    "source_segment": 0.0514,
    "source_ground": 0.0671,
    "source_grow": 0.027,
    "source_previous": -0.0018,
    "refining_x_source_sam": -0.0022,
    "refining_x_source_sam+snap": -0.0426,
    "refining_x_source_segment": 0.0514,
    "refining_x_source_ground": 0.0671,
    "refining_x_source_grow": 0.027,
    "refining_x_source_previous": -0.0018,
    "ground_click_x_source_sam": -0.0785,
    "ground_click_x_source_sam+snap": 0.0338,
    "ground_click_x_source_segment": -0.0554,
    "ground_click_x_source_ground": -0.0162,
    "ground_click_x_source_grow": 0.0691,
    "ground_click_x_source_previous": -0.0092,
}

FIRST_CLICK_WEIGHTS: Mapping[str, float] = {
    "sam_score": 0.6386,
    "consistency": -0.4516,
    "clicked_iou": -0.8734,
    "size_to_clicked": -0.0946,
    "size_off_clicked": 0.0908,
    "log_area": -1.3849,
    "area_share": -2.2943,
    "ground_share": -0.5625,
    "ground_click_x_ground_share": 3.7794,
    "previous_iou": 0.0,
    "refining_x_sam_score": 0.0,
    "positives_in_raw": 0.1538,
    "negatives_in_raw": 0.0,
    "boundary_on_segment_edges": 0.6705,
    "boundary_gradient": 1.4141,
    "boundary_on_window_edges": 1.6158,
    "newest_agrees_7": 4.5133,
    "newest_agrees_21": 1.6042,
    "click_depth_x_previous_iou": 0.0,
    "click_depth_x_newest_agrees_21": 0.0,
    "compact_x_clicked_iou": 3.2788,
    "compact_x_size_off_clicked": -0.0584,
    "compact_x_sam_score": -0.2616,
    "token_0": 0.0,
    "token_1": -0.2635,
    "token_2": -0.4034,
    "token_3": 0.3572,
    "source_sam": 0.1094,
    "source_sam+snap": -0.3454,
    "source_segment": 0.2773,
    "source_ground": 0.1963,
    "source_grow": 0.1327,
    "source_previous": 0.0,
    "refining_x_source_sam": 0.0,
    "refining_x_source_sam+snap": 0.0,
    "refining_x_source_segment": 0.0,
    "refining_x_source_ground": 0.0,
    "refining_x_source_grow": 0.0,
    "refining_x_source_previous": 0.0,
    "ground_click_x_source_sam": -0.181,
    "ground_click_x_source_sam+snap": 0.283,
    "ground_click_x_source_segment": 0.0,
    "ground_click_x_source_ground": 0.1963,
    "ground_click_x_source_grow": -0.1861,
    "ground_click_x_source_previous": 0.0,
}


def score(features: npt.NDArray[np.float64], weights: Mapping[str, float] = RANK_WEIGHTS) -> float:
    """A candidate's ranking score: the weighted sum of its features (an estimate of its IoU, up to a constant)."""
    return float(np.dot(features, [weights.get(name, 0.0) for name in FEATURES]))
