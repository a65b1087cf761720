"""Which scan chooses defaults and which only reports them: the one list every bench reads.

A *fit* scan was used to choose something (a threshold, a weight, a feature, a tolerance); its
numbers are in-sample and every bench prints them as ``fit``. A *report* scan was never used to
choose anything shipped; only its numbers say how the tool does on data nobody tuned on.
``CHOSEN_ON`` names, for each fitted default, the scans that chose it (all of them fit scans:
``tests/test_bench_splits.py`` checks, and checks that ``bench/RESULTS.md`` never calls a fit
scan's number held out).

The demo scans are generated (``annotator demo-data``): seed 0 frames for fitting, seed 3 (a
different scene and path) for reporting.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Role = Literal["fit", "report"]


@dataclass(frozen=True)
class BenchSplit:
    """One scan's role and what it is."""

    role: Role
    what: str


SPLITS: dict[str, BenchSplit] = {
    "rellis/000104": BenchSplit("fit", "RELLIS-3D 00000 frame 104, Ouster OS1-64, off-road, full labels"),
    "demo/000000": BenchSplit("fit", "synthetic off-road demo, seed 0, frame 0 (RELLIS classes)"),
    "demo/000001": BenchSplit("fit", "synthetic off-road demo, seed 0, frame 1"),
    "demo-urban/000000": BenchSplit("fit", "synthetic street (`demo-data --scene urban`), seed 0, frame 0, x,y,z only (SemanticKITTI classes)"),
    "demo-urban/000001": BenchSplit("fit", "synthetic street, seed 0, frame 1, x,y,z only"),
    "semantickitti/000750": BenchSplit("report", "SemanticKITTI 08 frame 750 (Open3D-ML's cut), HDL-64E, x,y,z only, city"),
    "kitti/004139": BenchSplit("report", "KITTI object 004139, HDL-64E, boxes only (22 objects; the rest unlabelled)"),
    "kitti-instances/004139": BenchSplit("report", "KITTI 004139, each box its own object"),
    "demo-seq3": BenchSplit("report", "synthetic off-road demo, seed 3: another scene and path (sequences)"),
    # the demo's scene rendered by sensors we ship no profile for (bench/unknown_sensors.py), as PCDs without rings
    "demo-vlp16/000000": BenchSplit("fit", "synthetic off-road demo, seed 0, frame 0, a VLP-16-like sensor (16 beams, 2 deg apart)"),
    "demo-pandar64/000000": BenchSplit("fit", "the same, a Pandar64-like sensor (64 beams, 48 of them 0.17 deg apart)"),
    "demo-os0-128/000000": BenchSplit("fit", "the same, an OS0-128-like sensor (128 beams over 90 deg)"),
    "demo-avia/000000": BenchSplit("fit", "the same, a Livox Avia-like sensor without beams (70 x 77 deg ahead)"),
    "demo-mid360/000000": BenchSplit("fit", "the same, a Livox Mid-360-like sensor without beams (360 x 59 deg)"),
    "demo-seq3-avia/000000": BenchSplit("report", "the seed 3 scene (another), frame 0, the Avia-like sensor"),
    "demo-seq3-mid360/000000": BenchSplit("report", "the seed 3 scene, frame 0, the Mid-360-like sensor"),
}

# The demo seeds whose frames (0-9 each) train the pre-label model of ``bench/effort.py --sequence --model``:
# every generated scene but seed 3's, the sequence it is measured on.
PRELABEL_SEEDS: tuple[int, ...] = (0, 1, 2, 4, 5, 6, 7, 8)
SPLITS["demo-seed9"] = BenchSplit("fit", "synthetic off-road demo, seed 9, frames 0-19: chose that batch auto-labelling "
                                         "with a model carries only person labels between frames")
SPLITS["demo-train"] = BenchSplit("fit", "synthetic off-road demo, seeds 0-2 and 4-8, frames 0-9 each: the frames "
                                         "the sequence's pre-label model trains on")

# Every fitted default and the scans that chose it (bench that re-measures it in brackets).
CHOSEN_ON: dict[str, tuple[str, ...]] = {
    # SegmenterConfig window geometry (bench/clicks.py --window --view-height)
    "segmenter.window": ("demo/000000", "demo/000001", "rellis/000104"),
    # the rellis ontology's class shares, the app's key-table order before a dataset's labels are counted
    "ontology.rellis.content": ("rellis/000104",),
    # candidates: grow tolerances, click territory, snap share, depth-segment angle (bench/clicks.py, bench/regions.py)
    "segmenter.candidates": ("rellis/000104",),
    # a first click's masks continued into the next windows: how many, the agreement, the bound (bench/clicks.py)
    "segmenter.continue": ("rellis/000104", "demo/000000", "demo/000001"),
    # the ranking rules' weights (bench/fit_ranker.py)
    "ranking.weights": ("rellis/000104", "demo/000000", "demo/000001"),
    # the second image of range-only presets (bench/clicks.py --presets rrr --set second_image=): first
    # chosen on SemanticKITTI 000750; re-checked on RELLIS-3D 000104 rrr, where it also gains, so it stays
    "segmenter.second_image": ("rellis/000104",),
    # zero-shot proposal thresholds (bench/proposals.py)
    "proposals": ("rellis/000104",),
    # the stuff partition and the suggestion model (bench/effort.py, bench/suggest.py)
    "stuff": ("rellis/000104", "demo/000000", "demo/000001"),
    # (its features re-checked on the street frames too: the column features were not kept)
    "suggest": ("rellis/000104", "demo/000000", "demo/000001", "demo-urban/000000", "demo-urban/000001"),
    # the effort bench's ours labeller: when it draws a SAM box first (FIX_RIGHT, BOX_FILL in bench/effort.py,
    # and HOPELESS_GAIN: after a first click far off, no refining clicks)
    "effort.box_rule": ("rellis/000104", "demo/000000", "demo/000001"),
    # ... and when it moves on from a region instead of drawing a polygon round it (``Labeller.move_on``)
    "effort.move_on": ("rellis/000104", "demo/000000", "demo/000001"),
    # stray labels at class edges (StrayConfig in annotator/strays.py: the 0.4 m band, 2 m reach, 64 neighbours,
    # 5 points; their states after 30 and 60 of the ours labeller's actions) and when the ours labeller
    # looks at them (MIN_STRAYS in bench/effort.py)
    "strays": ("rellis/000104", "demo/000000", "demo/000001", "demo-urban/000000", "demo-urban/000001"),
    # a point file's sensor: the beam fit that keeps a profile and the near-range cut of the beams read off a scan
    # (FIT_SHARE, MIN_RANGE_M in annotator/core/beams.py; bench/unknown_sensors.py)
    "sensor.inference": ("rellis/000104", "demo-vlp16/000000", "demo-pandar64/000000", "demo-os0-128/000000"),
    # the grid of a scan without beams: its points a pixel (POINTS_PER_PIXEL in annotator/core/beams.py,
    # 1-4 tried; bench/unknown_sensors.py --only demo-avia, --only demo-mid360)
    "sensor.uniform_grid": ("demo-avia/000000", "demo-mid360/000000"),
    # propagation gates (bench/autolabel.py runs on demo seed 3 only to report)
    "propagation": ("demo/000000",),
    # batch auto-labelling with a model carries only person labels between frames, and makes a keyframe's
    # pre-labels on each frame between (annotator/batch/_labeler.py, ``Labeler._keyframe_points``; scratch runs
    # of the model modes of bench/autolabel.py on seed 9, 20 frames, without and with proposals)
    "batch.model_not_carried": ("demo-seed9",),
}


def role(name: str) -> Role:
    """``"fit"`` or ``"report"`` for a bench scan name (``group/frame``; a group listed alone, such
    as a generated sequence, covers its frames); unknown scans are refused."""
    try:
        return SPLITS[name].role if name in SPLITS else SPLITS[name.split("/")[0]].role
    except KeyError:
        raise KeyError(f"{name!r} is not in bench/splits.py: add it there (fit or report) before benchmarking it") from None


def fit_scans() -> list[str]:
    return [name for name, split in SPLITS.items() if split.role == "fit"]


def report_scans() -> list[str]:
    return [name for name, split in SPLITS.items() if split.role == "report"]
