"""A tab's GUI panel: the widgets and hotkeys, the busy bar and status line, the class choice.

``TabPanel._build_gui`` lays out the panel's folders (Scan, Label, Data, Classes & progress,
Show classes, Help) and binds each widget and hotkey to the tab's handlers; ``status`` is the
tab's state as one dict (the page carries it as JSON for the browser tests), and
``refresh_panel`` redraws the status line from it.
"""

from __future__ import annotations

import html
import json

import numpy as np
import numpy.typing as npt

from ..core.errors import AnnotatorError
from ..core.labels import semantic_of
from . import _colors as colors
from ._base import TabState, reported
from ._tools import TOOLS
from ._view import HEIGHT_OFF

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
HELP = (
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


class TabPanel(TabState):
    """The GUI panel of one tab."""

    # -- the status line ----------------------------------------------------------------
    def set_message(self, text: str, *, palette: bool = True) -> None:
        self.message = text
        self.refresh_panel(palette=palette)

    def status(self) -> dict:
        ws = self.app.workspace
        s = self.session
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
                "unsaved": s.dirty, "save_error": s.save_error or "", "conflict": s.conflict or "",
                "read_only": s.read_only, "queued": self.events.pending,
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
        if not work and self.app.workspace.read_only:
            return "ready (read-only: edits are refused)"
        return work or "ready"

    def refresh_panel(self, *, palette: bool = True) -> None:
        """Redraw the busy bar and the status line (and with ``palette`` the class table) from now's state."""
        with self._panel_lock:
            self._refresh_panel(palette)

    def _refresh_panel(self, palette: bool) -> None:
        st = self.status()
        warning = ""
        if st["conflict"]:  # the label file changed behind the server: the person chooses (the buttons below)
            warning = (f'<div id="ann-conflict" style="background:#c62828;color:white;padding:0.3em;font-weight:bold">'
                       f'LABELS CHANGED ON DISK: {html.escape(st["conflict"])}. "Reload from disk" takes the file\'s '
                       f'labels (Z brings these back); "Keep mine" writes these over it (the file\'s are kept '
                       f'beside it).</div>')
        elif st["save_error"]:  # stays until a save succeeds, whatever the status line says meanwhile
            warning = (f'<div id="ann-unsaved" style="background:#c62828;color:white;padding:0.3em;font-weight:bold">'
                       f'NOT SAVED: {html.escape(st["save_error"])}. Edits are kept and saving is retried; '
                       f'do not close the server until this goes away.</div>')
        self._gui_conflict.visible = bool(st["conflict"])
        busy = st["busy"]
        tone = "#c62828" if busy.startswith("error") else ("#2e7d32" if busy.startswith("ready") else "#ef6c00")
        spin = "" if busy.startswith(("ready", "error")) else "&#9679; "
        self._gui_status.content = (
            f'{warning}<div id="ann-busy" data-busy="{html.escape(busy)}" style="background:{tone};color:white;'
            f'padding:0.15em 0.4em;font-size:0.85em;font-weight:bold">{spin}{html.escape(busy)}</div>'
            f'<div id="ann-status" data-json="{html.escape(json.dumps(st))}" style="font-size:0.8em">'
            f'{html.escape(st["name"])} ({st["frame"] + 1}/{st["frames"]}) &middot; rev {st["revision"]} &middot; '
            f'mask {st["mask_points"]} pts &middot; {html.escape(self.message)}</div>')
        if palette:  # class counts change with labels only, not with the mask
            self._gui_palette.content = self.app.palette_html(self.frame)

    # -- building the panel -------------------------------------------------------------
    def _build_gui(self) -> None:
        """The panel's folders, top to bottom, each widget bound to its handler; then the hotkeys."""
        gui = self.client.gui
        self._gui_status = gui.add_html("")
        self._gui_conflict = gui.add_button_group("Label file changed on disk", ("Reload from disk", "Keep mine"),
                                                  visible=False)
        self._gui_conflict.on_click(self._on(lambda e: self.resolve_conflict(keep_mine=e.target.value == "Keep mine")))
        with gui.add_folder("Scan"):
            self._build_scan_folder()
        with gui.add_folder("Label"):
            names = self._build_label_folder()
        with gui.add_folder("Data"):
            export = gui.add_button("Export labels (.zip)")
        with gui.add_folder("Classes & progress"):
            self._gui_palette = gui.add_html("")
        with gui.add_folder("Show classes", expand_by_default=False):
            self._build_show_folder()
        with gui.add_folder("Help", expand_by_default=False):
            gui.add_markdown(HELP)
        export.on_click(self._on(lambda _: self.export()))
        self._bind_hotkeys(names)

    def _build_scan_folder(self) -> None:
        """Which scan, its colours, the view, the height filter."""
        gui = self.client.gui
        self._gui_frame = gui.add_number("Index", 0, min=0, max=len(self.app.workspace) - 1, step=1)
        go = gui.add_button_group("Go", ("Previous", "Next"))
        self._gui_mode = gui.add_dropdown("Colour", colors.COLOR_MODES, initial_value="labels")
        view = gui.add_button_group("View", ("3D", "Range image"))
        self._gui_overlay = gui.add_checkbox("Labels over scalar colours", True)
        self._gui_legend = gui.add_html("")
        self._gui_height = gui.add_slider("Hide above z (m)", min=-5.0, max=HEIGHT_OFF, step=0.25,
                                          initial_value=HEIGHT_OFF)
        self._gui_frame.on_update(self._on(
            lambda _: self._gui_frame.value != self.frame and self.load_frame(int(self._gui_frame.value))))
        go.on_click(self._on(lambda e: self.load_frame(self.frame + (1 if e.target.value == "Next" else -1))))
        self._gui_mode.on_update(self._on(lambda _: self._set_mode(self._gui_mode.value)))
        self._gui_overlay.on_update(self._on(lambda _: self.refresh_colors(image=False)))
        self._gui_height.on_update(self._on(lambda _: self.set_max_height(float(self._gui_height.value))))
        view.on_click(self._on(lambda e: self.view_3d() if e.target.value == "3D" else self.view_image()))

    def _build_label_folder(self) -> list[str]:
        """Class, tool and their options, the mask's and the history's buttons; returns the class dropdown's entries."""
        gui = self.client.gui
        names = [f"{k} {v}" for k, v in sorted(self.app.ontology.labels.items()) if k != 0]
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
        actions.on_click(self._on(lambda e: {"Accept (Enter)": self.accept, "Discard": self.discard,
                                              "New instance": self.new_instance}.get(e.target.value, lambda: None)()))
        history.on_click(self._on(lambda e: self.undo() if e.target.value.startswith("Undo") else self.redo()))
        prelabel.on_click(self._on(lambda _: self.prelabel_scan()))
        carry.on_click(self._on(lambda _: self.propagate_next()))
        return names

    def _build_show_folder(self) -> None:
        """A checkbox per class (and one for the unlabelled points) that shows or hides its points."""
        gui = self.client.gui
        shows = [(0, gui.add_checkbox("Show unlabelled", True))]
        shows += [(k, gui.add_checkbox(f"Show {k} {v}", True)) for k, v in sorted(self.app.ontology.labels.items()) if k != 0]
        for semantic, box in shows:
            box.on_update(self._on(lambda _e, k=semantic, b=box: self.set_class_shown(k, bool(b.value))))

    def _bind_hotkeys(self, names: list[str]) -> None:
        """The commands of ``HOTKEYS``, then a number key for each of the first ten classes."""
        gui = self.client.gui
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
            cmd.on_trigger(self._on(lambda _e, f=cmds[key]: f()))
        for key, option in zip(CLASS_KEYS, names):
            cmd = gui.add_command(f"Class {option}", hotkey=key)
            cmd.on_trigger(self._on(lambda _e, o=option: self.choose_class(o)))

    # -- the panel's own actions --------------------------------------------------------
    def current_class(self) -> int:
        """The class chosen in the dropdown; one the ontology lacks (a hand-made message) is refused."""
        text = str(self._gui_class.value).split(" ", 1)[0]
        if not text.isdigit() or int(text) not in self.app.ontology.labels:
            raise AnnotatorError(f"class {self._gui_class.value!r} is not in the ontology")
        return int(text)

    @reported
    def choose_class(self, option: str) -> None:
        """Make ``option`` (a dropdown entry, "3 grass") the class the next accept assigns."""
        self._gui_class.value = option
        self.set_message(f"class {option}", palette=False)

    def _toggle_negative(self) -> None:
        self._gui_negative.value = not self._gui_negative.value

    @reported
    def export(self) -> None:
        self.client.send_file_download("labels.zip", self.app.workspace.export_zip(), save_immediately=True)


def class_counts(labels: npt.NDArray[np.uint32], valid: npt.NDArray[np.bool_]) -> dict[int, int]:
    ids, counts = np.unique(semantic_of(labels[valid]), return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts)}
