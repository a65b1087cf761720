"""What a tab offers to choose from: a click's top candidates side by side, and suggestions for the rest.

- Candidates: after a click, the panel's Candidates folder shows its top four candidates
  (``Prompt.candidates``, ranked, no two alike) as crops of the range image, each under its key
  (``_keys.CANDIDATE_KEYS``: H J K L) with its point count; the key shows that candidate as the
  mask (``Prompt.choose``), the next click refines it. M still cycles through all of them.
- Suggestions (``Session.suggest``, made in the background by the app, ``_suggested``): with
  **G** the unlabelled points a suggestion would label are drawn in their class colour, dimmed
  (3D and range image), from the panel's confidence up; **V** accepts them all, **B** only those
  of the chosen class, and the panel's "Accept one class" has a button for each of the classes
  suggested most (its point count on it) that accepts that class's only, the chosen class left as
  it is: each one undoable edit that never touches a labelled point. After every
  edit new suggestions are made in the background and replace the ones shown.
- Strays (``Session.strays``): **U** shows the stray labels at class edges (slivers and islands
  of a class that a mask's edge left in another's surface) as the mask, and says which classes
  they would take; **U** again, or Enter, gives each the class round it (one undoable edit);
  Esc or a click drops them.
- The class of a mask: with "Class from suggestions" on (the default), a mask shown after a click,
  a box or a candidate pick makes the suggestions' class of most of its unlabelled points the
  chosen one (``Session.mask_class``), unless the person chose a class since the last accept (of
  a mask, a polygon, a box, a stroke or suggestions); Enter then labels it so, a number key first
  changes it. The suggestions are made after every
  edit for this, shown or not, and once a frame is ready (the labelled frames near it may give it
  suggestions before its first label).
"""

from __future__ import annotations

import html
from typing import Optional

import numpy as np

from ..core.labels import semantic_of
from . import _colors as colors
from ._base import TabState, edit_report, reported
from ._keys import CANDIDATE_KEYS
from ._suggested import Suggested

NO_SUGGESTED_CLASS = "- no suggestions -"
STRAYS_BUTTON = "Clean up strays (U)"  # its label once the strays are counted: "Clean up strays: 725 (U)"
CLASS_BUTTONS = 6  # "Accept one class": the classes suggested most, a button each

NO_CANDIDATES = '<div id="ann-candidates" data-count="0" style="font-size:0.8em">a click shows its candidates here</div>'


class TabChoices(TabState):
    """A click's candidates side by side, and the suggestions, of one tab."""

    # -- candidates ---------------------------------------------------------------------
    def clear_previews(self) -> None:
        self.preview_points = []
        self._gui_previews.visible = False
        self._gui_preview_text.content = NO_CANDIDATES

    def show_previews(self) -> None:
        """(Under the tab's lock) the top candidates of the last click as range image crops, side by side."""
        p = self.prompt
        # one look at the prompt's candidates: a click of this tab may replace them meanwhile
        candidates, shown = (list(p.candidates), p.shown) if p is not None else ([], 0)
        if len(candidates) < 2:
            self.clear_previews()
            return
        s = self.session
        top = candidates[:len(CANDIDATE_KEYS)]
        masks = [s.to_points(c.mask) for c in top]
        self.preview_points = [int(m.sum()) for m in masks]
        backdrop = colors.image_with_labels(self._display_rgb, s.projection, s.labels, self.app.ontology)
        self._gui_previews.image = colors.candidate_previews(backdrop, s.projection, masks, shown=shown)
        self._gui_previews.visible = True
        cells = []
        for k, (key, n, c) in enumerate(zip(CANDIDATE_KEYS, self.preview_points, top)):
            style = "font-weight:bold;text-decoration:underline" if k == shown else ""
            cells.append(f'<span data-k="{k}" data-points="{n}" style="{style}"><kbd>{key}</kbd> '
                         f'{n} pts <span style="opacity:0.7">{html.escape(c.label)}</span></span>')
        more = f" &middot; M: all {len(candidates)}" if len(candidates) > len(masks) else ""
        self._gui_preview_text.content = (f'<div id="ann-candidates" data-count="{len(masks)}" data-shown="{shown}" '
                                          f'style="font-size:0.8em;display:flex;flex-wrap:wrap;gap:0.3em 0.8em">'
                                          f'{"".join(cells)}{more}</div>')
        self.refresh_panel(palette=False)  # the status carries the previews' point counts

    @reported
    def pick_candidate(self, k: int) -> None:
        """Show candidate ``k`` (0-based) of the last click as the mask."""
        with self.lock:
            p = self.prompt
            if p is None or not p.candidates:
                self.set_message("no candidates: click an object first", palette=False)
                return
            if k >= len(p.candidates):
                self.set_message(f"the last click has {len(p.candidates)} candidates only", palette=False)
                return
            self.mask = p.choose(k)
            self.mask_seq += 1
            self._draw_mask()
            self.show_previews()
            self.set_message(self._mask_message() + self.class_for_mask(), palette=False)
            self._draw_image_soon()

    def candidate_0(self) -> None:
        self.pick_candidate(0)

    def candidate_1(self) -> None:
        self.pick_candidate(1)

    def candidate_2(self) -> None:
        self.pick_candidate(2)

    def candidate_3(self) -> None:
        self.pick_candidate(3)

    # -- the class of a mask -------------------------------------------------------------
    def class_for_mask(self) -> str:
        """(Under the tab's lock, a mask just shown) the mask's class from the suggestions becomes
        the chosen one (see the module); returns what the mask's message adds ("" when nothing changed)."""
        if not self._gui_mask_class.value or self.class_by_hand or self.mask is None:
            return ""
        semantic = self.session.mask_class(self.mask)
        if semantic is None or semantic not in self.app.ontology.labels or semantic == self._class_or_none():
            return ""
        self._class_said = self._class_for_mask = semantic  # said here, in the mask's message
        self._gui_class.value = self.option_of(semantic)  # (viser's _class_changed sees it as the tool's)
        key = self.app.class_keys.key_of(semantic)
        return (f"; class {self.option_of(semantic)}, the suggestions' for most of it"
                f"{f' (key {key})' if key else ''}: a number key changes it")

    def class_chosen_by_hand(self, semantic: Optional[int]) -> None:
        """A class chosen (key, search, list): no mask takes the suggestions' until the next accept."""
        if semantic != self._class_for_mask:
            self.class_by_hand = True
        self._class_for_mask = None

    def make_suggestions_for_masks(self) -> None:
        """After an edit, and once a frame shown is ready: the frame's suggestions made (anew) in the
        background for the masks' class, when that is on and they are not shown (shown,
        ``redraw_suggestions`` does it)."""
        if self._gui_mask_class.value and not self.suggestions_shown() and not self._closed.is_set():
            self.app.suggestions(self.frame)

    # -- suggestions --------------------------------------------------------------------
    def suggestions_shown(self) -> bool:
        return bool(self._gui_suggest.value)

    def threshold(self) -> float:
        return float(self._gui_confidence.value)

    @reported
    def toggle_suggestions(self) -> None:
        self._gui_suggest.value = not self._gui_suggest.value  # viser runs show_suggestions on the change
        self.show_suggestions(bool(self._gui_suggest.value))  # (a test's fake tab does not)

    @reported
    def show_suggestions(self, on: bool) -> None:
        if on == (self.suggested is not None or getattr(self, "_suggest_wanted", False)):
            return
        self._suggest_wanted = on
        if not on:
            with self.lock:
                self.suggested = None
            self.refresh_colors()
            self._gui_suggest_text.content = ""
            self._show_class_buttons({})
            self.set_message("suggestions hidden", palette=False)
            return
        self.redraw_suggestions()
        if self.suggested is None:
            self.set_message("making suggestions from this scan's labels ...", palette=False)

    def redraw_suggestions(self) -> None:
        """Show the frame's latest suggestions (a new round starts in the background when they are
        older than the labels); nothing while they are hidden."""
        if not self.suggestions_shown() or self._closed.is_set():
            return
        got = self.app.suggestions(self.frame)
        with self.lock:  # the suggestions and their colours change together (as in ``suggestions_ready``)
            if got is not self.suggested:
                self.suggested = got
                self.refresh_colors()
        self._suggest_summary()

    def suggestions_ready(self, suggested: Optional[Suggested]) -> None:
        """New suggestions of this tab's frame (on the app's worker thread)."""
        if suggested is not None:  # the strays counted in the same round, shown or not
            self._gui_strays.label = f"Clean up strays: {suggested.strays} (U)" if suggested.strays else STRAYS_BUTTON
        with self.lock:  # (G hiding them meanwhile must not be undone here)
            if not self.suggestions_shown() or self._closed.is_set():
                return
            if suggested is not None and suggested is not self.suggested:
                self.suggested = suggested
                self.refresh_colors()
                if self.message.startswith("making suggestions"):
                    self.message = ("suggestions ready: V accepts them all, B those of the chosen class, "
                                    "Accept one class a class's")
        self._suggest_summary()
        self.refresh_panel(palette=False)

    def suggestion_status(self) -> dict:
        got = self.suggested
        if got is None:
            return {"shown": self.suggestions_shown(), "points": 0, "revision": None, "threshold": self.threshold()}
        return {"shown": True, "points": int(got.above(self.threshold(), self.session.labels).sum()),
                "revision": got.revision, "threshold": self.threshold()}

    def _suggest_summary(self) -> None:
        got, s = self.suggested, self.session
        failed = self.app.suggestion_failure(self.frame)
        making = self.app.suggestions_busy(self.frame)
        if got is None:
            text = f"could not make suggestions: {failed}" if failed else "making suggestions ..."
            self._gui_suggest_text.content = f'<div id="ann-suggest" data-points="0" style="font-size:0.8em">{html.escape(text)}</div>'
            self._show_class_buttons({})
            return
        counts = got.counts(self.threshold(), s.labels)
        self._show_class_buttons(counts)
        names = self.app.ontology.labels
        total = sum(counts.values())
        rows = " &middot; ".join(f"{html.escape(names.get(k, str(k)))} {n}" for k, n in list(counts.items())[:CLASS_BUTTONS])
        chosen = self.chosen_class()
        mine = f"; B: {counts.get(chosen, 0)} points of {html.escape(names.get(chosen, ''))}" if chosen is not None else ""
        state = " (making new ones for the latest labels ...)" if making or got.revision != s.revision else ""
        self._gui_suggest_text.content = (
            f'<div id="ann-suggest" data-points="{total}" data-revision="{got.revision}" style="font-size:0.8em">'
            f'{total} unlabelled points suggested at confidence &ge; {self.threshold():.2f}{state}'
            f'{": " + rows if rows else ""}{mine}</div>')

    def _show_class_buttons(self, counts: dict[int, int]) -> None:
        """"Accept one class": a button "name count" for each of the classes suggested most (hidden when none)."""
        names = self.app.ontology.labels
        options = tuple(f"{names.get(k, str(k))} {n}" for k, n in list(counts.items())[:CLASS_BUTTONS])
        if options and tuple(self._gui_accept_one.options) != options:
            self._gui_accept_one.options = options
        if self._gui_accept_one.visible != bool(options):
            self._gui_accept_one.visible = bool(options)

    @reported
    def accept_suggested_class(self, button: str) -> None:
        """A button of "Accept one class" ("grass 2924"): that class's suggestions accepted as B would,
        the chosen class left as it is."""
        name = button.rsplit(" ", 1)[0]
        semantic = next((k for k, v in self.app.ontology.labels.items() if v == name and k != 0), None)
        if semantic is None:
            self.set_message("no suggestions to accept yet", palette=False)
            return
        self.accept_suggestions(semantic)

    @reported
    def accept_suggestions(self, semantic: Optional[int] = None) -> None:
        """Label the suggested unlabelled points from the panel's confidence up (``semantic``: that class
        only), one undoable edit. With the suggestions hidden, this shows them first."""
        if not self.suggestions_shown() or self.suggested is None:
            if not self.suggestions_shown():
                self.toggle_suggestions()
                self.set_message("suggestions shown first: look, then press the key again to accept", palette=False)
            else:
                self.set_message("the suggestions are still being made: a moment", palette=False)
            return
        got, s, threshold = self.suggested, self.session, self.threshold()
        if not (got.labels != 0).any():
            self.set_message("no suggestions yet: label some points of two classes or more first", palette=False)
            return
        take = got.above(threshold, s.labels) & ((semantic_of(got.labels) == semantic) if semantic is not None else True)
        names = self.app.ontology.labels
        what = "accept suggestions" + (f" of {names.get(semantic, semantic)}" if semantic is not None else "")
        edit = s.accept_suggestions(got.labels, got.confidence, min_confidence=threshold, semantic=semantic,
                                    author=self.author)
        self.class_by_hand = False  # an accept: the next mask may take the suggestions' class
        if not edit.size:
            self.set_message(f"{what}: nothing changed: no unlabelled point is suggested at confidence >= "
                             f"{threshold:.2f} (lower it in Suggestions)", palette=False)
            return
        ids, n = np.unique(semantic_of(edit.after), return_counts=True)
        by_class = ", ".join(f"{names.get(int(k), int(k))} {int(c)}" for k, c in sorted(zip(ids, n), key=lambda t: -t[1]))
        self.set_message(edit_report(what, "as suggested", int(take.sum()), edit.size, 0)
                         + f" ({by_class}; confidence >= {threshold:.2f}); Z undoes")

    # -- strays -----------------------------------------------------------------------
    def showing_strays(self) -> bool:
        """Whether the mask shown is U's strays (a click, a box or Esc since replaced it)."""
        shown = self.strays_shown
        return shown is not None and shown[2] is self.mask and shown[0] is self.session

    @reported
    def clean_strays(self) -> None:
        """U: show the strays of the labels now as the mask; when they are shown, accept them."""
        if self.showing_strays():
            self.accept_strays()
            return
        s = self.session
        strays = s.strays()  # (outside the tab's lock: a second or so on a large scan)
        if not len(strays):
            self.set_message("no stray labels at class edges", palette=False)
            return
        mask = np.zeros(len(s.scan), bool)
        mask[strays.indices] = True
        names = self.app.ontology.labels
        to = ", ".join(f"{names.get(k, k)} {n}" for k, n in strays.by_class().items())
        with self.lock:
            if s is not self.session:
                return  # the tab moved to another scan meanwhile
            self.prompt.clear()
            self.mask, self.strays_shown = mask, (s, strays, mask)
            self.mask_seq += 1
            self.clear_previews()
            self._draw_markers()
            self._draw_mask()
            self._draw_image_soon()
        self.set_message(f"{len(strays)} stray labels at class edges would take the class round them ({to}): "
                         "U or Enter accepts, Esc drops", palette=False)

    @reported
    def accept_strays(self) -> None:
        """The strays shown relabelled as they would be (labels changed since keep theirs), one undoable edit."""
        with self.lock:
            if not self.showing_strays():
                return
            s, strays, _ = self.strays_shown
            if self.hidden_classes or self.max_height is not None:
                strays = strays.only(self._shown_set[strays.indices])  # what the preview shows: hidden points keep their labels
            self.mask, self.strays_shown = None, None
            self.mask_seq += 1
            self.class_by_hand = False  # an accept: the next mask may take the suggestions' class
        edit = s.accept_strays(strays, author=self.author)
        if edit.size:
            self.set_message(f"clean up strays: {edit.size} points given the class round them; Z undoes")
        else:
            with self.lock:
                self._draw_mask()
                self._draw_image_soon()
            self.set_message("clean up strays: nothing changed (those points were labelled since)")

    def accept_class_suggestions(self) -> None:
        semantic = self.need_class("the suggestions to accept")
        if semantic is not None:
            self.accept_suggestions(semantic)
