"""Calibrated reflectivity of one scan: rho ~ I * R^2 / (cos(alpha)^gamma * eta(R)).

``calibrate`` gives, per point and in the scan's original order, the three values of the
paper's input configurations: raw intensity, reflectivity without the near-range model
(I R^2 / cos alpha) and near-range reflectivity (also divided by eta(R)), plus the geometry
they came from. gamma is the profile's ``incidence_exponent``: 1 (Lambertian, the paper's
model) unless ``calibrate fit`` measured the sensor's surfaces to scatter more evenly. Values
are scaled by the sensor profile's robust percentile (never by a per-scan maximum), so they
land in a stable range from scan to scan.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Sequence

import numpy as np
import numpy.typing as npt

from annotator.core.errors import AnnotatorError, file_error
from annotator.core import Scan
from annotator.core.projection import RangeProjection
from annotator.core.sensors import NearRangeModel, SensorProfile

from ._normals import NormalMethod, chunks, normal_planes, parallel, workspace

# Columns of ``Calibration.to_records`` (and of the ``.npy`` that ``calibrate apply`` writes).
RECORD_FIELDS = ("range", "nx", "ny", "nz", "cos_incidence", "intensity", "reflectivity",
                 "near_range_reflectivity", "valid", "normal_ok")


@dataclass(frozen=True)
class Calibration:
    """Per-point calibration of one scan, (N,) float32 in the scan's original order.

    Invalid points (no-returns, closer than ``min_range``) hold 0 everywhere.

    Attributes:
        range: metres from the sensor origin.
        normals: (N, 3) unit surface normals, sensor frame, facing the sensor.
        cos_incidence: |n . r_hat|, clamped to [min_cos, 1] for valid points.
        intensity: raw intensity in sensor units (file value * ``profile.intensity_scale``).
        reflectivity: I * R^2 / cos(alpha)^gamma * ``scale`` (configuration rxyzirn's "r";
            gamma = ``profile.incidence_exponent``, 1 by default).
        near_range_reflectivity: reflectivity / eta(R) (the paper's "n").
        valid: (N,) bool.
        normal_ok: (N,) bool, True where the normal came from neighbouring points (elsewhere
            the surface was taken to face the sensor).
        scale: factor applied to both reflectivities, 1 / ``profile.reflectivity_scale[1]``,
            or 1.0 when the profile has no scale yet (values then in raw units * m^2).
        normal_method: ``"range_image"`` or ``"knn"``.
        profile: the sensor profile used (near-range model and scale).
    """

    range: npt.NDArray[np.float32]
    normals: npt.NDArray[np.float32]
    cos_incidence: npt.NDArray[np.float32]
    intensity: npt.NDArray[np.float32]
    reflectivity: npt.NDArray[np.float32]
    near_range_reflectivity: npt.NDArray[np.float32]
    valid: npt.NDArray[np.bool_]
    normal_ok: npt.NDArray[np.bool_]
    scale: float
    normal_method: str
    profile: SensorProfile

    def __len__(self) -> int:
        return len(self.range)

    @property
    def scaled(self) -> bool:
        """True when the profile's reflectivity scale was applied."""
        return self.profile.reflectivity_scale is not None

    def eta(self) -> npt.NDArray[np.float32]:
        """(N,) eta(R) of the profile's near-range model (1 without one; 0 for invalid points)."""
        return near_range_eta(self.range, self.profile.near_range) * self.valid

    def to_records(self) -> np.ndarray:
        """(N,) structured array with the fields of ``RECORD_FIELDS`` (float32; bools as uint8)."""
        rec = np.zeros(len(self), dtype=[(f, np.uint8 if f in ("valid", "normal_ok") else np.float32)
                                         for f in RECORD_FIELDS])
        rec["nx"], rec["ny"], rec["nz"] = self.normals.T
        for f in RECORD_FIELDS:
            if f not in ("nx", "ny", "nz"):
                rec[f] = getattr(self, f)
        return rec

    def xyzirn(self, points: npt.NDArray[np.float32], intensity: Optional[npt.NDArray[np.float32]] = None) -> np.ndarray:
        """(N, 6) float32 x, y, z, intensity, reflectivity, near-range reflectivity (the authors' layout).

        ``intensity`` defaults to the raw intensity; pass the file's stored value to keep it.
        """
        i = self.intensity if intensity is None else intensity
        return np.column_stack([points, i, self.reflectivity, self.near_range_reflectivity]).astype(np.float32)


def near_range_eta(range_m: npt.ArrayLike, model: Optional[NearRangeModel], *, floor: float = 1e-3,
                   out: Optional[np.ndarray] = None) -> npt.NDArray[np.float32]:
    """eta(R) = 1 - exp(-k max(R + d, 0)^2) below ``model.r_n``, 1 beyond, at least ``floor``.

    Same values as ``NearRangeModel.eta``, computed in place (no ``np.where``). ``None``: all 1.
    """
    r = np.asarray(range_m, dtype=np.float32)
    out = np.empty_like(r) if out is None else out
    if model is None:
        out[...] = 1
        return out
    np.add(r, np.float32(model.d), out=out)
    np.maximum(out, 0, out=out)
    np.square(out, out=out)
    out *= np.float32(-model.k)
    np.exp(out, out=out)
    np.subtract(np.float32(1), out, out=out)
    far = r >= np.float32(model.r_n)
    out += far * (np.float32(1) - out)
    np.maximum(out, np.float32(floor), out=out)
    return out


def check_scan(scan: Scan) -> None:
    """Raise a user error for scans calibration cannot use (no intensity, no valid points)."""
    where = scan.path or "scan"
    if "no_intensity" in scan.extra:
        raise file_error(where, "has no intensity field: calibration needs per-point intensity "
                                "(x,y,z,intensity records or a PLY/PCD intensity field)")
    if scan.num_valid == 0:
        raise file_error(where, "has no valid points (all no-returns or out of range): nothing to calibrate")


def calibrate(scan: Scan, profile: Optional[SensorProfile] = None, *, projection: Optional[RangeProjection] = None,
              normals: NormalMethod = "auto",
              smooth: tuple[int, int] = (3, 3), flat_tol: float = 0.01, min_cos: float = 0.1,
              min_range: float = 0.5, intensity: Optional[npt.NDArray[np.float32]] = None) -> Calibration:
    """Calibrate one scan into range- and angle-independent reflectivity.

    Args:
        scan: the points, intensity and validity of one sweep (``annotator.core.Scan``).
        profile: sensor profile with the near-range model and reflectivity scale; default the
            scan's own. Its ``intensity_scale`` converts stored intensity to raw units. With a
            ``cross_sensor`` map the intensity is mapped onto the target first and every value
            is on the target's scale (the result's ``profile``: this geometry, the target's constants).
        projection: the scan's grid (``annotator.core.projection.project``), whose range image
            the normals come from; computed here when None. Pass the one you already have so
            that calibration, SAM's image and the app share one grid.
        normals: ``"auto"`` (range image; open3d KNN for clouds that do not project well),
            ``"range_image"`` or ``"knn"``.
        smooth: (rows, cols) window of the range-image normal smoothing; (1, 1) for none.
        flat_tol: coplanarity tolerance under which a pixel keeps its exact planar-quadrant
            normal (see ``range_image_normals``).
        min_cos: lowest cos(alpha) used (grazing incidence is clamped there, 0.1 ~ 84 deg).
        min_range: metres; closer points are invalid (near-field returns are unreliable).
        intensity: (N,) raw intensity to use instead of the scan's (e.g. a cross-sensor mapping).

    Raises:
        AnnotatorError: the scan has no intensity or no valid point.
    """
    profile = profile or scan.sensor
    if profile.cross_sensor is not None and intensity is None:
        return _calibrate_mapped(scan, profile, projection=projection, normals=normals, smooth=smooth,
                                 flat_tol=flat_tol, min_cos=min_cos, min_range=min_range)
    if intensity is None:
        check_scan(scan)
    elif scan.num_valid == 0:
        raise file_error(scan.path or "scan", "has no valid points: nothing to calibrate")
    if not 0 < min_cos <= 1:
        raise AnnotatorError(f"min_cos must lie in (0, 1], not {min_cos}")
    ws = workspace()
    n = len(scan)
    n_planes, normal_ok, method = normal_planes(scan, profile, projection=projection, method=normals, smooth=smooth, flat_tol=flat_tol, ws=ws)
    if method == "range_image":
        pts = ws("pts", (3, n + 1))[:, :n]  # normal_planes left the (valid-masked) coordinates there
    else:
        pts = ws("cal_pts", (3, n))
        pts[...] = scan.points.T
    raw = scan.intensity if intensity is None else np.asarray(intensity, dtype=np.float32)
    if raw.shape != (n,):
        raise AnnotatorError(f"intensity must be ({n},), got {raw.shape}")
    i_scale = np.float32(profile.intensity_scale if intensity is None else 1.0)
    scale = 1.0 / profile.reflectivity_scale[1] if profile.reflectivity_scale else 1.0
    gamma = float(profile.incidence_exponent)
    f32 = np.float32
    rng, cos, inten, refl, nrefl = (np.empty(n, np.float32) for _ in range(5))
    valid = np.empty(n, np.bool_)
    normals_out = np.empty((n, 3), np.float32)
    tmp_all = ws("cal_tmp", (n,))
    scan_valid = scan.valid

    def part(a: int, b: int) -> None:
        """Every per-point value of points a..b (elementwise: the same values as one pass)."""
        x, y, z = pts[:, a:b]
        r, tmp, v, c = rng[a:b], tmp_all[a:b], valid[a:b], cos[a:b]
        np.multiply(x, x, out=r)
        r += np.multiply(y, y, out=tmp)
        r += np.multiply(z, z, out=tmp)
        np.sqrt(r, out=r)
        np.greater_equal(r, f32(min_range), out=v)
        v &= scan_valid[a:b]
        r *= v
        # cos(alpha) = |n . p| / R, clamped; invalid points end up at 0 through the valid mask.
        np.multiply(n_planes[0, a:b], x, out=c)
        c += np.multiply(n_planes[1, a:b], y, out=tmp)
        c += np.multiply(n_planes[2, a:b], z, out=tmp)
        np.abs(c, out=c)
        np.divide(c, np.maximum(r, f32(1e-6), out=tmp), out=c)
        np.clip(c, f32(min_cos), f32(1), out=c)
        c *= v
        i = np.multiply(raw[a:b], i_scale, out=inten[a:b], dtype=np.float32)
        np.maximum(i, 0, out=i)
        i *= v
        rf = np.square(r, out=refl[a:b])
        rf *= i
        if gamma != 0:  # I R^2 / cos^gamma; cos^0 = 1 costs nothing
            cos_term = np.maximum(c, f32(min_cos), out=tmp)
            if gamma != 1:
                np.power(cos_term, f32(gamma), out=cos_term)
            np.divide(rf, cos_term, out=rf)
        rf *= f32(scale)
        eta = near_range_eta(r, profile.near_range, out=tmp)
        np.divide(rf, eta, out=nrefl[a:b])
        for k in range(3):  # (N, 3) by columns: several times faster than a transposing copy
            normals_out[a:b, k] = n_planes[k, a:b]

    parallel([lambda a=a, b=b: part(a, b) for a, b in chunks(n, align=1024)])
    if not valid.any():
        raise file_error(scan.path or "scan", f"has no valid point beyond {min_range} m: nothing to calibrate")
    return Calibration(range=rng, normals=normals_out, cos_incidence=cos, intensity=inten, reflectivity=refl,
                       near_range_reflectivity=nrefl, valid=valid, normal_ok=normal_ok & valid, scale=float(scale),
                       normal_method=method, profile=profile)


def _calibrate_mapped(scan: Scan, profile: SensorProfile, **options) -> Calibration:
    """``calibrate`` through the profile's cross-sensor map: every value on the target's scale.

    The result's ``profile`` is the source geometry with the target's constants
    (``CrossSensorModel.target_profile``), so ``eta()`` and the scale are the target's.
    """
    check_scan(scan)
    cmap = profile.cross_sensor
    target = cmap.target_profile(profile)
    raw = scan.raw_intensity
    if cmap.form == "raw":
        mapped = cmap.predict(raw, scan.range) * scan.valid
        return calibrate(scan, target, intensity=mapped, **options)
    # The map gives near-range reflectivity itself; the geometry pass supplies R and cos(alpha).
    cal = calibrate(scan, target, intensity=raw, **options)
    v = cal.valid
    nrefl = cmap.predict(raw, cal.range, cal.cos_incidence) * v
    refl = nrefl * near_range_eta(cal.range, target.near_range)
    # Back through the target's model: I = rho cos^gamma / (R^2 scale); cos_incidence is already
    # clamped to [min_cos, 1] where valid (and the rest is zeroed by v).
    cos_term = np.power(cal.cos_incidence, np.float32(target.incidence_exponent))
    inten = np.divide(refl * cos_term, np.maximum(cal.range, np.float32(1e-3)) ** 2 * np.float32(cal.scale)) * v
    inten = np.minimum(inten, np.float32(target.intensity_max))
    return replace(cal, intensity=inten.astype(np.float32), reflectivity=refl.astype(np.float32),
                   near_range_reflectivity=nrefl.astype(np.float32))


def fit_reflectivity_scale(values: npt.ArrayLike, *, percentiles: Sequence[float] = (1.0, 99.0)) -> tuple[float, float]:
    """Robust (low, high) percentiles of unscaled near-range reflectivity, for ``SensorProfile.reflectivity_scale``.

    Args:
        values: reflectivity samples (raw units * m^2) pooled over many scans of one sensor.
        percentiles: which percentiles; the high one becomes 1.0 after scaling.
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v) & (v > 0)]
    if v.size < 100:
        raise AnnotatorError(f"too few reflectivity samples ({v.size}) to fit a reflectivity scale; need 100")
    lo, hi = np.percentile(v, list(percentiles))
    if not hi > 0:
        raise AnnotatorError("reflectivity scale: the high percentile is 0 (all-dark data?)")
    return float(lo), float(hi)

