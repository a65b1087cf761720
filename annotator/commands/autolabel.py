"""``annotator autolabel DATASET --out OUT``: pre-label and propagate labels over a whole dataset."""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "autolabel", help="label every scan of a dataset: pre-labels, propagation across frames",
        description="Auto-label a dataset into OUT (SemanticKITTI layout, with per-point source and confidence "
                    "files beside each .label). Labels a person made are never changed. --resume continues a run "
                    "(same configuration only), --force redoes it. Exits 1 when a frame failed.")
    p.add_argument("dataset", metavar="DATASET", help="SemanticKITTI / RELLIS-3D layout or a folder of scans")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (not the dataset's)")
    p.add_argument("--labels-dir", metavar="DIR", default=None,
                   help="where the person-made labels are (the app's --labels-dir; default beside the scans)")
    p.add_argument("--model", metavar="MODEL", default=None, help="pre-label model (.pt or .onnx from annotator train)")
    p.add_argument("--proposals", action=argparse.BooleanOptionalAction, default=True,
                   help="zero-shot proposals on keyframes (default on)")
    p.add_argument("--sam", action=argparse.BooleanOptionalAction, default=True,
                   help="trim proposals with SAM click + box (default on, not with --model; about 6 s a scan on 2 cores)")
    p.add_argument("--propagate", type=int, default=0, metavar="K",
                   help="every K-th frame (and every person-labelled one) is a keyframe; the others take "
                        "labels carried from the nearer keyframes (poses.txt, or KISS-ICP odometry)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local (in-process or a process pool) or ray (RAY_ADDRESS or a local Ray)")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="parallel workers (default 1)")
    p.add_argument("--threads", type=int, default=1, metavar="T", help="model threads per worker (default 1)")
    p.add_argument("--ontology", default=None,
                   help="rellis, semantic-kitti or an ontology file (default: a resumed run's own, else the one that "
                        "holds every class id of the person labels, else of the dataset's; rellis when there are none)")
    p.add_argument("--sensor", default=None, metavar="NAME|JSON", help="sensor profile (default: detected)")
    p.add_argument("--preset", default=None, help="SAM's pseudo-RGB channels (default rin; rrr for a scan without intensity)")
    p.add_argument("--odometry", choices=("poses", "kiss-icp"), default="poses",
                   help="poses: each sequence's poses.txt, KISS-ICP where there is none (default); kiss-icp: "
                        "KISS-ICP for every sequence, its drift against poses.txt reported where there is one")
    p.add_argument("--truth-as-person", action="store_true",
                   help="read labels that are the dataset's ground truth (the demo's own, or --labels-dir equal to "
                        "the dataset's label folders) as person labels anyway (refused by default)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true",
                       help="continue the run OUT holds (refused when OUT was labelled with another configuration)")
    group.add_argument("--force", action="store_true", help="label every frame again, whatever OUT holds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Exit 0 when every frame was labelled, 1 when some failed (the summary names them)."""
    from ..batch import Autolabel, AutolabelConfig, check_engine, output_paths, run_ontology
    from ..core.lock import folder_lock, writer_lock

    check_engine(args.engine, args.workers)
    ontology, note = (args.ontology, None) if args.ontology else \
        run_ontology(args.dataset, args.out, args.labels_dir, resume=args.resume)
    config = AutolabelConfig(proposals=args.proposals, sam=args.sam, model=args.model, propagate=args.propagate,
                             ontology=ontology, preset=args.preset, threads=args.threads, odometry=args.odometry)
    job = Autolabel(args.dataset, args.out, config, labels_dir=args.labels_dir, sensor=args.sensor,
                    resume=args.resume, force=args.force, truth_as_person=args.truth_as_person)
    frames = job.labeler.dataset.frames
    written = {folder_lock(job.out)} | {folder_lock(output_paths(job.out, f)[0].parent) for f in frames}
    with writer_lock(written, "autolabel"):
        summary = job.run(engine=args.engine, workers=args.workers)
    print(json.dumps({k: summary[k] for k in ("scans", "labelled", "already_done", "failed", "seconds",
                                              "scans_per_minute")}))
    if note:  # after the run, so that an error before it stays one line
        print(f"annotator: {note}", file=sys.stderr)
    void = summary["void_points_this_run"]
    if void:
        print("annotator: left void (valid points without a class): "
              + ", ".join(f"{reason} {n:,}" for reason, n in void.items()), file=sys.stderr)
    for name, reason in summary["skipped"].items():
        print(f"annotator: failed {name}: {reason}", file=sys.stderr)
    if summary["failed"]:
        print(f"annotator: {summary['failed']} of {summary['failed'] + summary['labelled']} frames failed; "
              "fix them and run again with --resume", file=sys.stderr)
        return 1
    return 0
