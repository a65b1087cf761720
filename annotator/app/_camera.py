"""Where the 3D camera goes: the opening view of a scan, and flying to what is selected. Pure numpy.

- ``home_view``: from just behind and above the sensor, looking over it towards the densest
  quarter of the scan (by azimuth, points 3-40 m out), so what there is to label is in view and
  a few metres off, not behind the camera.
- ``fit_view``: the camera that shows a set of points (a mask, a class) whole, from the current
  viewing direction, as "frame selection" does in a 3D editor.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

HOME_BACK_M, HOME_UP_M, HOME_AHEAD_M = 9.0, 7.0, 9.0  # camera behind / above the sensor; look-at ahead of it
SECTOR_RAD = np.pi / 2  # the azimuth window the densest part is looked for in


def home_view(points: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_]
              ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(camera position, look-at point), world metres, of a scan's opening view (see the module).

    ``points`` (N, 3) in the sensor's frame (the sensor at the origin), ``valid`` (N,) returns.
    """
    p = np.asarray(points, np.float64)[np.asarray(valid, bool)]
    r = np.hypot(p[:, 0], p[:, 1]) if len(p) else np.zeros(0)
    near = p[(r > 3.0) & (r < 40.0)]
    if len(near) < 10:
        return (-HOME_BACK_M, 0.0, HOME_UP_M), (HOME_AHEAD_M, 0.0, 0.0)
    azimuth = np.arctan2(near[:, 1], near[:, 0])
    bins = 72
    hist = np.bincount(((azimuth + np.pi) / (2 * np.pi) * bins).astype(int) % bins, minlength=bins).astype(float)
    width = int(round(SECTOR_RAD / (2 * np.pi) * bins))
    window = np.convolve(np.concatenate([hist, hist[:width]]), np.ones(width), "valid")[:bins]
    best = (np.argmax(window) + width / 2) / bins * 2 * np.pi - np.pi  # the sector's centre
    ahead = np.array([np.cos(best), np.sin(best), 0.0])
    ground = float(np.percentile(near[:, 2], 10))  # about the ground's height round the sensor
    look = ahead * HOME_AHEAD_M + np.array([0.0, 0.0, ground])
    pos = -ahead * HOME_BACK_M + np.array([0.0, 0.0, ground + HOME_UP_M])
    return tuple(float(v) for v in pos), tuple(float(v) for v in look)


def fit_view(points: npt.NDArray[np.float32], position: npt.ArrayLike, look_at: npt.ArrayLike, fov: float,
             aspect: float, *, margin: float = 1.3, min_distance_m: float = 2.5
             ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(position, look-at) that shows the (K, 3) ``points`` whole, seen from where the camera
    (``position`` towards ``look_at``) looks from now; ``fov`` vertical (rad), ``aspect`` width / height."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    lo, hi = np.percentile(p, 1, axis=0), np.percentile(p, 99, axis=0)  # a few stray points do not count
    centre = (lo + hi) / 2
    radius = max(0.5, float(np.linalg.norm(hi - lo)) / 2)
    direction = np.asarray(look_at, float) - np.asarray(position, float)
    if np.linalg.norm(direction) < 1e-6:
        direction = np.array([1.0, 0.0, -0.5])
    direction /= np.linalg.norm(direction)
    half = min(fov / 2, np.arctan(np.tan(fov / 2) * aspect))  # the narrower half-angle of the view
    distance = max(min_distance_m, margin * radius / np.sin(half))
    pos = centre - direction * distance
    return tuple(float(v) for v in pos), tuple(float(v) for v in centre)


def native_distance(plane_width_m: float, columns: int, canvas_px: int, fov: float, aspect: float,
                    *, px_per_column: float = 1.0) -> float:
    """How far from a plane ``plane_width_m`` wide holding ``columns`` image columns a camera must be
    for each column to cover ``px_per_column`` pixels of a canvas ``canvas_px`` wide."""
    seen_width = plane_width_m / columns * canvas_px / px_per_column
    return seen_width / (2 * np.tan(fov / 2) * aspect)
