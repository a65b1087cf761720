"""Cross-sensor intensity mapping: one sensor's intensity into another's raw form.

Two sensors seeing the same scene at the same instant give co-located points: after the
extrinsic transform, each source point's nearest target point (within a distance gate) is its
pair. One robust, range-dependent function, the same for every class, maps the source
intensity to the target's raw intensity:

    log(I_target) = c0 + c1 log(1 + i_source) + sum_j w_j max(R - knot_j, 0)

(R the source range, a piecewise-linear range term with knots), fitted by Huber IRLS. A
mapped source scan then goes through the *target's* profile (its near-range model, incidence
exponent and reflectivity scale), so a model trained on one sensor sees the other in familiar
units.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Sequence

import numpy as np
import numpy.typing as npt

from annotator.core.atomic import atomic_write_text
from annotator.core.errors import AnnotatorError, file_error
from annotator.core.geometry import transform_points as core_transform
from annotator.core import Scan
from annotator.core.sensors import CROSS_SENSOR_FORMS, CrossSensorForm, CrossSensorModel, SensorProfile

from ._reflectivity import check_scan

Direction = Literal["auto", "as-given", "inverse"]


def quaternion_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """(3, 3) rotation of the unit quaternion (w, x, y, z) (normalised first)."""
    q = np.array([w, x, y, z], dtype=np.float64)
    n = np.linalg.norm(q)
    if not n > 0:
        raise AnnotatorError("quaternion has zero length")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_extrinsics(path: str | Path, key: Optional[str] = None) -> tuple[np.ndarray, str]:
    """A (4, 4) transform from a YAML file of ``name: {q: {w, x, y, z}, t: {x, y, z}}`` entries.

    Args:
        path: the YAML file (RELLIS-3D ``vel2os1.yaml`` layout).
        key: which entry; default the only one.

    Returns:
        (T, key): T maps points of the entry's first frame into its second, as stored
        (p' = R p + t); whether that is source->target is checked by ``fit_cross_sensor``.
    """
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise file_error(path, f"cannot read extrinsics: {exc}") from None
    if not isinstance(data, dict) or not data:
        raise file_error(path, "expected a mapping of name: {q: {w, x, y, z}, t: {x, y, z}}")
    if key is None:
        if len(data) != 1:
            raise file_error(path, f"holds several transforms ({', '.join(map(str, data))}): pick one with --key")
        key = next(iter(data))
    if key not in data:
        raise file_error(path, f"has no transform {key!r} (found {', '.join(map(str, data))})")
    entry = data[key]
    try:
        q, t = entry["q"], entry["t"]
        rot = quaternion_matrix(float(q["w"]), float(q["x"]), float(q["y"]), float(q["z"]))
        trans = np.array([float(t["x"]), float(t["y"]), float(t["z"])])
    except (KeyError, TypeError, ValueError) as exc:
        raise file_error(path, f"transform {key!r} needs q: {{w, x, y, z}} and t: {{x, y, z}} ({exc})") from None
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = trans
    return m, str(key)


def transform_points(points: npt.NDArray[np.float32], m: np.ndarray) -> npt.NDArray[np.float32]:
    """(N, 3) float32 points mapped by the (4, 4) transform ``m`` (``annotator.core.geometry``'s, in float32)."""
    return core_transform(points, m).astype(np.float32)


def nearest(target: npt.NDArray[np.float32], query: npt.NDArray[np.float32]) -> tuple[np.ndarray, np.ndarray]:
    """Index into ``target`` (M, 3) of each ``query`` (Q, 3) point's nearest neighbour, and the distance (m)."""
    import open3d as o3d

    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(target, np.float32)))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(query, np.float32)), 1)
    return idx.numpy()[:, 0].astype(np.int64), np.sqrt(d2.numpy()[:, 0].astype(np.float64))


@dataclass(frozen=True)
class Pairs:
    """Co-located points of two scans.

    Attributes:
        source_index, target_index: (P,) int64 indices into the two scans (file order).
        distance: (P,) metres between the paired points after the transform.
        transform: (4, 4) source -> target transform used.
        direction: ``"as-given"`` or ``"inverse"`` (of the file's transform).
        nn_median: {"as-given": m, "inverse": m} median NN distance of all source points per
            direction (the smaller one is the right direction).
        gate: the distance gate in metres.
    """

    source_index: np.ndarray
    target_index: np.ndarray
    distance: np.ndarray
    transform: np.ndarray
    direction: str
    nn_median: dict[str, float]
    gate: float


def pair_points(source: Scan, target: Scan, extrinsics: np.ndarray, *, direction: Direction = "auto",
                max_distance: float = 0.1, min_range: float = 1.0) -> Pairs:
    """Pair each valid source point with its nearest valid target point after the transform.

    Args:
        extrinsics: (4, 4) transform from the extrinsics file.
        direction: ``"as-given"`` (source -> target), ``"inverse"``, or ``"auto"``: whichever
            gives the smaller median nearest-neighbour distance.
        max_distance: metres; pairs farther apart are dropped.
        min_range: metres; source points nearer than this are left out (the sensors' bodies).
    """
    src_idx = np.flatnonzero(source.valid & (np.linalg.norm(source.points, axis=1) >= min_range))
    tgt_idx = np.flatnonzero(target.valid)
    if src_idx.size == 0 or tgt_idx.size == 0:
        raise AnnotatorError("no valid points to pair (source or target scan empty)")
    tgt = target.points[tgt_idx]
    candidates = {"as-given": extrinsics, "inverse": np.linalg.inv(extrinsics)}
    results = {}
    for name, m in candidates.items():
        if direction in ("auto", name):
            results[name] = nearest(tgt, transform_points(source.points[src_idx], m))
    medians = {name: float(np.median(d)) for name, (_, d) in results.items()}
    chosen = min(medians, key=medians.get) if direction == "auto" else direction
    idx, dist = results[chosen]
    keep = dist <= max_distance
    if keep.sum() < 100:
        raise AnnotatorError(f"only {int(keep.sum())} co-located points within {max_distance} m "
                             f"(median NN distance {medians[chosen]:.3f} m): wrong extrinsics, or scans "
                             "from different instants?")
    return Pairs(source_index=src_idx[keep], target_index=tgt_idx[idx[keep]], distance=dist[keep],
                 transform=candidates[chosen], direction=chosen, nn_median=medians, gate=max_distance)


@dataclass(frozen=True)
class CrossSensorMap:
    """log(y) = c0 + c1 log(1 + i_source) [+ c2 log(cos alpha_source)] + sum_j w_j max(R - knot_j, 0).

    ``form`` says what y is: ``"raw"``, the target's raw intensity (the mapped scan is then
    calibrated with the target's constants), or ``"near_range_reflectivity"``, the target's
    near-range reflectivity itself (fitted straight onto it, with the incidence term c2).

    Attributes:
        intercept, slope: c0, c1.
        knots: (J,) metres; weights: (J,) per-knot slopes of the range term.
        source_sensor, target_sensor: profile names.
        target_profile: the target profile (dict) whose near-range model and scale apply.
        max_intensity: clip of the mapped raw intensity (the target's ``intensity_max``).
        stats: fit and pairing numbers for the report.
        form: ``"raw"`` or ``"near_range_reflectivity"``.
        incidence_slope: c2 (0 for the raw form).
    """

    intercept: float
    slope: float
    knots: tuple[float, ...]
    weights: tuple[float, ...]
    source_sensor: str
    target_sensor: str
    target_profile: dict[str, Any]
    max_intensity: float
    stats: dict[str, Any] = field(default_factory=dict)
    form: CrossSensorForm = "raw"
    incidence_slope: float = 0.0

    def to_model(self) -> CrossSensorModel:
        """The map as a sensor profile's ``cross_sensor`` field (target constants included)."""
        target = SensorProfile.from_dict(self.target_profile, source="cross-sensor map target_profile")
        return CrossSensorModel(
            target=target.name, form=self.form, intercept=self.intercept, slope=self.slope, knots=self.knots,
            weights=self.weights, incidence_slope=self.incidence_slope,
            target_intensity_scale=target.intensity_scale, target_intensity_max=self.max_intensity,
            target_near_range=target.near_range, target_incidence_exponent=target.incidence_exponent,
            target_reflectivity_scale=target.reflectivity_scale, target_fitted=target.calibration_fitted)

    def source_profile(self, source: SensorProfile) -> SensorProfile:
        """``source`` with this map as its ``cross_sensor`` field: calibration then applies it everywhere."""
        return source.replace(cross_sensor=self.to_model())

    def raw(self, intensity: npt.ArrayLike, range_m: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Mapped raw target intensity (N,) of source intensities and source ranges (m) (raw form only)."""
        if self.form != "raw":
            raise AnnotatorError(f"this cross-sensor map gives {self.form}, not raw intensity")
        return self.to_model().predict(intensity, range_m)

    def apply(self, scan: Scan) -> Scan:
        """A copy of ``scan`` with mapped intensity and a sensor profile that calibrates it like the target.

        The copy's profile keeps the source geometry (rows, beams, organisation) and takes the
        target's near-range model, incidence exponent, reflectivity scale and intensity limits;
        its intensity is stored in raw units (``intensity_scale`` 1). For the reflectivity-target
        form that intensity is the one its reflectivity implies under the target's model (what
        ``calibrate`` with ``source_profile`` gives), so calibrating the copy gives the map's values.
        """
        check_scan(scan)
        from dataclasses import replace

        from ._reflectivity import calibrate

        model = self.to_model()
        if self.form == "raw":
            rng = np.linalg.norm(scan.points, axis=1)
            mapped = model.predict(scan.raw_intensity, rng) * scan.valid
        else:
            mapped = calibrate(scan, self.source_profile(scan.sensor)).intensity
        profile = model.target_profile(scan.sensor).replace(
            extra={**scan.sensor.extra, "cross_sensor_map": {"from": self.source_sensor, "to": self.target_sensor}})
        return replace(scan, intensity=mapped.astype(np.float32), sensor=profile, extra=dict(scan.extra))

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": "log(y) = intercept + slope * log(1 + i_source) + incidence_slope * log(cos_source) "
                     "+ sum_j weights[j] * max(R - knots[j], 0); y: the target's form",
            "form": self.form, "incidence_slope": self.incidence_slope,
            "intercept": self.intercept, "slope": self.slope, "knots": list(self.knots),
            "weights": list(self.weights), "source_sensor": self.source_sensor,
            "target_sensor": self.target_sensor, "max_intensity": self.max_intensity,
            "target_profile": self.target_profile, "stats": self.stats,
        }

    def save(self, path: str | Path) -> Path:
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "CrossSensorMap":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
            return cls(intercept=float(d["intercept"]), slope=float(d["slope"]),
                       knots=tuple(float(k) for k in d["knots"]), weights=tuple(float(w) for w in d["weights"]),
                       source_sensor=str(d["source_sensor"]), target_sensor=str(d["target_sensor"]),
                       target_profile=dict(d["target_profile"]), max_intensity=float(d["max_intensity"]),
                       stats=dict(d.get("stats", {})), form=str(d.get("form", "raw")),
                       incidence_slope=float(d.get("incidence_slope", 0.0)))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise file_error(path, f"not a cross-sensor map: {exc}") from None


def _design(intensity: np.ndarray, range_m: np.ndarray, knots: Sequence[float],
            cos_incidence: Optional[np.ndarray] = None) -> np.ndarray:
    """Columns: 1, log(1 + i), [log cos], then max(R - knot, 0) per knot (``CrossSensorModel.predict``'s terms)."""
    cols = [np.ones_like(range_m), np.log1p(np.maximum(intensity, 0.0))]
    if cos_incidence is not None:
        cols.append(np.log(np.clip(cos_incidence, 1e-3, 1.0)))
    cols += [np.maximum(range_m - k, 0.0) for k in knots]
    return np.stack(cols, axis=1)


def robust_lstsq(a: np.ndarray, y: np.ndarray, *, iterations: int = 20, huber: float = 1.345) -> tuple[np.ndarray, float]:
    """Huber IRLS solution of a x ~ y; returns x and the robust residual sigma (1.4826 MAD)."""
    w = np.ones_like(y)
    x = np.zeros(a.shape[1])
    sigma = 1.0
    for _ in range(iterations):
        sw = np.sqrt(w)
        x, *_ = np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)
        res = y - a @ x
        sigma = 1.4826 * float(np.median(np.abs(res - np.median(res)))) + 1e-9
        u = np.abs(res) / (huber * sigma)
        w = np.where(u <= 1, 1.0, 1.0 / np.maximum(u, 1e-12))
    return x, sigma


def fit_cross_sensor(source: Scan, target: Scan, pairs: Pairs, target_profile: SensorProfile, *,
                     knots: Sequence[float] = (0.0, 2.0, 4.0, 6.0, 8.0, 12.0, 20.0, 40.0),
                     train: Optional[np.ndarray] = None, form: CrossSensorForm = "raw") -> CrossSensorMap:
    """Fit the mapping on paired points (only ``train`` pairs when given, a (P,) bool mask).

    ``form="raw"``: onto the target's raw intensity. ``form="near_range_reflectivity"``: onto
    the target's near-range reflectivity (calibrated with ``target_profile``), with the source's
    incidence angle as a further term. Pairs with zero on either side are left out (the log is
    undefined and they carry no gain information).
    """
    from ._reflectivity import calibrate

    check_scan(source)
    check_scan(target)
    if form not in CROSS_SENSOR_FORMS:
        raise AnnotatorError(f"cross-sensor form must be {' or '.join(CROSS_SENSOR_FORMS)}, not {form!r}")
    si, ti = pairs.source_index, pairs.target_index
    i_s = source.raw_intensity[si].astype(np.float64)
    r_s = np.linalg.norm(source.points[si], axis=1).astype(np.float64)
    cos_s = None
    if form == "raw":
        y = target.raw_intensity[ti].astype(np.float64)
        use = np.ones(si.size, bool)
    else:
        tcal = calibrate(target, target_profile.replace(cross_sensor=None))
        scal = calibrate(source, source.sensor.replace(cross_sensor=None))  # its geometry: cos(alpha)
        y = tcal.near_range_reflectivity[ti].astype(np.float64)
        cos_s = scal.cos_incidence[si].astype(np.float64)
        use = tcal.valid[ti] & scal.valid[si]
    use &= (y > 0) & (i_s > 0)
    if train is not None:
        use &= train
    if use.sum() < 50:
        raise AnnotatorError(f"only {int(use.sum())} co-located pairs with intensity on both sensors: cannot fit a mapping")
    knots = tuple(k for k in knots if k < np.percentile(r_s[use], 95))
    x, sigma = robust_lstsq(_design(i_s[use], r_s[use], knots, None if cos_s is None else cos_s[use]), np.log(y[use]))
    c2 = 0.0
    if cos_s is not None:
        c2, x = float(x[2]), np.delete(x, 2)
    stats = {"pairs": int(pairs.source_index.size), "fit_pairs": int(use.sum()), "residual_sigma_log": sigma,
             "direction": pairs.direction, "nn_median_m": pairs.nn_median, "gate_m": pairs.gate,
             "pair_distance_median_m": float(np.median(pairs.distance))}
    return CrossSensorMap(intercept=float(x[0]), slope=float(x[1]), knots=knots, weights=tuple(float(v) for v in x[2:]),
                          source_sensor=source.sensor.name, target_sensor=target_profile.name,
                          target_profile=target_profile.replace(cross_sensor=None).to_dict(),
                          max_intensity=float(target_profile.intensity_max), stats=stats, form=form,
                          incidence_slope=c2)


def alternate_sectors(points: npt.NDArray[np.float32], width_deg: float = 30.0) -> npt.NDArray[np.bool_]:
    """(N,) True for points in even ``width_deg`` azimuth sectors: a spatial train / held-out split."""
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0])) + 180.0
    return (np.floor(az / width_deg).astype(int) % 2) == 0


def held_out_agreement(source: Scan, target: Scan, pairs: Pairs, maps: Sequence[CrossSensorMap],
                       target_profile: SensorProfile, held_out: npt.NDArray[np.bool_]) -> dict[str, Any]:
    """Rank correlation (Spearman) of each map's near-range reflectivity with the target's, on held-out pairs.

    Every map is applied the way every command applies it (through the source profile's
    ``cross_sensor`` field); the pairs are those of ``held_out`` (a (P,) mask) where both
    calibrations are valid, the same pairs for every map. Keys: ``"pairs"``, ``"unmapped"``
    (the source's raw intensity) and each map's ``form``.
    """
    from ._reflectivity import calibrate
    from ._report import spearman

    tcal = calibrate(target, target_profile.replace(cross_sensor=None))
    cals = [calibrate(source, m.source_profile(source.sensor)) for m in maps]
    si, ti = pairs.source_index, pairs.target_index
    keep = held_out & tcal.valid[ti]
    for c in cals:
        keep &= c.valid[si]
    si, ti = si[keep], ti[keep]
    truth = tcal.near_range_reflectivity[ti]
    out: dict[str, Any] = {"pairs": int(si.size), "unmapped": spearman(source.raw_intensity[si], truth)}
    for m, c in zip(maps, cals):
        out[m.form] = spearman(c.near_range_reflectivity[si], truth)
    return out
