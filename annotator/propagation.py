"""Carrying labels from keyframes to another scan of the sequence, in world coordinates.

Pure functions of arrays (poses applied by ``to_world``), shared by the batch runner and
``Workspace.propagate_next`` (the app's Propagate button)::

    key = keyframe_points(points, valid, labels, pose)           # a keyframe's labelled returns, world frame
    labels, confidence = propagate_scan([key, ...], points2, valid2, pose2)   # onto another scan
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .core.geometry import transform_points
from .core.labels import semantic_of


def carry_labels(source: npt.NDArray[np.floating], query: npt.NDArray[np.floating],
                 gate: "float | npt.NDArray[np.floating]") -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """For each query point, its nearest source point when closer than ``gate`` (scalar or per query).

    Returns ``(index, distance)``: (Q,) int64 source indices, -1 where the nearest point is
    beyond the gate or there is no source point, and (Q,) distances (inf where none).
    """
    source = np.asarray(source, np.float64).reshape(-1, 3)
    query = np.asarray(query, np.float64).reshape(-1, 3)
    index = np.full(len(query), -1, np.int64)
    distance = np.full(len(query), np.inf)
    if not len(source) or not len(query):
        return index, distance
    import open3d.core as o3c  # open3d's C++ k-d tree: 0.2 s for 100 k x 100 k points on 2 cores

    origin = source.mean(axis=0)  # float32 near the data keeps sub-millimetre precision far from the map origin
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor((source - origin).astype(np.float32)))
    nns.knn_index()
    nearest, squared = nns.knn_search(o3c.Tensor((query - origin).astype(np.float32)), 1)
    nearest = nearest.numpy()[:, 0].astype(np.int64)
    dist = np.sqrt(squared.numpy()[:, 0].astype(np.float64))
    ok = dist <= np.broadcast_to(np.asarray(gate, np.float64), dist.shape)
    index[ok], distance[ok] = nearest[ok], dist[ok]
    return index, distance


def consensus_labels(source: npt.NDArray[np.floating], labels: npt.NDArray[np.uint32],
                     query: npt.NDArray[np.floating], gate: "float | npt.NDArray[np.floating]", k: int = 5
                     ) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.float64]]:
    """The label the ``k`` nearest source points within ``gate`` all share, 0 where they differ or are fewer.

    For the points 1-NN within a tight gate leaves out (mostly ground between two keyframe
    rings): a wider gate is safe when every neighbour agrees. Returns (labels, distance of the
    farthest agreeing neighbour; inf where none).
    """
    source = np.asarray(source, np.float64).reshape(-1, 3)
    query = np.asarray(query, np.float64).reshape(-1, 3)
    out = np.zeros(len(query), np.uint32)
    distance = np.full(len(query), np.inf)
    if len(source) < k or not len(query):
        return out, distance
    import open3d.core as o3c

    origin = source.mean(axis=0)
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor((source - origin).astype(np.float32)))
    nns.knn_index()
    nearest, squared = nns.knn_search(o3c.Tensor((query - origin).astype(np.float32)), k)
    nearest = nearest.numpy().astype(np.int64)
    dist = np.sqrt(squared.numpy().astype(np.float64))
    found = labels[nearest]  # (Q, k)
    ok = (dist[:, -1] <= np.broadcast_to(np.asarray(gate, np.float64), (len(query),))) & (found == found[:, :1]).all(1)
    out[ok], distance[ok] = found[ok, 0], dist[ok, -1]
    return out, distance


@dataclass(frozen=True)
class PropagationConfig:
    """How labels are carried from keyframes to a scan (``propagate``).

    Attributes:
        gate_m, gate_rel: a label is taken from the nearest keyframe point at most
            ``gate_m + gate_rel * range`` away (0.1 m + 1 %).
        consensus_gate, consensus_k: points the tight gate leaves out take the label their
            ``consensus_k`` nearest keyframe points share, when all lie within
            ``consensus_gate`` times the gate (ground between two keyframe rings, mostly).
            Chosen on the synthetic sequence seed 0 (``bench/autolabel.py``; ``bench/RESULTS.md``).
    """

    gate_m: float = 0.1
    gate_rel: float = 0.01
    consensus_gate: float = 4.0
    consensus_k: int = 5


def propagate(keys: list[tuple[npt.NDArray[np.floating], npt.NDArray[np.uint32]]], query: npt.NDArray[np.floating],
              ranges: npt.NDArray[np.floating], config: PropagationConfig = PropagationConfig()
              ) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.float32]]:
    """Labels for ``query`` (Q, 3) world points from keyframes' (world points, labels), nearer keyframe first.

    Each point takes its nearest keyframe point's label within the tight gate (the first
    keyframe, then the next fills gaps), else the label the nearest points of all keyframes
    share within the wide gate. Returns (Q,) labels (0: none reached) and confidences: 1 at
    distance 0 falling to 0 at the gate; at most 0.5 for consensus labels.
    """
    labels = np.zeros(len(query), np.uint32)
    confidence = np.zeros(len(query), np.float32)
    todo = np.ones(len(query), bool)
    gate = config.gate_m + config.gate_rel * np.asarray(ranges, np.float64)
    for key_points, key_labels in keys:
        got, dist = carry_labels(key_points, query[todo], gate[todo])
        took = got >= 0
        idx = np.flatnonzero(todo)[took]
        labels[idx] = key_labels[got[took]]
        confidence[idx] = np.clip(1.0 - dist[took] / np.maximum(gate[idx], 1e-6), 0.0, 1.0)
        todo[idx] = False
    if keys and todo.any():
        all_points = np.concatenate([p for p, _ in keys])
        all_labels = np.concatenate([lab for _, lab in keys])
        wide = config.consensus_gate * gate[todo]
        got, dist = consensus_labels(all_points, all_labels, query[todo], wide, k=config.consensus_k)
        took = got != 0
        idx = np.flatnonzero(todo)[took]
        labels[idx] = got[took]
        confidence[idx] = np.clip(0.5 * (1.0 - dist[took] / np.maximum(wide[took], 1e-6)), 0.0, 0.5)
    return labels, confidence


def to_world(points: npt.NDArray[np.floating], pose: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(N, 3) sensor-frame points in world coordinates through a (4, 4) sensor-to-world pose."""
    return transform_points(points, pose)


def keyframe_points(points: npt.NDArray[np.floating], valid: npt.NDArray[np.bool_], labels: npt.NDArray[np.uint32],
                    pose: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]:
    """A keyframe as ``propagate`` takes it: its labelled returns, (K, 3) in world coordinates, and their (K,) labels.

    Args:
        points: (N, 3) sensor-frame points; valid: (N,) True for returns; labels: (N,) packed labels.
        pose: (4, 4) sensor-to-world.
    """
    keep = valid & (semantic_of(labels) != 0)
    return to_world(points[keep], pose), labels[keep]


def propagate_scan(keys: list[tuple[npt.NDArray[np.floating], npt.NDArray[np.uint32]]],
                   points: npt.NDArray[np.floating], valid: npt.NDArray[np.bool_], pose: npt.NDArray[np.float64],
                   config: PropagationConfig = PropagationConfig()
                   ) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.float32]]:
    """``propagate`` onto one scan: its (N, 3) sensor-frame ``points`` where ``valid``, through its (4, 4)
    ``pose``, gated by their range from the sensor. Returns (N,) labels and confidences, 0 at no-returns."""
    labels = np.zeros(len(points), np.uint32)
    confidence = np.zeros(len(points), np.float32)
    got, conf = propagate(keys, to_world(points[valid], pose), np.linalg.norm(points[valid], axis=1), config)
    labels[valid], confidence[valid] = got, conf
    return labels, confidence
