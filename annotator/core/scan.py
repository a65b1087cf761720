"""The ``Scan`` container that every loader returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import numpy.typing as npt

from .sensors import SensorProfile


@dataclass
class Scan:
    """One LiDAR sweep, in the file's original point order (no-returns kept in their slots).

    Attributes:
        points: (N, 3) float32, metres, sensor frame.
        intensity: (N,) float32 as stored in the file; ``sensor.intensity_scale`` converts it to
            the sensor's raw units (see ``raw_intensity``).
        valid: (N,) bool; False for no-returns, NaN/inf coordinates and near-zero range.
        sensor: the profile the scan was read with.
        format: loader name, e.g. ``"kitti-bin"``, ``"rellis-ouster-bin"``, ``"ply"``.
        ring, column: (N,) int32 beam row and azimuth column for organised sensors, else None.
        labels: (N,) uint32 packed SemanticKITTI labels when a label file was found, else None.
        extra: other per-point fields of the file, (N,) arrays by name (e.g. the Ouster
            firmware ``reflectivity``, ``range`` in mm, ``t``).
        path, label_path: where the scan and its labels came from.
        pose: (4, 4) float64 sensor-to-world transform when the dataset has poses.
    """

    points: npt.NDArray[np.float32]
    intensity: npt.NDArray[np.float32]
    valid: npt.NDArray[np.bool_]
    sensor: SensorProfile
    format: str
    ring: Optional[npt.NDArray[np.int32]] = None
    column: Optional[npt.NDArray[np.int32]] = None
    labels: Optional[npt.NDArray[np.uint32]] = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    path: Optional[Path] = None
    label_path: Optional[Path] = None
    pose: Optional[npt.NDArray[np.float64]] = None

    def __post_init__(self) -> None:
        n = len(self.points)
        assert self.points.shape == (n, 3) and self.points.dtype == np.float32, "points must be (N,3) float32"
        assert self.intensity.shape == (n,), "intensity must be (N,)"
        assert self.valid.shape == (n,), "valid must be (N,)"
        for name in ("ring", "column", "labels"):
            arr = getattr(self, name)
            assert arr is None or arr.shape == (n,), f"{name} must be (N,)"

    def __len__(self) -> int:
        return len(self.points)

    @property
    def organized(self) -> bool:
        """True when ``ring`` and ``column`` come from the sensor (a lossless range image)."""
        return self.ring is not None and self.column is not None

    @property
    def num_valid(self) -> int:
        return int(self.valid.sum())

    @property
    def raw_intensity(self) -> npt.NDArray[np.float32]:
        """Intensity in the sensor's raw units (file value times ``sensor.intensity_scale``)."""
        return (self.intensity * np.float32(self.sensor.intensity_scale)).astype(np.float32)

    @property
    def range(self) -> npt.NDArray[np.float32]:
        """(N,) Euclidean range in metres (0 for no-returns)."""
        r = np.linalg.norm(self.points, axis=1).astype(np.float32)
        return np.where(self.valid, r, np.float32(0.0))
