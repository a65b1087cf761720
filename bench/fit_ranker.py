"""Fit the candidate ranking rule (``annotator.candidates.RANK_WEIGHTS``) on labelled scans.

The standard click protocol of ``bench/clicks.py`` is run on every object of the fitting scans;
at each click every candidate the segmenter proposes is recorded with its features
(``annotator.candidates.describe``) and its point IoU with the object. The rule is a linear
score fitted within prompts with a listwise loss (``fit_listwise``), so only the order among one
prompt's candidates is learned, not how hard an object is. States come from two simulated users per round (DAgger): one keeping the best candidate
(oracle) and one keeping the rule's top candidate, so the rule also learns to recover from its
own mistakes; the second round refits on the first round's rule.

Default: fitted on two sensors, RELLIS-3D 000104 (Ouster OS1-64, presets rin and rrr) and
SemanticKITTI 000750 (HDL-64E, rrr: it has no intensity), every object of >= 100 points;
``bench/clicks.py`` reports the rule on the demo and on KITTI 004139 (held out), and on the
fitting scans (in-sample).

    .venv/bin/python bench/fit_ranker.py [--only rellis,semantickitti] [--presets rin,rrr] [--rounds 2] [--min-points 100]
        [--out weights.json]   # then: bench/clicks.py --weights weights.json
    .venv/bin/python bench/fit_ranker.py --first-clicks --min-points 100   # the first-click rule alone, in seconds

``--first-clicks`` fits the first-click rule only and scores it exactly, without rollouts: a first
prompt does not depend on the rule, so IoU@1 of any rule follows from each object's recorded first
prompt. It prints IoU@1 of the shipped rule and of the refit on the fitting scans and on the held-out
ones (the demo and KITTI 004139), over the objects ``bench/clicks.py`` measures (>= 200 points, the 24
largest per scan).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("ANNOTATOR_EMBEDDING_CACHE", "")

from _protocol import farthest_from_boundary, load_scans, next_click, objects_of  # noqa: E402

from annotator.backprojection import backproject  # noqa: E402
from annotator.candidates import Click  # noqa: E402
from annotator.ranking import FEATURES, FIRST_CLICK_WEIGHTS, RANK_WEIGHTS  # noqa: E402
from annotator.segmenter import SamSegmenter, SegmenterConfig  # noqa: E402

MAX_CLICKS = 10


def candidate_points_and_ious(segmentation, bs, obj: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Each candidate of one prompt as (N,) points, and its point IoU with the object over non-void points."""
    masks = [backproject(c.mask, bs.projection, bs.prepared.ranges) for c in segmentation.candidates]
    return masks, np.array([(m & obj & bs.labelled).sum() / max(1, ((m | obj) & bs.labelled).sum()) for m in masks])


def rollout(seg: SamSegmenter, bs, preset: str, obj: np.ndarray, policy: str, groups: list, key: str = "") -> list[float]:
    """One object through the protocol; appends (features, ious, key, first click?) per click to
    ``groups``; returns the IoUs kept."""
    proj = bs.projection
    obj_pix = proj.image_of(obj, fill=False)
    lab_pix = proj.image_of(bs.labelled, fill=False)
    pos, neg, state, new, kept_ious = [farthest_from_boundary(obj_pix)], [], None, None, []
    for _ in range(MAX_CLICKS):
        s = seg.predict(bs.prepared, preset, np.array(pos).reshape(-1, 2), np.array(neg).reshape(-1, 2), new=new,
                        state=state)
        masks, ious = candidate_points_and_ious(s, bs, obj)
        groups.append((np.stack([c.features for c in s.candidates]), ious, key, state is None))
        choice = int(np.argmax(ious)) if policy == "oracle" else 0
        kept_ious.append(float(ious[choice]))
        state = s.state(choice)
        mpix = proj.image_of(masks[choice], fill=False)
        click = next_click(obj_pix, mpix, lab_pix)
        if click is None:
            break
        (pos if click[1] else neg).append(click[0])
        new = Click(int(click[0][0]), int(click[0][1]), bool(click[1]))
    return kept_ious + [kept_ious[-1]] * (MAX_CLICKS - len(kept_ious))


def top_choice_iou(groups: list, weights: dict[str, float]) -> float:
    """Mean IoU of the rule's top candidate over the recorded prompts (off-policy)."""
    w = np.array([weights.get(n, 0.0) for n in FEATURES])
    return float(np.mean([iou[int(np.argmax(f @ w))] for f, iou, *_ in groups]))


def fit_listwise(groups: list, l2: float = 0.01, temperature: float = 0.05) -> dict[str, float]:
    """Weights whose softmax over each prompt's candidates matches the softmax of their IoUs
    (``temperature``): a listwise ranking loss, so the top of the list is what is fitted, not every
    candidate's IoU. L2 on standardised features; weights given back in raw units."""
    import torch

    gs = [(f - f.mean(0), iou) for f, iou, *_ in groups if len(iou) > 1]
    scale = np.concatenate([f for f, _ in gs]).std(0) + 1e-9
    feats = [torch.tensor(f / scale) for f, _ in gs]
    targets = [torch.softmax(torch.tensor(iou) / temperature, 0) for _, iou in gs]
    w = torch.zeros(len(FEATURES), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=600, line_search_fn="strong_wolfe")

    def loss():
        opt.zero_grad()
        value = sum(-(t * torch.log_softmax(f @ w, 0)).sum() for f, t in zip(feats, targets)) / len(feats)
        value = value + l2 * (w ** 2).sum()
        value.backward()
        return value

    opt.step(loss)
    return {name: round(float(v), 4) for name, v in zip(FEATURES, w.detach().numpy() / scale)}


def fit_stages(groups: list) -> dict[str, dict[str, float]]:
    """One rule for first clicks and one for refining clicks: the refining features (the kept mask,
    the click's depth) are 0 on a first click, and refining prompts outnumber first ones 9 to 1, so
    one rule for both fitted the first click worse (RELLIS-3D + SemanticKITTI first-click top IoU
    0.418 with the rule before, 0.390 with one rule refitted on all prompts).

    Both are fitted listwise (``fit_listwise``). A ridge regression of IoU on the features,
    centred per prompt (the fit before), ranked worse: on the 65 first prompts it learned to prefer
    large masks (held-out demo vehicle 0.99 -> 0.48), and with the compactness features IoU@1 was
    RELLIS rin 0.569 / 0.592 (ridge 1 / 10) against 0.601 listwise, held-out demo rin 0.747 against
    0.759; on the refining prompts, on-policy IoU@5 RELLIS rin 0.684 and SemanticKITTI 0.524 against
    0.735 and 0.562. A first prompt does not depend on the rule, so its fit is exact off-policy."""
    return {stage: fit_listwise([g for g in groups if g[3] == (stage == "first_click")])
            for stage in ("first_click", "refining")}


def record_first_prompts(seg: SamSegmenter, bs, preset: str, objects: list) -> list:
    """(features, IoUs, object points) of each object's first prompt (the protocol's first click)."""
    out = []
    for _, obj in objects:
        click = farthest_from_boundary(bs.projection.image_of(obj, fill=False))
        s = seg.predict(bs.prepared, preset, np.array([click]), np.zeros((0, 2), np.int64))
        out.append((np.stack([c.features for c in s.candidates]), candidate_points_and_ious(s, bs, obj)[1], int(obj.sum())))
    return out


def first_clicks(args) -> None:
    """``--first-clicks``: fit the first-click rule on the fitting scans' first prompts; IoU@1 of the
    shipped rule and of the refit on every scan, held-out ones included."""
    fitting = args.only.split(",")
    seg = SamSegmenter(SegmenterConfig())
    prompts: dict[str, list] = {}
    for bs in load_scans(1):
        for preset in args.presets.split(","):
            if bs.presets is None or preset in bs.presets:
                prompts[f"{bs.name} {preset}"] = record_first_prompts(seg, bs, preset, objects_of(bs, args.min_points)[:args.max_objects])
    groups = [(f, iou, key, True) for key, rows in prompts.items() if any(part in key for part in fitting) for f, iou, _ in rows]
    if not groups:
        sys.exit(f"no first prompts on scans matching {args.only!r} (is ../shared/data there?)")
    refit = fit_listwise(groups)
    print(f"{len(groups)} first prompts fitted ({args.only}); IoU@1 over each scan's >= 200-point objects, the 24 largest:")
    print(f"{'scan':<28} {'objects':>7} {'shipped':>8} {'refit':>8} {'oracle':>8}")
    for key, rows in prompts.items():
        measured = sorted([r for r in rows if r[2] >= 200], key=lambda r: -r[2])[:24]
        if measured:
            held = "" if any(part in key for part in fitting) else " (held out)"
            print(f"{key + held:<28} {len(measured):>7} {top_choice_iou(measured, FIRST_CLICK_WEIGHTS):>8.3f} "
                  f"{top_choice_iou(measured, refit):>8.3f} {np.mean([r[1].max() for r in measured]):>8.3f}")
    if args.out:
        Path(args.out).write_text(json.dumps({"first_click": refit, "refining": dict(RANK_WEIGHTS)}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="rellis,semantickitti", help="comma list of substrings of the fitting scans' names")
    ap.add_argument("--presets", default="rin,rrr")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--max-objects", type=int, default=60)
    ap.add_argument("--save", help="also write the recorded prompts (features, IoUs) to this .npz")
    ap.add_argument("--out", help="also write the fitted weights to this .json (bench/clicks.py --weights)")
    ap.add_argument("--min-points", type=int, default=200, help="smallest object")
    ap.add_argument("--first-clicks", action="store_true", help="fit and score the first-click rule alone (exact, no rollouts)")
    args = ap.parse_args()
    if args.first_clicks:
        return first_clicks(args)
    scans = [bs for part in args.only.split(",") for bs in load_scans(0, only=part)]
    if not scans:
        sys.exit(f"no scan matches {args.only!r} (is ../shared/data there?)")
    weights = {"first_click": dict(FIRST_CLICK_WEIGHTS), "refining": dict(RANK_WEIGHTS)}
    groups: list = []
    for rnd in range(args.rounds):
        seg = SamSegmenter(SegmenterConfig(rank_weights=tuple(weights["refining"].items()),
                                           first_click_weights=tuple(weights["first_click"].items())))
        curves: dict[str, dict[str, list]] = {"oracle": {}, "rule": {}}  # policy -> run -> per-object IoUs
        for bs in scans:
            for preset in args.presets.split(","):
                if bs.presets is not None and preset not in bs.presets:
                    continue
                for k, (_, obj) in enumerate(objects_of(bs, args.min_points)[:args.max_objects]):
                    for policy, runs in curves.items():
                        runs.setdefault(f"{bs.name} {preset}", []).append(
                            rollout(seg, bs, preset, obj, policy, groups, f"{bs.name}/{k}"))
        for policy, runs in curves.items():
            every = [c for run in runs.values() for c in run]
            print(f"round {rnd} {policy:6s} mean IoU per click:", " ".join(f"{v:.3f}" for v in np.mean(every, 0)))
            for run, c in runs.items():  # the oracle per run: how far the best candidate at every click gets
                print(f"    {run:<26} {len(c):>3} objects:", " ".join(f"{v:.3f}" for v in np.mean(c, 0)))
        weights = fit_stages(groups)
        for stage, w in weights.items():
            own = [g for g in groups if g[3] == (stage == "first_click")]
            print(f"round {rnd}: {len(own)} {stage} prompts; top-choice IoU on them: fitted {top_choice_iou(own, w):.3f}, "
                  f"sam_score only {top_choice_iou(own, {'sam_score': 1.0}):.3f}, "
                  f"oracle {np.mean([g[1].max() for g in own]):.3f}")
    if args.save:
        np.savez(args.save, keys=np.array([g[2] for g in groups]), first=np.array([g[3] for g in groups]),
                 **{f"f{k}": g[0] for k, g in enumerate(groups)},
                 **{f"i{k}": g[1] for k, g in enumerate(groups)})
    if args.out:
        Path(args.out).write_text(json.dumps(weights, indent=1))
    for stage, name in (("refining", "RANK_WEIGHTS"), ("first_click", "FIRST_CLICK_WEIGHTS")):
        print(f"{name}: Mapping[str, float] = {{")
        for feature, v in weights[stage].items():
            print(f'    "{feature}": {v},')
        print("}")


if __name__ == "__main__":
    main()
