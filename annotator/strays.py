"""Stray labels at class edges: slivers and islands of a class that a mask's edge left in another
class's surface, found and given the class round them.

::

    strays = find_strays(scan.points, scan.valid, labels)     # changes nothing
    strays.indices, strays.after                              # the points, their proposed labels

A labelled point is on an *edge* when one of its ``EDGE_NEIGHBOURS`` nearest labelled points, no
farther than ``StrayConfig.band_m``, has another class: a couple of point spacings, as a mask's
edge errs by pixels of the range image, so the band narrows near the sensor. The labelled
points on no edge are their classes' *core*. An edge point is a *stray* when its class has fewer than ``min_points`` of the ``neighbours`` core points
nearest it (within ``reach_m``) and another class has at least that many: its class has no
surface of its own there, only a sliver or an island in the other's. It takes the class most of
those core points have, with the label (instance too) of the nearest of them. The edge of a
surface of its own class keeps its label, as does a point with no core round it.

Distances only (metres and neighbour counts): no features and no model, so a stray is found
the same way on any sensor. A thin object (a pole a hand's width from a wall) is all edge and may be taken by the
surface round it: the app shows the strays before they are accepted, and accepting them is one
undoable edit (``Session.accept_strays``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from .core.labels import semantic_of

EDGE_NEIGHBOURS = 16  # the labelled points that say whether a point is on an edge (see StrayConfig.band_m)


@dataclass(frozen=True)
class StrayConfig:
    """What a stray is (see the module docstring).

    Attributes:
        band_m: a labelled point is on an edge when one of its ``EDGE_NEIGHBOURS`` nearest labelled
            points has another class and is no farther than this.
        reach_m: the core points that say which surface an edge point is in lie this near it.
        neighbours: how many of the nearest core points say it.
        min_points: a class with fewer of them has no surface of its own there.
    """

    band_m: float = 0.4
    reach_m: float = 2.0
    neighbours: int = 64
    min_points: int = 5


@dataclass(frozen=True)
class Strays:
    """Points to relabel: ``indices`` (K,) int64 into the scan, their labels ``before`` when they
    were found and the labels proposed ``after`` (both (K,) uint32)."""

    indices: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    before: npt.NDArray[np.uint32] = field(default_factory=lambda: np.zeros(0, np.uint32))
    after: npt.NDArray[np.uint32] = field(default_factory=lambda: np.zeros(0, np.uint32))

    def __len__(self) -> int:
        return len(self.indices)

    def only(self, keep: npt.ArrayLike) -> "Strays":
        """The strays where ``keep`` ((K,) bool) holds."""
        keep = np.asarray(keep, bool)
        return Strays(self.indices[keep], self.before[keep], self.after[keep])

    def by_class(self) -> dict[int, int]:
        """Semantic id -> how many strays would take it, most first."""
        ids, counts = np.unique(semantic_of(self.after).astype(np.int64), return_counts=True)
        return {int(i): int(n) for i, n in sorted(zip(ids, counts), key=lambda t: -t[1])}


def find_strays(points: npt.ArrayLike, valid: npt.ArrayLike, labels: npt.ArrayLike,
                config: StrayConfig = StrayConfig()) -> Strays:
    """The stray labels of a scan: (N, 3) points, (N,) bool valid, (N,) uint32 labels. Pure."""
    points = np.asarray(points, np.float64)[:, :3]
    labels = np.asarray(labels, np.uint32)
    semantic = semantic_of(labels).astype(np.int64)
    labelled = np.flatnonzero(np.asarray(valid, bool) & (semantic > 0))
    if len(np.unique(semantic[labelled])) < 2:
        return Strays()
    xyz, cls = points[labelled], semantic[labelled]
    near = _neighbours(xyz, xyz, EDGE_NEIGHBOURS, config.band_m)
    on_edge = ((near >= 0) & (cls[np.maximum(near, 0)] != cls[:, None])).any(axis=1)
    edge, core = np.flatnonzero(on_edge), np.flatnonzero(~on_edge)
    if not len(edge) or not len(core):
        return Strays()
    near = _neighbours(xyz[core], xyz[edge], config.neighbours, config.reach_m)  # (E, K) into core, -1: none
    near_cls = np.where(near >= 0, cls[core][np.maximum(near, 0)], 0)
    classes = np.unique(near_cls[near_cls > 0])
    if not len(classes):
        return Strays()
    counts = np.stack([(near_cls == c).sum(axis=1) for c in classes], axis=1)  # (E, C)
    own = (near_cls == cls[edge][:, None]).sum(axis=1)
    winner = counts.argmax(axis=1)
    stray = (own < config.min_points) & (counts.max(axis=1) >= config.min_points)
    stray &= classes[winner] != cls[edge]
    rows = np.flatnonzero(stray)
    first = (near_cls[rows] == classes[winner[rows]][:, None]).argmax(axis=1)  # the nearest of the winning class
    source = labelled[core[near[rows, first]]]
    indices = labelled[edge[rows]]
    return Strays(indices.astype(np.int64), labels[indices].copy(), labels[source].copy())


def _neighbours(source: np.ndarray, query: np.ndarray, k: int, radius: float) -> npt.NDArray[np.int64]:
    """(Q, k) indices into ``source`` of each query point's ``k`` nearest source points within
    ``radius``, nearest first, -1 past the last (open3d's k-d tree)."""
    import open3d.core as o3c

    origin = source.mean(axis=0)  # float32 near the data keeps its precision far from the origin
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor((source - origin).astype(np.float32)))
    nns.hybrid_index(radius)
    found, _, _ = nns.hybrid_search(o3c.Tensor((query - origin).astype(np.float32)), radius, min(k, len(source)))
    return found.numpy().astype(np.int64)
