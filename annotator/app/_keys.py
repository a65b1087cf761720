"""The app's key map as a whole, and which class each number key picks. Pure Python, no viser.

``KEYS`` is every hotkey of a tab, grouped as the panel's key table shows them; none is one of
viser's camera keys (``CAMERA_KEYS``: W A S D Q E and the arrows move the camera while held).
The number keys pick classes (with Shift they accept the mask as that class): ``ClassKeys``
gives the ten keys to the classes a dataset uses most (its label files counted, the ontology's
``content`` before that), and a person can pin a class to a key (kept in ``.annotator-keys.json``
beside the labels). ``find_classes`` is the class search box ("bu" -> bush).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional

from ..core.atomic import atomic_write_bytes

CAMERA_KEYS = ("W", "A", "S", "D", "Q", "E", "arrowup", "arrowdown", "arrowleft", "arrowright")
DIGITS = ("1", "2", "3", "4", "5", "6", "7", "8", "9", "0")
CANDIDATE_KEYS = ("H", "J", "K", "L")  # pick candidate 1-4 of the last click (M still cycles them all)
PINS_FILE = ".annotator-keys.json"


@dataclass(frozen=True)
class Key:
    """One hotkey: ``key`` as viser names it, the ``action`` it runs (a ``ClientUI`` handler name,
    looked up by ``_panel``), its ``group`` in the key table and what it does."""

    key: str
    action: str
    group: str
    text: str


KEYS: tuple[Key, ...] = (
    Key("enter", "enter", "mask", "accept the mask as the class (polygon tool: label the polygon)"),
    Key("escape", "escape", "mask", "discard the mask and clicks (polygon tool: its vertices)"),
    Key("backspace", "undo_click", "mask", "take back the last click (the mask of the others stays)"),
    Key("X", "toggle_negative", "mask", "toggle negative clicks"),
    Key("M", "next_candidate", "mask", "next candidate of the last click"),
    *(Key(k, f"candidate_{i}", "mask", f"candidate {i + 1} of the last click (the previews)")
      for i, k in enumerate(CANDIDATE_KEYS)),
    Key("N", "new_instance", "mask", "new instance for the next accept"),
    Key("G", "toggle_suggestions", "suggestions", "show / hide the suggestions for the unlabelled points"),
    Key("V", "accept_suggestions", "suggestions", "accept every suggestion above the confidence"),
    Key("B", "accept_class_suggestions", "suggestions", "accept the suggestions of the chosen class only"),
    Key("P", "next_proposal", "suggestions", "show the next pre-label proposal to name"),
    Key("U", "clean_strays", "suggestions", "show the stray labels at class edges as the mask; U again (or Enter) "
        "gives them the class round them"),
    Key("Z", "undo", "edit", "undo"),
    Key("Y", "redo", "edit", "redo"),
    Key("T", "next_tool", "edit", "next click tool (SAM click, brush, eraser, polygon, SAM box)"),
    Key("F", "frame_selection", "view", "fly to the mask (no mask: the chosen class; none: the scan)"),
    Key("R", "toggle_view", "view", "3D / range image"),
    Key("C", "next_mode", "view", "next colour mode"),
    Key("pagedown", "next_scan", "scans", "next scan"),
    Key("pageup", "previous_scan", "scans", "previous scan"),
)
GROUPS = {"mask": "Mask", "suggestions": "Suggestions", "edit": "Edit", "view": "View", "scans": "Scans"}
ACCEPT_MODIFIER = "shift"  # with a number key: accept as that key's class (the page script maps the physical keys)
# Listed apart in the key table: the number keys (bound per class) and what the page itself does.
PAGE_KEYS = (("1-9, 0", "classes", "the class on that key (the class table's key column)"),
             ("Shift + 1-9, 0", "classes", "accept the mask (polygon tool: label the polygon) as the class on "
              "that key, one keystroke"),
             ("/", "classes", "find a class: type 2-3 letters, Enter"),
             ("W A S D Q E, arrows", "camera", "move the camera (viser)"),
             ("wheel", "camera", "zoom towards the pointer"),
             ("left drag / right drag", "camera", "orbit / pan (range image: pan)"),
             ("ctrl drag", "camera", "paint a stroke (brush, eraser)"),
             ("shift drag", "camera", "box: assign, erase or add to the mask"))

assert not {k.key for k in KEYS} & set(CAMERA_KEYS) and not {k.key for k in KEYS} & set(DIGITS), \
    "a hotkey would move the camera or take a class key"
assert len({k.key for k in KEYS}) == len(KEYS), "two actions on one key"


class ClassKeys:
    """Which class each number key picks: pinned classes on their keys, the others by use.

    Args:
        classes: the ontology's class ids (raw, 0 excluded).
        shares: raw id -> share of a dataset's labelled points (most used first).
        prior: raw id -> the ontology's usual share (``Ontology.content``), for classes the dataset
            has not used yet; then by id.
        pins_path: where pins are kept (a JSON file), or None (pins last until the app stops).
    """

    def __init__(self, classes: list[int], shares: Mapping[int, float], prior: Mapping[int, float], *,
                 pins_path: Optional[Path] = None) -> None:
        self.classes = [int(c) for c in classes if c != 0]
        self._shares, self._prior = dict(shares), dict(prior)
        self.pins_path = pins_path
        self.pins: dict[str, int] = self._read_pins()

    def _read_pins(self) -> dict[str, int]:
        if self.pins_path is None or not self.pins_path.is_file():
            return {}
        try:
            data = json.loads(self.pins_path.read_text())
            pins = {str(k): int(v) for k, v in data.get("pins", {}).items()}
        except (OSError, ValueError, TypeError, AttributeError):
            return {}  # a damaged pins file: the keys follow the counts again (it is rewritten on the next pin)
        return {k: v for k, v in pins.items() if k in DIGITS and v in self.classes}

    def by_use(self) -> list[int]:
        """Every class, most used first (the dataset's share, then the ontology's, then the id)."""
        return sorted(self.classes, key=lambda c: (-self._shares.get(c, 0.0), -self._prior.get(c, 0.0), c))

    def keys(self) -> dict[str, int]:
        """Number key -> class: the pins, the other keys to the most used classes not pinned."""
        out = dict(self.pins)
        rest = [c for c in self.by_use() if c not in out.values()]
        for key in DIGITS:
            if key not in out and rest:
                out[key] = rest.pop(0)
        return {k: out[k] for k in DIGITS if k in out}

    def key_of(self, semantic: int) -> Optional[str]:
        return next((k for k, c in self.keys().items() if c == semantic), None)

    def pin(self, key: str, semantic: int) -> None:
        """Put class ``semantic`` on number key ``key`` (its old key, if pinned, is freed); kept on disk."""
        if key not in DIGITS or semantic not in self.classes:
            raise ValueError(f"cannot pin class {semantic} to key {key!r}")
        self.pins = {k: c for k, c in self.pins.items() if c != semantic and k != key}
        self.pins[key] = int(semantic)
        if self.pins_path is not None:
            atomic_write_bytes(self.pins_path, json.dumps({"pins": self.pins}, indent=1).encode())

    def unpin(self, key: str) -> None:
        self.pins.pop(key, None)
        if self.pins_path is not None and self.pins_path.parent.is_dir():
            atomic_write_bytes(self.pins_path, json.dumps({"pins": self.pins}, indent=1).encode())


def find_classes(query: str, labels: Mapping[int, str]) -> list[int]:
    """Class ids matching ``query``, best first: the id itself, a name starting with it, a word of
    the name starting with it ("sign" -> traffic-sign), then a name containing it; "" finds none."""
    q = query.strip().lower()
    if not q:
        return []
    ranked = []
    for raw, name in labels.items():
        if raw == 0:
            continue
        n = name.lower()
        words = n.replace("_", "-").replace(" ", "-").split("-")
        if q == str(raw) or q == n:
            rank = 0
        elif n.startswith(q):
            rank = 1
        elif any(w.startswith(q) for w in words):
            rank = 2
        elif q in n:
            rank = 3
        else:
            continue
        ranked.append((rank, len(n), raw))
    return [raw for _, _, raw in sorted(ranked)]
