"""Search the refining rule's weights on-policy: each trial runs the whole click protocol.

``bench/fit_ranker.py`` fits the rule off-policy, on prompts recorded along earlier rules' paths;
its refits scored like the shipped rule off-policy and worse when run (the simulated user then
takes other paths). This searches instead, one weight at a time (coordinate search), by the mean
IoU over clicks 2-10 of ``bench/clicks.py``'s protocol on the fitting scans, RELLIS-3D 000104
(rin, rrr) and SemanticKITTI 000750 (rrr). Clicks 2-10 because the first click does not use this
rule. A step is kept when it raises that mean by more than ``--min-gain`` and no run's mean IoU
then falls by more than 0.01 from one click to the next (#10's limit). The shipped rule and
the result are then run on the held-out scans, the demo and KITTI 004139 (rin, rrr).

Each trial is one protocol run per fitting scan, about a minute here; the fitting scans run in
two worker processes.

    .venv/bin/python bench/search_ranker.py [--features log_area,newest_agrees_7,...] [--steps=-0.5,0.5]
        [--sweeps 2] [--min-gain 0.003] [--out weights.json]   # then: bench/clicks.py --weights weights.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ANNOTATOR_EMBEDDING_CACHE", "")

from _protocol import load_scans, objects_of  # noqa: E402
from clicks import MAX_CLICKS, ours_segment, pick_objects, run_object  # noqa: E402

from annotator.ranking import FIRST_CLICK_WEIGHTS, RANK_WEIGHTS  # noqa: E402
from annotator.segmenter import SamSegmenter, SegmenterConfig  # noqa: E402

FIT = (("rellis/000104", "rin,rrr"), ("semantickitti/000750", "rrr"))
HELD_OUT = (("demo", "rin,rrr"), ("kitti/004139", "rin,rrr"))
MAX_FALL = 0.01  # the most a mean IoU curve may fall from one click to the next
SEARCHED = ("previous_iou", "click_depth_x_previous_iou", "area_share", "log_area", "clicked_iou", "size_to_clicked",
            "boundary_on_segment_edges", "boundary_on_window_edges", "newest_agrees_7", "newest_agrees_21",
            "click_depth_x_newest_agrees_21", "ground_click_x_ground_share", "consistency", "negatives_in_raw")


def _serve(only: str, presets: str, demo_frames: int, min_points: int, max_objects: int, conn) -> None:
    """Worker: load one scan, then answer each refining-weights dict with {run: mean IoU per click}."""
    runs = []
    for bs in load_scans(demo_frames, only=only):
        objects = pick_objects(objects_of(bs, min_points), max_objects, "largest")
        for preset in presets.split(","):
            if bs.presets is None or preset in bs.presets:
                seg = SamSegmenter(SegmenterConfig())
                segment, _, _ = ours_segment(bs, preset, seg.config, seg)
                runs.append((f"{bs.name} {preset}", bs, objects, seg, segment))
    conn.send(sorted(r[0] for r in runs))
    while (weights := conn.recv()) is not None:
        out = {}
        for key, bs, objects, seg, segment in runs:
            seg.weights = {**RANK_WEIGHTS, **weights}  # the refining rule; first clicks keep theirs
            out[key] = np.mean([run_object(bs, obj, segment)[0] for _, obj in objects], axis=0)
        conn.send(out)


class Runs:
    """The protocol on some scans, in one worker process per scan, for any refining weights."""

    def __init__(self, scans, args) -> None:
        self.conns = []
        for only, presets in scans:
            ours, theirs = mp.Pipe()
            mp.Process(target=_serve, daemon=True,
                       args=(only, presets, args.demo_frames, args.min_points, args.max_objects, theirs)).start()
            self.conns.append(ours)
        self.names = [name for conn in self.conns for name in conn.recv()]

    def curves(self, weights: dict[str, float]) -> dict[str, np.ndarray]:
        for conn in self.conns:
            conn.send(weights)
        return {key: curve for conn in self.conns for key, curve in conn.recv().items()}

    def close(self) -> None:
        for conn in self.conns:
            conn.send(None)


def objective(curves: dict[str, np.ndarray]) -> float:
    """Mean over runs of the mean IoU at clicks 2-10."""
    return float(np.mean([c[1:].mean() for c in curves.values()]))


def worst_step(curves: dict[str, np.ndarray]) -> float:
    """The largest fall of any run's mean IoU from one click to the next (negative: a fall)."""
    return min(float(np.diff(c).min()) for c in curves.values())


def line(curves: dict[str, np.ndarray]) -> str:
    """IoU@1/3/5 per run, and the worst step of any run's mean curve."""
    runs = " | ".join(f"{k} {c[0]:.3f}/{c[2]:.3f}/{c[4]:.3f}" for k, c in curves.items())
    return f"{runs} | worst step {worst_step(curves):+.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--features", default=",".join(SEARCHED), help="comma list of the weights to search")
    ap.add_argument("--steps", default="-0.5,0.5", help="steps tried, in units of max(|shipped weight|, 0.5); write --steps=-0.5,0.5")
    ap.add_argument("--sweeps", type=int, default=2)
    ap.add_argument("--min-gain", type=float, default=0.003)
    ap.add_argument("--min-points", type=int, default=200)
    ap.add_argument("--max-objects", type=int, default=24)
    ap.add_argument("--demo-frames", type=int, default=1)
    ap.add_argument("--out", help="write the result here (bench/clicks.py --weights)")
    args = ap.parse_args()
    names = args.features.split(",")
    unknown = [n for n in names if n not in RANK_WEIGHTS]
    if unknown:
        ap.error(f"not features of the rule: {', '.join(unknown)}")
    steps = [float(s) for s in args.steps.split(",")]
    fit = Runs(FIT, args)
    if not fit.names:
        sys.exit("no fitting scan found (needs ../shared/data)")
    weights = dict(RANK_WEIGHTS)
    start = time.perf_counter()
    curves = fit.curves(weights)
    best = objective(curves)
    print(f"shipped: {best:.4f} {line(curves)} ({time.perf_counter() - start:.0f} s a trial)", flush=True)
    for sweep in range(args.sweeps):
        improved = False
        for name in names:
            for step in steps:
                trial = {**weights, name: round(weights[name] + step * max(abs(RANK_WEIGHTS[name]), 0.5), 4)}
                c = fit.curves(trial)
                value = objective(c)
                kept = value > best + args.min_gain and worst_step(c) >= -MAX_FALL
                print(f"sweep {sweep} {name} {step:+} -> {value:.4f}{' kept' if kept else ''} {line(c)}", flush=True)
                if kept:
                    best, weights, curves, improved = value, trial, c, True
                    break
        if not improved:
            break
    fit.close()
    changed = {n: weights[n] for n in names if weights[n] != RANK_WEIGHTS[n]}
    print(f"found: {best:.4f} {json.dumps(changed)}")
    held = Runs(HELD_OUT, args)
    if held.names:
        for label, w in (("shipped", dict(RANK_WEIGHTS)), ("found", weights)):
            print(f"held out, {label}: {line(held.curves(w))}", flush=True)
    held.close()
    if args.out:
        Path(args.out).write_text(json.dumps({"first_click": dict(FIRST_CLICK_WEIGHTS), "refining": weights}, indent=1))


if __name__ == "__main__":
    assert MAX_CLICKS == 10, "the objective reads clicks 2-10"
    main()
