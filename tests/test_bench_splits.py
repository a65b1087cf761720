"""Which scans choose defaults and which report them (``bench/splits.py``) holds everywhere it is used.

- every scan that chose a default is a fit scan;
- every table of ``bench/RESULTS.md`` with a ``split`` column gives each scan's role as the splits
  file does: a fit scan's number is never presented as held out.
"""

from __future__ import annotations

from pathlib import Path

from conftest import bench_module

REPO = Path(__file__).resolve().parents[1]


def _splits():
    return bench_module("splits")


def test_every_scan_that_chose_a_default_is_a_fit_scan():
    splits = _splits()
    for default, scans in splits.CHOSEN_ON.items():
        for name in scans:
            assert splits.role(name) == "fit", f"{name} chose {default} but is a {splits.role(name)} scan"
    assert splits.report_scans() and splits.fit_scans()


def _tables(text: str):
    """(header cells, rows of cells) of every markdown table."""
    block: list[list[str]] = []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            block.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif block:
            if len(block) > 2:
                yield block[0], block[2:]
            block = []


def test_results_never_call_a_fit_scan_held_out():
    splits = _splits()
    text = (REPO / "bench" / "RESULTS.md").read_text()
    checked = 0
    for header, rows in _tables(text):
        if "split" not in header:
            continue
        scan_col, split_col = header.index("scan"), header.index("split")
        for row in rows:
            scan, split = row[scan_col], row[split_col]
            assert split in ("fit", "report"), f"{scan}: split {split!r}"
            assert splits.role(scan) == split, f"bench/RESULTS.md calls {scan} {split}, bench/splits.py {splits.role(scan)}"
            checked += 1
    assert checked >= 5, "bench/RESULTS.md has no table with a split column"


def test_the_sequence_pre_label_model_never_trains_on_the_sequence_it_is_measured_on():
    splits = _splits()
    effort = (REPO / "bench" / "effort.py").read_text()
    assert '"--seed", "3"' in effort, "bench/effort.py --sequence no longer labels the seed 3 sequence: update this test"
    assert splits.role("demo-seq3") == "report"
    assert 3 not in splits.PRELABEL_SEEDS and splits.PRELABEL_SEEDS
    assert splits.role("demo-train") == "fit"
