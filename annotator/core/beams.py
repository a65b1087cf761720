"""A spinning LiDAR's beams told from one of its scans: the profile of a sensor we ship none for.

An unorganised file (PCD, PLY, .npy, a KITTI-style .bin) from a sensor without a packaged
profile used to be read as an HDL-64E (a .bin with 8-bit intensity as a VLP-32C):
its beams outside that sensor's field of view were clamped into the top or bottom row, and a
16-beam scan left most of a 64-row image empty. :func:`infer_profile` reads the geometry off the
scan instead:

- the beams: each ring's median elevation when the file has a ``ring`` field, else the peaks of
  the elevation histogram of the points beyond ``MIN_RANGE_M`` (nearer, the beams' origins, a few
  centimetres off the sensor's, shift the apparent elevation);
- the columns: 360 degrees over the median azimuth step between neighbouring returns of a beam.

A scan without beams (a non-repetitive scanner such as a Livox, a solid-state sensor, a merged
cloud) gets :func:`uniform_profile` instead: an evenly spaced grid over its own elevations, its
pixels square and as many as its points fill, rather than a spinning sensor's beams it does not have.

:func:`beam_fit` says how well a profile's beams explain a scan's elevations, so that a packaged
profile is kept where it fits (its calibration and beam heights are measured): at most
``FIT_SHARE`` of its beam spacing off, where elevations strewn between the beams are a quarter.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np
import numpy.typing as npt

from .sensors import MAX_COLUMNS, MAX_PIXELS, MAX_ROWS, SensorProfile

MIN_RANGE_M = 1.0  # nearer points are left out: the sensor's own vehicle, and beam origins a few cm off the sensor's
PEAK_BIN_DEG = 0.02  # the elevation histogram's bin
PEAK_SHARE = 0.1  # a peak holds at least this share of the median peak's points ...
MIN_PEAK_POINTS = 5.0  # ... and this many a bin (smoothed): a beam, not a few stray points
MIN_BEAMS = 4  # fewer rings or peaks than this: no beam structure to read
FIT_SAMPLE = 50_000  # points the fit looks at
FIT_SHARE = 0.15  # a profile fits a scan whose elevations lie this share of its beam spacing from its beams
POINTS_PER_PIXEL = 1.5  # a scan without beams: its grid's pixels that see something hold this many points


def elevation_deg(points: npt.NDArray[np.float32]) -> tuple[np.ndarray, np.ndarray]:
    """(elevation in degrees, range in metres) of (N, 3) points seen from the sensor's origin."""
    p = np.asarray(points, dtype=np.float64)
    r = np.sqrt(np.einsum("ij,ij->i", p, p))
    return np.degrees(np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0))), r


def infer_profile(points: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_], *,
                  ring: Optional[np.ndarray] = None, intensity: Optional[np.ndarray] = None,
                  source: str | Path = "scan") -> Optional[SensorProfile]:
    """An unorganised, uncalibrated profile with the scan's beams and azimuth steps, or None
    when the scan shows no beam structure (fewer than ``MIN_BEAMS`` rings or histogram peaks).

    Rows are the rings present (``ring``), or the histogram's peaks; ``beam_altitudes_deg``
    lists them top first, as ``projection.rows_of_rings`` ranks rings. The name says the grid
    (``inferred-16x1800``); ``extra["inferred_from"]`` names ``source``.
    """
    idx = np.flatnonzero(valid)
    el, r = elevation_deg(points[idx])
    if ring is not None:
        if len(np.unique(ring[idx])) < MIN_BEAMS:
            return None  # a ring field that says little (every point ring 0): not a sensor's
        ids, beam = np.unique(ring[idx], return_inverse=True)
        far = r > MIN_RANGE_M
        alts = np.where(np.bincount(beam[far], minlength=len(ids)) > 0,  # a ring with no far point: all of its own
                        _medians(beam[far], el[far], len(ids)), _medians(beam, el, len(ids)))
    else:
        alts = elevation_peaks(el[r > MIN_RANGE_M])
        if len(alts) < MIN_BEAMS:
            return None
        alts = _beam_medians(alts, el[r > MIN_RANGE_M])
        beam = _nearest(alts, el)
    alts_sorted = np.sort(alts)[::-1]
    columns = azimuth_columns(points[idx], beam)
    top = float(np.max(intensity[idx])) if intensity is not None and len(idx) else 0.0
    name = f"inferred-{len(alts)}x{columns}"
    how = "its ring field" if ring is not None else "its elevation histogram"
    return SensorProfile(
        name=name, rows=len(alts), columns=columns,
        fov_up_deg=float(alts_sorted[0]), fov_down_deg=float(alts_sorted[-1]),
        beam_altitudes_deg=tuple(float(round(a, 3)) for a in alts_sorted),
        intensity_max=next((m for m in (1.0, 255.0, 65535.0) if top <= m), top),  # remission, 8 or 16 bits
        max_range=250.0,
        description=f"inferred from {Path(source).name} ({how}): {len(alts)} beams "
                    f"{alts_sorted[0]:+.1f} to {alts_sorted[-1]:+.1f} deg, {columns} azimuth steps",
        extra={"inferred_from": str(source)},
    )


def uniform_profile(points: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_], *,
                    intensity: Optional[np.ndarray] = None, source: str | Path = "scan") -> Optional[SensorProfile]:
    """The grid of a scan without beams: rows evenly spaced over the elevations of its points
    beyond ``MIN_RANGE_M`` (0.1 to 99.9 percentile; the few beyond take the edge rows), square
    pixels sized so that those that see a point hold ``POINTS_PER_PIXEL`` on average (first over
    the part of the turn the scan covers, ``azimuth_share``, then twice over the pixels
    that held a point: the sky of a wide view holds none). None for fewer than 100 such points.

    The profile has no ``beam_altitudes_deg`` (a uniform field of view); its name says the grid
    (``inferred-150x840``) and ``extra["inferred_from"]`` names ``source``.
    """
    idx = np.flatnonzero(valid)
    el, r = elevation_deg(points[idx])
    far = r > MIN_RANGE_M
    if far.sum() < 100:
        return None
    lo, hi = (float(v) for v in np.percentile(el[far], [0.1, 99.9]))
    span = max(hi - lo, 1.0)
    az = _azimuth_deg(points[idx])
    # (span / step) * (360 / step) * share pixels for n / POINTS_PER_PIXEL points
    step = math.sqrt(span * 360.0 * azimuth_share(az) * POINTS_PER_PIXEL / len(idx))
    for _ in range(2):  # count only the pixels that see something (the sky of a wide view holds none)
        pixels = np.unique(np.floor((hi - el) / step) * 1e6 + np.floor(az / step))
        step *= math.sqrt(POINTS_PER_PIXEL * len(pixels) / len(idx))
    step = max(step, 1.01 * math.sqrt(span * 360.0 / MAX_PIXELS))  # a dense cloud: the largest image a profile may have
    rows = int(np.clip(math.ceil(span / step), MIN_BEAMS, MAX_ROWS))
    columns = int(np.clip(round(360.0 / step), 256, MAX_COLUMNS))
    top = float(np.max(intensity[idx])) if intensity is not None and len(idx) else 0.0
    return SensorProfile(
        name=f"inferred-{rows}x{columns}", rows=rows, columns=columns, fov_up_deg=hi, fov_down_deg=lo,
        intensity_max=next((m for m in (1.0, 255.0, 65535.0) if top <= m), top),
        max_range=250.0,
        description=f"inferred from {Path(source).name} (no beams in its elevations): a uniform grid "
                    f"{hi:+.1f} to {lo:+.1f} deg, {rows} rows of {360.0 / columns:.2f} deg",
        extra={"inferred_from": str(source)},
    )


def _azimuth_deg(points: npt.NDArray[np.float32]) -> np.ndarray:
    """Azimuth of (N, 3) points in degrees, 0 to 360."""
    return np.degrees(np.arctan2(points[:, 1].astype(np.float64), points[:, 0].astype(np.float64))) + 180.0


def azimuth_share(azimuth_deg: np.ndarray, bin_deg: float = 1.0) -> float:
    """The share of the turn that points at these azimuths (degrees, 0 to 360) cover: the 1-degree
    bins holding one, over all (1.0 for a spinning sensor's sweep, about 0.2 for a 70-degree view)."""
    if len(azimuth_deg) == 0:
        return 1.0
    bins = int(round(360.0 / bin_deg))
    held = np.bincount(np.clip((azimuth_deg / bin_deg).astype(np.int64), 0, bins - 1), minlength=bins) > 0
    return float(held.mean())


def elevation_peaks(el: np.ndarray) -> np.ndarray:
    """Beam altitudes (degrees, ascending): the local maxima of the smoothed elevation histogram
    (within 3 bins) holding at least ``PEAK_SHARE`` of the median peak's count and
    ``MIN_PEAK_POINTS`` a bin."""
    if len(el) == 0:
        return np.zeros(0)
    lo, hi = np.floor(el.min()) - 1.0, np.ceil(el.max()) + 1.0
    counts, edges = np.histogram(el, bins=int(round((hi - lo) / PEAK_BIN_DEG)), range=(lo, hi))
    smooth = np.convolve(counts, [1, 2, 3, 2, 1], "same") / 9.0
    w = 3
    window = np.lib.stride_tricks.sliding_window_view(np.pad(smooth, w), 2 * w + 1).max(axis=1)
    peaks = np.flatnonzero((smooth == window) & (smooth > 0))
    # a flat top gives neighbouring maxima of one beam: keep the first of each run
    peaks = peaks[np.r_[True, np.diff(peaks) > w]]
    if len(peaks) == 0:
        return np.zeros(0)
    peaks = peaks[(smooth[peaks] >= PEAK_SHARE * np.median(smooth[peaks])) & (smooth[peaks] >= MIN_PEAK_POINTS)]
    return 0.5 * (edges[peaks] + edges[peaks + 1])


def _beam_medians(peaks: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Each peak moved to the median elevation of the points within 3 bins of it (the histogram's
    bins quantise it)."""
    beam = _nearest(peaks, el)
    near = np.abs(el - peaks[beam]) <= 3 * PEAK_BIN_DEG
    return np.where(np.bincount(beam[near], minlength=len(peaks)) > 0, _medians(beam[near], el[near], len(peaks)), peaks)


def _medians(group: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n,) median of ``values`` in each of groups 0..n-1 (NaN for an empty group)."""
    order = np.lexsort((values, group))
    group, values = group[order], values[order]
    start = np.searchsorted(group, np.arange(n))
    count = np.bincount(group, minlength=n)
    out = np.full(n, np.nan)
    has = count > 0
    out[has] = 0.5 * (values[start[has] + (count[has] - 1) // 2] + values[start[has] + count[has] // 2])
    return out


def azimuth_columns(points: npt.NDArray[np.float32], beam: np.ndarray) -> int:
    """Azimuth steps per turn: 360 degrees over the median step between neighbouring returns of
    one beam (dropped returns leave multiples of it, fewer than the single steps)."""
    az = np.arctan2(points[:, 1].astype(np.float64), points[:, 0].astype(np.float64))
    order = np.lexsort((az, beam))
    step = np.diff(az[order])
    same = beam[order][1:] == beam[order][:-1]
    step = step[same & (step > 1e-5)]
    if len(step) == 0:
        return 1024
    return int(np.clip(round(2 * np.pi / float(np.median(step))), 256, MAX_COLUMNS))


def beam_fit(points: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_], profile: SensorProfile) -> float:
    """How well a profile's beams explain a scan: the median distance from the elevation of its
    points beyond ``MIN_RANGE_M`` to the nearest beam (seen from each beam's origin), as a share
    of the profile's median beam spacing. About 0 for the scan's own sensor, 0.25 for elevations
    that fall anywhere between the beams; inf for a profile without beam altitudes."""
    if profile.beam_altitudes_deg is None or len(profile.beam_altitudes_deg) < 2:
        return float("inf")
    idx = np.flatnonzero(valid)
    if len(idx) > FIT_SAMPLE:
        idx = idx[:: len(idx) // FIT_SAMPLE]
    p = points[idx].astype(np.float64)
    el, r = elevation_deg(p)
    far = r > MIN_RANGE_M
    if not far.any():
        return float("inf")
    p, el = p[far], el[far]
    alts = np.asarray(profile.beam_altitudes_deg, dtype=np.float64)
    heights = np.zeros(len(alts)) if profile.beam_heights_m is None else np.round(np.asarray(profile.beam_heights_m, float), 3)
    d = np.hypot(p[:, 0], p[:, 1])
    best = np.full(len(p), np.inf)
    for h in np.unique(heights):  # beams sharing an origin height are searched together
        e = el if h == 0 else np.degrees(np.arctan2(p[:, 2] - h, d))
        same = alts[heights == h]
        best = np.minimum(best, np.abs(e - same[_nearest(same, e)]))
    gaps = np.diff(np.sort(alts))
    return float(np.median(best) / np.median(gaps[gaps > 1e-3]))


def _nearest(alts: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Index into ``alts`` of the altitude nearest each elevation."""
    order = np.argsort(alts)
    asc = alts[order]
    k = np.clip(np.searchsorted(0.5 * (asc[1:] + asc[:-1]), el), 0, len(asc) - 1)
    return order[k]
