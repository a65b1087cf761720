"""How far apart the packaged ontologies' class colours are, and the smallest changes that part them.

Every class colour must read apart, in CIELAB delta E (1976), from

- every other class colour of its ontology: at least ``annotator.app.colors.CLASS_DISTANCE``;
- every grey (the unlabelled points, the range image under the labels, viser's dark canvas): its
  chroma at least ``GREY_DISTANCE``, which is its delta E to the nearest grey;
- the mask preview colour: at least ``MASK_DISTANCE``.

Classes are taken most frequent first (the ontology's ``content``); a class keeps its source colour
when that colour meets the rules against the classes before it, else it takes the nearest colour
(delta E to its source colour) that does, from the RGB cube in steps of 5. The source colours stay
in the file as ``source_colors_rgb``.

Usage::

    python bench/palette.py           # the least distances of the shipped colours, and what would change
    python bench/palette.py --write   # write the changed colours into web_assets/ontologies/*.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from annotator.app import colors  # noqa: E402

ONTOLOGIES = REPO / "web_assets" / "ontologies"


def chroma(rgb) -> np.ndarray:
    lab = colors.lab(rgb)
    return np.hypot(lab[..., 1], lab[..., 2])


def least_distances(rgbs: dict[int, tuple]) -> tuple[float, tuple, float, int, float, int]:
    """(least pairwise delta E, its pair, least chroma, its class, least delta E to the mask, its class)."""
    ids = sorted(rgbs)
    lab = colors.lab(np.array([rgbs[k] for k in ids], float))
    d = np.linalg.norm(lab[:, None] - lab[None], axis=2) + np.eye(len(ids)) * 1e9
    i, j = np.unravel_index(np.argmin(d), d.shape)
    c = chroma(np.array([rgbs[k] for k in ids], float))
    m = np.linalg.norm(lab - colors.lab(colors.MASK_RGB), axis=1)
    return float(d[i, j]), (ids[i], ids[j]), float(c.min()), ids[int(np.argmin(c))], float(m.min()), ids[int(np.argmin(m))]


def parted(source: dict[int, tuple], order: list[int]) -> dict[int, tuple]:
    """The colours of ``source`` (raw id -> RGB), changed as little as the rules need (see the module)."""
    grid = np.stack(np.meshgrid(*[np.arange(0, 256, 5)] * 3, indexing="ij"), axis=-1).reshape(-1, 3).astype(float)
    grid_lab = colors.lab(grid)
    ok_alone = (np.hypot(grid_lab[:, 1], grid_lab[:, 2]) >= colors.GREY_DISTANCE) & (
        np.linalg.norm(grid_lab - colors.lab(colors.MASK_RGB), axis=1) >= colors.MASK_DISTANCE)
    out: dict[int, tuple] = {}
    for k in order:
        want = np.asarray(source[k], float)
        taken = colors.lab(np.array(list(out.values()), float)) if out else np.zeros((0, 3))

        def fits(lab_rgb: np.ndarray) -> np.ndarray:
            far = np.ones(len(lab_rgb), bool)
            if len(taken):
                far = (np.linalg.norm(lab_rgb[:, None] - taken[None], axis=2) >= colors.CLASS_DISTANCE).all(axis=1)
            return far

        own = colors.lab(want[None])
        if (chroma(want[None]) >= colors.GREY_DISTANCE).all() and fits(own).all() and \
                np.linalg.norm(own - colors.lab(colors.MASK_RGB)) >= colors.MASK_DISTANCE:
            out[k] = tuple(int(c) for c in want)
            continue
        ok = ok_alone & fits(grid_lab)
        best = int(np.argmin(np.where(ok, np.linalg.norm(grid_lab - own, axis=1), np.inf)))
        out[k] = tuple(int(c) for c in grid[best])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="write the parted colours into the ontology files")
    args = ap.parse_args()
    for path in sorted(ONTOLOGIES.glob("*.json")):
        data = json.loads(path.read_text())
        source = {int(k): tuple(v) for k, v in data.get("source_colors_rgb", data["colors_rgb"]).items() if k != "0"}
        share = {int(k): float(v) for k, v in data.get("content", {}).items()}
        order = sorted(source, key=lambda k: (-share.get(k, 0.0), k))
        shipped = {int(k): tuple(v) for k, v in data["colors_rgb"].items() if k != "0"}
        new = parted(source, order)
        for name, rgbs in (("source", source), ("shipped", shipped), ("parted", new)):
            d, pair, c, ck, m, mk = least_distances(rgbs)
            print(f"{path.stem:15s} {name:8s}: least delta E between classes {d:5.1f} ({pair[0]} / {pair[1]}), "
                  f"least chroma {c:5.1f} ({ck}), least delta E to the mask {m:5.1f} ({mk})")
        for k in order:
            if new[k] != source[k]:
                name = data["labels"][str(k)]
                shift = float(np.linalg.norm(colors.lab(new[k]) - colors.lab(source[k])))
                print(f"    {k:4d} {name:22s} {source[k]} -> {new[k]} (delta E {shift:.1f})")
        if args.write:
            data["source_colors_rgb"] = data.get("source_colors_rgb", data["colors_rgb"])
            data["colors_rgb"] = {"0": data["colors_rgb"]["0"]} | {str(k): list(new[k]) for k in sorted(new)}
            path.write_text(json.dumps(data, indent=1) + "\n")
            print(f"    wrote {path.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
