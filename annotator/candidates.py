"""Candidate masks of one prompt, from SAM and from the scan's geometry, and the rule that ranks them.

SAM proposes up to four masks per decode; the range image proposes the depth-connected segment
of the click (``annotator.regions``: an object up to its depth jumps, or the ground patch it is
on). Every candidate is then

1. *scored* by one rule: ``prior x consistency``, where ``prior`` is SAM's predicted IoU (a
   fixed ``geometry_prior`` for the geometric candidate) and ``consistency`` the share of
   SAM's mask not spent on cutting depth segments in two (1 for a union of whole segments);
2. *snapped* (optionally): a SAM mask becomes the union of the depth segments it covers for
   the most part, so it ends where the surface ends, not at a window edge or mid-surface;
3. *repaired*: each positive click's segment is added and each negative click's segment taken
   out (only a small patch around a negative that sits in a positive's own segment), so a
   positive click is never outside its mask and a negative never inside.

All masks are (H, W) bool on the range image; ``segments`` is the scan's (H, W) int32 segment
map (``annotator.regions.region_labels``, 0 = empty pixel) and ``solid`` (S + 1,) bool says
which segments are objects (True) and which are ground patches (False). A ground patch is
often several ground classes in one (grass running into a concrete path), so only object
segments are snapped, added or taken out whole; on the ground, SAM's own boundary stands and
a click corrects a small patch around itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import numpy.typing as npt

BoolImage = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Candidate:
    """One proposed 2D mask of a prompt.

    Attributes:
        mask: (H, W) bool on the range image.
        score: the ranking score (higher first).
        source: ``"sam"`` (token ``token``), ``"sam+snap"``, ``"segment"`` / ``"ground"`` (geometry) or
            ``"previous"`` (the mask kept before this click, corrected by it).
        token: SAM's mask token (0-3), -1 for geometry.
        low_res: (256, 256) float32 SAM logits to refine from on the next click, or None.
        window: the SAM window it was decoded in, -1 for geometry.
    """

    mask: BoolImage
    score: float
    source: str
    token: int = -1
    low_res: Optional[npt.NDArray[np.float32]] = None
    window: int = -1

    @property
    def label(self) -> str:
        """Short text for the app's panel, e.g. ``"SAM mask 2"`` or ``"depth segment"``."""
        if self.source == "segment":
            return "depth segment"
        if self.source == "ground":
            return "ground patch"
        if self.source == "previous":
            return "previous mask, corrected"
        return f"SAM mask {self.token}" + (" (snapped)" if self.source == "sam+snap" else "")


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
           positive: npt.NDArray[np.int64], negative: npt.NDArray[np.int64], *, patch: int = 2) -> BoolImage:
    """The mask with every positive click inside and every negative click outside.

    A positive click outside the mask adds its object segment (on the ground: the patch of
    (2 patch + 1)^2 pixels around it); a negative one takes its object segment out (on the
    ground, or in a positive click's own segment: the patch around it).

    Args:
        positive, negative: (K, 2) (row, col) click pixels.
    """
    out = mask.copy()
    pos_ids = {int(segments[r, c]) for r, c in positive}
    for r, c in positive:
        sid = int(segments[r, c])
        if not out[r, c]:
            if sid and solid[sid]:
                out |= segments == sid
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


def rank(candidates: list[Candidate]) -> list[Candidate]:
    """Best first; ties keep the given order."""
    return sorted(candidates, key=lambda c: -c.score)
