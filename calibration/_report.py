"""Numbers and plots that show whether calibration worked: per-class spread and range dependence.

``class_statistics`` gives, per class and per value (raw intensity, reflectivity, ...), the
coefficient of variation, a robust one, and the Spearman rank correlation with range: a
range-independent value has a low spread within a class and a correlation near 0.
``plot_report`` draws the figure people look at (matplotlib, imported only here).
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np
import numpy.typing as npt

from annotator.core.atomic import atomic_write_bytes
from annotator.core.errors import AnnotatorError

from ._fit import IncidenceFit, NearRangeFit, _binned_median


def rankdata(x: npt.ArrayLike) -> np.ndarray:
    """Average ranks (1..N) of ``x``, ties sharing the mean rank (as scipy.stats.rankdata)."""
    x = np.asarray(x)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    new = np.concatenate([[True], xs[1:] != xs[:-1]])
    group = np.cumsum(new) - 1
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], len(x))
    mean_rank = 0.5 * (starts + ends - 1) + 1
    ranks = np.empty(len(x), np.float64)
    ranks[order] = mean_rank[group]
    return ranks


def spearman(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Spearman rank correlation of two (N,) samples (nan for fewer than 3 points or no spread)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.size < 3:
        return float("nan")
    ra, rb = rankdata(a), rankdata(b)
    ra -= ra.mean()
    rb -= rb.mean()
    den = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / den) if den > 0 else float("nan")


def coefficient_of_variation(x: npt.ArrayLike) -> float:
    """std / mean."""
    x = np.asarray(x, np.float64)
    m = x.mean()
    return float(x.std() / m) if m != 0 else float("nan")


def robust_cv(x: npt.ArrayLike) -> float:
    """1.4826 MAD / median: the CV of a normal sample, insensitive to a few wild values."""
    x = np.asarray(x, np.float64)
    med = np.median(x)
    return float(1.4826 * np.median(np.abs(x - med)) / med) if med != 0 else float("nan")


@dataclass(frozen=True)
class ClassStat:
    """Spread and range dependence of one value within one class."""

    label: int
    name: str
    value: str
    count: int
    cv: float
    robust_cv: float
    spearman_range: float


def class_statistics(values: Mapping[str, npt.ArrayLike], range_m: npt.ArrayLike, labels: npt.ArrayLike,
                     classes: Mapping[int, str], *, mask: Optional[npt.ArrayLike] = None) -> list[ClassStat]:
    """Per class and per value: CV, robust CV and Spearman correlation with range.

    Args:
        values: name -> (N,) per-point values (e.g. ``{"intensity": ..., "near_range": ...}``).
        range_m: (N,) metres. labels: (N,) raw semantic ids. classes: id -> name to report.
        mask: (N,) bool points to use (e.g. ``Calibration.valid``).
    """
    lab = np.asarray(labels) & 0xFFFF
    rng = np.asarray(range_m)
    base = np.ones(len(lab), bool) if mask is None else np.asarray(mask, bool)
    out = []
    for c, name in classes.items():
        m = base & (lab == c)
        for vname, v in values.items():
            x = np.asarray(v)[m]
            if x.size < 3:
                out.append(ClassStat(c, name, vname, int(x.size), float("nan"), float("nan"), float("nan")))
                continue
            out.append(ClassStat(c, name, vname, int(x.size), coefficient_of_variation(x), robust_cv(x),
                                 spearman(x, rng[m])))
    return out


def format_table(stats: Sequence[ClassStat], values: Sequence[str]) -> str:
    """A plain-text table: one row per class, CV / robust CV / Spearman(range) per value."""
    head = f"{'class':10s} {'n':>6s} " + " ".join(f"| {v[:22]:>22s}" for v in values)
    sub = f"{'':10s} {'':>6s} " + " ".join(f"| {'cv  rcv  rho(R)':>22s}" for _ in values)
    rows = [head, sub]
    by_class: dict[tuple[int, str], dict[str, ClassStat]] = {}
    for s in stats:
        by_class.setdefault((s.label, s.name), {})[s.value] = s
    for (label, name), d in by_class.items():
        n = next(iter(d.values())).count
        cells = []
        for v in values:
            s = d.get(v)
            cells.append(f"| {s.cv:6.3f} {s.robust_cv:5.3f} {s.spearman_range:+6.3f}" if s else f"| {'-':>22s}")
        rows.append(f"{name[:10]:10s} {n:6d} " + " ".join(cells))
    return "\n".join(rows)


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise AnnotatorError("calibration plots need matplotlib: pip install matplotlib") from None
    return plt


def plot_report(out: str | Path, *, range_m: np.ndarray, labels: np.ndarray, intensity: np.ndarray,
                reflectivity: np.ndarray, classes: Mapping[int, str], fit: Optional[NearRangeFit] = None,
                eta_curve: Optional[tuple[np.ndarray, np.ndarray]] = None, title: str = "",
                incidence: Optional[IncidenceFit] = None, profile_gamma: float = 1.0) -> Path:
    """Write a PNG: intensity and near-range reflectivity vs range per class (before/after),
    the eta(R) model over the binned samples, per-class reflectivity histograms and, given
    ``incidence``, the class spread against the incidence exponent.

    Args:
        range_m, labels, intensity, reflectivity: (N,) per-point arrays of valid points (raw
            intensity, calibrated near-range reflectivity).
        classes: id -> name of the classes to draw.
        fit: a ``NearRangeFit`` (binned samples, per-class residuals), or
        eta_curve: (R, eta) arrays of the profile's model when there is no fit.
        incidence: an ``IncidenceFit`` measured on these scans (its objective over gamma), and
            ``profile_gamma``, the exponent the reflectivity was computed with.
    """
    plt = _pyplot()
    lab = np.asarray(labels) & 0xFFFF
    with_gamma = incidence is not None and incidence.grid.size > 0
    fig, axes = plt.subplots(2, 3 if with_gamma else 2, figsize=(19 if with_gamma else 13, 9.5))
    colors = plt.get_cmap("tab10")
    edges = np.unique(np.concatenate([np.arange(0, 12, 0.5), np.arange(12, 40, 2.0), np.arange(40, 121, 10.0)]))
    for ax, values, ylabel in ((axes[0, 0], intensity, "raw intensity (sensor units)"),
                               (axes[0, 1], reflectivity, "near-range reflectivity (profile scale)")):
        for i, (c, name) in enumerate(classes.items()):
            m = lab == c
            if m.sum() < 20:
                continue
            sub = np.flatnonzero(m)[:: max(1, int(m.sum() // 4000))]
            ax.scatter(range_m[sub], values[sub], s=1, alpha=0.15, color=colors(i % 10), rasterized=True)
            cc, med, _, _ = _binned_median(range_m[m], values[m], edges, 10)
            ax.plot(cc, med, "-o", ms=3, color=colors(i % 10), label=f"{name} (median)")
        ax.set_xlabel("range (m)")
        ax.set_ylabel(ylabel)
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    axes[0, 0].set_title("before: raw intensity vs range")
    axes[0, 1].set_title("after: near-range reflectivity vs range")
    ax = axes[1, 0]
    r_plot = np.linspace(0.0, 14.0, 300)
    if fit is not None:
        ax.errorbar(fit.bin_centers, fit.bin_eta / fit.amplitude, yerr=fit.bin_spread / fit.amplitude, fmt="o",
                    ms=3, color="0.4", alpha=0.7, label="pooled bin median (/ A)")
        out_b = fit.bin_weight == 0
        if out_b.any():
            ax.plot(fit.bin_centers[out_b], fit.bin_eta[out_b] / fit.amplitude, "x", color="red", label="outlier bin")
        ax.plot(r_plot, fit.model.eta(r_plot, floor=0.0), "k-", lw=2,
                label=f"fit: k={fit.model.k:.4f}, d={fit.model.d:+.3f}, A={fit.amplitude:.3f}")
        ax.set_title(f"eta(R) fitted on binned samples (rms {fit.residual_rms:.3f})")
    elif eta_curve is not None:
        ax.plot(*eta_curve, "k-", lw=2, label="profile eta(R)")
        ax.set_title("eta(R) of the profile (no labels: no fit)")
    ax.set_xlabel("range (m)")
    ax.set_ylabel("eta")
    ax.set_ylim(-0.05, 1.3)
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    pos = reflectivity[reflectivity > 0]
    if pos.size:
        bins = np.logspace(np.log10(np.percentile(pos, 0.5)), np.log10(np.percentile(pos, 99.5)), 60)
        for i, (c, name) in enumerate(classes.items()):
            m = (lab == c) & (reflectivity > 0)
            if m.sum() >= 20:
                ax.hist(reflectivity[m], bins=bins, histtype="step", density=True, color=colors(i % 10), label=name)
        ax.set_xscale("log")
    ax.set_xlabel("near-range reflectivity")
    ax.set_ylabel("density")
    ax.set_title("per-class reflectivity histograms")
    ax.legend(fontsize=8)
    if with_gamma:
        ax = axes[0, 2]
        ax.plot(incidence.grid, incidence.spread, "k-")
        best = float(incidence.grid[np.argmin(incidence.spread)])
        ax.axvline(best, color="tab:blue", ls="--", label=f"smallest spread: gamma {best:.2f}")
        ax.axvline(profile_gamma, color="tab:red", ls=":", label=f"used: gamma {profile_gamma:.2f}")
        ax.set_xlabel("incidence exponent gamma  (I ~ rho cos^gamma / R^2)")
        ax.set_ylabel("class-averaged robust variance of log(I R^2 / cos^gamma)")
        ax.set_title(f"incidence model beyond R_n ({len(incidence.classes)} classes)")
        ax.legend(fontsize=8)
        axes[1, 2].axis("off")
        axes[1, 2].text(0.0, 0.9, textwrap.fill(incidence.reason, 60), fontsize=9, va="top")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())
