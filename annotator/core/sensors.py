"""Sensor profiles: beam geometry, organised ordering and intensity scale of a LiDAR model.

Profiles are JSON files in ``web_assets/sensors/`` (one per sensor) or any user file with the
same fields. Calibration results (the near-range model, reflectivity scaling) are stored in the
profile too, so a fitted profile is a self-contained description of one sensor.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np

from web_assets import asset_path, list_assets

from .atomic import atomic_write_text
from .errors import AnnotatorError, file_error

Organization = Optional[Literal["column_major", "row_major"]]


@dataclass(frozen=True)
class NearRangeModel:
    """Near-range attenuation eta(R) = 1 - exp(-k (R + d)^2), applied below ``r_n`` metres."""

    k: float = 0.031
    d: float = -1.40
    r_n: float = 12.0

    def eta(self, range_m: np.ndarray, floor: float = 1e-3) -> np.ndarray:
        """eta(R) for ranges in metres, 1 beyond ``r_n`` and at least ``floor`` (never 0 or negative)."""
        r = np.asarray(range_m, dtype=np.float32)
        shifted = np.maximum(r + np.float32(self.d), 0.0)
        eta = 1.0 - np.exp(-np.float32(self.k) * shifted * shifted)
        eta = np.where(r >= self.r_n, 1.0, eta)
        return np.maximum(eta, floor).astype(np.float32)


@dataclass(frozen=True)
class SensorProfile:
    """Geometry and conventions of one LiDAR model.

    Attributes:
        name: short id, e.g. ``"os1-64"``.
        rows, columns: size of the range image (beams x azimuth steps).
        beam_altitudes_deg: per-ring elevation in degrees, ring 0 first (top); ``None`` means the
            rows are spread uniformly between ``fov_up_deg`` and ``fov_down_deg``.
        beam_heights_m: per-ring height of the beam's origin above the sensor frame's origin
            (metres, ring 0 first), or ``None`` for beams from the origin. With it, a point's
            ring is the beam whose line ``z = h + d tan(altitude)`` it fits best, which stays
            right at short range where offsets of a few centimetres shift the apparent
            elevation by whole rings (HDL-64E: two laser blocks 8 cm apart).
        organization: how an organised file orders its points: ``"column_major"``
            (index = column * rows + ring, RELLIS-3D Ouster), ``"row_major"``
            (index = ring * columns + column) or ``None`` for unorganised clouds.
        intensity_scale: factor from the file's stored intensity to the sensor's raw units
            (RELLIS-3D stores Ouster intensity divided by 65535).
        intensity_max: largest raw intensity the sensor reports.
        min_range, max_range: metres; returns closer than ``min_range`` are invalid.
        near_range: eta(R) model; ``None`` for sensors without near-range defocus.
        reflectivity_scale: robust (low, high) percentiles of calibrated reflectivity, fitted
            once per sensor so scaling never depends on a single scan's maximum.
        incidence_exponent: gamma of the incidence model I ~ rho cos(alpha)^gamma / R^2; 1 is
            Lambertian (the paper's model), lower values suit surfaces that scatter more evenly
            (``annotator calibrate fit`` measures it from labelled scans).
    """

    name: str
    rows: int
    columns: int
    fov_up_deg: float
    fov_down_deg: float
    beam_altitudes_deg: Optional[tuple[float, ...]] = None
    beam_heights_m: Optional[tuple[float, ...]] = None
    organization: Organization = None
    intensity_scale: float = 1.0
    intensity_max: float = 1.0
    min_range: float = 0.3
    max_range: float = 200.0
    vendor: str = ""
    description: str = ""
    near_range: Optional[NearRangeModel] = None
    reflectivity_scale: Optional[tuple[float, float]] = None
    incidence_exponent: float = 1.0
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.rows <= 0 or self.columns <= 0:
            raise AnnotatorError(f"sensor profile {self.name!r}: rows and columns must be positive")
        if self.beam_altitudes_deg is not None and len(self.beam_altitudes_deg) != self.rows:
            raise AnnotatorError(
                f"sensor profile {self.name!r}: {len(self.beam_altitudes_deg)} beam altitudes "
                f"for {self.rows} rows"
            )
        if self.beam_heights_m is not None and (self.beam_altitudes_deg is None or len(self.beam_heights_m) != self.rows):
            raise AnnotatorError(f"sensor profile {self.name!r}: beam_heights_m needs beam_altitudes_deg and "
                                 f"one height per row ({self.rows})")
        if self.fov_up_deg <= self.fov_down_deg:
            raise AnnotatorError(f"sensor profile {self.name!r}: fov_up_deg must exceed fov_down_deg")
        if not 0.0 <= self.incidence_exponent <= 2.0:
            raise AnnotatorError(f"sensor profile {self.name!r}: incidence_exponent must lie in [0, 2], "
                                 f"not {self.incidence_exponent}")

    @property
    def organized(self) -> bool:
        """True when files of this sensor store one point per beam and azimuth step."""
        return self.organization is not None

    @property
    def points_per_scan(self) -> int:
        return self.rows * self.columns

    def replace(self, **changes: Any) -> "SensorProfile":
        """A copy with some fields changed (profiles are immutable)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for key in ("beam_altitudes_deg", "beam_heights_m"):
            if getattr(self, key) is not None:
                d[key] = list(getattr(self, key))
        if self.reflectivity_scale is not None:
            d["reflectivity_scale"] = list(self.reflectivity_scale)
        return d

    def save(self, path: str | Path) -> Path:
        """Write the profile as JSON (atomically)."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "<dict>") -> "SensorProfile":
        """Build a profile from parsed JSON, with a clear error for missing or wrong fields."""
        if not isinstance(data, dict):
            raise file_error(source, "a sensor profile must be a JSON object")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise file_error(source, f"unknown sensor profile field(s): {', '.join(unknown)}")
        missing = [k for k in ("name", "rows", "columns", "fov_up_deg", "fov_down_deg") if k not in data]
        if missing:
            raise file_error(source, f"sensor profile is missing field(s): {', '.join(missing)}")
        d = dict(data)
        try:
            d["rows"] = int(d["rows"])
            d["columns"] = int(d["columns"])
            for key in ("fov_up_deg", "fov_down_deg", "intensity_scale", "intensity_max", "min_range", "max_range",
                        "incidence_exponent"):
                if key in d:
                    d[key] = float(d[key])
            for key in ("beam_altitudes_deg", "beam_heights_m"):
                if d.get(key) is not None:
                    d[key] = tuple(float(a) for a in d[key])
            if d.get("near_range") is not None:
                d["near_range"] = NearRangeModel(**{k: float(v) for k, v in d["near_range"].items()})
            if d.get("reflectivity_scale") is not None:
                lo, hi = (float(v) for v in d["reflectivity_scale"])
                d["reflectivity_scale"] = (lo, hi)
            if d.get("organization") not in (None, "column_major", "row_major"):
                raise ValueError(f"organization must be column_major, row_major or null, not {d['organization']!r}")
        except (TypeError, ValueError) as exc:
            raise file_error(source, f"bad sensor profile field: {exc}") from None
        try:
            return cls(**d)
        except AnnotatorError as exc:
            raise file_error(source, str(exc)) from None


def available_profiles() -> list[str]:
    """Names of the sensor profiles shipped with the package."""
    return list_assets("sensors")


def load_profile(name_or_path: "str | Path | SensorProfile") -> SensorProfile:
    """Load a packaged profile by name (``"os1-64"``) or a profile JSON file by path."""
    if isinstance(name_or_path, SensorProfile):
        return name_or_path
    text = str(name_or_path)
    path = Path(text)
    if text.lower() in available_profiles():
        path = asset_path("sensors", f"{text.lower()}.json")
    elif not path.suffix == ".json" or not path.exists():
        raise AnnotatorError(
            f"unknown sensor {text!r}: use one of {', '.join(available_profiles())} or a profile .json file"
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise file_error(path, f"cannot read sensor profile: {exc}") from None
    return SensorProfile.from_dict(data, source=str(path))
