"""Auto-labelling on the synthetic sequence: propagation coverage/accuracy for K = 2, 5, 10,
mIoU of proposals / propagation against the truth, throughput of the local and Ray engines.

    python bench/autolabel.py [--frames 20] [--ks 2,5,10] [--sam] [--ray] [--workers 2] [--model MODEL.pt]
                              [--keyframes] [--repo OTHER_CHECKOUT]

``--keyframes``: scans/min of a propagated run (K = 5, proposals trimmed by SAM on the
keyframes) with and without a person's labels on every keyframe, local and (with ``--ray``)
Ray, each as a ratio to a run without proposals in the same process. ``--repo`` imports
``annotator`` from another checkout (e.g. the commit before a change) so before and after
run the same bench.

Chosen on: the gates (0.1 m + 1 % of range) come from the issue's measurement on the
synthetic sequence; nothing here is tuned on it further. Keyframes get the truth as "person"
labels, so propagation is measured alone. Throughput is scans per minute on this machine,
local vs Ray in the same run (ratios, not absolute times, carry over).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_REPO = str(Path(sys.argv[sys.argv.index("--repo") + 1] if "--repo" in sys.argv else Path(__file__).parents[1]).resolve())
sys.path.insert(0, _REPO)
# Ray's workers import from the driver's working folder, pool workers from PYTHONPATH: both the measured checkout
os.environ["PYTHONPATH"] = os.pathsep.join([_REPO] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
os.chdir(_REPO)

from annotator.batch import SOURCE_PROPAGATED, Autolabel, AutolabelConfig, output_paths  # noqa: E402
from annotator.core.labels import read_labels, semantic_of  # noqa: E402
from annotator.propagation import PropagationConfig  # noqa: E402
from annotator.core.ontology import load_ontology  # noqa: E402
from annotator.demo import DemoConfig, generate_demo  # noqa: E402
from annotator.evaluation import Confusion  # noqa: E402


def _person_dir(data: Path, root: Path, every: int, n: int) -> Path:
    person = root / f"person-k{every}"
    (person / "00").mkdir(parents=True, exist_ok=True)
    for i in range(0, n, every):
        shutil.copy(data / "sequences" / "00" / "labels" / f"{i:06d}.label", person / "00" / f"{i:06d}.label")
    return person


def propagation(data: Path, root: Path, n: int, k: int, **config) -> dict:
    out = root / f"out-k{k}-{'-'.join(f'{a}{b}' for a, b in config.items())}"
    job = Autolabel(data, out, AutolabelConfig(proposals=False, propagate=k, propagation=PropagationConfig(**config)),
                    labels_dir=_person_dir(data, root, k, n), resume=False)
    t0 = time.perf_counter()
    job.run(progress=False)
    seconds = time.perf_counter() - t0
    covered = right = total = 0
    for f in job.labeler.dataset.frames:
        if f.seq_index % k == 0:
            continue
        truth = semantic_of(read_labels(data / "sequences" / "00" / "labels" / f"{f.name}.label"))
        label, source, _ = output_paths(out, f)
        got = semantic_of(read_labels(label))
        src = np.fromfile(source, np.uint8)
        valid = truth != 0
        carried = (src == SOURCE_PROPAGATED) & valid
        total += int(valid.sum())
        covered += int(carried.sum())
        right += int((got[carried] == truth[carried]).sum())
    return {"k": k, "coverage": covered / max(1, total), "accuracy": right / max(1, covered), "seconds": seconds}


def keyframe_throughput(data: Path, root: Path, n: int, engines: list[tuple[str, int]], k: int = 5) -> None:
    """Scans/min with SAM-trimmed proposals on the keyframes, with and without a person's labels on
    every keyframe (the truth, standing in for a finished labelling), against propagation alone."""
    person = _person_dir(data, root, k, n)
    nobody = root / "nobody"
    print(f"\nthroughput, --propagate {k}, SAM on the keyframes ({n // k} keyframes of {n} frames); "
          "ratio to the same engine without proposals")
    print(f"{'engine':>6} {'workers':>7} {'person keyframes':>16} {'proposals':>9} {'scans/min':>10} {'ratio':>6}")
    for engine, workers in engines:
        for labels, proposals in ((person, False), (nobody, True)):  # imports, SAM's model, ray.init: paid before timing
            warm = Autolabel(data, root / f"kf-{engine}-warm-{labels.name}-{int(proposals)}",
                             AutolabelConfig(proposals=proposals, sam=True, propagate=k), labels_dir=labels)
            warm.run(engine=engine, workers=workers, progress=False)
        base = None
        for labels, proposals in ((person, False), (person, True), (nobody, True)):
            out = root / f"kf-{engine}-{labels.name}-{int(proposals)}"
            job = Autolabel(data, out, AutolabelConfig(proposals=proposals, sam=True, propagate=k), labels_dir=labels)
            rate = job.run(engine=engine, workers=workers, progress=False)["scans_per_minute"]
            base = base or rate
            print(f"{engine:>6} {workers:>7} {str(labels is person):>16} {str(proposals):>9} {rate:10.1f} "
                  f"{rate / base:6.2f}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--ks", default="2,5,10")
    ap.add_argument("--sam", action="store_true", help="also time proposals trimmed by SAM")
    ap.add_argument("--ray", action="store_true", help="time the Ray engine beside the local one")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--model", default=None,
                    help="a pre-label model (annotator train): mIoU of proposals / model / both / model + propagation")
    ap.add_argument("--keyframes", action="store_true",
                    help="only the throughput with and without person-labelled keyframes (local, and Ray with --ray)")
    ap.add_argument("--repo", default=_REPO, help="the checkout whose annotator is measured (default this one)")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-autolabel-"))
    data = root / "data"
    generate_demo(data, DemoConfig(frames=args.frames, seed=3))
    print(f"synthetic sequence: {args.frames} frames in {data}; annotator from {args.repo}")
    if args.keyframes:
        keyframe_throughput(data, root, args.frames, [("local", 1)] + ([("ray", args.workers)] if args.ray else []))
        shutil.rmtree(root, ignore_errors=True)
        return 0
    print("\npropagation from truth keyframes (gate 0.1 m + 1 % of range)")
    print(f"{'K':>3} {'coverage':>9} {'accuracy':>9} {'s/frame':>8}")
    for k in (int(v) for v in args.ks.split(",")):
        r = propagation(data, root, args.frames, k)
        print(f"{r['k']:>3} {r['coverage']:9.3f} {r['accuracy']:9.3f} {r['seconds'] / args.frames:8.3f}")

    print("\nthroughput: proposals on every frame (scans per minute on this machine; ratio to the first row)")
    rows = []
    for engine, sam in [("local", False)] + ([("local", True)] if args.sam else []) + \
            ([("ray", False)] if args.ray else []):
        out = root / f"prop-{engine}-{int(sam)}"
        job = Autolabel(data, out, AutolabelConfig(proposals=True, sam=sam), labels_dir=root / "nobody")
        summary = job.run(engine=engine, workers=args.workers if engine == "ray" else 1, progress=False)
        rows.append((engine, args.workers if engine == "ray" else 1, sam, summary["scans_per_minute"]))
    print(f"{'engine':>6} {'workers':>7} {'SAM':>4} {'scans/min':>10} {'ratio':>6}")
    for engine, workers, sam, rate in rows:
        print(f"{engine:>6} {workers:>7} {str(sam):>4} {rate:10.1f} {rate / rows[0][3]:6.2f}")
    if args.model:
        print(f"\nmIoU against the truth, every frame (model {args.model}; proposals without SAM)")
        print(f"{'mode':<34} {'mIoU':>6} {'official':>9} {'accuracy':>9} {'scans/min':>10}")
        modes = [("proposals only", dict(proposals=True, sam=False)),
                 ("model only", dict(proposals=False, model=args.model)),
                 ("model + proposals", dict(proposals=True, sam=False, model=args.model)),
                 ("model, --propagate 5", dict(proposals=False, model=args.model, propagate=5)),
                 ("model + proposals, --propagate 5", dict(proposals=True, sam=False, model=args.model, propagate=5))]
        for name, cfg in modes:
            out = root / f"model-{name.replace(' ', '_')}"
            job = Autolabel(data, out, AutolabelConfig(**cfg), labels_dir=root / "nobody")
            summary = job.run(progress=False)
            conf = Confusion.empty(load_ontology("rellis"))
            for f in job.labeler.dataset.frames:
                conf.add(read_labels(output_paths(out, f)[0]),
                         read_labels(data / "sequences" / "00" / "labels" / f"{f.name}.label"))
            official = conf.official()
            print(f"{name:<34} {conf.miou():6.3f} {official['miou']:9.3f} {conf.accuracy():9.3f} "
                  f"{summary['scans_per_minute']:10.1f}")
    shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
