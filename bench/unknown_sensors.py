"""Scans from sensors with no packaged profile: the beams read off the scan (``annotator.core.beams``).

A file that names no sensor (PCD, PLY, .npy, a KITTI-style .bin) used to be read as an HDL-64E
(a .bin with 8-bit intensity as a VLP-32C). Now the loader keeps a packaged profile whose beams
fit the file's elevations (``annotator.core.beams.FIT_SHARE``) and otherwise reads the beams off
the scan.

1. The beams read off each scan, written as a PCD of x, y, z, intensity without a ring field (the
   harder case: the elevation histogram), against the sensor's own beams: the real scans' packaged
   profiles, and three synthetic sensors we ship no profile for (the demo's scene rendered by a
   VLP-16-like 16-beam, a Pandar64-like 64-beam with uneven spacing, an OS0-128-like 90-degree
   sensor; and two without beams, Livox Avia-like and Mid-360-like: rays strewn over their fields
   of view, ``STREWN``, in the scene of seed 0 and, to report, of seed 3). Columns: beams found /
   the sensor's, the median and largest distance from a found beam to the nearest true one, the
   true beams with no found one within 0.1 deg, the azimuth steps found / the sensor's, what the
   loader picks for the PCD, and the beam fit (``beam_fit``: the median distance from a point's
   elevation to the nearest beam, over the beam spacing) of the sensor's profile, of the inferred
   one, and of the best-fitting packaged one.
2. Whole-scan effort (``bench/effort.py``'s ``ours`` labeller, and polygons in the same run) on
   those PCDs read as before (hdl-64e), with the beams read off the scan, and (the real scans)
   with the sensor's own profile; RELLIS-3D and SemanticKITTI are read with the inferred profile
   as if we shipped none for their sensors, the sensors without beams with the uniform grid
   (``core.beams.uniform_profile``) the loader gives them.

    .venv/bin/python bench/unknown_sensors.py [--only vlp16] [--no-effort] [--budget 120]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

import effort
from _protocol import _bench_scan, _without_intensity, load_scans
from splits import role

from annotator.core.beams import beam_fit, infer_profile, uniform_profile
from annotator.core.labels import semantic_of
from annotator.core.sensors import available_profiles, load_profile
from annotator.demo import DemoConfig, DemoScene
from annotator.io import load_scan
from annotator.prepared import default_preset
from annotator.segmenter import SamSegmenter, SegmenterConfig
from annotator.session import Session

OUT = Path(tempfile.gettempdir()) / "unknown_sensors"


def _profile(name: str, altitudes, columns: int, vendor: str) -> dict:
    alts = sorted((float(a) for a in altitudes), reverse=True)
    return {"name": name, "rows": len(alts), "columns": columns, "beam_altitudes_deg": alts,
            "fov_up_deg": alts[0], "fov_down_deg": alts[-1], "vendor": vendor,
            "intensity_max": 255.0 if vendor == "velodyne" else 65535.0, "min_range": 0.5}


# Sensors we ship no profile for (their beams as their vendors publish them, roughly).
SENSORS = {
    "vlp16": _profile("vlp16-like", np.arange(-15.0, 16.0, 2.0), 1800, "velodyne"),
    "pandar64": _profile("pandar64-like", list(np.linspace(-6, 2, 48)) + [15, 11, 8, 5, 3, 2.5]
                         + list(np.linspace(-7, -25, 10)), 1800, "hesai"),
    "os0-128": _profile("os0-128-like", np.linspace(-45.0, 45.0, 128), 1024, "ouster"),
}


def _strewn(n: int, azimuth_deg: tuple[float, float], elevation_deg: tuple[float, float], seed: int) -> np.ndarray:
    """(n, 3) unit rays strewn evenly over a field of view: a non-repetitive scanner's pattern
    integrated over a frame (no beams, no scan order)."""
    rng = np.random.default_rng(seed)
    a = np.radians(rng.uniform(*azimuth_deg, n))
    lo, hi = np.sin(np.radians(elevation_deg))
    e = np.arcsin(rng.uniform(lo, hi, n))
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1)


# Sensors without beams (their fields of view and points a 0.1 s frame as their vendors publish them,
# roughly): no profile to compare beams with; the loader reads them with ``core.beams.uniform_profile``.
STREWN = {
    "avia": dict(n=48_000, azimuth_deg=(-35.2, 35.2), elevation_deg=(-38.6, 38.6), seed=0),  # Livox Avia-like
    "mid360": dict(n=40_000, azimuth_deg=(-180.0, 180.0), elevation_deg=(-7.0, 52.0), seed=1),  # Livox Mid-360-like
}


def write_pcd(path: Path, xyz: np.ndarray, intensity: np.ndarray) -> Path:
    """x, y, z, intensity as a binary PCD (no ring field), as a driver without rings writes it."""
    rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity
    header = (f"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {len(xyz)}\n"
              f"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA binary\n")
    path.write_bytes(header.encode() + rec.tobytes())
    return path


def cases(only):
    """(name, pcd path, ground truth (M,) raw ids, the sensor's own profile, ontology, scan of its own loader or None)."""
    OUT.mkdir(exist_ok=True)
    for key, spec in SENSORS.items():
        name = f"demo-{key}/000000"
        if only and only not in name:
            continue
        prof_path = OUT / f"{key}.json"
        prof_path.write_text(json.dumps(spec))
        frame = DemoScene(DemoConfig(sensor=str(prof_path), frames=1)).frame(0)
        keep = frame.range > 0
        pcd = write_pcd(OUT / f"{key}.pcd", frame.points[keep, :3], frame.raw[keep].astype(np.float32))
        yield name, pcd, semantic_of(frame.labels[keep]), load_profile(prof_path), "rellis", None
    for (key, spec), (group, seed) in itertools.product(STREWN.items(), (("demo", 0), ("demo-seq3", 3))):
        name = f"{group}-{key}/000000"  # seed 0's scene to choose on, seed 3's to report
        if only and only not in name:
            continue
        frame = DemoScene(DemoConfig(seed=seed, frames=1)).frame(0, directions=_strewn(**spec))
        keep = frame.range > 0
        pcd = write_pcd(OUT / f"{group}-{key}.pcd", frame.points[keep, :3], frame.raw[keep].astype(np.float32))
        yield name, pcd, semantic_of(frame.labels[keep]), None, "rellis", None
    for bs in load_scans(0, only=only):
        if bs.name.startswith("kitti"):
            continue
        scan = bs.scan
        v = scan.valid
        raw = scan.intensity[v] * scan.sensor.intensity_scale  # as the sensor reports it
        pcd = write_pcd(OUT / f"{bs.name.replace('/', '-')}.pcd", scan.points[v], raw)
        yield bs.name, pcd, bs.gt[v], scan.sensor, bs.ontology, bs


def beams_row(name: str, pcd: Path, truth) -> str:
    scan = load_scan(pcd, labels=False)
    if truth is None:  # no beams to find
        fit = beam_fit(scan.points, scan.valid, load_profile("hdl-64e"))
        return (f"| {name} | {role(name)} | - (no beams) | - | - | - | {scan.sensor.name} | - / - | "
                f"{fit:.3f} (hdl-64e) |")
    inferred = infer_profile(scan.points, scan.valid, intensity=scan.intensity, source=pcd)
    found = np.asarray(inferred.beam_altitudes_deg)
    true = np.asarray(truth.beam_altitudes_deg)
    err = np.abs(found[:, None] - true[None, :]).min(axis=1)
    missed = int((np.abs(true[:, None] - found[None, :]).min(axis=1) > 0.1).sum())
    fits = [beam_fit(scan.points, scan.valid, p) for p in (truth, inferred)]
    packaged = {n: beam_fit(scan.points, scan.valid, load_profile(n)) for n in available_profiles()}
    best = min(packaged, key=packaged.get)
    return (f"| {name} | {role(name)} | {len(found)} / {len(true)} | {np.median(err):.3f} / {err.max():.3f} | {missed} | "
            f"{inferred.columns} / {truth.columns} | {scan.sensor.name} | " + " / ".join(f"{f:.3f}" for f in fits)
            + f" | {packaged[best]:.3f} ({best}) |")


def effort_rows(name, pcd, gt, truth, ontology, bs, segmenter, budget) -> list[str]:
    """The ``ours`` and polygons labellers on the PCD read as an HDL-64E, with the profile read off
    it (the beams, or for a sensor without beams, ``truth`` None, the uniform grid) and, for the
    real scans, with their own profile."""
    plain = load_scan(pcd, labels=False)
    read_off, read_off_scan = (("the grid read off the scan", uniform_profile) if truth is None  # no beams: the loader's grid
                               else ("beams read off the scan", infer_profile))
    inferred = read_off_scan(plain.points, plain.valid, intensity=plain.intensity, source=pcd)
    xyz_only = bs is not None and bs.presets is not None  # SemanticKITTI: x, y, z only
    variants = {}
    for what, sensor in (("hdl-64e (before)", "hdl-64e"), (read_off, inferred)):
        scan = load_scan(pcd, sensor, labels=False)
        scan = _without_intensity(scan) if xyz_only else scan
        variants[what] = _bench_scan(name, scan, gt, ontology=ontology, presets=bs.presets if bs else None)
    if bs is not None:
        variants["the sensor's own profile"] = bs
    rows = []
    for what, b in variants.items():
        preset = default_preset(b.scan)
        for workflow in ("ours", "polygons"):
            session = Session(b.prepared, label_path=OUT / "effort.label", segmenter=segmenter, preset=preset)
            if workflow == "ours":
                effort.encoded(segmenter, b.prepared, preset)
            run = effort.Labeller(b, session, workflow, budget).label(0.95)
            h, w = b.projection.shape
            rows.append(f"| {name} | {role(name)} | {what} ({b.scan.sensor.name}, {h}x{w}) | {workflow} | "
                        f"{_actions(run.actions_to(0.8))} | {_actions(run.actions_to(0.9))} | "
                        + " / ".join(f"{run.accuracy_after(a):.3f}" for a in (10, 30, 60)) + f" | {run.miou:.3f} |")
            print(rows[-1], file=sys.stderr)
    return rows


def _actions(n) -> str:
    return "-" if n is None else str(n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="substring of the scan names to run")
    ap.add_argument("--no-effort", action="store_true", help="the beams only")
    ap.add_argument("--budget", type=int, default=120)
    args = ap.parse_args()
    all_cases = list(cases(args.only))
    print("| scan | split | beams found / the sensor's | distance to a true beam, median / max (deg) | true beams missed | "
          "azimuth steps found / the sensor's | the loader picks | beam fit: own / inferred | best packaged fit |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, pcd, gt, truth, ontology, bs in all_cases:
        print(beams_row(name, pcd, truth), flush=True)
    if args.no_effort:
        return
    segmenter = SamSegmenter(SegmenterConfig())
    print("\n| scan | split | read as | workflow | to 80 % | to 90 % | after 10 / 30 / 60 | mIoU at end |")
    print("|---|---|---|---|---|---|---|---|")
    for case in all_cases:
        for row in effort_rows(*case, segmenter, args.budget):
            print(row, flush=True)


if __name__ == "__main__":
    main()
