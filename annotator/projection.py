"""Spherical projection of a scan into a range image, keeping the pixel of every point.

Organised scans (ring/column from the sensor) map losslessly: each valid point owns its own
pixel. Unorganised clouds get rows from the elevation angle (per-ring beam altitudes when the
profile has them, else a uniform field of view) and columns from the azimuth; where several
points fall into one pixel, the nearest owns it and the others stay addressable through
``pixel_row``/``pixel_col`` (they need labels too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import numpy.typing as npt

from .io import Scan
from .sensors import SensorProfile


@dataclass(frozen=True)
class RangeProjection:
    """A range image and the point <-> pixel maps of one scan.

    Attributes:
        range_image: (H, W) float32 metres of each pixel's owner, 0 where empty.
        owner: (H, W) int64 index (file order) of the point that owns each pixel, -1 where empty.
        pixel_row, pixel_col: (N,) int32 pixel of every point, hidden points included; -1 for
            invalid points.
    """

    range_image: npt.NDArray[np.float32]
    owner: npt.NDArray[np.int64]
    pixel_row: npt.NDArray[np.int32]
    pixel_col: npt.NDArray[np.int32]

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
    Rows use the profile's per-ring altitudes (nearest beam) or a uniform field of view.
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
        # Beams are listed top to bottom; search on ascending altitudes, then flip.
        asc = np.asarray(profile.beam_altitudes_deg[::-1], dtype=np.float64)
        edges = 0.5 * (asc[1:] + asc[:-1])
        row = (h - 1 - np.searchsorted(edges, elev)).astype(np.int32)
    else:
        fov = profile.fov_up_deg - profile.fov_down_deg
        row = np.floor((1.0 - (elev - profile.fov_down_deg) / fov) * h).astype(np.int32)
    np.clip(row, 0, h - 1, out=row)
    return row, col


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


def image_columns(scan: Scan, profile: Optional[SensorProfile] = None, *, min_fill: float = 0.85) -> int:
    """Range-image width for a scan: the profile's, halved while a sparse unorganised cloud
    (e.g. a subsampled one) would fill less than ``min_fill`` of the pixels."""
    profile = profile or scan.sensor
    w = profile.columns
    if scan.organized:
        return w
    while w > 256 and scan.num_valid < min_fill * profile.rows * w:
        w //= 2
    return w


def project(scan: Scan, profile: Optional[SensorProfile] = None, *, rows: Optional[int] = None,
            columns: Optional[int] = None) -> RangeProjection:
    """Project ``scan`` into a range image; organised scans use their ring/column grid directly.

    Organised grids are destaggered (``row_shifts``) so that every column is one azimuth: the
    mapping stays one point per pixel, only rotated per ring.
    """
    profile = profile or scan.sensor
    h = rows or profile.rows
    w = columns or profile.columns
    n = len(scan)
    valid = scan.valid
    rng = np.linalg.norm(scan.points, axis=1).astype(np.float32)
    pixel_row = np.full(n, -1, dtype=np.int32)
    pixel_col = np.full(n, -1, dtype=np.int32)
    idx = np.flatnonzero(valid)

    if scan.organized and (h, w) == (profile.rows, profile.columns) and scan.ring.max() < h and scan.column.max() < w:
        shifts = row_shifts(scan.points, scan.ring, scan.column, valid, h, w)
        pixel_row[idx] = scan.ring[idx]
        pixel_col[idx] = (scan.column[idx] + shifts[scan.ring[idx]]) % w
        owner = np.full(h * w, -1, dtype=np.int64)
        owner[pixel_row[idx].astype(np.int64) * w + pixel_col[idx]] = idx
    else:
        r, c = spherical_pixels(scan.points[idx], profile, rows=h, columns=w, ranges=rng[idx])
        pixel_row[idx], pixel_col[idx] = r, c
        lin = r.astype(np.int64) * w + c
        # Far to near: with sequential fancy assignment the nearest point is written last and wins.
        order = np.argsort(-rng[idx])
        owner = np.full(h * w, -1, dtype=np.int64)
        owner[lin[order]] = idx[order]
    owner = owner.reshape(h, w)
    range_image = np.zeros((h, w), dtype=np.float32)
    filled = owner >= 0
    range_image[filled] = rng[owner[filled]]
    return RangeProjection(range_image=range_image, owner=owner, pixel_row=pixel_row, pixel_col=pixel_col)
