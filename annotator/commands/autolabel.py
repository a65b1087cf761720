"""``annotator autolabel DATASET --out OUT``: pre-label and propagate labels over a whole dataset."""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "autolabel", help="label every scan of a dataset: pre-labels, propagation across frames",
        description="Auto-label a dataset into OUT (SemanticKITTI layout, with per-point source and confidence "
                    "files beside each .label). Labels a person made are never changed. Resumable: frames "
                    "already in OUT are skipped unless --force.")
    p.add_argument("dataset", metavar="DATASET", help="SemanticKITTI / RELLIS-3D layout or a folder of scans")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (not the dataset's)")
    p.add_argument("--labels-dir", metavar="DIR", default=None,
                   help="where the person-made labels are (the app's --labels-dir; default beside the scans)")
    p.add_argument("--model", metavar="MODEL", default=None, help="pre-label model (.pt or .onnx from annotator train)")
    p.add_argument("--proposals", action=argparse.BooleanOptionalAction, default=True,
                   help="zero-shot proposals on keyframes (default on)")
    p.add_argument("--sam", action=argparse.BooleanOptionalAction, default=True,
                   help="trim proposals with SAM click + box (default on; about 6 s a scan on 2 cores)")
    p.add_argument("--propagate", type=int, default=0, metavar="K",
                   help="every K-th frame (and every person-labelled one) is a keyframe; the others take "
                        "labels carried from the nearer keyframes (needs poses.txt)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local (in-process or a process pool) or ray (RAY_ADDRESS or a local Ray)")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="parallel workers (default 1)")
    p.add_argument("--threads", type=int, default=1, metavar="T", help="model threads per worker (default 1)")
    p.add_argument("--ontology", default="rellis", help="rellis, semantic-kitti or an ontology file")
    p.add_argument("--sensor", default=None, metavar="NAME|JSON", help="sensor profile (default: detected)")
    p.add_argument("--preset", default=None, help="SAM's pseudo-RGB channels (default rin; rrr for a scan without intensity)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true", default=True,
                       help="skip frames already labelled in OUT (the default)")
    group.add_argument("--force", action="store_true", help="label every frame again")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..batch import Autolabel, AutolabelConfig, output_paths
    from ..core.lock import folder_lock, writer_lock

    config = AutolabelConfig(proposals=args.proposals, sam=args.sam, model=args.model, propagate=args.propagate,
                             ontology=args.ontology, preset=args.preset, threads=args.threads)
    job = Autolabel(args.dataset, args.out, config, labels_dir=args.labels_dir, sensor=args.sensor,
                    resume=not args.force)
    frames = job.labeler.dataset.frames
    written = {folder_lock(job.out)} | {folder_lock(output_paths(job.out, f)[0].parent) for f in frames}
    with writer_lock(written, "autolabel"):
        summary = job.run(engine=args.engine, workers=args.workers)
    print(json.dumps({k: summary[k] for k in ("scans", "labelled", "already_done", "seconds", "scans_per_minute")}))
    for name, reason in summary["skipped"].items():
        print(f"annotator: skipped {name}: {reason}")
    return 0
