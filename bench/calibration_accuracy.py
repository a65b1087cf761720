"""Calibration accuracy: synthetic truth, real RELLIS-3D classes, cross-sensor agreement.

1. Synthetic demo sequence (``annotator demo-data``, ground truth known): ``annotator calibrate
   fit`` on its labels, then the recovered near-range reflectivity against the true one up to
   one global scale, median |rho_hat / (s rho) - 1| for R >= 2 m and R < 2 m.
2. Normals on the same frames: median angle to the true normals.
3. RELLIS-3D 000104: per class (grass, tree, bush, concrete, mud) the coefficient of variation
   and the Spearman correlation with range of raw intensity, reflectivity (no near-range),
   near-range reflectivity (profile fitted on this frame's labels) and the Ouster firmware's
   reflectivity field (PLY of the same scan).
4. Cross-sensor: ``annotator calibrate fit-cross`` Velodyne -> Ouster on frame 104, rank
   correlation on held-out co-located points before and after the mapping.

Run:
    .venv/bin/python bench/calibration_accuracy.py [--frames 10] [--seed 0] [--demo DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

import calibration as cal
from _common import SHARED, require
from annotator.cli import main as cli
from annotator.io import load_scan, open_dataset
from annotator.core.sensors import NearRangeModel, load_profile

BANDS = [(0, 2), (2, 4), (4, 8), (8, 12), (12, 20), (20, 40), (40, 120)]
RELLIS_CLASSES = {3: "grass", 4: "tree", 19: "bush", 23: "concrete", 33: "mud"}


def _run(argv: list[str]) -> None:
    print("$ annotator " + " ".join(argv))
    rc = cli(argv)
    if rc:
        sys.exit(f"command failed with exit code {rc}")


def synthetic(demo: Path | None, frames: int, seed: int, work: Path) -> None:
    print("=" * 100)
    print("1-2. synthetic demo sequence (ground truth reflectivity and normals)")
    if demo is None:
        demo = work / "demo"
        _run(["demo-data", str(demo), "--frames", str(frames), "--seed", str(seed)])
    seq = demo / "sequences" / "00"
    truth = json.loads((seq / "demo_truth.json").read_text())
    prof_path = work / "demo_profile.json"
    _run(["calibrate", "fit", str(demo), "--out", str(prof_path)])
    fitted = load_profile(prof_path)
    true_eta = NearRangeModel(**truth["near_range"])
    m = fitted.near_range
    r = np.linspace(2, 12, 101)
    print(f"fitted eta: k={m.k:.5f} d={m.d:+.4f}  (truth k={true_eta.k} d={true_eta.d}); "
          f"max |eta_fit - eta_true| over 2-12 m: {np.max(np.abs(m.eta(r) - true_eta.eta(r))):.4f}")
    ds = open_dataset(demo)
    q, qt, rr, ang, ang_r = [], [], [], [], []
    for i in range(len(ds)):
        scan = ds[i]
        rho = np.load(seq / "reflectivity" / f"{i:06d}.npy")
        n_true = np.load(seq / "normals" / f"{i:06d}.npy")
        c = cal.calibrate(scan, fitted)
        v = c.valid & (rho > 0)
        q.append(c.near_range_reflectivity[v] / rho[v])
        # the same with the true normals: what the geometry (not the fit) leaves
        cos_t = np.clip(np.abs(np.sum(n_true[v] * scan.points[v], 1)) / c.range[v], 0.1, 1)
        qt.append(c.intensity[v] * c.range[v] ** 2 / cos_t / m.eta(c.range[v]) * c.scale / rho[v])
        rr.append(c.range[v])
        ok = scan.valid
        ang.append(np.degrees(np.arccos(np.clip(np.abs(np.sum(c.normals[ok] * n_true[ok], 1)), 0, 1))))
        ang_r.append(c.range[ok])
    q, qt, rr, ang, ang_r = map(np.concatenate, (q, qt, rr, ang, ang_r))
    for name, x in (("ours", q), ("ours, true normals (diagnostic)", qt)):
        s = np.median(x[rr >= 2])
        e = np.abs(x / s - 1)
        near = rr < 2
        near_txt = f"{100 * np.median(e[near]):.2f} % ({int(near.sum())} points)" if near.any() else "no points below 2 m"
        print(f"{name:32s} median |rho_hat/(s rho) - 1|: R >= 2 m {100 * np.median(e[rr >= 2]):.3f} %  "
              f"(n={int((rr >= 2).sum())});  R < 2 m {near_txt}")
        print("   by band: " + "  ".join(f"{a}-{b} m {100 * np.median(e[(rr >= a) & (rr < b)]):.2f} %"
                                       for a, b in BANDS if ((rr >= a) & (rr < b)).any()))
    near_range_check(fitted, truth, float(np.median(q[rr >= 2])), work)
    print(f"normals: median angle error {np.median(ang):.2f} deg over {ang.size} returns "
          f"(p75 {np.percentile(ang, 75):.2f}, p90 {np.percentile(ang, 90):.2f})")
    print("   by band: " + "  ".join(f"{a}-{b} m {np.median(ang[(ang_r >= a) & (ang_r < b)]):.2f}"
                                   for a, b in BANDS if ((ang_r >= a) & (ang_r < b)).any()))


def near_range_check(fitted, truth: dict, scale: float, work: Path) -> None:
    """The demo has no return nearer than ~2.5 m, so R < 2 m is checked on a scene made for it.

    The demo's sensor (same rays, same LiDAR equation, noise and rounding as demo-data) faces
    walls 1.1-2.0 m away (one per 90-degree sector, rho 0.3-0.6, tilted 0-45 degrees); the
    profile fitted on the demo calibrates it, and the demo's global scale is reused.
    """
    from annotator.demo import ray_directions

    prof = load_profile(truth["sensor"])
    d = ray_directions(prof)
    az = np.arctan2(d[:, 1], d[:, 0])
    sector = np.floor((az + np.pi) / (np.pi / 2)).astype(int) % 4
    dist = np.array([1.1, 1.4, 1.7, 2.0])[sector]
    tilt = np.radians(np.array([0.0, 15.0, 30.0, 45.0]))[sector]
    rho = np.array([0.3, 0.4, 0.5, 0.6])[sector]
    centre = -np.pi + (sector + 0.5) * (np.pi / 2)
    # wall normal: the sector's centre direction, yawed by ``tilt``
    n = np.stack([np.cos(centre + tilt), np.sin(centre + tilt), np.zeros_like(az)], 1)
    denom = np.sum(d * n, 1)
    t = np.where(denom > 0.2, dist * np.cos(tilt) / np.maximum(denom, 1e-9), 0.0)
    t = np.where((t > 0) & (np.abs(d[:, 2] * t) < 1.0), t, 0.0)
    cos = np.abs(denom)
    eta = NearRangeModel(**truth["near_range"]).eta(t, floor=0.0)
    noise = np.random.default_rng(7).standard_normal(len(t))
    with np.errstate(divide="ignore", invalid="ignore"):
        raw = truth["intensity_constant"] * eta * rho * cos / t ** 2 * (1 + truth["noise_rel"] * noise)
    raw = np.where(t > 0, np.clip(np.rint(np.nan_to_num(raw)), 0, 65535), 0.0)
    pts = np.concatenate([d * t[:, None], (raw / 65535.0)[:, None]], 1).astype("<f4")
    path = work / "near_walls.bin"
    pts.tofile(path)
    scan = load_scan(path, truth["sensor"])
    c = cal.calibrate(scan, fitted)
    v = c.valid & (c.range < 2.05)
    e = np.abs(c.near_range_reflectivity[v] / (scale * rho[v]) - 1)
    lit = v & (raw > 0)
    print(f"near-range scene (walls 1.1-2.0 m, {int(v.sum())} returns, {int((v & (raw == 0)).sum())} of them with raw "
          f"intensity 0 where eta(R) ~ 0): median |rho_hat/(s rho) - 1| for R < 2 m {100 * np.median(e):.2f} %, "
          f"over returns with intensity > 0 {100 * np.median(np.abs(c.near_range_reflectivity[lit] / (scale * rho[lit]) - 1)):.2f} %")
    print("   by range: " + "  ".join(
        f"{a:.1f}-{b:.1f} m {100 * np.median(e[(c.range[v] >= a) & (c.range[v] < b)]):.2f} %"
        for a, b in ((1.0, 1.3), (1.3, 1.6), (1.6, 1.9), (1.9, 2.05)) if ((c.range[v] >= a) & (c.range[v] < b)).any()))


def rellis(work: Path) -> None:
    print("=" * 100)
    print("3. RELLIS-3D 000104: per-class spread and range dependence")
    bin_path = require(SHARED / "rellis" / "000104.bin")
    ply_path = require(SHARED / "rellis" / "frame000104-1581624663_170.ply")
    prof_path = work / "rellis_os1.json"
    lambert_path = work / "rellis_os1_lambert.json"
    _run(["calibrate", "fit", str(bin_path), "--out", str(prof_path)])
    _run(["calibrate", "fit", str(bin_path), "--out", str(lambert_path), "--incidence-exponent", "1"])
    scan = load_scan(bin_path)
    ply = load_scan(ply_path)
    assert np.array_equal(ply.points, scan.points), "PLY and bin must hold the same scan in the same order"
    firmware = ply.extra["reflectivity"].astype(np.float32)
    fitted = load_profile(prof_path)
    c = cal.calibrate(scan, fitted)
    c_default = cal.calibrate(scan, load_profile("os1-64"))
    c_lambert = cal.calibrate(scan, load_profile(lambert_path))
    lab = scan.labels & 0xFFFF
    print(f"fitted profile: gamma {fitted.incidence_exponent:.2f}, k {fitted.near_range.k:.5f}, d {fitted.near_range.d:+.3f}")
    values = {"raw intensity": c.intensity, "reflectivity (no eta)": c.reflectivity,
              "near-range reflectivity": c.near_range_reflectivity, "firmware reflectivity": firmware,
              "packaged os1-64 (gamma 1)": c_default.near_range_reflectivity,
              "fitted, gamma fixed 1": c_lambert.near_range_reflectivity}
    stats = cal.class_statistics(values, c.range, lab, RELLIS_CLASSES, mask=c.valid)
    names = list(values)
    print(cal.format_table(stats, names[:4]))
    print("the paper's Lambertian model (gamma = 1): packaged eta, and eta fitted on this frame")
    print(cal.format_table(stats, names[4:]))
    by = {(s.name, s.value): s for s in stats}
    print("criterion: near-range reflectivity has a lower CV than raw intensity, and |rho(R)| closer to 0")
    for name in RELLIS_CLASSES.values():
        raw, nr, fw = by[(name, "raw intensity")], by[(name, "near-range reflectivity")], by[(name, "firmware reflectivity")]
        print(f"  {name:9s} CV {nr.cv:.3f} vs {raw.cv:.3f}: {'pass' if nr.cv < raw.cv else 'FAIL'}   "
              f"robust CV {nr.robust_cv:.3f} vs {raw.robust_cv:.3f}: {'pass' if nr.robust_cv < raw.robust_cv else 'FAIL'}   "
              f"|rho| {abs(nr.spearman_range):.3f} vs {abs(raw.spearman_range):.3f}: "
              f"{'pass' if abs(nr.spearman_range) < abs(raw.spearman_range) else 'FAIL'}   "
              f"(firmware: CV {fw.cv:.3f}, rho {fw.spearman_range:+.3f})")
    # The plain CV of a range-compensated value is at the mercy of a few far mislabelled returns
    # (R^2 multiplies them); the same CV with 0.1 % trimmed from each tail shows how many.
    print("CV with 0.1 % trimmed from each tail (raw intensity trimmed alike): " + "  ".join(
        f"{n} {trimmed_cv(c.near_range_reflectivity[c.valid & (lab == k)]):.3f} vs "
        f"{trimmed_cv(c.intensity[c.valid & (lab == k)]):.3f}" for k, n in RELLIS_CLASSES.items()))
    b = c.valid & (lab == 19)
    top = np.argsort(-c.near_range_reflectivity[b])[:4]
    med = np.median(c.near_range_reflectivity[b])
    print("bush's four largest values: " + ", ".join(
        f"{c.near_range_reflectivity[b][i] / med:.0f}x the median at {c.range[b][i]:.1f} m" for i in top))


def trimmed_cv(x: np.ndarray, fraction: float = 0.001) -> float:
    """CV of ``x`` without its ``fraction`` smallest and largest values."""
    lo, hi = np.quantile(x, [fraction, 1 - fraction])
    return cal.coefficient_of_variation(x[(x >= lo) & (x <= hi)])


def cross_sensor(work: Path) -> None:
    print("=" * 100)
    print("5. cross-sensor: Velodyne VLP-32C -> Ouster OS1-64, RELLIS-3D frame 104")
    d = SHARED / "rellis"
    vel, os1, yml = (require(d / f) for f in ("vel000104.bin", "000104.bin", "vel2os1.yaml"))
    prof_path = work / "rellis_os1.json"
    out = work / "vel2os1_map.json"
    _run(["calibrate", "fit-cross", "--source", str(vel), "--target", str(os1), "--extrinsics", str(yml),
          "--target-profile", str(prof_path), "--out", str(out)])
    cmap = cal.CrossSensorMap.load(out)
    # Direction check in detail: NN distance distribution of all Velodyne points, both ways.
    vs, os_ = load_scan(vel), load_scan(os1)
    ext, _ = cal.read_extrinsics(yml)
    src = vs.points[vs.valid & (np.linalg.norm(vs.points, axis=1) >= 1.0)]
    tgt = os_.points[os_.valid]
    for name, m in (("as given (Velodyne -> Ouster)", ext), ("inverse", np.linalg.inv(ext))):
        _, dist = cal._cross_sensor.nearest(tgt, cal.transform_points(src, m))
        print(f"  NN distance, {name:30s}: p10 {np.percentile(dist, 10):.3f}  p50 {np.median(dist):.3f}  "
              f"p90 {np.percentile(dist, 90):.3f} m; within 5 cm {np.mean(dist < 0.05):.1%}, 10 cm {np.mean(dist < 0.1):.1%}")
    ev = cmap.stats["evaluation"]
    print(f"  held-out pairs: {ev['held_out_pairs']}; Spearman with Ouster raw intensity "
          f"{ev['raw_form']['before']:.3f} -> {ev['raw_form']['after']:.3f}; with Ouster near-range reflectivity "
          f"{ev['near_range_reflectivity']['before']:.3f} -> {ev['near_range_reflectivity']['after']:.3f}")
    # Against the Ouster firmware's own reflectivity field, on the same held-out pairs.
    ply = load_scan(require(d / "frame000104-1581624663_170.ply"))
    pairs = cal.pair_points(vs, os_, ext, max_distance=cmap.stats["gate_m"])
    p = vs.points[pairs.source_index]
    test = (np.floor((np.degrees(np.arctan2(p[:, 1], p[:, 0])) + 180.0) / 30.0).astype(int) % 2) == 1
    mapped = cmap.apply(vs)
    cv = cal.calibrate(mapped)
    si, ti = pairs.source_index[test], pairs.target_index[test]
    keep = cv.valid[si]
    si, ti = si[keep], ti[keep]
    fw = ply.extra["reflectivity"].astype(np.float32)
    print(f"  with the Ouster firmware reflectivity: Velodyne intensity {cal.spearman(vs.raw_intensity[si], fw[ti]):.3f}, "
          f"mapped + calibrated {cal.spearman(cv.near_range_reflectivity[si], fw[ti]):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10, help="demo frames to generate (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--demo", type=Path, help="an existing demo-data output instead of a fresh one")
    ap.add_argument("--only", choices=("synthetic", "rellis", "cross"), help="run one part")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if args.only in (None, "synthetic"):
            synthetic(args.demo, args.frames, args.seed, work)
        if args.only in (None, "rellis", "cross"):
            rellis(work)
        if args.only in (None, "cross"):
            cross_sensor(work)


if __name__ == "__main__":
    main()
