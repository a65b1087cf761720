"""``annotator eval PRED GT``: per-class IoU and mIoU (SemanticKITTI protocol)."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from ..core.errors import AnnotatorError, FileAccessError, check_regular_file, file_error, os_problem
from ..evaluation import Confusion
from ..core.labels import read_labels
from ..core.ontology import load_ontology


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval", help="per-class IoU and mIoU of predicted labels",
        description="Compare predicted .label files with ground truth: a file pair, two folders "
                    "of .label files, or two SemanticKITTI-layout roots (matched by relative path).")
    p.add_argument("pred", help="predicted .label file or folder")
    p.add_argument("gt", help="ground-truth .label file, folder or dataset root")
    p.add_argument("--ontology", default="rellis", help="rellis, semantic-kitti or a .json/.yaml file (default: rellis)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def label_pairs(pred: Path, gt: Path) -> list[tuple[Path, Path]]:
    """Matching (prediction, ground truth) label files; every prediction needs its ground truth."""
    for p in (pred, gt):
        if not os.path.lexists(p):
            raise file_error(p, "no such file or folder")
        if p.is_dir():
            _check_listable(p)
        else:
            check_regular_file(p, "label file")
    if pred.is_file() and gt.is_file():
        return [(pred, gt)]
    if pred.is_file() != gt.is_file():
        raise AnnotatorError(f"{pred} and {gt}: give two files or two folders")
    pairs = []
    gt_files = {p.relative_to(gt).as_posix(): p for p in gt.rglob("*.label")}
    by_stem: dict[str, list[Path]] = {}
    for p in gt_files.values():
        by_stem.setdefault(p.stem, []).append(p)
    for p in sorted(pred.rglob("*.label")):
        rel = p.relative_to(pred).as_posix()
        match = gt_files.get(rel)
        if match is None and len(by_stem.get(p.stem, [])) == 1:
            match = by_stem[p.stem][0]  # flat predictions against a layout: unique stem match
        if match is None:
            raise file_error(p, "has no matching ground-truth label file")
        pairs.append((p, match))
    if not pairs:
        raise file_error(pred, "contains no .label files")
    return pairs


def _check_listable(folder: Path) -> None:
    """rglob skips folders it may not read: refuse an unreadable top folder instead of finding no labels."""
    try:
        os.listdir(folder)
    except OSError as exc:
        raise FileAccessError(folder, os_problem(exc, "folder"), exc.errno) from None


def run(args: argparse.Namespace) -> int:
    ontology = load_ontology(args.ontology)
    conf = Confusion.empty(ontology)
    pairs = label_pairs(Path(args.pred), Path(args.gt))
    for p, g in pairs:
        gt, pred = read_labels(g), read_labels(p)
        if len(pred) != len(gt):
            raise file_error(p, f"has {len(pred)} labels but its ground truth {g} has {len(gt)}")
        conf.add(pred, gt)
    scored = np.delete(conf.matrix, list(ontology.ignore_training_ids), axis=0).sum()
    if scored == 0:  # no IoU can be computed: say so rather than print mIoU nan
        total = int(conf.matrix.sum())
        where = f"{args.gt}" if len(pairs) > 1 else f"{pairs[0][1]}"
        raise file_error(where, "the label files hold no points: nothing to evaluate" if total == 0 else
                         f"the ground truth has no labelled point ({total} points, all unlabelled or ignored "
                         f"in ontology {ontology.name}): nothing to evaluate")
    result = conf.to_dict() | {"scans": len(pairs)}
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"{len(pairs)} scan(s), {result['points']:,} labelled points, ontology {ontology.name}")
    for name, v in result["iou"].items():
        print(f"  {name:<16} {'   -' if v is None else f'{100 * v:5.1f}'}")
    print(f"  {'mIoU':<16} {100 * result['miou']:5.1f}")
    return 0
