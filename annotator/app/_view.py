"""A tab's scene: the scan's point clouds and colours, the mask preview, click markers, the range image.

``TabView`` draws the tab's state (``_base.TabState``) with viser: the scan as two point
clouds (labelled, and unlabelled drawn smaller), the mask preview over it, a marker per click,
and the range image as an image plane ahead of the scan; only one of the 3D scan and the range
image is shown at a time. It also turns a pointer ray into the point or pixel it hits.

The clouds' points are sent in a shuffled order (``draw_order``): a browser without a GPU draws
only the first part of them while the camera moves (``_page``), and any first part is an even
thinning of the whole scan. The range image opens at one pixel per column, rows stretched to
``row_px``, centred where the 3D view looked; the page pans and zooms it with crisp pixels.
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
from ._camera import fit_view, home_view, native_distance
from ._picking import matrix_quat, nearest_to_ray

POINT_SIZE = 0.05  # metres (default of AnnotationApp.point_size); "square": the cheapest shape to draw
UNLABELLED_POINT_SCALE = 0.6  # unlabelled points are drawn this much smaller than labelled ones
IMAGE_WIDTH_M = 100.0  # the range image stands in the scene, ahead of and above the scan
IMAGE_CENTER = np.array([80.0, 0.0, 40.0])
# image local x -> world -y, local y -> world +z, normal -> world -x (faces the origin)
IMAGE_ROT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
IMAGE_ROWS_PX = 560.0  # the range image's drawn height at one pixel per column: rows stretched to fill it ...
ROW_PX = (4.0, 12.0)  # ... each row between these many pixels (128 rows: 4.4; 64: 8.75; 32: 12)
MARKER_SIZE = 0.2  # metres: click markers (positive: green circles, negative: red diamonds, pending: yellow)
POSITIVE_RGB, NEGATIVE_RGB, PENDING_RGB, POLYGON_RGB = (0, 200, 0), (230, 0, 0), (255, 200, 0), (255, 120, 0)
HEIGHT_OFF = 30.0  # metres: the height filter at its top hides nothing


def row_px(rows: int) -> float:
    """Drawn height of one range image row, in columns' widths (pixels at one pixel per column)."""
    return float(np.clip(IMAGE_ROWS_PX / rows, *ROW_PX))


def draw_order(n: int) -> npt.NDArray[np.int64]:
    """(n,) a fixed shuffle of 0..n-1: the points' order in the clouds (any first part thins evenly)."""
    return np.random.default_rng(0).permutation(n)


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
        self._pose_3d: Optional[tuple] = None  # the 3D camera (position, look-at) when the range image was opened
        self.home: tuple = ((-9.0, 0.0, 7.0), (9.0, 0.0, 0.0))  # the scan's opening view (``_camera.home_view``)

    # -- the point clouds ---------------------------------------------------------------
    def base_colors(self, idx: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
        """(K, 3) uint8 colours of the current mode (no mask) of points ``idx`` (file order).

        Scalar modes keep labelled points in their class colour (the "labels over scalars" box).
        """
        labels = self.session.labels[idx]
        if self.mode == "labels":
            out = colors.label_colors(labels, self.app.ontology)
        else:
            out = colors.scalar_colors(self.session.prepared, self.mode)[idx]
            if not self._gui_overlay.value:
                return out
            out = colors.overlay_labels(out, labels, self.app.ontology)
        if self.suggested is not None:  # suggestions on the unlabelled points, in dimmed class colours
            sug = self.suggested
            take = (labels == 0) & (sug.labels[idx] != 0) & (sug.confidence[idx] >= self.threshold())
            out[take] = colors.dimmed(self.app.ontology.colors(sug.labels[idx][take]))
        return out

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
        order = s.prepared.derived((draw_order, len(s.scan)), lambda: draw_order(len(s.scan)))
        self._shown = order[self.shown_mask()[order]]  # the drawn points, shuffled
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
        return IMAGE_WIDTH_M, IMAGE_WIDTH_M / w * h * row_px(h)

    def image_pixels(self) -> npt.NDArray[np.uint8]:
        """(H, W, 3) the range image as drawn: pseudo-RGB, labels blended in, the mask, click crosses;
        the pixels of hidden points black, as pixels without a return."""
        s = self.session
        labels = s.labels
        if self._stroke is not None and self._stroke[0] is s:  # a stroke in progress: as it will label
            labels = labels.copy()
            labels[self._stroke[1]] = 0 if self._gui_tool.value == "eraser" else (self.chosen_class() or 0)
        img = colors.image_with_labels(self._display_rgb, s.projection, labels, self.app.ontology)
        if self.suggested is not None:
            img = colors.image_with_suggestions(img, s.projection, self.suggested.labels,
                                                self.suggested.above(self.threshold(), labels), self.app.ontology)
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
            pix += [(min(int(r), proj.shape[0] - 1), min(int(c), proj.shape[1] - 1), POLYGON_RGB) for r, c in self.polygon]
            if self.box_corner is not None:
                pix.append((*self.box_corner, POLYGON_RGB))
            if self.prompt is not None and self.prompt.box is not None:
                img = colors.image_box(img, self.prompt.box, POLYGON_RGB)
        keep = colors.point_pixels(proj, self.mask) if self.mask is not None else None
        return colors.image_markers(img, pix, keep=keep)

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
                if not self._closed.is_set():  # a tab gone meanwhile has no arrays left to draw
                    self._draw_image()

        self._image_timer = threading.Timer(delay_s, draw)
        self._image_timer.daemon = True
        self._image_timer.start()

    def image_pixel_of_ray(self, origin, direction) -> Optional[tuple[int, int]]:
        """The (row, col) of the range image a click ray hits, None when it misses the image."""
        at = self.image_point_of_ray(origin, direction, snap_px=0.0)
        if at is None:
            return None
        h, w = self._image_rgb.shape[:2]
        row, col = int(np.floor(at[0])), int(np.floor(at[1]))
        return (row, col) if 0 <= row < h and 0 <= col < w else None

    def image_point_of_ray(self, origin, direction, *, snap_px: float = 1.0) -> Optional[tuple[float, float]]:
        """Where a click ray hits the range image, in continuous (row, col) (pixel (r, c) spans r..r+1);
        within ``snap_px`` pixels of an edge (on its outermost pixels), on the edge itself: a polygon
        vertex there takes in the edge pixels; None beyond that."""
        o, d = np.asarray(origin, float), np.asarray(direction, float)
        normal = IMAGE_ROT[:, 2]
        denom = d @ normal
        if abs(denom) < 1e-9:
            return None
        hit = o + d * ((IMAGE_CENTER - o) @ normal / denom)
        local = IMAGE_ROT.T @ (hit - IMAGE_CENTER)
        width, height = self.image_size_m()
        h, w = self._image_rgb.shape[:2]
        col, row = (local[0] / width + 0.5) * w, (0.5 - local[1] / height) * h
        if not (-snap_px <= row <= h + snap_px and -snap_px <= col <= w + snap_px):
            return None
        snap = lambda v, end: 0.0 if v < snap_px else (float(end) if v > end - snap_px else float(v))  # noqa: E731
        return (snap(row, h), snap(col, w)) if snap_px > 0 else (float(row), float(col))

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
            self.polygon, self.box_corner = [], None
            self.refresh_panel(palette=False)

    def view_3d(self, *, home: bool = False) -> None:
        """The 3D scan, from where the camera was before the range image (``home``: the scan's opening view)."""
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        if home or self._pose_3d is None:
            s = self.session
            self.home = s.prepared.derived((home_view,), lambda: home_view(s.scan.points, s.scan.valid))
            pose = self.home
        else:
            pose = self._pose_3d
        cam.position, cam.look_at = pose
        self._set_view("3d")

    @reported
    def frame_selection(self) -> None:
        """Fly to the mask; without one to the chosen class's points; else to the whole scan (3D), or
        the whole image (range image view)."""
        s = self.session
        target, what = None, ""
        if self.mask is not None and self.mask.any():
            target, what = self.mask & s.scan.valid, "the mask"
        elif self.chosen_class() is not None and (semantic_of(s.labels) == self.chosen_class()).any():
            target = (semantic_of(s.labels) == self.chosen_class()) & s.scan.valid
            what = f"the {self.app.ontology.labels[self.chosen_class()]} points"
        if self.view == "image":
            self._frame_image(target)
        else:
            cam = self.client.camera
            pts = s.scan.points[target if target is not None else s.scan.valid]
            cam.position, cam.look_at = fit_view(pts, cam.position, cam.look_at, cam.fov, cam.aspect)
        self.set_message(f"showing {what or ('the whole image' if self.view == 'image' else 'the whole scan')}",
                         palette=False)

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
        """The range image alone (the 3D scan hidden meanwhile), one pixel per column, centred where
        the 3D view looked; the page pans (drag) and zooms (wheel) it."""
        cam = self.client.camera
        if self.view == "3d":
            self._pose_3d = (tuple(cam.position), tuple(cam.look_at))
        cam.up_direction = (0.0, 0.0, 1.0)
        width, _ = self.image_size_m()
        h, w = self._image_rgb.shape[:2]
        dist = native_distance(width, w, int(getattr(cam, "image_width", 0) or 900), cam.fov, cam.aspect)
        fitted = 0.5 * width / (np.tan(cam.fov / 2) * cam.aspect)  # the whole width: narrower canvases than the image
        dist = min(dist, fitted)
        col = self.looked_at_column()
        x = ((col + 0.5) / w - 0.5) * width if col is not None else 0.0
        seen = dist * np.tan(cam.fov / 2) * cam.aspect  # half the width in view
        x = float(np.clip(x, -width / 2 + seen, width / 2 - seen)) if seen < width / 2 else 0.0
        centre = IMAGE_CENTER + IMAGE_ROT @ np.array([x, 0.0, 0.0])
        cam.position, cam.look_at = tuple(centre - np.array([dist, 0, 0])), tuple(centre)
        self._set_view("image")

    def _frame_image(self, target: Optional[npt.NDArray[np.bool_]]) -> None:
        """Show ``target``'s pixels (None: the whole image) in the range image view."""
        cam = self.client.camera
        width, height = self.image_size_m()
        h, w = self._image_rgb.shape[:2]
        fitted = 0.5 * width / (np.tan(cam.fov / 2) * cam.aspect)
        centre, dist = IMAGE_CENTER, fitted
        proj = self.session.projection
        if target is not None and (target & (proj.pixel_row >= 0)).any():
            on = target & (proj.pixel_row >= 0)
            r0, r1 = np.percentile(proj.pixel_row[on], [1, 99])
            c0, c1 = np.percentile(proj.pixel_col[on], [1, 99])
            if c1 - c0 < w / 2:  # not across the image's seam
                a, b = self.pixel_world(r0, c0), self.pixel_world(r1 + 1, c1 + 1)
                centre = (a + b) / 2
                span_w = max(abs(a[1] - b[1]) * 1.6, width / w * 40)
                span_h = max(abs(a[2] - b[2]) * 1.6, height / h * 6)
                dist = min(fitted, max(span_w / (2 * np.tan(cam.fov / 2) * cam.aspect), span_h / (2 * np.tan(cam.fov / 2))))
        cam.position, cam.look_at = tuple(np.asarray(centre) - np.array([dist, 0, 0])), tuple(centre)

    def looked_at_column(self) -> Optional[float]:
        """The range image column of the direction the 3D camera looks (or looked, before the image view)."""
        pos, target = self._pose_3d if self.view == "image" and self._pose_3d else \
            (self.client.camera.position, self.client.camera.look_at)
        target, pos = np.asarray(target, float), np.asarray(pos, float)
        toward = target if np.hypot(*target[:2]) > 2.0 else target - pos
        if np.hypot(*toward[:2]) < 1e-6:
            return None
        azimuths = self.session.prepared.column_azimuths
        off = np.abs(np.angle(np.exp(1j * (azimuths - np.arctan2(toward[1], toward[0])))))
        return float(np.nanargmin(off)) if np.isfinite(off).any() else None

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
        """The point of range image pixel (row, col): its owner, or the owner nearest it within a row
        and 3 columns (a click a hair beside an object, on a pixel without a return, still hits it)."""
        proj = self.session.projection
        h, w = proj.shape
        if not (0 <= row < h and 0 <= col < w):
            return None
        if proj.owner[row, col] >= 0:
            return int(proj.owner[row, col])
        rows = np.arange(max(0, row - 1), min(h, row + 2))
        cols = np.arange(col - 3, col + 4) % w
        window = proj.owner[np.ix_(rows, cols)]
        rr, cc = np.nonzero(window >= 0)
        if not rr.size:
            if not quiet:
                self.set_message("empty pixel: no return there (sky, or beyond the sensor's range)", palette=False)
            return None
        dist = (np.abs(rows[rr] - row) * row_px(h)) ** 2 + (cc - 3) ** 2  # rows are drawn taller than columns
        k = int(np.argmin(dist))
        return int(window[rr[k], cc[k]])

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
