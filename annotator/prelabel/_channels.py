"""Network inputs from a prepared scan: the paper's channel configurations, z-scored.

Channel keys are the ``PreparedScan`` channel names plus ``x``/``y``/``z`` (the point
coordinates): ``rxyzi`` = range, x, y, z, intensity; ``rxyzn`` = range, x, y, z,
near-range-calibrated reflectivity; ``rxyzirn`` = range, x, y, z, intensity, reflectivity
(no near-range term), near-range reflectivity; ``rxyzi_gau`` = rxyzi in, with the
learned-reflectivity head trained to predict the near-range reflectivity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..core.errors import AnnotatorError
from ..prepared import PreparedScan

INPUT_CONFIGS: dict[str, tuple[str, ...]] = {
    "rxyzi": ("range", "x", "y", "z", "intensity"),
    "rxyzn": ("range", "x", "y", "z", "near_range_reflectivity"),
    "rxyzirn": ("range", "x", "y", "z", "intensity", "reflectivity", "near_range_reflectivity"),
    "rxyzi_gau": ("range", "x", "y", "z", "intensity"),
}
# What the learned-reflectivity head of ``rxyzi_gau`` predicts.
REFLECTIVITY_TARGET = "near_range_reflectivity"
# SalsaNext's HDL-64E statistics for (range, x, y, z, remission): official checkpoints carry none.
OFFICIAL_MEAN = (12.12, 10.88, 0.23, -1.04, 0.21)
OFFICIAL_STD = (12.32, 11.47, 6.91, 0.86, 0.16)


def check_config(name: str) -> str:
    """The configuration name, or a one-line error listing the known ones."""
    if name not in INPUT_CONFIGS:
        raise AnnotatorError(f"unknown input configuration {name!r}; choose from {', '.join(INPUT_CONFIGS)}")
    return name


def channel_images(prepared: PreparedScan, channels: tuple[str, ...]) -> npt.NDArray[np.float32]:
    """(C, H, W) float32 raw (unnormalised) images of ``channels``; NaN where a pixel is empty
    or calibration gave no value."""
    proj = prepared.projection
    scan = prepared.scan
    out = np.full((len(channels),) + proj.shape, np.nan, dtype=np.float32)
    filled = proj.filled
    owners = proj.owner[filled]
    for k, name in enumerate(channels):
        if name in ("x", "y", "z"):
            values = scan.points[:, "xyz".index(name)]
        else:
            values = prepared.values(name)
        out[k][filled] = values[owners]
    return out


# Return-strength channels: they span orders of magnitude (I ~ rho / R^2), so by default they are
# z-scored in log space (log(v + 1 % of the median)); see ``Normalization.fit``.
SIGNAL_CHANNELS = ("intensity", "reflectivity", "near_range_reflectivity")


@dataclass(frozen=True)
class Normalization:
    """Per-channel z-scoring with statistics of the training data; empty pixels become 0.

    Attributes:
        channels: channel keys, in input order.
        mean, std: of each channel (after the log, where one applies).
        log_offset: per channel, 0 for none, else values become log(max(v, 0) + offset) first.
    """

    channels: tuple[str, ...]
    mean: tuple[float, ...]
    std: tuple[float, ...]
    log_offset: tuple[float, ...] = ()

    @classmethod
    def fit(cls, channels: tuple[str, ...], images: list[npt.NDArray[np.float32]], *,
            log_signal: bool = True) -> "Normalization":
        """Mean and std of every channel over the finite pixels of (C, H, W) ``images``; with
        ``log_signal`` the ``SIGNAL_CHANNELS`` are measured (and later applied) in log space."""
        stack = np.concatenate([im.reshape(len(channels), -1) for im in images], axis=1).astype(np.float64)
        offsets = []
        for k, name in enumerate(channels):
            row = stack[k]
            pos = row[np.isfinite(row) & (row > 0)]
            offsets.append(float(0.01 * np.median(pos)) if log_signal and name in SIGNAL_CHANNELS and pos.size else 0.0)
        stack = _log(stack, np.asarray(offsets))
        ok = np.isfinite(stack)
        n = np.maximum(ok.sum(axis=1), 1)
        vals = np.where(ok, stack, 0.0)
        mean = vals.sum(axis=1) / n
        var = (np.where(ok, stack - mean[:, None], 0.0) ** 2).sum(axis=1) / n
        std = np.sqrt(var)
        std = np.where(std > 1e-12, std, 1.0)
        return cls(tuple(channels), tuple(float(v) for v in mean), tuple(float(v) for v in std), tuple(offsets))

    def apply(self, images: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """(..., C, H, W) raw images -> z-scored float32, NaN (empty) -> 0."""
        if self.log_offset and any(self.log_offset):
            images = _log(images, np.asarray(self.log_offset), axis=-3)
        mean = np.asarray(self.mean, np.float32)[:, None, None]
        std = np.asarray(self.std, np.float32)[:, None, None]
        out = (images - mean) / std
        return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32, copy=False)

    def to_dict(self) -> dict:
        return {"channels": list(self.channels), "mean": list(self.mean), "std": list(self.std),
                "log_offset": list(self.log_offset)}

    @classmethod
    def from_dict(cls, data: dict) -> "Normalization":
        return cls(tuple(data["channels"]), tuple(float(v) for v in data["mean"]), tuple(float(v) for v in data["std"]),
                   tuple(float(v) for v in data.get("log_offset", ())))


def _log(values: np.ndarray, offsets: np.ndarray, axis: int = 0) -> np.ndarray:
    """log(max(v, 0) + offset) along the channel ``axis`` where offset > 0; other channels unchanged."""
    out = np.array(values, dtype=values.dtype if values.dtype.kind == "f" else np.float64, copy=True)
    for k in np.flatnonzero(offsets > 0):
        sl = np.take(out, k, axis=axis)
        with np.errstate(invalid="ignore"):
            logged = np.log(np.maximum(sl, 0) + offsets[k])
        idx = [slice(None)] * out.ndim
        idx[axis] = k
        out[tuple(idx)] = logged
    return out


def pad_to_16(images: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Zero-pad (..., H, W) at the bottom and right so H and W are multiples of 16."""
    h, w = images.shape[-2:]
    ph, pw = (-h) % 16, (-w) % 16
    if ph == 0 and pw == 0:
        return images
    pad = [(0, 0)] * (images.ndim - 2) + [(0, ph), (0, pw)]
    return np.pad(images, pad)
