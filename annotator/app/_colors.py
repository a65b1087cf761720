"""Point colours for the 3D view and the pseudo-RGB range image. Pure numpy, no viser.

Colour modes: ``labels`` (ontology colours), ``reflectivity`` (near-range calibrated, from the
scan's ``PreparedScan``), ``intensity``, ``range``, ``height``.
Scalar modes are scaled with robust percentiles of the valid points and mapped through a
turbo-like colour ramp. The current mask is blended over any mode.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

from ..core.labels import semantic_of
from ..core.ontology import Ontology
from ..core.projection import RangeProjection
from ..prepared import PreparedScan

ColorMode = Literal["labels", "reflectivity", "intensity", "range", "height"]
COLOR_MODES: tuple[str, ...] = ("labels", "reflectivity", "intensity", "range", "height")
MASK_RGB = np.array([255, 0, 200], dtype=np.float32)  # magenta: visible over every ontology colour
UNLABELLED_RGB = np.array([170, 170, 170], dtype=np.uint8)
_RAMP = np.array([  # turbo-like anchors, dark blue -> cyan -> green -> yellow -> red
    [48, 18, 59], [70, 107, 227], [40, 187, 236], [49, 242, 153],
    [162, 252, 60], [237, 208, 58], [251, 128, 34], [210, 49, 5], [122, 4, 3]], dtype=np.float32)


def ramp(values: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]:
    """(N,) values in [0, 1] -> (N, 3) uint8 RGB on the colour ramp."""
    x = np.clip(np.nan_to_num(values, nan=0.0), 0.0, 1.0) * (len(_RAMP) - 1)
    lo = np.floor(x).astype(np.int64)
    hi = np.minimum(lo + 1, len(_RAMP) - 1)
    t = (x - lo)[:, None]
    return (_RAMP[lo] * (1 - t) + _RAMP[hi] * t).astype(np.uint8)


def robust_unit(values: npt.ArrayLike, valid: npt.NDArray[np.bool_], *,
                percentiles: tuple[float, float] = (2.0, 98.0)) -> npt.NDArray[np.float32]:
    """Scale (N,) values to [0, 1] by the given percentiles of the valid, finite ones."""
    v = np.asarray(values, dtype=np.float32)
    ok = valid & np.isfinite(v)
    if not ok.any():
        return np.zeros_like(v)
    lo, hi = np.percentile(v[ok], percentiles)
    if hi - lo <= 1e-9:
        return np.full_like(v, 0.5)
    return np.clip((v - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


# Colour mode -> the PreparedScan channel it shows.
MODE_CHANNELS = {"reflectivity": "near_range_reflectivity", "intensity": "intensity", "range": "range",
                 "height": "height"}


def scalar_colors(prepared: PreparedScan, mode: str) -> npt.NDArray[np.uint8]:
    """(N, 3) uint8 colours of a scalar mode (reflectivity, intensity, range, height), once per scan.

    Points without a value (no-returns, points calibration drops) are black.
    """
    if mode not in MODE_CHANNELS:
        raise ValueError(f"unknown colour mode {mode!r}; choose from {', '.join(COLOR_MODES)}")

    def compute() -> npt.NDArray[np.uint8]:
        values = prepared.values(MODE_CHANNELS[mode])
        if mode == "range":
            values = np.log1p(values)
        ok = prepared.scan.valid & np.isfinite(values)
        out = ramp(robust_unit(values, ok))
        out[~ok] = 0
        out.flags.writeable = False
        return out

    return prepared.memo(f"colors:{mode}", compute)


def label_colors(labels: npt.NDArray[np.uint32], ontology: Ontology) -> npt.NDArray[np.uint8]:
    """(N, 3) uint8 ontology colours of (N,) packed labels; unlabelled points grey."""
    sem = semantic_of(labels)
    out = ontology.colors(sem).astype(np.uint8)
    out[sem == 0] = UNLABELLED_RGB
    return out


def overlay_mask(colors: npt.NDArray[np.uint8], mask: npt.NDArray[np.bool_] | None, *,
                 alpha: float = 0.75) -> npt.NDArray[np.uint8]:
    """Blend the mask colour over (N, 3) colours where ``mask`` (N,) is True (copy)."""
    if mask is None or not mask.any():
        return colors
    out = colors.copy()
    out[mask] = (colors[mask].astype(np.float32) * (1 - alpha) + MASK_RGB * alpha).astype(np.uint8)
    return out


def image_with_mask(image: npt.NDArray[np.uint8], projection: RangeProjection,
                    mask: npt.NDArray[np.bool_] | None, *, alpha: float = 0.6) -> npt.NDArray[np.uint8]:
    """Overlay the (N,) point mask on the (H, W, 3) image through each pixel's owner (copy)."""
    if mask is None or not mask.any():
        return image
    proj = projection
    ok = mask & (proj.pixel_row >= 0)
    pix = np.zeros(proj.shape, dtype=bool)
    pix[proj.pixel_row[ok], proj.pixel_col[ok]] = True
    out = image.copy()
    out[pix] = (image[pix].astype(np.float32) * (1 - alpha) + MASK_RGB * alpha).astype(np.uint8)
    return out
