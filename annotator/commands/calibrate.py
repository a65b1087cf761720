"""``annotator calibrate {fit,apply,report,fit-cross}``: reflectivity calibration from the command line.

- ``fit SCANS_OR_DATASET --out PROFILE.json``: the paper's near-range model from labelled scans,
  written into a sensor profile (plus ``PROFILE.fit.json``, the fit report with the resolved
  profile).
- ``apply SCAN --profile P --out OUT.npy [--bin OUT.bin]``: per-point calibrated values.
- ``report SCANS_OR_DATASET --profile P --out report.png``: plots and the per-class table.
- ``fit-cross --source S --target T --extrinsics E --out map.json``: cross-sensor mapping, and
  ``map.profile.json``, the source profile with the map in it (every command then applies it).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Iterator, Optional, Sequence

import numpy as np

from ..core.atomic import atomic_write, atomic_write_text, check_output_path
from ..core.errors import AnnotatorError, file_error


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "calibrate", help="reflectivity calibration: fit, apply, report, cross-sensor",
        description="Turn raw intensity into range- and angle-independent reflectivity "
                    "(rho ~ I R^2 / (cos(alpha)^gamma eta(R))).")
    sub = p.add_subparsers(dest="calibrate_command", metavar="ACTION")
    sub.required = True

    f = sub.add_parser("fit", help="fit the incidence exponent and near-range model eta(R) from labelled scans",
                       description="Fit the incidence exponent gamma and eta(R) = 1 - exp(-k (R + d)^2) "
                                   "from labelled scans (one "
                                   "reflectivity centroid per class beyond R_n, near points give eta "
                                   "samples, pooled, binned by range, fitted robustly) and write it, "
                                   "with a robust reflectivity scale, into a sensor profile.")
    _inputs(f)
    f.add_argument("--out", required=True, type=Path, metavar="PROFILE.json", help="the fitted sensor profile")
    f.add_argument("--near-range", type=float, default=12.0, metavar="R_N", help="R_n in metres (default 12)")
    f.add_argument("--ignore", default="0", metavar="IDS", help="label ids left out, comma-separated (default 0)")
    f.add_argument("--bin-width", type=float, default=0.25, metavar="M", help="range bin width (default 0.25 m)")
    f.add_argument("--fixed-amplitude", action="store_true",
                   help="fit the plain eta(R) (amplitude fixed at 1) instead of A * eta(R)")
    f.add_argument("--incidence-exponent", default="fit", metavar="GAMMA|fit",
                   help="gamma of I ~ rho cos(alpha)^gamma: 'fit' measures it from the labels (default), "
                        "1 is Lambertian (the paper's model)")
    f.set_defaults(func=run_fit)

    a = sub.add_parser("apply", help="write calibrated per-point values of one scan",
                       description="Write range, normals, cos(incidence), intensity, reflectivity and "
                                   "near-range reflectivity per point (original order) as a structured "
                                   ".npy; optionally an (N, 6) float32 .bin with x,y,z,i,r,n.")
    a.add_argument("scan", type=Path, metavar="SCAN")
    a.add_argument("--profile", "--sensor", dest="profile", help="sensor profile name or .json (default: the scan's sensor)")
    a.add_argument("--out", required=True, type=Path, metavar="OUT.npy")
    a.add_argument("--bin", type=Path, metavar="OUT.bin", help="also write float32 x,y,z,intensity,reflectivity,near-range")
    a.add_argument("--normals", choices=("auto", "range_image", "knn"), default="auto")
    a.set_defaults(func=run_apply)

    r = sub.add_parser("report", help="plots and per-class statistics of a calibration",
                       description="Intensity and near-range reflectivity versus range per class, the "
                                   "eta(R) model over binned samples, per-class histograms (PNG), and a "
                                   "table of per-class CV and rank correlation with range.")
    _inputs(r)
    r.add_argument("--out", required=True, type=Path, metavar="report.png")
    r.add_argument("--classes", help="class names or ids, comma-separated (default: the 6 largest)")
    r.add_argument("--near-range", type=float, default=None, metavar="R_N", help="R_n of the binned samples (default: the profile's)")
    r.set_defaults(func=run_report)

    x = sub.add_parser("fit-cross", help="map one sensor's intensity into another's raw form",
                       description="Pair co-located points of two scans of the same instant (nearest "
                                   "neighbours after the extrinsic transform, distance-gated) and fit one "
                                   "robust range-dependent mapping from the source intensity to the "
                                   "target's raw intensity.")
    x.add_argument("--source", required=True, type=Path, help="source scan (e.g. the Velodyne .bin)")
    x.add_argument("--target", required=True, type=Path, help="target scan (e.g. the Ouster .bin)")
    x.add_argument("--extrinsics", required=True, type=Path, help="YAML with q (w,x,y,z) and t")
    x.add_argument("--key", help="entry of the extrinsics file (default: the only one)")
    x.add_argument("--direction", choices=("auto", "as-given", "inverse"), default="auto",
                   help="whether the file's transform maps source to target (auto: the smaller NN distance)")
    x.add_argument("--max-distance", type=float, default=0.1, metavar="M", help="pairing gate (default 0.1 m)")
    x.add_argument("--source-sensor", help="source profile (default: detected)")
    x.add_argument("--target-sensor", help="target scan's profile (default: detected)")
    x.add_argument("--target-profile", help="profile whose eta and scale apply after mapping (default: the target's)")
    x.add_argument("--form", choices=("raw", "near_range_reflectivity"), default="near_range_reflectivity",
                   help="what the map predicts: the target's near-range reflectivity directly (default: much "
                        "closer on the demo's held-out pairs, within 0.03 of the raw form in rank correlation on "
                        "RELLIS-3D frame 104, bench/cross_sensor.py) or its raw intensity (then calibrated with "
                        "the target's constants and the source's normals); both are measured and printed")
    x.add_argument("--out", required=True, type=Path, metavar="map.json",
                   help="the map; beside it MAP.profile.json, the source profile with the map as its cross_sensor "
                        "field (use it as --sensor / --profile anywhere)")
    x.set_defaults(func=run_fit_cross)


def _inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", type=Path, metavar="SCANS_OR_DATASET", help="scan files or dataset folders")
    p.add_argument("--profile", "--sensor", dest="profile", help="sensor profile name or .json (default: detected)")
    p.add_argument("--ontology", default="rellis", help="label names (default rellis)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="use at most N frames (evenly spread)")
    p.add_argument("--normals", choices=("auto", "range_image", "knn"), default="auto")


def _scans(inputs: Sequence[Path], sensor: Optional[str], max_frames: Optional[int]) -> Iterator:
    """Scans of files and dataset folders, loaded one at a time."""
    from ..io import load_scan, open_dataset

    jobs = []
    for path in inputs:
        if not path.exists():
            raise file_error(path, "no such file or folder")
        if path.is_dir():
            ds = open_dataset(path)
            jobs += [(ds, i) for i in range(len(ds))]
        else:
            jobs.append((path, None))
    if max_frames and len(jobs) > max_frames:
        jobs = [jobs[int(i)] for i in np.linspace(0, len(jobs) - 1, max_frames).round().astype(int)]
    for src, i in jobs:
        if i is None:
            yield load_scan(src, sensor)
        else:
            scan = src.load(i)
            if sensor is not None:
                scan = load_scan(scan.path, sensor, labels=scan.label_path or False)
            yield scan


def _first_profile(inputs: Sequence[Path], sensor: Optional[str]):
    from ..core.sensors import load_profile

    if sensor:
        return load_profile(sensor)
    return next(iter(_scans(inputs[:1], None, 1))).sensor


def _incidence_exponent(text: str) -> Optional[float]:
    """``--incidence-exponent``: None to fit, else a number in [0, 2]."""
    if str(text).strip().lower() == "fit":
        return None
    try:
        gamma = float(text)
    except ValueError:
        gamma = float("nan")
    if not 0.0 <= gamma <= 2.0:
        raise AnnotatorError(f"--incidence-exponent takes 'fit' or a number in [0, 2], not {text!r}")
    return gamma


def run_fit(args: argparse.Namespace) -> int:
    from calibration import collect_samples, fit_near_range

    from ..core.ontology import load_ontology

    onto = load_ontology(args.ontology)
    try:
        ignore = [int(v) for v in str(args.ignore).split(",") if v.strip()]
    except ValueError:
        raise AnnotatorError(f"--ignore takes comma-separated label ids, not {args.ignore!r}") from None
    if args.near_range <= 1:
        raise AnnotatorError(f"--near-range must exceed 1 m, not {args.near_range}")
    gamma = _incidence_exponent(args.incidence_exponent)
    base = _first_profile(args.inputs, args.profile)
    if base.cross_sensor is not None:
        raise AnnotatorError(f"profile {base.name!r} maps onto {base.cross_sensor.target!r} (cross_sensor): "
                             "fit the sensor's own profile, without the map")
    samples = collect_samples(_scans(args.inputs, args.profile, args.max_frames), base, ignore=ignore,
                              normals=args.normals)
    fit = fit_near_range(samples, r_n=args.near_range, bin_width=args.bin_width, names=onto.labels,
                         free_amplitude=not args.fixed_amplitude, incidence_exponent=gamma)
    profile = fit.apply_to(base, source=", ".join(str(p) for p in args.inputs))
    report = {"inputs": [str(p) for p in args.inputs], "base_profile": base.name, "ignore": ignore,
              "scans": samples.scans, "scans_without_labels": samples.scans_without_labels,
              "fit": fit.to_dict(), "profile": profile.to_dict()}
    fit_path = args.out.with_name(args.out.stem + ".fit.json")
    profile.save(args.out)
    atomic_write_text(fit_path, json.dumps(report, indent=1) + "\n")
    m = fit.model
    print(f"eta(R) = 1 - exp(-{m.k:.5f} (R {m.d:+.3f})^2) below {m.r_n:g} m  (amplitude {fit.amplitude:.3f}, "
          f"bin residual rms {fit.residual_rms:.4f}, {len(fit.bin_centers)} bins over "
          f"{fit.range_covered[0]:.1f}-{fit.range_covered[1]:.1f} m, {samples.scans} scans)")
    print(f"incidence exponent gamma = {fit.incidence.gamma:.2f} ({fit.incidence.reason})")
    print(f"reflectivity scale (p1, p99): {fit.reflectivity_scale[0]:.4g}, {fit.reflectivity_scale[1]:.4g}")
    for c in fit.classes:
        print(f"  {c.name:12s} centroid {c.centroid:11.4g}  far {c.n_far:7d}  near {c.n_near:7d}  "
              f"median residual {c.median_residual:+.3f} (|.| {c.median_abs_residual:.3f}, {c.bins} bins)")
    for note in fit.notes:
        print(f"  note: {note}")
    print(f"wrote {args.out} and {fit_path}")
    return 0


def run_apply(args: argparse.Namespace) -> int:
    from calibration import calibrate

    from ..io import load_scan
    from ..core.sensors import load_profile

    if args.out.suffix != ".npy":
        raise AnnotatorError(f"--out must end in .npy, not {args.out.name!r}")
    prof_path = args.out.with_name(args.out.stem + ".profile.json")
    for out in (args.out, args.bin, prof_path):  # refuse unusable outputs before any work
        if out is not None:
            check_output_path(out)
    profile = load_profile(args.profile) if args.profile else None
    scan = load_scan(args.scan, labels=False)
    if profile is not None and profile.organized and len(scan) != profile.points_per_scan:
        raise AnnotatorError(f"{args.scan}: has {len(scan)} points but profile {profile.name!r} is organised "
                             f"{profile.rows}x{profile.columns} ({profile.points_per_scan} points)")
    profile = profile or scan.sensor
    cal = calibrate(scan, profile, normals=args.normals)
    rec = cal.to_records()
    atomic_write(args.out, lambda fh: np.save(fh, rec, allow_pickle=False))
    written = [args.out]
    if args.bin:
        # The stored form, as in the scan's own file; with a cross-sensor map as a file of the
        # target stores the mapped intensity (what export writes too).
        cmap = profile.cross_sensor
        data = cal.xyzirn(scan.points, scan.intensity if cmap is None else cmap.stored(cal.intensity))
        atomic_write(args.bin, lambda fh: fh.write(np.ascontiguousarray(data, "<f4").tobytes()))
        written.append(args.bin)
    profile.save(prof_path)
    written.append(prof_path)
    v = cal.valid
    print(f"{int(v.sum())} of {len(cal)} points calibrated ({cal.normal_method} normals, "
          f"{'scaled' if cal.scaled else 'unscaled: the profile has no reflectivity_scale'}); "
          f"near-range reflectivity median {np.median(cal.near_range_reflectivity[v]):.4g}")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _class_ids(spec: Optional[str], onto, labels: np.ndarray) -> dict[int, str]:
    if spec:
        by_name = {v.lower(): k for k, v in onto.labels.items()}
        out = {}
        for token in (t.strip() for t in spec.split(",") if t.strip()):
            cid = int(token) if token.isdigit() else by_name.get(token.lower())
            if cid is None:
                raise AnnotatorError(f"unknown class {token!r} in --classes (ontology {onto.name})")
            out[cid] = onto.labels.get(cid, str(cid))
        return out
    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    top = ids[np.argsort(-counts)][:6]
    return {int(c): onto.labels.get(int(c), str(int(c))) for c in top}


def run_report(args: argparse.Namespace) -> int:
    from calibration import (calibrate, class_statistics, collect_samples, fit_incidence_exponent, fit_near_range,
                             format_table, plot_report)

    from ..core.ontology import load_ontology

    onto = load_ontology(args.ontology)
    base = _first_profile(args.inputs, args.profile)
    parts: dict[str, list] = {"range": [], "labels": [], "intensity": [], "reflectivity": [], "near": []}
    labelled = []
    for scan in _scans(args.inputs, args.profile, args.max_frames):
        cal = calibrate(scan, base, normals=args.normals)
        v = cal.valid
        parts["range"].append(cal.range[v])
        parts["intensity"].append(cal.intensity[v])
        parts["reflectivity"].append(cal.reflectivity[v])
        parts["near"].append(cal.near_range_reflectivity[v])
        parts["labels"].append((scan.labels[v] & 0xFFFF).astype(np.int64) if scan.labels is not None
                               else np.zeros(int(v.sum()), np.int64))
        if scan.labels is not None:
            labelled.append(scan)
    data = {k: np.concatenate(v) for k, v in parts.items()}
    classes = _class_ids(args.classes, onto, data["labels"])
    fit = incidence = None
    mapped = base.cross_sensor is not None
    if mapped:  # values are on the target's scale: its constants are the ones in use, and nothing here refits them
        print(f"note: profile {base.name!r} maps onto {base.cross_sensor.target!r}: the plots show mapped values "
              "and the target's eta(R); eta and gamma are not refitted")
        base = base.cross_sensor.target_profile(base)
    if labelled and not mapped:
        r_n = args.near_range or (base.near_range.r_n if base.near_range else 12.0)
        samples = collect_samples(labelled, base, normals=args.normals)
        fit = fit_near_range(samples, r_n=r_n, names=onto.labels, incidence_exponent=base.incidence_exponent)
        incidence = fit_incidence_exponent(samples, r_n=r_n)
    eta_curve = None
    if base.near_range is not None:
        r = np.linspace(0, 14, 300)
        eta_curve = (r, base.near_range.eta(r, floor=0.0))
    plot_report(args.out, range_m=data["range"], labels=data["labels"], intensity=data["intensity"],
                reflectivity=data["near"], classes=classes, fit=fit, eta_curve=eta_curve,
                title=f"{base.name}: {', '.join(p.name for p in args.inputs)}", incidence=incidence,
                profile_gamma=base.incidence_exponent)
    if classes and (data["labels"] > 0).any():
        stats = class_statistics({"intensity": data["intensity"], "reflectivity": data["reflectivity"],
                                  "near_range_reflectivity": data["near"]}, data["range"], data["labels"], classes)
        print(format_table(stats, ["intensity", "reflectivity", "near_range_reflectivity"]))
    if fit is not None:
        print(f"eta fitted on these scans: k={fit.model.k:.5f} d={fit.model.d:+.3f} (profile: "
              f"{'k=%.5f d=%+.3f' % (base.near_range.k, base.near_range.d) if base.near_range else 'none'})")
    if incidence is not None:
        print(f"incidence exponent on these scans: {incidence.reason} (profile: gamma {base.incidence_exponent:.2f})")
    print(f"wrote {args.out}")
    return 0


def run_fit_cross(args: argparse.Namespace) -> int:
    from calibration import (alternate_sectors, calibrate, fit_cross_sensor, held_out_agreement, pair_points,
                             read_extrinsics, spearman)

    from ..io import load_scan
    from ..core.sensors import load_profile

    if args.out.suffix != ".json":
        raise AnnotatorError(f"--out must end in .json, not {args.out.name!r}")
    prof_path = args.out.with_name(args.out.stem + ".profile.json")
    for out in (args.out, prof_path):
        check_output_path(out)
    source = load_scan(args.source, args.source_sensor)
    target = load_scan(args.target, args.target_sensor)
    target_profile = load_profile(args.target_profile) if args.target_profile else target.sensor
    if source.sensor.cross_sensor is not None or target_profile.cross_sensor is not None:
        raise AnnotatorError("fit-cross takes profiles without a cross_sensor map (the source's raw intensity "
                             "is what it maps; the target's own constants are what it maps onto)")
    extr, key = read_extrinsics(args.extrinsics, args.key)
    pairs = pair_points(source, target, extr, direction=args.direction, max_distance=args.max_distance)
    # Fit on alternate 30-degree azimuth sectors, evaluate on the others (held out).
    train = alternate_sectors(source.points[pairs.source_index])
    maps = {form: fit_cross_sensor(source, target, pairs, target_profile, train=train, form=form)
            for form in ("raw", "near_range_reflectivity")}
    cmap = maps[args.form]
    forms = held_out_agreement(source, target, pairs, list(maps.values()), target_profile, ~train)
    tcal = calibrate(target, target_profile)
    mapped = maps["raw"].apply(source)
    scal = calibrate(mapped)
    test = ~train
    si, ti = pairs.source_index[test], pairs.target_index[test]
    keep = tcal.valid[ti] & scal.valid[si]
    si, ti = si[keep], ti[keep]
    ev = {
        "held_out_pairs": int(si.size),
        "raw_form": {"before": spearman(source.raw_intensity[si], tcal.intensity[ti]),
                     "after": spearman(mapped.intensity[si], tcal.intensity[ti])},
        "near_range_reflectivity": {"before": spearman(source.raw_intensity[si], tcal.near_range_reflectivity[ti]),
                                    "after": spearman(scal.near_range_reflectivity[si], tcal.near_range_reflectivity[ti])},
        # Each form's mapped near-range reflectivity against the target's, through the source profile.
        "forms": forms,
    }
    stats = dict(cmap.stats, extrinsics=str(args.extrinsics), key=key, evaluation=ev)
    from dataclasses import replace

    cmap = replace(cmap, stats=stats)
    cmap.save(args.out)
    cmap.source_profile(source.sensor).save(prof_path)
    nn = pairs.nn_median
    print(f"direction: {pairs.direction} (median NN distance as given {nn.get('as-given', float('nan')):.3f} m, "
          f"inverse {nn.get('inverse', float('nan')):.3f} m); {pairs.source_index.size} pairs within {pairs.gate} m")
    print(f"log(I_{cmap.target_sensor}) = {cmap.intercept:.3f} + {cmap.slope:.3f} log(1 + i_{cmap.source_sensor}) + "
          f"range term ({len(cmap.knots)} knots); residual sigma {stats['residual_sigma_log']:.3f} (log)")
    print(f"held-out rank correlation with the target's raw intensity: {ev['raw_form']['before']:.3f} -> "
          f"{ev['raw_form']['after']:.3f}; with its near-range reflectivity: "
          f"{ev['near_range_reflectivity']['before']:.3f} -> {ev['near_range_reflectivity']['after']:.3f}")
    print(f"held-out rank correlation of mapped with target near-range reflectivity ({forms['pairs']} pairs): "
          f"unmapped {forms['unmapped']:.3f}, raw-form map {forms['raw']:.3f}, reflectivity-target map "
          f"{forms['near_range_reflectivity']:.3f} (saved: {args.form})")
    if not target_profile.calibration_fitted:
        print(f"note: target profile {target_profile.name!r} is an unfitted default; fit it with "
              "'annotator calibrate fit' and pass it as --target-profile")
    print(f"wrote {args.out} and {prof_path} (use it as --sensor)")
    return 0
