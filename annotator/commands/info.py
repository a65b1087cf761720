"""``annotator info PATH [--json]``: what a scan or a dataset holds."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ..core.errors import AnnotatorError, FileAccessError, file_error, os_problem
from ..core.scan import Scan
from ..io import FORMATS, load_scan, open_dataset
from ..core.labels import semantic_of
from ..core.ontology import load_ontology


def register(subparsers) -> None:
    p = subparsers.add_parser("info", help="describe a scan or a dataset",
                              description="Print what a scan file or a dataset folder holds.")
    p.add_argument("path", help="a scan file or a dataset folder")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--format", choices=FORMATS, help="force the scan format")
    p.add_argument("--sensor", help="sensor profile name or .json (default: detected)")
    p.add_argument("--frame", type=int, default=None,
                   help="frame to describe: of an Ouster recording or a dataset (default 0)")
    p.set_defaults(func=run)


def scan_info(scan: Scan, *, sensor_given: bool = False) -> dict:
    """JSON-ready summary of one scan (``sensor_given``: its profile came from ``--sensor``)."""
    r = scan.range[scan.valid]
    info = {
        "path": str(scan.path),
        "format": scan.format,
        "sensor": scan.sensor.name,
        "points": len(scan),
        "valid_points": scan.num_valid,
        "organized": scan.organized,
        "rows": scan.sensor.rows,
        "columns": scan.sensor.columns,
        "has_intensity": "no_intensity" not in scan.extra,
        "intensity_range": [float(scan.intensity[scan.valid].min()), float(scan.intensity[scan.valid].max())],
        "range_m": [float(r.min()), float(r.max())],
        "extra_fields": sorted(k for k, v in scan.extra.items() if len(v) == len(scan)),
        "has_labels": scan.labels is not None,
        "label_counts": {},
    }
    if scan.sensor.inferred and not sensor_given:  # no packaged profile fits: the beams (or a grid) read off the scan
        info["sensor_inferred"] = scan.sensor.description
    if scan.labels is not None:
        ids, counts = np.unique(semantic_of(scan.labels), return_counts=True)
        info["label_counts"] = {str(int(i)): int(c) for i, c in zip(ids, counts)}
        info["label_path"] = str(scan.label_path)
        info["instances"] = int(len(np.unique(scan.labels[scan.labels >> 16 > 0])))
    return info


def _print_scan(info: dict) -> None:
    org = f"organised {info['rows']}x{info['columns']}" if info["organized"] else "unorganised"
    print(f"{info['path']}")
    print(f"  format      {info['format']} (sensor {info['sensor']}, {org})")
    if "sensor_inferred" in info:
        print(f"  sensor      {info['sensor_inferred']}; no packaged profile fits (--sensor PROFILE.json sets one)")
    print(f"  points      {info['points']:,} ({info['valid_points']:,} valid)")
    print(f"  range       {info['range_m'][0]:.2f} - {info['range_m'][1]:.2f} m")
    if info["has_intensity"]:
        print(f"  intensity   {info['intensity_range'][0]:.4g} - {info['intensity_range'][1]:.4g} (as stored)")
    else:
        print("  intensity   none in the file")
    if info["extra_fields"]:
        print(f"  fields      {', '.join(info['extra_fields'])}")
    if info["has_labels"]:
        names = {}
        for onto in ("rellis", "semantic-kitti"):
            o = load_ontology(onto)
            if all(int(k) in o.labels for k in info["label_counts"]):
                names = o.labels
                break
        counts = ", ".join(f"{k} {names.get(int(k), '')}: {v:,}".replace("  ", " ") for k, v in info["label_counts"].items())
        print(f"  labels      {info['label_path']} ({info['instances']} instances)")
        print(f"              {counts}")
    else:
        print("  labels      none")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    path = Path(args.path)
    frame = 0 if args.frame is None else args.frame
    if frame < 0:
        raise AnnotatorError(f"--frame {frame}: frames are numbered from 0")
    try:
        is_file = path.is_file()
    except OSError as exc:  # a folder on the way that may not be searched
        raise FileAccessError(path, os_problem(exc, "scan"), exc.errno) from None
    if is_file and path.suffix.lower() not in (".pcap", ".osf"):
        if frame != 0:
            raise AnnotatorError(f"{path}: --frame {frame} given, but a single scan has only frame 0 "
                                 "(--frame picks a frame of a recording or a dataset)")
        scan = load_scan(path, args.sensor, format=args.format)
        info = scan_info(scan, sensor_given=args.sensor is not None)
        print(json.dumps(info, indent=1)) if args.json else _print_scan(info)
        _warn_unfitted(scan.sensor)
        return 0
    ds = open_dataset(path, args.sensor)
    if frame >= len(ds):
        raise file_error(path, f"has {len(ds)} frame(s), numbered 0..{len(ds) - 1}: there is no frame {frame}")
    labelled = sum(1 for f in ds.frames if f.label_path.exists())
    info = {
        "path": str(path),
        "layout": ds.layout,
        "frames": len(ds),
        "sequences": {s: sum(1 for f in ds.frames if f.sequence == s) for s in ds.sequences},
        "labelled_frames": labelled,
        "poses": sorted(ds.poses),
        "frame": frame,
        "scan": scan_info(scan := ds.load(frame), sensor_given=args.sensor is not None),
    }
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        print(f"{path}: {ds.layout} dataset, {len(ds)} frames in {len(ds.sequences)} sequence(s), "
              f"{labelled} labelled, poses for {len(ds.poses)} sequence(s)")
        print(f"frame {frame}:")
        _print_scan(info["scan"])
    _warn_unfitted(scan.sensor)
    return 0


def _warn_unfitted(profile) -> None:
    """The one-line warning of an unfitted profile, on stderr (stdout stays parseable with --json)."""
    from ..core.sensors import unfitted_warning

    line = unfitted_warning(profile)
    if line:
        print(f"annotator: warning: {line}", file=sys.stderr)
