"""Per-browser-tab state and controls: prompts, mask preview, colour mode, camera, GUI.

One ``ClientUI`` per connected tab. The scene objects (point cloud, range image, prompt
markers) are per client, and each tab holds its own prompt handle (``Session.prompt``), so each
previews and refines its own mask; accepted edits go to the shared ``Session``, which saves
them, and the workspace tells every tab on that scan to redraw.

``ClientUI`` is the tab: it loads frames, accepts, undoes and redoes, and asks the core for
pre-labels and propagation; the scene, the click tools, the panel and the choices offered (a
click's candidates side by side, the suggestions) are its parts (``_view``, ``_tools``,
``_panel``, ``_choices``; ``_base`` says which state each one uses).

Every event handler reports failures in the tab's status line (``reported``) instead of
letting viser's thread swallow them.
"""

from __future__ import annotations

import contextlib
import threading
import time
import traceback
from typing import TYPE_CHECKING, Optional

import numpy as np
import numpy.typing as npt

from ..core.errors import AnnotatorError
from ..core.labels import semantic_of
from . import _colors as colors
from ._base import AppHost, edit_report, reported
from ._choices import TabChoices
from ._events import LIMIT as EVENTS_LIMIT, TabEvents
from ._panel import TabPanel
from ._tools import TabTools, protected_count
from ._view import HEIGHT_OFF, TabView

if TYPE_CHECKING:
    import viser

BLINK_S = (0.6, 0.3)  # the mask preview is shown, then hidden (the labels under it show), in turn


class ClientUI(TabView, TabTools, TabPanel, TabChoices):
    """State and controls of one browser tab."""

    def __init__(self, app: AppHost, client: "viser.ClientHandle", frame: int = 0) -> None:
        self.app, self.client = app, client
        self.author = f"tab-{client.client_id}"  # who made an edit, for per-tab undo
        self.frame = frame
        self.prompt = None  # this tab's prompt handle on the current frame's session
        self.mask: Optional[npt.NDArray[np.bool_]] = None  # the preview: the prompt's mask, plus box additions
        self.mode = "labels"
        self.view = "3d"
        self.instance: Optional[int] = None  # None: a new instance id on every accept
        self.class_by_hand = False  # a class chosen since the last accept (``_choices.class_for_mask``)
        self._class_for_mask: Optional[int] = None  # the class the tool chose for the mask shown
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
        self.box_corner: Optional[tuple[int, int]] = None  # SAM box tool: its first corner, (row, col)
        self.preview_points: list[int] = []  # point count of each candidate previewed (H J K L)
        self.suggested = None  # the suggestions drawn (``_choices``), None when hidden
        self.strays_shown = None  # (session, Strays, the mask showing them) while U's preview is the mask (``_choices``)
        self.hidden_classes: set[int] = set()
        self.max_height: Optional[float] = None  # the height filter: points above it are hidden
        self._prelabel_job: Optional[threading.Thread] = None
        self.lock = threading.RLock()
        # refresh_panel runs on event threads and the ticker; it reads and writes under this (short)
        # lock, so the status last written is never an older one (self.lock is held through SAM runs)
        self._panel_lock = threading.Lock()
        self._init_view()
        self._init_tools()
        self._closed = threading.Event()
        self.events = TabEvents(dropped=lambda n: self.set_message(
            f"busy: {n} event(s) dropped, more than {EVENTS_LIMIT} were waiting", palette=False), gone=self.gone)
        self._build_gui()
        self._add_stroke_catcher()
        client.camera.on_update(lambda _camera: self.focus_view())
        self.load_frame(frame, camera=True)
        self._ticker = threading.Thread(target=self._tick, name=f"tab-{client.client_id}-ticker", daemon=True)
        self._ticker.start()

    # -- frames -------------------------------------------------------------------------
    @reported
    def load_frame(self, frame: int, *, camera: bool = False) -> None:
        """Show frame ``frame``. One that fails to open (a label file of the wrong length, a corrupt
        scan) is a message: the tab stays on the frame it shows, and stays usable."""
        ws = self.app.workspace
        target = int(np.clip(frame, 0, len(ws) - 1))
        try:
            s = ws.session(target)  # first: the tab moves only onto a frame that opens
        except AnnotatorError as exc:
            if self.prompt is None:  # the tab's first frame: nothing to stay on but a frame open already
                fallback = next((i for i in reversed(ws.open_sessions()) if i != target), None)
                if fallback is None:
                    raise
                self.frame = fallback
                self.load_frame(fallback, camera=camera)
            if self._gui_frame.value != self.frame:
                self._gui_frame.value = self.frame
            self.set_message(f"error: frame {ws.name(target)} cannot be opened ({exc}); staying on {ws.name(self.frame)}")
            return
        with self.lock:
            if self.prompt is not None:
                self.prompt.close()  # the old frame may be evicted now
            self.frame = target
            self.mask = None
            self.proposals = []  # they were the old frame's
            self.polygon, self.box_corner = [], None
            self.suggested = None  # the old frame's too
            self.message = self.app.workspace.imported.get(self.frame, "")  # "" clears the last scan's message
            self.prompt = s.prompt()
            self.max_height = None if self._gui_height.value >= HEIGHT_OFF else float(self._gui_height.value)
            self._add_cloud()
            self._draw_mask()  # after /scan: drawn later, so the mask wins the depth ties
            self._draw_markers()
            self._image_rgb = s.prepared.pseudo_rgb(s.preset)
            self._display_rgb = colors.display_image(s.prepared, s.preset)
            self._draw_image()
            self.clear_previews()
            if camera:
                self.view_3d(home=True)
            self.focus_view()  # before prefetch: the window in view encodes first
            self._gui_frame.value = self.frame
            self._gui_legend.content = colors.legend_html(s.prepared, self.mode)
            self.redraw_suggestions()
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
            self.make_suggestions_for_masks()  # (other frames' labels may give this one suggestions already)
            ws.prefetch(frame + 1)

    def labels_changed(self) -> None:
        """The frame's labels changed (this tab's edit or another's): redraw colours and counts."""
        if self.hidden_classes:  # a point may have moved into or out of a hidden class
            with self.lock:
                self._add_cloud()
        self.refresh_colors()
        self.redraw_suggestions()  # a new round starts in the background; the ones shown lose the points labelled
        self.make_suggestions_for_masks()
        self.refresh_panel()

    @reported
    def next_scan(self) -> None:
        if self.frame >= len(self.app.workspace) - 1:
            self.set_message(f"this is the last scan ({len(self.app.workspace)}/{len(self.app.workspace)}): "
                             "PageUp goes back", palette=False)
            return
        self.load_frame(self.frame + 1)

    @reported
    def previous_scan(self) -> None:
        if self.frame <= 0:
            self.set_message(f"this is the first scan (1/{len(self.app.workspace)}): PageDown goes on", palette=False)
            return
        self.load_frame(self.frame - 1)

    # -- edits --------------------------------------------------------------------------
    @reported
    def accept_as_key(self, key: str) -> None:
        """Shift + a number key: the class on ``key`` chosen and the mask (polygon tool: the polygon)
        accepted as it, one keystroke for what the number key and Enter do. With nothing to accept
        only the class is chosen; the strays U shows keep the classes round them and stay shown."""
        if self.showing_strays():
            self.set_message("the strays shown take the class round them: U or Enter accepts them, Esc drops them",
                             palette=False)
            return
        if self.app.class_keys.keys().get(key) is None:
            self.class_key(key)  # says there is none
            return
        with self.lock:
            pending = (self._gui_tool.value == "polygon" and bool(self.polygon)) or \
                (self.mask is not None and bool(self.mask.any()))  # what Enter would accept
        self.class_key(key)
        if pending:
            self.enter()

    @reported
    def accept(self) -> None:
        """Label the mask as the chosen class; a thing's mask holding objects apart in 3D gets an
        instance each (``Session.assign_instances``), unless an instance was chosen (N, a carried object).
        The strays U shows are accepted as the classes round them instead."""
        if self.showing_strays():
            self.accept_strays()
            return
        with self.lock:
            if self.mask is None or not self.mask.any():
                self.set_message("nothing to accept: click an object first")
                return
            semantic = self.need_class("the mask")
            if semantic is None:
                return
            stuff = self.app.ontology.is_stuff(semantic)
            name = self.app.ontology.labels.get(semantic, semantic)
            mask, s = self.mask, self.session  # the frame the mask belongs to, even if the tab moves on
            if self.hidden_classes or self.max_height is not None:
                mask = mask & self._shown_set  # what the preview shows: hidden points keep their labels
            instance = 0 if stuff else self.instance
            protect = bool(self._gui_protect.value)
            kept = protected_count(s, mask, semantic, protect)
            self.prompt.clear()
            self.class_by_hand = False  # the next mask may take the suggestions' class
            self.mask = None
            self.mask_seq += 1
            self.clear_previews()
            self._draw_markers()
        # outside the tab's lock: the session tells every tab, and each redraw takes its tab's lock
        if instance is None:
            edit = s.assign_instances(mask, semantic, protect=protect, description=f"accept {name}", author=self.author)
        else:
            edit = s.assign(mask, semantic, instance, protect=protect, description=f"accept {name}", author=self.author)
        instances = len(np.unique(edit.after >> 16)) if edit.size and not stuff else 0
        self.set_message(edit_report("accept", name, int(mask.sum()), edit.size, kept, instances=instances))
        if not edit.size:  # no listener was told: the preview goes here
            with self.lock:
                self._draw_mask()
                self._draw_image_soon()

    @reported
    def undo(self) -> None:
        """Undo this tab's newest edit (or one of a tab that left): other tabs' edits stay."""
        edit = self.session.undo(others=self.app.authors_except(self))
        self.set_message("nothing to undo" if edit is None else f"undid {edit.description}")

    @reported
    def redo(self) -> None:
        edit = self.session.redo(others=self.app.authors_except(self))
        self.set_message("nothing to redo" if edit is None else f"redid {edit.description}")

    @reported
    def discard(self) -> None:
        with self.lock:
            self.prompt.clear()
            self.mask = None
            self.mask_seq += 1
            self.clear_previews()
            self._draw_markers()
            self._draw_mask()
            self._draw_image()
            self.set_message("discarded", palette=False)

    @reported
    def new_instance(self) -> None:
        self.instance = self.session.next_instance()
        self.set_message(f"new instance {self.instance}")

    # -- pre-labels, propagation and proposals ------------------------------------------
    @reported
    def prelabel_scan(self, *, wait: bool = False) -> None:
        """Pre-label the scan in the background (``Workspace.prelabel``): one undoable edit into
        unlabelled points; proposals of unknown class wait for **P**. ``wait``: block (tests)."""
        with self.lock:
            if self._prelabel_job is not None and self._prelabel_job.is_alive():
                self.set_message("pre-labelling is under way", palette=False)
                return
            job = threading.Thread(target=self._prelabel, args=(self.frame,), name="prelabel", daemon=True)
            self.set_message("pre-labelling the scan ...", palette=False)
            job.start()  # under the lock: nobody sees a job that is not yet started
            self._prelabel_job = job
        if wait:
            job.join()

    @reported
    def _prelabel(self, frame: int) -> None:
        done = self.app.workspace.prelabel(frame, author=self.author)
        with self.lock:
            if frame == self.frame:
                self.proposals = [(idx, None, None) for idx in done.to_name]
        hint = f"; {len(done.to_name)} proposals to name: press P" if done.to_name else ""
        self.set_message(f"pre-labelled {done.edit.size} points ({done.source}){hint}")

    @reported
    def propagate_next(self) -> None:
        """Carry this scan's labels to the next one (``Workspace.propagate_next``; poses needed) as a
        pre-label edit there, and go to it; SAM then finds the carried objects there in the background."""
        ws = self.app.workspace
        here = self.frame
        done = ws.propagate_next(here, author=self.author)
        self.load_frame(here + 1)
        self.set_message(f"propagated {done.edit.size} points from {ws.name(here)} (unlabelled points only); Z undoes; "
                         "prompting SAM with the carried objects ...")
        with self.lock:  # one background job per tab, as Pre-label scan
            job = threading.Thread(target=self._offer_carried_objects, args=(here + 1, done.carried),
                                   name="carried-objects", daemon=True)
            job.start()
            self._prelabel_job = job

    @reported
    def _offer_carried_objects(self, frame: int, carried: npt.NDArray[np.uint32]) -> None:
        """The carried objects SAM found again (``Workspace.carried_objects``) wait for P, each with its class and instance."""
        offers = self.app.workspace.carried_objects(frame, carried)
        with self.lock:
            if frame == self.frame:
                self.proposals = offers
        self.set_message(f"{len(offers)} carried objects to confirm: P shows each with its class and instance, Enter accepts")

    @reported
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
                self.choose_class(semantic)
                self.instance = instance
            self._draw_markers()
            self._draw_mask()
            self._draw_image_soon()
            what = "choose its class (number key, / or the list) and press Enter" if semantic is None else \
                f"{self.app.ontology.labels.get(semantic, semantic)} instance {instance}: press Enter"
            self.set_message(f"proposal: {idx.size} points, {len(self.proposals)} more; {what}", palette=False)

    @reported
    def resolve_conflict(self, *, keep_mine: bool) -> None:
        """The label file changed on disk behind the server: reload it (undoable) or write these labels over it."""
        self.set_message(self.session.resolve_conflict(keep_mine=keep_mine, author=self.author))

    # -- the tab's life: the ticker, closing --------------------------------------------
    def _tick(self) -> None:
        """Blink the mask preview, and keep the busy indicator current while the scan prepares."""
        shown, last, failed = True, None, ""
        while not self._closed.wait(BLINK_S[0] if shown else BLINK_S[1]):
            cloud = self._mask_cloud
            shown = not shown if cloud is not None and self.app.blink else True
            try:
                if cloud is not None:
                    with contextlib.suppress(RuntimeError):  # replaced by a newer preview meanwhile, or the tab left
                        cloud.visible = shown and self.view == "3d"
                prep = self.app.workspace.preparation(self.frame)
                now = (self.frame, prep.stage, prep.encoded, self.busy)
                if now != last:
                    last = now
                    self.refresh_panel(palette=False)
            except Exception as exc:
                if self.gone():
                    break  # the tab is closing; its handles may be gone
                if repr(exc) != failed:  # a bug: in the server log once, and the ticker goes on
                    failed = repr(exc)
                    traceback.print_exc()

    def close(self) -> None:
        """The tab went away: wait for its background pre-label job, release its prompt handle."""
        self._closed.set()
        self.events.close()
        self._stroke_worker.shutdown(wait=False)
        job = self._prelabel_job
        if job is not None and job.is_alive():
            job.join(timeout=120)  # SAM inside it must not be cut off at interpreter exit
        if self.prompt is not None:
            self.prompt.close()
        # the arrays go at once, whenever the collector frees the tab itself (it and its handles form cycles);
        # under the lock, so work that checked the tab was open (a preview timer) ends on whole arrays
        with self.lock:
            self.mask = self._shown = self._shown_set = self._labelled = self._mask_idx = None
            self.proposals = []
            self.suggested = None
