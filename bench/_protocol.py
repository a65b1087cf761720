"""The benchmark scans and the standard object/click protocol, shared by clicks.py and regions.py.

Objects are connected components, in the range image, of every non-void ground-truth class
with at least ``min_points`` points (8-connected, joined across the 360-degree seam). A click
goes to the pixel of a region farthest from its boundary (distance transform; the top and
bottom image rows count as boundary, the seam does not).
"""

from __future__ import annotations

import dataclasses
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from _common import SHARED

from annotator.core import Scan
from annotator.core.labels import semantic_of
from annotator.core.ontology import load_ontology
from annotator.core.projection import RangeProjection
from annotator.io import load_scan
from annotator.prepared import PreparedScan
from annotator.regions import mask_components

# Presets of channels that need no intensity (range, height, normals), for scans without it.
GEOMETRY_PRESETS = {a + b + c for a in "rhxyz" for b in "rhxyz" for c in "rhxyz"}


@dataclass
class BenchScan:
    """One benchmark scan with its ground truth.

    Attributes:
        name: ``group/frame``, e.g. ``"rellis/000104"``.
        prepared: the scan with its derived arrays, as the app and the segmenter see them.
        gt: (N,) uint32 raw semantic id per point.
        ignore: ids that are void (neither hit nor error).
        background: ids that are no object but count (a mask on them is an error): the unlabelled
            points of a scan whose labels mark objects only (KITTI 004139's boxes).
        presets: pseudo-RGB presets the scan supports (None: all).
        ontology: ontology name of ``gt`` (for ground classes), or None.
    """

    name: str
    prepared: PreparedScan
    gt: np.ndarray
    ignore: tuple[int, ...] = (0,)
    background: tuple[int, ...] = ()
    presets: Optional[set[str]] = None
    ontology: Optional[str] = None

    @property
    def scan(self) -> Scan:
        return self.prepared.scan

    @property
    def projection(self) -> RangeProjection:
        return self.prepared.projection

    @property
    def labelled(self) -> np.ndarray:
        """(N,) bool: valid points whose ground truth is not void."""
        return ~np.isin(self.gt, self.ignore) & self.scan.valid


def _bench_scan(name, scan, gt, **kw) -> BenchScan:
    """The scan without its labels (a session on it starts unlabelled), the labels as ground truth."""
    return BenchScan(name, PreparedScan(dataclasses.replace(scan, labels=None)), np.asarray(gt, np.uint32), **kw)


def _demo_root(frames: int, scene: str) -> Path:
    """A generated demo sequence of ``frames`` frames (made once per temp folder)."""
    root = Path(tempfile.gettempdir()) / (f"clicks_demo_{frames}" if scene == "offroad" else f"clicks_demo_{scene}_{frames}")
    if not (root / "sequences" / "00" / "velodyne" / f"{frames - 1:06d}.bin").exists():
        from annotator.cli import main

        main(["demo-data", str(root), "--frames", str(frames), "--scene", scene])
    return root


def _without_intensity(scan: Scan) -> Scan:
    """The scan as a file without an intensity field would load (x, y, z only)."""
    return dataclasses.replace(scan, intensity=np.zeros(len(scan), np.float32),
                               extra={**scan.extra, "no_intensity": np.ones(1, bool)})


def load_scans(demo_frames: int = 2, *, only: Optional[str] = None, rellis_sensor: Optional[str] = None,
               kitti_instances: bool = False) -> list[BenchScan]:
    """The benchmark scans: generated demo frames (off-road, and the street x, y, z only),
    RELLIS-3D 000104, SemanticKITTI 000750 and KITTI 004139 (objects only, everything else void)
    when ../shared/data holds them.

    ``kitti_instances``: KITTI 004139's ground truth keeps its box instances (as
    ``kitti-instances/004139``), so touching boxes of one class (a group of pedestrians) are
    separate objects, not one as the standard protocol's class components make them."""
    out: list[BenchScan] = []
    want = lambda name: only is None or only in name  # noqa: E731
    for scene, name, ontology in (("offroad", "demo", "rellis"), ("urban", "demo-urban", "semantic-kitti")):
        for k in [k for k in range(demo_frames) if want(f"{name}/{k:06d}")]:
            scan = load_scan(_demo_root(demo_frames, scene) / "sequences" / "00" / "velodyne" / f"{k:06d}.bin")
            if scene == "urban":  # x, y, z only, as SemanticKITTI's
                scan = _without_intensity(scan)
            out.append(_bench_scan(f"{name}/{k:06d}", scan, semantic_of(scan.labels), ontology=ontology,
                                   presets=GEOMETRY_PRESETS if scene == "urban" else None))
    rellis = SHARED / "rellis" / "000104.bin"
    if rellis.exists() and want("rellis/000104"):
        scan = load_scan(rellis, rellis_sensor)
        out.append(_bench_scan("rellis/000104", scan, semantic_of(scan.labels), ontology="rellis"))
    sk = SHARED / "semantickitti-o3dml" / "000750_points.npy"
    if sk.exists() and want("semantickitti/000750"):
        scan = load_scan(sk)
        train = np.load(SHARED / "semantickitti-o3dml" / "000750_labels.npy").reshape(-1)
        raw = load_ontology("semantic-kitti").to_raw(train)
        out.append(_bench_scan("semantickitti/000750", scan, raw, presets=GEOMETRY_PRESETS,
                               ontology="semantic-kitti"))
    kitti = SHARED / "kitti" / "004139.bin"
    if kitti.exists() and want("kitti/004139"):
        scan = load_scan(kitti, labels=False)
        labels = np.fromfile(SHARED / "kitti" / "004139_objects.label", dtype=np.uint32)
        if kitti_instances:  # semantic | instance << 16: every box its own "class"
            out.append(_bench_scan("kitti-instances/004139", scan, labels, ignore=(), background=(0,)))
        else:
            out.append(_bench_scan("kitti/004139", scan, semantic_of(labels), ignore=(), background=(0,)))
    return out


def objects_of(bs: BenchScan, min_points: int = 200) -> list[tuple[int, np.ndarray]]:
    """(semantic id, (N,) bool points) of each object, largest first.

    An object is a connected component (8-connected, across the seam) of one non-void class
    in the range image; its points are the points of that class in its pixels, hidden ones
    included.
    """
    proj, gt = bs.projection, bs.gt
    owner_gt = np.zeros(proj.shape, np.int64) - 1
    owner_gt[proj.filled] = gt[proj.owner[proj.filled]]
    out = []
    for cls in np.unique(gt[bs.scan.valid]):
        if cls in bs.ignore or cls in bs.background:
            continue
        comp = mask_components(owner_gt == cls, connectivity=8)
        counts = np.bincount(_point_components(proj, comp, gt == cls), minlength=comp.max() + 1)
        for k in np.flatnonzero(counts[1:] >= min_points) + 1:
            pts = proj.points_in(comp == k) & (gt == cls)
            out.append((int(cls), pts))
    out.sort(key=lambda o: -int(o[1].sum()))
    return out


def _point_components(proj: RangeProjection, comp: np.ndarray, members: np.ndarray) -> np.ndarray:
    """Component id of the pixel of every member point (0 where the pixel is in no component)."""
    idx = np.flatnonzero(members & proj.projected)
    return comp[proj.pixel_row[idx], proj.pixel_col[idx]]


def boundary_distance(region: np.ndarray) -> np.ndarray:
    """(H, W) float32 distance of each pixel of a bool region to its boundary (0 outside).

    The top and bottom borders count as boundary; the left and right ones do not (the image
    wraps round, so the distance transform runs on a wrap-padded copy).
    """
    region = np.asarray(region, bool)
    pad = min(region.shape[1], 128)
    padded = cv2.copyMakeBorder(region.astype(np.uint8), 1, 1, pad, pad, cv2.BORDER_WRAP)
    padded[0], padded[-1] = 0, 0
    return cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, pad:-pad]


def farthest_from_boundary(region: np.ndarray) -> tuple[int, int]:
    """(row, col) of the pixel of an (H, W) bool region farthest from its boundary."""
    if not np.any(region):
        raise ValueError("empty region: nowhere to click")
    dist = boundary_distance(region)
    r, c = np.unravel_index(int(dist.argmax()), dist.shape)
    return int(r), int(c)


def next_click(obj_pix: np.ndarray, mask_pix: np.ndarray, labelled_pix: np.ndarray) -> Optional[tuple[tuple[int, int], bool]]:
    """The protocol's next click: ((row, col), positive) at the deepest pixel of the larger error
    region (a missed object pixel: positive; a false positive on a non-void pixel: negative), or
    None when nothing is left to fix."""
    fn, fp = obj_pix & ~mask_pix, mask_pix & ~obj_pix & labelled_pix
    d_fn, d_fp = boundary_distance(fn), boundary_distance(fp)
    if d_fn.max(initial=0) == 0 and d_fp.max(initial=0) == 0:
        return None
    if d_fn.max(initial=0) >= d_fp.max(initial=0):
        return np.unravel_index(int(d_fn.argmax()), fn.shape), True
    return np.unravel_index(int(d_fp.argmax()), fp.shape), False


MAX_CLICKS = 10


def point_iou(mask: np.ndarray, obj: np.ndarray, counted: Optional[np.ndarray] = None, *, empty: float = 0.0) -> float:
    """IoU of two (N,) point masks over the ``counted`` points (the non-void ones; None: all), the
    one IoU of the benches; ``empty`` when neither holds a counted point."""
    if counted is not None:
        mask, obj = mask & counted, obj & counted
    union = (mask | obj).sum()
    return float((mask & obj).sum() / union) if union else empty


def click_protocol(bs: BenchScan, obj: np.ndarray, step, max_clicks: int = MAX_CLICKS) -> list[float]:
    """The standard protocol on one object: click 1 at its deepest pixel, each next click at the
    deepest pixel of the larger error region (``next_click``), until nothing is left to fix or
    ``max_clicks``; ``step(pos, neg, new) -> (N,) bool`` is the mask a method keeps after a click
    (``pos``/``neg`` (K, 2) (row, col), ``new`` ((row, col), positive) or None on the first).
    Returns the point IoU after each click (the last repeated up to ``max_clicks``)."""
    proj = bs.projection
    counted = bs.labelled
    obj_pix = proj.image_of(obj, fill=False)
    lab_pix = proj.image_of(counted, fill=False)
    pos, neg, new, ious = [farthest_from_boundary(obj_pix)], [], None, []
    for _ in range(max_clicks):
        mask = step(np.array(pos, np.int64).reshape(-1, 2), np.array(neg, np.int64).reshape(-1, 2), new)
        ious.append(point_iou(mask, obj, counted))
        click = next_click(obj_pix, proj.image_of(mask, fill=False), lab_pix)
        if click is None:
            break
        (pos if click[1] else neg).append(click[0])
        new = ((int(click[0][0]), int(click[0][1])), bool(click[1]))
    return ious + [ious[-1]] * (max_clicks - len(ious))
