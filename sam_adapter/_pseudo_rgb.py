"""Pseudo-RGB images from per-pixel channels, and the view geometry fed to SAM. Pure numpy.

No LiDAR I/O here: the caller passes (H, W) channel arrays of a projection (range image) and
its valid-pixel mask. A preset is three letters, one per output colour (R, G, B):

====== ======================== =====================================================
letter channel name              scaling (default)
====== ======================== =====================================================
r      ``range``                log(1 + range), 1st-99th percentile of valid pixels
i      ``intensity``            1st-99th percentile
n      ``near_range_reflectivity`` 1st-99th percentile (near-range calibrated reflectivity)
e      ``reflectivity``         1st-99th percentile (reflectivity without the near-range term)
h      ``height``               1st-99th percentile (z coordinate)
x/y/z  ``normal_x/y/z``         fixed (-1, 1) (unit normal components)
====== ======================== =====================================================

Common presets: ``rin`` (the paper's SAM input), ``iii``, ``rrr``, ``nnn``, ``hhh``, ``xyz`` (normals as colours).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Mapping, Sequence

import cv2
import numpy as np
import numpy.typing as npt

from annotator.core.errors import AnnotatorError

CHANNEL_FOR_LETTER: dict[str, str] = {
    "r": "range",
    "i": "intensity",
    "n": "near_range_reflectivity",
    "e": "reflectivity",
    "h": "height",
    "x": "normal_x",
    "y": "normal_y",
    "z": "normal_z",
}
PRESETS: tuple[str, ...] = ("rin", "iii", "rrr", "nnn", "hhh", "xyz", "rie", "nnh")
_FIXED_DEFAULT = {"x": (-1.0, 1.0), "y": (-1.0, 1.0), "z": (-1.0, 1.0)}


def hole_fill_index(
    valid: npt.NDArray[np.bool_], *, max_hole: int = 3
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
    """Where each pixel takes its value from after closing small holes.

    A run of at most ``max_hole`` invalid pixels with valid pixels on *both* sides along a row
    (first) or a column (then) takes the value of the nearest of the two. Holes open to one
    side (object borders against empty sky) are left alone, so objects are not grown.

    Args:
        valid: (H, W) bool, True where the projection has a point.
    Returns:
        ``(rows, cols, filled)``: (H, W) source row and column per pixel (identity where
        nothing changes) and the (H, W) bool validity after filling.
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.ndim != 2:
        raise ValueError(f"valid must be (H, W), got {valid.shape}")
    h, w = valid.shape
    rows, cols = np.indices((h, w))
    if max_hole <= 0:
        return rows, cols, valid.copy()
    src_c, fill_h = _fill_along_rows(valid, max_hole)
    src_r, fill_v = _fill_along_rows(valid.T, max_hole)
    src_r, fill_v = src_r.T, fill_v.T & ~fill_h
    cols = np.where(fill_h, src_c, cols)
    rows = np.where(fill_v, src_r, rows)
    return rows, cols, valid | fill_h | fill_v


def _fill_along_rows(valid: npt.NDArray[np.bool_], max_hole: int) -> tuple[np.ndarray, np.ndarray]:
    w = valid.shape[1]
    idx = np.broadcast_to(np.arange(w), valid.shape)
    prev = np.maximum.accumulate(np.where(valid, idx, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(valid, idx, w)[:, ::-1], axis=1)[:, ::-1]
    fill = ~valid & (prev >= 0) & (nxt < w) & (nxt - prev - 1 <= max_hole)
    source = np.where(idx - prev <= nxt - idx, prev, nxt)
    return source, fill


def _channel(channels: Mapping[str, np.ndarray], letter: str, preset: str) -> np.ndarray:
    name = CHANNEL_FOR_LETTER[letter]
    if name not in channels:
        have = ", ".join(sorted(channels)) or "none"
        raise AnnotatorError(
            f"pseudo-RGB preset {preset!r} needs channel {name!r} (letter {letter!r}); "
            f"available: {have}"
        )
    return np.asarray(channels[name], dtype=np.float32)


def scale_channel(
    values: npt.NDArray[np.float32],
    valid: npt.NDArray[np.bool_],
    *,
    letter: str,
    scale: tuple[float, float] | None = None,
    percentiles: tuple[float, float] = (1.0, 99.0),
) -> tuple[npt.NDArray[np.float32], tuple[float, float]]:
    """Map one channel to [0, 1] over valid pixels; return it and the (lo, hi) used.

    Range (``letter="r"``) is log-scaled: log(1 + max(r, 0)); a fixed ``scale`` is given in
    metres and log-scaled the same way. Without ``scale``: the ``percentiles`` of the valid
    pixels (normals default to (-1, 1)). A constant channel maps to 0.5.
    """
    v = values.astype(np.float32, copy=True)
    if letter == "r":
        v = np.log1p(np.maximum(v, 0.0))
    scale = scale if scale is not None else _FIXED_DEFAULT.get(letter)
    if scale is not None:
        lo, hi = (float(s) for s in scale)
        if letter == "r":
            lo, hi = math.log1p(max(lo, 0.0)), math.log1p(max(hi, 0.0))
    elif valid.any():
        lo, hi = (float(p) for p in np.percentile(v[valid], percentiles))
    else:
        lo, hi = 0.0, 1.0
    if hi - lo <= 1e-12 * max(1.0, abs(lo)):
        out = np.full_like(v, 0.5)
    else:
        out = np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    return out, (lo, hi)


def build_pseudo_rgb(
    channels: Mapping[str, npt.NDArray[np.float32]],
    valid: npt.NDArray[np.bool_],
    preset: str,
    *,
    scales: Mapping[str, tuple[float, float]] | None = None,
    fill_holes: bool = True,
    max_hole: int = 3,
    percentiles: tuple[float, float] = (1.0, 99.0),
) -> npt.NDArray[np.uint8]:
    """A (H, W, 3) uint8 image for SAM from three channels chosen by ``preset``.

    Args:
        channels: channel name (see ``CHANNEL_FOR_LETTER``) -> (H, W) float array.
        valid: (H, W) bool, True where the projection has a point; invalid pixels (and
            non-finite values) come out black (0, 0, 0).
        preset: three letters, e.g. ``"rin"`` = range, intensity, near-range reflectivity as R, G, B.
        scales: optional fixed (lo, hi) per channel, keyed by name or letter, in channel units
            (metres for range), e.g. stored in the sensor profile; others use percentiles.
        fill_holes: close holes of up to ``max_hole`` pixels along rows/columns first
            (:func:`hole_fill_index`), so empty projection pixels do not cut objects.
        percentiles: (low, high) percentiles for robust scaling.
    Returns:
        (H, W, 3) uint8 RGB, values in [0, 255].
    """
    preset = preset.lower()
    if len(preset) != 3 or any(c not in CHANNEL_FOR_LETTER for c in preset):
        raise AnnotatorError(
            f"pseudo-RGB preset {preset!r}: want 3 letters from {''.join(CHANNEL_FOR_LETTER)} "
            f"(e.g. {', '.join(PRESETS)})"
        )
    valid = np.asarray(valid, dtype=bool)
    if valid.ndim != 2:
        raise ValueError(f"valid must be (H, W), got {valid.shape}")
    scales = scales or {}
    planes: dict[str, np.ndarray] = {}
    combined = valid.copy()
    for letter in dict.fromkeys(preset):
        values = _channel(channels, letter, preset)
        if values.shape != valid.shape:
            raise ValueError(f"channel {CHANNEL_FOR_LETTER[letter]!r} is {values.shape}, "
                             f"valid is {valid.shape}")
        ok = valid & np.isfinite(values)
        fixed = scales.get(CHANNEL_FOR_LETTER[letter], scales.get(letter))
        scaled, _ = scale_channel(np.where(ok, values, 0.0), ok, letter=letter, scale=fixed,
                                  percentiles=percentiles)
        planes[letter] = np.where(ok, np.rint(scaled * 255.0), 0.0).astype(np.uint8)
        combined &= ok
    image = np.stack([planes[c] for c in preset], axis=-1)
    if not fill_holes:
        return np.where(combined[..., None], image, 0).astype(np.uint8)
    rows, cols, filled = hole_fill_index(combined, max_hole=max_hole)
    return np.where(filled[..., None], image[rows, cols], 0).astype(np.uint8)


# ---------------------------------------------------------------------- view geometry
def stretch_rows(
    image: np.ndarray, factor: float, *, interpolation: Literal["linear", "nearest"] = "linear"
) -> np.ndarray:
    """Stretch an (H, W[, C]) image vertically to round(H * factor) rows; columns unchanged.

    Pixel centres map as y' + 0.5 = (y + 0.5) * f (see :class:`SamView`). bool input is
    stretched with nearest neighbour.
    """
    h, w = image.shape[:2]
    out_h = max(1, int(round(h * factor)))
    if out_h == h:
        return image.copy()
    if interpolation == "nearest" or image.dtype == bool:
        src = np.minimum(((np.arange(out_h) + 0.5) * h / out_h).astype(np.intp), h - 1)
        return image[src]
    return cv2.resize(image, (w, out_h), interpolation=cv2.INTER_LINEAR)


def unstretch_rows(array: np.ndarray, height: int) -> np.ndarray:
    """Inverse of :func:`stretch_rows` for masks/logits: (H', W) back to (height, W).

    Float arrays are area-averaged; bool masks keep a pixel when at least half of its
    stretched rows are set.
    """
    if array.shape[0] == height:
        return array.copy()
    as_float = cv2.resize(array.astype(np.float32), (array.shape[1], height),
                          interpolation=cv2.INTER_AREA)
    return as_float >= 0.5 if array.dtype == bool else as_float


@dataclass(frozen=True)
class SamView:
    """A window of columns of a wide (H, W) image, stretched vertically, as one SAM input.

    Attributes:
        source_shape: (H, W) of the full image.
        x0: first source column of the window.
        width: number of columns.
        row_factor: vertical stretch; the view has round(H * row_factor) rows.
        wrap: columns wrap around modulo W (360-degree panoramas).

    Coordinates: ``x`` columns, ``y`` rows, pixel centres at integer + 0.5 offsets being
    preserved: x' = x - x0 (mod W with wrap), y' = (y + 0.5) * f - 0.5, f = view H / source H.
    """

    source_shape: tuple[int, int]
    x0: int
    width: int
    row_factor: float = 1.0
    wrap: bool = False

    @property
    def shape(self) -> tuple[int, int]:
        """(H', W') of the view image."""
        return max(1, int(round(self.source_shape[0] * self.row_factor))), self.width

    @property
    def _fy(self) -> float:
        return self.shape[0] / self.source_shape[0]

    def columns(self) -> npt.NDArray[np.intp]:
        """(width,) source column of each view column."""
        cols = self.x0 + np.arange(self.width)
        return cols % self.source_shape[1] if self.wrap else cols

    def crop(
        self, image: np.ndarray, *, interpolation: Literal["linear", "nearest"] = "linear"
    ) -> np.ndarray:
        """The view image of an (H, W[, C]) source image (crop columns, then stretch rows)."""
        if image.shape[:2] != tuple(self.source_shape):
            raise ValueError(f"image is {image.shape[:2]}, view expects {self.source_shape}")
        return stretch_rows(image[:, self.columns()], self.row_factor, interpolation=interpolation)

    def to_view(self, xy: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """(..., 2) source x, y -> view x, y."""
        xy = np.array(xy, dtype=np.float32, copy=True)
        xy[..., 0] -= self.x0
        if self.wrap:
            xy[..., 0] %= self.source_shape[1]
        xy[..., 1] = (xy[..., 1] + 0.5) * self._fy - 0.5
        return xy

    def from_view(self, xy: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """(..., 2) view x, y -> source x, y."""
        xy = np.array(xy, dtype=np.float32, copy=True)
        xy[..., 0] += self.x0
        if self.wrap:
            xy[..., 0] %= self.source_shape[1]
        xy[..., 1] = (xy[..., 1] + 0.5) / self._fy - 0.5
        return xy

    def box_to_view(self, box: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """(4,) source x0, y0, x1, y1 -> view box (corners mapped with :meth:`to_view`)."""
        return self.to_view(np.asarray(box, np.float32).reshape(2, 2)).reshape(4)

    def _view_x(self, x: npt.ArrayLike) -> npt.NDArray[np.float32]:
        x = np.asarray(x, np.float32)
        return self.to_view(np.stack([x, np.zeros_like(x)], -1))[..., 0]

    def margin(self, x: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Distance in columns from source ``x`` to the nearer view edge; < 0 outside."""
        u = self._view_x(x)
        return np.minimum(u + 0.5, self.width - 0.5 - u)

    def contains(self, x: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether source column(s) ``x`` fall inside the window: view x in [-0.5, width - 0.5)."""
        u = self._view_x(x)
        return (u >= -0.5) & (u < self.width - 0.5)

    def to_source(self, array: np.ndarray, *, fill: float | bool = 0) -> np.ndarray:
        """A view-sized (H', width) mask or logit map -> full (H, W), ``fill`` outside."""
        if array.shape[:2] != self.shape:
            raise ValueError(f"array is {array.shape[:2]}, view is {self.shape}")
        small = unstretch_rows(array, self.source_shape[0])
        out = np.full(self.source_shape, fill, dtype=small.dtype)
        out[:, self.columns()] = small
        return out


def plan_views(
    source_shape: tuple[int, int],
    *,
    window_width: int = 512,
    overlap: int = 128,
    row_factor: float = 8.0,
    wrap: bool = False,
) -> list[SamView]:
    """Overlapping windows covering all columns of a wide image.

    The default turns a 64 x 2048 range image into five 512 x 512 views (8x vertical stretch,
    at least 128 columns overlap), each filling SAM's square input. With ``wrap`` the windows
    go round a 360-degree panorama, so objects on the seam get a view too.
    """
    h, w = (int(s) for s in source_shape)
    if window_width >= w:
        return [SamView((h, w), 0, w, row_factor)]
    if not 0 <= overlap < window_width:
        raise ValueError(f"need 0 <= overlap < window_width, got {overlap}, {window_width}")
    stride = window_width - overlap
    if wrap:
        n = math.ceil(w / stride)
        starts = np.rint(np.linspace(0, w, n, endpoint=False)).astype(int)
    else:
        n = math.ceil((w - window_width) / stride) + 1
        starts = np.rint(np.linspace(0, w - window_width, n)).astype(int)
    return [SamView((h, w), int(x0), window_width, row_factor, wrap) for x0 in starts]


def pick_view(views: Sequence[SamView], x: float) -> int:
    """Index of the view containing source column ``x`` in which it is furthest from an edge."""
    margins = [float(v.margin(x)) if v.contains(x) else -np.inf for v in views]
    best = int(np.argmax(margins))
    if margins[best] == -np.inf:
        raise ValueError(f"column {x} is outside every view")
    return best
