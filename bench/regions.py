"""Geometric regions on real scans: ground IoU and the click-1 connected region per class.

Ground IoU over labelled (non-void) points: RELLIS-3D 000104 (ground = dirt, grass, asphalt,
concrete, puddle, mud) and SemanticKITTI 000750 (road, parking, sidewalk, other-ground,
lane-marking, terrain), for the points owning their pixel and for every point (a point takes
its pixel's decision). Then, for the standard objects of bench/clicks.py (connected components
of each class, >= 200 points), the point IoU of ``connected_region`` around the click-1 pixel
(farthest from the object's boundary), back-projected like a SAM mask, per class.

    .venv/bin/python bench/regions.py [--only rellis] [--angle 10] [--max-hole 2]
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from _protocol import farthest_from_boundary, load_scans, objects_of, point_iou

from annotator.backprojection import backproject
from annotator.core.ontology import load_ontology
from annotator.regions import ground_pixels, region_labels


def _iou(pred: np.ndarray, gt: np.ndarray, among: np.ndarray) -> float:
    return point_iou(pred, gt, among, empty=float("nan"))


def _ms(fn, repeat: int = 9) -> float:
    """Median wall time in ms (the machine is shared: the median resists other jobs' bursts)."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1000)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="substring of the scan names to run")
    ap.add_argument("--demo-frames", type=int, default=0)
    ap.add_argument("--angle", type=float, default=5.0, help="Bogoslavskyi-Stachniss angle (degrees)")
    ap.add_argument("--max-hole", type=int, default=2, help="empty pixels bridged between neighbours")
    ap.add_argument("--min-points", type=int, default=200, help="smallest object")
    args = ap.parse_args()
    print(f"{'scan':<22} {'size':>8} {'ground IoU owners':>17} {'all pts':>7} {'ground ms':>9} {'labels ms':>9}")
    per_class: dict[str, dict[int, list[float]]] = {}
    for bs in load_scans(args.demo_frames, only=args.only):
        proj, pts = bs.projection, bs.scan.points
        ground = ground_pixels(proj, pts)
        labels = region_labels(proj, pts, ground, angle_deg=args.angle, max_hole=args.max_hole)
        g_ms = _ms(lambda: ground_pixels(proj, pts))
        l_ms = _ms(lambda: region_labels(proj, pts, ground, angle_deg=args.angle, max_hole=args.max_hole))
        if bs.ontology is not None:  # ground classes from the ontology file
            gt = np.isin(bs.gt, sorted(load_ontology(bs.ontology).ground_ids))
            pred = proj.points_in(ground)
            own = _iou(pred, gt, bs.labelled & proj.is_owner)
            every = _iou(pred, gt, bs.labelled)
            g_text = f"{own:>17.3f} {every:>7.3f}"
        else:
            g_text = f"{'-':>17} {'-':>7}"
        print(f"{bs.name:<22} {proj.shape[0]:>3}x{proj.shape[1]:<4} {g_text} {g_ms:>9.1f} {l_ms:>9.1f}")
        group = per_class.setdefault(bs.name.split("/")[0] + ("" if bs.ontology else " (objects)"), defaultdict(list))
        lab = bs.labelled
        for cls, obj in objects_of(bs, args.min_points):
            obj_pix = np.zeros(proj.shape, bool)
            vis = obj & proj.is_owner
            obj_pix[proj.pixel_row[vis], proj.pixel_col[vis]] = True
            r, c = farthest_from_boundary(obj_pix)
            region = backproject(labels == labels[r, c], proj, bs.scan.range)
            group[cls].append(_iou(region, obj, lab))
    names = load_ontology("semantic-kitti").labels
    rellis_names = load_ontology("rellis").labels
    print("\nconnected region around click 1: mean point IoU per class (objects)")
    for group, classes in per_class.items():
        lookup = rellis_names if group.startswith(("rellis", "demo")) else names
        allv = [v for vs in classes.values() for v in vs]
        if not allv:
            continue
        parts = [f"{lookup.get(c, c)} {np.mean(v):.2f} ({len(v)})" for c, v in sorted(classes.items())]
        print(f"  {group:<20} mean {np.mean(allv):.3f} over {len(allv)}: " + ", ".join(parts))


if __name__ == "__main__":
    main()
