"""Per-browser-tab state and controls: prompts, mask preview, colour mode, camera, GUI.

One ``ClientUI`` per connected tab. The scene objects (point cloud, range image, prompt
markers) are per client, and each tab holds its own prompt handle (``Session.prompt``), so each
previews and refines its own mask; accepted edits go to the shared ``Session``, which saves
them, and the workspace tells every tab on that scan to redraw.

Every event handler reports failures in the tab's status line (``_reported``) instead of
letting viser's thread swallow them.
"""

from __future__ import annotations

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
IMAGE_WIDTH_M = 100.0  # the range image stands in the scene, ahead of and above the scan
IMAGE_STRETCH = 4.0  # vertical exaggeration of the (very wide) range image
IMAGE_CENTER = np.array([80.0, 0.0, 40.0])
# image local x -> world -y, local y -> world +z, normal -> world -x (faces the origin)
IMAGE_ROT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# None of these is one of viser's camera keys (W A S D Q E and the arrows move the camera while
# held), so a hotkey never moves the view. The digits pick classes (CLASS_KEYS).
HOTKEYS = [("enter", "accept mask as current class/instance"), ("escape", "discard mask and prompts"),
           ("X", "toggle negative clicks"), ("M", "show the next candidate mask of the last click"),
           ("N", "new instance"), ("Z", "undo"), ("Y", "redo"),
           ("P", "show the next pre-label proposal to name as the mask"),
           ("C", "cycle colour mode"), ("R", "toggle 3D / range image view"),
           ("pagedown", "next scan"), ("pageup", "previous scan")]
CLASS_KEYS = ("1", "2", "3", "4", "5", "6", "7", "8", "9", "0")  # the first ten classes of the dropdown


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
        self.instance: Optional[int] = None  # None: a new instance id on every accept
        self.mask_seq = 0  # bumps whenever this tab's mask preview changes
        self.last_prompt_ms = 0.0  # Session.prompt (with its lock wait) of the last prompt
        self.last_server_ms = 0.0  # click event to the mask's points queued for sending
        self._t_event: Optional[float] = None
        self.message = ""
        # pre-label proposals to name with P: (point indices, class or None, instance or None)
        self.proposals: list[tuple[npt.NDArray[np.int64], Optional[int], Optional[int]]] = []
        self._prelabel_job: Optional[threading.Thread] = None
        self.lock = threading.RLock()
        self._image_wxyz = matrix_quat(IMAGE_ROT)
        self._cloud = None
        self._mask_cloud = None
        self._mask_idx = np.zeros(0, np.int64)
        self._image = None
        self._image_timer: Optional[threading.Timer] = None
        self._markers = None
        self._build_gui()
        self.load_frame(frame, camera=True)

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
        """(K, 3) uint8 colours of the current mode (no mask) of points ``idx`` (file order)."""
        if self.mode == "labels":
            return colors.label_colors(self.session.labels[idx], self.app.ontology)
        return colors.scalar_colors(self.session.prepared, self.mode)[idx]

    def point_colors(self) -> npt.NDArray[np.uint8]:
        """(N, 3) colours the browser was sent, in file order (no-returns, not shown: 0)."""
        out = np.zeros((len(self.session.scan), 3), np.uint8)
        out[self._shown] = self._cloud.colors
        if self._mask_idx.size:
            out[self._mask_idx] = self._mask_cloud.colors[: self._mask_idx.size]
        return out

    @_reported
    def load_frame(self, frame: int, *, camera: bool = False) -> None:
        with self.lock:
            if self.prompt is not None:
                self.prompt.close()  # the old frame may be evicted now
            self.frame = int(np.clip(frame, 0, len(self.app.workspace) - 1))
            self.mask = None
            self.proposals = []  # they were the old frame's
            self.message = ""
            s = self.session
            self.prompt = s.prompt()
            # Only returns are drawn (no-returns are ~40% of an OS1 scan); _shown maps the
            # drawn points back to file order for colours, clicks and boxes.
            self._shown = np.flatnonzero(s.scan.valid)
            self._cloud = self.client.scene.add_point_cloud(
                "/scan", points=s.scan.points[self._shown].astype(np.float32), colors=self.base_colors(self._shown),
                point_size=self.app.point_size, point_shape="square", point_shading="flat", precision="float32")
            self._draw_mask()  # after /scan: drawn later, so the mask wins the depth ties
            self._draw_markers()
            self._image_rgb = s.prepared.pseudo_rgb(s.preset)
            self._draw_image()
            if camera:
                self.view_3d()
            self._gui_frame.value = self.frame
            self.refresh_panel()
            self.client.flush()
            # this scan first (when not prepared yet), then the next one, once this one is drawn
            self.app.workspace.prefetch(self.frame)
            timer = threading.Timer(0.5, self.app.workspace.prefetch, args=(self.frame + 1,))
            timer.daemon = True
            timer.start()

    def _draw_image(self) -> None:
        img = colors.image_with_mask(self._image_rgb, self.session.projection, self.mask)
        h, w = img.shape[:2]
        if self._image is None:
            self._image = self.client.scene.add_image(
                "/range_image", img, IMAGE_WIDTH_M, IMAGE_WIDTH_M * h / w * IMAGE_STRETCH, format="png",
                position=tuple(IMAGE_CENTER), wxyz=tuple(self._image_wxyz), cast_shadow=False, receive_shadow=False)
            self._image.on_click(self._on_image_click)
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
                                                 point_shading="flat", precision="float32")

    def _draw_mask(self) -> None:
        """The mask preview: its points only, blended with the mode's colours, over the scan."""
        s = self.session
        idx = np.flatnonzero(self.mask & s.scan.valid) if self.mask is not None else np.zeros(0, np.int64)
        self._mask_idx = idx
        if self._mask_cloud is not None:
            self._mask_cloud.remove()
            self._mask_cloud = None
        if idx.size:
            rgb = colors.overlay_mask(self.base_colors(idx), np.ones(idx.size, bool))
            self._mask_cloud = self._small_cloud("/mask", s.scan.points[idx], rgb, self.app.point_size * 1.25, "square")

    def _draw_markers(self) -> None:
        if self._markers is not None:
            self._markers.remove()
            self._markers = None
        prompts = self.positive + self.negative
        if prompts:
            rgb = [(0, 200, 0)] * len(self.positive) + [(230, 0, 0)] * len(self.negative)
            self._markers = self._small_cloud("/prompts", self.session.scan.points[prompts], rgb, 0.2, "circle")

    def labels_changed(self) -> None:
        """The frame's labels changed (this tab's edit or another's): redraw colours and counts."""
        self.refresh_colors()
        self.refresh_panel()

    def close(self) -> None:
        """The tab went away: wait for its background pre-label job, release its prompt handle."""
        job = self._prelabel_job
        if job is not None and job.is_alive():
            job.join(timeout=120)  # SAM inside it must not be cut off at interpreter exit
        if self.prompt is not None:
            self.prompt.close()

    def refresh_colors(self, *, image: bool = True) -> None:
        with self.lock:
            self._cloud.colors = self.base_colors(self._shown)
            self._draw_mask()
            if image:
                self._draw_image()

    def view_3d(self) -> None:
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        pos, target = np.array([-22.0, 0.0, 18.0]), np.array([8.0, 0.0, 0.0])
        cam.position, cam.look_at = tuple(pos), tuple(target)
        self.view = "3d"

    def view_image(self) -> None:
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        dist = 0.8 * IMAGE_WIDTH_M / (np.tan(cam.fov / 2) * cam.aspect)  # image fills ~60% of the width
        side = np.array([0.0, -0.16 * IMAGE_WIDTH_M * 1.6, 0.0])  # keep it left of the control panel
        cam.position, cam.look_at = tuple(IMAGE_CENTER + side - np.array([dist, 0, 0])), tuple(IMAGE_CENTER + side)
        self.view = "image"

    # -- prompting -----------------------------------------------------------------------
    @_reported
    def on_click(self, origin, direction) -> None:
        self._t_event = time.perf_counter()
        with self.lock:
            s, prompt = self.session, self.prompt
        idx = nearest_to_ray(s.scan.points, s.projection.projected, origin, direction,
                             tolerance_rad=self.app.click_tolerance_rad)
        if idx is None:
            self.set_message("no point under the click")
            return
        self.add_prompt(idx, prompt=prompt)

    @_reported
    def _on_image_click(self, event) -> None:
        o, d = np.asarray(event.ray_origin, float), np.asarray(event.ray_direction, float)
        normal = IMAGE_ROT[:, 2]
        denom = d @ normal
        if abs(denom) < 1e-9:
            return
        hit = o + d * ((IMAGE_CENTER - o) @ normal / denom)
        local = IMAGE_ROT.T @ (hit - IMAGE_CENTER)
        h, w = self._image_rgb.shape[:2]
        col = int((local[0] / IMAGE_WIDTH_M + 0.5) * w)
        row = int((0.5 - local[1] / (IMAGE_WIDTH_M * h / w * IMAGE_STRETCH)) * h)
        self.add_pixel_prompt(row, col)

    @_reported
    def add_pixel_prompt(self, row: int, col: int) -> None:
        """A prompt on pixel (row, col) of the range image: its owner point, or the nearest owner in the row."""
        proj = self.session.projection
        h, w = proj.shape
        if not (0 <= row < h and 0 <= col < w):
            return
        owners = proj.owner[row]
        if owners[col] < 0:
            filled = np.flatnonzero(owners >= 0)
            if not filled.size or np.abs(filled - col).min() > 3:
                self.set_message("empty pixel")
                return
            col = int(filled[np.argmin(np.abs(filled - col))])
        self.add_prompt(int(owners[col]))

    @_reported
    def add_prompt(self, idx: int, *, negative: Optional[bool] = None, prompt=None) -> None:
        """A click on point ``idx``: the tab's prompt handle segments, the preview shows the mask.

        ``prompt``: the handle the click was aimed at; when the tab has moved to another scan
        since, the click is dropped (its point index belongs to the other scan).
        """
        negative = self._gui_negative.value if negative is None else negative
        t0 = time.perf_counter()
        t_event, self._t_event = (self._t_event or t0), None
        with self.lock:
            if prompt is not None and prompt is not self.prompt:
                return
            try:
                self.mask = self.prompt.click(int(idx), positive=not negative)
            except ImportError as exc:
                raise AnnotatorError(f"SAM is not available ({exc}); use the box tools") from None
            self.last_prompt_ms = (time.perf_counter() - t0) * 1000
            self.mask_seq += 1
            self._draw_mask()  # the mask's points first: what the user waits for
            self._draw_markers()
            self.last_server_ms = (time.perf_counter() - t_event) * 1000  # click event -> mask queued
            self.set_message(self._mask_message(), palette=False)
            self.client.flush()  # send the mask now, in its own message window
            self._draw_image_soon()  # the range image (PNG) a moment later, in a later window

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
            self._prelabel_job = threading.Thread(target=self._prelabel, args=(session,), name="prelabel",
                                                  daemon=True)
            self.set_message("pre-labelling the scan ...", palette=False)
        self._prelabel_job.start()
        if wait:
            self._prelabel_job.join()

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
            self._prelabel_job = threading.Thread(target=self._offer_carried_objects, args=(target, carried),
                                                  name="carried-objects", daemon=True)
        self._prelabel_job.start()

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
                "prepared": prep.stage == "ready", "stage": prep.stage, "encoded": prep.encoded,
                "windows": prep.windows, "preparation_error": prep.error,
                "unsaved": s.dirty, "save_error": s.save_error or "",
                "message": self.message}

    def refresh_panel(self, *, palette: bool = True) -> None:
        st = self.status()
        warning = ""
        if st["save_error"]:  # stays until a save succeeds, whatever the status line says meanwhile
            warning = (f'<div id="ann-unsaved" style="background:#c62828;color:white;padding:0.3em;font-weight:bold">'
                       f'NOT SAVED: {html.escape(st["save_error"])}. Edits are kept and saving is retried; '
                       f'do not close the server until this goes away.</div>')
        self._gui_status.content = (
            f'{warning}<div id="ann-status" data-json="{html.escape(json.dumps(st))}" style="font-size:0.8em">'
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
        with gui.add_folder("Label"):
            names = [f"{k} {v}" for k, v in sorted(app.ontology.labels.items()) if k != 0]
            self._gui_class = gui.add_dropdown("Class", names, initial_value=names[0])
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
        with gui.add_folder("Help", expand_by_default=False):
            gui.add_markdown(
                "Click a point (3D) or a pixel (range image, **R**) to prompt SAM; **X** toggles "
                "negative clicks. **Enter** accepts the mask as the class and instance; **1**-**9**, "
                "**0** pick a class (the key column of the class table); shift-drag a box to "
                "assign/erase. Protect keeps labelled points. Every edit saves at once. W A S D Q E "
                "and the arrow keys move the camera.\n\n"
                + "\n".join(f"- `{k}`: {d}" for k, d in HOTKEYS))
        del next_b

        self._gui_frame.on_update(lambda _: self._gui_frame.value != self.frame and self.load_frame(int(self._gui_frame.value)))
        prev_b.on_click(lambda e: self.load_frame(self.frame + (1 if e.target.value == "Next" else -1)))
        self._gui_mode.on_update(lambda _: self._set_mode(self._gui_mode.value))
        view.on_click(lambda e: self.view_3d() if e.target.value == "3D" else self.view_image())
        actions.on_click(lambda e: {"Accept (Enter)": self.accept, "Discard": self.discard,
                                    "New instance": self.new_instance}.get(e.target.value, lambda: None)())
        history.on_click(lambda e: self.undo() if e.target.value.startswith("Undo") else self.redo())
        export.on_click(lambda _: self.export())
        prelabel.on_click(lambda _: self.prelabel_scan())
        carry.on_click(lambda _: self.propagate_next())
        cmds = {
            "enter": self.accept, "escape": self.discard, "N": self.new_instance, "Z": self.undo,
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
