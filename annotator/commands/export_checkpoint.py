"""``annotator export-checkpoint MODEL.pt --official --out DIR``: weights for the official SalsaNext code."""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export-checkpoint", help="write a trained checkpoint as the official SalsaNext code loads it",
        description="Write MODEL.pt (from 'annotator train') as DIR/SalsaNext, the file the official SalsaNext "
                    "user.py and trainer.py load into nn.DataParallel(SalsaNext(n)) with strict=True: state_dict "
                    "with module. keys and the epoch, nothing else. The official network is width 32 with 5 inputs "
                    "(train --width 32 --config rxyzi --linear-signal for inputs it feeds the same way); other "
                    "shapes are refused, other inputs named.")
    p.add_argument("model", metavar="MODEL.pt", help="checkpoint from 'annotator train'")
    p.add_argument("--official", action="store_true", required=True,
                   help="the official SalsaNext layout (the only one for now)")
    p.add_argument("--out", required=True, metavar="DIR", help="model folder to write DIR/SalsaNext into")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..prelabel import official_checkpoint, read_checkpoint, save_checkpoint, spec_of

    ckpt = read_checkpoint(args.model)
    official, differences = official_checkpoint(ckpt, source=args.model)
    out = save_checkpoint(Path(args.out) / "SalsaNext", official)
    spec = spec_of(ckpt, source=args.model)
    norm = spec.normalization
    print(f"wrote {out}: SalsaNext width {spec.width}, {spec.num_classes} classes, epoch {official['epoch']}; "
          f"arch_cfg.yaml sensor img_means {[round(v, 4) for v in norm.mean]} img_stds {[round(v, 4) for v in norm.std]}")
    for line in differences:
        print(f"annotator: warning: the weights load, but {line}", file=sys.stderr)
    return 0
