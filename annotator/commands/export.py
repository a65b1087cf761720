"""``annotator export DATASET --out OUT``: a checked training export (scans, labels, data config)."""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export", help="export labels for training: SemanticKITTI layout, data config, channel statistics",
        description="Write the labelled frames of DATASET (labels from --labels-dir, e.g. the app's or autolabel's, "
                    "or beside the scans) as a SemanticKITTI-layout dataset the official SalsaNext, lidar-bonnetal, "
                    "semantic-kitti-api, Open3D-ML and mmdetection3d code reads as it is: sequences/SS/velodyne/"
                    "NNNNNN.bin without no-return points, labels/NNNNNN.label for the same points, point_index/ "
                    "back to the original order, export_frames.csv back to the scans, and a data config in the "
                    "semantic-kitti.yaml schema (train/valid/test split, content, learning maps, channel "
                    "statistics). Every label count is checked against its scan, every id against the ontology; "
                    "nothing lands in OUT unless every frame passed, and OUT may not lie inside the dataset.")
    p.add_argument("dataset", metavar="DATASET", help="the dataset the labels belong to")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (or .zip with --zip)")
    p.add_argument("--labels-dir", metavar="DIR", default=None, help="where the labels are (default beside the scans)")
    p.add_argument("--ontology", default=None,
                   help="rellis, semantic-kitti or an ontology file (default: the packaged one whose classes hold "
                        "every id of the labels, as eval detects it)")
    p.add_argument("--sensor", default=None, metavar="NAME|JSON", help="sensor profile (default: detected)")
    p.add_argument("--split", nargs="*", default=[], metavar="NAME=SEQS",
                   help="the split: train=00,01 valid=02 test=03, or frame ranges of a sequence, e.g. "
                        "train=00:0-23 valid=00:24- (each range becomes its own sequence). Default: every "
                        "sequence in train and valid (with a warning)")
    p.add_argument("--zip", action="store_true", help="write one zip (with folder entries) instead of a folder")
    p.add_argument("--submission", action="store_true",
                   help="benchmark layout: sequences/XX/predictions/, every frame present (unlabelled ones as 0), "
                        "labels in the original point order, no scans")
    p.add_argument("--no-scans", action="store_true",
                   help="labels only, in the original scans' point order (to sit beside the original scans)")
    p.add_argument("--with-confidence", action="store_true",
                   help="also source/, confidence/ and weight/ per point (from autolabel's .source and .confidence "
                        "files; a person's labels weigh 1, machine labels their confidence, unlabelled points 0)")
    p.add_argument("--no-stats", action="store_true", help="leave the per-channel statistics out of the data config")
    p.add_argument("--format", choices=("semantic-kitti", "mmdet3d"), default="semantic-kitti",
                   help="semantic-kitti, or mmdet3d: also mmdetection3d's semantickitti_infos_{train,val,test}.pkl "
                        "and mmdet3d_dataset.py (classes and seg_label_mapping of the ontology)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..export import ExportOptions, export, parse_split
    from ..io import open_dataset

    dataset = open_dataset(args.dataset, args.sensor, labels_dir=args.labels_dir)
    own = open_dataset(args.dataset, args.sensor) if args.labels_dir else dataset
    options = ExportOptions(split=parse_split(args.split, dataset.sequences) or None, submission=args.submission,
                            as_zip=args.zip, stats=not args.no_stats, scans=not (args.no_scans or args.submission),
                            mmdet3d=args.format == "mmdet3d", with_confidence=args.with_confidence)
    ontology = _ontology(args, dataset)
    progress = None if args.quiet else _progress
    summary = export(dataset, _labels_of(dataset), ontology, Path(args.out), options, sources_of=_sources_of(dataset),
                     progress=progress, protect=[f.label_path for f in own.frames])
    _warn(args, summary, dataset)
    print(json.dumps(summary))
    return 0


def _labels_of(dataset):
    from ..core.labels import read_labels

    def labels_of(i: int):
        path = dataset.frames[i].label_path
        return read_labels(path) if path.exists() else None

    return labels_of


def _sources_of(dataset):
    """autolabel's ``.source`` and ``.confidence`` beside a frame's labels, when both are there."""
    import numpy as np

    from ..core.errors import file_error

    def sources_of(i: int):
        label = dataset.frames[i].label_path
        source, confidence = label.with_suffix(".source"), label.with_suffix(".confidence")
        if not (source.is_file() and confidence.is_file()):
            return None
        src, conf = np.fromfile(source, np.uint8), np.fromfile(confidence, "<f2")
        if len(src) != len(conf):
            raise file_error(source, f"holds {len(src)} values but {confidence.name} {len(conf)}")
        return src, conf

    return sources_of


def _ontology(args, dataset):
    """--ontology, else the packaged one whose classes hold every id of (up to 50 of) the label files."""
    from ..core.errors import AnnotatorError
    from ..core.ontology import load_ontology
    from .eval import detect_ontology

    if args.ontology:
        return load_ontology(args.ontology)
    files = [f.label_path for f in dataset.frames if f.label_path.exists()]
    if not files:
        raise AnnotatorError(f"{args.labels_dir or args.dataset}: no label files to export (see --labels-dir)")
    ontology = detect_ontology([(p, p) for p in files])
    print(f"annotator: ontology {ontology.name} (detected from the labels; --ontology to choose)", file=sys.stderr)
    return ontology


def _progress(done: int, total: int) -> None:
    sys.stderr.write(f"\rexport: frame {done}/{total}")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def _warn(args, summary: dict, dataset) -> None:
    def say(line: str) -> None:
        print(f"annotator: warning: {line}", file=sys.stderr)

    if summary["default_split"] and not args.submission:
        say("no --split: every sequence is in train and in valid (validation scores on it are training scores); "
            "give e.g. --split train=00:0-99 valid=00:100- to hold frames out")
    if summary["left_out_frames"]:
        say(f"{summary['left_out_frames']} frames of the split's sequences lie outside every --split range: "
            "not exported")
    if summary["renamed"]:
        say(f"{summary['renamed']} frames renamed to SemanticKITTI names (sequence SS, frame NNNNNN); "
            "export_frames.csv maps them to their scans")
    if not args.with_confidence and any(f.label_path.with_suffix(".source").exists() for f in dataset.frames[:50]):
        say("the labels have autolabel's per-point source and confidence: --with-confidence exports them")
