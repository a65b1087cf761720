"""What a click in the scene does, per tool: SAM prompts, brush and stroke, polygon, box.

``TabTools.on_click`` sends a click to the chosen tool (``TOOLS``): a SAM click prompts the
tab's prompt handle and previews its mask; the brush and eraser label or unlabel the points
within a radius (a ctrl-drag paints a stroke, one undoable edit); the polygon collects
vertices and labels the points inside; a shift-drag box assigns, erases or adds to the mask.
Edits go to the frame's ``Session`` outside the tab's lock: it tells every tab, and each
redraw takes its own tab's lock.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import threading
import time
from typing import Optional

import numpy as np
import numpy.typing as npt

from ..core.errors import AnnotatorError
from ..core.geometry import points_in_polygon
from . import _colors as colors
from ._base import TabState, edit_report, reported
from ._keys import CANDIDATE_KEYS
from ._picking import nearest_to_ray, points_in_rect, project_to_screen

TOOLS = ("SAM click", "brush", "eraser", "polygon", "SAM box")
STROKE_CATCHER_M = 500.0  # radius of the invisible sphere that takes ctrl-drags: beyond any scan and the range image
STROKE_RAYS = 48  # at most this many rays between two drag events (the page sends one per 50 ms at most)


class TabTools(TabState):
    """The click tools of one tab."""

    def _init_tools(self) -> None:
        """No stroke under way yet; one worker thread takes this tab's ctrl-drag events in order."""
        self._polygon_world: list = []  # in 3D: where each vertex's marker stands (the point hit, or 15 m out)
        self._stroke = None  # a ctrl-drag in progress: (session, (N,) points under it, points hit)
        self._stroke_ray = None  # the pointer ray of the stroke's last event (the path since is painted too)
        self._stroke_cloud = None
        self._stroke_worker = concurrent.futures.ThreadPoolExecutor(
            1, thread_name_prefix=f"tab-{self.client.client_id}-stroke")
        self.last_stroke: list[int] = []  # the points the last finished stroke hit, in order

    def click_key(self) -> Optional[str]:
        """How a scene click queues (``_events``): a SAM click replaces one still waiting; a brush dab
        or a polygon vertex never does (each one counts)."""
        return "sam click" if self._gui_tool.value == "SAM click" else None

    @reported
    def on_click(self, origin, direction, screen_pos: Optional[tuple[float, float]] = None) -> None:
        """A click in the scene: on a point in 3D, on a pixel in the range image view; the tool decides."""
        self._t_event = time.perf_counter()
        with self.lock:
            prompt, tool = self.prompt, self._gui_tool.value
        if tool == "SAM box":
            return self.add_box_corner(origin, direction)
        if tool == "polygon":
            if self.view == "image":
                at = self.image_point_of_ray(origin, direction)  # its edges snap to the image's
                if at is None:
                    self.set_message("the click is outside the range image", palette=False)
                    return
                return self.add_polygon_vertex(at)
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

    # -- SAM click: prompts and the mask preview ----------------------------------------
    @reported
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
            # busy first: a status drawn between the two shows the marker with what it waits for
            self.busy = "segmenting the click (the scan's SAM windows are still encoding)" if waiting else "segmenting the click"
            self.pending = (int(idx), not negative)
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
                with waits, self.app.workspace.prompt_slot():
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
            self.set_message(self._mask_message() + self.class_for_mask(), palette=False)
            self.client.flush()  # send the mask now, in its own message window
            self._draw_image_soon()  # the range image (PNG) a moment later, in a later window
            self._previews_soon()  # and the candidates side by side

    @reported
    def add_box_corner(self, origin, direction) -> None:
        """A SAM box click on the range image: the first sets a corner, the second the opposite one
        and the box goes to the tab's prompt (SAM's masks inside it; clicks refine them after)."""
        if self.view != "image":
            self.set_message("the SAM box is drawn on the range image: press R for it", palette=False)
            return
        at = self.image_point_of_ray(origin, direction)
        if at is None:
            self.set_message("the click is outside the range image", palette=False)
            return
        h, w = self.session.projection.shape
        pixel = (min(max(int(at[0]), 0), h - 1), min(max(int(at[1]), 0), w - 1))
        with self.lock:
            if self.box_corner is None:
                self.box_corner = pixel
                self._draw_image()
                self.set_message("SAM box: click its opposite corner (Escape drops it)", palette=False)
                return
            corner, self.box_corner = self.box_corner, None
            self.busy = "segmenting the box"
            try:
                with self.app.workspace.prompt_slot():
                    self.mask = self.prompt.set_box(corner, pixel)
            finally:
                self.busy = ""
            self.mask_seq += 1
            self._draw_mask()
            self._draw_markers()
            self.set_message(self._mask_message() + self.class_for_mask(), palette=False)
            self._draw_image_soon()
            self._previews_soon()

    @reported
    def undo_click(self) -> None:
        """Take the last click back: the mask of the clicks before it is shown again (not discarded)."""
        with self.lock:
            if self.prompt is None or not self.prompt.clicks:
                self.set_message("no click to take back", palette=False)
                return
            with self.app.workspace.prompt_slot():
                self.mask = self.prompt.undo_click()
            self.mask_seq += 1
            self._draw_mask()
            self._draw_markers()
            self.show_previews()
            self.set_message(f"took back the last click; {len(self.prompt.clicks)} left" + self.class_for_mask(),
                             palette=False)
            self._draw_image_soon()

    def _mask_message(self) -> str:
        p = self.prompt
        candidates, shown = (list(p.candidates), p.shown) if p is not None else ([], 0)  # one look (as previews)
        if len(candidates) > 1 and shown < len(candidates):  # the point count is in the status line already
            keys = " ".join(CANDIDATE_KEYS[: len(candidates)])
            return f"candidate {shown + 1}/{len(candidates)}: {candidates[shown].label} ({keys}: pick, M: next)"
        return "mask ready"

    def _previews_soon(self, delay_s: float = 0.15) -> None:
        """The candidate previews after ``delay_s``, off the click's path (the mask goes first)."""
        prompt = self.prompt

        def show() -> None:
            with self.lock:
                if self.prompt is prompt and not self._closed.is_set():
                    self.show_previews()

        timer = threading.Timer(delay_s, show)
        timer.daemon = True
        timer.start()

    @reported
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
            self.show_previews()
            self.set_message(self._mask_message() + self.class_for_mask(), palette=False)
            self._draw_image_soon()

    # -- brush, eraser and strokes ------------------------------------------------------
    def brush_mask(self, idx: int) -> npt.NDArray[np.bool_]:
        """(N,) the shown points within the brush radius (metres, in 3D) of point ``idx``."""
        s = self.session
        d = s.scan.points - s.scan.points[int(idx)]
        radius = float(self._gui_radius.value)
        return self._shown_set & (np.einsum("ij,ij->i", d, d) <= radius * radius)

    @reported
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
            edit = s.erase(mask, author=self.author)
            self.set_message(edit_report(what.replace("brush", "eraser"), "", int(mask.sum()), edit.size, 0, erase=True)
                             + f" ({radius:g} m{note})")
            return
        self._assign_chosen(s, mask, what, f" ({radius:g} m{note})")

    @reported
    def on_stroke(self, phase: str, origin, target) -> None:
        """A ctrl-drag in the scene with the brush or eraser tool (``phase`` "start", "update" or
        "end"; the pointer's ray runs from ``origin``, the camera, through ``target``): the tool along
        the pointer's path; the points it passes are shown as it goes and change on release, as one
        undoable edit."""
        if self._gui_tool.value not in ("brush", "eraser") and self._stroke is None:
            return  # the tool changed as the drag began (the catcher is hidden now)
        if phase == "start":
            self._stroke_refused = self._gui_tool.value == "brush" and self.need_class("the stroke") is None
        if getattr(self, "_stroke_refused", False):  # no class to paint: this drag paints nothing
            return
        with self.lock:
            s = self.session
            if phase == "start" or self._stroke is None or self._stroke[0] is not s:
                self._stroke = (s, np.zeros(len(s.scan), bool), [])  # the session, its points, the hits
            _, mask, hits = self._stroke
            ray = np.subtract(target, origin)
            last = self._stroke_ray if phase != "start" else None
            for idx in self.points_along(origin, last, ray):  # the path between two events too: none is skipped
                if not hits or hits[-1] != idx:
                    hits.append(int(idx))
                    mask |= self.brush_mask(idx)
            self._stroke_ray = ray
            erase = self._gui_tool.value == "eraser"
            if phase != "end":
                self._draw_stroke(mask, erase)
                self.message = f"stroke: {int(mask.sum())} points under the brush"
                self.refresh_panel(palette=False)
                return
            self._stroke = None
            self._stroke_ray = None
            self.last_stroke = list(hits)
            self._draw_stroke(None, erase)
        if mask.any():
            self._apply_brush(s, mask, "brush stroke", erase, f", {len(hits)} dabs")
        else:
            self.set_message("the stroke passed no point", palette=False)

    def points_along(self, origin, previous: Optional[np.ndarray], ray: np.ndarray) -> list[int]:
        """The shown points the pointer passed from ray ``previous`` to ``ray`` (from the camera at
        ``origin``), in order: rays between the two, close enough that the brush dabs overlap
        (a third of its radius apart at the hit's distance), at most ``STROKE_RAYS``."""
        rays = [np.asarray(ray, float)]
        if previous is not None:
            a, b = np.asarray(previous, float), np.asarray(ray, float)
            a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
            angle = float(np.arccos(np.clip(a @ b, -1.0, 1.0)))
            if self.view == "image":  # on the image plane, about a column and a half apart
                dist = float(np.linalg.norm(self.pixel_world(0, 0) - np.asarray(origin)))
                spacing = 1.5 * self.image_size_m()[0] / self._image_rgb.shape[1]
            else:
                hit = self.point_of_ray(origin, b, quiet=True)
                dist = float(np.linalg.norm(self.session.scan.points[hit] - np.asarray(origin))) if hit is not None else 20.0
                spacing = float(self._gui_radius.value) / 3
            steps = int(np.clip(np.ceil(angle * dist / spacing), 1, STROKE_RAYS))
            rays = [a * (1 - t) + b * t for t in np.linspace(0, 1, steps + 1)[1:]]
        out = []
        for r in rays:
            idx = self.point_of_ray(origin, r, quiet=True)
            if idx is not None and (not out or out[-1] != idx):
                out.append(int(idx))
        return out

    def _add_stroke_catcher(self) -> None:
        """An invisible sphere round the scene that takes ctrl-drags (viser's point clouds take no
        drags): each drag event goes to ``on_stroke`` in order, on one worker thread of this tab.
        It is there with the brush and eraser tools only (``_sync_stroke_catcher``)."""
        catcher = self.client.scene.add_icosphere("/stroke_catcher", radius=STROKE_CATCHER_M, color=(0, 0, 0),
                                                  opacity=0.0, side="double", cast_shadow=False, receive_shadow=False,
                                                  visible=False)
        self._catcher = catcher
        self._gui_tool.on_update(lambda _e: self._tool_changed())
        self._sync_stroke_catcher()

        @catcher.on_drag("left", modifier="cmd/ctrl")
        async def _drag(event) -> None:  # async: viser awaits it on its loop, so the phases stay in order
            origin = tuple(self.client.camera.position)
            with contextlib.suppress(RuntimeError):  # the tab closed: its worker takes no more events
                self._stroke_worker.submit(self.on_stroke, event.phase, origin, tuple(event.end_position))

    def _tool_changed(self) -> None:
        self._sync_stroke_catcher()
        if not self._closed.is_set():
            self.refresh_panel(palette=False)  # the status names the tool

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
        semantic = 0 if erase else (self.chosen_class() or 0)
        rgb = colors.label_colors(np.full(idx.size, semantic, np.uint32), self.app.ontology)
        self._stroke_cloud = self._small_cloud("/stroke", self.session.scan.points[idx], rgb, self.app.point_size * 1.5,
                                               "square")

    def _assign_chosen(self, s, mask: npt.NDArray[np.bool_], what: str, note: str = "") -> None:
        """Label ``mask`` (N,) of session ``s`` as the chosen class and instance: one undoable edit,
        "``what`` CLASS", and say what changed; outside the tab's lock (the session tells every tab,
        each redraw takes its lock). Without a chosen class, ask for one and change nothing."""
        semantic = self.need_class(f"the {what}")
        if semantic is None:
            return
        instance = 0 if self.app.ontology.is_stuff(semantic) else self.instance
        name = self.app.ontology.labels.get(semantic, semantic)
        protect = bool(self._gui_protect.value)
        kept = protected_count(s, mask, semantic, protect)
        edit = s.assign(mask, semantic, instance, protect=protect, description=f"{what} {name}", author=self.author)
        self.class_by_hand = False  # an accept: the next mask may take the suggestions' class
        self.set_message(edit_report(what, name, int(mask.sum()), edit.size, kept) + note)

    # -- polygon ------------------------------------------------------------------------
    @reported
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

    @reported
    def close_polygon(self) -> None:
        """Label the drawn points inside the polygon with the current class (one undoable edit)."""
        with self.lock:
            if len(self.polygon) < 3:
                self.set_message("a polygon needs 3 vertices or more", palette=False)
                return
            if self.need_class("the polygon") is None:
                return  # the vertices stay: pick a class, then Enter again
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

    def enter(self) -> None:
        (self.close_polygon if self._gui_tool.value == "polygon" and self.polygon else self.accept)()

    def escape(self) -> None:
        if self.box_corner is not None:
            with self.lock:
                self.box_corner = None
                self._draw_image_soon()
            self.set_message("box corner dropped", palette=False)
        elif self.polygon:
            with self.lock:
                self.polygon = []
                self._draw_markers()
                self._draw_image_soon()
            self.set_message("polygon dropped", palette=False)
        else:
            self.discard()

    # -- box ----------------------------------------------------------------------------
    @reported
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
        if action == "erase":
            edit = s.erase(mask, author=self.author)
            self.set_message(edit_report("box erase", "", int(mask.sum()), edit.size, 0, erase=True))
        else:
            self._assign_chosen(s, mask, "box")


def protected_count(session, mask: npt.NDArray[np.bool_], semantic: int, protect: bool) -> int:
    """How many of the ``mask`` (N,) points "Protect labelled points" keeps from becoming ``semantic``."""
    if not protect:
        return 0
    from ..core.labels import semantic_of

    sem = semantic_of(session.labels[mask])
    return int(((sem != 0) & (sem != semantic)).sum())
