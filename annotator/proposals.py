"""Zero-shot proposals: pre-labels for any scan without a trained model.

Three steps, all on the scan's range image (``PreparedScan.projection``)::

    proposals = propose(prepared, segmenter, ProposalConfig())   # segmenter None: geometry only
    labels = prelabels(proposals, session_labels)                  # accepted labels stay as they are

1. *Ground*: :func:`annotator.regions.ground_pixels` (the column walk; ``bench/proposals.py``
   compares it with Patchwork++), split into regions of one kind of surface
   (``ScanGeometry.stuff``: texture, levelness, reflectivity), one proposal per region.
2. *Clusters*: the non-ground pixels split by the Bogoslavskyi-Stachniss angle test
   (:func:`annotator.regions.region_labels`, here at ``angle_deg``), one proposal per
   cluster of at least ``min_points`` points.
3. *SAM refinement* (with a segmenter): each cluster that fits one SAM window is prompted
   with a click at its pixel farthest from its boundary plus its pixel box (never the click
   alone: that gives masks of tens of thousands of points). The rule: of SAM's candidate
   masks, the one with the highest pixel IoU with the cluster; when that IoU reaches
   ``min_agreement`` the proposal becomes the cluster's pixels inside SAM's mask (SAM trims,
   it never adds: its masks reach past the cluster into the neighbours), else the cluster
   stands as it was. The IoU is the proposal's score either way (SAM mostly acts as a
   confidence test: the clusters it agrees with are the pure ones).

Every point lies in at most one proposal. With suggestions of the scan's labels
(``Session.suggest``) each proposal takes the suggested class of most of its points. Without,
things get class 0 ("unknown") until a person names them; the ground regions get the
ontology's ground class when it has only one, else its smooth and rough ground classes for the
smoothest and roughest kinds (``ground_names``), 0 for the kinds between.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Optional

import cv2
import numpy as np
import numpy.typing as npt

from .backprojection import backproject
from .core.errors import AnnotatorError
from .core.labels import instance_of, pack_labels, semantic_of
from .core.ontology import Ontology
from .prepared import PreparedScan, check_preset
from .regions import mask_iou
from .scan_geometry import ScanGeometry
from .suggest import majority_class

if TYPE_CHECKING:
    from .segmenter import SamSegmenter

Kind = Literal["ground", "thing", "stuff"]
BoolImage = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class ProposalConfig:
    """Thresholds of :func:`propose`.

    The defaults were chosen on RELLIS-3D 000104 alone (``bench/proposals.py``; the
    measurements are in ``bench/RESULTS.md``).

    Attributes:
        angle_deg: Bogoslavskyi-Stachniss angle of the clusters (10, the paper's value).
        max_hole: empty pixels bridged inside a cluster (as ``region_labels``).
        min_points: smallest cluster offered, in points; smaller ones stay unlabelled.
        stuff_columns: a cluster wider than this many image columns is ``"stuff"`` (tree
            lines, walls, hedges: too wide for one SAM window); narrower ones are ``"thing"``.
        refine: prompt SAM with click + box when a segmenter is given.
        refine_min_points: smaller clusters are not sent to SAM (each decode costs time).
        preset: pseudo-RGB channels SAM sees (``"rin"``, as the app).
        box_margin: pixels added round the cluster's box on each side.
        min_agreement: SAM's mask trims the cluster only when their pixel IoU reaches this.
        geometry_score: the score of a proposal that has only geometry behind it.
        ground_class: raw class id for the ground proposal (None: the ontology's guess).
    """

    angle_deg: float = 10.0
    max_hole: int = 2
    min_points: int = 30
    stuff_columns: int = 512
    refine: bool = True
    refine_min_points: int = 100
    preset: str = "rin"
    box_margin: int = 2
    min_agreement: float = 0.5
    geometry_score: float = 0.5
    ground_class: Optional[int] = None


@dataclass(frozen=True)
class Proposal:
    """One pre-label: a set of points and what they probably are.

    Attributes:
        indices: (K,) int64 point indices, file order, sorted.
        kind: ``"ground"``, ``"thing"`` (a compact cluster) or ``"stuff"`` (a wide one).
        semantic: suggested raw class id; 0 = unknown, for a person to name.
        score: in [0, 1], higher first: SAM's agreement with the cluster (pixel IoU) when
            SAM was asked, else ``geometry_score``.
        refined: True when SAM's mask was kept.
    """

    indices: npt.NDArray[np.int64]
    kind: Kind
    semantic: int = 0
    score: float = 0.5
    refined: bool = False

    def __len__(self) -> int:
        return len(self.indices)


def ground_class_guess(ontology: Optional[Ontology]) -> int:
    """The ontology's ground class when it has exactly one, else 0 (unknown)."""
    if ontology is None or len(ontology.ground_ids) != 1:
        return 0
    return int(next(iter(ontology.ground_ids)))


def propose(prepared: PreparedScan, segmenter: "Optional[SamSegmenter]" = None,
            config: ProposalConfig = ProposalConfig(), *, ontology: Optional[Ontology] = None,
            suggested: Optional[npt.NDArray[np.uint32]] = None,
            exclude: Optional[npt.NDArray[np.bool_]] = None) -> list[Proposal]:
    """Zero-shot proposals of one scan: the ground's regions of one kind of surface, largest
    first, then clusters best first (disjoint).

    Args:
        prepared: the scan with its projection.
        segmenter: SAM on the scan's windows (``annotator.segmenter.SamSegmenter``), or None
            for geometry only.
        config: thresholds.
        ontology: names the ground: its one ground class, or its smooth and rough ground
            classes for the smoothest and roughest kinds (``ground_names``).
        suggested: (N,) suggested semantic ids of the points (``Session.suggest``): a proposal
            most of whose points have one suggested class is named so, whatever else.
        exclude: (N,) bool, points no proposal may hold (those a person labelled); a cluster
            with fewer than ``min_points`` others is not offered, nor sent to SAM.
    """
    if not 0.0 < config.angle_deg < 90.0:
        raise AnnotatorError(f"angle_deg must lie in (0, 90), not {config.angle_deg}")
    preset = check_preset(config.preset)
    proj = prepared.projection
    ranges = prepared.ranges
    geometry = ScanGeometry.of(prepared)
    free = np.ones(len(prepared.scan), bool) if exclude is None else ~np.asarray(exclude, bool)
    out = sorted((q for q in (Proposal(p.indices[free[p.indices]], p.kind, p.semantic, p.score)
                              for p in _ground_proposals(prepared, geometry, config, ontology)) if len(q)),
                 key=lambda p: -len(p))
    clusters = _clusters(prepared, geometry, config)
    if clusters is None:
        return _named(out, suggested)
    seg, ids = clusters
    refine = segmenter is not None and config.refine
    # every point's cluster (``_point_segments``), grouped once for all clusters
    point_seg = _point_segments(prepared, seg)
    order = np.argsort(point_seg, kind="stable")
    bounds = np.searchsorted(point_seg[order], np.r_[ids, ids + 1])
    members = {int(sid): order[a:b] for sid, a, b in zip(ids, bounds[: len(ids)], bounds[len(ids):])}
    spans = _column_spans(seg, ids)
    things = []
    for sid, (start, width) in zip(ids, spans):
        kind: Kind = "stuff" if width > config.stuff_columns else "thing"
        idx, score, refined = members[int(sid)], config.geometry_score, False
        idx = idx[free[idx]]
        if refine and kind == "thing" and len(idx) >= config.refine_min_points:
            cluster = seg == sid
            sam = _sam_mask(prepared, segmenter, preset, cluster, (start, width), config)
            if sam is not None:
                score = mask_iou(sam, cluster)
                if score >= config.min_agreement:
                    # SAM trims the cluster; what it adds beyond stays out (it reaches into the
                    # neighbours: the added pixels lower the proposals' purity)
                    idx = np.flatnonzero(backproject(sam & cluster, proj, ranges) & free)
                    refined = True
        if len(idx) >= config.min_points:
            things.append(Proposal(np.sort(idx), kind, 0, float(score), refined))
    return _named(out + sorted(things, key=lambda p: (-p.score, -len(p))), suggested)  # ties: larger first


def _ground_proposals(prepared: PreparedScan, geometry: ScanGeometry, config: ProposalConfig,
                      ontology: Optional[Ontology]) -> list[Proposal]:
    """One proposal per region of one kind of ground (``ScanGeometry.stuff``), largest first, never the
    whole mixed ground as one; a region of fewer than ``min_points`` points joins the nearest larger one."""
    proj = prepared.projection
    regions = np.where(geometry.ground & proj.filled, geometry.stuff.regions, 0)
    region_kind = np.zeros(int(regions.max()) + 1, np.int64)
    region_kind[regions.ravel()] = geometry.stuff.kinds.ravel()  # one kind per region
    counts = np.bincount(_point_segments(prepared, regions), minlength=len(region_kind))
    counts[0] = 0
    small = (counts < config.min_points)[regions] & (regions > 0)
    if small.any() and (~small & (regions > 0)).any():
        regions = _nearest_large(regions, small)
    point_region = _point_segments(prepared, regions)
    names = ground_names(geometry, ontology, config.ground_class)
    order = np.argsort(point_region, kind="stable")
    counts = np.bincount(point_region, minlength=len(region_kind))
    starts = np.r_[0, np.cumsum(counts)]
    out = []
    for r in np.argsort(counts[1:], kind="stable")[::-1] + 1:
        if counts[r] == 0:
            break
        idx = np.sort(order[starts[r]: starts[r + 1]])
        out.append(Proposal(idx, "ground", int(names.get(int(region_kind[r]), 0)), config.geometry_score))
    return out


def _nearest_large(regions: npt.NDArray[np.int32], small: BoolImage) -> npt.NDArray[np.int32]:
    """``regions`` with the ``small`` pixels given the region of the nearest pixel outside them."""
    keep = (regions > 0) & ~small
    _, nearest = cv2.distanceTransformWithLabels((~keep).astype(np.uint8), cv2.DIST_L2, 3,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
    rows, cols = np.nonzero(keep)
    lookup = np.zeros(int(nearest.max()) + 1, np.int32)
    lookup[nearest[rows, cols]] = regions[rows, cols]
    out = regions.copy()
    out[small] = lookup[nearest[small]]
    return out


def ground_names(geometry: ScanGeometry, ontology: Optional[Ontology], ground_class: Optional[int] = None
                 ) -> dict[int, int]:
    """Kind of ground (``ScanGeometry.stuff.kinds``) -> raw class id for zero-shot pre-labels: every kind
    ``ground_class`` when given or the ontology's one ground class; else, with the ontology's
    ``ground_kinds``, its smooth class for the smoothest kind (lowest mean texture) and its rough class
    for the roughest; the kinds between stay unknown (0), for a person to name."""
    kinds = geometry.stuff.kinds
    present = [k for k in range(1, int(kinds.max()) + 1) if (kinds == k).any()]
    single = ground_class if ground_class is not None else ground_class_guess(ontology)
    if single or ontology is None or len(present) < 2 or not ontology.ground_kinds:
        return {k: int(single) for k in present}
    texture = geometry.surface_images["texture"]
    by_texture = sorted(present, key=lambda k: float(np.mean(texture[kinds == k])))
    names = {k: 0 for k in present}
    names[by_texture[0]] = ontology.ground_kinds.get("smooth", 0)
    names[by_texture[-1]] = ontology.ground_kinds.get("rough", 0)
    return names


def _point_segments(prepared: PreparedScan, segments: npt.NDArray[np.int32]) -> npt.NDArray[np.int64]:
    """(N,) segment of every point: its pixel's, when its range agrees with the pixel's owner
    (``backproject``'s rule); 0 elsewhere."""
    proj = prepared.projection
    out = np.zeros(len(prepared.scan), np.int64)
    out[backproject(proj.filled, proj, prepared.ranges)] = 1
    ok = out > 0
    out[ok] = segments[proj.pixel_row[ok], proj.pixel_col[ok]]
    return out


def _named(proposals: list[Proposal], suggested: Optional[npt.NDArray[np.uint32]]) -> list[Proposal]:
    """Each proposal named by the suggested class of most of its points, when there is one."""
    if suggested is None:
        return proposals
    out = []
    for p in proposals:
        name = majority_class(suggested, p.indices)
        out.append(p if name is None else Proposal(p.indices, p.kind, name, p.score, p.refined))
    return out


def refine_region(prepared: PreparedScan, segmenter: "SamSegmenter", region: BoolImage,
                  config: ProposalConfig = ProposalConfig()) -> Optional[BoolImage]:
    """SAM's mask for one (H, W) pixel region (a click at its deepest pixel + its pixel box), the
    candidate closest to it; None when the box fits no window or they agree less than ``min_agreement``."""
    if not region.any():
        return None
    span = _column_spans(region.astype(np.int32), np.array([1]))[0]
    mask = _sam_mask(prepared, segmenter, check_preset(config.preset), region, span, config)
    if mask is None or mask_iou(mask, region) < config.min_agreement:
        return None
    return mask


def _clusters(prepared: PreparedScan, geometry: ScanGeometry, config: ProposalConfig
              ) -> Optional[tuple[npt.NDArray[np.int32], npt.NDArray[np.int64]]]:
    """(H, W) segment map and the ids of the non-ground segments with >= ``min_points`` points."""
    proj = prepared.projection
    ground = geometry.ground
    seg = geometry.clusters(config.angle_deg, config.max_hole)
    seg = np.where(proj.filled, seg, 0)  # bridged holes own no point
    is_ground = np.zeros(int(seg.max()) + 1, bool)
    is_ground[np.unique(seg[ground & proj.filled])] = True
    is_ground[0] = True
    ok = proj.projected
    counts = np.bincount(seg[proj.pixel_row[ok], proj.pixel_col[ok]], minlength=len(is_ground))
    ids = np.flatnonzero((counts >= config.min_points) & ~is_ground)
    return (seg, ids) if len(ids) else None


def _column_spans(seg: npt.NDArray[np.int32], ids: npt.NDArray[np.int64]) -> list[tuple[int, int]]:
    """(first column, width) of the columns each segment occupies, the 360-degree seam allowed
    inside: a span starts after the segment's widest run of empty columns."""
    w = seg.shape[1]
    lookup = np.full(int(seg.max()) + 1, -1, np.int64)
    lookup[ids] = np.arange(len(ids))
    rows, cols = np.nonzero(seg > 0)
    k = lookup[seg[rows, cols]]
    keep = k >= 0
    occupied = np.zeros((len(ids), w), bool)
    occupied[k[keep], cols[keep]] = True
    out = []
    for row in occupied:  # one pass per cluster over W columns, not per pixel
        used = np.flatnonzero(row)
        gaps = np.diff(np.r_[used, used[0] + w])  # gap after each occupied column, wrapping
        j = int(np.argmax(gaps))
        out.append((int(used[(j + 1) % len(used)]), w - int(gaps[j]) + 1))
    return out


def _sam_mask(prepared: PreparedScan, segmenter: "SamSegmenter", preset: str, cluster: BoolImage,
              span: tuple[int, int], config: ProposalConfig) -> Optional[BoolImage]:
    """SAM's candidate closest to ``cluster`` for a click at its deepest pixel + its pixel box,
    or None when the box fits no window."""
    h, w = cluster.shape
    start, width = span
    m = config.box_margin
    views = segmenter.windows(prepared, preset).views
    left, right = start - m, start + width - 1 + m  # unwrapped source columns
    span_w = right - left  # box width in columns, minus one
    lefts = [float(v.to_view([[float(left % w), 0.0]])[0, 0]) for v in views]
    # windows holding the whole box, unbroken; the one where it sits most centred
    fits = [k for k, u in enumerate(lefts) if u >= 0 and u + span_w <= views[k].width - 1]
    if not fits:
        return None
    k = max(fits, key=lambda j: min(lefts[j], views[j].width - 1 - lefts[j] - span_w))
    view = views[k]
    rows = np.flatnonzero(cluster.any(axis=1))
    cols = (start + np.arange(width)) % w
    crop = cluster[:, cols]  # the cluster unwrapped across the seam
    depth = cv2.distanceTransform(np.pad(crop, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    r, c = np.unravel_index(int(np.argmax(depth)), depth.shape)
    click = view.to_view([[float(cols[c]), float(r)]])
    x0 = lefts[k]
    box = [x0, view.to_view([[0.0, float(max(rows[0] - m, 0))]])[0, 1],
           x0 + span_w, view.to_view([[0.0, float(min(rows[-1] + m, h - 1))]])[0, 1]]
    pred = segmenter.predictor.predict(click, [1.0], box=box, multimask=True,
                                       embedding=segmenter.encode_view(prepared, preset, k, second=False))
    masks = [view.to_source(mk, fill=False) for mk in pred.masks]
    return max(masks, key=lambda mk: mask_iou(mk, cluster))


def proposal_index(proposals: list[Proposal], num_points: int) -> npt.NDArray[np.int32]:
    """(N,) int32 position of each point's proposal in ``proposals``, -1 where none."""
    out = np.full(num_points, -1, np.int32)
    for k, p in enumerate(proposals):
        if len(p.indices) and (p.indices.min() < 0 or p.indices.max() >= num_points):
            raise AnnotatorError(f"proposal {k} holds point indices outside 0..{num_points - 1}")
        out[p.indices] = k
    return out


def named_by_model(proposals: list[Proposal], model_labels: npt.ArrayLike) -> list[Proposal]:
    """The clusters of ``proposals`` (not the ground: it holds several classes, so a model's
    per-point classes stay there), each named by a pre-label model's labels ``model_labels`` (N,):
    the class of at least half of the cluster's labelled points (one class per object), else 0
    (a mixed cluster, where the model's per-point labels should stay)."""
    semantic = semantic_of(np.asarray(model_labels, np.uint32))
    out = []
    for p in proposals:
        if p.kind == "ground":
            continue
        inside = semantic[p.indices]
        votes = np.bincount(inside[inside != 0])
        name = int(votes.argmax()) if votes.size and votes.max() >= 0.5 * votes.sum() else 0
        out.append(Proposal(p.indices, p.kind, name, p.score, p.refined))
    return out


def is_stuff(proposal: Proposal, ontology: Optional[Ontology] = None) -> bool:
    """Whether ``proposal``, once named, is labelled without an instance id: the ground always;
    else its class is stuff in ``ontology``, or without one it is a wide cluster (``"stuff"``)."""
    if proposal.kind == "ground":
        return True
    return ontology.is_stuff(proposal.semantic) if ontology is not None else proposal.kind == "stuff"


def prelabels(proposals: list[Proposal], labels: npt.ArrayLike,
              ontology: Optional[Ontology] = None) -> npt.NDArray[np.uint32]:
    """(N,) uint32 packed labels: ``labels`` where accepted (!= 0), else the proposals' pre-labels.

    A proposal of known class that ``is_stuff`` gets (class, instance 0); every other proposal,
    the ground of unknown class included, gets its own instance id after the largest one in
    ``labels`` (class 0 while unknown), so each stays visible and selectable until a person
    names it.

    Args:
        proposals: from :func:`propose` or :func:`named_by_model` (disjoint).
        labels: (N,) uint32 packed labels of the scan; non-zero ones are never changed.
        ontology: decides which classes are stuff (see ``is_stuff``).
    """
    labels = np.asarray(labels, np.uint32)
    if labels.ndim != 1:
        raise AnnotatorError(f"labels must be (N,), got shape {labels.shape}")
    out = labels.copy()
    free = labels == 0
    instance = int(instance_of(labels).max(initial=0))
    for p in proposals:
        idx = p.indices[free[p.indices]]
        if p.semantic and is_stuff(p, ontology):
            out[idx] = pack_labels(np.full(len(idx), p.semantic))
            continue
        instance += 1
        if instance > 0xFFFF:
            raise AnnotatorError("more than 65535 instances in one scan: accept or erase some proposals first")
        out[idx] = pack_labels(np.full(len(idx), p.semantic), np.full(len(idx), instance))
    return out
