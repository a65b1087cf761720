"""The paper's data-driven near-range model: eta(R) = 1 - exp(-k (R + d)^2) from labelled scans.

A class's reflectivity does not change with range, so beyond R_n (where eta = 1) the median of
I R^2 / cos(alpha) over a class is its reflectivity centroid, and every near point of that class
gives one sample eta(R) = I R^2 / (centroid * cos(alpha)). Samples of all classes are pooled
(the sensor's eta is the same for every class), binned by range, and the model is fitted to the
bin medians with an outlier-resistant loss (Tukey biweight, iteratively reweighted, on a
zooming grid over (k, d): no derivatives, no local minima traps, no scipy).

Before that, the same premise measures the sensor's incidence model I ~ rho cos(alpha)^gamma:
beyond R_n, the gamma that makes each class's I R^2 / cos^gamma most uniform (smallest robust
spread of its logarithm, averaged over classes). Lambertian surfaces give gamma = 1 (the paper's
model); real vegetation and rough ground scatter more evenly and come out lower.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Optional, Sequence

import numpy as np
import numpy.typing as npt

from annotator.core.errors import AnnotatorError, file_error
from annotator.core import Scan
from annotator.core.sensors import NearRangeModel, SensorProfile

from ._reflectivity import calibrate, check_scan, fit_reflectivity_scale, near_range_eta


@dataclass
class Samples:
    """Per-point values pooled over scans, for fitting and plots (labelled valid points).

    Attributes:
        label: (M,) int32 raw semantic id.
        range: (M,) float32 metres.
        intensity: (M,) float32 raw intensity.
        value: (M,) float32 I * R^2 / cos(alpha), unscaled (raw units * m^2), no near-range model.
        cos_incidence: (M,) float32.
        all_value, all_range, all_cos: the same value, range and cos for a subsample of every
            valid point, labelled or not (for the reflectivity scale).
        scans, scans_without_labels: counts.
    """

    label: np.ndarray
    range: np.ndarray
    intensity: np.ndarray
    value: np.ndarray
    cos_incidence: np.ndarray
    all_value: np.ndarray
    all_range: np.ndarray
    all_cos: Optional[np.ndarray] = None
    scans: int = 0
    scans_without_labels: int = 0

    def value_at(self, gamma: float) -> np.ndarray:
        """(M,) float64 I R^2 / cos(alpha)^gamma of the labelled samples."""
        return self.value.astype(np.float64) * np.power(self.cos_incidence.astype(np.float64), 1.0 - gamma)

    def all_value_at(self, gamma: float) -> np.ndarray:
        """(K,) float64 I R^2 / cos(alpha)^gamma of the every-point subsample."""
        if self.all_cos is None:
            if gamma != 1.0:
                raise AnnotatorError("these samples carry no all_cos: only gamma = 1 is possible")
            return self.all_value.astype(np.float64)
        return self.all_value.astype(np.float64) * np.power(self.all_cos.astype(np.float64), 1.0 - gamma)


def collect_samples(scans: Iterable[Scan], profile: SensorProfile, *, ignore: Sequence[int] = (0,),
                    max_points_per_scan: int = 150_000, require_labels: bool = True, seed: int = 0,
                    normals: str = "auto", min_cos: float = 0.1) -> Samples:
    """Calibrate each scan without near-range model or scale and keep its labelled valid points.

    Labelled points whose incidence is clamped (cos <= ``min_cos``) are left out of the samples:
    their value uses the clamp instead of their angle, so they would bias the class centroids
    (far ground is mostly grazing). They still count for the reflectivity scale.

    Raises:
        AnnotatorError: a scan without intensity; with ``require_labels``, no scan with labels or
        no labelled point outside ``ignore``.
    """
    raw_profile = profile.replace(near_range=None, reflectivity_scale=None, incidence_exponent=1.0)
    rng_gen = np.random.default_rng(seed)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("label", "range", "intensity", "value", "cos", "all_value", "all_range", "all_cos")}
    n_scans = no_labels = 0
    ignore_arr = np.asarray(sorted(set(int(i) for i in ignore)), dtype=np.int64)
    first_path = None
    for scan in scans:
        check_scan(scan)
        first_path = first_path or scan.path
        n_scans += 1
        cal = calibrate(scan, raw_profile, normals=normals, min_cos=min_cos)  # type: ignore[arg-type]
        idx = np.flatnonzero(cal.valid)
        if idx.size > max_points_per_scan:
            idx = np.sort(rng_gen.choice(idx, max_points_per_scan, replace=False))
        parts["all_value"].append(cal.reflectivity[idx])
        parts["all_range"].append(cal.range[idx])
        parts["all_cos"].append(cal.cos_incidence[idx])
        if scan.labels is None:
            no_labels += 1
            continue
        sem = (scan.labels[idx] & np.uint32(0xFFFF)).astype(np.int64)
        # Points at the cos clamp carry a known bias (their value uses min_cos, not their angle).
        keep = idx[~np.isin(sem, ignore_arr) & (cal.cos_incidence[idx] > np.float32(min_cos) * 1.0001)]
        parts["label"].append((scan.labels[keep] & np.uint32(0xFFFF)).astype(np.int32))
        parts["range"].append(cal.range[keep])
        parts["intensity"].append(cal.intensity[keep])
        parts["value"].append(cal.reflectivity[keep])
        parts["cos"].append(cal.cos_incidence[keep])
    if n_scans == 0:
        raise AnnotatorError("no scans given")
    if require_labels and no_labels == n_scans:
        where = f"{first_path}{' and the other scans' if n_scans > 1 else ''}"
        raise file_error(where, "has no labels: fitting the near-range model needs labelled scans "
                                "(.label files beside the scans or in the dataset's label folder); "
                                "the profile's default eta stays")
    cat = {k: (np.concatenate(v) if v else np.zeros(0, np.float32)) for k, v in parts.items()}
    if require_labels and cat["label"].size == 0:
        raise AnnotatorError(f"the labelled scans hold no labelled point outside the ignored ids {list(ignore_arr)}")
    return Samples(label=cat["label"].astype(np.int32), range=cat["range"], intensity=cat["intensity"],
                   value=cat["value"], cos_incidence=cat["cos"], all_value=cat["all_value"],
                   all_range=cat["all_range"], all_cos=cat["all_cos"], scans=n_scans, scans_without_labels=no_labels)


@dataclass(frozen=True)
class ClassFit:
    """How one class fits the pooled eta(R).

    Attributes:
        label, name: raw id and class name.
        centroid: median I R^2 / cos(alpha)^gamma beyond R_n (raw units * m^2).
        n_far, n_near: points beyond / below R_n.
        median_residual: median over this class's range bins of (bin eta - fitted eta).
        median_abs_residual: the same, absolute.
        bins: bins with enough of this class's samples.
    """

    label: int
    name: str
    centroid: float
    n_far: int
    n_near: int
    median_residual: float
    median_abs_residual: float
    bins: int


@dataclass(frozen=True)
class NearRangeFit:
    """Result of ``fit_near_range``.

    Attributes:
        model: fitted eta(R) (``r_n`` as given).
        bin_centers, bin_eta, bin_count, bin_spread: (B,) range bins in metres with the pooled
            median eta sample, its count and its robust spread (1.4826 MAD).
        bin_weight: (B,) final robust weight of each bin in the fit (0 = outlier).
        residual_rms, residual_mad: of bin_eta - eta(bin_centers) over bins with weight > 0.
        classes: per-class centroids and residuals.
        incidence: the incidence exponent gamma and how it was chosen.
        reflectivity_scale: robust (1st, 99th) percentiles of the calibrated near-range
            reflectivity over all valid points, raw units * m^2.
        range_covered: (min, max) metres of the near samples.
        scans, points: how much data went in.
    """

    model: NearRangeModel
    bin_centers: np.ndarray
    bin_eta: np.ndarray
    bin_count: np.ndarray
    bin_spread: np.ndarray
    amplitude: float
    bin_weight: np.ndarray
    residual_rms: float
    residual_mad: float
    classes: tuple[ClassFit, ...]
    incidence: "IncidenceFit"
    reflectivity_scale: tuple[float, float]
    range_covered: tuple[float, float]
    scans: int
    points: int
    notes: tuple[str, ...] = field(default_factory=tuple)

    def apply_to(self, profile: SensorProfile, *, source: str = "") -> SensorProfile:
        """``profile`` with the fitted near-range model and reflectivity scale (and a fit summary in ``extra``)."""
        extra = dict(profile.extra)
        extra["calibration_fit"] = {
            "k": self.model.k, "d": self.model.d, "r_n": self.model.r_n,
            "residual_rms": self.residual_rms, "residual_mad": self.residual_mad,
            "range_covered_m": list(self.range_covered), "scans": self.scans, "points": self.points,
            "source": source,
        }
        extra["calibration_fit"]["incidence_exponent"] = self.incidence.gamma
        return profile.replace(near_range=self.model, reflectivity_scale=self.reflectivity_scale,
                               incidence_exponent=self.incidence.gamma, extra=extra)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (the fit report)."""
        return {
            "model": {"k": self.model.k, "d": self.model.d, "r_n": self.model.r_n,
                      "formula": "eta(R) = 1 - exp(-k max(R + d, 0)^2) for R < r_n, else 1"},
            "residual_rms": self.residual_rms, "residual_mad": self.residual_mad,
            "reflectivity_scale": list(self.reflectivity_scale),
            "range_covered_m": list(self.range_covered), "scans": self.scans, "points": self.points,
            "notes": list(self.notes),
            "incidence": self.incidence.to_dict(),
            "classes": [asdict(c) for c in self.classes],
            "bins": {"center_m": _floats(self.bin_centers), "eta": _floats(self.bin_eta),
                     "count": [int(c) for c in self.bin_count], "spread": _floats(self.bin_spread),
                     "weight": _floats(self.bin_weight)},
        }


def _floats(a: np.ndarray) -> list[float]:
    return [round(float(v), 6) for v in a]


@dataclass(frozen=True)
class IncidenceFit:
    """The incidence exponent gamma of I ~ rho cos(alpha)^gamma / R^2, as ``fit_incidence_exponent`` chose it.

    Attributes:
        gamma: the exponent used.
        fitted: True when gamma is the measured optimum; False when it was given, or stayed at
            1 because the data could not measure it or the gain was too small.
        grid, spread: (G,) exponents tried and the class-averaged robust variance of
            log(I R^2 / cos^gamma) beyond R_n at each (empty when nothing was measured).
        classes: labels that entered the fit.
        reason: one line on how gamma was chosen.
    """

    gamma: float
    fitted: bool
    grid: np.ndarray
    spread: np.ndarray
    classes: tuple[int, ...]
    reason: str

    def spread_at(self, gamma: float) -> float:
        """The objective at the grid point nearest ``gamma`` (nan when nothing was measured)."""
        if self.grid.size == 0:
            return float("nan")
        return float(self.spread[np.argmin(np.abs(self.grid - gamma))])

    def to_dict(self) -> dict[str, Any]:
        return {"gamma": self.gamma, "fitted": self.fitted, "reason": self.reason, "classes": list(self.classes),
                "spread_at_gamma": self.spread_at(self.gamma), "spread_at_1": self.spread_at(1.0),
                "grid": _floats(self.grid), "spread": _floats(self.spread)}


def _robust_log_variance(log_values: np.ndarray) -> np.ndarray:
    """(IQR / 1.349)^2 along the last axis: the variance of a normal sample, blind to a few wild values."""
    q1, q3 = np.percentile(log_values, [25, 75], axis=-1)
    return ((q3 - q1) / 1.349) ** 2


def fit_incidence_exponent(samples: Samples, *, r_n: float = 12.0, min_far: int = 30, max_per_class: int = 20_000,
                           gamma_range: tuple[float, float] = (0.0, 2.0), min_log_cos_spread: float = 0.05,
                           min_gain: float = 0.10, seed: int = 0) -> IncidenceFit:
    """The gamma that makes each class's I R^2 / cos(alpha)^gamma most uniform beyond R_n.

    log(I R^2 / cos^gamma) = log rho + (1 - gamma) log cos_true - gamma e for a class of constant
    rho and normal-estimate noise e; its within-class spread is smallest at the gamma that best
    undoes the sensor's angle response given the normals we can measure. The objective is the
    class-averaged robust variance (IQR based, so mislabelled points do not steer it), on a
    grid of step 0.01 over ``gamma_range``. Where the incidence angles beyond R_n hardly vary
    within classes, the data cannot tell and gamma stays 1.

    Noise in the estimated normals alone pulls the minimum below 1 (the noisy log cos adds
    spread in proportion to gamma^2): on the Lambertian demo sequence the minimum sits at 0.93
    and is only 3 % lower than at 1, while recovering the true reflectivity needs 1. So gamma
    leaves 1 only when that cuts the spread by at least ``min_gain`` (RELLIS-3D's OS1-64: 66 %).
    """
    far = samples.range >= r_n
    rng = np.random.default_rng(seed)
    log_v, log_c, used = [], [], []
    for c in np.unique(samples.label[far]):
        idx = np.flatnonzero(far & (samples.label == c) & (samples.value > 0))
        if idx.size < min_far:
            continue
        if idx.size > max_per_class:
            idx = rng.choice(idx, max_per_class, replace=False)
        log_v.append(np.log(samples.value[idx].astype(np.float64)))  # log(I R^2 / cos)
        log_c.append(np.log(samples.cos_incidence[idx].astype(np.float64)))
        used.append(int(c))
    empty = np.zeros(0)
    if not used:
        return IncidenceFit(1.0, False, empty, empty, (), f"no class has {min_far} points beyond {r_n} m: gamma kept at 1")
    spread_cos = float(np.mean([np.sqrt(_robust_log_variance(lc)) for lc in log_c]))
    if spread_cos < min_log_cos_spread:
        return IncidenceFit(1.0, False, empty, empty, tuple(used),
                            f"incidence angles beyond {r_n} m vary too little within classes (log-cos spread "
                            f"{spread_cos:.3f}) to measure gamma: kept at 1")
    grid = np.round(np.arange(gamma_range[0], gamma_range[1] + 1e-9, 0.01), 2)
    # log(I R^2 / cos^g) = log(I R^2 / cos) + (1 - g) log cos, for every g at once.
    spread = np.mean([_robust_log_variance(lv[None, :] + (1.0 - grid)[:, None] * lc[None, :])
                      for lv, lc in zip(log_v, log_c)], axis=0)
    best = float(grid[np.argmin(spread)])
    at_one = float(spread[np.argmin(np.abs(grid - 1.0))])
    gain = 1.0 - float(spread.min()) / at_one if at_one > 0 else 0.0
    summary = (f"{len(used)} classes beyond {r_n} m: class spread {spread.min():.4f} at gamma {best:.2f}, "
               f"{at_one:.4f} at gamma 1")
    if gain < min_gain:
        return IncidenceFit(1.0, False, grid, spread, tuple(used),
                            f"{summary}: a {gain:.0%} gain is within normal-estimate noise, gamma kept at 1")
    return IncidenceFit(best, True, grid, spread, tuple(used), f"fitted on {summary} ({gain:.0%} lower)")


def _eta(r: np.ndarray, k: np.ndarray, d: np.ndarray, r_n: float) -> np.ndarray:
    """eta for broadcastable r, k, d (float64, no floor)."""
    s = np.maximum(r + d, 0.0)
    return np.where(r >= r_n, 1.0, 1.0 - np.exp(-k * s * s))


def fit_eta_curve(r: npt.ArrayLike, eta: npt.ArrayLike, weight: npt.ArrayLike, *, r_n: float = 12.0,
                  iterations: int = 6, free_amplitude: bool = True) -> tuple[float, float, float, np.ndarray]:
    """Robust weighted fit of A (1 - exp(-k max(R + d, 0)^2)) to binned eta samples below ``r_n``.

    Tukey-biweight IRLS: each round grid-searches (k, d) on a grid that zooms in around the
    best point (A in closed form per grid point), then reweights bins by their residual over
    4.685 robust sigmas. The amplitude A absorbs a bias common to all class centroids (they
    come from far, often grazing returns); only the shape (k, d) enters eta(R).

    Args:
        r: (B,) bin centres, metres. eta: (B,) binned eta samples. weight: (B,) prior weights
            (e.g. sqrt of the bin counts).
        free_amplitude: fit A (clamped to [0.5, 2]); False fixes A = 1 (the plain model).

    Returns:
        k (m^-2), d (m), A, and the final (B,) robust weights.
    """
    r = np.asarray(r, np.float64)
    y = np.asarray(eta, np.float64)
    w0 = np.asarray(weight, np.float64)
    if r.size < 3:
        raise AnnotatorError(f"only {r.size} range bins with near-range samples: need at least 3 to fit eta(R)")
    log_k = np.linspace(np.log(1e-4), np.log(5.0), 80)
    d_grid = np.linspace(-r_n, r_n / 2, 91)
    robust = np.ones_like(w0)
    best = (np.exp(log_k[40]), 0.0, 1.0)
    for _ in range(iterations):
        w = w0 * robust
        for _zoom in range(4):  # coarse to fine around the best point
            kk, dd = np.meshgrid(np.exp(log_k), d_grid, indexing="ij")
            pred = _eta(r[None, None, :], kk[..., None], dd[..., None], r_n)
            if free_amplitude:
                amp = np.sum(w * pred * y, axis=-1) / np.maximum(np.sum(w * pred * pred, axis=-1), 1e-12)
                amp = np.clip(amp, 0.5, 2.0)
            else:
                amp = np.ones(kk.shape)
            loss = np.sum(w * (amp[..., None] * pred - y) ** 2, axis=-1)
            i, j = np.unravel_index(np.argmin(loss), loss.shape)
            best = (float(kk[i, j]), float(dd[i, j]), float(amp[i, j]))
            span_k = (log_k[-1] - log_k[0]) / 8
            span_d = (d_grid[-1] - d_grid[0]) / 8
            log_k = np.linspace(np.log(best[0]) - span_k, np.log(best[0]) + span_k, 41)
            d_grid = np.linspace(best[1] - span_d, best[1] + span_d, 41)
        res = y - best[2] * _eta(r, best[0], best[1], r_n)
        sigma = 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-6
        u = res / (4.685 * sigma)
        robust = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
        # Re-open the grid around the current best for the next round.
        log_k = np.linspace(np.log(best[0]) - 1.5, np.log(best[0]) + 1.5, 41)
        d_grid = np.linspace(best[1] - 2.0, best[1] + 2.0, 41)
    return best[0], best[1], best[2], robust


def _binned_median(x: np.ndarray, v: np.ndarray, edges: np.ndarray, min_count: int):
    """Median, count and 1.4826 MAD of ``v`` in bins of ``x``; only bins with ``min_count`` samples."""
    b = np.digitize(x, edges) - 1
    ok = (b >= 0) & (b < len(edges) - 1)
    b, v = b[ok], v[ok]
    order = np.lexsort((v, b))
    b, v = b[order], v[order]
    bins = np.arange(len(edges) - 1)
    start = np.searchsorted(b, bins, "left")
    stop = np.searchsorted(b, bins, "right")
    count = stop - start
    keep = count >= min_count
    med = np.array([np.median(v[s:e]) for s, e in zip(start[keep], stop[keep])])
    mad = np.array([1.4826 * np.median(np.abs(v[s:e] - m)) for s, e, m in zip(start[keep], stop[keep], med)])
    centers = 0.5 * (edges[:-1] + edges[1:])
    return centers[keep], med, count[keep], mad


def fit_near_range(samples: Samples, *, r_n: float = 12.0, bin_width: float = 0.25, min_far: int = 30,
                   min_bin: int = 10, min_range: float = 0.5, names: Optional[dict[int, str]] = None,
                   scale_percentiles: Sequence[float] = (1.0, 99.0), free_amplitude: bool = True,
                   incidence_exponent: Optional[float] = None) -> NearRangeFit:
    """Fit the incidence exponent and eta(R) from labelled samples (see ``collect_samples``), the paper's way.

    Args:
        samples: pooled labelled points of one sensor.
        incidence_exponent: gamma to use; ``None`` fits it (``fit_incidence_exponent``), 1.0
            is the paper's Lambertian model.
        r_n: metres; beyond it eta = 1 and class centroids are taken.
        bin_width: metres per range bin. min_far: far points a class needs for a centroid.
        min_bin: samples a bin needs to enter the fit.
        names: raw id -> class name, for the report.

    Raises:
        AnnotatorError: no class with enough far points, or too few near-range bins.
    """
    names = names or {}
    if incidence_exponent is None:
        incidence = fit_incidence_exponent(samples, r_n=r_n, min_far=min_far)
    else:
        if not 0.0 <= incidence_exponent <= 2.0:
            raise AnnotatorError(f"the incidence exponent must lie in [0, 2], not {incidence_exponent}")
        incidence = IncidenceFit(float(incidence_exponent), False, np.zeros(0), np.zeros(0), (), "given")
    gamma = incidence.gamma
    lab, rng, val = samples.label, samples.range, samples.value_at(gamma)
    far = rng >= r_n
    near = (rng < r_n) & (rng >= min_range)
    centroids: dict[int, float] = {}
    counts: dict[int, tuple[int, int]] = {}
    notes = []
    for c in np.unique(lab):
        m = lab == c
        n_far, n_near = int((m & far).sum()), int((m & near).sum())
        counts[int(c)] = (n_far, n_near)
        if n_far >= min_far and n_near > 0:
            centroids[int(c)] = float(np.median(val[m & far]))
        elif n_near > 0:
            notes.append(f"class {int(c)} ({names.get(int(c), '?')}): {n_far} points beyond {r_n} m, "
                         f"fewer than {min_far}: left out")
    if not centroids:
        raise AnnotatorError(f"no labelled class has {min_far} points beyond R_n = {r_n} m and points nearer: "
                             "cannot estimate class reflectivities (try a smaller --near-range or more scans)")
    use = near & np.isin(lab, list(centroids))
    cent = np.zeros(int(lab.max()) + 1)
    for c, v in centroids.items():
        cent[c] = v
    eta_s = val[use] / cent[lab[use]]
    r_s = rng[use]
    edges = np.arange(np.floor(r_s.min() / bin_width) * bin_width, r_n + bin_width / 2, bin_width)
    centers, med, count, spread = _binned_median(r_s, eta_s, edges, min_bin)
    k, d, amp, robust = fit_eta_curve(centers, med, np.sqrt(count), r_n=r_n, free_amplitude=free_amplitude)
    model = NearRangeModel(k=k, d=d, r_n=r_n)
    res = med / amp - _eta(centers, k, d, r_n)
    inl = robust > 0
    classes = []
    for c in sorted(centroids):
        m = use & (lab == c)
        cc, cm, _, _ = _binned_median(rng[m], val[m] / centroids[c], edges, max(3, min_bin // 2))
        cres = cm / amp - _eta(cc, k, d, r_n) if cc.size else np.zeros(0)
        classes.append(ClassFit(label=c, name=names.get(c, str(c)), centroid=centroids[c],
                                n_far=counts[c][0], n_near=counts[c][1],
                                median_residual=float(np.median(cres)) if cres.size else float("nan"),
                                median_abs_residual=float(np.median(np.abs(cres))) if cres.size else float("nan"),
                                bins=int(cc.size)))
    # Robust scale of the calibrated near-range reflectivity over every valid point.
    all_nr = samples.all_value_at(gamma) / near_range_eta(samples.all_range, model).astype(np.float64)
    lo, hi = fit_reflectivity_scale(all_nr[samples.all_range >= min_range], percentiles=scale_percentiles)
    return NearRangeFit(model=model, bin_centers=centers, bin_eta=med, bin_count=count, bin_spread=spread,
                        amplitude=amp, bin_weight=robust, residual_rms=float(np.sqrt(np.mean(res[inl] ** 2))),
                        residual_mad=float(1.4826 * np.median(np.abs(res[inl]))), classes=tuple(classes),
                        incidence=incidence,
                        reflectivity_scale=(lo, hi), range_covered=(float(r_s.min()), float(r_s.max())),
                        scans=samples.scans, points=int(lab.size), notes=tuple(notes))
