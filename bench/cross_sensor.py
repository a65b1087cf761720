"""Cross-sensor reflectivity: the paper's transfer table on synthetic data, the RELLIS-3D map
forms, and the class spread of the packaged OS1-64 profile.

    .venv/bin/python bench/cross_sensor.py [--part a b c] [--width 8] [--epochs 6] [--threads 1]

(a) The same synthetic scene scanned by sensor A (OS1-64-like, 16-bit Ouster-style intensity)
    and sensor B (VLP-32-like, 32 beams, vendor-style 8-bit intensity with its own near-range
    curve and incidence response): `annotator demo-data --frames 30` for each. A's and B's
    profiles are fitted (`calibrate fit`) on their own frames 0-19; two maps B -> A (raw form,
    reflectivity target) come from the co-located pair of frame 10 (identity extrinsics: one
    sensor origin). SalsaNext is trained on A's frames 0-19 with rxyzi and with rxyzn (same
    width, epochs, crops and seed), then evaluated (per point, KNN included) on A's frames
    20-29 (reference) and on B's frames 20-29 four ways: B's packaged profile (raw intensity),
    B's fitted profile (its own reflectivity), and B mapped onto A by each map. Per-class IoU,
    mIoU, and each mIoU as a ratio of the B-raw column of the same model.
(b) RELLIS-3D frame 104, Velodyne VLP-32C -> Ouster OS1-64: held-out (alternate 30-degree
    sectors) rank correlation of mapped Velodyne near-range reflectivity with the Ouster's,
    raw-form map against the reflectivity-target map, fitted and measured in one run, for the
    packaged os1-64 target and one fitted (`calibrate fit`) on frame 104 itself.
(c) RELLIS-3D frame 104: per-class coefficient of variation (std / mean) of raw intensity, the
    packaged os1-64 profile's near-range reflectivity (and reflectivity without eta), and the
    Ouster firmware's reflectivity field, with the ratio to raw intensity.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
sys.path.insert(0, str(REPO))

TRAIN, TEST, PAIR_FRAME = range(0, 20), range(20, 30), 10


def _demo(path: Path, sensor: str) -> Path:
    from annotator.demo import DemoConfig, generate_demo

    if not (path / "sequences" / "00" / "velodyne" / "000029.bin").exists():
        print(f"writing 30 {sensor} demo frames to {path}", flush=True)
        generate_demo(path, DemoConfig(frames=30, seed=0, sensor=sensor))
    return path


def _subset(demo: Path, frames: range, out: Path) -> Path:
    """A dataset of some of the demo's frames (scans and labels copied), so loaders read only those."""
    import shutil

    for sub, ext in (("velodyne", "bin"), ("labels", "label")):
        (out / "sequences" / "00" / sub).mkdir(parents=True, exist_ok=True)
        for i in frames:
            src = demo / "sequences" / "00" / sub / f"{i:06d}.{ext}"
            dst = out / "sequences" / "00" / sub / src.name
            if not dst.exists():
                shutil.copyfile(src, dst)
    return out


def _fit_profile(demo: Path, sensor: str, out: Path) -> Path:
    """`calibrate fit` on the demo's training frames (labels: the exact ground truth)."""
    from annotator.cli import main

    seq = demo / "sequences" / "00" / "velodyne"
    scans = [str(seq / f"{i:06d}.bin") for i in TRAIN]
    if main(["calibrate", "fit", *scans, "--profile", sensor, "--out", str(out)]) != 0:
        raise SystemExit(f"calibrate fit failed for {sensor}")
    return out


def part_a(args: argparse.Namespace) -> None:
    from annotator.core.ontology import load_ontology
    from annotator.core.sensors import load_profile
    from annotator.io import open_dataset
    from annotator.prelabel import TrainConfig, evaluate, labelled_frames, load_model, resolve_device, train
    from calibration import alternate_sectors, fit_cross_sensor, held_out_agreement, pair_points

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    demo_a, demo_b = _demo(work / "demo-a", "os1-64"), _demo(work / "demo-b", "vlp-32c")
    print("=" * 100)
    print("(a) synthetic cross-sensor table: train on A (OS1-64-like), test on B (VLP-32-like)")
    prof_a = _fit_profile(demo_a, "os1-64", work / "a_fitted.json")
    prof_b = _fit_profile(demo_b, "vlp-32c", work / "b_fitted.json")
    a = open_dataset(demo_a, str(prof_a)).load(PAIR_FRAME)
    b = open_dataset(demo_b, str(prof_b)).load(PAIR_FRAME)
    pairs = pair_points(b, a, np.eye(4), direction="as-given")
    sectors = alternate_sectors(b.points[pairs.source_index])
    maps = {form: fit_cross_sensor(b, a, pairs, a.sensor, train=sectors, form=form)
            for form in ("raw", "near_range_reflectivity")}
    agree = held_out_agreement(b, a, pairs, list(maps.values()), a.sensor, ~sectors)
    print(f"maps B -> A from frame {PAIR_FRAME} ({pairs.source_index.size} pairs, median gap "
          f"{np.median(pairs.distance):.3f} m); held-out Spearman with A's near-range reflectivity "
          f"({agree['pairs']} pairs): unmapped {agree['unmapped']:.3f}, raw form {agree['raw']:.3f}, "
          f"reflectivity target {agree['near_range_reflectivity']:.3f}")
    columns = {  # name -> (dataset, profile)
        "A->A": (demo_a, str(prof_a)),
        "B raw": (demo_b, "vlp-32c"),
        "B own": (demo_b, str(prof_b)),
        "B->A raw": (demo_b, str(maps["raw"].source_profile(load_profile(prof_b)).save(work / "b2a_raw.json"))),
        "B->A refl": (demo_b, str(maps["near_range_reflectivity"].source_profile(load_profile(prof_b))
                                  .save(work / "b2a_refl.json"))),
    }
    onto = load_ontology("rellis")
    device = resolve_device("cpu")
    results: dict[str, dict[str, dict]] = {}
    models = {}
    with tempfile.TemporaryDirectory(prefix="cross-sensor-") as tmp:
        for config in ("rxyzi", "rxyzn"):
            frames = labelled_frames(_subset(demo_a, TRAIN, work / "train-a"), config, onto, sensor=str(prof_a))
            cfg = TrainConfig(config=config, width=args.width, epochs=args.epochs, seed=args.seed,
                              threads=args.threads, device="cpu")
            t0 = time.perf_counter()
            ckpt = train(frames, [], cfg, onto, Path(tmp) / f"{config}.pt",
                         log=lambda line, c=config: print(f"  [{c}] {line}", flush=True))
            minutes = (time.perf_counter() - t0) / 60
            steps = sum(h["steps"] for h in ckpt["history"])
            print(f"  [{config}] {steps} steps, {ckpt['epoch']} epochs, {minutes:.1f} min", flush=True)
            models[config] = load_model(Path(tmp) / f"{config}.pt")[:2]
            results[config] = {"_": {"steps": steps, "minutes": minutes}}
    for name, (demo, profile) in columns.items():
        # evaluate() reads each frame's PreparedScan and labels: one load serves both models
        test = labelled_frames(_subset(demo, TEST, work / f"test-{demo.name}"), "rxyzi", onto, sensor=profile)
        for config, (model, spec) in models.items():
            results[config][name] = evaluate(model, spec, test, onto, device).to_dict()
        print(f"  evaluated {name}: rxyzi {results['rxyzi'][name]['miou']:.3f}, rxyzn {results['rxyzn'][name]['miou']:.3f}",
              flush=True)
    classes = list(results["rxyzi"]["A->A"]["iou"])
    heads = [(c, n) for c in results for n in columns]
    budget = ", ".join(f"{c} {results[c]['_']['steps']} steps in {results[c]['_']['minutes']:.1f} min" for c in results)
    print(f"\nper-point IoU (%) on frames 20-29, trained on A's frames 0-19: width {args.width}, {args.epochs} epochs "
          f"of 2 crops 64x512 per step ({budget}), seed {args.seed}, {args.threads} thread(s)")
    print(f"{'':<10}" + "".join(f"{c:>11}" for c, _ in heads))
    print(f"{'class':<10}" + "".join(f"{n:>11}" for _, n in heads))
    for cls in classes:
        row = [results[c][n]["iou"][cls] for c, n in heads]
        if all(v is None for v in row):
            continue
        print(f"{cls:<10}" + "".join(f"{'-':>11}" if v is None else f"{100 * v:>11.1f}" for v in row))
    print(f"{'mIoU':<10}" + "".join(f"{100 * results[c][n]['miou']:>11.1f}" for c, n in heads))
    print(f"{'/ B raw':<10}" + "".join(f"{results[c][n]['miou'] / max(results[c]['B raw']['miou'], 1e-9):>11.2f}"
                                      for c, n in heads))
    print("columns: A->A reference; B raw = B's packaged profile (8-bit intensity, unfitted reflectivity); B own = "
          "B's profile fitted on B's frames 0-19; B->A raw / refl = B through the raw-form / reflectivity-target map")


def part_b(args: argparse.Namespace) -> None:
    from annotator.io import load_scan
    from calibration import alternate_sectors, fit_cross_sensor, held_out_agreement, pair_points, read_extrinsics

    print("=" * 100)
    print("(b) RELLIS-3D frame 104: Velodyne VLP-32C mapped onto the Ouster OS1-64, held-out co-located points")
    d = SHARED / "rellis"
    if not (d / "vel000104.bin").exists():
        print(f"  skipped: {d} not found")
        return
    from annotator.cli import main
    from annotator.core.sensors import load_profile

    vel, os1 = load_scan(d / "vel000104.bin"), load_scan(d / "000104.bin")
    ext, _ = read_extrinsics(d / "vel2os1.yaml")
    pairs = pair_points(vel, os1, ext)
    train = alternate_sectors(vel.points[pairs.source_index])
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    fitted = work / "rellis_os1_fitted.json"
    if main(["calibrate", "fit", str(d / "000104.bin"), "--out", str(fitted)]) != 0:
        raise SystemExit("calibrate fit failed on RELLIS-3D frame 104")
    print(f"  {pairs.source_index.size} pairs within {pairs.gate} m, fitted on {int(train.sum())} (even 30-degree "
          f"sectors), measured on the held-out rest")
    for label, target in (("packaged os1-64", os1.sensor), ("os1-64 fitted on frame 104 (in-sample)", load_profile(fitted))):
        maps = [fit_cross_sensor(vel, os1, pairs, target, train=train, form=f) for f in ("raw", "near_range_reflectivity")]
        got = held_out_agreement(vel, os1, pairs, maps, target, ~train)
        print(f"  target {label}: Spearman with the Ouster's near-range reflectivity on {got['pairs']} pairs: "
              f"unmapped {got['unmapped']:.3f}, raw-form map {got['raw']:.3f} ({got['raw'] / got['unmapped']:.2f}x), "
              f"reflectivity-target map {got['near_range_reflectivity']:.3f} "
              f"({got['near_range_reflectivity'] / got['unmapped']:.2f}x)")


def part_c(args: argparse.Namespace) -> None:
    from annotator.io import load_scan
    from calibration import calibrate, coefficient_of_variation, robust_cv

    print("=" * 100)
    print("(c) RELLIS-3D frame 104: class spread (CV = std / mean; robust CV = 1.4826 MAD / median in brackets)")
    d = SHARED / "rellis"
    if not (d / "000104.bin").exists():
        print(f"  skipped: {d} not found")
        return
    scan = load_scan(d / "000104.bin")
    ply = load_scan(d / "frame000104-1581624663_170.ply", labels=False)
    assert np.array_equal(ply.points, scan.points), "the PLY and the .bin are the same scan, point for point"
    cal = calibrate(scan)  # the packaged os1-64 profile
    labels = (scan.labels & 0xFFFF).astype(np.int64)
    values = {"intensity": cal.intensity, "packaged n": cal.near_range_reflectivity,
              "packaged e": cal.reflectivity, "firmware": ply.extra["reflectivity"].astype(np.float64)}
    names = {3: "grass", 19: "bush", 4: "tree", 23: "concrete", 17: "person", 18: "fence", 31: "puddle", 33: "mud"}
    print(f"  profile {cal.profile.name}: incidence exponent {cal.profile.incidence_exponent:g}, eta k="
          f"{cal.profile.near_range.k} d={cal.profile.near_range.d}, fitted: {cal.profile.calibration_fitted}")
    print(f"  {'class':<9}{'points':>7}" + "".join(f"{k:>19}" for k in values) + "   n / i   firmware / i")
    for cid, name in names.items():
        m = (labels == cid) & cal.valid
        if m.sum() < 20:
            continue
        cvs = {k: coefficient_of_variation(v[m]) for k, v in values.items()}
        cells = "".join(f"{cvs[k]:>10.3f} ({robust_cv(v[m]):.3f})" for k, v in values.items())
        print(f"  {name:<9}{int(m.sum()):>7}{cells}   {cvs['packaged n'] / cvs['intensity']:>5.2f}"
              f"   {cvs['firmware'] / cvs['intensity']:>5.2f}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--part", nargs="+", choices=("a", "b", "c"), default=["a", "b", "c"])
    p.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "cross-sensor-bench"))
    p.add_argument("--width", type=int, default=8)
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    for part in ("c", "b", "a"):  # the quick real-data parts first
        if part in args.part:
            {"a": part_a, "b": part_b, "c": part_c}[part](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
