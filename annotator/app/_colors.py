"""Point colours for the 3D view and the pseudo-RGB range image. Pure numpy, no viser.

Colour modes: ``labels`` (ontology colours), ``reflectivity`` (near-range calibrated, from the
scan's ``PreparedScan``), ``intensity``, ``range``, ``height``. The range image the app shows is
the pseudo-RGB image SAM sees with each channel's contrast stretched over the scan's own values
(``display_image``), in grey, labels opaque in their class colour over it (every class colour has
a chroma of 20 or more, so none is lost among the greys); suggestions are their class colour
dimmed (``dimmed``).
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
            f'<div style="display:flex;justify-content:space-between"><span>{lo:.3g}</span><span>{hi:.3g}</span></div>'
            f'<div>{mode} ({unit}); labelled points keep their class colour</div></div>')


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


def point_pixels(projection: RangeProjection, points: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """(H, W) True where a pixel holds one of the (N,) ``points``."""
    ok = points & (projection.pixel_row >= 0)
    pix = np.zeros(projection.shape, dtype=bool)
    pix[projection.pixel_row[ok], projection.pixel_col[ok]] = True
    return pix


def image_with_mask(image: npt.NDArray[np.uint8], projection: RangeProjection,
                    mask: npt.NDArray[np.bool_] | None, *, alpha: float = 0.8) -> npt.NDArray[np.uint8]:
    """Overlay the (N,) point mask on the (H, W, 3) image through each pixel's owner, every mask pixel
    filled, with a white outline on the pixels just outside it, so it stands out from any image
    colour and a mask of a few pixels is still filled (copy)."""
    if mask is None or not mask.any():
        return image
    pix = point_pixels(projection, mask)
    out = image.copy()
    out[pix] = (image[pix].astype(np.float32) * (1 - alpha) + MASK_RGB * alpha).astype(np.uint8)
    ring = np.zeros_like(pix)
    ring[1:] |= pix[:-1]
    ring[:-1] |= pix[1:]
    ring[:, 1:] |= pix[:, :-1]
    ring[:, :-1] |= pix[:, 1:]
    out[ring & ~pix] = 255
    return out


def image_with_labels(image: npt.NDArray[np.uint8], projection: RangeProjection, labels: npt.NDArray[np.uint32],
                      ontology: Ontology) -> npt.NDArray[np.uint8]:
    """The (H, W, 3) image as the range image view draws it: in grey (its luminance, 20-150 of 255),
    each labelled pixel (its owner's label) opaque in its class colour (copy)."""
    proj = projection
    grey = 20.0 + image.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32) * (130.0 / 255.0)
    out = np.repeat(grey[..., None], 3, axis=2)
    out[~proj.filled] = 0  # no return: black, as the canvas
    sem = np.zeros(proj.shape, np.uint32)
    own = proj.is_owner
    sem[proj.pixel_row[own], proj.pixel_col[own]] = semantic_of(labels[own])
    named = sem != 0
    if named.any():
        out[named] = ontology.colors(sem[named]).astype(np.float32)
    return out.astype(np.uint8)


def dimmed(rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """(K, 3) class colours as suggestions show them: towards the unlabelled grey, plainly not accepted."""
    return (np.asarray(rgb, np.float32) * 0.55 + UNLABELLED_RGB.astype(np.float32) * 0.45).astype(np.uint8)


def image_with_suggestions(image: npt.NDArray[np.uint8], projection: RangeProjection,
                           suggested: npt.NDArray[np.uint32], take: npt.NDArray[np.bool_],
                           ontology: Ontology) -> npt.NDArray[np.uint8]:
    """The (H, W, 3) image with the pixels of the ``take`` (N,) points in their suggested class's
    colour, half over the image (dimmed, as in 3D) (copy)."""
    own = take & projection.is_owner
    if not own.any():
        return image
    out = image.copy()
    rows, cols = projection.pixel_row[own], projection.pixel_col[own]
    rgb = ontology.colors(semantic_of(suggested[own])).astype(np.float32)
    out[rows, cols] = (out[rows, cols].astype(np.float32) * 0.45 + rgb * 0.55).astype(np.uint8)
    return out


def display_image(prepared: PreparedScan, preset: str) -> npt.NDArray[np.uint8]:
    """(H, W, 3) the range image as the app shows it: ``prepared.pseudo_rgb(preset)`` with each
    channel stretched between its 1st and 99th percentile over the scan's returns (a KITTI scan's
    dim reflectance reads like a bright one), and a pixel without a return between two rows that
    have one drawn as their mean (the stripes of a sensor whose beams fall between the image's
    rows); once per scan and preset. SAM still sees ``pseudo_rgb``."""

    def compute() -> npt.NDArray[np.uint8]:
        image = prepared.pseudo_rgb(preset).astype(np.float32)
        filled = prepared.projection.filled
        out = np.zeros_like(image)
        for c in range(3):
            values = image[..., c][filled]
            lo, hi = np.percentile(values, (1, 99)) if values.size else (0.0, 255.0)
            out[..., c] = np.clip((image[..., c] - lo) / max(hi - lo, 1e-6), 0, 1) * 255
        out[~filled] = 0
        gap = np.zeros_like(filled)
        gap[1:-1] = ~filled[1:-1] & filled[:-2] & filled[2:]
        out[1:-1][gap[1:-1]] = (out[:-2][gap[1:-1]] + out[2:][gap[1:-1]]) / 2
        done = out.astype(np.uint8)
        done.flags.writeable = False
        return done

    return prepared.derived((display_image, preset), compute)


def candidate_previews(backdrop: npt.NDArray[np.uint8], projection: RangeProjection,
                       masks: list[npt.NDArray[np.bool_]], *, shown: int = 0, cell: tuple[int, int] = (84, 132),
                       gap: int = 6) -> npt.NDArray[np.uint8]:
    """(cell_h, K * (cell_w + gap) - gap, 3) the K candidates' (N,) point masks side by side, each over
    the same crop of ``backdrop`` (the range image as drawn) round all of them, scaled up with crisp
    pixels; the one shown now framed in white, the others in grey."""
    h, w = projection.shape
    union = np.zeros((h, w), bool)
    pix = [point_pixels(projection, m) for m in masks]
    for p in pix:
        union |= p
    shift = 0
    cols = np.flatnonzero(union.any(axis=0))
    if cols.size and cols.max() - cols.min() > w / 2:  # across the image's seam: look at it rolled by half
        shift = w // 2
        cols = np.flatnonzero(np.roll(union, shift, axis=1).any(axis=0))
    rows = np.flatnonzero(union.any(axis=1))
    if not rows.size:
        rows, cols = np.array([0, h - 1]), np.array([0, w - 1])
    r0, r1 = max(0, rows.min() - 3), min(h, rows.max() + 4)
    span = max(cols.max() - cols.min() + 1, (r1 - r0) * 2)  # at least as wide as tall (rows look taller)
    c0 = int(np.clip((cols.min() + cols.max()) // 2 - span // 2 - 4, 0, max(0, w - span - 8)))
    c1 = min(w, c0 + span + 8)
    cell_h, cell_w = cell
    tiles = []
    for k, p in enumerate(pix):
        img = image_with_mask(np.roll(backdrop, shift, axis=1), projection, None)
        mask_pix = np.roll(p, shift, axis=1)
        img = img.copy()
        img[mask_pix] = (img[mask_pix].astype(np.float32) * 0.2 + MASK_RGB * 0.8).astype(np.uint8)
        crop = img[r0:r1, c0:c1]
        ys = np.minimum((np.arange(cell_h) * crop.shape[0] / cell_h).astype(int), crop.shape[0] - 1)
        xs = np.minimum((np.arange(cell_w) * crop.shape[1] / cell_w).astype(int), crop.shape[1] - 1)
        tile = crop[ys][:, xs].copy()
        frame = (255, 255, 255) if k == shown else (90, 90, 90)
        tile[:2], tile[-2:], tile[:, :2], tile[:, -2:] = frame, frame, frame, frame
        tiles.append(tile)
        if k < len(pix) - 1:
            tiles.append(np.zeros((cell_h, gap, 3), np.uint8))
    return np.concatenate(tiles, axis=1)


def image_markers(image: npt.NDArray[np.uint8], pixels: list[tuple[int, int, tuple[int, int, int]]], *,
                  radius: int = 2, keep: npt.NDArray[np.bool_] | None = None) -> npt.NDArray[np.uint8]:
    """The (H, W, 3) image with a white cross, ``rgb`` at its centre pixel, at each (row, col, rgb);
    the cross's arms leave the ``keep`` (H, W) pixels (the mask's) as they are, so a small mask
    stays visible under its own click (copy)."""
    if not pixels:
        return image
    out = image.copy()
    h, w = out.shape[:2]
    arms = np.zeros((h, w), bool)
    for row, col, _ in pixels:  # a handful of clicks: drawn one by one
        arms[max(0, row - radius):min(h, row + radius + 1), col % w] = True
        arms[row, max(0, col - 3 * radius):min(w, col + 3 * radius + 1)] = True
    if keep is not None:
        arms &= ~keep
    out[arms] = 255
    for row, col, rgb in pixels:
        out[row, col % w] = rgb
    return out


def image_box(image: npt.NDArray[np.uint8], box: tuple[int, int, int, int], rgb: tuple[int, int, int]
              ) -> npt.NDArray[np.uint8]:
    """The (H, W, 3) image with the outline of ``box`` = (row0, col0, row1, col1) drawn in ``rgb``
    on its edge pixels (copy)."""
    out = image.copy()
    r0, c0, r1, c1 = box
    out[[r0, r1], c0:c1 + 1] = rgb
    out[r0:r1 + 1, [c0, c1]] = rgb
    return out
