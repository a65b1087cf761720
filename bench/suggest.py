"""Suggestion model bench: how much of the rest of a scan ``annotator.suggest`` gets right.

A scan's labels are simulated from its ground truth: ``--seed-regions K`` of the largest
connected regions of each class (range image, 8-connected), less their boundary pixels
(``--erode`` pixels, a person's accept is rarely exact at the edges), are the labels; the model
suggests the rest. Reported per scan (with its fit / report role from ``bench/splits.py``):
accuracy of the suggestions over the rest's non-void points, and at confidence 0.5 and 0.8 the
share of the rest suggested and how much of it is right; the median time of ``--repeat``
``suggest`` calls after ``warm_up`` (the scan's features and affinities), as in the app, which
warms each frame it prepares; the warm-up's time apart.

    .venv/bin/python bench/suggest.py [--only rellis] [--seed-regions 1] [--erode 2] [--set steps=600] [--busy]
    .venv/bin/python bench/suggest.py --boundary [--only rellis]

``--busy``: the timing with another process keeping one core busy, and the same with 2 BLAS
threads (``SuggestConfig.blas_threads``) beside it, with their ratio.

``--boundary``: what the class boundaries cost, an upper bound. The boundary points are the
counted points whose range-image pixel touches a pixel of another counted class (4-connected,
across the seam). Every other counted point is labelled with its ground truth, and the
boundary points are then told by the suggestion model (its most probable class, smoothing on
and off) and by the 3D nearest labelled points (the class of the nearest one, and the vote of
the 7 nearest). Reported: the boundary points, their share of the counted points, and how many
of them each gets right.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import subprocess
import sys
import time

import numpy as np
import open3d.core as o3c

from _protocol import boundary_distance, load_scans
from splits import role

from annotator.regions import mask_components
from annotator.suggest import SuggestConfig, suggest, warm_up


def seed_labels(bs, regions: int, erode: float) -> np.ndarray:
    """(N,) uint32 labels: the cores of the ``regions`` largest ground-truth regions of each class."""
    proj = bs.projection
    gt = np.where(bs.labelled, bs.gt & 0xFFFF, 0)
    gt_pix = np.where(proj.filled, gt[np.where(proj.filled, proj.owner, 0)], 0)
    labels = np.zeros(len(gt), np.uint32)
    for cls in np.unique(gt_pix[gt_pix > 0]):
        comp = mask_components(gt_pix == cls, connectivity=8)
        sizes = np.bincount(comp.ravel())
        sizes[0] = 0
        for k in np.argsort(sizes)[::-1][:regions]:
            if sizes[k] == 0:
                break
            core = boundary_distance(comp == k) > erode
            if core.sum() < 3:
                core = comp == k
            take = proj.points_in(core) & (gt == cls)
            labels[take] = cls
    return labels


def timed(prepared, labels: np.ndarray, config: SuggestConfig, repeat: int):
    """The suggestions and the median seconds of ``repeat`` calls (the machine is noisy)."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        s = suggest(prepared, labels, config)
        times.append(time.perf_counter() - t)
    return s, float(np.median(times))


@contextlib.contextmanager
def busy_core(on: bool):
    """With ``on``, another process keeps one core busy meanwhile (as SAM encoding does in the app)."""
    if not on:
        yield
        return
    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        yield
    finally:
        spin.kill()
        spin.wait()


def boundary_points(projection, classes: np.ndarray) -> np.ndarray:
    """(N,) bool: the points of a class (``classes`` (N,), 0 for points that do not count) whose
    pixel touches a pixel of another class (4-connected, columns wrapping round the seam, rows not)."""
    g = projection.image_of(np.asarray(classes, np.int64))
    right = np.roll(g, -1, axis=1)
    across = (g != right) & (g > 0) & (right > 0)
    touch = across | np.roll(across, 1, axis=1)
    below = (g[:-1] != g[1:]) & (g[:-1] > 0) & (g[1:] > 0)
    touch[:-1] |= below
    touch[1:] |= below
    return projection.points_in(touch) & (np.asarray(classes) > 0)


def nearest_votes(points: np.ndarray, known: np.ndarray, classes: np.ndarray, query: np.ndarray, k: int) -> np.ndarray:
    """The class most of the ``k`` nearest ``known`` points (3D) of each ``query`` point have."""
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(points[known].astype(np.float32)))
    nns.knn_index()
    idx, _ = nns.knn_search(o3c.Tensor(points[query].astype(np.float32)), k)
    near = classes[known][idx.numpy()]
    ids = np.unique(near)
    votes = np.stack([(near == c).sum(axis=1) for c in ids], axis=1)
    return ids[votes.argmax(axis=1)]


def boundary(args, config: SuggestConfig) -> None:
    """``--boundary`` (see the module docstring)."""
    print("| scan | split | boundary points | share of the counted points | model | model, no smoothing "
          "| nearest point | 7 nearest |")
    print("|---|---|---|---|---|---|---|---|")
    for bs in load_scans(args.demo_frames, only=args.only):
        if bs.name.startswith("kitti"):
            continue
        gt = np.where(bs.labelled, bs.gt & 0xFFFF, 0).astype(np.int64)
        band = boundary_points(bs.projection, gt)
        labels = np.where(band, 0, gt).astype(np.uint32)
        warm_up(bs.prepared)
        right = [float((suggest(bs.prepared, labels, dataclasses.replace(config, smoothing_steps=steps)).labels[band]
                        == gt[band]).mean()) for steps in (config.smoothing_steps, 0)]
        known = bs.labelled & ~band
        right += [float((nearest_votes(bs.scan.points, known, gt, band, k) == gt[band]).mean()) for k in (1, 7)]
        print(f"| {bs.name} | {role(bs.name)} | {int(band.sum()):,} | {band.sum() / bs.labelled.sum():.3f} | "
              + " | ".join(f"{r:.3f}" for r in right) + " |")
        sys.stdout.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="substring of the scan names to run")
    ap.add_argument("--seed-regions", type=int, default=1, help="largest regions of each class that are labelled")
    ap.add_argument("--erode", type=float, default=2.0, help="boundary pixels of each region left unlabelled")
    ap.add_argument("--demo-frames", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3, help="suggest calls timed per scan (the median is printed)")
    ap.add_argument("--busy", action="store_true",
                    help="time with another process on one core, and again with 2 BLAS threads (the ratio)")
    ap.add_argument("--boundary", action="store_true",
                    help="the class boundaries' points told from every other label (see above)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="a SuggestConfig field")
    args = ap.parse_args()
    config = SuggestConfig()
    for item in args.set:
        name, _, text = item.partition("=")
        kind = type(getattr(config, name, None))
        if kind not in (int, float):
            ap.error(f"--set {item}: {name!r} is not a number field of SuggestConfig")
        config = dataclasses.replace(config, **{name: kind(text)})
    if args.boundary:
        return boundary(args, config)
    print(f"{'scan':<22} {'split':<6} {'labelled':>8} {'rest':>6} {'right':>6} {'@0.5 share':>10} {'right':>6} "
          f"{'@0.8 share':>10} {'right':>6} {'warm-up s':>10} {'suggest s':>9}"
          + (f" {'2 BLAS s':>10} {'ratio':>6}" if args.busy else ""))
    for bs in load_scans(args.demo_frames, only=args.only):
        if bs.name.startswith("kitti"):
            continue
        labels = seed_labels(bs, args.seed_regions, args.erode)
        t = time.perf_counter()
        warm_up(bs.prepared)  # as the app does when it prepares a frame
        warm_s = time.perf_counter() - t
        with busy_core(args.busy):
            s, suggest_s = timed(bs.prepared, labels, config, args.repeat)
            if args.busy:
                _, two_s = timed(bs.prepared, labels, dataclasses.replace(config, blas_threads=2), args.repeat)
        rest = bs.labelled & (labels == 0)
        gt = (bs.gt & 0xFFFF).astype(np.int64)
        right = s.labels.astype(np.int64) == gt
        cells = []
        for threshold in (0.5, 0.8):
            taken = rest & (s.confidence >= threshold) & (s.labels > 0)
            cells += [taken.sum() / max(1, rest.sum()), right[taken].mean() if taken.any() else 0.0]
        print(f"{bs.name:<22} {role(bs.name):<6} {int((labels > 0).sum()):>8} {int(rest.sum()):>6} "
              f"{right[rest].mean():>6.3f} {cells[0]:>10.3f} {cells[1]:>6.3f} {cells[2]:>10.3f} {cells[3]:>6.3f} "
              f"{warm_s:>10.2f} {suggest_s:>9.2f}" + (f" {two_s:>10.2f} {two_s / suggest_s:>6.2f}" if args.busy else ""))
        sys.stdout.flush()


if __name__ == "__main__":
    main()
