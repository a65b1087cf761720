"""``annotator export-onnx MODEL.pt --out MODEL.onnx``: the pre-labelling model for onnxruntime."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export-onnx", help="export a trained SalsaNext checkpoint to ONNX",
        description="Export MODEL.pt (ours or an official SalsaNext checkpoint) to ONNX with dynamic batch, "
                    "height and width; the input channels, normalisation and label ids go into the file's "
                    "metadata so inference normalises as training did.")
    p.add_argument("model", metavar="MODEL.pt", help="checkpoint from 'annotator train' or the official code")
    p.add_argument("--out", required=True, metavar="MODEL.onnx", help="ONNX file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..prelabel import export_onnx, read_checkpoint, spec_of

    out = export_onnx(args.model, args.out)
    spec = spec_of(read_checkpoint(args.model), source=args.model)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {spec.config}, width {spec.width}, "
          f"{spec.num_classes} classes")
    return 0
