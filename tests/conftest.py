"""Shared test fixtures: the real data folder beside the checkout, skipped cleanly when absent."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def shared_file(*parts: str) -> Path:
    """Path of a file in ../shared/data, or skip the test with a message when it is absent."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real test data not found: {path} (the ../shared/data folder is absent)")
    return path


@pytest.fixture
def rellis_bin() -> Path:
    return shared_file("rellis", "000104.bin")


@pytest.fixture
def rellis_ply() -> Path:
    return shared_file("rellis", "frame000104-1581624663_170.ply")


@pytest.fixture
def kitti_bin() -> Path:
    return shared_file("kitti", "004139.bin")
