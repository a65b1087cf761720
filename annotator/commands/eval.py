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
    p.add_argument("--ontology", default=None,
                   help="rellis, semantic-kitti or a .json/.yaml file (default: the packaged one whose classes "
                        "hold every id of the ground truth)")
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
    gt_files: dict[tuple[str, str], list[Path]] = {}
    for p in gt.rglob("*.label"):
        gt_files.setdefault(frame_key(p, gt), []).append(p)
    by_stem: dict[str, list[Path]] = {}
    for p in gt.rglob("*.label"):
        by_stem.setdefault(p.stem, []).append(p)
    for p in sorted(pred.rglob("*.label")):
        seq, stem = frame_key(p, pred)
        if seq is not None:  # a sequence named: only that sequence's frame will do
            found = gt_files.get((seq, stem), [])
        else:  # flat predictions: a frame name unique in the ground truth
            found = by_stem.get(stem, [])
        if len(found) != 1:
            where = f" of sequence {seq}" if seq is not None else ""
            raise file_error(p, f"has no matching ground-truth label file (frame {stem}{where})" if not found else
                             f"matches {len(found)} ground-truth files (frame {stem} in several sequences: "
                             "give predictions in a sequences/XX/ layout)")
        pairs.append((p, found[0]))
    if not pairs:
        raise file_error(pred, "contains no .label files")
    return pairs


def frame_key(path: Path, root: Path) -> tuple[str | None, str]:
    """(sequence, frame) of a label file: the folder after ``sequences/`` (``labels/`` or
    ``predictions/`` below it alike), else the first folder of its path under ``root``, else None."""
    parts = path.relative_to(root).parts[:-1]
    full = Path(os.path.realpath(path)).parts  # not resolve(): a symlink loop raises there (it is refused when read)
    if "sequences" in full:
        k = len(full) - 1 - full[::-1].index("sequences")
        if k + 1 < len(full) - 1:
            return full[k + 1], path.stem
    return (parts[0] if parts else None), path.stem


def detect_ontology(pairs: list[tuple[Path, Path]]):
    """The packaged ontology whose classes hold every ground-truth id, or a clear error."""
    from ..core.ontology import ontologies_defining
    from ..core.labels import semantic_of

    ids = set()
    for _, g in pairs[:50]:
        ids |= set(np.unique(semantic_of(read_labels(g))).tolist())
    fits = [load_ontology(name) for name in ontologies_defining(ids)]
    if not ids - {0} and fits:  # nothing labelled: any ontology says "nothing to evaluate"
        return fits[0]
    if len(fits) != 1:
        shown = sorted(ids)[:12]
        raise AnnotatorError(f"cannot tell the ontology of the ground truth (ids {shown}): "
                             + ("no packaged ontology has them all" if not fits else
                                f"{' and '.join(o.name for o in fits)} both fit") + "; give --ontology")
    return fits[0]


def _check_listable(folder: Path) -> None:
    """rglob skips folders it may not read: refuse an unreadable top folder instead of finding no labels."""
    try:
        os.listdir(folder)
    except OSError as exc:
        raise FileAccessError(folder, os_problem(exc, "folder"), exc.errno) from None


def run(args: argparse.Namespace) -> int:
    pairs = label_pairs(Path(args.pred), Path(args.gt))
    ontology = load_ontology(args.ontology) if args.ontology else detect_ontology(pairs)
    conf = Confusion.empty(ontology)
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
    print(f"  {'mIoU':<16} {100 * result['miou']:5.1f}  (classes present)")
    print(f"  {'mIoU official':<16} {100 * result['miou_official']:5.1f}  (every class, absent ones 0: semantic-kitti-api)")
    print(f"  {'accuracy':<16} {100 * result['accuracy']:5.1f}")
    print(f"  {'acc. official':<16} {100 * result['accuracy_official']:5.1f}  (predictions of ignored classes left out)")
    return 0
