"""Per-browser-tab state and controls: prompts, mask preview, colour mode, camera, GUI.

One ``ClientUI`` per connected tab. The scene objects (point cloud, range image, prompt
markers) are per client, and each tab holds its own prompt handle (``Session.prompt``), so each
previews and refines its own mask; accepted edits go to the shared ``Session``, which saves
them, and the workspace tells every tab on that scan to redraw.

Every event handler reports failures in the tab's status line (``_reported``) instead of
letting viser's thread swallow them.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import html
import json
import threading
import time
import traceback
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np
import numpy.typing as npt

from ..core.errors import AnnotatorError
from ..core.labels import semantic_of
from . import _colors as colors
from ._picking import nearest_to_ray, points_in_rect

if TYPE_CHECKING:
    import viser

    from ._server import AnnotationApp

POINT_SIZE = 0.05  # metres (default of AnnotationApp.point_size); "square": the cheapest shape to draw
UNLABELLED_POINT_SCALE = 0.6  # unlabelled points are drawn this much smaller than labelled ones
STROKE_CATCHER_M = 500.0  # radius of the invisible sphere that takes ctrl-drags: beyond any scan and the range image
IMAGE_WIDTH_M = 100.0  # the range image stands in the scene, ahead of and above the scan
IMAGE_CENTER = np.array([80.0, 0.0, 40.0])
# image local x -> world -y, local y -> world +z, normal -> world -x (faces the origin)
IMAGE_ROT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
IMAGE_ROW_PX = 4.5  # drawn height of one sensor row at a 1280 px wide canvas (the image spans the width)
MARKER_SIZE = 0.2  # metres: click markers (positive: green circles, negative: red diamonds, pending: yellow)
POSITIVE_RGB, NEGATIVE_RGB, PENDING_RGB, POLYGON_RGB = (0, 200, 0), (230, 0, 0), (255, 200, 0), (255, 120, 0)
BLINK_S = (0.6, 0.3)  # the mask preview is shown, then hidden (the labels under it show), in turn
TOOLS = ("SAM click", "brush", "eraser", "polygon")
HEIGHT_OFF = 30.0  # metres: the height filter at its top hides nothing
# None of these is one of viser's camera keys (W A S D Q E and the arrows move the camera while
# held), so a hotkey never moves the view. The digits pick classes (CLASS_KEYS).
HOTKEYS = [("enter", "accept mask as current class/instance (polygon tool: label the polygon)"),
           ("escape", "discard mask and prompts (polygon tool: its vertices)"),
           ("backspace", "take back the last click (the mask of the others stays)"),
           ("X", "toggle negative clicks"), ("M", "show the next candidate mask of the last click"),
           ("N", "new instance"), ("Z", "undo"), ("Y", "redo"),
           ("T", "next tool (SAM click, brush, eraser, polygon)"),
           ("P", "show the next pre-label proposal to name as the mask"),
           ("C", "cycle colour mode"), ("R", "toggle 3D / range image view"),
           ("pagedown", "next scan"), ("pageup", "previous scan")]
CLASS_KEYS = ("1", "2", "3", "4", "5", "6", "7", "8", "9", "0")  # the first ten classes of the dropdown


def image_stretch(rows: int, cols: int) -> float:
    """Vertical stretch of a (rows, cols) range image: each row ~IMAGE_ROW_PX px at 1280 px wide, 32-128 rows."""
    ratio = float(np.clip(rows * IMAGE_ROW_PX / 1280.0, 0.08, 0.5))  # drawn height / width
    return ratio * cols / rows


def _reported(method: Callable) -> Callable:
    """Run an event handler; a failure becomes the tab's status message (user errors in one line)."""

    @functools.wraps(method)
    def wrapper(self: "ClientUI", *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except AnnotatorError as exc:
            self.set_message(f"error: {exc}")
        except Exception as exc:  # a bug: say so in the tab, keep the traceback in the server log
            traceback.print_exc()
            self.set_message(f"internal error ({type(exc).__name__}: {exc}); see the server log")
        return None

    return wrapper


class ClientUI:
    """State and controls of one browser tab."""

    def __init__(self, app: "AnnotationApp", client: "viser.ClientHandle", frame: int = 0) -> None:
        from ._picking import matrix_quat

        self.app, self.client = app, client
        self.author = f"tab-{client.client_id}"  # who made an edit, for per-tab undo
        self.frame = frame
        self.prompt = None  # this tab's prompt handle on the current frame's session
        self.mask: Optional[npt.NDArray[np.bool_]] = None  # the preview: the prompt's mask, plus box additions
        self.mode = "labels"
        self.view = "3d"
        self.instance: Optional[int] = None  # None: a new instance id on every accept
        self.mask_seq = 0  # bumps whenever this tab's mask preview changes
        self.last_prompt_ms = 0.0  # Session.prompt (with its lock wait) of the last prompt
        self.last_server_ms = 0.0  # click event to the mask's points queued for sending
        self.last_marker_ms = 0.0  # click event to the pending marker queued (a click that waits for SAM's windows)
        self._t_event: Optional[float] = None
        self.message = ""
        self.busy = ""  # what this tab waits for now ("segmenting the click ..."), "" when idle
        self.pending: Optional[tuple[int, bool]] = None  # the click being segmented: (point, positive)
        self.marker_seq = 0  # bumps whenever the click markers change
        self.last_hit: Optional[int] = None  # the point the last scene click hit (any tool)
        # pre-label proposals to name with P: (point indices, class or None, instance or None)
        self.proposals: list[tuple[npt.NDArray[np.int64], Optional[int], Optional[int]]] = []
        self.polygon: list[tuple[float, float]] = []  # polygon tool vertices: screen (u, v) or image (row, col)
        self._polygon_world: list = []  # in 3D: where each vertex's marker stands (the point hit, or 15 m out)
        self.hidden_classes: set[int] = set()
        self.max_height: Optional[float] = None  # the height filter: points above it are hidden
        self._prelabel_job: Optional[threading.Thread] = None
        self.lock = threading.RLock()
        # refresh_panel runs on event threads and the ticker; it reads and writes under this (short)
        # lock, so the status last written is never an older one (self.lock is held through SAM runs)
        self._panel_lock = threading.Lock()
        self._image_wxyz = matrix_quat(IMAGE_ROT)
        self._cloud = None  # labelled points
        self._unlabelled_cloud = None  # unlabelled points, drawn smaller (viser has one size per cloud)
        self._labelled = np.zeros(0, bool)  # (len(_shown),) which drawn point is in _cloud
        self._mask_cloud = None
        self._mask_idx = np.zeros(0, np.int64)
        self._image = None
        self._image_timer: Optional[threading.Timer] = None
        self._markers: list = []
        self._stroke = None  # a ctrl-drag in progress: (session, (N,) points under it, points hit)
        self._stroke_cloud = None
        self._stroke_worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"tab-{client.client_id}-stroke")
        self.last_stroke: list[int] = []  # the points the last finished stroke hit, in order
        self._closed = threading.Event()
        self._build_gui()
        self._add_stroke_catcher()
        client.camera.on_update(lambda _camera: self.focus_view())
        self.load_frame(frame, camera=True)
        self._ticker = threading.Thread(target=self._tick, name=f"tab-{client.client_id}-ticker", daemon=True)
        self._ticker.start()

    # -- scene ---------------------------------------------------------------------------
    @property
    def session(self):
        return self.app.workspace.session(self.frame)

    @property
    def positive(self) -> list[int]:
        return self.prompt.positive if self.prompt is not None else []

    @property
    def negative(self) -> list[int]:
        return self.prompt.negative if self.prompt is not None else []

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

    @_reported
    def load_frame(self, frame: int, *, camera: bool = False) -> None:
        with self.lock:
            if self.prompt is not None:
                self.prompt.close()  # the old frame may be evicted now
            self.frame = int(np.clip(frame, 0, len(self.app.workspace) - 1))
            self.mask = None
            self.proposals = []  # they were the old frame's
            self.polygon = []
            s = self.session
            self.message = self.app.workspace.imported.get(self.frame, "")  # "" clears the last scan's message
            self.prompt = s.prompt()
            self.max_height = None if self._gui_height.value >= HEIGHT_OFF else float(self._gui_height.value)
            self._add_cloud()
            self._draw_mask()  # after /scan: drawn later, so the mask wins the depth ties
            self._draw_markers()
            self._image_rgb = s.prepared.pseudo_rgb(s.preset)
            self._draw_image()
            if camera:
                self.view_3d()
            self.focus_view()  # before prefetch: the window in view encodes first
            self._gui_frame.value = self.frame
            self._gui_legend.content = colors.legend_html(s.prepared, self.mode)
            self.refresh_panel()
            self.client.flush()
            # This scan first (when not prepared yet); the next one only once this one is ready,
            # so the two never share the cores while a person waits for this one.
            self.app.workspace.prefetch(self.frame)
            threading.Thread(target=self._prefetch_next, args=(self.frame,), name="prefetch-next", daemon=True).start()

    def _prefetch_next(self, frame: int) -> None:
        ws = self.app.workspace
        while not self._closed.is_set() and self.frame == frame and ws.preparation(frame).stage not in ("ready", "failed"):
            time.sleep(0.25)
        if self.frame == frame and not self._closed.is_set():
            ws.prefetch(frame + 1)

    # -- the range image ----------------------------------------------------------------------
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

    def labels_changed(self) -> None:
        """The frame's labels changed (this tab's edit or another's): redraw colours and counts."""
        if self.hidden_classes:  # a point may have moved into or out of a hidden class
            with self.lock:
                self._add_cloud()
        self.refresh_colors()
        self.refresh_panel()

    def close(self) -> None:
        """The tab went away: wait for its background pre-label job, release its prompt handle."""
        self._closed.set()
        self._stroke_worker.shutdown(wait=False)
        job = self._prelabel_job
        if job is not None and job.is_alive():
            job.join(timeout=120)  # SAM inside it must not be cut off at interpreter exit
        if self.prompt is not None:
            self.prompt.close()

    def _tick(self) -> None:
        """Blink the mask preview, and keep the busy indicator current while the scan prepares."""
        shown, last, failed = True, None, ""
        while not self._closed.wait(BLINK_S[0] if shown else BLINK_S[1]):
            cloud = self._mask_cloud
            shown = not shown if cloud is not None and self.app.blink else True
            try:
                if cloud is not None:
                    cloud.visible = shown and self.view == "3d"
                prep = self.app.workspace.preparation(self.frame)
                now = (self.frame, prep.stage, prep.encoded, self.busy)
                if now != last:
                    last = now
                    self.refresh_panel(palette=False)
            except Exception as exc:
                if self._closed.is_set():
                    break  # the tab is closing; its handles may be gone
                if repr(exc) != failed:  # a bug: in the server log once, and the ticker goes on
                    failed = repr(exc)
                    traceback.print_exc()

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

    # -- prompting -----------------------------------------------------------------------
    @_reported
    def on_click(self, origin, direction, screen_pos: Optional[tuple[float, float]] = None) -> None:
        """A click in the scene: on a point in 3D, on a pixel in the range image view; the tool decides."""
        self._t_event = time.perf_counter()
        with self.lock:
            prompt, tool = self.prompt, self._gui_tool.value
        if tool == "polygon":
            if self.view == "image":
                pixel = self.image_pixel_of_ray(origin, direction)
                if pixel is None:
                    self.set_message("the click is outside the range image", palette=False)
                    return
                return self.add_polygon_vertex(pixel)
            if screen_pos is None:
                raise AnnotatorError("this click has no screen position for a polygon vertex")
            return self.add_polygon_vertex(tuple(screen_pos), ray=(origin, direction))
        idx = self.point_of_ray(origin, direction)
        if idx is None:
            return
        self.last_hit = int(idx)
        if tool in ("brush", "eraser"):
            return self.brush(idx, erase=tool == "eraser")
        self.add_prompt(idx, prompt=prompt)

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

    @_reported
    def add_prompt(self, idx: int, *, negative: Optional[bool] = None, prompt=None) -> None:
        """A click on point ``idx``: the tab's prompt handle segments, the preview shows the mask.

        While the scan's SAM windows still encode (a wait of seconds), a yellow marker shows the
        click at once; then the mask and the click's own marker (warm, they come together). ``prompt``: the handle the click
        was aimed at; when the tab has moved to another scan since, the click is dropped.
        """
        negative = self._gui_negative.value if negative is None else negative
        t0 = time.perf_counter()
        t_event, self._t_event = (self._t_event or t0), None
        with self.lock:
            if prompt is not None and prompt is not self.prompt:
                return
            s = self.session
            prep = self.app.workspace.preparation(self.frame)
            waiting = prep.stage in ("opening", "encoding")
            self.pending = (int(idx), not negative)
            self.busy = "segmenting the click (the scan's SAM windows are still encoding)" if waiting else "segmenting the click"
            if waiting:  # a long wait: the marker now, before SAM runs (warm, it comes with the mask)
                self._draw_markers()
                if self.view == "image":
                    self._draw_image()
                self.refresh_panel(palette=False)
                self.client.flush()
                self.last_marker_ms = (time.perf_counter() - t_event) * 1000
            # while the scan encodes: this click's window first, with the cores (Workspace.prompt_waiting)
            waits = (self.app.workspace.prompt_waiting(self.frame, float(s.projection.pixel_col[int(idx)]))
                     if waiting else contextlib.nullcontext())
            try:
                with waits:
                    self.mask = self.prompt.click(int(idx), positive=not negative)
            except ImportError as exc:
                raise AnnotatorError(f"SAM is not available ({exc}); use the box tools") from None
            finally:
                self.pending, self.busy = None, ""
            self.last_prompt_ms = (time.perf_counter() - t0) * 1000
            self.mask_seq += 1
            self._draw_mask()  # the mask's points first: what the user waits for
            self._draw_markers()
            self.last_server_ms = (time.perf_counter() - t_event) * 1000  # click event -> mask queued
            self.set_message(self._mask_message(), palette=False)
            self.client.flush()  # send the mask now, in its own message window
            self._draw_image_soon()  # the range image (PNG) a moment later, in a later window

    @_reported
    def undo_click(self) -> None:
        """Take the last click back: the mask of the clicks before it is shown again (not discarded)."""
        with self.lock:
            if self.prompt is None or not self.prompt.clicks:
                self.set_message("no click to take back", palette=False)
                return
            self.mask = self.prompt.undo_click()
            self.mask_seq += 1
            self._draw_mask()
            self._draw_markers()
            self.set_message(f"took back the last click; {len(self.prompt.clicks)} left", palette=False)
            self._draw_image_soon()

    def _mask_message(self) -> str:
        p = self.prompt
        if p is not None and len(p.candidates) > 1:  # the point count is in the status line already
            return f"candidate {p.shown + 1}/{len(p.candidates)}: {p.candidates[p.shown].label} (M: next)"
        return "mask ready"

    @_reported
    def next_candidate(self) -> None:
        """Show the last click's next candidate mask (SAM's others, the depth segment, ...)."""
        with self.lock:
            mask = self.prompt.cycle() if self.prompt is not None else None
            if mask is None:
                self.set_message("no candidates: click an object first")
                return
            self.mask = mask
            self.mask_seq += 1
            self._draw_mask()
            self.set_message(self._mask_message(), palette=False)
            self._draw_image_soon()

    # -- edits -----------------------------------------------------------------------------
    @_reported
    def accept(self) -> None:
        with self.lock:
            if self.mask is None or not self.mask.any():
                self.set_message("nothing to accept: click an object first")
                return
            semantic = self.current_class()
            instance = 0 if self.app.ontology.is_stuff(semantic) else self.instance
            name = self.app.ontology.labels.get(semantic, semantic)
            mask, s = self.mask, self.session  # the frame the mask belongs to, even if the tab moves on
            if self.hidden_classes or self.max_height is not None:
                mask = mask & self._shown_set  # what the preview shows: hidden points keep their labels
            self.prompt.clear()
            self.mask = None
            self.mask_seq += 1
            self._draw_markers()
            self.message = f"labelled {int(mask.sum())} points as {name}"
        # outside the tab's lock: the session tells every tab, and each redraw takes its tab's lock
        s.assign(mask, semantic, instance, protect=self._gui_protect.value, description=f"accept {name}",
                 author=self.author)

    @_reported
    def undo(self) -> None:
        """Undo this tab's newest edit (or one of a tab that left): other tabs' edits stay."""
        edit = self.session.undo(others=self.app.authors_except(self))
        self.set_message("nothing to undo" if edit is None else f"undid {edit.description}")

    @_reported
    def redo(self) -> None:
        edit = self.session.redo(others=self.app.authors_except(self))
        self.set_message("nothing to redo" if edit is None else f"redid {edit.description}")

    def assign_box(self, mask: npt.NDArray[np.bool_], session=None) -> None:
        """Apply the box action to ``mask`` (N,) of ``session`` (default: the tab's current scan)."""
        action = self._gui_box.value
        if action == "add to mask":
            with self.lock:
                if session is not None and session is not self.session:
                    return  # the tab moved to another scan meanwhile
                self.mask = mask if self.mask is None else (self.mask | mask)
                self.mask_seq += 1
                self._draw_mask()
                self.set_message(f"mask: {int(self.mask.sum())} points", palette=False)
                self._draw_image()
            return
        s = session or self.session
        self.message = f"{action}: {int(mask.sum())} points in the box"
        if action == "erase":
            s.erase(mask, author=self.author)
        else:
            semantic = self.current_class()
            instance = 0 if self.app.ontology.is_stuff(semantic) else self.instance
            s.assign(mask, semantic, instance, protect=self._gui_protect.value, description="box assign",
                     author=self.author)

    def brush_mask(self, idx: int) -> npt.NDArray[np.bool_]:
        """(N,) the shown points within the brush radius (metres, in 3D) of point ``idx``."""
        s = self.session
        d = s.scan.points - s.scan.points[int(idx)]
        radius = float(self._gui_radius.value)
        return self._shown_set & (np.einsum("ij,ij->i", d, d) <= radius * radius)

    @_reported
    def brush(self, idx: int, *, erase: bool = False) -> None:
        """Paint the current class (or erase to unlabelled) on the drawn points within the brush radius
        of point ``idx``: one undoable edit per dab."""
        with self.lock:
            s = self.session
            mask = self.brush_mask(idx)
        self._apply_brush(s, mask, "brush", erase)

    def _apply_brush(self, s, mask: npt.NDArray[np.bool_], what: str, erase: bool, note: str = "") -> None:
        radius = float(self._gui_radius.value)
        if erase:
            self.message = f"{what}: erased {int(mask.sum())} points ({radius:g} m{note})"
            s.erase(mask, author=self.author)
            return
        self._assign_chosen(s, mask, what, f" ({radius:g} m{note})")

    @_reported
    def on_stroke(self, phase: str, origin, target) -> None:
        """A ctrl-drag in the scene with the brush or eraser tool (``phase`` "start", "update" or
        "end"; the pointer's ray runs from ``origin``, the camera, through ``target``): the tool along
        the pointer's path; the points it passes are shown as it goes and change on release, as one
        undoable edit."""
        if self._gui_tool.value not in ("brush", "eraser") and self._stroke is None:
            return  # the tool changed as the drag began (the catcher is hidden now)
        with self.lock:
            s = self.session
            if phase == "start" or self._stroke is None or self._stroke[0] is not s:
                self._stroke = (s, np.zeros(len(s.scan), bool), [])  # the session, its points, the hits
            _, mask, hits = self._stroke
            idx = self.point_of_ray(origin, np.subtract(target, origin), quiet=True)
            if idx is not None and (not hits or hits[-1] != idx):
                hits.append(int(idx))
                mask |= self.brush_mask(idx)
            erase = self._gui_tool.value == "eraser"
            if phase != "end":
                self._draw_stroke(mask, erase)
                self.message = f"stroke: {int(mask.sum())} points under the brush"
                self.refresh_panel(palette=False)
                return
            self._stroke = None
            self.last_stroke = list(hits)
            self._draw_stroke(None, erase)
        if mask.any():
            self._apply_brush(s, mask, "brush stroke", erase, f", {len(hits)} dabs")
        else:
            self.set_message("the stroke passed no point", palette=False)

    def _add_stroke_catcher(self) -> None:
        """An invisible sphere round the scene that takes ctrl-drags (viser's point clouds take no
        drags): each drag event goes to ``on_stroke`` in order, on one worker thread of this tab.
        It is there with the brush and eraser tools only (``_sync_stroke_catcher``)."""
        catcher = self.client.scene.add_icosphere("/stroke_catcher", radius=STROKE_CATCHER_M, color=(0, 0, 0),
                                                  opacity=0.0, side="double", cast_shadow=False, receive_shadow=False,
                                                  visible=False)
        self._catcher = catcher
        self._gui_tool.on_update(lambda _e: self._sync_stroke_catcher())
        self._sync_stroke_catcher()

        @catcher.on_drag("left", modifier="cmd/ctrl")
        async def _drag(event) -> None:  # async: viser awaits it on its loop, so the phases stay in order
            origin = tuple(self.client.camera.position)
            with contextlib.suppress(RuntimeError):  # the tab closed: its worker takes no more events
                self._stroke_worker.submit(self.on_stroke, event.phase, origin, tuple(event.end_position))

    def _sync_stroke_catcher(self) -> None:
        # Drawn, even fully transparent, a sphere that fills the screen costs every frame a shading pass:
        # in headless chromium (software WebGL, 100k points, the camera turning) frames took 2.4-2.7 times as long.
        if self._closed.is_set():  # the tab has gone (its tool can still change as it closes)
            return
        self._catcher.visible = self._gui_tool.value in ("brush", "eraser")

    def _draw_stroke(self, mask: Optional[npt.NDArray[np.bool_]], erase: bool) -> None:
        """The points under a stroke in progress, in the class colour (unlabelled colour for the eraser):
        over the scan in 3D, in the range image (``image_pixels``) in its view."""
        if self._stroke_cloud is not None:
            self._stroke_cloud.remove()
            self._stroke_cloud = None
        if self.view == "image":
            self._draw_image_soon(0.0)
            return
        if mask is None or not mask.any():
            return
        idx = np.flatnonzero(mask)
        semantic = 0 if erase else self.current_class()
        rgb = colors.label_colors(np.full(idx.size, semantic, np.uint32), self.app.ontology)
        self._stroke_cloud = self._small_cloud("/stroke", self.session.scan.points[idx], rgb, self.app.point_size * 1.5,
                                               "square")

    def _assign_chosen(self, s, mask: npt.NDArray[np.bool_], what: str, note: str = "") -> None:
        """Label ``mask`` (N,) of session ``s`` as the chosen class and instance: one undoable edit,
        "``what`` CLASS"; outside the tab's lock (the session tells every tab, each redraw takes its lock)."""
        semantic = self.current_class()
        instance = 0 if self.app.ontology.is_stuff(semantic) else self.instance
        name = self.app.ontology.labels.get(semantic, semantic)
        self.message = f"{what}: {int(mask.sum())} points as {name}{note}"
        s.assign(mask, semantic, instance, protect=self._gui_protect.value, description=f"{what} {name}",
                 author=self.author)

    @_reported
    def add_polygon_vertex(self, vertex: tuple[float, float], *, ray=None) -> None:
        """A polygon tool vertex: screen (u, v) in the 3D view, (row, col) in the range image view."""
        with self.lock:
            self.polygon.append((float(vertex[0]), float(vertex[1])))
            if self.view == "3d":
                o, d = np.asarray(ray[0], float), np.asarray(ray[1], float)
                hit = nearest_to_ray(self.session.scan.points, self._shown_set, o, d,
                                     tolerance_rad=self.app.click_tolerance_rad)
                at = self.session.scan.points[hit] if hit is not None else o + 15.0 * d / np.linalg.norm(d)
                self._polygon_world = self._polygon_world[: len(self.polygon) - 1] + [at]
                self._draw_markers()
            else:
                self._draw_image()
            n = len(self.polygon)
            self.set_message(f"polygon: {n} vertices" + ("; Enter labels the points inside, Escape drops it" if n >= 3 else ""),
                             palette=False)

    @_reported
    def close_polygon(self) -> None:
        """Label the drawn points inside the polygon with the current class (one undoable edit)."""
        from ._picking import points_in_polygon, project_to_screen

        with self.lock:
            if len(self.polygon) < 3:
                self.set_message("a polygon needs 3 vertices or more", palette=False)
                return
            s, poly = self.session, np.asarray(self.polygon)
            if self.view == "3d":  # the camera of now: keep it still while placing vertices
                cam = self.client.camera
                uv, front = project_to_screen(s.scan.points, cam.position, cam.wxyz, cam.fov, cam.aspect)
                mask = front & points_in_polygon(uv, poly)
            else:
                proj = s.projection
                rc = np.stack([proj.pixel_row, proj.pixel_col], axis=1).astype(np.float64) + 0.5
                mask = (proj.pixel_row >= 0) & points_in_polygon(rc, poly)
            mask &= self._shown_set
            self.polygon = []
            self._draw_markers()
        self._assign_chosen(s, mask, "polygon")
        if self.view == "image":
            self._draw_image_soon()

    def _enter(self) -> None:
        (self.close_polygon if self._gui_tool.value == "polygon" and self.polygon else self.accept)()

    def _escape(self) -> None:
        if self.polygon:
            with self.lock:
                self.polygon = []
                self._draw_markers()
                self._draw_image_soon()
            self.set_message("polygon dropped", palette=False)
        else:
            self.discard()

    @_reported
    def set_class_shown(self, semantic: int, shown: bool) -> None:
        """Show or hide the points of one class (0: unlabelled); hidden points take no clicks or brushes."""
        with self.lock:
            (self.hidden_classes.discard if shown else self.hidden_classes.add)(int(semantic))
            self._redraw_filtered()
        name = self.app.ontology.labels.get(int(semantic), "unlabelled") if semantic else "unlabelled"
        self.set_message(f"{'showing' if shown else 'hiding'} {name}", palette=False)

    @_reported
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

    # -- pre-labels --------------------------------------------------------------------------
    @_reported
    def prelabel_scan(self, *, wait: bool = False) -> None:
        """Pre-label the scan in the background (``AnnotationApp.prelabels``): one undoable edit
        into unlabelled points; proposals of unknown class wait for **P**. ``wait``: block (tests)."""
        with self.lock:
            if self._prelabel_job is not None and self._prelabel_job.is_alive():
                self.set_message("pre-labelling is under way", palette=False)
                return
            session = self.session
            job = threading.Thread(target=self._prelabel, args=(session,), name="prelabel", daemon=True)
            self.set_message("pre-labelling the scan ...", palette=False)
            job.start()  # under the lock: nobody sees a job that is not yet started
            self._prelabel_job = job
        if wait:
            job.join()

    @_reported
    def _prelabel(self, session) -> None:
        labels, to_name, source = self.app.prelabels(session)
        edit = session.prelabel(labels, description=f"pre-label ({source})", author=self.author)
        with self.lock:
            if session is self.session:
                self.proposals = [(idx, None, None) for idx in to_name]
        hint = f"; {len(to_name)} proposals to name: press P" if to_name else ""
        self.set_message(f"pre-labelled {edit.size} points ({source}){hint}")

    @_reported
    def propagate_next(self) -> None:
        """Carry this scan's labels to the next one (poses needed) as a pre-label edit there, and go to it."""
        from ..propagation import propagate, to_world

        ws = self.app.workspace
        here, there = self.frame, self.frame + 1
        if there >= len(ws) or ws.frames[there].sequence != ws.frames[here].sequence:
            raise AnnotatorError("this is the last scan of its sequence: nothing to propagate to")
        pose_here, pose_there = ws.dataset.pose(here), ws.dataset.pose(there)
        if pose_here is None or pose_there is None:
            raise AnnotatorError("the sequence has no poses.txt: labels cannot be carried between scans")
        source, target = ws.session(here), ws.session(there)
        labels = source.labels_copy()
        keep = source.scan.valid & (semantic_of(labels) != 0)
        if not keep.any():
            raise AnnotatorError("this scan has no labels to propagate yet")
        valid = target.scan.valid
        got, _ = propagate([(to_world(source.scan.points[keep], pose_here), labels[keep])],
                           to_world(target.scan.points[valid], pose_there), np.linalg.norm(target.scan.points[valid], axis=1))
        carried = np.zeros(len(target.scan), np.uint32)
        carried[valid] = got
        edit = target.prelabel(carried, description=f"propagated from {ws.name(here)}", author=self.author)
        self.load_frame(there)
        self.set_message(f"propagated {edit.size} points from {ws.name(here)} (unlabelled points only); Z undoes; "
                         "prompting SAM with the carried objects ...")
        with self.lock:  # one background job per tab, as Pre-label scan
            job = threading.Thread(target=self._offer_carried_objects, args=(target, carried),
                                   name="carried-objects", daemon=True)
            job.start()
            self._prelabel_job = job

    @_reported
    def _offer_carried_objects(self, session, carried: npt.NDArray[np.uint32]) -> None:
        """Each carried thing (an instance of a non-stuff class) prompts SAM with click + box on the new
        scan; its mask, less points labelled otherwise, is offered with its class and instance (P, then A)."""
        from ..backprojection import backproject
        from ..proposals import ProposalConfig, refine_region

        segmenter = self.app.workspace.segmenter
        sam = segmenter if hasattr(segmenter, "encode_view") else None
        proj = session.projection
        owner = proj.is_owner
        offers = []
        labels = session.labels_copy()  # the carried pre-labels are in; one copy for every object
        for label in np.unique(carried[carried >> 16 != 0]):
            semantic, instance = int(label & 0xFFFF), int(label >> 16)
            if self.app.ontology.is_stuff(semantic):
                continue
            points = np.flatnonzero(carried == label)
            region = np.zeros(proj.shape, bool)
            own = points[owner[points]]
            region[proj.pixel_row[own], proj.pixel_col[own]] = True
            mask = refine_region(session.prepared, sam, region, ProposalConfig(preset=session.preset)) if sam else None
            grown = backproject(mask, proj, session.prepared.ranges) if mask is not None else np.zeros(len(carried), bool)
            take = (grown & (labels == 0)) | (labels == label)  # SAM's extra points, and the carried ones still there
            if take.any():
                offers.append((np.flatnonzero(take), semantic, instance))
        with self.lock:
            if session is self.session:
                self.proposals = offers
        self.set_message(f"{len(offers)} carried objects to confirm: P shows each with its class and instance, A accepts")
    @_reported
    def next_proposal(self) -> None:
        """Show the next proposal whose points are still unnamed as the mask (pick a class, then A);
        a carried object comes with its class and instance chosen."""
        with self.lock:
            s = self.session
            while self.proposals:
                idx, semantic, instance = self.proposals.pop(0)
                current = s.labels[idx]
                keep = semantic_of(current) == 0  # unnamed points, and a carried object's own points
                if semantic is not None:
                    keep |= current == ((instance << 16) | semantic)
                idx = idx[keep]
                if idx.size:
                    break
            else:
                self.set_message("no proposals left to name (Pre-label scan makes them)", palette=False)
                return
            mask = np.zeros(len(s.scan), bool)
            mask[idx] = True
            if self.prompt is not None:
                self.prompt.clear()
            self.mask = mask
            self.mask_seq += 1
            if semantic is not None:  # a carried object: A gives it the same class and instance as before
                self._gui_class.value = next(n for n in self._gui_class.options if n.split(" ", 1)[0] == str(semantic))
                self.instance = instance
            self._draw_markers()
            self._draw_mask()
            self._draw_image_soon()
            what = "pick a class and press A" if semantic is None else \
                f"{self.app.ontology.labels.get(semantic, semantic)} instance {instance}: press A"
            self.set_message(f"proposal: {idx.size} points, {len(self.proposals)} more; {what}", palette=False)

    @_reported
    def discard(self) -> None:
        with self.lock:
            self.prompt.clear()
            self.mask = None
            self.mask_seq += 1
            self._draw_markers()
            self._draw_mask()
            self._draw_image()
            self.set_message("discarded", palette=False)

    def current_class(self) -> int:
        """The class chosen in the dropdown; one the ontology lacks (a hand-made message) is refused."""
        text = str(self._gui_class.value).split(" ", 1)[0]
        if not text.isdigit() or int(text) not in self.app.ontology.labels:
            raise AnnotatorError(f"class {self._gui_class.value!r} is not in the ontology")
        return int(text)

    # -- GUI -------------------------------------------------------------------------------
    def set_message(self, text: str, *, palette: bool = True) -> None:
        self.message = text
        self.refresh_panel(palette=palette)

    def status(self) -> dict:
        s = self.session
        ws = self.app.workspace
        prep = ws.preparation(self.frame)
        return {"frame": self.frame, "name": ws.name(self.frame), "frames": len(ws),
                "revision": s.revision, "mask_seq": self.mask_seq,
                "mask_points": int(self.mask.sum()) if self.mask is not None else 0,
                "positive": len(self.positive), "negative": len(self.negative), "mode": self.mode,
                "candidate": self.prompt.shown if self.prompt is not None and self.prompt.candidates else None,
                "candidates": [c.label for c in self.prompt.candidates] if self.prompt is not None else [],
                "prompt_ms": round(self.last_prompt_ms, 1), "server_ms": round(self.last_server_ms, 1),
                "marker_ms": round(self.last_marker_ms, 1),
                "prepared": prep.stage == "ready", "stage": prep.stage, "encoded": prep.encoded,
                "windows": prep.windows, "preparation_error": prep.error,
                "unsaved": s.dirty, "save_error": s.save_error or "",
                "busy": self.busy_text(prep), "markers": len(self.positive) + len(self.negative) + (self.pending is not None),
                "marker_seq": self.marker_seq, "hit": self.last_hit, "view": self.view, "tool": self._gui_tool.value,
                "polygon": len(self.polygon), "hidden": sorted(self.hidden_classes), "shown_points": int(self._shown.size),
                "message": self.message}

    def busy_text(self, prep) -> str:
        """The busy indicator: what the tab waits for ("encoding window 2/4"), "ready", or the error."""
        if prep.stage == "failed":
            return f"error: {prep.error}"
        if prep.stage == "opening":
            work = "opening the scan"
        elif prep.stage == "encoding":
            work = f"encoding window {min(prep.encoded + 1, prep.windows)}/{prep.windows}"
        else:
            work = ""
        if self.busy:
            return f"{self.busy}; {work}" if work else self.busy
        return work or "ready"

    def refresh_panel(self, *, palette: bool = True) -> None:
        """Redraw the busy bar and the status line (and with ``palette`` the class table) from now's state."""
        with self._panel_lock:
            self._refresh_panel(palette)

    def _refresh_panel(self, palette: bool) -> None:
        st = self.status()
        warning = ""
        if st["save_error"]:  # stays until a save succeeds, whatever the status line says meanwhile
            warning = (f'<div id="ann-unsaved" style="background:#c62828;color:white;padding:0.3em;font-weight:bold">'
                       f'NOT SAVED: {html.escape(st["save_error"])}. Edits are kept and saving is retried; '
                       f'do not close the server until this goes away.</div>')
        busy = st["busy"]
        tone = "#c62828" if busy.startswith("error") else ("#2e7d32" if busy == "ready" else "#ef6c00")
        spin = "" if busy == "ready" or busy.startswith("error") else "&#9679; "
        self._gui_status.content = (
            f'{warning}<div id="ann-busy" data-busy="{html.escape(busy)}" style="background:{tone};color:white;'
            f'padding:0.15em 0.4em;font-size:0.85em;font-weight:bold">{spin}{html.escape(busy)}</div>'
            f'<div id="ann-status" data-json="{html.escape(json.dumps(st))}" style="font-size:0.8em">'
            f'{html.escape(st["name"])} ({st["frame"] + 1}/{st["frames"]}) &middot; rev {st["revision"]} &middot; '
            f'mask {st["mask_points"]} pts &middot; {html.escape(self.message)}</div>')
        if palette:  # class counts change with labels only, not with the mask
            self._gui_palette.content = self.app.palette_html(self.frame)

    def _build_gui(self) -> None:
        gui, app = self.client.gui, self.app
        self._gui_status = gui.add_html("")
        with gui.add_folder("Scan"):
            self._gui_frame = gui.add_number("Index", 0, min=0, max=len(app.workspace) - 1, step=1)
            prev_b, next_b = gui.add_button_group("Go", ("Previous", "Next")), None
            self._gui_mode = gui.add_dropdown("Colour", colors.COLOR_MODES, initial_value="labels")
            view = gui.add_button_group("View", ("3D", "Range image"))
            self._gui_overlay = gui.add_checkbox("Labels over scalar colours", True)
            self._gui_legend = gui.add_html("")
            self._gui_height = gui.add_slider("Hide above z (m)", min=-5.0, max=HEIGHT_OFF, step=0.25,
                                              initial_value=HEIGHT_OFF)
        with gui.add_folder("Label"):
            names = [f"{k} {v}" for k, v in sorted(app.ontology.labels.items()) if k != 0]
            self._gui_class = gui.add_dropdown("Class", names, initial_value=names[0])
            self._gui_tool = gui.add_dropdown("Click tool (T)", TOOLS, initial_value=TOOLS[0])
            self._gui_radius = gui.add_slider("Brush radius (m)", min=0.1, max=5.0, step=0.1, initial_value=0.5)
            self._gui_negative = gui.add_checkbox("Negative clicks (X)", False)
            self._gui_protect = gui.add_checkbox("Protect labelled points", True)
            self._gui_box = gui.add_dropdown("Shift-drag box", ("assign", "erase", "add to mask"), initial_value="assign")
            actions = gui.add_button_group("Mask", ("Accept (Enter)", "Discard", "New instance"))
            history = gui.add_button_group("Edit", ("Undo (Z)", "Redo (Y)"))
            prelabel = gui.add_button("Pre-label scan")
            carry = gui.add_button("Propagate to next scan")
        with gui.add_folder("Data"):
            export = gui.add_button("Export labels (.zip)")
        with gui.add_folder("Classes & progress"):
            self._gui_palette = gui.add_html("")
        with gui.add_folder("Show classes", expand_by_default=False):
            shows = [(0, gui.add_checkbox("Show unlabelled", True))]
            shows += [(k, gui.add_checkbox(f"Show {k} {v}", True)) for k, v in sorted(app.ontology.labels.items()) if k != 0]
        with gui.add_folder("Help", expand_by_default=False):
            gui.add_markdown(
                "Click a point (3D) or a pixel (range image, **R**) to prompt SAM; **X** toggles "
                "negative clicks, **Backspace** takes the last click back. The mask preview is olive "
                "and blinks; unlabelled points are pale blue-grey. **Enter** accepts the mask as the "
                "class and instance; **1**-**9**, **0** pick a class (the key column of the class "
                "table); shift-drag a box to assign/erase. Click tools (**T**): the brush paints the "
                "class on the points within its radius of the clicked point, the eraser unlabels them; "
                "with either, **Ctrl**-drag paints (or erases) a stroke, one undoable edit per stroke; "
                "the polygon takes a vertex per click (keep the camera still) and **Enter** labels the "
                "points inside. Protect keeps labelled points. Every edit saves at once and **Z** "
                "undoes it. W A S D Q E and the arrow keys move the camera.\n\n"
                + "\n".join(f"- `{k}`: {d}" for k, d in HOTKEYS))
        del next_b

        self._gui_frame.on_update(lambda _: self._gui_frame.value != self.frame and self.load_frame(int(self._gui_frame.value)))
        prev_b.on_click(lambda e: self.load_frame(self.frame + (1 if e.target.value == "Next" else -1)))
        self._gui_mode.on_update(lambda _: self._set_mode(self._gui_mode.value))
        self._gui_overlay.on_update(lambda _: self.refresh_colors(image=False))
        self._gui_height.on_update(lambda _: self.set_max_height(float(self._gui_height.value)))
        for semantic, box in shows:
            box.on_update(lambda _e, k=semantic, b=box: self.set_class_shown(k, bool(b.value)))
        view.on_click(lambda e: self.view_3d() if e.target.value == "3D" else self.view_image())
        actions.on_click(lambda e: {"Accept (Enter)": self.accept, "Discard": self.discard,
                                    "New instance": self.new_instance}.get(e.target.value, lambda: None)())
        history.on_click(lambda e: self.undo() if e.target.value.startswith("Undo") else self.redo())
        export.on_click(lambda _: self.export())
        prelabel.on_click(lambda _: self.prelabel_scan())
        carry.on_click(lambda _: self.propagate_next())
        cmds = {
            "enter": self._enter, "escape": self._escape, "backspace": self.undo_click, "N": self.new_instance,
            "Z": self.undo, "T": lambda: setattr(self._gui_tool, "value", TOOLS[(TOOLS.index(self._gui_tool.value) + 1) % len(TOOLS)]),
            "Y": self.redo, "X": self._toggle_negative, "M": self.next_candidate, "P": self.next_proposal,
            "C": lambda: self._set_mode(colors.COLOR_MODES[(colors.COLOR_MODES.index(self.mode) + 1) % len(colors.COLOR_MODES)]),
            "R": lambda: self.view_image() if getattr(self, "view", "3d") == "3d" else self.view_3d(),
            "pagedown": lambda: self.load_frame(self.frame + 1), "pageup": lambda: self.load_frame(self.frame - 1),
        }
        for key, desc in HOTKEYS:
            cmd = gui.add_command(desc[0].upper() + desc[1:], hotkey=key)
            cmd.on_trigger(lambda _e, f=cmds[key]: f())
        for key, option in zip(CLASS_KEYS, names):
            cmd = gui.add_command(f"Class {option}", hotkey=key)
            cmd.on_trigger(lambda _e, o=option: self.choose_class(o))

    @_reported
    def choose_class(self, option: str) -> None:
        """Make ``option`` (a dropdown entry, "3 grass") the class the next accept assigns."""
        self._gui_class.value = option
        self.set_message(f"class {option}", palette=False)

    @_reported
    def export(self) -> None:
        self.client.send_file_download("labels.zip", self.app.workspace.export_zip(), save_immediately=True)

    def _toggle_negative(self) -> None:
        self._gui_negative.value = not self._gui_negative.value

    @_reported
    def _set_mode(self, mode: str) -> None:
        if mode not in colors.COLOR_MODES:  # only a hand-made message can send another
            raise AnnotatorError(f"unknown colour mode {mode!r}")
        self.mode = mode
        if self._gui_mode.value != mode:
            self._gui_mode.value = mode
        self._gui_legend.content = colors.legend_html(self.session.prepared, mode)
        self.refresh_colors(image=False)
        self.refresh_panel()

    @_reported
    def new_instance(self) -> None:
        self.instance = self.session.next_instance()
        self.set_message(f"new instance {self.instance}")

    @_reported
    def on_rect(self, event) -> None:
        cam = self.client.camera
        with self.lock:
            s = self.session
        mask = points_in_rect(s.scan.points, s.projection.projected, cam.position, cam.wxyz, cam.fov, cam.aspect,
                              event.screen_min, event.screen_max)
        if mask.any():
            self.assign_box(mask, s)
        else:
            self.set_message("no points in the box")


def class_counts(labels: npt.NDArray[np.uint32], valid: npt.NDArray[np.bool_]) -> dict[int, int]:
    ids, counts = np.unique(semantic_of(labels[valid]), return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts)}


def _at_least_two(rows: np.ndarray) -> np.ndarray:
    """A point cloud's array with at least two rows: one colour would switch viser to its
    uniform-colour shader (see ``ClientUI._small_cloud``), none draws nothing (the cloud is hidden)."""
    if len(rows) >= 2:
        return rows
    return np.repeat(rows, 2, axis=0) if len(rows) else np.zeros((2, 3), rows.dtype)
