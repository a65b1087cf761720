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

import numpy as np
import numpy.typing as npt

from calibration import range_image_normals

from .core.errors import AnnotatorError
from .prepared import PreparedScan
from .regions import (depth_links, ground_pixels, ratio_links, region_labels, row_elevation_steps, segment_areas,
                      segment_edges, segment_extents, surface_features)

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
