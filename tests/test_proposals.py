"""Zero-shot proposals: ground, range-image clusters and SAM's click + box refinement.

On the synthetic demo frame (ground truth exact) and, when ../shared/data is there, on
RELLIS-3D 000104, where the thresholds sit a little below what bench/proposals.py measures
(ground IoU 0.914, cluster purity 0.904, SAM-trimmed proposals 0.972).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from annotator.core.errors import AnnotatorError
from annotator.core.labels import instance_of, pack_labels, semantic_of
from annotator.core.ontology import Ontology, load_ontology
from annotator.io import load_scan
from annotator.prepared import PreparedScan
from annotator.proposals import (Proposal, ProposalConfig, _column_spans, ground_class_guess, named_by_model, prelabels,
                                 proposal_index, propose)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> PreparedScan:
    from annotator.cli import main

    out = tmp_path_factory.mktemp("demo")
    assert main(["demo-data", str(out), "--frames", "1"]) == 0
    return PreparedScan(load_scan(out / "sequences" / "00" / "velodyne" / "000000.bin"))


@pytest.fixture(scope="module")
def rellis() -> PreparedScan:
    from conftest import shared_file

    return PreparedScan(load_scan(shared_file("rellis", "000104.bin")))


def _ground_iou(proposals: list[Proposal], gt: np.ndarray, counted: np.ndarray) -> float:
    pred = np.zeros(len(gt), bool)
    for p in proposals:
        if p.kind == "ground":
            pred[p.indices] = True
    return float((pred & gt & counted).sum() / ((pred | gt) & counted).sum())


def _purity(proposals: list[Proposal], gt: np.ndarray, counted: np.ndarray) -> float:
    """Majority-class share of each non-ground proposal's counted points, point-weighted."""
    major = total = 0
    for p in proposals:
        g = gt[p.indices[counted[p.indices]]]
        if p.kind != "ground" and len(g):
            major += np.unique(g, return_counts=True)[1].max()
            total += len(g)
    return major / total


def _check_disjoint(proposals: list[Proposal], n: int) -> None:
    seen = np.zeros(n, np.int64)
    for p in proposals:
        assert p.indices.dtype == np.int64 and np.all(np.diff(p.indices) > 0)
        seen[p.indices] += 1
    assert seen.max() == 1, "a point lies in two proposals"


def test_demo_ground_and_clusters(demo):
    scan = demo.scan
    gt = semantic_of(scan.labels)
    counted = scan.valid & (gt != 0)
    ontology = load_ontology("rellis")
    proposals = propose(demo, None, ProposalConfig(), ontology=ontology)
    ground = [p for p in proposals if p.kind == "ground"]
    # the ground split by kind of surface, largest first, never one mixed ground proposal
    assert len(ground) >= 2 and proposals[: len(ground)] == ground
    assert [len(p) for p in ground] == sorted((len(p) for p in ground), reverse=True)
    assert len(ground[0]) < 0.5 * sum(len(p) for p in ground)
    # rellis has six ground classes: the kinds get its smooth and rough ones (concrete, grass) or none
    assert {p.semantic for p in ground} <= {0, 3, 23}
    things = proposals[len(ground):]
    assert all(p.kind in ("thing", "stuff") and p.semantic == 0 and not p.refined for p in things)
    assert len(things) > 20
    _check_disjoint(proposals, len(scan))
    assert scan.valid[np.concatenate([p.indices for p in proposals])].all()  # no-returns stay out
    gt_ground = np.isin(gt, sorted(ontology.ground_ids))
    assert _ground_iou(proposals, gt_ground, counted) > 0.96  # measured 0.979
    assert _purity(proposals, gt, counted) > 0.98  # measured 1.000
    # the demo's objects are separate: each large one is mostly one proposal (instance purity too)
    assert _purity(proposals, scan.labels, counted & ~gt_ground) > 0.95


def test_prelabels_never_overwrite_accepted_labels(demo):
    proposals = propose(demo, None, ProposalConfig(ground_class=3))
    n = len(demo.scan)
    rng = np.random.default_rng(0)
    labels = np.zeros(n, np.uint32)
    accepted = rng.random(n) < 0.3
    labels[accepted] = pack_labels(np.full(accepted.sum(), 17), np.full(accepted.sum(), 7))
    out = prelabels(proposals, labels)
    assert out.dtype == np.uint32 and out.shape == (n,)
    assert np.array_equal(out[accepted], labels[accepted])
    where = proposal_index(proposals, n)
    free = ~accepted
    # the ground: its class, instance 0; every other proposal its own new instance, class unknown
    n_ground = sum(p.kind == "ground" for p in proposals)
    g = free & (where >= 0) & (where < n_ground)
    assert g.any() and np.all(out[g] == 3)
    things = free & (where >= n_ground)
    assert np.all(semantic_of(out[things]) == 0) and np.all(instance_of(out[things]) > 7)
    per = {int(k): np.unique(instance_of(out[things & (where == k)])) for k in np.unique(where[things])}
    assert all(len(v) == 1 for v in per.values())
    assert len({int(v[0]) for v in per.values()}) == len(per)
    assert np.all(out[free & (where < 0)] == 0)  # no proposal: stays unlabelled
    # a second pass over its own output changes nothing: everything labelled counts as accepted
    assert np.array_equal(prelabels(proposals, out), out)
    # a ground region of unknown class is an instance of class 0 like the things, so it stays visible
    unknown = prelabels(propose(demo, None, ProposalConfig()), np.zeros(n, np.uint32))
    ground = proposals[0].indices
    assert np.all(semantic_of(unknown[ground]) == 0) and len(np.unique(instance_of(unknown[ground]))) == 1
    assert instance_of(unknown[ground])[0] > 0


def test_proposals_are_named_by_the_suggestions(demo):
    """With suggestions of the scan's labels, each proposal takes the class most of its points are suggested."""
    n = len(demo.scan)
    gt = semantic_of(demo.scan.labels)
    plain = propose(demo, None, ProposalConfig())
    named = propose(demo, None, ProposalConfig(), suggested=gt)  # suggestions as good as the truth
    assert [len(p) for p in named] == [len(p) for p in plain]
    for p in named:
        votes = np.bincount(gt[p.indices])
        if votes.max() > 0.5 * len(p) and votes.argmax():
            assert p.semantic == votes.argmax()
    assert sum(p.semantic != 0 for p in named) > 0.8 * len(named)


def test_a_models_labels_name_each_cluster_by_their_majority_and_leave_the_ground():
    """``named_by_model``: a cluster takes the class of at least half its model-labelled points;
    a mixed one gets 0, the ground is left out (its per-point classes stay the model's)."""
    model = pack_labels(np.array([9, 9, 40, 40, 3, 0, 50, 50, 51, 51, 51, 7, 7], np.uint32))
    proposals = [Proposal(np.arange(0, 2), "ground", 9),
                 Proposal(np.arange(2, 6), "thing"),  # 40 40 3 and one unlabelled point: 40, 2 of 3
                 Proposal(np.arange(6, 11), "stuff"),  # 50 50 51 51 51: 51, 3 of 5
                 Proposal(np.arange(11, 13), "thing")]
    named = named_by_model(proposals, model)
    assert [p.kind for p in named] == ["thing", "stuff", "thing"]
    assert [p.semantic for p in named] == [40, 51, 7]
    mixed = named_by_model([Proposal(np.arange(5, 10), "thing")],
                           pack_labels(np.array([0] * 5 + [50, 51, 52, 53, 53], np.uint32)))
    assert mixed[0].semantic == 0  # 2 of 5: no class holds half
    # which named proposals get an instance id: the ontology's things, not its stuff
    onto = load_ontology("rellis")
    stuff_id = min(onto.stuff_ids - {0})
    thing_id = min(i for i in onto.labels if not onto.is_stuff(i))
    pair = [Proposal(np.array([0, 1]), "thing", stuff_id), Proposal(np.array([2]), "stuff", thing_id)]
    out = prelabels(pair, np.zeros(3, np.uint32), onto)
    assert list(instance_of(out)) == [0, 0, 1] and list(semantic_of(out)) == [stuff_id, stuff_id, thing_id]
    assert list(instance_of(prelabels(pair, np.zeros(3, np.uint32)))) == [1, 1, 0]  # no ontology: by kind


def test_bad_input_is_a_one_line_error(demo):
    with pytest.raises(AnnotatorError, match="angle_deg"):
        propose(demo, None, ProposalConfig(angle_deg=0))
    with pytest.raises(AnnotatorError, match="preset"):
        propose(demo, None, ProposalConfig(preset="abc"))
    with pytest.raises(AnnotatorError, match=r"\(N,\)"):
        prelabels([], np.zeros((3, 2), np.uint32))
    with pytest.raises(AnnotatorError, match="outside"):
        proposal_index([Proposal(np.array([5], np.int64), "thing")], 3)


def test_ground_class_guess_from_the_ontology():
    assert ground_class_guess(None) == 0
    assert ground_class_guess(load_ontology("rellis")) == 0  # several ground classes: unknown
    one = replace(load_ontology("rellis"), ground_ids=frozenset({3}))
    assert isinstance(one, Ontology) and ground_class_guess(one) == 3


def test_column_spans_cross_the_seam():
    seg = np.zeros((4, 20), np.int32)
    seg[1, [18, 19, 0, 1]] = 1  # across the seam
    seg[2, 5:9] = 2
    seg[0, [3, 12]] = 3  # two runs: the span skips the wider gap
    assert _column_spans(seg, np.array([1, 2, 3])) == [(18, 4), (5, 4), (3, 10)]


def test_rellis_ground_and_cluster_purity(rellis):
    scan = rellis.scan
    gt = semantic_of(scan.labels)
    counted = scan.valid & (gt != 0)
    ontology = load_ontology("rellis")
    proposals = propose(rellis, None, ProposalConfig(), ontology=ontology)
    _check_disjoint(proposals, len(scan))
    assert _ground_iou(proposals, np.isin(gt, sorted(ontology.ground_ids)), counted) > 0.90  # measured 0.914
    assert _purity(proposals, gt, counted) > 0.89  # measured 0.904
    assert 50 < len(proposals) < 200


@pytest.mark.slow
def test_rellis_sam_trims_the_clusters_it_agrees_with(sam_model, rellis):
    from annotator.segmenter import SamSegmenter, SegmenterConfig

    scan = rellis.scan
    gt = semantic_of(scan.labels)
    counted = scan.valid & (gt != 0)
    config = ProposalConfig()
    geometry = propose(rellis, None, config)
    refined = propose(rellis, SamSegmenter(SegmenterConfig(threads=1)), config)
    _check_disjoint(refined, len(scan))
    trimmed = [p for p in refined if p.refined]
    assert len(trimmed) >= 8  # measured 15
    assert _purity(trimmed, gt, counted) > 0.95  # measured 0.972
    where = proposal_index(geometry, len(scan))
    for p in trimmed:
        assert p.score >= config.min_agreement
        cluster = geometry[where[p.indices[0]]]
        assert np.isin(p.indices, cluster.indices).all()  # SAM trims, never adds
    for p in refined:
        if not p.refined and p.kind != "ground":  # SAM disagreed or was not asked: the cluster stands
            assert np.array_equal(p.indices, geometry[where[p.indices[0]]].indices)
