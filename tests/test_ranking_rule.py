"""The shipped ranking rule is what the recorded prompts give (``bench/fit_ranker.py --fit``)."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import bench_module

REPO = Path(__file__).resolve().parents[1]


def test_the_shipped_weights_regenerate_from_the_recorded_prompts():
    fit_ranker = bench_module("fit_ranker")
    fit_both, load_prompts = fit_ranker.fit_both, fit_ranker.load_prompts
    shipped = json.loads((REPO / "web_assets" / "ranking.json").read_text())
    recorded = REPO / shipped["provenance"]["recorded"]
    prompts, scans = load_prompts(recorded)
    assert scans == shipped["provenance"]["fitted_on"] and len(prompts) == shipped["provenance"]["prompts"]
    refit = fit_both(prompts)
    for stage in ("first_click", "refining"):
        assert set(refit[stage]) == set(shipped[stage])
        for name, weight in shipped[stage].items():
            assert abs(refit[stage][name] - weight) <= 2e-4, (stage, name, refit[stage][name], weight)


def test_the_rule_was_fitted_on_fit_scans_only():
    splits = bench_module("splits")
    CHOSEN_ON, role = splits.CHOSEN_ON, splits.role
    shipped = json.loads((REPO / "web_assets" / "ranking.json").read_text())
    assert all(role(name) == "fit" for name in shipped["provenance"]["fitted_on"])
    assert set(shipped["provenance"]["fitted_on"]) == set(CHOSEN_ON["ranking.weights"])
