"""``PreparedScan``: a scan and its sensor profile, with every derived array computed once.

The app's colours, the range image a person sees and the image SAM encodes all read the same
arrays from here, so what SAM sees is what the user sees by construction::

    prepared = PreparedScan(scan)               # nothing computed yet
    prepared.projection                         # the grid (annotator.core.projection.project)
    prepared.calibration                        # calibration.calibrate on that grid, once
    prepared.values("near_range_reflectivity")  # (N,) per point
    prepared.pseudo_rgb("rin")                  # (H, W, 3) uint8, once per preset

Each item is computed on first use, under its own lock (a second thread asking for it waits
for the first instead of computing it again; different items compute side by side). A user
error (``AnnotatorError``: no intensity to calibrate, ...) is remembered and raised again, not
retried on every call; other exceptions are not remembered.

Higher layers keep their own per-scan items here through ``derived(key, compute)``, the key
being the function (or class) that computes the item and its parameters, never a name shared
by convention: ``annotator.scan_geometry.ScanGeometry.of(prepared)`` holds the ground, the depth
segments and the surface features every prompt reads.
"""

from __future__ import annotations

import threading
from collections import Counter
from typing import Callable, Hashable, Optional, TypeVar

import numpy as np
import numpy.typing as npt

from calibration import Calibration, calibrate, estimate_normals
from sam_adapter import CHANNEL_FOR_LETTER, build_pseudo_rgb

from .core.errors import AnnotatorError
from .core.projection import RangeProjection, project
from .core.scan import Scan
from .core.sensors import SensorProfile

T = TypeVar("T")

# Channel keys: the names of ``Calibration`` fields where calibration makes them.
CALIBRATED_CHANNELS = ("near_range_reflectivity", "reflectivity", "normal_x", "normal_y", "normal_z")
CHANNELS = ("range", "intensity", "height") + CALIBRATED_CHANNELS
# Preset names that once meant something else; refused with the name to use.
RETIRED_PRESETS = {"rir": "rin"}


def check_preset(preset: str) -> str:
    """The preset in lower case, or a one-line error naming the letters allowed."""
    p = preset.lower()
    if p in RETIRED_PRESETS:
        raise AnnotatorError(f"channel preset {preset!r} is now called {RETIRED_PRESETS[p]!r} "
                             "(range, intensity, near-range reflectivity)")
    if len(p) != 3 or any(c not in CHANNEL_FOR_LETTER for c in p):
        raise AnnotatorError(f"channel preset {preset!r}: want three letters from {''.join(CHANNEL_FOR_LETTER)} "
                             "(r range, i intensity, n near-range reflectivity, e reflectivity, h height, "
                             "x/y/z normal), e.g. rin, rrr, iii, nnn")
    return p


def default_preset(scan: Scan) -> str:
    """``"rin"`` (range, intensity, near-range reflectivity), or ``"rrr"`` for a scan without an
    intensity field (x, y, z only), whose prompts also ask SAM on its height image
    (``annotator.segmenter.SegmenterConfig.second_image``)."""
    return "rrr" if "no_intensity" in scan.extra else "rin"


class PreparedScan:
    """One scan with a profile, and the derived arrays every consumer shares.

    Args:
        scan: the loaded scan (file order, no-returns kept).
        profile: the sensor profile to project and calibrate with; default the scan's own.
        projection: the scan's grid when already computed (with this profile); else computed on first use.

    Attributes:
        computed: how often each item was computed (``"projection"``, ``"calibration"``,
            ``"pseudo_rgb:rin"``, ...); every count stays at 1 (tests check it).
    """

    def __init__(self, scan: Scan, profile: Optional[SensorProfile] = None, *,
                 projection: Optional[RangeProjection] = None) -> None:
        self.scan = scan
        self.profile = profile or scan.sensor
        self.computed: Counter[str] = Counter()
        self._items: dict[Hashable, object] = {}
        self._locks: dict[Hashable, threading.Lock] = {}
        self._guard = threading.Lock()
        if projection is not None:  # a grid computed before (of this scan with this profile)
            if projection.pixel_row.shape != (len(scan),):
                raise AnnotatorError(f"the projection maps {len(projection.pixel_row)} points, the scan has {len(scan)}")
            self._items["projection"] = projection

    def __len__(self) -> int:
        return len(self.scan)

    # -- the items ----------------------------------------------------------------------
    @property
    def projection(self) -> RangeProjection:
        """The range image and point <-> pixel maps (the only grid)."""
        return self._memo("projection", lambda: project(self.scan, self.profile))

    @property
    def calibration(self) -> Calibration:
        """Per-point reflectivity, normals and incidence on this scan's grid.

        Raises:
            AnnotatorError: the scan cannot be calibrated (no intensity field, no valid point).
        """
        return self._memo("calibration", lambda: calibrate(self.scan, self.profile, projection=self.projection))

    @property
    def normals(self) -> npt.NDArray[np.float32]:
        """(N, 3) unit normals: the calibration's, or, for a scan without intensity (which cannot
        be calibrated), ``calibration.estimate_normals`` on the same grid: normals are geometry only."""

        def compute() -> npt.NDArray[np.float32]:
            try:
                return self.calibration.normals
            except AnnotatorError:
                if self.scan.num_valid == 0:
                    raise
                return estimate_normals(self.scan, self.profile, projection=self.projection).normals

        return self._memo("normals", compute)

    @property
    def ranges(self) -> npt.NDArray[np.float32]:
        """(N,) metres, 0 for invalid points."""
        return self._memo("ranges", lambda: self.scan.range)

    def values(self, channel: str) -> npt.NDArray[np.float32]:
        """(N,) float32 per-point values of a channel key (see ``CHANNELS``)."""
        if channel not in CHANNELS:
            raise AnnotatorError(f"unknown channel {channel!r}; choose from {', '.join(CHANNELS)}")
        return self._memo(f"values:{channel}", lambda: self._compute_values(channel))

    def image(self, channel: str) -> npt.NDArray[np.float32]:
        """(H, W) float32 image of a channel, each pixel its owner's value (0 where empty)."""
        return self._memo(f"image:{channel}", lambda: self.projection.image_of(self.values(channel)))

    def pseudo_rgb(self, preset: str) -> npt.NDArray[np.uint8]:
        """(H, W, 3) uint8 image of three channels (``preset`` letters), the one SAM encodes and the app shows."""
        letters = check_preset(preset)

        def build() -> npt.NDArray[np.uint8]:
            channels = {CHANNEL_FOR_LETTER[c]: self.image(CHANNEL_FOR_LETTER[c]) for c in set(letters)}
            image = build_pseudo_rgb(channels, self.projection.filled, letters)
            image.flags.writeable = False  # shared by the app and SAM
            return image

        return self._memo(f"pseudo_rgb:{letters}", build)

    def stored_intensity(self) -> npt.NDArray[np.float32]:
        """(N,) intensity as a file of this sensor stores it; with a cross-sensor map, the mapped
        values as a file of the target stores them (raw / the target's ``intensity_scale``)."""
        cmap = self.profile.cross_sensor
        if cmap is None:
            return self.scan.intensity
        return self._memo("stored_intensity", lambda: cmap.stored(self.values("intensity")))

    @property
    def column_azimuths(self) -> npt.NDArray[np.float64]:
        """(W,) radians: the direction each range image column looks (``RangeProjection.column_azimuths``)."""
        return self._memo("column_azimuths", lambda: self.projection.column_azimuths(self.scan.points))

    # -- items of higher layers -------------------------------------------------------------
    def derived(self, key: tuple[Hashable, ...], compute: Callable[[], T]) -> T:
        """``compute()`` once per ``key`` for this scan (thread-safe, as the items above).

        ``key`` is ``(what computes it, *its parameters)``: the function or class of the item
        first, so two modules can only share an item by naming the same function, and an item
        computed with other parameters is another item.
        """
        if not key or not callable(key[0]):
            raise TypeError(f"derived() keys start with the function or class that computes the item, not {key!r}")
        return self._memo(key, compute)

    # -- memo -----------------------------------------------------------------------------
    def _memo(self, name: Hashable, compute: Callable[[], T]) -> T:
        """``compute()`` once per ``name`` for this scan (thread-safe); later calls return the result."""
        if name in self._items:
            return self._result(name)
        with self._guard:
            lock = self._locks.setdefault(name, threading.Lock())
        with lock:
            if name not in self._items:
                try:
                    value: object = compute()
                except AnnotatorError as exc:
                    value = _Failed(exc)
                self.computed[_count_name(name)] += 1
                self._items[name] = value
        return self._result(name)

    def _result(self, name: str):
        value = self._items[name]
        if isinstance(value, _Failed):
            raise value.error
        return value

    def _compute_values(self, channel: str) -> npt.NDArray[np.float32]:
        scan = self.scan
        if channel == "range":
            return self.ranges
        if channel == "intensity":
            if self.profile.cross_sensor is not None:  # mapped onto the target's raw units by calibration
                cal = self.calibration
                return np.where(cal.valid, cal.intensity, 0).astype(np.float32)
            # Raw sensor units (the profile's scale), as calibration uses them.
            return np.where(scan.valid, scan.intensity * np.float32(self.profile.intensity_scale), 0).astype(np.float32)
        if channel == "height":
            return np.where(scan.valid, scan.points[:, 2], 0).astype(np.float32)
        if channel.startswith("normal_"):
            return np.ascontiguousarray(self.normals[:, "xyz".index(channel[-1])])
        cal = self.calibration
        values = getattr(cal, channel)
        # Points calibration drops (too close) carry no value: NaN, so scaling and colours skip them.
        return np.where(cal.valid, values, np.nan).astype(np.float32)


def _count_name(key: Hashable) -> str:
    """The name ``computed`` counts an item under: its own for this module's items, else the
    ``derived`` key with its function's qualified name (``"ScanGeometry.ground"``)."""
    if isinstance(key, tuple):
        head = getattr(key[0], "__qualname__", repr(key[0]))
        return head + (repr(key[1:]) if len(key) > 1 else "")
    return str(key)


class _Failed:
    """A remembered ``AnnotatorError`` of one item."""

    def __init__(self, error: AnnotatorError) -> None:
        self.error = error
