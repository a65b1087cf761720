"""Sensor profiles: beam geometry, organised ordering and intensity scale of a LiDAR model.

Profiles are JSON files in ``web_assets/sensors/`` (one per sensor) or any user file with the
same fields. Calibration results (the near-range model, reflectivity scaling) are stored in the
profile too, so a fitted profile is a self-contained description of one sensor.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np

from web_assets import asset_path, list_assets

from .atomic import atomic_write_text
from .errors import AnnotatorError, file_error, read_regular_text

Organization = Optional[Literal["column_major", "row_major"]]


@dataclass(frozen=True)
class NearRangeModel:
    """Near-range attenuation eta(R) = 1 - exp(-k (R + d)^2), applied below ``r_n`` metres."""

    k: float = 0.031
    d: float = -1.40
    r_n: float = 12.0

    def __post_init__(self) -> None:
        for key, low in (("k", 0.0), ("d", None), ("r_n", 0.0)):
            v = getattr(self, key)
            if not _is_number(v) or not math.isfinite(v) or (low is not None and v <= low):
                need = "a finite number" + (" above 0" if low is not None else "")
                raise AnnotatorError(f"near_range.{key} must be {need}, not {v!r}")

    def eta(self, range_m: np.ndarray, floor: float = 1e-3) -> np.ndarray:
        """eta(R) for ranges in metres, 1 beyond ``r_n`` and at least ``floor`` (never 0 or negative)."""
        r = np.asarray(range_m, dtype=np.float32)
        shifted = np.maximum(r + np.float32(self.d), 0.0)
        eta = 1.0 - np.exp(-np.float32(self.k) * shifted * shifted)
        eta = np.where(r >= self.r_n, 1.0, eta)
        return np.maximum(eta, floor).astype(np.float32)


CrossSensorForm = Literal["raw", "near_range_reflectivity"]
CROSS_SENSOR_FORMS = ("raw", "near_range_reflectivity")


@dataclass(frozen=True)
class CrossSensorModel:
    """This sensor's intensity on another sensor's scale (``annotator calibrate fit-cross``).

    log(y) = intercept + slope log(1 + i) + incidence_slope log(cos alpha) + sum_j weights[j] max(R - knots[j], 0),
    with i this sensor's raw intensity, R its range (m) and alpha its incidence angle. ``form``
    says what y is: ``"raw"``, the target's raw intensity (calibrated afterwards with the
    target's constants below), or ``"near_range_reflectivity"``, the target's near-range
    reflectivity itself (its reflectivity and intensity follow by inverting the target's model).

    Attributes:
        target: the target profile's name.
        target_*: the target's calibration constants that the mapped values are calibrated with.
        target_fitted: whether those constants came from ``calibrate fit`` (not a packaged default).
    """

    target: str
    form: CrossSensorForm
    intercept: float
    slope: float
    knots: tuple[float, ...] = ()
    weights: tuple[float, ...] = ()
    incidence_slope: float = 0.0
    target_intensity_scale: float = 1.0
    target_intensity_max: float = 1.0
    target_near_range: Optional[NearRangeModel] = None
    target_incidence_exponent: float = 1.0
    target_reflectivity_scale: Optional[tuple[float, float]] = None
    target_fitted: bool = False

    def __post_init__(self) -> None:
        try:
            _check_cross(self)
        except ValueError as exc:
            raise AnnotatorError(f"cross_sensor: {exc}") from None

    def predict(self, intensity: np.ndarray, range_m: np.ndarray,
                cos_incidence: Optional[np.ndarray] = None) -> np.ndarray:
        """(N,) float32 mapped values (``form``) of raw intensities, ranges (m) and cos(incidence) (default 1)."""
        z = self.intercept + self.slope * np.log1p(np.maximum(np.asarray(intensity, np.float64), 0.0))
        r = np.asarray(range_m, np.float64)
        for k, w in zip(self.knots, self.weights):
            z += w * np.maximum(r - k, 0.0)
        if self.incidence_slope and cos_incidence is not None:
            z += self.incidence_slope * np.log(np.clip(np.asarray(cos_incidence, np.float64), 1e-3, 1.0))
        top = self.target_intensity_max if self.form == "raw" else np.inf
        return np.clip(np.exp(np.minimum(z, 50.0)), 0.0, top).astype(np.float32)

    def stored(self, intensity: np.ndarray) -> np.ndarray:
        """(N,) float32 target raw intensities as a file of the target stores them (raw / its intensity_scale)."""
        return (np.asarray(intensity, np.float32) / np.float32(self.target_intensity_scale)).astype(np.float32)

    def target_profile(self, source: "SensorProfile") -> "SensorProfile":
        """``source``'s geometry with the target's calibration constants, for values already in target raw units."""
        return source.replace(name=f"{source.name}->{self.target}", intensity_scale=1.0,
                              intensity_max=self.target_intensity_max, near_range=self.target_near_range,
                              incidence_exponent=self.target_incidence_exponent,
                              reflectivity_scale=self.target_reflectivity_scale, cross_sensor=None)

    @classmethod
    def from_dict(cls, data: Any) -> "CrossSensorModel":
        """Build from parsed JSON; ValueError naming the first bad key."""
        if not isinstance(data, dict):
            raise ValueError(f"cross_sensor must be an object, not {data!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown cross_sensor field(s): {', '.join(unknown)}")
        missing = [k for k in ("target", "form", "intercept", "slope") if k not in data]
        if missing:
            raise ValueError(f"cross_sensor is missing field(s): {', '.join(missing)}")
        d = dict(data)
        _lists_to_tuples(d, ("knots", "weights", "target_reflectivity_scale"), prefix="cross_sensor.")
        if d.get("target_near_range") is not None:
            d["target_near_range"] = _near_range_of(d["target_near_range"], prefix="cross_sensor.target_")
        return cls(**d)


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
        cross_sensor: a map of this sensor's intensity onto another sensor's scale; calibration
            applies it, so every consumer sees the target's units (``calibrate fit-cross``).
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
    cross_sensor: Optional[CrossSensorModel] = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        try:
            _check_profile(self)
        except ValueError as exc:
            raise AnnotatorError(f"sensor profile {self.name!r}: {exc}") from None

    @property
    def organized(self) -> bool:
        """True when files of this sensor store one point per beam and azimuth step."""
        return self.organization is not None

    @property
    def inferred(self) -> bool:
        """True for a profile read off a scan (``core.beams.infer_profile``), not a sensor's own."""
        return "inferred_from" in self.extra

    @property
    def elevation_grid(self) -> bool:
        """True for the grid read off a scan without beams (``core.beams.uniform_profile``): its
        rows are bands of elevation, not rings, and its size follows that scan's points."""
        return self.inferred and self.beam_altitudes_deg is None

    @property
    def calibration_fitted(self) -> bool:
        """True when the reflectivity constants were fitted (``calibrate fit``, or a map onto a fitted target)."""
        if self.cross_sensor is not None:
            return self.cross_sensor.target_fitted
        return "calibration_fit" in self.extra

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
            for key in ("rows", "columns"):  # JSON writers may say 64.0; the range image needs an int
                if _is_number(d[key]) and math.isfinite(d[key]) and float(d[key]).is_integer():
                    d[key] = int(d[key])
            _lists_to_tuples(d, ("beam_altitudes_deg", "beam_heights_m", "reflectivity_scale"))
            if d.get("near_range") is not None:
                d["near_range"] = _near_range_of(d["near_range"])
            if d.get("cross_sensor") is not None:
                d["cross_sensor"] = CrossSensorModel.from_dict(d["cross_sensor"])
        except (TypeError, ValueError, AnnotatorError) as exc:
            raise file_error(source, f"bad sensor profile field: {exc}") from None
        try:
            return cls(**d)
        except AnnotatorError as exc:
            raise file_error(source, str(exc)) from None


# Bounds of a plausible LiDAR: larger grids would only allocate huge range images.
MAX_ROWS, MAX_COLUMNS, MAX_PIXELS = 4096, 65536, 1 << 22


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _check_profile(p: "SensorProfile") -> None:
    """Raise ValueError naming the first field of ``p`` that has the wrong type or an impossible value."""
    if not isinstance(p.name, str) or not p.name.strip():
        raise ValueError(f"name must be a non-empty string, not {p.name!r}")
    for key, top in (("rows", MAX_ROWS), ("columns", MAX_COLUMNS)):
        v = getattr(p, key)
        if not _is_number(v) or not float(v).is_integer() or not 1 <= v <= top:
            raise ValueError(f"{key} must be a whole number in 1..{top}, not {v!r}")
    if p.rows * p.columns > MAX_PIXELS:
        raise ValueError(f"rows x columns = {p.rows * p.columns:,} pixels, more than the {MAX_PIXELS:,} a range image may have")
    for key in ("fov_up_deg", "fov_down_deg"):
        _finite(key, getattr(p, key), -90.0, 90.0)
    if p.fov_up_deg <= p.fov_down_deg:
        raise ValueError("fov_up_deg must exceed fov_down_deg")
    if p.beam_altitudes_deg is not None:
        _sequence("beam_altitudes_deg", p.beam_altitudes_deg, -90.0, 90.0)
        if len(p.beam_altitudes_deg) != p.rows:
            raise ValueError(f"{len(p.beam_altitudes_deg)} beam altitudes for {p.rows} rows")
    if p.beam_heights_m is not None:
        _sequence("beam_heights_m", p.beam_heights_m, -10.0, 10.0)
        if p.beam_altitudes_deg is None or len(p.beam_heights_m) != p.rows:
            raise ValueError(f"beam_heights_m needs beam_altitudes_deg and one height per row ({p.rows})")
    if p.organization not in (None, "column_major", "row_major"):
        raise ValueError(f"organization must be column_major, row_major or null, not {p.organization!r}")
    for key in ("intensity_scale", "intensity_max"):
        _finite(key, getattr(p, key), 0.0, None, open_low=True)
    _finite("min_range", p.min_range, 0.0, None)
    _finite("max_range", p.max_range, 0.0, None, open_low=True)
    if p.max_range <= p.min_range:
        raise ValueError(f"max_range ({p.max_range}) must exceed min_range ({p.min_range})")
    if p.near_range is not None and not isinstance(p.near_range, NearRangeModel):
        raise ValueError(f"near_range must be an object with k, d and r_n, not {p.near_range!r}")
    if p.reflectivity_scale is not None:
        _scale_pair("reflectivity_scale", p.reflectivity_scale)
    _finite("incidence_exponent", p.incidence_exponent, 0.0, 2.0)
    if p.cross_sensor is not None and not isinstance(p.cross_sensor, CrossSensorModel):
        raise ValueError(f"cross_sensor must be an object (see CrossSensorModel), not {p.cross_sensor!r}")
    for key in ("vendor", "description"):
        if not isinstance(getattr(p, key), str):
            raise ValueError(f"{key} must be a string, not {getattr(p, key)!r}")
    if not isinstance(p.extra, dict):
        raise ValueError(f"extra must be an object, not {p.extra!r}")


def _check_cross(m: CrossSensorModel) -> None:
    """Raise ValueError naming the first field of ``m`` that has the wrong type or an impossible value."""
    if not isinstance(m.target, str) or not m.target.strip():
        raise ValueError(f"target must be a non-empty string, not {m.target!r}")
    if m.form not in CROSS_SENSOR_FORMS:
        raise ValueError(f"form must be {' or '.join(CROSS_SENSOR_FORMS)}, not {m.form!r}")
    for key in ("intercept", "slope", "incidence_slope"):
        _finite(key, getattr(m, key), None, None)
    _sequence("knots", m.knots, 0.0, 1000.0)
    _sequence("weights", m.weights, None, None)
    if len(m.knots) != len(m.weights):
        raise ValueError(f"{len(m.knots)} knots but {len(m.weights)} weights: want one weight per knot")
    if any(b <= a for a, b in zip(m.knots, m.knots[1:])):
        raise ValueError(f"knots must increase, not {list(m.knots)}")
    for key in ("target_intensity_scale", "target_intensity_max"):
        _finite(key, getattr(m, key), 0.0, None, open_low=True)
    if m.target_near_range is not None and not isinstance(m.target_near_range, NearRangeModel):
        raise ValueError(f"target_near_range must be an object with k, d and r_n, not {m.target_near_range!r}")
    _finite("target_incidence_exponent", m.target_incidence_exponent, 0.0, 2.0)
    if m.target_reflectivity_scale is not None:
        _scale_pair("target_reflectivity_scale", m.target_reflectivity_scale)
    if not isinstance(m.target_fitted, bool):
        raise ValueError(f"target_fitted must be true or false, not {m.target_fitted!r}")


def _lists_to_tuples(d: dict[str, Any], keys: tuple[str, ...], *, prefix: str = "") -> None:
    """Turn the JSON lists of ``d[key]`` into tuples in place; ValueError naming ``prefix`` + the key otherwise."""
    for key in keys:
        if d.get(key) is not None:
            if not isinstance(d[key], list):
                raise ValueError(f"{prefix}{key} must be a list of numbers, not {d[key]!r}")
            d[key] = tuple(d[key])


def _near_range_of(nr: Any, *, prefix: str = "") -> NearRangeModel:
    """The NearRangeModel of a parsed ``near_range`` object; ValueError naming ``prefix`` + the field."""
    if not isinstance(nr, dict) or set(nr) != {"k", "d", "r_n"}:
        raise ValueError(f"{prefix}near_range must be an object with k, d and r_n, not {nr!r}")
    try:
        return NearRangeModel(**nr)
    except AnnotatorError as exc:
        raise ValueError(f"{prefix}{exc}") from None


def _scale_pair(key: str, sc: Any) -> None:
    """Raise ValueError unless ``sc`` is two finite numbers [low, high] with low < high."""
    _sequence(key, sc, None, None)
    if len(sc) != 2 or not sc[0] < sc[1]:
        raise ValueError(f"{key} must be two numbers [low, high] with low < high, not {list(sc)}")


def _finite(key: str, v: Any, low: Optional[float], high: Optional[float], *, open_low: bool = False) -> None:
    if not _is_number(v) or not math.isfinite(v):
        raise ValueError(f"{key} must be a finite number, not {v!r}")
    if low is not None and (v < low or (open_low and v == low)):
        raise ValueError(f"{key} must be {'above' if open_low else 'at least'} {low:g}, not {v!r}")
    if high is not None and v > high:
        raise ValueError(f"{key} must lie in [{low:g}, {high:g}], not {v!r}")


def _sequence(key: str, values: Any, low: Optional[float], high: Optional[float]) -> None:
    if not isinstance(values, (tuple, list)):
        raise ValueError(f"{key} must be a list of numbers, not {values!r}")
    for i, v in enumerate(values):
        _finite(f"{key}[{i}]", v, low, high)


def unfitted_warning(profile: SensorProfile) -> Optional[str]:
    """One line for a profile whose reflectivity constants were never fitted to the sensor, else None."""
    if profile.calibration_fitted:
        return None
    if profile.cross_sensor is not None:
        what = f"maps onto {profile.cross_sensor.target!r}, whose reflectivity constants were not fitted"
    else:
        eta = "the paper's eta(R)" if profile.near_range else "no near-range model"
        what = f"is an unfitted default (incidence exponent {profile.incidence_exponent:g}, {eta})"
    return (f"sensor profile {profile.name!r} {what}: its reflectivity is approximate until fitted to "
            "this sensor; fit it with 'annotator calibrate fit LABELLED_SCANS --out PROFILE.json' and pass "
            "--sensor PROFILE.json")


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
    elif not path.suffix == ".json" or not os.path.lexists(path):
        raise AnnotatorError(
            f"unknown sensor {text!r}: use one of {', '.join(available_profiles())} or a profile .json file"
        )
    data = _read_json(path, "sensor profile")
    return SensorProfile.from_dict(data, source=str(path))


def _read_json(path: Path, what: str) -> Any:
    """Parsed JSON of a regular file; unreadable, non-JSON or absurdly nested files are one-line errors."""
    text = read_regular_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise file_error(path, f"cannot read {what}: not valid JSON ({exc})") from None
    except RecursionError:
        raise file_error(path, f"cannot read {what}: JSON nested too deeply") from None
