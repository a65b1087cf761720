"""``annotator train DATASET``: train SalsaNext pre-labels on the dataset's labelled frames."""

from __future__ import annotations

import argparse
import os


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="train a SalsaNext pre-labelling model on labelled frames",
        description="Train SalsaNext on the frames of DATASET that have labels (frames without are skipped), "
                    "holding the last --val-frames out for the mIoU printed after each epoch. A checkpoint is "
                    "written atomically after every epoch; --resume continues a killed run.")
    p.add_argument("dataset", metavar="DATASET", help="dataset folder (SemanticKITTI / RELLIS-3D layout, flat folder) or scan")
    p.add_argument("--config", default="rxyzn", help="input channels: rxyzi, rxyzn, rxyzirn or rxyzi_gau (default rxyzn)")
    p.add_argument("--width", type=int, default=8,
                   help="SalsaNext width (default 8: 423 k parameters, about 4x faster on a CPU). 32 is the official "
                        "network: only a width-32 model (with --config rxyzi --linear-signal for the same inputs) "
                        "loads into the official SalsaNext code (see export-checkpoint)")
    budget = p.add_argument_group("how long (one of them, or both: whichever comes first)")
    budget.add_argument("--epochs", type=int, default=None, metavar="N", help="total epochs")
    budget.add_argument("--minutes", type=float, default=None, metavar="M", help="total training minutes")
    p.add_argument("--out", required=True, metavar="MODEL.pt", help="checkpoint to write")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint at --out")
    p.add_argument("--labels-dir", metavar="DIR", default=None, help="read labels here instead of beside the scans")
    p.add_argument("--ontology", default=None,
                   help="rellis, semantic-kitti or an ontology file (default: the packaged one that holds every "
                        "class id of the labels, rellis when both do)")
    p.add_argument("--sensor", default=None, metavar="NAME|JSON", help="sensor profile (default: detected)")
    p.add_argument("--val-frames", type=int, default=None, metavar="K",
                   help="labelled frames held out for validation, the last K (default: a tenth)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--threads", type=int, default=None, metavar="T", help="torch threads (default: all cores but one)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="default: CUDA when present")
    p.add_argument("--batch-size", type=int, default=2, metavar="B", help="crops per step (default 2)")
    p.add_argument("--linear-signal", action="store_true",
                   help="z-score intensity and reflectivity linearly (the paper) instead of in log space")
    p.add_argument("--lr", type=float, default=1e-2, help="initial Adam learning rate, cosine-decayed (default 0.01)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Passive OpenMP waiting keeps a background run from starving other work (set before torch starts its pool).
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from ..core.errors import AnnotatorError
    from ..core.lock import file_lock, writer_lock
    from ..io import labels_ontology
    from ..prelabel import TrainConfig, train_dataset

    if args.epochs is None and args.minutes is None:
        raise AnnotatorError("give --epochs N or --minutes M")
    if args.threads is not None and args.threads < 1:
        raise AnnotatorError(f"--threads must be at least 1, not {args.threads}")
    if args.batch_size < 1:
        raise AnnotatorError(f"--batch-size must be at least 1, not {args.batch_size}")
    cfg = TrainConfig(config=args.config, width=args.width, epochs=args.epochs, minutes=args.minutes,
                      batch_size=args.batch_size, lr=args.lr, log_signal=not args.linear_signal, seed=args.seed,
                      threads=args.threads, device=args.device)
    with writer_lock([file_lock(args.out)], "train"):
        # (the first progress line names the ontology; a line here would make a later error two)
        ontology = args.ontology or labels_ontology(args.dataset, labels_dir=args.labels_dir)[0]
        train_dataset(args.dataset, cfg, args.out, resume=args.resume, labels_dir=args.labels_dir,
                      ontology=ontology, val_frames=args.val_frames, sensor=args.sensor,
                      log=lambda line: print(line, flush=True))
    return 0
