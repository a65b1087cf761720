"""Package data: ontologies, sensor profiles and UI styles, shipped inside the wheel."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent


def asset_path(*parts: str) -> Path:
    """Return the path of a packaged asset, e.g. ``asset_path("sensors", "os1-64.json")``."""
    return ROOT.joinpath(*parts)


def list_assets(folder: str, suffix: str = ".json") -> list[str]:
    """Names (file stems) of the packaged assets in one folder, sorted."""
    return sorted(p.stem for p in (ROOT / folder).glob(f"*{suffix}"))
