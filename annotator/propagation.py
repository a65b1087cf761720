"""Carrying labels from one scan to another: nearest labelled point within a gate, in world coordinates.

A pure function of arrays (poses already applied), so the batch runner and the app share it::

    got, dist = carry_labels(key_world, frame_world, gate)   # got[j] = key point index, -1 if none
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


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
