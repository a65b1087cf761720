"""``ScanGeometry``: the shape of one scan as the click path and the proposals read it, once per scan.

Everything here is an (H, W) image on the scan's range image (``PreparedScan.projection``),
computed on first use from the prepared scan's arrays and kept on it::

    geometry = ScanGeometry.of(prepared)    # the same object for every caller of this scan
    geometry.ground                         # (H, W) bool, annotator.regions.ground_pixels
    geometry.segments.labels                # (H, W) int32 depth segments; .areas, .solid, .ground
    geometry.extents                        # (S + 1,) metres, each segment's 3D bounding-box diagonal
    geometry.surface(reflectivity=True)     # features and links the grown regions step along

The pieces are pure functions of ``annotator.regions``; this class only decides which arrays
they run on and keeps each result once (``PreparedScan.derived``, keyed by the method).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Optional

import cv2
import numpy as np
import numpy.typing as npt

from calibration import range_image_normals

from .core.errors import AnnotatorError
from .prepared import PreparedScan
from .regions import (depth_links, ground_pixels, mask_components, ratio_links, region_labels, row_elevation_steps,
                      segment_areas, segment_edges, segment_extents, surface_features)

BoolImage = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class DepthSegments:
    """The depth segments of a scan (``annotator.regions.region_labels``).

    Attributes:
        labels: (H, W) int32 segment id of every pixel, 0 = empty; read-only.
        areas: (S + 1,) int64 pixels of each id.
        solid: (S + 1,) bool, True for object segments, False for ground patches (and id 0).
    """

    labels: npt.NDArray[np.int32]
    areas: npt.NDArray[np.int64]
    solid: npt.NDArray[np.bool_]

    @cached_property
    def ground(self) -> BoolImage:
        """(H, W) bool: the pixels of ground patches."""
        return ~self.solid[self.labels] & (self.labels > 0)

    @cached_property
    def edges(self) -> BoolImage:
        """(H, W) bool: pixels with a 4-neighbour in another segment (``regions.segment_edges``)."""
        return segment_edges(self.labels)


@dataclass(frozen=True)
class SurfaceLinks:
    """Per-pixel surface description and the 4-neighbour links a grown region may step along.

    Attributes:
        features: (H, W, C) float32, ``annotator.regions.surface_features``.
        right, down: (H, W) bool, pixel (r, c) linked to (r, c + 1) / (r + 1, c).
    """

    features: npt.NDArray[np.float32]
    right: BoolImage
    down: BoolImage


class ScanGeometry:
    """Ground, depth segments and surface features of one prepared scan, each computed once.

    Use ``ScanGeometry.of(prepared)``: every caller of one scan then shares one object.
    """

    def __init__(self, prepared: PreparedScan) -> None:
        self.prepared = prepared

    @staticmethod
    def of(prepared: PreparedScan) -> "ScanGeometry":
        """The scan's geometry (made once per prepared scan)."""
        return prepared.derived((ScanGeometry,), lambda: ScanGeometry(prepared))

    @property
    def ground(self) -> BoolImage:
        """(H, W) bool: pixels whose owner lies on the ground (``annotator.regions.ground_pixels``)."""
        p = self.prepared
        return p.derived((ground_pixels,), lambda: ground_pixels(p.projection, p.scan.points))

    @property
    def segments(self) -> DepthSegments:
        """The scan's depth segments; a segment holding any ground pixel is a ground patch."""
        return self.prepared.derived((depth_segments,), lambda: depth_segments(self.prepared, self.ground))

    @property
    def extents(self) -> npt.NDArray[np.float32]:
        """(S + 1,) metres: the diagonal of each depth segment's 3D bounding box."""
        p = self.prepared
        return p.derived((segment_extents,),
                         lambda: segment_extents(self.segments.labels, p.projection, p.scan.points))

    def clusters(self, angle_deg: float, max_hole: int) -> npt.NDArray[np.int32]:
        """(H, W) int32 segments at another Bogoslavskyi-Stachniss angle (the zero-shot proposals'
        clusters, ``annotator.proposals``), off the same ground."""
        p = self.prepared
        return p.derived((region_labels, float(angle_deg), int(max_hole)), lambda: region_labels(
            p.projection, p.scan.points, self.ground, angle_deg=angle_deg, max_hole=max_hole))

    def surface(self, *, reflectivity: bool) -> SurfaceLinks:
        """``annotator.regions.surface_features`` of the scan (with the near-range reflectivity when
        ``reflectivity`` and the scan has intensity) and the links a grown region steps along: depth
        links or ranges within 10 % off the ground (foliage breaks depth links), any link on it."""
        return self.prepared.derived((surface_links, bool(reflectivity)),
                                     lambda: surface_links(self.prepared, self.segments, bool(reflectivity)))

    @property
    def xyz(self) -> npt.NDArray[np.float32]:
        """(H, W, 3) float32 metres: the point of each pixel (its owner), 0 on empty pixels."""
        p = self.prepared

        def compute() -> npt.NDArray[np.float32]:
            filled = p.projection.filled
            out = np.where(filled[..., None], p.scan.points[np.where(filled, p.projection.owner, 0)], 0)
            out = out.astype(np.float32)
            out.flags.writeable = False
            return out

        return p.derived((ScanGeometry.xyz.fget,), compute)

    @property
    def surface_images(self) -> dict[str, np.ndarray]:
        """(H, W) texture and reflectivity images of the surface (``surface_images``)."""
        return self.prepared.derived((surface_images,), lambda: surface_images(self.prepared))

    @property
    def affinity(self) -> npt.NDArray[np.float32]:
        """(4, H, W) likeness of each pixel to its neighbour below, above, right, left (``pixel_affinity``)."""
        return self.prepared.derived((pixel_affinity,), lambda: pixel_affinity(self.prepared, self.surface_images))

    @property
    def stuff(self) -> "StuffSplit":
        """The ground split into kinds of surface and their connected regions (``stuff_split``)."""
        return self.prepared.derived((stuff_split,), lambda: stuff_split(self.prepared, self.segments.ground,
                                                                         self.surface_images, self.affinity))

    @property
    def point_features(self) -> "PointFeatures":
        """Per-point features in physical units (``point_features``), for models of the scan's labels."""
        return self.prepared.derived((point_features,), lambda: point_features(self.prepared))

    def prepare(self, *, reflectivity: bool) -> None:
        """Compute what every prompt reads (segments, extents, surface), ahead of the first click."""
        self.segments.edges  # noqa: B018 - computed now, off the click's path
        self.extents  # noqa: B018
        self.surface(reflectivity=reflectivity)


def depth_segments(prepared: PreparedScan, ground: BoolImage) -> DepthSegments:
    """``annotator.regions.region_labels`` off ``ground``; a segment holding a ground pixel is a ground patch."""
    labels = region_labels(prepared.projection, prepared.scan.points, ground)
    labels.flags.writeable = False
    areas = segment_areas(labels)
    solid = np.ones(len(areas), bool)
    solid[np.unique(labels[ground & prepared.projection.filled])] = False
    solid[0] = False
    return DepthSegments(labels, areas, solid)


def surface_links(prepared: PreparedScan, segments: DepthSegments, reflectivity: bool) -> SurfaceLinks:
    """Range-image normals (and the near-range reflectivity, when asked and the scan has intensity)
    as ``annotator.regions.surface_features``, and the links between like pixels (see ``ScanGeometry.surface``)."""
    proj, points = prepared.projection, prepared.scan.points
    filled = proj.filled
    owner = np.where(filled, proj.owner, 0)
    xyz = np.where(filled[None], points[owner].transpose(2, 0, 1), 0).astype(np.float32)
    normals, ok = range_image_normals(xyz)
    values = None
    if reflectivity:
        try:
            values = prepared.values("near_range_reflectivity")
        except AnnotatorError:  # no intensity: the normals alone
            pass
    features = surface_features(proj, normals, ok, values)
    right, down = depth_links(proj.range_image, filled, row_elevation_steps(proj, points))
    near_right, near_down = ratio_links(proj.range_image, filled, 0.9)
    right |= near_right
    down |= near_down
    ground = segments.ground
    right |= ground & np.roll(ground, -1, axis=1)
    down |= ground[:-1] & ground[1:]
    return SurfaceLinks(features, right, down)


# ---------------------------------------------------------------- per-point features
@dataclass(frozen=True)
class PointFeatures:
    """Per-point descriptors of a scan in physical units, for models of its labels (``annotator.suggest``).

    Attributes:
        values: (N, F) float32, 0 for invalid points.
        names: the F feature names (see ``point_features``).
    """

    values: npt.NDArray[np.float32]
    names: tuple[str, ...]


NEIGHBOURS = 16  # points of the local-shape neighbourhood


def point_features(prepared: PreparedScan) -> PointFeatures:
    """Per-point features, all in metres, ratios or log reflectivity (no pixel units):

    - ``linearity``, ``planarity``, ``scattering``: eigenvalue ratios of the 3D covariance of the
      point's ``NEIGHBOURS`` nearest neighbours; ``verticality``: |z| of its normal there;
      ``roughness``: sqrt of the smallest eigenvalue over the neighbourhood's radius;
      ``z_range``: metres of height the neighbourhood spans;
    - ``height_3m``, ``height_10m``: metres above the lowest return within about 3 m and 10 m
      (a 2D grid minimum): sidewalks and terrain stand above the road, canopies far above all;
    - ``log_range``;
    - on the range image (the 5 x 5 pixels round the point's pixel): ``texture``, the mean
      distance of the neighbours to the point's tangent plane per metre of range, and
      ``smooth_vertical``, the mean |normal z|;
    - with intensity: ``log_reflectivity`` (near-range calibrated) averaged over the 5 x 5
      pixels and its spread there, ``reflectivity_texture``; and ``point_log_reflectivity``, the
      point's own, which changes where the surface does, not two pixels before (the mean where
      the point has none).
    """
    scan = prepared.scan
    valid_idx = np.flatnonzero(scan.valid)
    cols: dict[str, np.ndarray] = {}
    if len(valid_idx) > NEIGHBOURS:
        cols.update(_local_shape(scan.points[valid_idx].astype(np.float64)))
    else:
        for name in ("linearity", "planarity", "scattering", "verticality", "roughness", "z_range",
                     "height_3m", "height_10m", "log_range"):
            cols[name] = np.zeros(len(valid_idx))
    cols.update(_image_texture(prepared, valid_idx))
    if "log_reflectivity" in cols:
        cols["point_log_reflectivity"] = _own_log_reflectivity(prepared, valid_idx, cols["log_reflectivity"])
    values = np.zeros((len(scan), len(cols)), np.float32)
    values[valid_idx] = np.stack([np.asarray(v, np.float32) for v in cols.values()], axis=1)
    values[~np.isfinite(values)] = 0
    return PointFeatures(values, tuple(cols))


def _own_log_reflectivity(prepared: PreparedScan, valid_idx: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Log near-range reflectivity of each valid point, ``fallback`` where it has none."""
    r = prepared.values("near_range_reflectivity")[valid_idx]
    have = np.isfinite(r) & (r > 0)
    return np.where(have, np.log(np.where(have, r, 1.0)), fallback)


def _local_shape(points: npt.NDArray[np.float64]) -> dict[str, np.ndarray]:
    import open3d.core as o3c  # open3d's C++ k-d tree

    origin = points.mean(axis=0)
    local = (points - origin).astype(np.float32)
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(local))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3c.Tensor(local), NEIGHBOURS)
    idx, d2 = idx.numpy().astype(np.int64), d2.numpy()
    near = points[idx]  # (M, k, 3)
    centred = near - near.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", centred, centred) / NEIGHBOURS
    eigval, eigvec = np.linalg.eigh(cov)  # ascending
    eigval = np.maximum(eigval, 1e-12)
    l1, l2, l3 = eigval[:, 2], eigval[:, 1], eigval[:, 0]
    radius = np.sqrt(np.maximum(d2[:, -1], 1e-12))
    return {
        "linearity": (l1 - l2) / l1, "planarity": (l2 - l3) / l1, "scattering": l3 / l1,
        "verticality": np.abs(eigvec[:, 2, 0]), "roughness": np.sqrt(l3) / radius,
        "z_range": near[:, :, 2].max(axis=1) - near[:, :, 2].min(axis=1),
        "height_3m": points[:, 2] - _grid_minimum(points, 0.5, 3),
        "height_10m": points[:, 2] - _grid_minimum(points, 1.0, 10),
        "log_range": np.log1p(np.linalg.norm(points, axis=1)),
    }


def _grid_minimum(points: npt.NDArray[np.float64], cell_m: float, radius_cells: int) -> npt.NDArray[np.float64]:
    """The lowest z within ``radius_cells`` grid cells of ``cell_m`` metres round each point (x, y)."""
    ij = np.floor((points[:, :2] - points[:, :2].min(axis=0)) / cell_m).astype(np.int64)
    h, w = ij.max(axis=0) + 1
    grid = np.full((h, w), 1e6, np.float32)
    np.minimum.at(grid, (ij[:, 0], ij[:, 1]), points[:, 2].astype(np.float32))
    k = 2 * radius_cells + 1
    low = cv2.erode(grid, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=1e6)
    return low[ij[:, 0], ij[:, 1]].astype(np.float64)


def _box_mean(image: np.ndarray, have: BoolImage, size: int = 5) -> np.ndarray:
    """Mean of ``image`` over the ``have`` pixels of each size x size window (columns wrap)."""
    pad = size // 2
    padded = lambda a: cv2.copyMakeBorder(a, pad, pad, pad, pad, cv2.BORDER_WRAP)  # noqa: E731
    weight = cv2.boxFilter(padded(have.astype(np.float32)), -1, (size, size), normalize=False)
    total = cv2.boxFilter(padded(np.where(have, image, 0).astype(np.float32)), -1, (size, size), normalize=False)
    return (total / np.maximum(weight, 1e-6))[pad:-pad, pad:-pad]


def surface_images(prepared: PreparedScan) -> dict[str, np.ndarray]:
    """(H, W) float32 images of local surface texture on the range image (5 x 5 pixels round each):
    ``texture`` (mean distance of the neighbours within 1 m to the pixel's tangent plane, per metre
    of range), ``smooth_vertical`` (mean |normal z|), and with intensity ``log_reflectivity``
    (mean log near-range reflectivity) and ``reflectivity_texture`` (its spread)."""
    proj = prepared.projection
    filled = proj.filled
    owner = np.where(filled, proj.owner, 0)
    xyz = np.where(filled[..., None], prepared.scan.points[owner], 0).astype(np.float32)
    normal = np.where(filled[..., None], prepared.normals[owner], 0).astype(np.float32)
    ranges = np.linalg.norm(xyz, axis=2)
    residual = np.zeros(filled.shape, np.float32)
    count = np.zeros(filled.shape, np.float32)
    for dr in range(-2, 3):  # 25 shifts of the whole image, each vectorised
        for dc in range(-2, 3):
            step = _shifted(xyz, dr, dc) - xyz
            ok = filled & _shifted(filled, dr, dc) & (np.einsum("hwc,hwc->hw", step, step) < 1.0)
            residual += np.where(ok, np.abs(np.einsum("hwc,hwc->hw", step, normal)), 0)
            count += ok
    images = {"texture": residual / np.maximum(count, 1) / np.maximum(ranges, 1.0),
              "smooth_vertical": _box_mean(np.abs(normal[..., 2]), filled)}
    try:
        reflectivity = prepared.values("near_range_reflectivity")[owner]
    except AnnotatorError:  # no intensity: geometry only
        reflectivity = None
    if reflectivity is not None:
        have = filled & np.isfinite(reflectivity) & (reflectivity > 0)
        log = np.log(np.where(have, reflectivity, 1.0))
        mean = _box_mean(log, have)
        images["log_reflectivity"] = mean
        images["reflectivity_texture"] = np.sqrt(np.maximum(_box_mean(log * log, have) - mean ** 2, 0))
    for image in images.values():
        image[~filled] = 0
        image.flags.writeable = False
    return {name: image.astype(np.float32) for name, image in images.items()}


def _image_texture(prepared: PreparedScan, valid_idx: np.ndarray) -> dict[str, np.ndarray]:
    """``surface_images`` at each valid point's pixel."""
    proj = prepared.projection
    images = ScanGeometry.of(prepared).surface_images
    rows, cols = proj.pixel_row[valid_idx], proj.pixel_col[valid_idx]
    seen = rows >= 0
    out = {}
    for name, image in images.items():
        values = np.zeros(len(valid_idx), np.float32)
        values[seen] = image[rows[seen], cols[seen]]
        out[name] = values
    return out


def pixel_affinity(prepared: PreparedScan, images: dict[str, np.ndarray], *, step_m: float = 0.05,
                   max_slope_deg: float = 10.0) -> npt.NDArray[np.float32]:
    """(4, H, W) float32 in [0, 1]: how alike each pixel is to its neighbour below, above, right
    and left (columns wrap): 0 across depth jumps (range differing by more than 0.3 m and 10 %)
    and empty pixels; else exp(-d^2 / 2), d^2 summing each ``surface_images`` channel's difference
    over its robust spread and the height step beyond ``max_slope_deg`` in units of ``step_m``
    (a 5 cm curb between road and sidewalk counts 1)."""
    proj = prepared.projection
    filled = proj.filled
    owner = np.where(filled, proj.owner, 0)
    xyz = np.where(filled[..., None], prepared.scan.points[owner], 0).astype(np.float32)
    channels = []
    for image in images.values():
        v = image[filled]
        med = float(np.median(v)) if v.size else 0.0
        mad = float(np.median(np.abs(v - med))) * 1.4826 if v.size else 1.0
        channels.append((image - med) / (mad or 1.0))
    scaled = np.stack(channels, axis=-1).astype(np.float32) if channels else np.zeros(filled.shape + (0,), np.float32)
    slope = np.tan(np.radians(max_slope_deg))
    out = np.zeros((4,) + filled.shape, np.float32)
    for k, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):  # neighbour below, above, right, left
        other = _shifted(xyz, dr, dc)
        step = other - xyz
        rise = np.abs(step[..., 2])
        run = np.hypot(step[..., 0], step[..., 1])
        d2 = np.einsum("hwc,hwc->hw", _shifted(scaled, dr, dc) - scaled, _shifted(scaled, dr, dc) - scaled)
        d2 += (np.maximum(rise - slope * run, 0) / step_m) ** 2
        r0, r1 = proj.range_image, _shifted(proj.range_image, dr, dc)
        continuous = np.abs(r1 - r0) <= np.maximum(0.3, 0.1 * r0)
        w = np.exp(-0.5 * d2) * (filled & _shifted(filled, dr, dc) & continuous)
        if dr == -1:
            w[-1] = 0  # no row below the last
        elif dr == 1:
            w[0] = 0
        out[k] = w
    return out


def _shifted(image: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """``image`` moved by (dr, dc) pixels: columns wrap round the seam, rows repeat the edge."""
    out = np.roll(image, dc, axis=1)
    if dr > 0:
        out = np.concatenate([np.repeat(out[:1], dr, axis=0), out[:-dr]], axis=0)
    elif dr < 0:
        out = np.concatenate([out[-dr:], np.repeat(out[-1:], -dr, axis=0)], axis=0)
    return out


# ---------------------------------------------------------------- the ground split by surface
@dataclass(frozen=True)
class StuffSplit:
    """The ground divided into kinds of surface, without labels (``stuff_split``).

    Attributes:
        kinds: (H, W) int32 kind of each ground pixel, 1..K, for the number of kinds the Bayesian
            information criterion prefers (0 off the ground and on empty pixels).
        regions: (H, W) int32 connected regions of one kind (8-neighbours, across the seam), 1..R.
        splits: the regions of every number of kinds tried (``STUFF_KINDS``), coarsest first:
            a surface split too finely at one count is whole at another.
    """

    kinds: npt.NDArray[np.int32]
    regions: npt.NDArray[np.int32]
    splits: tuple[npt.NDArray[np.int32], ...] = ()


STUFF_KINDS = (2, 3, 4)  # the numbers of surface kinds tried


def stuff_split(prepared: PreparedScan, ground: BoolImage, images: dict[str, np.ndarray],
                affinity: npt.NDArray[np.float32], *, samples: int = 15000, steps: int = 10,
                weight: float = 3.0, seed: int = 0) -> StuffSplit:
    """The ground pixels clustered by their surface (``surface_images``: texture, how level it
    lies, reflectivity and its texture, each over its robust spread on the ground) into 2, 3 and
    4 kinds (diagonal Gaussian mixtures), each pixel's kind then smoothed with its alike
    neighbours (``pixel_affinity``, mean-field steps) so that a kind ends where the surface
    changes, not pixel by pixel. ``kinds`` and ``regions`` are the split the BIC prefers."""
    ground = ground & prepared.projection.filled
    if ground.sum() < 100 or not images:
        empty = np.zeros(ground.shape, np.int32)
        return StuffSplit(empty, mask_components(ground, connectivity=8), ())
    scaled = []
    for image in images.values():
        v = image[ground]
        med = float(np.median(v))
        mad = float(np.median(np.abs(v - med))) * 1.4826 or 1.0
        scaled.append(np.clip((image - med) / mad, -8, 8))
    x = np.stack(scaled, axis=-1).astype(np.float32)[ground]
    rng = np.random.default_rng(seed)
    fit = x[rng.choice(len(x), min(len(x), samples), replace=False)]
    kinds_of, regions_of, bic = [], [], []
    for k in STUFF_KINDS:
        mean, var, share, score = _gaussian_mixture(fit, k, rng)
        posterior = np.full(ground.shape + (k,), 1.0 / k, np.float32)
        posterior[ground] = _mixture_posterior(x, mean, var, share)
        smoothed = mean_field(posterior, affinity * ground[None], steps=steps, weight=weight)
        kinds = np.where(ground, smoothed.argmax(axis=-1) + 1, 0).astype(np.int32)
        kinds_of.append(kinds)
        regions_of.append(_kind_regions(kinds, k))
        bic.append(score)
    best = int(np.argmin(bic))
    return StuffSplit(kinds_of[best], regions_of[best], tuple(regions_of))


def _kind_regions(kinds: npt.NDArray[np.int32], count: int) -> npt.NDArray[np.int32]:
    """(H, W) connected regions of one kind each, numbered across the kinds."""
    regions = np.zeros(kinds.shape, np.int32)
    for k in range(1, count + 1):
        part = mask_components(kinds == k, connectivity=8)
        regions = np.where(part > 0, part + regions.max(), regions)
    return regions.astype(np.int32)


def _gaussian_mixture(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 50):
    """(means, variances, weights, BIC) of a diagonal Gaussian mixture fitted by EM."""
    n, d = x.shape
    mean = x[rng.choice(n, k, replace=False)]
    var = np.tile(x.var(axis=0) + 1e-2, (k, 1))
    weights = np.full(k, 1.0 / k)
    for _ in range(iters):
        log = _log_joint(x, mean, var, weights)
        top = log.max(axis=1, keepdims=True)
        resp = np.exp(log - top)
        total = resp.sum(axis=1, keepdims=True)
        resp /= total
        nk = resp.sum(axis=0) + 1e-6
        mean = resp.T @ x / nk[:, None]
        var = resp.T @ (x * x) / nk[:, None] - mean ** 2 + 1e-2
        weights = nk / n
    loglik = float((np.log(total[:, 0]) + top[:, 0]).sum())
    return mean, var, weights, -2 * loglik + (2 * k * d + k - 1) * np.log(n)


def _log_joint(x: np.ndarray, mean: np.ndarray, var: np.ndarray, weights: np.ndarray) -> np.ndarray:
    return (-0.5 * (((x[:, None] - mean[None]) ** 2) / var[None] + np.log(2 * np.pi * var[None])).sum(axis=-1)
            + np.log(weights)[None])


def _mixture_posterior(x: np.ndarray, mean: np.ndarray, var: np.ndarray, weights: np.ndarray) -> np.ndarray:
    log = _log_joint(x, mean, var, weights)
    log -= log.max(axis=1, keepdims=True)
    p = np.exp(log)
    return (p / p.sum(axis=1, keepdims=True)).astype(np.float32)


def mean_field(probs: np.ndarray, affinity: np.ndarray, *, steps: int, weight: float,
                clamp: Optional[BoolImage] = None) -> np.ndarray:
    """(H, W, K) probabilities after ``steps`` mean-field steps: each pixel's log-probability plus
    ``weight`` times its neighbours' probabilities weighed by ``affinity`` ((4, H, W): below, above,
    right, left); pixels of ``clamp`` keep theirs."""
    unary = np.log(np.clip(probs, 1e-4, 1.0))
    q = probs.copy()
    fixed = probs[clamp] if clamp is not None else None
    for _ in range(steps):
        message = (affinity[0][..., None] * _neighbour(q, 1, 0) + affinity[1][..., None] * _neighbour(q, -1, 0)
                   + affinity[2][..., None] * _neighbour(q, 0, 1) + affinity[3][..., None] * _neighbour(q, 0, -1))
        logits = unary + weight * message
        logits -= logits.max(axis=-1, keepdims=True)
        q = np.exp(logits)
        q /= q.sum(axis=-1, keepdims=True)
        if clamp is not None:
            q[clamp] = fixed
    return q


def _neighbour(q: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """q at the pixel (r + dr, c + dc) for every (r, c): columns wrap, rows repeat the edge (the
    affinity across it is 0)."""
    out = np.roll(q, -dc, axis=1)
    if dr > 0:
        out = np.concatenate([out[dr:], np.repeat(out[-1:], dr, axis=0)], axis=0)
    elif dr < 0:
        out = np.concatenate([np.repeat(out[:1], -dr, axis=0), out[:dr]], axis=0)
    return out
