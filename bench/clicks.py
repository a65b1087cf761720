"""Click benchmark: the standard interactive-segmentation protocol on LiDAR range images.

Objects are connected components of each class in the range image (>= 200 points). Click 1
goes to the object's pixel farthest from its boundary; each next click to the centre of the
largest error region (positive on a miss, negative on a false positive), up to 10 clicks.
Points whose ground truth is void (0) count neither as hits nor as errors. Reported per
channel preset: mean point IoU after 1/3/5 clicks, NoC@80/85/90, click latency with a cached
embedding (median, p95) and encoder time per scan.

    .venv/bin/python bench/clicks.py [--presets rir,iii,nnn,rrr] [--max-objects 25] [--json out.json]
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

import cv2
import numpy as np

from _common import SHARED

os.environ.setdefault("ANNOTATOR_EMBEDDING_CACHE", "")  # measure the encoder, not the disk cache

from annotator.core import Scan
from annotator.io import load_scan  # noqa: E402
from annotator.core.labels import semantic_of  # noqa: E402
from annotator.core.ontology import load_ontology  # noqa: E402
from annotator.segmenter import SamSegmenter, SegmenterConfig  # noqa: E402
from annotator.session import Session  # noqa: E402

MAX_CLICKS = 10
THRESHOLDS = (0.80, 0.85, 0.90)


@dataclass
class ObjectResult:
    scan: str
    semantic: int
    points: int
    ious: list[float] = field(default_factory=list)
    latencies_ms: list[float] = field(default_factory=list)


def objects_of(session: Session, gt_semantic: np.ndarray, min_points: int = 200, ignore=(0,)):
    """Connected components of each class in the range image, as (semantic, (N,) bool) pairs."""
    proj = session.projection
    owner = proj.owner
    out = []
    for cls in np.unique(gt_semantic[session.scan.valid]):
        if cls in ignore:
            continue
        pix = np.zeros(proj.shape, np.uint8)
        pix[proj.filled] = gt_semantic[owner[proj.filled]] == cls
        n, comp = cv2.connectedComponents(pix, connectivity=8)
        for k in range(1, n):
            pts = proj.points_in(comp == k) & (gt_semantic == cls)
            if pts.sum() >= min_points:
                out.append((int(cls), pts))
    return out


def _click_at(region: np.ndarray) -> tuple[int, int]:
    """The pixel of a region farthest from its boundary (image borders count as boundary)."""
    padded = np.pad(region.astype(np.uint8), 1)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
    r, c = np.unravel_index(int(dist.argmax()), dist.shape)
    return int(r), int(c)


def _largest_region(mask: np.ndarray) -> tuple[int, np.ndarray]:
    n, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return 0, mask
    sizes = np.bincount(comp.ravel())
    sizes[0] = 0
    k = int(sizes.argmax())
    return int(sizes[k]), comp == k


def run_object(session: Session, obj: np.ndarray, labelled: np.ndarray, clean: bool = False) -> tuple[list[float], list[float]]:
    """Simulate up to 10 clicks on one object; returns point IoU and latency (ms) per click."""
    proj = session.projection
    obj_pix = np.zeros(proj.shape, bool)
    obj_pix[proj.pixel_row[obj & proj.is_owner], proj.pixel_col[obj & proj.is_owner]] = True
    lab_pix = proj.image_of(labelled, fill=False)
    pos, neg = [_click_at(obj_pix)], []
    ious, lat = [], []
    for _ in range(MAX_CLICKS):
        t = time.perf_counter()
        mask = session.prompt_pixels(pos, neg if neg else np.zeros((0, 2), int), clean=clean)
        lat.append((time.perf_counter() - t) * 1000)
        inter = (mask & obj & labelled).sum()
        union = ((mask | obj) & labelled).sum()
        ious.append(float(inter / union) if union else 0.0)
        if ious[-1] >= THRESHOLDS[-1]:
            break
        mpix = proj.image_of(mask, fill=False)
        fn_size, fn = _largest_region(obj_pix & ~mpix)
        fp_size, fp = _largest_region(mpix & ~obj_pix & lab_pix)
        if fn_size == 0 and fp_size == 0:
            break
        if fn_size >= fp_size:
            pos.append(_click_at(fn))
        else:
            neg.append(_click_at(fp))
    ious += [ious[-1]] * (MAX_CLICKS - len(ious))  # converged: IoU stays
    return ious, lat


def noc(ious: list[float], thr: float) -> int:
    """Number of clicks to reach ``thr`` (MAX_CLICKS when never reached)."""
    return next((k + 1 for k, v in enumerate(ious) if v >= thr), MAX_CLICKS)


def bench_scan(name: str, scan: Scan, gt: np.ndarray, preset: str, max_objects: int, ignore=(0,),
               config: SegmenterConfig = SegmenterConfig(), clean: bool = False):
    session = Session(scan, label_path=Path(tempfile.gettempdir()) / "clicks.label",
                      segmenter=SamSegmenter(preset, config=config), channels=preset)
    t = time.perf_counter()
    session.prepare()
    session.segmenter.encode_all()
    encode_s = time.perf_counter() - t
    objs = objects_of(session, gt, ignore=ignore)
    objs.sort(key=lambda o: -o[1].sum())
    labelled = ~np.isin(gt, ignore) & scan.valid
    results = []
    for cls, obj in objs[:max_objects]:
        ious, lat = run_object(session, obj, labelled, clean)
        results.append(ObjectResult(name, cls, int(obj.sum()), ious, lat))
    return results, encode_s, len(session.segmenter.views)


def summarise(results: list[ObjectResult]) -> dict:
    ious = np.array([r.ious for r in results])
    lat = np.concatenate([r.latencies_ms for r in results])
    return {
        "objects": len(results),
        "iou@1": float(ious[:, 0].mean()), "iou@3": float(ious[:, 2].mean()), "iou@5": float(ious[:, 4].mean()),
        **{f"noc@{int(t * 100)}": float(np.mean([noc(r.ious, t) for r in results])) for t in THRESHOLDS},
        "latency_ms_median": float(np.median(lat)), "latency_ms_p95": float(np.percentile(lat, 95)),
    }


def datasets(demo_frames: int, rellis_sensor: str | None = None):
    """(name, scan, ground-truth semantic ids, presets allowed, ignored ids) of each benchmark scan."""
    out = []
    demo_root = Path(tempfile.gettempdir()) / f"clicks_demo_{demo_frames}"
    if not (demo_root / "sequences" / "00" / "velodyne" / f"{demo_frames - 1:06d}.bin").exists():
        from annotator.cli import main

        main(["demo-data", str(demo_root), "--frames", str(demo_frames)])
    for k in range(demo_frames):
        scan = load_scan(demo_root / "sequences" / "00" / "velodyne" / f"{k:06d}.bin")
        out.append((f"demo/{k:06d}", scan, semantic_of(scan.labels), None, (0,)))
    rellis = SHARED / "rellis" / "000104.bin"
    if rellis.exists():
        scan = load_scan(rellis, rellis_sensor)
        out.append(("rellis/000104", scan, semantic_of(scan.labels), None, (0,)))
    kitti = SHARED / "semantickitti-o3dml" / "000750_points.npy"
    if kitti.exists():
        scan = load_scan(kitti)
        train = np.load(SHARED / "semantickitti-o3dml" / "000750_labels.npy").reshape(-1)
        raw = load_ontology("semantic-kitti").to_raw(train)
        out.append(("semantickitti/000750", scan, raw.astype(np.uint32), {"rrr", "hhh"}, (0,)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default="rir,iii,nnn,rrr")
    ap.add_argument("--max-objects", type=int, default=25, help="largest objects per scan")
    ap.add_argument("--demo-frames", type=int, default=2)
    ap.add_argument("--only", help="substring of the scan names to run")
    ap.add_argument("--json", help="write all results here")
    ap.add_argument("--window", type=int, default=SegmenterConfig.window_width, help="view width in columns")
    ap.add_argument("--overlap", type=int, default=SegmenterConfig.overlap, help="columns shared by neighbouring views")
    ap.add_argument("--view-height", type=int, default=SegmenterConfig.view_height, help="rows of a view after stretching")
    ap.add_argument("--no-refine", action="store_true", help="do not feed the previous mask back to SAM")
    ap.add_argument("--clean", action="store_true", help="3D clean-up: keep depth-connected parts holding a click")
    ap.add_argument("--rellis-sensor", help="sensor profile (name or .json) for the RELLIS scan, e.g. one from "
                                            "'annotator calibrate fit' (default: the packaged os1-64)")
    args = ap.parse_args()
    config = SegmenterConfig(window_width=args.window, overlap=args.overlap, view_height=args.view_height,
                             refine=not args.no_refine)
    print(f"view geometry: {args.window} columns, {args.overlap} overlap, {args.view_height} rows; "
          f"refine {config.refine}, clean {args.clean}", file=sys.stderr)
    presets = args.presets.split(",")
    table, raw = [], {}
    for name, scan, gt, allowed, ignore in datasets(args.demo_frames, args.rellis_sensor):
        if args.only and args.only not in name:
            continue
        for preset in presets:
            if allowed and preset not in allowed:
                continue
            results, enc, views = bench_scan(name, scan, gt, preset, args.max_objects, ignore, config, args.clean)
            if not results:
                continue
            group = name.split("/")[0]
            raw.setdefault((group, preset), {"results": [], "encode_s": []})
            raw[(group, preset)]["results"] += results
            raw[(group, preset)]["encode_s"].append(enc)
            print(f"  {name:<22} {preset}: {len(results)} objects, encoder {enc:.1f} s ({views} views)", file=sys.stderr)
    print(f"{'data':<14} {'preset':<6} {'objs':>4} {'IoU@1':>6} {'IoU@3':>6} {'IoU@5':>6} {'NoC80':>6} {'NoC85':>6} "
          f"{'NoC90':>6} {'click ms (med/p95)':>18} {'enc s/scan':>10}")
    summary = {}
    for (group, preset), v in raw.items():
        s = summarise(v["results"]) | {"encode_s_per_scan": float(np.mean(v["encode_s"]))}
        summary[f"{group}/{preset}"] = s
        print(f"{group:<14} {preset:<6} {s['objects']:>4} {s['iou@1']:>6.3f} {s['iou@3']:>6.3f} {s['iou@5']:>6.3f} "
              f"{s['noc@80']:>6.2f} {s['noc@85']:>6.2f} {s['noc@90']:>6.2f} "
              f"{s['latency_ms_median']:>8.0f} / {s['latency_ms_p95']:<7.0f} {s['encode_s_per_scan']:>10.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
