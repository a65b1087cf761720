"""A tab's scene: the scan's point clouds and colours, the mask preview, click markers, the range image.

``TabView`` draws the tab's state (``_base.TabState``) with viser: the scan as two point
clouds (labelled, and unlabelled drawn smaller), the mask preview over it, a marker per click,
and the range image as an image plane ahead of the scan; only one of the 3D scan and the range
image is shown at a time. It also turns a pointer ray into the point or pixel it hits.
"""

from __future__ import annotations

import threading
from typing import Optional

import numpy as np
import numpy.typing as npt

from ..core.errors import AnnotatorError
from ..core.labels import semantic_of
from . import _colors as colors
from ._base import TabState, reported
from ._picking import matrix_quat, nearest_to_ray

POINT_SIZE = 0.05  # metres (default of AnnotationApp.point_size); "square": the cheapest shape to draw
UNLABELLED_POINT_SCALE = 0.6  # unlabelled points are drawn this much smaller than labelled ones
IMAGE_WIDTH_M = 100.0  # the range image stands in the scene, ahead of and above the scan
IMAGE_CENTER = np.array([80.0, 0.0, 40.0])
# image local x -> world -y, local y -> world +z, normal -> world -x (faces the origin)
IMAGE_ROT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
IMAGE_ROW_PX = 4.5  # drawn height of one sensor row at a 1280 px wide canvas (the image spans the width)
MARKER_SIZE = 0.2  # metres: click markers (positive: green circles, negative: red diamonds, pending: yellow)
POSITIVE_RGB, NEGATIVE_RGB, PENDING_RGB, POLYGON_RGB = (0, 200, 0), (230, 0, 0), (255, 200, 0), (255, 120, 0)
HEIGHT_OFF = 30.0  # metres: the height filter at its top hides nothing


def image_stretch(rows: int, cols: int) -> float:
    """Vertical stretch of a (rows, cols) range image: each row ~IMAGE_ROW_PX px at 1280 px wide, 32-128 rows."""
    ratio = float(np.clip(rows * IMAGE_ROW_PX / 1280.0, 0.08, 0.5))  # drawn height / width
    return ratio * cols / rows


class TabView(TabState):
    """The scene of one tab: what is drawn, and which point or pixel a pointer ray hits."""

    def _init_view(self) -> None:
        """The tab's scene handles, none drawn yet (``_add_cloud``, ``_draw_image`` draw them)."""
        self._image_wxyz = matrix_quat(IMAGE_ROT)
        self._cloud = None  # labelled points
        self._unlabelled_cloud = None  # unlabelled points, drawn smaller (viser has one size per cloud)
        self._labelled = np.zeros(0, bool)  # (len(_shown),) which drawn point is in _cloud
        self._mask_cloud = None
        self._mask_idx = np.zeros(0, np.int64)
        self._image = None
        self._image_timer: Optional[threading.Timer] = None
        self._markers: list = []

    # -- the point clouds ---------------------------------------------------------------
    def base_colors(self, idx: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
        """(K, 3) uint8 colours of the current mode (no mask) of points ``idx`` (file order).

        Scalar modes keep labelled points in their class colour (the "labels over scalars" box).
        """
        labels = self.session.labels[idx]
        if self.mode == "labels":
            return colors.label_colors(labels, self.app.ontology)
        scalar = colors.scalar_colors(self.session.prepared, self.mode)[idx]
        if self._gui_overlay.value:
            return colors.overlay_labels(scalar, labels, self.app.ontology)
        return scalar

    def point_colors(self) -> npt.NDArray[np.uint8]:
        """(N, 3) colours the browser was sent, in file order (no-returns, not shown: 0)."""
        out = np.zeros((len(self.session.scan), 3), np.uint8)
        out[self._shown[self._labelled]] = self._cloud.colors[: self._labelled.sum()]
        out[self._shown[~self._labelled]] = self._unlabelled_cloud.colors[: (~self._labelled).sum()]
        if self._mask_idx.size:
            out[self._mask_idx] = self._mask_cloud.colors[: self._mask_idx.size]
        return out

    def shown_mask(self) -> npt.NDArray[np.bool_]:
        """(N,) True for the points drawn: returns, of a shown class, not above the height filter."""
        s = self.session
        keep = s.scan.valid.copy()
        if self.hidden_classes:
            keep &= ~np.isin(semantic_of(s.labels), np.fromiter(self.hidden_classes, np.int64))
        if self.max_height is not None:
            keep &= s.scan.points[:, 2] <= self.max_height
        return keep

    def _add_cloud(self) -> None:
        """(Re)send the scan's drawn points (after a scan change, or a class / height filter change)."""
        s = self.session
        # Only returns are drawn (no-returns are ~40% of an OS1 scan); _shown maps the
        # drawn points back to file order for colours, clicks and boxes.
        self._shown = np.flatnonzero(self.shown_mask())
        self._shown_set = np.zeros(len(s.scan), bool)
        self._shown_set[self._shown] = True
        self._send_clouds()

    def _send_clouds(self) -> None:
        """Send the drawn points as two clouds: labelled ones, and the unlabelled ones smaller, so that
        no class looks like them (a point moves between the two when its label changes)."""
        self._labelled = self._labelled_now()
        for attr, name, which, size in (("_cloud", "/scan", self._labelled, 1.0),
                                        ("_unlabelled_cloud", "/scan_unlabelled", ~self._labelled,
                                         UNLABELLED_POINT_SCALE)):
            idx = self._shown[which]
            points = _at_least_two(self.session.scan.points[idx].astype(np.float32))
            setattr(self, attr, self.client.scene.add_point_cloud(
                name, points=points, colors=_at_least_two(self.base_colors(idx)),
                point_size=self.app.point_size * size, point_shape="square", point_shading="flat",
                precision="float32", visible=self.view == "3d" and len(idx) > 0))

    def _labelled_now(self) -> npt.NDArray[np.bool_]:
        return semantic_of(self.session.labels[self._shown]) != 0

    def refresh_colors(self, *, image: bool = True) -> None:
        with self.lock:
            if not np.array_equal(self._labelled_now(), self._labelled):
                self._send_clouds()  # points were labelled or unlabelled: they change cloud
            else:
                self._cloud.colors = _at_least_two(self.base_colors(self._shown[self._labelled]))
                self._unlabelled_cloud.colors = _at_least_two(self.base_colors(self._shown[~self._labelled]))
            self._draw_mask()
            if image:
                self._draw_image()

    @reported
    def _set_mode(self, mode: str) -> None:
        if mode not in colors.COLOR_MODES:  # only a hand-made message can send another
            raise AnnotatorError(f"unknown colour mode {mode!r}")
        self.mode = mode
        if self._gui_mode.value != mode:
            self._gui_mode.value = mode
        self._gui_legend.content = colors.legend_html(self.session.prepared, mode)
        self.refresh_colors(image=False)
        self.refresh_panel()

    # -- the mask preview and the click markers -----------------------------------------
    def _small_cloud(self, name: str, idx_or_points, rgb, size: float, shape: str):
        """A small point cloud (mask, prompt markers), or None when there is nothing to draw.

        It uses the same shader as the scan (per-point colours, so at least 2 points: one
        colour would switch viser to a uniform-colour shader), which keeps the compiled WebGL
        program alive: software WebGL takes a long time to compile one.
        """
        pts = np.asarray(idx_or_points, np.float32).reshape(-1, 3)
        rgb = np.asarray(rgb, np.uint8).reshape(-1, 3)
        if len(pts) == 1:
            pts, rgb = np.repeat(pts, 2, axis=0), np.repeat(rgb, 2, axis=0)
        return self.client.scene.add_point_cloud(name, points=pts, colors=rgb, point_size=size, point_shape=shape,
                                                 point_shading="flat", precision="float32", visible=self.view == "3d")

    def _draw_mask(self) -> None:
        """The mask preview: its points only, in the mask colour, a little larger, over the scan (it blinks)."""
        s = self.session
        idx = np.flatnonzero(self.mask & self._shown_set) if self.mask is not None else np.zeros(0, np.int64)
        self._mask_idx = idx
        if self._mask_cloud is not None:
            self._mask_cloud.remove()
            self._mask_cloud = None
        if idx.size:
            rgb = colors.overlay_mask(self.base_colors(idx), np.ones(idx.size, bool), alpha=0.85)
            self._mask_cloud = self._small_cloud("/mask", s.scan.points[idx], rgb, self.app.point_size * 1.5, "square")

    def _draw_markers(self) -> None:
        """A marker at every click: positive green circles, negative red diamonds, the pending one yellow."""
        for handle in self._markers:
            handle.remove()
        self._markers = []
        pts = self.session.scan.points
        groups = [("/prompts/positive", self.positive, POSITIVE_RGB, "circle"),
                  ("/prompts/negative", self.negative, NEGATIVE_RGB, "diamond")]
        if self.pending is not None:
            groups.append(("/prompts/pending", [self.pending[0]], PENDING_RGB, "circle" if self.pending[1] else "diamond"))
        for name, idx, rgb, shape in groups:
            if idx:  # the pending one larger: it must catch the eye during a wait of seconds, even far away
                size = MARKER_SIZE * (3 if name.endswith("pending") else 1)
                self._markers.append(self._small_cloud(name, pts[idx], [rgb] * len(idx), size, shape))
        if self.polygon and self.view == "3d":
            self._markers.append(self._small_cloud("/prompts/polygon", self._polygon_world, [POLYGON_RGB] * len(self.polygon),
                                                   MARKER_SIZE * 0.6, "square"))
        self.marker_seq += 1

    # -- the range image ----------------------------------------------------------------
    def image_size_m(self) -> tuple[float, float]:
        """(width, height) of the range image in the scene, metres (the stretch suits the sensor's rows)."""
        h, w = self._image_rgb.shape[:2]
        return IMAGE_WIDTH_M, IMAGE_WIDTH_M * h / w * image_stretch(h, w)

    def image_pixels(self) -> npt.NDArray[np.uint8]:
        """(H, W, 3) the range image as drawn: pseudo-RGB, labels blended in, the mask, click crosses;
        the pixels of hidden points black, as pixels without a return."""
        s = self.session
        labels = s.labels
        if self._stroke is not None and self._stroke[0] is s:  # a stroke in progress: as it will label
            labels = labels.copy()
            labels[self._stroke[1]] = 0 if self._gui_tool.value == "eraser" else self.current_class()
        img = colors.image_with_labels(self._image_rgb, s.projection, labels, self.app.ontology)
        img = colors.image_with_mask(img, s.projection, self.mask)
        if self.hidden_classes or self.max_height is not None:  # hidden points look like no return here too
            owner = s.projection.owner
            img[(owner >= 0) & ~self._shown_set[np.maximum(owner, 0)]] = 0
        clicks = [(i, POSITIVE_RGB) for i in self.positive] + [(i, NEGATIVE_RGB) for i in self.negative]
        if self.pending is not None:
            clicks.append((self.pending[0], PENDING_RGB))
        proj = s.projection
        pix = [(int(proj.pixel_row[i]), int(proj.pixel_col[i]), rgb) for i, rgb in clicks if proj.pixel_row[i] >= 0]
        if self.view == "image":
            pix += [(int(r), int(c), POLYGON_RGB) for r, c in self.polygon]
        return colors.image_markers(img, pix)

    def _draw_image(self) -> None:
        # viser draws an image's row 0 at the plane's local -y, the bottom of this plane: send it
        # upside down, so row 0 is drawn at the top, where image_pixel_of_ray and pixel_world put
        # it (the browser test compares the page with image_pixels)
        img = np.ascontiguousarray(self.image_pixels()[::-1])
        width, height = self.image_size_m()
        if self._image is not None and tuple(self._image.image.shape) != tuple(img.shape):
            self._image.remove()  # another sensor: another size
            self._image = None
        if self._image is None:
            # No per-image on_click: viser washes a clickable image yellow under the cursor (hiding
            # the mask); the scene's click handler hits the image plane instead (on_click).
            self._image = self.client.scene.add_image(
                "/range_image", img, width, height, format="png", position=tuple(IMAGE_CENTER),
                wxyz=tuple(self._image_wxyz), cast_shadow=False, receive_shadow=False, visible=self.view == "image")
        else:
            self._image.image = img

    def _draw_image_soon(self, delay_s: float = 0.08) -> None:
        """Redraw the range image after ``delay_s`` (off the click's path; the latest mask wins)."""
        if self._image_timer is not None:
            self._image_timer.cancel()

        def draw() -> None:
            with self.lock:
                self._draw_image()

        self._image_timer = threading.Timer(delay_s, draw)
        self._image_timer.daemon = True
        self._image_timer.start()

    def image_pixel_of_ray(self, origin, direction) -> Optional[tuple[int, int]]:
        """The (row, col) of the range image a click ray hits, None when it misses the image."""
        o, d = np.asarray(origin, float), np.asarray(direction, float)
        normal = IMAGE_ROT[:, 2]
        denom = d @ normal
        if abs(denom) < 1e-9:
            return None
        hit = o + d * ((IMAGE_CENTER - o) @ normal / denom)
        local = IMAGE_ROT.T @ (hit - IMAGE_CENTER)
        width, height = self.image_size_m()
        h, w = self._image_rgb.shape[:2]
        col = int(np.floor((local[0] / width + 0.5) * w))
        row = int(np.floor((0.5 - local[1] / height) * h))
        return (row, col) if 0 <= row < h and 0 <= col < w else None

    def pixel_world(self, row: float, col: float) -> npt.NDArray[np.float64]:
        """World position of the centre of range image pixel (row, col) (the inverse of image_pixel_of_ray)."""
        h, w = self._image_rgb.shape[:2]
        width, height = self.image_size_m()
        local = np.array([((col + 0.5) / w - 0.5) * width, (0.5 - (row + 0.5) / h) * height, 0.0])
        return IMAGE_CENTER + IMAGE_ROT @ local

    # -- the views: 3D or the range image -----------------------------------------------
    def _set_view(self, view: str) -> None:
        """Show the 3D scan or the range image, never both: the other is hidden, not in the way."""
        with self.lock:
            self.view = view
            self._cloud.visible = view == "3d" and bool(self._labelled.any())
            self._unlabelled_cloud.visible = view == "3d" and not bool(self._labelled.all())
            for handle in self._markers + ([self._mask_cloud] if self._mask_cloud is not None else []):
                handle.visible = view == "3d"
            self._image.visible = view == "image"
            self.polygon = []
            self.refresh_panel(palette=False)

    def view_3d(self) -> None:
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        pos, target = np.array([-22.0, 0.0, 18.0]), np.array([8.0, 0.0, 0.0])
        cam.position, cam.look_at = tuple(pos), tuple(target)
        self._set_view("3d")

    def focus_view(self) -> None:
        """Encode next the SAM window the 3D camera looks towards: where a first click most likely lands.

        The direction is that of the orbit centre from the sensor, or of the view when the
        camera orbits the sensor itself.
        """
        if self.view != "3d" or self._closed.is_set():
            return
        cam = self.client.camera
        target, pos = np.asarray(cam.look_at, float), np.asarray(cam.position, float)
        toward = target if np.hypot(*target[:2]) > 2.0 else target - pos
        if np.hypot(*toward[:2]) < 1e-6:  # looking straight down at the sensor: any window
            return
        frame = self.frame
        s = self.session
        azimuths = s.prepared.column_azimuths
        off = np.abs(np.angle(np.exp(1j * (azimuths - np.arctan2(toward[1], toward[0])))))
        if np.isfinite(off).any():
            self.app.workspace.focus(frame, float(np.nanargmin(off)))

    def view_image(self) -> None:
        """The range image across the whole canvas width, alone (the 3D scan is hidden meanwhile)."""
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        width, _ = self.image_size_m()
        dist = 0.5 * width / (np.tan(cam.fov / 2) * cam.aspect)  # the image spans the canvas width
        cam.position, cam.look_at = tuple(IMAGE_CENTER - np.array([dist, 0, 0])), tuple(IMAGE_CENTER)
        self._set_view("image")

    # -- pointer rays to points ---------------------------------------------------------
    def point_of_ray(self, origin, direction, *, quiet: bool = False) -> Optional[int]:
        """The shown point a pointer ray hits: in 3D the point nearest the ray, in the range image view
        the point of the pixel it hits; None (and, unless ``quiet``, a message why) when there is none."""
        say = (lambda text: None) if quiet else (lambda text: self.set_message(text, palette=False))
        s = self.session
        if self.view == "image":
            pixel = self.image_pixel_of_ray(origin, direction)
            if pixel is None:
                say("the click is outside the range image")
                return None
            idx = self.pixel_point(*pixel, quiet=quiet)
            if idx is not None and not self._shown_set[idx]:  # as in 3D: hidden points take no clicks
                say("that pixel's point is hidden (Show classes, Hide above z)")
                return None
            return idx
        idx = nearest_to_ray(s.scan.points, self._shown_set, origin, direction,
                             tolerance_rad=self.app.click_tolerance_rad)
        if idx is None:
            say("no point under the click")
        return idx

    def pixel_point(self, row: int, col: int, *, quiet: bool = False) -> Optional[int]:
        """The point of range image pixel (row, col): its owner, or the nearest owner within 3 columns of the row."""
        proj = self.session.projection
        h, w = proj.shape
        if not (0 <= row < h and 0 <= col < w):
            return None
        owners = proj.owner[row]
        if owners[col] < 0:
            filled = np.flatnonzero(owners >= 0)
            if not filled.size or np.abs(filled - col).min() > 3:
                if not quiet:
                    self.set_message("empty pixel", palette=False)
                return None
            col = int(filled[np.argmin(np.abs(filled - col))])
        return int(owners[col])

    # -- filters: classes shown, height -------------------------------------------------
    @reported
    def set_class_shown(self, semantic: int, shown: bool) -> None:
        """Show or hide the points of one class (0: unlabelled); hidden points take no clicks or brushes."""
        with self.lock:
            (self.hidden_classes.discard if shown else self.hidden_classes.add)(int(semantic))
            self._redraw_filtered()
        name = self.app.ontology.labels.get(int(semantic), "unlabelled") if semantic else "unlabelled"
        self.set_message(f"{'showing' if shown else 'hiding'} {name}", palette=False)

    @reported
    def set_max_height(self, z: Optional[float]) -> None:
        """Hide the points above ``z`` metres (None: none), to reach the ground under trees."""
        with self.lock:
            self.max_height = None if z is None or z >= HEIGHT_OFF else float(z)
            self._redraw_filtered()
        self.set_message("height filter off" if self.max_height is None else f"hiding points above z = {self.max_height:g} m",
                         palette=False)

    def _redraw_filtered(self) -> None:
        self._add_cloud()
        self._draw_mask()
        self._draw_markers()
        self._draw_image()  # hidden points are hidden there too


def _at_least_two(rows: np.ndarray) -> np.ndarray:
    """A point cloud's array with at least two rows: one colour would switch viser to its
    uniform-colour shader (see ``TabView._small_cloud``), none draws nothing (the cloud is hidden)."""
    if len(rows) >= 2:
        return rows
    return np.repeat(rows, 2, axis=0) if len(rows) else np.zeros((2, 3), rows.dtype)
