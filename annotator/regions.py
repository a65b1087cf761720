"""Geometric regions on a range image: ground, and the depth-connected region around a click.

Pure numpy + OpenCV, vectorised (loops run over image rows or a handful of labels, never over
pixels). Everything works on a :class:`~annotator.core.projection.RangeProjection` and the scan's
(N, 3) points; images are (H, W) with row 0 at the top, and columns wrap round the 360-degree
seam (column W - 1 neighbours column 0).

- :func:`ground_pixels`: a column-wise scan from the lowest row up, each pixel compared with
  the last ground pixel below it (a slope test that steps over objects standing on the ground),
  then a horizontal majority vote.
- :func:`depth_links`: the Bogoslavskyi-Stachniss angle criterion between 4-neighbours.
- :func:`label_components`: connected components of those links, joined across the seam.
- :func:`mask_components`: connected components of a plain mask, joined across the seam.
- :func:`region_labels`: every pixel's segment (once per scan); :func:`connected_region`: the
  region around one seed pixel (ground excluded unless the seed is on ground, then the
  connected ground component).
- :func:`surface_features` and :func:`similar_regions`: per-pixel normals (and reflectivity),
  and the regions of like surface grown from a seed pixel, one per tolerance.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import cv2
import numpy as np
import numpy.typing as npt

from .core.errors import AnnotatorError
from .core.projection import RangeProjection

BoolImage = npt.NDArray[np.bool_]


def _check_points(projection: RangeProjection, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise AnnotatorError(f"points must be (N, 3), got shape {points.shape}")
    if len(points) != len(projection.pixel_row):
        raise AnnotatorError(f"{len(points)} points but the projection maps {len(projection.pixel_row)}")
    return points


def estimate_sensor_height(z: np.ndarray, filled: np.ndarray) -> float:
    """Height of the sensor over the ground: minus the median z of the lowest return per column.

    The lowest beam of a column usually hits the ground right around the vehicle; columns whose
    lowest return is an object or a wall only raise the median a little.
    """
    h, w = filled.shape
    any_col = filled.any(axis=0)
    if not any_col.any():
        return 0.0
    lowest = h - 1 - np.argmax(filled[::-1], axis=0)  # last filled row of each column
    cols = np.flatnonzero(any_col)
    return float(-np.median(z[lowest[cols], cols]))


def ground_pixels(
    projection: RangeProjection,
    points: npt.ArrayLike,
    *,
    max_slope_deg: float = 20.0,
    tolerance_m: float = 0.03,
    min_step_m: float = 0.05,
    max_rise_m: float = 0.1,
    far_slope_deg: float = 2.0,
    sensor_height: Optional[float] = None,
    vote_width: int = 9,
) -> BoolImage:
    """(H, W) bool: pixels whose owner lies on the ground.

    Each column is walked from its lowest row up, keeping the last ground point (horizontal
    distance ``d_g``, height ``z_g``), which starts under the sensor at (0, -sensor_height). A
    pixel is ground when it lies at least ``min_step_m`` farther out than that point and within
    ``|dz| <= tan(max_slope) * dd + tolerance`` of its height: slopes and hills pass, vertical
    faces (cars, trunks, walls: no gain in distance) fail, and ground seen again behind an
    object still passes because it is compared with the ground in front, not with the object.
    On rows finer than the step (``fine_rows``: a wide vertical field of view near the sensor), a
    pixel within ``min_step_m`` of the last ground point and within ``tolerance_m`` of its height
    is that ground too, without moving it, so the rows of a wall never climb it.
    Past such an object (a non-ground return since the last ground pixel) the allowed rise is
    capped at ``max_rise + tan(far_slope) * dd``, so tree crowns and bushes far behind the last
    ground pixel do not pass as a slope. A horizontal majority vote over ``vote_width`` columns
    then removes isolated decisions.

    The defaults were chosen on RELLIS-3D 000104 (``bench/regions.py``; ``bench/RESULTS.md``).

    Args:
        projection: the scan's range image (H, W).
        points: (N, 3) scan coordinates in the sensor frame (z up), file order.
        sensor_height: metres above the ground; default: estimated from the lowest returns.
    Returns:
        (H, W) bool, False on empty pixels.
    """
    if not 0.0 < max_slope_deg < 90.0:
        raise AnnotatorError(f"max_slope_deg must lie in (0, 90), not {max_slope_deg}")
    points = _check_points(projection, np.asarray(points))
    filled = projection.filled
    h, w = filled.shape
    own = projection.owner[filled]
    dist = np.zeros((h, w), np.float32)
    z = np.zeros((h, w), np.float32)
    dist[filled] = np.hypot(points[own, 0], points[own, 1])
    z[filled] = points[own, 2]
    height = estimate_sensor_height(z, filled) if sensor_height is None else float(sensor_height)
    slope = math.tan(math.radians(max_slope_deg))
    far = math.tan(math.radians(far_slope_deg))
    d_g = np.zeros(w, np.float32)
    z_g = np.full(w, -height, np.float32)
    blocked = np.zeros(w, bool)  # a non-ground return lies between the pixel and the last ground
    fine = fine_rows(dist, z, filled, height, min_step_m)
    ground = np.zeros((h, w), bool)
    dd, dz, lim, cap = (np.empty(w, np.float32) for _ in range(4))
    for r in range(h - 1, -1, -1):  # bottom row first; vectorised over the columns
        np.subtract(dist[r], d_g, out=dd)
        np.multiply(dd, np.float32(slope), out=lim)
        np.multiply(dd, np.float32(far), out=cap)
        cap += np.float32(max_rise_m)
        np.minimum(lim, cap, out=cap)
        np.copyto(lim, cap, where=blocked)
        lim += np.float32(tolerance_m)
        np.subtract(z[r], z_g, out=dz)
        np.abs(dz, out=dz)
        step = (dz <= lim) & (dd >= min_step_m)  # empty pixels (distance 0) never pass
        np.copyto(ground[r], step)
        if fine[r]:  # within the step of the last ground point and level with it is that ground
            ground[r] |= filled[r] & (np.abs(dd) < min_step_m) & (dz <= tolerance_m)
        np.copyto(d_g, dist[r], where=step)  # only a step out moves the ground point: a wall never climbs
        np.copyto(z_g, z[r], where=step)
        blocked |= filled[r]
        blocked &= ~ground[r]
    if vote_width > 1 and w > 1:
        ground = _row_majority(ground, filled, vote_width)
    return ground


def fine_rows(dist: np.ndarray, z: np.ndarray, filled: BoolImage, height: float, min_step_m: float
              ) -> npt.NDArray[np.bool_]:
    """(H,) bool: rows whose beams step out less than ``min_step_m`` from the row below on flat
    ground ``height`` under the sensor (``d = height / tan(-elevation)``, so a step of
    ``spacing * height / sin^2(elevation)``), from each row's median elevation. Spinning sensors'
    rows below the horizon step out decimetres; an OS0-128's near 45 degrees down, 4 cm."""
    with np.errstate(invalid="ignore", divide="ignore"):
        elevation = np.where(filled, np.arctan2(z, dist), np.nan)
        rows = filled.any(axis=1)
        median = np.full(len(rows), np.nan)
        median[rows] = np.nanmedian(elevation[rows], axis=1)
        spacing = np.abs(np.diff(median, append=np.nan))  # to the row below
        spacing = np.where(np.isnan(spacing), np.abs(np.diff(median, prepend=np.nan)), spacing)
        step = spacing * height / np.sin(median) ** 2
        return (median < 0) & (step < min_step_m)


def _row_majority(mask: BoolImage, filled: BoolImage, width: int) -> BoolImage:
    """Majority of ``mask`` among the filled pixels of a ``width``-column window (wrapping)."""
    pad = min(width // 2, mask.shape[1] - 1)
    kernel = np.ones((1, 2 * pad + 1), np.float32)
    wrap = lambda a: cv2.copyMakeBorder(a.astype(np.float32), 0, 0, pad, pad, cv2.BORDER_WRAP)  # noqa: E731
    votes = cv2.filter2D(wrap(mask & filled), -1, kernel, borderType=cv2.BORDER_CONSTANT)[:, pad:-pad]
    count = cv2.filter2D(wrap(filled), -1, kernel, borderType=cv2.BORDER_CONSTANT)[:, pad:-pad]
    return filled & (2 * votes > count)


def close_holes(valid: BoolImage, max_hole: int = 2, *, wrap: bool = True) -> tuple[BoolImage, np.ndarray, np.ndarray]:
    """The small holes of a range image and the pixel each one copies.

    Runs of at most ``max_hole`` empty pixels with filled pixels on both sides close with the
    nearer side's value (the left/upper one on ties), along rows first (across the seam with
    ``wrap``), then along columns.

    Args:
        valid: (H, W) bool, True where a point owns the pixel.
    Returns:
        ``(holes, rows, cols)``: (H, W) bool pixels that close, and (K,) source row and column
        of each (in ``np.nonzero(holes)`` order); close an image with
        ``img[holes] = img[rows, cols]``.
    """
    valid = np.asarray(valid, bool)
    h, w = valid.shape
    if max_hole <= 0:
        return np.zeros_like(valid), np.zeros(0, np.intp), np.zeros(0, np.intp)
    step_h, fill_h = _nearest_filled(valid, max_hole, axis=1, wrap=wrap)
    after = valid | fill_h
    step_v, fill_v = _nearest_filled(after, max_hole, axis=0, wrap=False)
    holes = fill_h | fill_v
    rows, cols = np.nonzero(holes)
    horiz = fill_h[rows, cols]
    src_r = np.where(horiz, rows, rows + step_v[rows, cols])
    # A vertical source may itself be a pixel closed along its row: follow it to its own source.
    src_c = (cols + np.where(horiz | fill_h[src_r, cols], step_h[src_r, cols], 0)) % w
    return holes, src_r, src_c


def _nearest_filled(valid: BoolImage, max_hole: int, *, axis: int, wrap: bool) -> tuple[np.ndarray, BoolImage]:
    """Signed offset along ``axis`` from each empty pixel to the nearer filled pixel, and
    whether the pixel lies in a run of at most ``max_hole`` empty pixels closed on both sides.
    A loop over offsets 1..max_hole, vectorised over the image."""
    n = valid.shape[axis]

    def shifted(k: int) -> BoolImage:  # valid at index + k along the axis (False past the ends)
        if wrap:
            return np.roll(valid, -k, axis=axis)
        out = np.zeros_like(valid)
        src = [slice(None)] * 2
        dst = [slice(None)] * 2
        if abs(k) < n:
            src[axis] = slice(k, None) if k > 0 else slice(None, n + k)
            dst[axis] = slice(None, n - k) if k > 0 else slice(-k, None)
            out[tuple(dst)] = valid[tuple(src)]
        return out

    before = np.zeros(valid.shape, np.int16)  # distance to the filled pixel before (0: none within reach)
    after = np.zeros(valid.shape, np.int16)
    for k in range(max_hole, 0, -1):  # nearest wins: written last
        before[shifted(-k)] = k
        after[shifted(k)] = k
    fill = ~valid & (before > 0) & (after > 0) & (before + after - 1 <= max_hole)
    step = np.where(before <= after, -before, after).astype(np.intp)
    return step, fill


def row_elevation_steps(projection: RangeProjection, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(H - 1,) angle in radians between the beams of rows r and r + 1.

    From the mean elevation of each row's owner points; rows without points are interpolated
    and a degenerate result falls back to the mean step over the image.
    """
    points = _check_points(projection, np.asarray(points))
    filled = projection.filled
    h = filled.shape[0]
    if h < 2:
        return np.zeros(0)
    row_of, _ = np.nonzero(filled)
    z = points[projection.owner[filled], 2].astype(np.float64)
    elev = np.arcsin(np.clip(z / np.maximum(projection.range_image[filled], 1e-9), -1.0, 1.0))
    count = np.bincount(row_of, minlength=h)
    have = count > 0
    if have.sum() < 2:
        return np.full(h - 1, math.radians(0.5))
    row_elev = np.bincount(row_of, elev, minlength=h) / np.maximum(count, 1)
    rows = np.arange(h)
    row_elev = np.interp(rows, rows[have], row_elev[have])
    steps = np.abs(np.diff(row_elev))
    mean = abs(row_elev[have][-1] - row_elev[have][0]) / max(1, rows[have][-1] - rows[have][0])
    return np.where(steps > 1e-5, steps, max(mean, 1e-4))


def depth_links(
    range_image: npt.NDArray[np.float32],
    valid: BoolImage,
    row_steps: npt.ArrayLike,
    *,
    angle_deg: float = 5.0,
    wrap: bool = True,
) -> tuple[BoolImage, BoolImage]:
    """Bogoslavskyi-Stachniss links between 4-neighbouring pixels.

    For neighbours with ranges d1 >= d2 and beam angle psi between them, the angle
    beta = atan2(d2 sin psi, d1 - d2 cos psi) is large on one surface and small across a depth
    jump; they link when beta > ``angle_deg``.

    Args:
        range_image: (H, W) metres. valid: (H, W) bool.
        row_steps: (H - 1,) beam angle in radians between rows r and r + 1.
        wrap: link column W - 1 with column 0 (360-degree scans).
    Returns:
        ``(right, down)``: (H, W) bool, pixel (r, c) linked with (r, c + 1 mod W) (the last
        column is False without ``wrap``); (H - 1, W) bool, (r, c) linked with (r + 1, c).
    """
    h, w = range_image.shape
    right = valid & np.roll(valid, -1, axis=1) & _linked(range_image, np.roll(range_image, -1, axis=1),
                                                          _min_ratio(2 * math.pi / w, angle_deg))
    if not wrap:
        right[:, -1] = False
    k = _min_ratio(np.asarray(row_steps, dtype=np.float64).reshape(-1, 1), angle_deg).astype(np.float32)
    down = valid[:-1] & valid[1:] & _linked(range_image[:-1], range_image[1:], k)
    return right, down


def ratio_links(range_image: npt.NDArray[np.float32], valid: BoolImage, min_ratio: float = 0.9, *,
                wrap: bool = True) -> tuple[BoolImage, BoolImage]:
    """Links between 4-neighbours whose ranges differ by less than a share: near / far > ``min_ratio``.

    Looser than :func:`depth_links` on surfaces seen at a grazing angle and in foliage, where
    neighbouring returns scatter in depth; returned as ``(right, down)`` like it.
    """
    right = valid & np.roll(valid, -1, axis=1) & _linked(range_image, np.roll(range_image, -1, axis=1), min_ratio)
    if not wrap:
        right[:, -1] = False
    down = valid[:-1] & valid[1:] & _linked(range_image[:-1], range_image[1:], min_ratio)
    return right, down


def _min_ratio(psi, angle_deg: float):
    """Smallest near/far range ratio with beta > angle: beta = atan2(d2 sin psi, d1 - d2 cos psi)
    exceeds theta exactly when d2 / d1 > tan(theta) / (sin psi + tan(theta) cos psi)."""
    t = math.tan(math.radians(angle_deg))
    return t / (np.sin(psi) + t * np.cos(psi))


def _linked(a: np.ndarray, b: np.ndarray, min_ratio) -> BoolImage:
    return np.minimum(a, b) > min_ratio * np.maximum(a, b)


def label_components(nodes: BoolImage, right: BoolImage, down: BoolImage) -> npt.NDArray[np.int32]:
    """(H, W) int32 component id per pixel (0 outside ``nodes``), ids 1..K.

    Links are edges of a 4-neighbour graph: ``right`` (H, W) joins (r, c) with (r, c + 1 mod W),
    ``down`` (H - 1, W) joins (r, c) with (r + 1, c); only links between two nodes count. Solved
    with one OpenCV labelling of a (2H - 1, 2W) grid that holds the nodes at even positions and
    the links between them, then a merge of the labels joined across the seam.
    """
    h, w = nodes.shape
    right = right & nodes & np.roll(nodes, -1, axis=1)
    down = down & nodes[:-1] & nodes[1:]
    grid = np.zeros((2 * h - 1, 2 * w), np.uint8)
    grid[::2, ::2] = nodes
    grid[::2, 1::2] = right  # the last column holds the seam links: joined below
    grid[1::2, ::2] = down
    n, lab = cv2.connectedComponents(grid, connectivity=4, ltype=cv2.CV_32S)
    labels = lab[::2, ::2].copy()
    seam = right[:, -1]
    if seam.any():
        parent = np.arange(n)
        for a, b in {(int(x), int(y)) for x, y in zip(labels[seam, -1], labels[seam, 0])}:
            ra, rb = _find(parent, a), _find(parent, b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
        _, dense = np.unique(_roots(parent), return_inverse=True)
        labels = dense.astype(np.int32)[labels]  # label 0 (background) stays 0: its root is 0
    return labels


def _find(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = int(parent[i])
    return i


def _roots(parent: np.ndarray) -> np.ndarray:
    """Roots of every entry of a union-find array by pointer jumping (vectorised)."""
    roots = parent.copy()
    while True:
        nxt = roots[roots]
        if np.array_equal(nxt, roots):
            return roots
        roots = nxt


def mask_components(mask: BoolImage, *, connectivity: int = 8, wrap: bool = True) -> npt.NDArray[np.int32]:
    """(H, W) int32 connected components of a plain (H, W) bool mask, ids 1..K, 0 outside;
    with ``wrap``, components touching across the 360-degree seam are one."""
    if connectivity not in (4, 8):
        raise AnnotatorError(f"connectivity must be 4 or 8, not {connectivity}")
    mask = np.asarray(mask, bool)
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=connectivity, ltype=cv2.CV_32S)
    if not wrap or n <= 2 or mask.shape[1] < 2:
        return labels
    left, right = labels[:, 0], labels[:, -1]
    pairs = [(right, left)]
    if connectivity == 8:
        pairs += [(right[:-1], left[1:]), (right[1:], left[:-1])]
    parent = np.arange(n)
    for a_col, b_col in pairs:
        both = (a_col > 0) & (b_col > 0)
        for a, b in {(int(x), int(y)) for x, y in zip(a_col[both], b_col[both])}:
            ra, rb = _find(parent, a), _find(parent, b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    _, dense = np.unique(_roots(parent), return_inverse=True)
    return dense.astype(np.int32)[labels]


def region_labels(
    projection: RangeProjection,
    points: npt.ArrayLike,
    exclude: Optional[BoolImage] = None,
    *,
    angle_deg: float = 5.0,
    max_hole: int = 2,
    wrap: bool = True,
) -> npt.NDArray[np.int32]:
    """(H, W) int32 segment id of every pixel: what :func:`connected_region` returns, for all
    seeds at once (compute once per scan, then ``labels == labels[r, c]`` per click; 0 = empty).

    Off ``exclude`` (default: :func:`ground_pixels`), segments are components over
    Bogoslavskyi-Stachniss links (:func:`depth_links`, ``angle_deg``; 5 degrees, chosen on
    RELLIS-3D 000104 where foliage falls apart at the usual 10, see bench/regions.py) among the pixels outside
    ``exclude``: an object stops at depth jumps and where it stands on the ground. On
    ``exclude``, they are its plain 4-connected components (the ground patches). Holes of up to
    ``max_hole`` empty pixels are bridged and belong to the segment around them.

    Args:
        projection: the scan's range image (H, W).
        points: (N, 3) scan coordinates, file order.
        exclude: (H, W) bool, or None for the scan's ground.
    """
    h, w = projection.shape
    if exclude is None:
        exclude = ground_pixels(projection, points)
    exclude = np.asarray(exclude, bool)
    if exclude.shape != (h, w):
        raise AnnotatorError(f"exclude mask is {exclude.shape}, the range image {(h, w)}")
    holes, hr, hc = close_holes(projection.filled, max_hole, wrap=wrap)
    valid = projection.filled | holes
    ex = exclude & projection.filled
    ex[holes] = exclude[hr, hc] & projection.filled[hr, hc]
    rng = projection.range_image.copy()
    rng[holes] = projection.range_image[hr, hc]
    right, down = depth_links(rng, valid, row_elevation_steps(projection, points), angle_deg=angle_deg, wrap=wrap)
    objects = label_components(valid & ~ex, right, down)
    ground = mask_components(ex, connectivity=4, wrap=wrap)
    return np.where(ground > 0, ground + objects.max(), objects).astype(np.int32)


def segment_extents(segments: npt.NDArray[np.int32], projection: RangeProjection,
                    points: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """(S + 1,) metres: the diagonal of each segment's 3D bounding box over its filled pixels' points
    (0 for a segment without one): a car or a person spans a few metres, a wall or a tree line tens."""
    pts = _check_points(projection, points)
    filled = projection.filled & (segments > 0)
    ids = segments[filled]
    xyz = pts[projection.owner[filled]].astype(np.float64)
    n = int(segments.max()) + 1
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, ids, xyz)
    np.maximum.at(hi, ids, xyz)
    diag = np.sqrt(((hi - lo) ** 2).sum(1))
    return np.where(np.isfinite(diag), diag, 0.0).astype(np.float32)


def connected_region(
    projection: RangeProjection,
    points: npt.ArrayLike,
    seed: tuple[int, int],
    exclude: Optional[BoolImage] = None,
    **options,
) -> BoolImage:
    """(H, W) bool: the depth-connected region of the range image around ``seed``.

    The seed's segment of :func:`region_labels` (same ``exclude`` and ``options``): off the
    ground, the object surface reached without crossing a depth jump or the ground; on the
    ground, the connected ground patch holding the seed.

    Args:
        projection: the scan's range image (H, W).
        points: (N, 3) scan coordinates, file order.
        seed: (row, col) of a filled pixel.
        exclude: (H, W) bool, or None for the scan's ground.
    """
    h, w = projection.shape
    r, c = (int(v) for v in seed)
    if not (0 <= r < h and 0 <= c < w):
        raise AnnotatorError(f"seed pixel ({r}, {c}) lies outside the {h}x{w} range image")
    if not projection.filled[r, c]:
        raise AnnotatorError(f"seed pixel ({r}, {c}) is empty (no point projects there)")
    labels = region_labels(projection, points, exclude, **options)
    return labels == labels[r, c]


def surface_features(projection: RangeProjection, normals: npt.NDArray[np.float32], normals_ok: BoolImage,
                     reflectivity: Optional[npt.ArrayLike] = None, *, reflectivity_weight: float = 0.2,
                     smooth: int = 5) -> npt.NDArray[np.float32]:
    """(H, W, C) float32 per-pixel surface description for :func:`similar_regions`.

    Channels: the unit normal facing the sensor (``normals`` (3, H, W) with ``normals_ok``,
    e.g. ``calibration.range_image_normals``: any sensor has them) and, when ``reflectivity``
    (N,) is given, its log scaled so one robust standard deviation is ``reflectivity_weight``
    (0.2: about the normal difference of an 11-degree turn; chosen on RELLIS-3D 000104). Each channel is averaged over ``smooth`` x ``smooth``
    pixels with a normal against per-return noise, so the normals of rough surfaces (foliage)
    shrink towards 0 and resemble each other. Empty pixels are 0.
    """
    filled = projection.filled
    have = filled & normals_ok
    channels = [normals[k] for k in range(3)]
    if reflectivity is not None:
        refl = np.asarray(reflectivity, np.float64)[np.where(filled, projection.owner, 0)]
        good = filled & np.isfinite(refl) & (refl > 0)
        if good.sum() > 100:
            log = np.log(np.where(good, refl, 1.0))
            med = float(np.median(log[good]))
            mad = float(np.median(np.abs(log[good] - med))) * 1.4826 or 1.0
            channels.append(np.where(good, (log - med) / mad * reflectivity_weight, 0).astype(np.float32))
    weight = cv2.blur(have.astype(np.float32), (smooth, smooth), borderType=cv2.BORDER_REPLICATE)
    out = np.stack([cv2.blur(np.where(have, ch, 0).astype(np.float32), (smooth, smooth),
                             borderType=cv2.BORDER_REPLICATE) for ch in channels], axis=-1)
    out /= np.maximum(weight, 1e-6)[..., None]
    out[~filled] = 0
    return out


def similar_regions(features: npt.NDArray[np.float32], seed: tuple[int, int], tolerances: Sequence[float],
                    allowed: BoolImage, right: BoolImage, down: BoolImage, *, patch: int = 2) -> list[BoolImage]:
    """(H, W) bool per tolerance: the pixels of ``allowed`` reached from ``seed`` through pixels whose
    :func:`surface_features` lie within that tolerance (Euclidean) of the seed's.

    The seed's features are the mean over the allowed pixels of the (2 patch + 1)^2 patch around
    it; steps go between 4-neighbours joined by ``right`` / ``down`` (as in :func:`label_components`).
    One-pixel holes inside a region are filled. All empty when the seed is not allowed.
    """
    r, c = seed
    h, w = allowed.shape
    if not allowed[r, c]:
        return [np.zeros((h, w), bool) for _ in tolerances]
    rows = slice(max(0, r - patch), min(h, r + patch + 1))
    cols = np.arange(c - patch, c + patch + 1) % w
    near = allowed[rows][:, cols]
    reference = features[rows][:, cols][near].mean(axis=0)
    diff = features - reference.astype(np.float32)
    distance = np.einsum("hwc,hwc->hw", diff, diff)
    out = []
    for tolerance in tolerances:
        close = allowed & (distance <= tolerance * tolerance)
        close[r, c] = True
        comp = label_components(close, right, down)
        region = comp == comp[r, c]
        filled = cv2.morphologyEx(region.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
        out.append(region | (filled & allowed))
    return out



def segment_areas(segments: npt.NDArray[np.int32]) -> npt.NDArray[np.int64]:
    """(S + 1,) pixel count of every segment id."""
    return np.bincount(segments.ravel(), minlength=int(segments.max()) + 1)


def segment_edges(segments: npt.NDArray[np.int32]) -> BoolImage:
    """(H, W) bool: pixels with a 4-neighbour in another segment (empty pixels count as a segment)."""
    out = np.zeros(segments.shape, bool)
    out[1:] |= segments[1:] != segments[:-1]
    out[:-1] |= segments[:-1] != segments[1:]
    out |= (segments != np.roll(segments, 1, axis=1)) | (segments != np.roll(segments, -1, axis=1))
    return out


def mask_iou(a: npt.NDArray[np.bool_], b: npt.NDArray[np.bool_]) -> float:
    """Intersection over union of two bool masks of one shape (0 when both are empty)."""
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0
