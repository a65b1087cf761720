"""Screen <-> point geometry for clicks and rectangle selection. Pure numpy, no viser.

Camera convention (viser's): ``wxyz`` rotates camera to world, OpenCV axes (+z forward,
+y down); screen positions are OpenCV image coordinates in [0, 1]; ``fov`` is vertical (rad).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import numpy.typing as npt


def quat_matrix(wxyz: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(3, 3) rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def nearest_to_ray(points: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_], origin: npt.ArrayLike,
                   direction: npt.ArrayLike, *, tolerance_rad: float = 0.01,
                   depth_slack_m: float = 0.75) -> Optional[int]:
    """Index of the point a click ray hits, or None.

    Args:
        points: (N, 3) float32 world coordinates. valid: (N,) bool, only these can be hit.
        origin, direction: the click ray (world); direction need not be unit.
        tolerance_rad: largest angle between the ray and the direction to a point.
        depth_slack_m: among points within the tolerance, those up to this much behind the
            front-most one compete, and the one closest in angle wins (front surface first).
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    v = points.astype(np.float64) - o
    t = v @ d
    perp2 = np.einsum("ij,ij->i", v, v) - t * t
    ahead = valid & (t > 1e-3)
    # angle test without arctan: perp / t < tan(tol)
    ok = ahead & (perp2 < (np.tan(tolerance_rad) * t) ** 2)
    idx = np.flatnonzero(ok)
    if not idx.size:
        return None
    tt = t[idx]
    front = idx[tt <= tt.min() + depth_slack_m]
    angle = np.sqrt(np.maximum(perp2[front], 0)) / t[front]
    return int(front[np.argmin(angle)])


def project_to_screen(points: npt.NDArray[np.float32], position: npt.ArrayLike, wxyz: npt.ArrayLike,
                      fov: float, aspect: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """(N, 2) screen (u, v) in [0, 1] image coordinates of world points, and (N,) in-front flags."""
    rot = quat_matrix(wxyz)
    cam = (points.astype(np.float64) - np.asarray(position, dtype=np.float64)) @ rot  # = R^T (p - t)
    z = cam[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    tan_half = np.tan(fov / 2.0)
    u = 0.5 + cam[:, 0] / zs / (2 * tan_half * aspect)
    v = 0.5 + cam[:, 1] / zs / (2 * tan_half)
    return np.stack([u, v], axis=1), front


def points_in_rect(points: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_], position: npt.ArrayLike,
                   wxyz: npt.ArrayLike, fov: float, aspect: float, screen_min: tuple[float, float],
                   screen_max: tuple[float, float]) -> npt.NDArray[np.bool_]:
    """(N,) True for valid points in front of the camera whose projection lies in the rectangle."""
    uv, front = project_to_screen(points, position, wxyz, fov, aspect)
    (u0, v0), (u1, v1) = screen_min, screen_max
    return (valid & front & (uv[:, 0] >= min(u0, u1)) & (uv[:, 0] <= max(u0, u1))
            & (uv[:, 1] >= min(v0, v1)) & (uv[:, 1] <= max(v0, v1)))


def look_at_wxyz(position: npt.ArrayLike, target: npt.ArrayLike, up: npt.ArrayLike = (0, 0, 1)
                 ) -> npt.NDArray[np.float64]:
    """Camera-to-world quaternion (w, x, y, z), OpenCV axes, for a camera at ``position`` facing ``target``."""
    f = np.asarray(target, float) - np.asarray(position, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, float))
    r /= np.linalg.norm(r)
    down = np.cross(f, r)
    m = np.stack([r, down, f], axis=1)  # columns: camera x, y, z in world
    return matrix_quat(m)


def matrix_quat(m: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Unit quaternion (w, x, y, z) of a (3, 3) rotation matrix."""
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)
