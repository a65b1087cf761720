"""A tab's GUI panel: the widgets and hotkeys, the busy bar and status line, the class choice.

``TabPanel._build_gui`` lays out the panel's folders (Label, Candidates, Suggestions, Scan,
Classes & progress, Keys, Show classes, Help) and binds each widget and each key of the key map
(``_keys.KEYS``) to the tab's handlers; ``status`` is the tab's state as one dict (the page
carries it as JSON for the browser tests), and ``refresh_panel`` redraws the status line from it.

There is no default class: until a person picks one (a number key, the search box, the list),
an accept asks for it instead of labelling with whatever class came first.
"""

from __future__ import annotations

import html
import json
from typing import Optional

import numpy as np
import numpy.typing as npt

from ..core.errors import AnnotatorError
from ..core.labels import semantic_of
from . import _colors as colors
from ._base import TabState, reported
from ._choices import NO_SUGGESTED_CLASS, STRAYS_BUTTON
from ._keys import ACCEPT_MODIFIER, CAMERA_KEYS, DIGITS, GROUPS, KEYS, PAGE_KEYS, find_classes
from ._tools import TOOLS
from ._view import HEIGHT_OFF

NO_CLASS = "- no class yet: a number key, / or this list -"
NO_PIN = "-"
HELP = (
    "Click a point (3D) or a pixel (range image, **R**) to prompt SAM; **X** toggles negative clicks, "
    "**Backspace** takes the last click back. The mask preview blinks in olive; **H J K L** pick one of "
    "the candidates shown under Candidates (**M** cycles them all). Pick a class with its number key "
    "(the class table), **/** and 2-3 letters, or the Class list; **Enter** accepts the mask as it, and "
    "**Shift** with a number key accepts it as that key's class in one keystroke. "
    "Shift-drag a box to assign / erase. Click tools (**T**): the brush paints the class within its "
    "radius, the eraser unlabels; with either, **Ctrl**-drag paints a stroke (one undoable edit). The "
    "polygon takes a vertex per click (keep the camera still; on the range image its edges snap to the "
    "image's) and **Enter** labels the points inside. The SAM box takes two opposite corners on the "
    "range image: SAM's masks inside it, clicks refine them. Protect keeps labelled points. **G** shows the "
    "suggestions for the unlabelled points (dimmed class colours), **V** accepts them all above the "
    "confidence, **B** those of the chosen class, a class's button under Accept one class that class's; a mask comes with the suggested class of most of its "
    "points (Class from suggestions), unless you chose one since the last accept. **U** shows the "
    "stray labels a mask's edge left in another class's surface as the mask; **U** again gives them the class "
    "round them. **F** flies to the mask or the class. Every edit saves at once and **Z** undoes it. The keys are listed under Keys.")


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
        p = self.prompt
        return {"frame": self.frame, "name": ws.name(self.frame), "frames": len(ws),
                "revision": s.revision, "mask_seq": self.mask_seq,
                "mask_points": int(self.mask.sum()) if self.mask is not None else 0,
                "positive": len(self.positive), "negative": len(self.negative), "mode": self.mode,
                "candidate": p.shown if p is not None and p.candidates else None,
                "candidates": [c.label for c in p.candidates] if p is not None else [],
                "previews": list(self.preview_points),
                "class": self._class_or_none(), "keys": {k: c for k, c in self.app.class_keys.keys().items()},
                "prompt_ms": round(self.last_prompt_ms, 1), "server_ms": round(self.last_server_ms, 1),
                "marker_ms": round(self.last_marker_ms, 1),
                "prepared": prep.stage == "ready", "stage": prep.stage, "encoded": prep.encoded,
                "windows": prep.windows, "preparation_error": prep.error,
                "unsaved": s.dirty, "save_error": s.save_error or "", "conflict": s.conflict or "",
                "read_only": s.read_only, "queued": self.events.pending,
                "busy": self.busy_text(prep), "markers": len(self.positive) + len(self.negative) + (self.pending is not None),
                "marker_seq": self.marker_seq, "hit": self.last_hit, "view": self.view, "tool": self._gui_tool.value,
                "polygon": len(self.polygon), "box": list(self.prompt.box) if self.prompt is not None and self.prompt.box else None,
                "hidden": sorted(self.hidden_classes), "shown_points": int(self._shown.size),
                "suggestions": self.suggestion_status(), "message": self.message}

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
        chosen = st["class"]
        label = (f'{chosen} {html.escape(self.app.ontology.labels.get(chosen, ""))}' if chosen is not None
                 else "no class chosen")
        swatch = _swatch(self.app.ontology.colors([chosen])[0]) if chosen is not None else ""
        self._gui_status.content = (
            f'{warning}<div id="ann-busy" data-busy="{html.escape(busy)}" style="background:{tone};color:white;'
            f'padding:0.15em 0.4em;font-size:0.85em;font-weight:bold">{spin}{html.escape(busy)}</div>'
            f'<div id="ann-class" style="font-size:0.85em;font-weight:bold">{swatch} {label}</div>'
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
        with gui.add_folder("Label"):
            self._build_label_folder()
        with gui.add_folder("Candidates"):
            self._build_candidates_folder()
        with gui.add_folder("Suggestions"):
            self._build_suggestions_folder()
        with gui.add_folder("Scan"):
            self._build_scan_folder()
        with gui.add_folder("Classes & progress"):
            self._gui_palette = gui.add_html("")
            export = gui.add_button("Export labels (.zip)")
        with gui.add_folder("Keys", expand_by_default=False):
            gui.add_html(keys_html())
        with gui.add_folder("Show classes", expand_by_default=False):
            self._build_show_folder()
        with gui.add_folder("Help", expand_by_default=False):
            gui.add_markdown(HELP)
        export.on_click(self._on(lambda _: self.export()))
        self._bind_hotkeys()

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
        go.on_click(self._on(lambda e: self.next_scan() if e.target.value == "Next" else self.previous_scan()))
        self._gui_mode.on_update(self._on(lambda _: self._set_mode(self._gui_mode.value)))
        self._gui_overlay.on_update(self._on(lambda _: self.refresh_colors(image=False)))
        self._gui_height.on_update(self._on(lambda _: self.set_max_height(float(self._gui_height.value))))
        view.on_click(self._on(lambda e: self.view_3d() if e.target.value == "3D" else self.view_image()))

    def _build_label_folder(self) -> None:
        """Class (list, search, key pin), tool and their options, the mask's and the history's buttons."""
        gui = self.client.gui
        names = [NO_CLASS] + [f"{k} {v}" for k, v in sorted(self.app.ontology.labels.items()) if k != 0]
        self._gui_class = gui.add_dropdown("Class", names, initial_value=NO_CLASS)
        self._gui_find = gui.add_text("Find class (/)", "")
        self._gui_pin = gui.add_dropdown("Pin class to key", (NO_PIN,) + DIGITS, initial_value=NO_PIN)
        self._gui_tool = gui.add_dropdown("Click tool (T)", TOOLS, initial_value=TOOLS[0])
        self._gui_radius = gui.add_slider("Brush radius (m)", min=0.1, max=5.0, step=0.1, initial_value=0.5)
        self._gui_negative = gui.add_checkbox("Negative clicks (X)", False)
        self._gui_protect = gui.add_checkbox("Protect labelled points", True)
        self._gui_box = gui.add_dropdown("Shift-drag box", ("assign", "erase", "add to mask"), initial_value="assign")
        actions = gui.add_button_group("Mask", ("Accept (Enter)", "Discard", "New instance"))
        history = gui.add_button_group("Edit", ("Undo (Z)", "Redo (Y)"))
        prelabel = gui.add_button("Pre-label scan")
        carry = gui.add_button("Propagate to next scan")
        self._gui_class.on_update(self._on(lambda _: self._class_changed()))
        self._gui_find.on_update(self._on(lambda _: self.find_class(str(self._gui_find.value))))
        self._gui_pin.on_update(self._on(lambda _: self.pin_class(str(self._gui_pin.value))))
        actions.on_click(self._on(lambda e: {"Accept (Enter)": self.accept, "Discard": self.discard,
                                              "New instance": self.new_instance}.get(e.target.value, lambda: None)()))
        history.on_click(self._on(lambda e: self.undo() if e.target.value.startswith("Undo") else self.redo()))
        prelabel.on_click(self._on(lambda _: self.prelabel_scan()))
        carry.on_click(self._on(lambda _: self.propagate_next()))

    def _build_candidates_folder(self) -> None:
        """The top candidates of the last click side by side (``_client.show_previews``), one key each."""
        gui = self.client.gui
        self._gui_previews = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="Candidates", format="png",
                                           visible=False)
        self._gui_preview_text = gui.add_html('<div id="ann-candidates" style="font-size:0.8em">'
                                              'a click shows its candidates here</div>')

    def _build_suggestions_folder(self) -> None:
        """Suggestions for the unlabelled points: shown or not, from what confidence, accept all or one class."""
        gui = self.client.gui
        self._gui_suggest = gui.add_checkbox("Show suggestions (G)", False)
        self._gui_confidence = gui.add_slider("Suggest from confidence", min=0.3, max=0.99, step=0.01,
                                              initial_value=0.6)
        self._gui_mask_class = gui.add_checkbox("Class from suggestions", True,
                                                hint="a mask gets the suggestions' class of most of its points")
        accept = gui.add_button_group("Accept suggestions", ("All (V)", "Chosen class (B)"))
        self._gui_accept_one = gui.add_button_group("Accept one class", (NO_SUGGESTED_CLASS,), visible=False,
                                                    hint="the suggestions of this class only (the chosen class stays)")
        self._gui_suggest_text = gui.add_html("")
        self._gui_suggest.on_update(self._on(lambda _: self.show_suggestions(bool(self._gui_suggest.value))))
        self._gui_confidence.on_update(self._on(lambda _: self.redraw_suggestions()))
        accept.on_click(self._on(lambda e: self.accept_suggestions() if e.target.value.startswith("All")
                                 else self.accept_class_suggestions()))
        self._gui_accept_one.on_click(self._on(lambda e: self.accept_suggested_class(str(e.target.value))))
        self._gui_strays = gui.add_button(STRAYS_BUTTON, hint="slivers and islands of a class in another's surface, "
                                          "counted after each edit: shown as the mask first, U again gives them the class round them")
        self._gui_strays.on_click(self._on(lambda _: self.clean_strays()))

    def _build_show_folder(self) -> None:
        """A checkbox per class (and one for the unlabelled points) that shows or hides its points."""
        gui = self.client.gui
        shows = [(0, gui.add_checkbox("Show unlabelled", True))]
        shows += [(k, gui.add_checkbox(f"Show {k} {v}", True)) for k, v in sorted(self.app.ontology.labels.items()) if k != 0]
        for semantic, box in shows:
            box.on_update(self._on(lambda _e, k=semantic, b=box: self.set_class_shown(k, bool(b.value))))

    def _bind_hotkeys(self) -> None:
        """Every key of ``KEYS`` to its handler, then the number keys to the classes on them (looked up
        when pressed: a pin moves a class to another key)."""
        gui = self.client.gui
        for key in KEYS:
            handler = getattr(self, key.action)
            cmd = gui.add_command(key.text[0].upper() + key.text[1:], hotkey=key.key)
            cmd.on_trigger(self._on(lambda _e, f=handler: f()))
        for key in DIGITS:
            cmd = gui.add_command(f"Class on key {key} (the class table)", hotkey=key)
            cmd.on_trigger(self._on(lambda _e, k=key: self.class_key(k)))
            cmd = gui.add_command(f"Accept as the class on key {key}", hotkey=key, modifier=ACCEPT_MODIFIER)
            cmd.on_trigger(self._on(lambda _e, k=key: self.accept_as_key(k)))

    # -- the class choice ---------------------------------------------------------------
    def chosen_class(self) -> Optional[int]:
        """The class chosen (None: none yet); one the ontology lacks (a hand-made message) is refused."""
        value = str(self._gui_class.value)
        if value == NO_CLASS:
            return None
        text = value.split(" ", 1)[0]
        if not text.isdigit() or int(text) not in self.app.ontology.labels or int(text) == 0:
            raise AnnotatorError(f"class {self._gui_class.value!r} is not in the ontology")
        return int(text)

    def _class_or_none(self) -> Optional[int]:
        try:
            return self.chosen_class()
        except AnnotatorError:
            return None

    def need_class(self, what: str) -> Optional[int]:
        """The chosen class, or None after asking for one (``what``: "the mask", "the polygon" ...)."""
        semantic = self.chosen_class()
        if semantic is None:
            self.set_message(f"choose a class for {what} first: its number key (the class table), / and a few "
                             "letters, or the Class list; nothing was labelled", palette=False)
        return semantic

    def option_of(self, semantic: int) -> str:
        return next(n for n in self._gui_class.options if n.split(" ", 1)[0] == str(semantic))

    @reported
    def choose_class(self, semantic: int, *, why: str = "") -> None:
        """Make class ``semantic`` the one the next accept assigns (``why``: how it was found, for the message)."""
        self._class_from = why
        self._gui_class.value = self.option_of(int(semantic))  # viser runs _class_changed when it changes
        self._class_changed()  # ... and not when it was this class already (nor does a test's fake tab)

    def _class_changed(self) -> None:
        """Say which class is chosen now (once per choice), and update what depends on it."""
        semantic = self.chosen_class()
        self.class_chosen_by_hand(semantic)
        why, self._class_from = getattr(self, "_class_from", ""), ""
        if semantic is None or (semantic == getattr(self, "_class_said", None) and not why):
            return
        self._class_said = semantic
        key = self.app.class_keys.key_of(semantic)
        self.set_message(f"class {self.option_of(semantic)}" + (f" (key {key})" if key else "") + why, palette=False)
        self.redraw_suggestions()  # "B" accepts this class: its count is shown

    @reported
    def class_key(self, key: str) -> None:
        semantic = self.app.class_keys.keys().get(key)
        if semantic is None:
            self.set_message(f"no class on key {key}", palette=False)
            return
        self._class_said = None  # say it again, even when it was the class already
        self.choose_class(semantic)

    @reported
    def find_class(self, query: str) -> None:
        """The class search box: the best match becomes the class as the person types."""
        if not query.strip():
            return
        found = find_classes(query, self.app.ontology.labels)
        if not found:
            self.set_message(f"no class matches {query.strip()!r}", palette=False)
            return
        others = ", ".join(self.app.ontology.labels[k] for k in found[1:4])
        self.choose_class(found[0], why=f"; found by {query.strip()!r}" + (f" (also: {others})" if others else ""))

    @reported
    def pin_class(self, key: str) -> None:
        """Put the chosen class on number key ``key`` (for every tab; kept beside the labels)."""
        if key == NO_PIN:
            return
        semantic = self.need_class("a key")
        self._gui_pin.value = NO_PIN  # an action, not a state: ready for the next pin
        if semantic is None:
            return
        self.app.pin_class(key, semantic)
        self.set_message(f"class {self.option_of(semantic)} is on key {key} now (every tab; kept beside the labels)")

    def _toggle_negative(self) -> None:
        self._gui_negative.value = not self._gui_negative.value

    toggle_negative = _toggle_negative

    def next_tool(self) -> None:
        self._gui_tool.value = TOOLS[(TOOLS.index(self._gui_tool.value) + 1) % len(TOOLS)]

    def next_mode(self) -> None:
        self._set_mode(colors.COLOR_MODES[(colors.COLOR_MODES.index(self.mode) + 1) % len(colors.COLOR_MODES)])

    def toggle_view(self) -> None:
        self.view_image() if self.view == "3d" else self.view_3d()

    @reported
    def export(self) -> None:
        self.client.send_file_download("labels.zip", self.app.workspace.export_zip(), save_immediately=True)


def keys_html() -> str:
    """The key map as the panel's Keys folder shows it: the app's keys by group, then the page's own."""
    rows = []
    for group, title in GROUPS.items():
        keys = [k for k in KEYS if k.group == group]
        rows.append(f'<tr><td colspan="2" style="padding-top:0.3em"><b>{title}</b></td></tr>')
        rows += [f'<tr><td><kbd>{html.escape(_key_name(k.key))}</kbd></td><td>{html.escape(k.text)}</td></tr>'
                 for k in keys]
    rows.append('<tr><td colspan="2" style="padding-top:0.3em"><b>Classes and camera</b></td></tr>')
    rows += [f'<tr><td><kbd>{html.escape(k)}</kbd></td><td>{html.escape(text)}</td></tr>' for k, _, text in PAGE_KEYS]
    return (f'<table id="ann-keys" data-camera="{" ".join(CAMERA_KEYS)}" style="font-size:0.8em">'
            f'{"".join(rows)}</table>')


def _key_name(key: str) -> str:
    return {"enter": "Enter", "escape": "Esc", "backspace": "Backspace", "pagedown": "PgDn", "pageup": "PgUp"}.get(key, key)


def _swatch(rgb) -> str:
    r, g, b = (int(c) for c in rgb)
    return f'<span style="display:inline-block;width:0.9em;height:0.9em;background:rgb({r},{g},{b})"></span>'


def class_counts(labels: npt.NDArray[np.uint32], valid: npt.NDArray[np.bool_]) -> dict[int, int]:
    ids, counts = np.unique(semantic_of(labels[valid]), return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts)}
