"""What every part of a browser tab shares: the app it belongs to, its state, failure reporting.

One ``ClientUI`` (``_client``) per connected tab. Its methods are grouped by concern, one
module each, all over the one state declared in ``TabState``:

- ``_client.ClientUI``: the tab itself: frame loading and navigation, accept / undo / redo,
  pre-labels, propagation and proposals (core calls), the ticker, closing;
- ``_view.TabView``: the scene: point clouds and their colours, the mask preview, click
  markers, the range image, the 3D / image views, pointer rays to points and pixels;
- ``_tools.TabTools``: what a click in the scene does per tool: SAM prompts, brush and
  stroke, polygon, box;
- ``_panel.TabPanel``: the GUI panel: widgets and hotkeys, the status line, the class choice.

The parts call one another through ``self`` (a tool redraws the mask with the view's
``_draw_mask`` and reports with the panel's ``set_message``). The app side a tab sees is
``AppHost``: a tab never imports the server (``_server``), which makes the tabs.
"""

from __future__ import annotations

import functools
import threading
import traceback
from typing import TYPE_CHECKING, Callable, Optional, Protocol

import numpy as np
import numpy.typing as npt

from ..core.errors import AnnotatorError

if TYPE_CHECKING:
    import viser

    from ..core.ontology import Ontology
    from ..session import Prompt, Session
    from ..workspace import Workspace
    from ._events import TabEvents
    from ._keys import ClassKeys
    from ._suggested import Suggested


class AppHost(Protocol):
    """What a tab needs of the app that serves it (``AnnotationApp``)."""

    workspace: "Workspace"
    ontology: "Ontology"
    point_size: float  # metres
    click_tolerance_rad: float
    blink: bool

    def authors_except(self, ui: "TabState") -> frozenset[str]:
        """The authors of the other connected tabs (their edits are not this tab's to undo)."""

    def palette_html(self, frame: int) -> str:
        """The class table with counts of frame ``frame``."""

    class_keys: "ClassKeys"  # which class each number key picks (the same in every tab)

    def pin_class(self, key: str, semantic: int) -> None:
        """Put class ``semantic`` on number key ``key`` in every tab."""

    def suggestions(self, frame: int) -> "Optional[Suggested]":
        """Frame ``frame``'s suggestions for its labels of now, or None while they are made (in the
        background: the tabs on that frame are told with ``suggestions_ready``)."""


def reported(method: Callable) -> Callable:
    """Run an event handler; a failure becomes the tab's status message (user errors in one line)."""

    @functools.wraps(method)
    def wrapper(self: "TabState", *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except Exception as exc:
            if self.gone():  # the tab left mid-event: its handles are removed, and nobody is there to tell
                return None
            if isinstance(exc, AnnotatorError):
                self.set_message(f"error: {exc}")
            else:  # a bug: say so in the tab, keep the traceback in the server log
                traceback.print_exc()
                self.set_message(f"internal error ({type(exc).__name__}: {exc}); see the server log")
        return None

    return wrapper


def edit_report(what: str, name: str, selected: int, changed: int, kept: int, *, erase: bool = False,
                instances: int = 0) -> str:
    """What an edit says: the points it changed, how many "Protect labelled points" kept, and that
    it changed nothing when so. ``selected`` points were asked for, ``changed`` changed (the
    edit's size), ``kept`` were left alone by protection; the rest had that label already."""
    same = max(0, selected - changed - kept)
    verb = "erased" if erase else f"labelled {name}"
    parts = []
    if kept:
        parts.append(f"{kept} labelled points kept (Protect labelled points)")
    if same:
        parts.append(f"{same} {'unlabelled' if erase else 'had that label'} already")
    note = "; ".join(parts)
    if not changed:
        return f"{what}: nothing changed" + (f": {note}" if note else " (no points)")
    inst = f" as {instances} instances (apart in 3D)" if instances > 1 else ""
    return f"{what}: {changed} points {verb}{inst}" + (f"; {note}" if note else "")


class TabState:
    """The state of one browser tab, as its parts read and write it (set in ``ClientUI.__init__``).

    ``lock`` guards it through a SAM run; ``_panel_lock`` only the panel's redraw.
    """

    app: AppHost
    client: "viser.ClientHandle"
    author: str  # who made an edit, for per-tab undo
    lock: threading.RLock
    # -- the scan and the prompt (``_client``, ``_tools``)
    frame: int
    prompt: Optional["Prompt"]  # this tab's prompt handle on the current frame's session
    mask: Optional[npt.NDArray[np.bool_]]  # (N,) the preview: the prompt's mask, plus box additions
    instance: Optional[int]  # None: a new instance id on every accept
    class_by_hand: bool  # a class chosen since the last accept: masks keep it (``_choices.class_for_mask``)
    _class_for_mask: Optional[int]  # the class the tool chose for the mask shown (not by hand)
    pending: Optional[tuple[int, bool]]  # the click being segmented: (point, positive)
    # pre-label proposals to name with P: (point indices, class or None, instance or None)
    proposals: list[tuple[npt.NDArray[np.int64], Optional[int], Optional[int]]]
    polygon: list[tuple[float, float]]  # polygon tool vertices: screen (u, v) or image (row, col)
    # -- what is shown (``_view``)
    mode: str  # colour mode (``_colors.COLOR_MODES``)
    view: str  # "3d" or "image"
    hidden_classes: set[int]
    max_height: Optional[float]  # the height filter: points above it are hidden
    _shown: npt.NDArray[np.int64]  # (M,) file indices of the drawn points
    _shown_set: npt.NDArray[np.bool_]  # (N,) True for the drawn points
    _image_rgb: npt.NDArray[np.uint8]  # (H, W, 3) the frame's pseudo-RGB range image
    _stroke: Optional[tuple]  # a ctrl-drag under way (``_tools``): (session, (N,) points under it, points hit)
    # -- the panel's widgets (``_panel``), read by every part: the chosen class, tool, options
    _gui_frame: "viser.GuiNumberHandle"
    _gui_mode: "viser.GuiDropdownHandle"
    _gui_overlay: "viser.GuiCheckboxHandle"
    _gui_legend: "viser.GuiHtmlHandle"
    _gui_height: "viser.GuiSliderHandle"
    _gui_class: "viser.GuiDropdownHandle"
    _gui_tool: "viser.GuiDropdownHandle"
    _gui_radius: "viser.GuiSliderHandle"
    _gui_negative: "viser.GuiCheckboxHandle"
    _gui_protect: "viser.GuiCheckboxHandle"
    _gui_box: "viser.GuiDropdownHandle"
    _gui_status: "viser.GuiHtmlHandle"
    _gui_conflict: "viser.GuiButtonGroupHandle"  # reload / keep mine, shown while the label file is in conflict
    _gui_find: "viser.GuiTextHandle"
    _gui_pin: "viser.GuiDropdownHandle"
    _gui_suggest: "viser.GuiCheckboxHandle"
    _gui_confidence: "viser.GuiSliderHandle"
    _gui_mask_class: "viser.GuiCheckboxHandle"
    _gui_previews: "viser.GuiImageHandle"
    _gui_preview_text: "viser.GuiHtmlHandle"
    _gui_suggest_text: "viser.GuiHtmlHandle"
    _gui_accept_one: "viser.GuiButtonGroupHandle"  # a button per suggested class ("grass 2924"), hidden when none
    _gui_strays: "viser.GuiButtonHandle"  # "Clean up strays: 725 (U)", the count from the latest suggestions round
    # -- the candidates shown side by side (``_client``) and the suggestions (``_client``, ``_view``)
    preview_points: list[int]  # point count of each previewed candidate (H J K L), [] when none
    suggested: Optional["Suggested"]  # the frame's suggestions drawn now, None when hidden or not made yet
    strays_shown: Optional[tuple]  # (session, Strays, mask) while U's strays are the mask shown (``_choices``)
    # -- what the panel says (``_panel``)
    message: str
    busy: str  # what this tab waits for now ("segmenting the click ..."), "" when idle
    mask_seq: int  # bumps whenever this tab's mask preview changes
    marker_seq: int  # bumps whenever the click markers change
    last_hit: Optional[int]  # the point the last scene click hit (any tool)
    _closed: threading.Event
    events: "TabEvents"  # this tab's browser events, one at a time (``_events``)

    def gone(self) -> bool:
        """Whether the browser tab has left (viser removes its handles before it tells the app, which
        then closes the tab)."""
        closed = getattr(self, "_closed", None)
        status = getattr(self, "_gui_status", None)
        return (closed is not None and closed.is_set()) or bool(getattr(getattr(status, "_impl", None), "removed", False))

    def _on(self, handler: Callable, *, key=None) -> Callable:
        """A viser callback running ``handler(event)`` in the tab's event queue when a browser sent the
        event, and at once when the server set the value itself (viser then calls it synchronously)."""

        def callback(event) -> None:
            if getattr(event, "client_id", None) is None:
                handler(event)
            else:
                self.events.submit(handler, event, key=key)

        return callback

    @property
    def session(self) -> "Session":
        return self.app.workspace.session(self.frame)

    @property
    def positive(self) -> list[int]:
        return self.prompt.positive if self.prompt is not None else []

    @property
    def negative(self) -> list[int]:
        return self.prompt.negative if self.prompt is not None else []
