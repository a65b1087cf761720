"""``annotator export DATASET --out OUT``: a checked SemanticKITTI training export with its data config."""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export", help="export labels for training: SemanticKITTI layout, data config, channel statistics",
        description="Write the labels of DATASET (read from --labels-dir, e.g. the app's or autolabel's, or "
                    "beside the scans) in the SemanticKITTI layout with a data config in the semantic-kitti.yaml "
                    "schema (labels, color_map in BGR, content, learning_map(_inv), learning_ignore, split) and "
                    "per-channel statistics. Every label count is checked against its scan, every id against "
                    "the ontology.")
    p.add_argument("dataset", metavar="DATASET", help="the dataset the labels belong to")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (or .zip with --zip)")
    p.add_argument("--labels-dir", metavar="DIR", default=None, help="where the labels are (default beside the scans)")
    p.add_argument("--ontology", default="rellis", help="rellis, semantic-kitti or an ontology file")
    p.add_argument("--sensor", default=None, metavar="NAME|JSON", help="sensor profile (default: detected)")
    p.add_argument("--split", nargs="*", default=[], metavar="NAME=SEQS",
                   help="the data config's split, e.g. train=00,01 valid=02")
    p.add_argument("--zip", action="store_true", help="write one zip (with folder entries) instead of a folder")
    p.add_argument("--submission", action="store_true",
                   help="benchmark layout: sequences/XX/predictions/, every frame present (unlabelled ones as 0)")
    p.add_argument("--no-stats", action="store_true", help="skip the per-channel statistics (they read every scan)")
    p.add_argument("--format", choices=("semantic-kitti", "mmdet3d"), default="semantic-kitti",
                   help="semantic-kitti (labels + data config) or mmdet3d (also the scans as KITTI .bin and "
                        "mmdetection3d's semantickitti_infos_<split>.pkl)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..core.errors import AnnotatorError
    from ..core.labels import read_labels
    from ..core.lock import folder_lock, writer_lock
    from ..core.ontology import load_ontology
    from ..export import export, parse_split
    from ..io import open_dataset

    dataset = open_dataset(args.dataset, args.sensor, labels_dir=args.labels_dir)
    out = Path(args.out)
    if out.resolve() == Path(args.dataset).resolve():
        raise AnnotatorError(f"{out}: --out must not be the dataset folder")
    ontology = load_ontology(args.ontology)

    def labels_of(i: int):
        path = dataset.frames[i].label_path
        return read_labels(path) if path.exists() else None

    written = () if args.zip else {folder_lock(out)} | {folder_lock((out / f.export_path).parent) for f in dataset.frames}
    with writer_lock(written, "export"):
        summary = export(dataset, labels_of, ontology, out, split=parse_split(args.split, dataset.sequences),
                         submission=args.submission, as_zip=args.zip, stats=not args.no_stats,
                         mmdet3d=args.format == "mmdet3d")
    print(json.dumps(summary))
    return 0
