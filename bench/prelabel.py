"""SalsaNext pre-labels: forward speed (onnxruntime against torch eager) and the paper's table.

    .venv/bin/python bench/prelabel.py [--threads 1]
        one 64x2048 forward at width 8 and 32 (5 inputs, 20 classes), onnxruntime and torch
        eager in the same run, median of --repeat, and their ratio.

    .venv/bin/python bench/prelabel.py --table [--demo DIR] [--minutes 5] [--width 8] [--seed 0]
        the reflectivity paper's comparison re-run on the synthetic demo: each of rxyzi, rxyzn,
        rxyzirn, rxyzi_gau trained with the same width, time budget and seed on demo frames
        0-19, evaluated (per point, KNN included) on frames 20-29; per-class IoU and mIoU in
        one table. DIR is made with `annotator demo-data DIR --frames 30` when missing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _common import time_ms  # noqa: E402


def forward(args: argparse.Namespace) -> None:
    import onnxruntime as ort

    from annotator.prelabel import INPUT_CONFIGS, ModelSpec, Normalization, SalsaNext, count_parameters, onnx_bytes

    torch.set_num_threads(args.threads)
    x = np.random.default_rng(0).standard_normal((1, 5, 64, 2048)).astype(np.float32)
    print(f"one 64x2048 forward, 5 inputs, 20 classes, {args.threads} thread(s), median of {args.repeat}")
    print(f"{'width':>5} {'params':>10} {'ONNX MB':>8} {'torch ms':>9} {'ort ms':>8} {'torch/ort':>9}")
    for width in (8, 32):
        net = SalsaNext(num_classes=20, in_channels=5, width=width).eval()
        spec = ModelSpec("rxyzi", width, 20, Normalization(INPUT_CONFIGS["rxyzi"], (0.0,) * 5, (1.0,) * 5))
        data = onnx_bytes(net, spec)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = args.threads, 1
        sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        xt = torch.from_numpy(x)

        def eager():
            with torch.inference_mode():
                return net(xt)

        t_torch = time_ms(eager, repeat=args.repeat, warmup=1)
        t_ort = time_ms(lambda: sess.run(["logits"], {"input": x}), repeat=args.repeat, warmup=1)
        with torch.inference_mode():
            diff = float(np.abs(sess.run(["logits"], {"input": x})[0] - net(xt).numpy()).max())
        print(f"{width:>5} {count_parameters(net):>10,} {len(data) / 1e6:>8.1f} {t_torch:>9.0f} {t_ort:>8.0f} "
              f"{t_torch / t_ort:>9.2f}   (max |logit diff| {diff:.1e})")


def table(args: argparse.Namespace) -> None:
    from annotator.core.ontology import load_ontology
    from annotator.demo import DemoConfig, generate_demo
    from annotator.prelabel import TrainConfig, evaluate, labelled_frames, load_model, resolve_device, train

    demo = Path(args.demo)
    if not (demo / "sequences" / "00" / "velodyne" / "000029.bin").exists():
        print(f"writing 30 demo frames to {demo}")
        generate_demo(demo, DemoConfig(frames=30, seed=0))
    onto = load_ontology("rellis")
    results = {}
    with tempfile.TemporaryDirectory(prefix="prelabel-table-") as tmp:
        for config in args.configs:
            frames = labelled_frames(demo, config, onto)
            train_set, test_set = frames[:20], frames[20:30]
            cfg = TrainConfig(config=config, width=args.width, minutes=args.minutes, seed=args.seed,
                              threads=args.threads, lr=args.lr, log_signal=not args.linear_signal)
            t0 = time.perf_counter()
            ckpt = train(train_set, [], cfg, onto, Path(tmp) / f"{config}.pt",
                         log=lambda line, c=config: print(f"  [{c}] {line}", flush=True))
            minutes = (time.perf_counter() - t0) / 60
            model, spec, _ = load_model(Path(tmp) / f"{config}.pt")
            conf = evaluate(model, spec, test_set, onto, resolve_device("cpu"))
            res = conf.to_dict()
            res["steps"] = sum(h["steps"] for h in ckpt["history"])
            res["epochs"] = ckpt["epoch"]
            res["minutes"] = minutes
            results[config] = res
            print(f"{config}: held-out mIoU {res['miou']:.3f} after {res['steps']} steps ({minutes:.1f} min)", flush=True)
    classes = [c for c in next(iter(results.values()))["iou"]]
    print(f"\nheld-out IoU on demo frames 20-29, trained on 0-19: width {args.width}, {args.minutes} min per config, "
          f"seed {args.seed}, {args.threads} thread(s)")
    print(f"{'class':<12}" + "".join(f"{c:>11}" for c in results))
    for name in classes:
        row = [results[c]["iou"][name] for c in results]
        if all(v is None for v in row):
            continue
        print(f"{name:<12}" + "".join(f"{'-':>11}" if v is None else f"{100 * v:>11.1f}" for v in row))
    print(f"{'mIoU':<12}" + "".join(f"{100 * results[c]['miou']:>11.1f}" for c in results))
    print(f"{'steps':<12}" + "".join(f"{results[c]['steps']:>11}" for c in results))
    best = max(results, key=lambda c: results[c]["miou"])
    print(f"best: {best} ({100 * results[best]['miou']:.1f})")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--table", action="store_true", help="re-run the paper's input comparison on the demo")
    p.add_argument("--demo", default=str(Path(tempfile.gettempdir()) / "prelabel-demo30"))
    p.add_argument("--minutes", type=float, default=5.0, help="training minutes per configuration")
    p.add_argument("--width", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=1e-2)
    p.add_argument("--linear-signal", action="store_true", help="z-score intensity/reflectivity linearly (the paper)")
    p.add_argument("--configs", nargs="+", default=["rxyzi", "rxyzn", "rxyzirn", "rxyzi_gau"])
    p.add_argument("--json", default=None, help="also write the table as JSON here")
    args = p.parse_args()
    table(args) if args.table else forward(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
