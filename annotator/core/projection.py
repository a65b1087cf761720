"""Spherical projection of a scan into a range image, keeping the pixel of every point.

Organised scans (ring/column from the sensor) map losslessly: each valid point owns its own
pixel. Unorganised clouds get columns from the azimuth and rows from their laser ring when it
is known (a per-point ``ring`` field, or the file order of a ring-by-ring sweep such as a KITTI
``.bin``: :func:`rings_from_order`), else from the elevation angle (per-ring beam altitudes
when the profile has them, else a uniform field of view); where several points fall into one
pixel, the nearest owns it and the others stay addressable through ``pixel_row``/``pixel_col``
(they need labels too).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Optional

import numpy as np
import numpy.typing as npt

from .scan import Scan
from .sensors import SensorProfile


@dataclass(frozen=True)
class RangeProjection:
    """A range image and the point <-> pixel maps of one scan.

    Attributes:
        range_image: (H, W) float32 metres of each pixel's owner, 0 where empty.
        owner: (H, W) int64 index (file order) of the point that owns each pixel, -1 where empty.
        pixel_row, pixel_col: (N,) int32 pixel of every point, hidden points included; -1 for
            invalid points.
        lin: (N,) int64 flat pixel ``row * W + col`` of every point, -1 for invalid points.
    """

    range_image: npt.NDArray[np.float32]
    owner: npt.NDArray[np.int64]
    pixel_row: npt.NDArray[np.int32]
    pixel_col: npt.NDArray[np.int32]
    lin: npt.NDArray[np.int64]

    @property
    def shape(self) -> tuple[int, int]:
        return self.range_image.shape  # type: ignore[return-value]

    @property
    def filled(self) -> npt.NDArray[np.bool_]:
        """(H, W) True where a point owns the pixel."""
        return self.owner >= 0

    @property
    def projected(self) -> npt.NDArray[np.bool_]:
        """(N,) True for points that have a pixel (valid points)."""
        return self.pixel_row >= 0

    @property
    def owned_share(self) -> float:
        """Share of the projected points that own their pixel (1 for organised scans)."""
        return float(np.count_nonzero(self.owner >= 0)) / max(int(np.count_nonzero(self.lin >= 0)), 1)

    @property
    def is_owner(self) -> npt.NDArray[np.bool_]:
        """(N,) True for points that own their pixel (visible in the image)."""
        out = np.zeros(len(self.pixel_row), dtype=bool)
        out[self.owner[self.filled]] = True
        return out

    def image_of(self, values: npt.ArrayLike, fill: float = 0) -> np.ndarray:
        """Per-pixel image (H, W, ...) of per-point ``values`` (N, ...), taken from each pixel's owner."""
        values = np.asarray(values)
        out = np.full(self.shape + values.shape[1:], fill, dtype=values.dtype)
        mask = self.filled
        out[mask] = values[self.owner[mask]]
        return out

    def column_azimuths(self, points: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        """(W,) horizontal direction of each image column: the circular mean of atan2(y, x) of its
        points (radians, scan frame), NaN for an empty column; any column convention."""
        ok = self.filled
        own = points[self.owner[ok]]
        cols = np.nonzero(ok)[1]
        w = self.shape[1]
        az = np.arctan2(own[:, 1], own[:, 0])
        s, c = np.bincount(cols, np.sin(az), minlength=w), np.bincount(cols, np.cos(az), minlength=w)
        return np.where(np.bincount(cols, minlength=w) > 0, np.arctan2(s, c), np.nan)

    def points_in(self, pixel_mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
        """(N,) True for every projected point whose pixel lies in the (H, W) ``pixel_mask``."""
        out = np.zeros(len(self.pixel_row), dtype=bool)
        ok = self.projected
        out[ok] = pixel_mask[self.pixel_row[ok], self.pixel_col[ok]]
        return out


def spherical_pixels(
    points: npt.NDArray[np.float32], profile: SensorProfile, *, rows: Optional[int] = None,
    columns: Optional[int] = None, ranges: Optional[npt.NDArray[np.float32]] = None,
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int32]]:
    """Pixel (row, col) of each point (N, 3) from its elevation and azimuth, clamped to the image.

    Columns follow the SemanticKITTI reference: ``col = floor(0.5 (1 - atan2(y, x) / pi) W)``.
    Rows use the profile's per-ring altitudes (nearest beam, seen from each beam's origin when
    the profile has ``beam_heights_m``) or a uniform field of view.
    ``ranges`` (N,) may pass precomputed norms of ``points``.
    """
    h = rows or profile.rows
    w = columns or profile.columns
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = np.sqrt(x * x + y * y + z * z) if ranges is None else ranges
    with np.errstate(invalid="ignore", divide="ignore"):
        elev = np.degrees(np.arcsin(np.clip(z / np.maximum(r, np.float32(1e-9)), -1.0, 1.0)))
    col = np.floor(0.5 * (1.0 - np.arctan2(y, x) / np.pi) * w).astype(np.int32)
    np.clip(col, 0, w - 1, out=col)
    if profile.beam_altitudes_deg is not None and h == profile.rows:
        row = _nearest_beam(x, y, z, profile.beam_altitudes_deg, profile.beam_heights_m, elev)
    else:
        fov = profile.fov_up_deg - profile.fov_down_deg
        row = np.floor((1.0 - (elev - profile.fov_down_deg) / fov) * h).astype(np.int32)
    np.clip(row, 0, h - 1, out=row)
    return row, col


def _nearest_beam(x, y, z, altitudes_deg, heights_m, elev_deg) -> npt.NDArray[np.int32]:
    """Ring (0 = top) of the beam each point lies nearest to, in elevation seen from the beam's
    origin: beams sharing an origin height are searched together (a sorted search per height)."""
    alt = np.asarray(altitudes_deg, dtype=np.float64)
    heights = np.zeros(len(alt)) if heights_m is None else np.round(np.asarray(heights_m, dtype=np.float64), 3)
    d = np.sqrt(x * x + y * y)
    best = np.full(len(x), np.inf)
    row = np.zeros(len(x), np.int32)
    for hgt in np.unique(heights):
        rings = np.flatnonzero(heights == hgt)
        rings = rings[np.argsort(alt[rings])]  # ascending altitude
        e = elev_deg if hgt == 0 else np.degrees(np.arctan2(z - hgt, d))
        asc = alt[rings]
        k = np.clip(np.searchsorted(0.5 * (asc[1:] + asc[:-1]), e), 0, len(rings) - 1)
        err = np.abs(e - asc[k])
        better = err < best
        best = np.where(better, err, best)
        row = np.where(better, rings[k], row).astype(np.int32)
    return row


def row_shifts(points: npt.NDArray[np.float32], ring: np.ndarray, column: np.ndarray, valid: np.ndarray,
               rows: int, columns: int) -> npt.NDArray[np.int64]:
    """Column offset per ring that destaggers an organised scan (zeros for unstaggered data).

    RELLIS-3D's OS1-64 files store the rings in four groups about 12 columns apart, so one
    stored column is not one azimuth. The offset of ring ``r`` is the circular mean, over a
    subsample of its valid points, of (column implied by the azimuth - stored column), with
    the SemanticKITTI azimuth convention ``col = 0.5 (1 - atan2(y, x) / pi) W``; offsets are
    relative to ring 0's.

    Args:
        points: (N, 3) float32, sensor frame. ring, column: (N,) stored ring and column.
        valid: (N,) bool. rows, columns: image size.

    Returns:
        (rows,) int64: destaggered column = (column + shift[ring]) mod W.
    """
    step = next((s for s in (7, 11, 13, 17, 19, 23) if math.gcd(s, rows) == 1 and math.gcd(s, columns) == 1), 1)
    sel = np.flatnonzero(valid[::step]) * step
    if sel.size == 0:
        return np.zeros(rows, np.int64)
    p = points[sel]
    implied = 0.5 * (1.0 - np.arctan2(p[:, 1], p[:, 0]) / np.pi) * columns - 0.5
    phase = (implied - column[sel]) * (2 * np.pi / columns)
    r = ring[sel]
    c = np.bincount(r, np.cos(phase), minlength=rows)[:rows]
    s = np.bincount(r, np.sin(phase), minlength=rows)[:rows]
    off = np.arctan2(s, c) * (columns / (2 * np.pi))
    seen = (c != 0) | (s != 0)
    off = np.where(seen, off, off[seen][0] if seen.any() else 0.0)  # rings without returns: no shift
    rel = np.rint(off - off[0]).astype(np.int64)
    return (rel + columns // 2) % columns - columns // 2


def rings_from_order(points: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_], rows: int) -> Optional[npt.NDArray[np.int32]]:
    """Laser ring of every point of a file stored ring by ring (KITTI ``.bin``), or None.

    Such a file holds each laser's full turn in turn: the azimuth, measured from the first
    point's, rises along the file and drops back by more than half a turn exactly ``rows - 1``
    times, once per new ring (a ring that starts a little before the first point's azimuth
    drops a few points in: those few take the previous row). Anything else (firing-order
    Velodyne files, shuffled or merged clouds) gives None.

    Args:
        points: (N, 3) float32. valid: (N,) bool. rows: expected number of rings.
    Returns:
        (N,) int32 ring per point in file order of the rings (-1 for invalid points), or None.
    """
    idx = np.flatnonzero(valid)
    if len(idx) < 4 * rows:
        return None
    az = np.arctan2(points[idx, 1], points[idx, 0])
    az = np.mod(az - az[0], 2 * np.pi)
    step = np.diff(az)
    drop = step < -np.pi
    if int(drop.sum()) != rows - 1:
        return None
    # Within a ring the azimuth must advance steadily (a random order rises only half the time).
    if np.mean(step[~drop] > -0.05) < 0.95:
        return None
    ring = np.full(len(points), -1, np.int32)
    ring[idx] = np.concatenate([[0], np.cumsum(drop)]).astype(np.int32)
    return ring


def rows_of_rings(points: npt.NDArray[np.float32], ring: np.ndarray, valid: npt.NDArray[np.bool_], rows: int) -> Optional[npt.NDArray[np.int32]]:
    """Image row of every valid point from its ring: rings ranked by mean elevation, highest at
    row 0 (whatever the numbering: Velodyne drivers count from the bottom or interleave).
    None unless there are exactly ``rows`` rings. Invalid points get -1."""
    idx = np.flatnonzero(valid & (ring >= 0))
    if len(idx) == 0:
        return None
    ids, inverse = np.unique(ring[idx], return_inverse=True)
    if len(ids) != rows:
        return None
    p = points[idx]
    elev = np.arcsin(np.clip(p[:, 2] / np.maximum(np.linalg.norm(p, axis=1), 1e-9), -1.0, 1.0))
    mean = np.bincount(inverse, elev, minlength=rows) / np.bincount(inverse, minlength=rows)
    rank = np.empty(rows, np.int32)
    rank[np.argsort(-mean, kind="stable")] = np.arange(rows, dtype=np.int32)
    out = np.full(len(points), -1, np.int32)
    out[idx] = rank[inverse]
    return out


def image_columns(scan: Scan, profile: Optional[SensorProfile] = None, *, min_fill: float = 0.85) -> int:
    """Range-image width for a scan: the profile's, halved while a sparse unorganised cloud
    (e.g. a subsampled one) would fill less than ``min_fill`` of the pixels. A grid read off the
    scan's own points (``SensorProfile.elevation_grid``) is sized by them already."""
    profile = profile or scan.sensor
    w = profile.columns
    if scan.organized or profile.elevation_grid:
        return w
    while w > 256 and scan.num_valid < min_fill * profile.rows * w:
        w //= 2
    return w


# Organised scans in a profile's standard layout share one pixel map per destagger shift set:
# (layout, H, W, N, shifts) -> (pixel of every file slot, slot shown in every pixel).
_LAYOUT_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_LAYOUT_LOCK = threading.Lock()


def _layout_slots(n: int, profile: SensorProfile) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(ring, column) of every file slot in the profile's organised layout, or None."""
    idx = np.arange(n, dtype=np.int64)
    if profile.organization == "column_major":
        return idx % profile.rows, idx // profile.rows
    if profile.organization == "row_major":
        return idx // profile.columns, idx % profile.columns
    return None


def _is_standard_layout(scan: Scan, profile: SensorProfile) -> bool:
    """True when the scan's ring/column follow the profile's organisation (checked on a sample)."""
    n = len(scan)
    if n != profile.points_per_scan or profile.organization is None:
        return False
    probe = np.unique(np.linspace(0, n - 1, 257).astype(np.int64))
    ring, col = _layout_slots(n, profile)  # type: ignore[misc]
    return bool(np.array_equal(scan.ring[probe], ring[probe]) and np.array_equal(scan.column[probe], col[probe]))


def _slot_grid(ring: np.ndarray, column: np.ndarray, shifts: np.ndarray, h: int, w: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (row * W + col) of every slot and the slot of every pixel (-1: none), destaggered."""
    col = np.take(shifts, ring)
    col += column
    col %= w
    lin = ring.astype(np.int64) * w + col
    slot = np.full(h * w, -1, dtype=np.int64)
    slot[lin] = np.arange(len(lin))
    return lin, slot


def _organized_grid(scan: Scan, profile: SensorProfile, h: int, w: int) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(lin, slot) of an organised scan whose (ring, column) give every point its own pixel, else None."""
    shifts = row_shifts(scan.points, scan.ring, scan.column, scan.valid, h, w)
    if _is_standard_layout(scan, profile):
        key = (profile.organization, h, w, len(scan), shifts.tobytes())
        with _LAYOUT_LOCK:
            hit = _LAYOUT_CACHE.get(key)
        if hit is None:
            hit = _slot_grid(*_layout_slots(len(scan), profile), shifts, h, w)  # type: ignore[misc]
            for a in hit:
                a.flags.writeable = False  # shared between scans
            with _LAYOUT_LOCK:
                if len(_LAYOUT_CACHE) >= 8:
                    _LAYOUT_CACHE.pop(next(iter(_LAYOUT_CACHE)))
                _LAYOUT_CACHE[key] = hit
        return hit
    if len(np.unique(scan.ring.astype(np.int64) * w + scan.column)) == len(scan):
        return _slot_grid(scan.ring, scan.column, shifts, h, w)
    return None  # two points share a (ring, column): treat the cloud as unorganised


def project(scan: Scan, profile: Optional[SensorProfile] = None, *, rows: Optional[int] = None,
            columns: Optional[int] = None) -> RangeProjection:
    """Project ``scan`` into a range image: the one grid that calibration, SAM and the app share.

    Organised scans use their ring/column grid, destaggered (``row_shifts``) so that every
    column is one azimuth: one point per pixel, only rotated per ring. Unorganised clouds are
    projected spherically, ``image_columns`` wide unless ``columns`` says otherwise; when their
    rings are known (``scan.ring``, or :func:`rings_from_order`) the rows come from the rings.
    """
    profile = profile or scan.sensor
    h = rows or profile.rows
    w = columns or image_columns(scan, profile)
    n = len(scan)
    valid = scan.valid
    rng = np.sqrt(np.einsum("ij,ij->i", scan.points, scan.points)).astype(np.float32)
    grid = None
    if (scan.organized and (h, w) == (profile.rows, profile.columns)
            and int(scan.ring.max()) < h and int(scan.column.max()) < w):
        grid = _organized_grid(scan, profile, h, w)
    if grid is not None:
        lin_all, slot = grid
        owner = np.where(valid[np.maximum(slot, 0)] & (slot >= 0), slot, -1)
        lin = np.where(valid, lin_all, -1)
    else:
        idx = np.flatnonzero(valid)
        r, c = spherical_pixels(scan.points[idx], profile, rows=h, columns=w, ranges=rng[idx])
        if h == profile.rows and not profile.elevation_grid:
            ring = scan.ring if scan.ring is not None else rings_from_order(scan.points, valid, h)
            ring_rows = rows_of_rings(scan.points, ring, valid, h) if ring is not None else None
            if ring_rows is not None:
                r = ring_rows[idx]
        lin = np.full(n, -1, dtype=np.int64)
        lin[idx] = r.astype(np.int64) * w + c
        # Far to near: with sequential fancy assignment the nearest point is written last and wins.
        order = np.argsort(-rng[idx])
        owner = np.full(h * w, -1, dtype=np.int64)
        owner[lin[idx][order]] = idx[order]
    pixel_row = np.where(lin >= 0, lin // w, -1).astype(np.int32)
    pixel_col = np.where(lin >= 0, lin % w, -1).astype(np.int32)
    owner = owner.reshape(h, w)
    range_image = np.zeros((h, w), dtype=np.float32)
    filled = owner >= 0
    range_image[filled] = rng[owner[filled]]
    return RangeProjection(range_image=range_image, owner=owner, pixel_row=pixel_row, pixel_col=pixel_col, lin=lin)
