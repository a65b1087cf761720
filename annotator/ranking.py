"""The rule that orders a prompt's candidates: a feature vector per candidate, a weighted sum.

``describe`` gives each candidate a few numbers (SAM's predicted IoU, how cleanly it follows the
depth segments, agreement with the clicked segment and with the previous mask, where its
boundary runs, whether it agrees with the newest click around it, how deep the click sits in
its error region, its size, its source); ``score`` weighs them (one set of weights for first
clicks, one for the clicks after), fitted on labelled scans by ``bench/fit_ranker.py``.
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np
import numpy.typing as npt

from .candidates import BoolImage, Candidate, PromptContext, Proposed, boundary, consistency, shaped
from .regions import mask_iou

SOURCES = ("sam", "sam+snap", "segment", "ground", "grow", "previous")
FEATURES = (("sam_score", "consistency", "clicked_iou", "size_to_clicked", "size_off_clicked", "log_area",
             "area_share", "ground_share", "ground_click_x_ground_share", "previous_iou", "refining_x_sam_score", "positives_in_raw",
             "negatives_in_raw", "boundary_on_segment_edges", "boundary_gradient", "boundary_on_window_edges",
             "newest_agrees_7", "newest_agrees_21", "click_depth_x_previous_iou", "click_depth_x_newest_agrees_21",
             "compact_x_clicked_iou", "compact_x_size_off_clicked", "compact_x_sam_score", "token_0", "token_1", "token_2", "token_3")
            + tuple(f"source_{s}" for s in SOURCES) + tuple(f"refining_x_source_{s}" for s in SOURCES)
            + tuple(f"ground_click_x_source_{s}" for s in SOURCES))


def _share_inside(mask: BoolImage, clicks: npt.NDArray[np.int64]) -> float:
    return float(mask[clicks[:, 0], clicks[:, 1]].mean()) if len(clicks) else 0.0


def _agrees_near(ctx: PromptContext, mask: BoolImage, radius: int) -> float:
    """Share of the filled pixels within ``radius`` of the newest click on its side of the mask
    (inside for a positive click, outside for a negative one): a candidate that fixes the error
    the click points at scores high, one that flips the click's own patch only scores low."""
    if ctx.newest is None:
        return 0.0
    r, c, positive = ctx.newest.row, ctx.newest.col, ctx.newest.positive
    h, w = mask.shape
    rows = slice(max(0, r - radius), min(h, r + radius + 1))
    cols = np.arange(c - radius, c + radius + 1) % w
    filled = ctx.segments.labels[rows][:, cols] > 0
    near = mask[rows][:, cols][filled]
    return float(np.mean(near == positive)) if near.size else 0.0


def describe(ctx: PromptContext, mask: BoolImage, *, source: str, raw: Optional[BoolImage] = None,
             sam_score: float = 0.0, token: int = -1) -> npt.NDArray[np.float64]:
    """The feature vector (``FEATURES``) of one candidate: ``mask`` as proposed, ``raw`` SAM's own mask."""
    seg = ctx.segments
    raw = mask if raw is None else raw
    area = np.count_nonzero(mask)
    filled = max(1, int(seg.areas[1:].sum()))
    ground_share = np.count_nonzero(mask & ctx.ground) / area if area else 0.0
    if ctx.clicked is not None:
        clicked_iou = mask_iou(mask, ctx.clicked)
        size = float(np.clip(np.log((area + 1) / (np.count_nonzero(ctx.clicked) + 1)), -5, 5))
    else:
        clicked_iou, size = 0.0, 0.0
    refining = ctx.kept is not None
    is_sam = source in ("sam", "sam+snap")
    edge = boundary(mask)
    n_edge = max(1, np.count_nonzero(edge))
    kinds = [source == s for s in SOURCES]
    previous_iou, agrees_21 = mask_iou(mask, ctx.kept) if refining else 0.0, _agrees_near(ctx, mask, 10)
    out = ([sam_score, consistency(raw, seg.labels, seg.areas, seg.solid) if is_sam else 1.0, clicked_iou, size,
            abs(size), np.log10(area + 1), area / filled, ground_share, ground_share * ctx.ground_click,
            previous_iou, sam_score * refining,
            _share_inside(raw, ctx.positive), _share_inside(raw, ctx.negative),
            np.count_nonzero(edge & seg.edges) / n_edge, float(ctx.gradient[edge].sum()) / n_edge,
            np.count_nonzero(edge & ctx.window_edges) / n_edge, _agrees_near(ctx, mask, 3), agrees_21,
            ctx.click_depth * previous_iou, ctx.click_depth * agrees_21,
            ctx.compactness * clicked_iou, ctx.compactness * abs(size), ctx.compactness * sam_score]
           + [is_sam and token == t for t in range(4)]
           + kinds + [k and refining for k in kinds] + [k and ctx.ground_click for k in kinds])
    return np.asarray(out, np.float64)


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


def rank(candidates: list[Candidate]) -> list[Candidate]:
    """Best first; ties keep the given order."""
    return sorted(candidates, key=lambda c: -c.score)


def ranked(ctx: PromptContext, proposed: list[Proposed], weights: Mapping[str, float]) -> list[Candidate]:
    """The prompt's candidates shaped to its clicks (``annotator.candidates.shaped``), described and
    scored with ``weights``, best first."""
    out = []
    for p in proposed:
        mask, raw, edit = shaped(ctx, p)
        f = describe(ctx, mask, source=p.source, raw=raw, sam_score=p.sam_score, token=p.token)
        out.append(Candidate(mask, score(f, weights), p.source, p.token, p.low_res, p.window, f, edit, p.image))
    return rank(out)
