"""Candidate masks of one prompt: what SAM and the scan's geometry propose, shaped to the clicks.

SAM proposes up to four masks per decode; the range image proposes the depth-connected segment
of the click (``annotator.scan_geometry``: an object up to its depth jumps, or the ground patch
it is on) and the regions of like surface grown from the newest click
(``annotator.regions.similar_regions``); a refining click also proposes the mask kept so far,
corrected by the click. :func:`proposals` lists them; :func:`shaped` then turns each into what
the labeller would get:

1. a refining click that only adds (positive) or only removes (negative) turns every candidate
   into an edit of the kept mask in the click's direction, in the error region the click sits
   in (:func:`local_edit`) and never past the clicks of the other sign (:func:`click_territory`);
2. *snapped* (as a second candidate beside SAM's own): a SAM mask becomes the union of the
   object segments it covers for the most part (:func:`snap`), so it ends where the surface ends;
3. *repaired* (:func:`repair`): each positive click inside, each negative click outside.

``annotator.ranking`` then describes and orders them. All masks are (H, W) bool on the range
image. A ground patch is often several ground classes in one (grass running into a concrete
path), so only object segments are snapped, added or taken out whole; on the ground, SAM's own
boundary stands and a click corrects a small patch around itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import TYPE_CHECKING, Optional

import numpy as np
import numpy.typing as npt

from .regions import mask_components, similar_regions

if TYPE_CHECKING:
    from .scan_geometry import DepthSegments, SurfaceLinks

BoolImage = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Click:
    """One click on the range image: pixel (row, col) and its sign."""

    row: int
    col: int
    positive: bool = True


@dataclass(frozen=True)
class Candidate:
    """One proposed 2D mask of a prompt, ranked.

    Attributes:
        mask: (H, W) bool on the range image.
        score: the ranking score (higher first).
        source: ``"sam"`` (token ``token``), ``"sam+snap"``, ``"segment"`` / ``"ground"`` / ``"grow"``
            (geometry), ``"suggested"`` (the region of the click's suggested class) or ``"previous"``
            (the mask kept before this click, corrected by it).
        token: SAM's mask token (0-3), -1 for geometry.
        low_res: (256, 256) float32 SAM logits to refine from on the next click, or None.
        window: the SAM window it was decoded in, -1 for geometry.
        features: its ``annotator.ranking`` feature vector.
        edit: ``"+"`` / ``"-"``: the kept mask with this candidate added / only its part inside kept.
        image: for SAM's masks of a prompt's second image (``SamSegmenter.second_image``), that image's preset.
    """

    mask: BoolImage
    score: float
    source: str
    token: int = -1
    low_res: Optional[npt.NDArray[np.float32]] = None
    window: int = -1
    features: Optional[npt.NDArray[np.float64]] = field(default=None, repr=False)
    edit: str = ""
    image: str = ""

    @property
    def label(self) -> str:
        """Short text for the app's panel, e.g. ``"SAM mask 2"`` or ``"previous mask + depth segment"``."""
        if self.source == "previous":
            return "previous mask, corrected"
        what = {"segment": "depth segment", "ground": "ground patch", "grow": "like surface",
                "stuff": "kind of ground", "suggested": "suggested class"}.get(self.source)
        if what is None:
            what = (f"SAM mask {self.token}" + (f" of the {self.image} image" if self.image else "")
                    + (" (snapped)" if self.source == "sam+snap" else ""))
        if self.edit == "+":
            return f"previous mask + {what}"
        if self.edit == "-":
            return f"previous mask, only its part in {what}"
        return what


@dataclass(frozen=True)
class Proposed:
    """A candidate mask as proposed, before it is shaped to the clicks and ranked.

    ``raw``: SAM's own mask of a snapped one; ``sam_score``, ``token``, ``low_res``, ``window``,
    ``image``: what SAM said of it (defaults for geometry)."""

    mask: BoolImage
    source: str
    raw: Optional[BoolImage] = None
    sam_score: float = 0.0
    token: int = -1
    low_res: Optional[npt.NDArray[np.float32]] = None
    window: int = -1
    image: str = ""


# ---------------------------------------------------------------- the prompt
COMPACT_EXTENT = 10.0  # metres, set by hand (not tuned): a car spans about 5, a person 2; a wall or a tree line tens
NEAR_M = 0.15  # metres round the newest click where a candidate should agree with it ...
AROUND_M = 1.0  # ... and a little farther out


@dataclass(frozen=True)
class PromptContext:
    """What one prompt's candidates are made and described against, computed once per prompt.

    Attributes:
        segments: the scan's depth segments (``annotator.scan_geometry.DepthSegments``).
        positive, negative: (K, 2) (row, col) click pixels.
        clicked: (H, W) bool, the object segments under the positive clicks, or None.
        kept: (H, W) bool, the mask kept before this click (with the other windows' parts),
            corrected by it; None on a first click.
        newest: the click this prompt adds (a first prompt: its last positive), or None.
        ground_click: the newest click (a first prompt: every click) is on a ground patch.
        xyz: (H, W, 3) float32, the point of each pixel (its owner), metres; 0 on empty pixels.
        window_edges: (H, W) bool, the first and last columns of the window SAM decoded in.
        clicked_extent: metres, the 3D bounding-box diagonal of the widest clicked object segment (0: none).
        direction: a refining click that edits the kept mask: True adds, False removes; None otherwise.
        others: (H, W) bool, the masks other windows of the prompt add to every candidate.
        territory: (H, W) bool, where an editing click may change the mask (``click_territory``), or None.
        kept_mask: (H, W) bool, the kept mask before the click's correction (None on a first click).
    """

    segments: "DepthSegments"
    positive: npt.NDArray[np.int64]
    negative: npt.NDArray[np.int64]
    clicked: Optional[BoolImage]
    kept: Optional[BoolImage]
    newest: Optional[Click]
    ground_click: bool
    xyz: npt.NDArray[np.float32]
    window_edges: BoolImage
    clicked_extent: float = 0.0
    direction: Optional[bool] = None
    others: Optional[BoolImage] = None
    territory: Optional[BoolImage] = None
    kept_mask: Optional[BoolImage] = None

    @property
    def refining(self) -> bool:
        return self.kept is not None

    @property
    def editing(self) -> bool:
        return self.direction is not None

    @property
    def ground(self) -> BoolImage:
        return self.segments.ground

    @cached_property
    def click_segments(self) -> npt.NDArray[np.int32]:
        """Segment ids under the positive clicks."""
        pos = self.positive
        return np.unique(self.segments.labels[pos[:, 0], pos[:, 1]]) if len(pos) else np.zeros(0, np.int32)

    @property
    def compactness(self) -> float:
        """1 for a clicked depth segment of a point's size, falling to 0 at ``COMPACT_EXTENT`` metres
        (0 without one): how much the segment looks like a whole thing (a car, a person, a pole)."""
        if self.clicked is None:
            return 0.0
        return float(np.clip(1.0 - self.clicked_extent / COMPACT_EXTENT, 0.0, 1.0))

    @cached_property
    def near_pixels(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(rows, cols) of the filled pixels within ``NEAR_M`` metres of the newest click's point."""
        return self._within(NEAR_M)

    @cached_property
    def around_pixels(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(rows, cols) of the filled pixels within ``AROUND_M`` metres of the newest click's point."""
        return self._within(AROUND_M)

    def _within(self, metres: float, reach: int = 40) -> Optional[tuple[np.ndarray, np.ndarray]]:
        if self.newest is None:
            return None
        r, c = self.newest.row, self.newest.col
        h, w = self.segments.labels.shape
        rows = np.arange(max(0, r - reach), min(h, r + reach + 1))
        half = min(4 * reach, (w - 1) // 2)  # each column once, however narrow the image
        cols = np.arange(c - half, c + half + 1) % w
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        near = (self.segments.labels[rr, cc] > 0) & (np.linalg.norm(self.xyz[rr, cc] - self.xyz[r, c], axis=-1) <= metres)
        return rr[near], cc[near]


# ---------------------------------------------------------------- what the candidates are
def proposals(ctx: PromptContext, sam: list[Proposed], surface: Optional["SurfaceLinks"], *, snap_share: float,
              use_snap: bool = True, use_geometry: bool = True, grow_ground: tuple[float, ...] = (),
              grow_object: tuple[float, ...] = (), previous_low_res=None, active: int = -1,
              suggested: Optional[npt.NDArray[np.int32]] = None,
              stuff: tuple[npt.NDArray[np.int32], ...] = ()) -> list[Proposed]:
    """Every candidate of a prompt, in order: SAM's masks (each also snapped), the clicks' depth
    segment, the ground patch of a ground click, the regions of like surface grown from the
    newest click (one per tolerance; ``surface`` gives the features and links), for a click on
    the ground the region of its kind of surface in each of ``stuff`` (the (H, W) region maps
    of ``ScanGeometry.stuff.splits``), on a first click with ``suggested`` the region of the click's
    suggested class (``suggested_region``), and, refining, the mask kept so far corrected by the click."""
    seg = ctx.segments
    out: list[Proposed] = []
    for x in sam:
        out.append(x)
        if use_snap:
            out.append(Proposed(snap(x.mask, seg.labels, seg.areas, seg.solid, min_share=snap_share), "sam+snap",
                                x.mask, x.sam_score, x.token, x.low_res, x.window, x.image))
    ids = ctx.click_segments
    if use_geometry and ctx.clicked is not None:
        out.append(Proposed(ctx.clicked, "segment"))
    if use_geometry and (~seg.solid[ids[ids > 0]]).any():  # a click on the ground: its ground patch
        out.append(Proposed(np.isin(seg.labels, ids[(ids > 0) & ~seg.solid[ids]]), "ground"))
    out += [Proposed(region, "grow") for region in grown_regions(ctx, surface, grow_ground, grow_object)]
    newest = ctx.newest
    for regions in stuff if newest is not None else ():
        if regions[newest.row, newest.col] > 0:
            out.append(Proposed(_as_edit(ctx, regions == regions[newest.row, newest.col], newest.positive), "stuff"))
    if suggested is not None and not ctx.refining and ctx.newest is not None:
        region = suggested_region(suggested, (ctx.newest.row, ctx.newest.col))
        if region is not None:
            out.append(Proposed(region, "suggested"))
    if ctx.refining:
        out.append(Proposed(ctx.kept, "previous", low_res=previous_low_res, window=active))
    return out


def box_image(shape: tuple[int, int], box: tuple[int, int, int, int]) -> BoolImage:
    """(H, W) bool: the pixels of ``box`` = (row0, col0, row1, col1), its corners included."""
    inside = np.zeros(shape, bool)
    r0, c0, r1, c1 = box
    inside[r0:r1 + 1, c0:c1 + 1] = True
    return inside


def within_box(proposed: list[Proposed], inside: BoolImage) -> list[Proposed]:
    """The candidates clipped to a box's pixels (a box bounds what the person selects), less the
    ones left empty."""
    clipped = [replace(p, mask=p.mask & inside) for p in proposed]
    return [p for p in clipped if p.mask.any()]


def suggested_region(suggested: npt.NDArray[np.int32], click: tuple[int, int], *, reach: int = 2) -> Optional[BoolImage]:
    """The connected region (8-neighbours, across the seam) of the pixels suggested as the class
    most suggested within ``reach`` pixels of the click; None when nothing near it is suggested."""
    r, c = click
    h, w = suggested.shape
    near = suggested[max(0, r - reach): r + reach + 1][:, np.arange(c - reach, c + reach + 1) % w]
    near = near[near > 0]
    if not near.size:
        return None
    cls = int(np.bincount(near).argmax())
    same = suggested == cls
    seed = np.zeros(same.shape, bool)
    _patch(seed, r, c, reach, True)
    parts = mask_components(same | seed, connectivity=8)
    return same & np.isin(parts, np.unique(parts[seed & same]))


def grown_regions(ctx: PromptContext, surface: Optional["SurfaceLinks"], grow_ground: tuple[float, ...],
                  grow_object: tuple[float, ...]) -> list[BoolImage]:
    """Regions of like surface grown from the newest click, one per tolerance (``grow_ground`` for a
    click on the ground, ``grow_object`` off it): a positive click adds them, a negative one takes
    out the part of the kept mask around it (as kept: the repaired mask has the click's own patch
    out already)."""
    newest = ctx.newest
    if newest is None or surface is None:
        return []
    seg = ctx.segments
    r0, c0, positive = newest.row, newest.col, newest.positive
    on_ground = bool(ctx.ground[r0, c0])
    tolerances = grow_ground if on_ground else grow_object
    if not tolerances:
        return []
    allowed = ctx.ground.copy() if on_ground else (seg.labels > 0) & ~ctx.ground
    if not positive:
        allowed &= ctx.kept_mask | ctx.others
    own = seg.labels == seg.labels[r0, c0] if positive and not on_ground else None
    out = []
    for region in similar_regions(surface.features, (r0, c0), tolerances, allowed, surface.right, surface.down):
        if own is not None:  # on an object, at least its depth segment: parts of it are SAM's to find
            region |= own
        out.append(_as_edit(ctx, region, positive))
    return out


def _as_edit(ctx: PromptContext, region: BoolImage, positive: bool) -> BoolImage:
    """A region found from the newest click as a candidate: added to (positive) or taken out of
    (negative) the kept mask; an editing click's ``shaped`` keeps the change local."""
    if ctx.direction is None and ctx.refining:
        return ctx.kept | region if positive else ctx.kept & ~region
    return region if positive else ~region


def shaped(ctx: PromptContext, proposed: Proposed) -> tuple[BoolImage, BoolImage, str]:
    """``(mask, raw, edit)``: the candidate as the labeller gets it. Editing, the kept mask changed
    by it locally in the click's direction (``edit`` "+" or "-"); always with the other windows'
    parts and repaired; ``raw`` is the mask as proposed (SAM's own mask of a snapped one)."""
    seg = ctx.segments
    mask, raw = proposed.mask, proposed.raw
    if ctx.editing:
        raw = mask if raw is None else raw
        mask = local_edit(ctx.kept, mask, (ctx.newest.row, ctx.newest.col), ctx.direction, territory=ctx.territory)
    mask = repair(mask | ctx.others, seg.labels, seg.solid, ctx.positive, ctx.negative, keep_cuts=ctx.editing)
    if ctx.editing:  # the repair keeps to the click's direction too
        mask = mask | ctx.kept if ctx.direction else mask & ctx.kept
    edit = "" if not ctx.editing or proposed.source == "previous" else "+" if ctx.direction else "-"
    return mask, (mask if raw is None else raw), edit


# ---------------------------------------------------------------- mask operations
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
    nearer a negative click."""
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


def boundary(mask: BoolImage) -> BoolImage:
    """Pixels of the mask with a 4-neighbour outside it (rows end at the image, columns wrap round)."""
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner &= np.roll(mask, 1, axis=1) & np.roll(mask, -1, axis=1)
    return mask & ~inner
