"""The rule that orders a prompt's candidates: a few physical features per candidate, a weighted sum.

Each candidate is described by ``Features`` (ratios, metres, SAM's own predicted IoU; no pixel
counts), and scored by a linear rule: one set of weights for a first click, one for the clicks
after. The weights are data (``web_assets/ranking.json``, with what they were fitted on and
how); ``fit_rule`` refits them from prompts recorded by ``bench/fit_ranker.py --record``, and
a test checks that the shipped file is what the recorded prompts give.
"""

from __future__ import annotations

import json
from dataclasses import astuple, dataclass, fields
from functools import lru_cache
from importlib import resources
from typing import Mapping, Optional

import numpy as np
import numpy.typing as npt

from .candidates import BoolImage, Candidate, PromptContext, Proposed, boundary, consistency, shaped
from .regions import mask_iou

GEOMETRY_SOURCES = ("segment", "ground", "grow", "stuff")


@dataclass(frozen=True)
class Features:
    """What the rule knows of one candidate.

    Attributes:
        sam_score: SAM's predicted IoU of the mask (0 for the geometry's candidates).
        consistency: share of the mask that does not cut an object's depth segment (1 for whole segments).
        clicked_iou: IoU with the depth segment of the clicked object (0 for a click on the ground).
        size_to_clicked: log of the candidate's pixels over the clicked segment's (clipped to +-5).
        scan_share: the candidate's share of the scan's returns.
        log_extent: log(1 + metres): the diagonal of the 3D box round the candidate's points.
        compact_clicked: ``clicked_iou`` when the clicked segment is a thing's size (a car, a
            person; fading to 0 at ``annotator.candidates.COMPACT_EXTENT`` metres).
        ground_share: share of the candidate on the ground, for a click on the ground; ...
        ground_share_off: ... and for a click on an object.
        edges_on_segments: share of the candidate's boundary on depth-segment edges.
        edges_on_windows: share of its boundary on the edges of the SAM window it was decoded in.
        agrees_near, agrees_around: share of the points within ``NEAR_M`` / ``AROUND_M`` metres of the
            newest click on the click's side (inside for a positive click, outside for a negative one).
        previous_iou: IoU with the mask kept before the click (0 on a first click).
        from_sam, snapped, from_geometry, suggested, previous: where the candidate comes from.
    """

    sam_score: float
    consistency: float
    clicked_iou: float
    size_to_clicked: float
    scan_share: float
    log_extent: float
    compact_clicked: float
    ground_share: float
    ground_share_off: float
    edges_on_segments: float
    edges_on_windows: float
    agrees_near: float
    agrees_around: float
    previous_iou: float
    from_sam: float
    snapped: float
    from_geometry: float
    suggested: float
    previous: float

    def vector(self) -> npt.NDArray[np.float64]:
        return np.asarray(astuple(self), np.float64)


FEATURES: tuple[str, ...] = tuple(f.name for f in fields(Features))


def describe(ctx: PromptContext, mask: BoolImage, *, source: str, raw: Optional[BoolImage] = None,
             sam_score: float = 0.0) -> Features:
    """The features of one candidate: ``mask`` as shaped, ``raw`` SAM's own mask of a snapped one."""
    seg = ctx.segments
    raw = mask if raw is None else raw
    area = np.count_nonzero(mask)
    on_ground = np.count_nonzero(mask & ctx.ground) / area if area else 0.0
    if ctx.clicked is not None:
        clicked_iou = mask_iou(mask, ctx.clicked)
        size = float(np.clip(np.log((area + 1) / (np.count_nonzero(ctx.clicked) + 1)), -5, 5))
    else:
        clicked_iou, size = 0.0, 0.0
    edge = boundary(mask)
    n_edge = max(1, np.count_nonzero(edge))
    is_sam = source in ("sam", "sam+snap")
    return Features(
        sam_score=sam_score,
        consistency=consistency(raw, seg.labels, seg.areas, seg.solid) if is_sam else 1.0,
        clicked_iou=clicked_iou, size_to_clicked=size, scan_share=area / max(1, int(seg.areas[1:].sum())),
        log_extent=float(np.log1p(_extent_m(ctx, mask))),
        compact_clicked=ctx.compactness * clicked_iou,
        ground_share=on_ground * ctx.ground_click, ground_share_off=on_ground * (not ctx.ground_click),
        edges_on_segments=np.count_nonzero(edge & seg.edges) / n_edge,
        edges_on_windows=np.count_nonzero(edge & ctx.window_edges) / n_edge,
        agrees_near=_agrees(ctx, mask, ctx.near_pixels), agrees_around=_agrees(ctx, mask, ctx.around_pixels),
        previous_iou=mask_iou(mask, ctx.kept) if ctx.refining else 0.0,
        from_sam=float(source == "sam"), snapped=float(source == "sam+snap"),
        from_geometry=float(source in GEOMETRY_SOURCES), suggested=float(source == "suggested"),
        previous=float(source == "previous"))


def _extent_m(ctx: PromptContext, mask: BoolImage) -> float:
    xyz = ctx.xyz[mask & (ctx.segments.labels > 0)]
    return float(np.linalg.norm(xyz.max(axis=0) - xyz.min(axis=0))) if len(xyz) else 0.0


def _agrees(ctx: PromptContext, mask: BoolImage, pixels: Optional[tuple[np.ndarray, np.ndarray]]) -> float:
    if pixels is None or not len(pixels[0]) or ctx.newest is None:
        return 0.0
    return float(np.mean(mask[pixels] == ctx.newest.positive))


# ---------------------------------------------------------------- the rule
@lru_cache(maxsize=1)
def shipped_rule() -> dict:
    """The shipped rule: ``{"first_click": {feature: weight}, "refining": {...}, ...provenance}``."""
    return json.loads(resources.files("web_assets").joinpath("ranking.json").read_text())


def score(features: Features, weights: Mapping[str, float]) -> float:
    """A candidate's score: the weighted sum of its features (higher first)."""
    return float(np.dot(features.vector(), [weights.get(name, 0.0) for name in FEATURES]))


def rank(candidates: list[Candidate]) -> list[Candidate]:
    """Best first; ties keep the given order."""
    return sorted(candidates, key=lambda c: -c.score)


DUPLICATE_IOU = 0.95  # a candidate this alike a better one is not shown again


def ranked(ctx: PromptContext, proposed: list[Proposed], weights: Mapping[str, float]) -> list[Candidate]:
    """The prompt's candidates shaped to its clicks (``annotator.candidates.shaped``), described and
    scored with ``weights``, best first, without near-duplicates (``distinct``)."""
    out = []
    for p in proposed:
        mask, raw, edit = shaped(ctx, p)
        f = describe(ctx, mask, source=p.source, raw=raw, sam_score=p.sam_score)
        out.append(Candidate(mask, score(f, weights), p.source, p.token, p.low_res, p.window, f.vector(), edit,
                             p.image))
    return distinct(rank(out))


def distinct(candidates: list[Candidate], max_iou: float = DUPLICATE_IOU) -> list[Candidate]:
    """The candidates (best first) less each one whose mask overlaps a better one's by IoU > ``max_iou``."""
    kept: list[Candidate] = []
    for c in candidates:
        if all(mask_iou(c.mask, k.mask) <= max_iou for k in kept):
            kept.append(c)
    return kept


def fit_rule(prompts: list[tuple[np.ndarray, np.ndarray]], *, l2: float = 0.01, temperature: float = 0.05
             ) -> dict[str, float]:
    """Weights whose softmax over each prompt's candidates matches the softmax of their IoUs.

    ``prompts``: per prompt, its candidates' (K, F) features (``FEATURES`` order) and (K,) IoUs
    with the object. A listwise loss (only the order within a prompt is fitted, not how hard an
    object is), L2 on standardised features, solved with L-BFGS in float64: the same prompts
    give the same weights. Returned in raw units, rounded to 4 decimals."""
    import torch

    groups = [(f - f.mean(axis=0), iou) for f, iou in prompts if len(iou) > 1]
    scale = np.concatenate([f for f, _ in groups]).std(axis=0) + 1e-9
    feats = [torch.tensor(f / scale, dtype=torch.float64) for f, _ in groups]
    targets = [torch.softmax(torch.tensor(iou, dtype=torch.float64) / temperature, 0) for _, iou in groups]
    w = torch.zeros(len(FEATURES), dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.LBFGS([w], max_iter=600, line_search_fn="strong_wolfe")

    def loss():
        optimiser.zero_grad()
        value = sum(-(t * torch.log_softmax(f @ w, 0)).sum() for f, t in zip(feats, targets)) / len(feats)
        value = value + l2 * (w ** 2).sum()
        value.backward()
        return value

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the same sums in the same order: the same weights on any machine
    try:
        optimiser.step(loss)
    finally:
        torch.set_num_threads(threads)
    return {name: round(float(v), 4) for name, v in zip(FEATURES, w.detach().numpy() / scale)}
