"""Zero-shot proposals (annotator/proposals.py) on real scans: ground IoU, cluster purity, SAM.

Per scan: ground IoU over labelled (non-void) points, all points and the points owning their
pixel (ground classes from the ontology file); Patchwork++ on the same scan when
``pypatchworkpp`` imports; then, over the non-ground proposals,

- purity: the share of a proposal's labelled points that belong to its majority ground-truth
  class, point-weighted over the proposals (sum of majority counts / sum of labelled points);
- coverage: the share of labelled non-ground points that lie in some proposal (purity alone
  would reward cutting everything into single points);
- object IoU: for every ground-truth object of bench/_protocol.py (a connected component of
  one class, >= 200 points), the best point IoU of one proposal, averaged;

for the geometric clusters alone and after SAM's click + box refinement, with the time per
scan (geometry; SAM decodes after the windows are encoded; the encodes apart).

The defaults of ProposalConfig were chosen on RELLIS-3D 000104 alone; the demo frame,
SemanticKITTI 000750 and KITTI 004139 are held out and only reported. KITTI's labels hold the
boxed objects only (everything else is void), so its purity counts object points alone
(a car fused with the road is not seen) and is measured per instance, not per class.

    ANNOTATOR_EMBEDDING_CACHE=/tmp/clicks-emb .venv/bin/python bench/proposals.py [--only rellis]
        [--no-sam] [--set angle_deg=15 --set min_points=100]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from _common import SHARED  # noqa: E402
from _protocol import BenchScan, load_scans, objects_of, point_iou  # noqa: E402

from annotator.core.labels import semantic_of  # noqa: E402
from annotator.core.ontology import load_ontology  # noqa: E402
from annotator.prepared import PreparedScan  # noqa: E402
from annotator.proposals import Proposal, ProposalConfig, proposal_index, propose  # noqa: E402
from annotator.regions import estimate_sensor_height  # noqa: E402


def _iou(pred: np.ndarray, gt: np.ndarray, among: np.ndarray) -> float:
    return point_iou(pred, gt, among, empty=float("nan"))


def purity(proposals: list[Proposal], gt: np.ndarray, labelled: np.ndarray) -> tuple[float, int]:
    """Point-weighted majority share over the non-ground proposals, and the labelled points counted."""
    major = total = 0
    for p in proposals:
        if p.kind == "ground":
            continue
        g = gt[p.indices[labelled[p.indices]]]
        if len(g):
            major += np.unique(g, return_counts=True)[1].max()
            total += len(g)
    return (major / total if total else float("nan")), total


def _one_purity(p: Proposal, gt: np.ndarray, labelled: np.ndarray) -> float:
    g = gt[p.indices[labelled[p.indices]]]
    return float(np.unique(g, return_counts=True)[1].max() / len(g)) if len(g) else np.nan


def coverage(proposals: list[Proposal], labelled_things: np.ndarray) -> float:
    inside = np.zeros(len(labelled_things), bool)
    for p in proposals:
        if p.kind != "ground":
            inside[p.indices] = True
    n = labelled_things.sum()
    return float((inside & labelled_things).sum() / n) if n else float("nan")


def object_iou(proposals: list[Proposal], objects: list[tuple[int, np.ndarray]], labelled: np.ndarray) -> float:
    """Mean over ground-truth objects of the best point IoU of one non-ground proposal."""
    if not objects:
        return float("nan")
    masks = []
    for p in proposals:
        if p.kind != "ground":
            m = np.zeros(len(labelled), bool)
            m[p.indices] = True
            masks.append(m)
    best = [max((_iou(m, obj, labelled) for m in masks), default=0.0) for _, obj in objects]
    return float(np.mean(best))


def patchwork_ground(bs: BenchScan):
    """(N,) bool ground of Patchwork++ (a point's pixel decides, like ours) and its ms, or None."""
    try:
        import pypatchworkpp
    except ImportError:
        return None
    proj, pts, valid = bs.projection, bs.scan.points, bs.scan.valid
    params = pypatchworkpp.Parameters()
    z = proj.image_of(pts[:, 2])
    params.sensor_height = estimate_sensor_height(z, proj.filled)  # ours, as the column walk gets it
    params.verbose = False
    idx = np.flatnonzero(valid)
    xyzi = np.c_[pts[idx], np.zeros(len(idx))].astype(np.float64)
    pw = pypatchworkpp.patchworkpp(params)
    t = time.perf_counter()
    pw.estimateGround(xyzi)
    ms = (time.perf_counter() - t) * 1000
    ground = np.zeros(len(pts), bool)
    ground[idx[np.asarray(pw.getGroundIndices(), np.int64)]] = True
    return ground, ms


def _ground_of(proposals: list[Proposal], n: int) -> np.ndarray:
    out = np.zeros(n, bool)
    for p in proposals:
        if p.kind == "ground":
            out[p.indices] = True
    return out


def _fresh(bs: BenchScan) -> PreparedScan:
    """A new prepared scan that has only its projection (so ground and clusters are timed, not memoised)."""
    return PreparedScan(bs.scan, bs.prepared.profile, projection=bs.projection)


def _ms(fn, repeat: int = 5):
    times, result = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1000), result


def _parse_sets(items: list[str]) -> dict:
    out = {}
    fields = {f.name: f for f in dataclasses.fields(ProposalConfig)}
    for item in items:
        name, _, text = item.partition("=")
        if name not in fields:
            raise SystemExit(f"--set {item}: no ProposalConfig field {name!r}")
        default = getattr(ProposalConfig, name)
        if isinstance(default, bool):
            out[name] = text.lower() in ("1", "true", "yes", "on")
        elif isinstance(default, (int, float)) and not isinstance(default, bool):
            out[name] = type(default)(text)
        else:
            out[name] = None if text == "none" else text
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="substring of the scan names to run")
    ap.add_argument("--demo-frames", type=int, default=1)
    ap.add_argument("--no-sam", action="store_true", help="geometry only")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="a ProposalConfig field")
    args = ap.parse_args()
    base = ProposalConfig(**_parse_sets(args.set))
    print(f"config: {base}")
    segmenter = None
    if not args.no_sam:
        from annotator.segmenter import SamSegmenter, SegmenterConfig

        segmenter = SamSegmenter(SegmenterConfig(threads=1))
    rows = []
    for bs in load_scans(args.demo_frames, only=args.only):
        preset = base.preset if bs.presets is None or base.preset in bs.presets else sorted(bs.presets)[-1]
        config = dataclasses.replace(base, preset=preset)
        n = len(bs.scan)
        # KITTI: objects only, one instance per box; purity per instance there
        gt = bs.gt
        if bs.name.startswith("kitti"):  # objects only, one instance per box: purity per instance
            gt = np.fromfile(SHARED / "kitti" / "004139_objects.label", dtype=np.uint32)
        lab = bs.labelled
        ontology = load_ontology(bs.ontology) if bs.ontology else None
        g_ms, geo = _ms(lambda: propose(_fresh(bs), None, config, ontology=ontology))
        stuff = sum(p.kind == "stuff" for p in geo)
        text = f"{bs.name:<22} {len(geo) - 1:>4} clusters ({stuff} stuff), geometry {g_ms:6.1f} ms"
        if ontology is not None:
            gt_ground = np.isin(semantic_of(bs.gt), sorted(ontology.ground_ids))
            ours = _ground_of(geo, n)
            text += (f" | ground IoU {_iou(ours, gt_ground, lab):.3f} (owners "
                     f"{_iou(ours, gt_ground, lab & bs.projection.is_owner):.3f})")
            pw = patchwork_ground(bs)
            if pw is not None:
                text += f", Patchwork++ {_iou(pw[0], gt_ground, lab):.3f} in {pw[1]:.1f} ms"
            things = lab & ~gt_ground
        else:
            things = lab
        print(text)
        objects = objects_of(bs)
        variants = [("clusters", geo, g_ms, 0.0)]
        if segmenter is not None:
            t = time.perf_counter()
            for k in segmenter.encode_order(bs.prepared, preset):
                segmenter.encode_view(bs.prepared, preset, k, second=False)
            enc = time.perf_counter() - t
            t = time.perf_counter()
            refined = propose(bs.prepared, segmenter, config, ontology=ontology)
            variants.append(("SAM click+box", refined, (time.perf_counter() - t) * 1000, enc))
        for name, props, ms, enc in variants:
            pur, counted = purity(props, gt, lab)
            k_ref = sum(p.refined for p in props)
            ref = [p for p in props if p.refined]
            ref_pur, _ = purity(ref, gt, lab)
            # the clusters SAM trimmed, as they were: selection and trimming apart
            where = proposal_index(geo, n)
            before, _ = purity([geo[where[p.indices[0]]] for p in ref], gt, lab)
            med = np.nanmedian([_one_purity(p, gt, lab) for p in props if p.kind != "ground"] or [np.nan])
            print(f"  {name:<14} purity {pur:.3f} over {counted} pts | coverage {coverage(props, things):.3f}"
                  f" | object IoU {object_iou(props, objects, lab):.3f} ({len(objects)})"
                  f" | median {med:.3f} | SAM trimmed {k_ref}/{len(props) - 1}: purity {ref_pur:.3f}"
                  f" (as clusters {before:.3f})"
                  f" | {ms:.0f} ms per scan" + (f" + encode {enc:.1f} s" if enc else ""))
            rows.append((bs.name, name, pur))
    print("\nsummary (RELLIS-3D chose the defaults; the others are held out)")
    for scan, name, pur in rows:
        print(f"  {scan:<22} {name:<14} purity {pur:.3f}")


if __name__ == "__main__":
    main()
