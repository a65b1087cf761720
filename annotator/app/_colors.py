"""Point colours for the 3D view and the pseudo-RGB range image. Pure numpy, no viser.

Colour modes: ``labels`` (ontology colours), ``reflectivity`` (near-range calibrated, from the
scan's ``PreparedScan``), ``intensity``, ``range``, ``height``.
Scalar modes are scaled with robust percentiles of the valid points and mapped through a
turbo-like colour ramp (``scalar_legend`` gives the range and units shown beside it); labelled
points keep their class colour over a scalar mode (``overlay_labels``). The mask preview has a
colour of its own (``MASK_RGB``, far from every packaged ontology colour) and blinks; unlabelled
points are a pale grey no class uses.
"""

from __future__ import annotations

import html
from typing import Literal

import numpy as np
import numpy.typing as npt

from ..core.labels import semantic_of
from ..core.ontology import Ontology
from ..core.projection import RangeProjection
from ..prepared import PreparedScan

ColorMode = Literal["labels", "reflectivity", "intensity", "range", "height"]
COLOR_MODES: tuple[str, ...] = ("labels", "reflectivity", "intensity", "range", "height")
# Olive: far (CIELAB delta E >= MASK_DISTANCE) from every class colour of the packaged ontologies
# and from every grey (the unlabelled points, the range image, the dark canvas); magenta was
# SemanticKITTI road (delta E 5). tests/test_app_events.py checks them all.
MASK_RGB = np.array([144, 144, 8], dtype=np.float32)
# The canvas is dark (viser's dark theme): unlabelled points a mid grey, visible on it and apart
# from every class, whose chroma is at least GREY_DISTANCE (bench/palette.py parted the colours).
UNLABELLED_RGB = np.array([128, 130, 136], dtype=np.uint8)
BACKGROUND_RGB = np.array([16, 17, 19], dtype=np.uint8)  # viser's dark canvas
MASK_DISTANCE = 35.0  # the least CIELAB delta E between the mask colour and any class colour
CLASS_DISTANCE = 15.0  # ... between any two class colours of one ontology
GREY_DISTANCE = 20.0  # ... between a class colour and any grey (its chroma)
UNLABELLED_DISTANCE = 15.0  # ... between the unlabelled grey and any class colour
# Per mode: the channel's unit and whether the ramp is logarithmic. Reflectivity is unitless only
# when the profile has a reflectivity_scale (``scalar_legend`` says which).
MODE_UNITS = {"reflectivity": ("calibrated, unitless", False), "intensity": ("sensor units", False),
              "range": ("m, log scale", True), "height": ("m", False)}
_RAMP = np.array([  # turbo-like anchors, dark blue -> cyan -> green -> yellow -> red
    [48, 18, 59], [70, 107, 227], [40, 187, 236], [49, 242, 153],
    [162, 252, 60], [237, 208, 58], [251, 128, 34], [210, 49, 5], [122, 4, 3]], dtype=np.float32)


def lab(rgb: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(..., 3) sRGB in 0..255 -> CIELAB (D65): distances there follow how different colours look."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    c = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = c @ m.T / np.array([0.9505, 1.0, 1.089])
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16 / 116)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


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


def scalar_legend(prepared: PreparedScan, mode: str) -> tuple[float, float, str]:
    """(low, high, unit) of a scalar mode: the channel values at the ends of its ramp, once per scan."""
    if mode not in MODE_CHANNELS:
        raise ValueError(f"unknown colour mode {mode!r}; choose from {', '.join(COLOR_MODES)}")

    def compute() -> tuple[float, float, str]:
        values = prepared.values(MODE_CHANNELS[mode])
        ok = prepared.scan.valid & np.isfinite(values)
        lo, hi = np.percentile(values[ok], (2.0, 98.0)) if ok.any() else (0.0, 0.0)
        unit = MODE_UNITS[mode][0]
        if mode == "reflectivity" and not prepared.calibration.scaled:
            # calibrate() applies no scale without one: I R^2 / cos / eta in raw units * m^2 (1e4-1e6)
            unit = f"unscaled, sensor units x m^2: {prepared.calibration.profile.name} has no reflectivity_scale"
        return float(lo), float(hi), unit

    return prepared.derived((scalar_legend, mode), compute)


def scalar_colors(prepared: PreparedScan, mode: str) -> npt.NDArray[np.uint8]:
    """(N, 3) uint8 colours of a scalar mode (reflectivity, intensity, range, height), once per scan.

    Points without a value (no-returns, points calibration drops) are black.
    """
    if mode not in MODE_CHANNELS:
        raise ValueError(f"unknown colour mode {mode!r}; choose from {', '.join(COLOR_MODES)}")

    def compute() -> npt.NDArray[np.uint8]:
        values = prepared.values(MODE_CHANNELS[mode])
        if MODE_UNITS[mode][1]:
            values = np.log1p(values)
        ok = prepared.scan.valid & np.isfinite(values)
        out = ramp(robust_unit(values, ok))
        out[~ok] = 0
        out.flags.writeable = False
        return out

    return prepared.derived((scalar_colors, mode), compute)


def legend_html(prepared: PreparedScan, mode: str) -> str:
    """The panel legend of a scalar mode: the ramp with its low and high values and unit ("" for labels)."""
    if mode not in MODE_CHANNELS:
        return ""
    lo, hi, unit = scalar_legend(prepared, mode)
    unit = html.escape(unit)  # it may hold a profile's name
    stops = ", ".join(f"rgb({r:.0f},{g:.0f},{b:.0f})" for r, g, b in _RAMP)
    return (f'<div id="ann-legend" data-mode="{mode}" data-low="{lo:.4g}" data-high="{hi:.4g}" data-unit="{unit}" '
            f'style="font-size:0.8em"><div style="height:0.8em;background:linear-gradient(to right, {stops})"></div>'
            f'<div style="display:flex;justify-content:space-between"><span>{lo:.3g}</span>'
            f'<span>{mode} ({unit}); labelled points keep their class colour</span><span>{hi:.3g}</span></div></div>')


def overlay_labels(scalar: npt.NDArray[np.uint8], labels: npt.NDArray[np.uint32],
                   ontology: Ontology) -> npt.NDArray[np.uint8]:
    """(N, 3) scalar-mode colours with labelled points (of (N,) packed labels) in their class colour (copy)."""
    out = np.array(scalar, dtype=np.uint8, copy=True)
    sem = semantic_of(labels)
    named = sem != 0
    if named.any():
        out[named] = ontology.colors(sem[named]).astype(np.uint8)
    return out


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


def _pixels(projection: RangeProjection, points: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """(H, W) True where a pixel holds one of the (N,) ``points``."""
    ok = points & (projection.pixel_row >= 0)
    pix = np.zeros(projection.shape, dtype=bool)
    pix[projection.pixel_row[ok], projection.pixel_col[ok]] = True
    return pix


def image_with_mask(image: npt.NDArray[np.uint8], projection: RangeProjection,
                    mask: npt.NDArray[np.bool_] | None, *, alpha: float = 0.8) -> npt.NDArray[np.uint8]:
    """Overlay the (N,) point mask on the (H, W, 3) image through each pixel's owner, with a white
    outline (its edge pixels), so it stands out from any image colour (copy)."""
    if mask is None or not mask.any():
        return image
    pix = _pixels(projection, mask)
    out = image.copy()
    out[pix] = (image[pix].astype(np.float32) * (1 - alpha) + MASK_RGB * alpha).astype(np.uint8)
    inner = pix.copy()
    inner[1:] &= pix[:-1]
    inner[:-1] &= pix[1:]
    inner[:, 1:] &= pix[:, :-1]
    inner[:, :-1] &= pix[:, 1:]
    out[pix & ~inner] = 255
    return out


def image_with_labels(image: npt.NDArray[np.uint8], projection: RangeProjection, labels: npt.NDArray[np.uint32],
                      ontology: Ontology, *, alpha: float = 0.8) -> npt.NDArray[np.uint8]:
    """The (H, W, 3) image as the range image view draws it: in dark grey (its luminance, at most
    115 of 255), each labelled pixel (its owner's label) in its class colour, so labels, light
    grey concrete too, read apart from the image (copy)."""
    proj = projection
    grey = image.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32) * 0.45
    out = np.repeat(grey[..., None], 3, axis=2)
    sem = np.zeros(proj.shape, np.uint32)
    own = proj.is_owner
    sem[proj.pixel_row[own], proj.pixel_col[own]] = semantic_of(labels[own])
    named = sem != 0
    if named.any():
        out[named] = out[named] * (1 - alpha) + ontology.colors(sem[named]).astype(np.float32) * alpha
    return out.astype(np.uint8)


def image_markers(image: npt.NDArray[np.uint8], pixels: list[tuple[int, int, tuple[int, int, int]]], *,
                  radius: int = 2) -> npt.NDArray[np.uint8]:
    """The (H, W, 3) image with a white cross, ``rgb`` at its centre, at each (row, col, rgb) (copy)."""
    if not pixels:
        return image
    out = image.copy()
    h, w = out.shape[:2]
    for row, col, rgb in pixels:  # a handful of clicks: drawn one by one
        rs, cs = slice(max(0, row - radius), min(h, row + radius + 1)), slice(max(0, col - 3 * radius), min(w, col + 3 * radius + 1))
        out[rs, col % w] = (255, 255, 255)
        out[row, cs] = (255, 255, 255)
        out[max(0, row - 1):row + 2, max(0, col - 1):col + 2] = rgb
    return out
