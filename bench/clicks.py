"""Click benchmark: the standard interactive-segmentation protocol on LiDAR range images.

Objects are connected components, in the range image, of every non-void ground-truth class
with >= 200 points (joined across the 360-degree seam). Click 1 goes to the object pixel
farthest from its boundary (distance transform); each next click to the farthest-from-boundary
pixel of the larger error region, larger meaning the deeper interior (RITM's rule): a missed
object pixel gives a positive click, a false positive on a non-void point a negative one.
Ten clicks per object; the simulated user always takes the one mask a method returns. IoU is
over the points whose ground truth is not void.

Methods, all fed the same clicks of the same protocol:
  ours      the annotator's segmenter, driven through one adapter (``ours_segment``)
  crop      baseline: a 256-column crop of the same pseudo-RGB image around the FIRST click,
            stretched to a square, every prediction decoded afresh with all clicks inside the
            crop (SAM's own rule: the best of the multi-mask outputs for one click, else the
            single-mask output), no refinement logic; sam_adapter directly, same model
  geometry  the depth-connected region (annotator.regions) around click 1, whatever follows

Where the defaults were chosen: the view geometry on the demo and RELLIS-3D 000104; the two
candidate ranking rules (``annotator.candidates.FIRST_CLICK_WEIGHTS`` and ``RANK_WEIGHTS``, with
the compactness scale ``COMPACT_EXTENT`` set by hand) fitted by ``bench/fit_ranker.py`` on RELLIS-3D 000104 and
SemanticKITTI 000750 (so their numbers are in-sample for the rules); the demo and KITTI 004139 only
report them. The ground/segment thresholds, the grow tolerances and the click territory were
chosen on RELLIS (``bench/regions.py``, this bench). The second image of range-only presets
(``SegmenterConfig.second_image``, hhh) was chosen on SemanticKITTI 000750 (``--presets hhh``,
``--set second_image=`` to switch it off) and is reported on RELLIS rrr, KITTI and the demo.

Reported per dataset, preset and method: mean IoU after 1/3/5 clicks, NoC@80/85/90 (10 when
never reached), drops (mean count per object of clicks that lowered IoU by > 0.05), median
click latency; then the mean IoU at every click index.

KITTI 004139's ground truth is its 3D boxes. Its largest class component (386 points) holds
five pedestrians standing side by side at 17-20 m, each its own depth segment, so the
protocol asks for the group from a click on one of them; ``--kitti-instances`` takes each box
as an object instead (what a person labelling instances wants from a click).

    .venv/bin/python bench/clicks.py [--only rellis] [--presets rin,rrr] [--methods ours,crop,geometry]
                                     [--max-objects 25] [--kitti-instances] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

os.environ.setdefault("ANNOTATOR_EMBEDDING_CACHE", "")  # measure the encoder, not the disk cache

from _protocol import MAX_CLICKS, BenchScan, click_protocol, load_scans, objects_of  # noqa: E402

from annotator.backprojection import backproject  # noqa: E402
from annotator.regions import ground_pixels, region_labels  # noqa: E402
from annotator.segmenter import SegmenterConfig  # noqa: E402
from sam_adapter import (EmbeddingCache, SamOnnxBackend, SamPredictor, SamView,  # noqa: E402
                         locate_model, make_key)

THRESHOLDS = (0.80, 0.85, 0.90)
DROP = 0.05
CROP_COLUMNS = 256

Pixels = np.ndarray  # (K, 2) int (row, col)
Segment = Callable[[Pixels, Pixels], np.ndarray]  # (positive, negative) -> (N,) bool


# ---------------------------------------------------------------- the annotator, through one adapter
def ours_segment(bs: BenchScan, preset: str, config: SegmenterConfig, segmenter=None) -> tuple[Segment, float, int]:
    """The annotator's segmenter as ``segment(pos, neg) -> (N,) bool``: the only place that
    touches its API. Each call is the next click of one prompt handle (its first click after
    a new object starts a fresh handle). Returns (segment, encoder seconds, number of views)."""
    from annotator.segmenter import SamSegmenter
    from annotator.session import Session

    seg = segmenter or SamSegmenter(config)
    session = Session(bs.prepared, label_path=Path(tempfile.gettempdir()) / "clicks.label", segmenter=seg,
                      preset=preset)
    t = time.perf_counter()
    for k in seg.encode_order(bs.prepared, preset):
        seg.encode_view(bs.prepared, preset, k)
    seg.prepare_geometry(bs.prepared, preset)  # as Workspace.prepare does: not on the first click
    encode_s = time.perf_counter() - t
    handle = {"prompt": None}

    def segment(pos: Pixels, neg: Pixels) -> np.ndarray:
        proj = bs.projection
        points = [int(proj.owner[int(r), int(c)]) for r, c in np.concatenate([pos, neg]).astype(np.int64)]
        if len(points) == 1:  # a new object: a new handle
            handle["prompt"] = session.prompt()
        p = handle["prompt"]
        assert len(p.clicks) + 1 == len(points), "the protocol adds one click at a time"
        # positives come first in the protocol's lists: the new click ends the list that grew
        kind = len(pos) > len(p.positive)
        point = points[len(pos) - 1] if kind else points[-1]
        out = p.click(point, positive=kind)
        if os.environ.get("CLICKS_DEBUG"):
            for c in p.candidates:
                m = session.to_points(c.mask)
                print(f"    {c.label:<28} score {c.score:.3f} points {int(m.sum())}", file=sys.stderr)
        return out

    return segment, encode_s, len(seg.windows(bs.prepared, preset).views)


def pseudo_rgb(bs: BenchScan, preset: str) -> np.ndarray:
    """(H, W, 3) uint8: the pseudo-RGB image the annotator gives SAM for this scan and preset."""
    return bs.prepared.pseudo_rgb(preset)


# ---------------------------------------------------------------- baselines
class CropBaseline:
    """SAM on a 256-column crop around the first click, stretched to a square; no refinement.

    Clicks outside the crop are left out of the prompt (the crop is all SAM sees).
    """

    def __init__(self, bs: BenchScan, image: np.ndarray, predictor: SamPredictor, columns: int = CROP_COLUMNS) -> None:
        self.bs, self.image, self.predictor = bs, image, predictor
        h, w = image.shape[:2]
        self.columns = min(columns, w)
        self.row_factor = self.columns / h
        self.digest = hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()
        self.encode_s: list[float] = []

    def segment(self, pos: Pixels, neg: Pixels) -> np.ndarray:
        h, w = self.image.shape[:2]
        x0 = (int(pos[0][1]) - self.columns // 2) % w
        view = SamView((h, w), x0, self.columns, self.row_factor, wrap=self.columns < w)
        t = time.perf_counter()
        key = make_key(self.digest, x0, self.columns, view.shape, self.predictor.backend.model_id)
        emb = self.predictor.encode(view.crop(self.image), key=key)
        if len(pos) + len(neg) == 1:
            self.encode_s.append(time.perf_counter() - t)
        xy = np.concatenate([np.asarray(pos, np.float32).reshape(-1, 2), np.asarray(neg, np.float32).reshape(-1, 2)])[:, ::-1]
        labels = np.r_[np.ones(len(pos)), np.zeros(len(neg))].astype(np.float32)
        inside = view.contains(xy[:, 0])
        pred = self.predictor.predict(view.to_view(xy[inside]), labels[inside], multimask=int(inside.sum()) == 1,
                                      embedding=emb)
        mask2d = view.to_source(pred.masks[0], fill=False)
        return backproject(mask2d, self.bs.projection, self.bs.scan.range)


def geometry_segment(bs: BenchScan) -> Segment:
    """The depth-connected region around click 1 (``annotator.regions``); later clicks are ignored."""
    labels = region_labels(bs.projection, bs.scan.points, ground_pixels(bs.projection, bs.scan.points))  # noqa

    def segment(pos: Pixels, neg: Pixels) -> np.ndarray:
        r, c = int(pos[0][0]), int(pos[0][1])
        return backproject(labels == labels[r, c], bs.projection, bs.scan.range)

    return segment


# ---------------------------------------------------------------- the protocol
@dataclass
class ObjectResult:
    scan: str
    semantic: int
    points: int
    ious: list[float] = field(default_factory=list)
    latencies_ms: list[float] = field(default_factory=list)


def run_object(bs: BenchScan, obj: np.ndarray, segment: Segment) -> tuple[list[float], list[float]]:
    """Simulate 10 clicks on one object (``_protocol.click_protocol``); returns point IoU and latency (ms) per click."""
    lat: list[float] = []

    def step(pos, neg, new):
        t = time.perf_counter()
        mask = segment(pos, neg)
        lat.append((time.perf_counter() - t) * 1000)
        return mask

    return click_protocol(bs, obj, step, MAX_CLICKS), lat


def pick_objects(objs: list, cap: int, how: str) -> list:
    """At most ``cap`` of the objects (sorted largest first): the largest, or spread evenly over
    the size ranking so that small objects are measured too."""
    if len(objs) <= cap or how == "largest":
        return objs[:cap]
    return [objs[i] for i in np.unique(np.linspace(0, len(objs) - 1, cap).round().astype(int))]


def noc(ious: list[float], thr: float) -> int:
    """Number of clicks to reach ``thr`` (MAX_CLICKS when never reached)."""
    return next((k + 1 for k, v in enumerate(ious) if v >= thr), MAX_CLICKS)


def summarise(results: list[ObjectResult]) -> dict:
    ious = np.array([r.ious for r in results])
    lat = np.concatenate([r.latencies_ms for r in results])
    drops = (np.diff(ious, axis=1) < -DROP).sum(axis=1)
    return {
        "objects": len(results),
        "iou@1": float(ious[:, 0].mean()), "iou@3": float(ious[:, 2].mean()), "iou@5": float(ious[:, 4].mean()),
        **{f"noc@{int(t * 100)}": float(np.mean([noc(r.ious, t) for r in results])) for t in THRESHOLDS},
        "drops": float(drops.mean()),
        "latency_ms_median": float(np.median(lat)),
        "iou_per_click": [float(v) for v in ious.mean(axis=0)],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default="rin,rrr")
    ap.add_argument("--methods", default="ours,crop,geometry", help="comma list of ours, crop, geometry")
    ap.add_argument("--max-objects", type=int, default=25, help="objects per scan (see --pick)")
    ap.add_argument("--pick", choices=("largest", "spread"), default="largest",
                    help="which objects a cap keeps: the largest, or evenly spread over the size ranking")
    ap.add_argument("--min-points", type=int, default=200, help="smallest object")
    ap.add_argument("--demo-frames", type=int, default=2)
    ap.add_argument("--only", help="substring of the scan names to run")
    ap.add_argument("--json", help="write all results here")
    ap.add_argument("--window", type=int, default=SegmenterConfig.window_width, help="view width in columns")
    ap.add_argument("--overlap", type=int, default=SegmenterConfig.overlap, help="columns shared by neighbouring views")
    ap.add_argument("--view-height", type=int, default=SegmenterConfig.view_height, help="rows of a view after stretching")
    ap.add_argument("--no-refine", action="store_true", help="do not feed the previous mask back to SAM")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="any other SegmenterConfig field, e.g. --set snap=false --set overlap=128 "
                         "--set grow_object=0.5,0.7 --set grow_ground=")
    ap.add_argument("--weights", help="the ranking rules' weights (.json from bench/fit_ranker.py --out) instead of "
                    "annotator.candidates.RANK_WEIGHTS and FIRST_CLICK_WEIGHTS")
    ap.add_argument("--rellis-sensor", help="sensor profile (name or .json) for the RELLIS scan, e.g. one from "
                                            "'annotator calibrate fit' (default: the packaged os1-64)")
    ap.add_argument("--kitti-instances", action="store_true",
                    help="KITTI 004139's objects are its boxes (touching pedestrians apart), not class components")
    args = ap.parse_args()
    methods = args.methods.split(",")
    unknown = set(methods) - {"ours", "crop", "geometry"}
    if unknown:
        ap.error(f"unknown method(s) {', '.join(sorted(unknown))}: choose from ours, crop, geometry")
    config = SegmenterConfig(window_width=args.window, overlap=args.overlap, view_height=args.view_height,
                             refine=not args.no_refine)
    for item in args.set:
        name, _, text = item.partition("=")
        kind = type(getattr(SegmenterConfig, name, None))
        if kind not in (bool, int, float, tuple, str):
            ap.error(f"--set {item}: {name!r} is not a number, flag, text or tuple field of SegmenterConfig")
        try:
            if kind is tuple:  # a comma list of numbers, "" for none
                value = tuple(float(v) for v in text.split(",") if v.strip())
            else:
                value = text.lower() in ("1", "true", "yes") if kind is bool else kind(text)
        except ValueError:
            ap.error(f"--set {item}: {text!r} is not a {'comma list of numbers' if kind is tuple else kind.__name__}")
        config = dataclasses.replace(config, **{name: value})
    if args.weights:
        try:
            weights = json.loads(Path(args.weights).read_text())
        except (OSError, ValueError) as exc:
            ap.error(f"--weights {args.weights}: {exc}")
        staged = isinstance(weights, dict) and "refining" in weights  # bench/fit_ranker.py --out: both rules
        try:
            as_tuple = lambda w: tuple((str(k), float(v)) for k, v in w.items())  # noqa: E731
            refining = as_tuple(weights["refining"] if staged else weights)
            first = as_tuple(weights["first_click"]) if staged else refining  # else one rule for every click
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            ap.error(f"--weights {args.weights}: not {{feature: weight}} or {{'first_click': ..., 'refining': ...}} "
                     f"({type(exc).__name__}: {exc})")
        config = dataclasses.replace(config, rank_weights=refining, first_click_weights=first)
    print(f"view geometry: {args.window} columns, {args.overlap} overlap, {args.view_height} rows; "
          f"refine {config.refine}; {', '.join(args.set) or 'defaults'}; weights {args.weights or 'RANK_WEIGHTS'}; "
          f"crop {CROP_COLUMNS} columns", file=sys.stderr)
    predictor = None
    if "crop" in methods:
        env = os.environ.get("ANNOTATOR_EMBEDDING_CACHE", "")
        predictor = SamPredictor(SamOnnxBackend.from_files(locate_model(None)),
                                 cache=EmbeddingCache(64, disk_dir=Path(env) if env else None))
    raw: dict[tuple[str, str, str], dict] = {}

    def record(group, preset, method, results, enc=None):
        entry = raw.setdefault((group, preset, method), {"results": [], "encode_s": []})
        entry["results"] += results
        if enc is not None:
            entry["encode_s"].append(enc)

    for bs in load_scans(args.demo_frames, only=args.only, rellis_sensor=args.rellis_sensor,
                         kitti_instances=args.kitti_instances):
        objs = pick_objects(objects_of(bs, args.min_points), args.max_objects, args.pick)
        if not objs:
            print(f"  {bs.name}: no object with >= {args.min_points} points", file=sys.stderr)
            continue
        group = bs.name.split("/")[0]
        run = lambda segment: [ObjectResult(bs.name, c & 0xFFFF, int(o.sum()), *run_object(bs, o, segment)) for c, o in objs]  # noqa: E731
        if "geometry" in methods:
            record(group, "-", "geometry", run(geometry_segment(bs)))
        for preset in args.presets.split(","):
            if bs.presets and preset not in bs.presets:
                continue
            if "ours" in methods:
                segment, enc, views = ours_segment(bs, preset, config)
                record(group, preset, "ours", run(segment), enc)
                print(f"  {bs.name:<22} {preset} ours: {len(objs)} objects, encoder {enc:.1f} s ({views} views)", file=sys.stderr)
            if "crop" in methods:
                crop = CropBaseline(bs, pseudo_rgb(bs, preset), predictor)
                record(group, preset, "crop", run(crop.segment), float(np.sum(crop.encode_s)))
                print(f"  {bs.name:<22} {preset} crop: {len(objs)} objects, encoder {np.sum(crop.encode_s):.1f} s", file=sys.stderr)

    print(f"{'data':<14} {'preset':<6} {'method':<9} {'objs':>4} {'IoU@1':>6} {'IoU@3':>6} {'IoU@5':>6} {'NoC80':>6} "
          f"{'NoC85':>6} {'NoC90':>6} {'drops':>5} {'ms/click':>8} {'enc s':>6}")
    summary = {}
    for (group, preset, method), v in raw.items():
        s = summarise(v["results"]) | {"encode_s_per_scan": float(np.mean(v["encode_s"])) if v["encode_s"] else 0.0,
                                       "per_object": [{"scan": r.scan, "semantic": r.semantic, "points": r.points,
                                                       "ious": r.ious} for r in v["results"]]}
        summary[f"{group}/{preset}/{method}"] = s
        print(f"{group:<14} {preset:<6} {method:<9} {s['objects']:>4} {s['iou@1']:>6.3f} {s['iou@3']:>6.3f} {s['iou@5']:>6.3f} "
              f"{s['noc@80']:>6.2f} {s['noc@85']:>6.2f} {s['noc@90']:>6.2f} {s['drops']:>5.2f} "
              f"{s['latency_ms_median']:>8.0f} {s['encode_s_per_scan']:>6.1f}")
    print("\nmean IoU per click index")
    print(f"{'data':<14} {'preset':<6} {'method':<9} " + " ".join(f"{k:>5}" for k in range(1, MAX_CLICKS + 1)))
    for key, s in summary.items():
        group, preset, method = key.split("/")
        print(f"{group:<14} {preset:<6} {method:<9} " + " ".join(f"{v:>5.3f}" for v in s["iou_per_click"]))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
