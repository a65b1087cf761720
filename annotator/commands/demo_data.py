"""``annotator demo-data OUT``: write a synthetic demo sequence (off-road or a street) with ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core.errors import AnnotatorError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo-data",
        help="write a synthetic LiDAR sequence (off-road or a street) with ground truth",
        description=(
            "Ray cast a seeded off-road scene with an Ouster OS1-64-like sensor and write a "
            "SemanticKITTI-layout sequence to OUT/sequences/00: velodyne/*.bin (organised, "
            "intensity raw/65535), labels/*.label (RELLIS-3D ids; SemanticKITTI ids with --scene urban), "
            "poses.txt, calib.txt, and the "
            "ground truth reflectivity/*.npy, normals/*.npy and demo_truth.json. OUT must be new, "
            "empty or a previous demo output."
        ),
    )
    p.add_argument("out", metavar="OUT", type=Path, help="output folder")
    p.add_argument("--frames", type=int, default=10, metavar="N", help="number of frames, 1 m apart (default 10)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="scene and noise seed (default 0)")
    p.add_argument("--sensor", default="os1-64", metavar="NAME",
                   help="the sensor that scans the scene (default os1-64); vlp-32c renders the same scene with "
                        "32 beams and a vendor-style 8-bit intensity (a second sensor for cross-sensor tests)")
    p.add_argument("--scene", default="offroad", metavar="NAME",
                   help="offroad (default, RELLIS-3D classes) or urban: a street with road, parking, curb, "
                        "sidewalk, terrain, buildings, cars and trees (SemanticKITTI classes)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..demo import DemoConfig, generate_demo  # open3d loads only when this command runs

    from ..core.sensors import available_profiles, load_profile

    if args.sensor.lower() not in available_profiles():  # the demo's files are read back by the packaged name
        raise AnnotatorError(f"--sensor {args.sensor}: the demo renders a packaged sensor, one of "
                             f"{', '.join(available_profiles())}")
    profile = load_profile(args.sensor)
    if profile.beam_altitudes_deg is None:
        raise AnnotatorError(f"--sensor {args.sensor}: the demo needs a profile with beam_altitudes_deg")
    summary = generate_demo(args.out, DemoConfig(frames=args.frames, seed=args.seed, sensor=profile.name,
                                                    scene=args.scene))
    print(summary.line())
    return 0
