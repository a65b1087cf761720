"""Record prompts on the fitting scans and fit the candidate ranking rule from them.

Two steps, so the shipped rule can be regenerated from data kept in the repository:

    .venv/bin/python bench/fit_ranker.py --record bench/data/ranking_prompts.npz   # minutes: runs SAM
    .venv/bin/python bench/fit_ranker.py --fit bench/data/ranking_prompts.npz --out web_assets/ranking.json

``--record`` runs the standard click protocol (``_protocol.click_protocol``) on every object of
>= ``--min-points`` points of the scans ``bench/splits.py`` lists for ``ranking.weights``
(presets rin and rrr where the scan has intensity, else rrr). At each click every candidate is
kept with its features (``annotator.ranking.Features``) and its point IoU with the object. The
states come from ``--rounds`` rounds of two simulated users each (DAgger): one keeping the best
candidate (oracle) and one keeping the rule's top candidate, the rule of round k being the one
fitted on rounds before it (round 1 uses the shipped rule), so the rule also learns to recover
from its own picks.

``--fit`` fits one rule for first clicks and one for the clicks after (``annotator.ranking.fit_rule``,
a listwise loss within each prompt) and writes them with their provenance. It is deterministic:
``tests/test_ranking_rule.py`` checks that the shipped ``web_assets/ranking.json`` is what the
recorded prompts give. ``bench/clicks.py`` and ``bench/effort.py`` report the rule (fit scans
in-sample, the others held out).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("ANNOTATOR_EMBEDDING_CACHE", "")

from _common import REPO  # noqa: E402
from _protocol import click_protocol, load_scans, objects_of, point_iou  # noqa: E402
from splits import CHOSEN_ON  # noqa: E402

from annotator.candidates import Click  # noqa: E402
from annotator.prepared import default_preset  # noqa: E402
from annotator.ranking import FEATURES, fit_rule, shipped_rule  # noqa: E402
from annotator.segmenter import SamSegmenter, SegmenterConfig  # noqa: E402


def rollout(seg: SamSegmenter, bs, preset: str, obj: np.ndarray, policy: str, prompts: list) -> list[float]:
    """One object through the protocol; appends (features (K, F), IoUs (K,), first click?) per click."""
    state = {"seg": None}

    def step(pos, neg, new):
        segmentation = seg.predict(bs.prepared, preset, pos, neg,
                                   new=Click(*new[0], new[1]) if new is not None else None,
                                   state=state["seg"])
        masks = [backproject_mask(bs, c.mask) for c in segmentation.candidates]
        ious = np.array([point_iou(m, obj, bs.labelled) for m in masks])
        prompts.append((np.stack([c.features for c in segmentation.candidates]).astype(np.float32),
                        ious.astype(np.float32), new is None))
        choice = int(np.argmax(ious)) if policy == "oracle" else 0
        state["seg"] = segmentation.state(choice)
        return masks[choice]

    return click_protocol(bs, obj, step)


def backproject_mask(bs, mask2d: np.ndarray) -> np.ndarray:
    from annotator.backprojection import backproject

    return backproject(mask2d, bs.projection, bs.prepared.ranges)


def fit_scans() -> list[str]:
    return list(CHOSEN_ON["ranking.weights"])


def record(args) -> None:
    names = fit_scans()
    scans = [bs for bs in load_scans(2) if bs.name in names]
    if not scans:
        sys.exit(f"no fitting scan found ({', '.join(names)}): needs ../shared/data")
    prompts: list = []
    rule = shipped_rule()
    for rnd in range(1, args.rounds + 1):
        if rnd > 1:
            rule = fit_both(prompts)
        config = SegmenterConfig(rank_weights=tuple(rule["refining"].items()),
                                 first_click_weights=tuple(rule["first_click"].items()))
        seg = SamSegmenter(config)
        for bs in scans:
            presets = ["rrr"] if default_preset(bs.scan) == "rrr" else ["rin", "rrr"]
            objects = objects_of(bs, args.min_points)[: args.max_objects]
            for preset in presets:
                for policy in ("oracle", "rule"):
                    curves = [rollout(seg, bs, preset, obj, policy, prompts) for _, obj in objects]
                    mean = np.mean(curves, axis=0)
                    print(f"round {rnd} {bs.name:<16} {preset} {policy:<6} {len(objects)} objects, IoU@1/3/5 "
                          f"{mean[0]:.3f} / {mean[2]:.3f} / {mean[4]:.3f}", file=sys.stderr)
    out = Path(args.record)
    out.parent.mkdir(parents=True, exist_ok=True)
    sizes = np.array([len(p[1]) for p in prompts])
    np.savez_compressed(out, features=np.concatenate([p[0] for p in prompts]),
                        ious=np.concatenate([p[1] for p in prompts]), sizes=sizes,
                        first=np.array([p[2] for p in prompts]), names=np.array(FEATURES),
                        scans=np.array(names))
    print(f"recorded {len(prompts)} prompts ({int(sizes.sum())} candidates) from {', '.join(names)} into {out}")


def load_prompts(path: Path) -> tuple[list, list[str]]:
    data = np.load(path)
    if tuple(data["names"]) != FEATURES:
        sys.exit(f"{path}: recorded with features {tuple(data['names'])}, not annotator.ranking.FEATURES; record again")
    bounds = np.r_[0, np.cumsum(data["sizes"])]
    prompts = [(data["features"][a:b].astype(np.float64), data["ious"][a:b].astype(np.float64), bool(f))
               for a, b, f in zip(bounds[:-1], bounds[1:], data["first"])]
    return prompts, [str(s) for s in data["scans"]]


def fit_both(prompts: list) -> dict:
    """Both rules fitted on recorded prompts: ``{"first_click": ..., "refining": ...}``."""
    return {"first_click": fit_rule([(f, i) for f, i, first in prompts if first]),
            "refining": fit_rule([(f, i) for f, i, first in prompts if not first])}


def fit(args) -> None:
    path = Path(args.fit)
    prompts, scans = load_prompts(path)
    rule = fit_both(prompts)
    rule["provenance"] = {
        "fitted_on": scans, "prompts": len(prompts),
        "recorded": path.resolve().relative_to(REPO).as_posix() if path.resolve().is_relative_to(REPO) else path.name,
        "by": "bench/fit_ranker.py --record, then --fit (annotator.ranking.fit_rule)",
    }
    text = json.dumps(rule, indent=1) + "\n"
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    else:
        print(text)
    for stage in ("first_click", "refining"):
        mine = [(f, i) for f, i, first in prompts if first == (stage == "first_click")]
        top = np.mean([i[int(np.argmax(f @ [rule[stage][n] for n in FEATURES]))] for f, i in mine])
        best = np.mean([i.max() for _, i in mine])
        print(f"{stage}: {len(mine)} prompts; top-choice IoU {top:.3f} (best candidate {best:.3f})", file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--record", metavar="OUT.npz", help="run the protocol on the fitting scans and record the prompts")
    ap.add_argument("--fit", metavar="IN.npz", help="fit both rules from recorded prompts")
    ap.add_argument("--out", help="with --fit: write the rule here (web_assets/ranking.json ships it)")
    ap.add_argument("--rounds", type=int, default=2, help="with --record: DAgger rounds")
    ap.add_argument("--min-points", type=int, default=200, help="with --record: smallest object")
    ap.add_argument("--max-objects", type=int, default=12, help="with --record: the largest objects of each scan")
    args = ap.parse_args()
    if bool(args.record) == bool(args.fit):
        ap.error("give either --record OUT.npz or --fit IN.npz")
    (record if args.record else fit)(args)


if __name__ == "__main__":
    main()
