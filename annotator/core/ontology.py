"""Label ontologies: class names, RGB colours, raw id <-> training id maps."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import numpy.typing as npt

from web_assets import asset_path, list_assets

from .errors import AnnotatorError, file_error


@dataclass(frozen=True)
class Ontology:
    """One label set. Raw ids are what ``.label`` files store; training ids are 0..C-1 (0 ignored).

    Attributes:
        name: e.g. ``"rellis"``.
        labels: raw id -> class name.
        colors_rgb: raw id -> (r, g, b) in 0..255 (always RGB here, whatever the source yaml said).
        learning_map: raw id -> training id.
        learning_map_inv: training id -> raw id.
        ignore_training_ids: training ids left out of training and of mIoU (0).
        stuff_ids: raw ids of amorphous classes (road, grass, ...): labelled with instance 0.
        ground_ids: raw ids of the ground surface (road, grass, ...), for ground candidates.
    """

    name: str
    labels: dict[int, str]
    colors_rgb: dict[int, tuple[int, int, int]]
    learning_map: dict[int, int]
    learning_map_inv: dict[int, int]
    ignore_training_ids: tuple[int, ...] = (0,)
    stuff_ids: frozenset[int] = frozenset()
    ground_ids: frozenset[int] = frozenset()

    def is_stuff(self, raw_id: int) -> bool:
        """True for classes labelled without instances (void and the file's ``stuff`` list)."""
        return raw_id == 0 or raw_id in self.stuff_ids

    @property
    def num_training_classes(self) -> int:
        """Number of training ids, the ignored class 0 included."""
        return max(self.learning_map_inv) + 1

    @cached_property
    def _lut_to_training(self) -> npt.NDArray[np.int32]:
        lut = np.zeros(0x10000, dtype=np.int32)  # unknown raw ids map to the ignored class 0
        for raw, train in self.learning_map.items():
            lut[raw] = train
        return lut

    @cached_property
    def _lut_to_raw(self) -> npt.NDArray[np.uint32]:
        lut = np.zeros(self.num_training_classes, dtype=np.uint32)
        for train, raw in self.learning_map_inv.items():
            lut[train] = raw
        return lut

    @cached_property
    def _lut_color(self) -> npt.NDArray[np.uint8]:
        lut = np.full((0x10000, 3), 255, dtype=np.uint8)  # unknown ids show as white
        for raw, rgb in self.colors_rgb.items():
            lut[raw] = rgb
        return lut

    def to_training(self, raw: npt.ArrayLike) -> npt.NDArray[np.int32]:
        """Training ids (N,) of raw semantic ids (or packed labels: the instance half is dropped)."""
        return self._lut_to_training[np.asarray(raw, dtype=np.uint32) & 0xFFFF]

    def to_raw(self, training: npt.ArrayLike) -> npt.NDArray[np.uint32]:
        """Raw semantic ids (N,) of training ids."""
        t = np.asarray(training)
        if t.size and (t.min() < 0 or t.max() >= self.num_training_classes):
            raise ValueError(f"training ids must lie in 0..{self.num_training_classes - 1}")
        return self._lut_to_raw[t]

    def colors(self, raw: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        """RGB colours (N, 3) uint8 of raw semantic ids (or packed labels)."""
        return self._lut_color[np.asarray(raw, dtype=np.uint32) & 0xFFFF]

    def training_name(self, training_id: int) -> str:
        return self.labels.get(self.learning_map_inv.get(training_id, 0), "?")

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "<dict>", bgr: bool = False) -> "Ontology":
        """Build from our JSON layout or a SemanticKITTI-style yaml dict (``color_map``, BGR)."""
        try:
            labels = {int(k): str(v) for k, v in data["labels"].items()}
            if "colors_rgb" in data:
                colors = {int(k): tuple(int(c) for c in v) for k, v in data["colors_rgb"].items()}
            else:
                colors = {int(k): tuple(int(c) for c in v) for k, v in data["color_map"].items()}
                if bgr:
                    colors = {k: v[::-1] for k, v in colors.items()}
            lmap = {int(k): int(v) for k, v in data["learning_map"].items()}
            linv = {int(k): int(v) for k, v in data["learning_map_inv"].items()}
            stuff = frozenset(int(k) for k in data.get("stuff", ()))
            ground = frozenset(int(k) for k in data.get("ground", ()))
        except (KeyError, AttributeError, TypeError, ValueError) as exc:
            raise file_error(source, f"not a valid ontology (needs labels, colours, learning_map, learning_map_inv): {exc}") from None
        return cls(
            name=str(data.get("name", Path(source).stem)),
            labels=labels,
            colors_rgb=colors,
            learning_map=lmap,
            learning_map_inv=linv,
            ignore_training_ids=tuple(int(i) for i in data.get("ignore_training_ids", (0,))),
            stuff_ids=stuff,
            ground_ids=ground,
        )


def available_ontologies() -> list[str]:
    """Names of the packaged ontologies."""
    return list_assets("ontologies")


def load_ontology(name_or_path: "str | Path | Ontology") -> Ontology:
    """Load a packaged ontology (``"rellis"``, ``"semantic-kitti"``) or a JSON / yaml file.

    A yaml file is read as a SemanticKITTI label config, whose ``color_map`` is BGR.
    """
    if isinstance(name_or_path, Ontology):
        return name_or_path
    text = str(name_or_path)
    aliases = {"kitti": "semantic-kitti", "semantickitti": "semantic-kitti", "rellis-3d": "rellis", "rellis3d": "rellis"}
    key = aliases.get(text.lower(), text.lower())
    if key in available_ontologies():
        path = asset_path("ontologies", f"{key}.json")
    else:
        path = Path(text)
        if not path.exists():
            raise AnnotatorError(
                f"unknown ontology {text!r}: use one of {', '.join(available_ontologies())} or a .json/.yaml file"
            )
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            return Ontology.from_dict(yaml.safe_load(path.read_text()), source=str(path), bgr=True)
        return Ontology.from_dict(json.loads(path.read_text()), source=str(path))
    except (OSError, ValueError) as exc:
        raise file_error(path, f"cannot read ontology: {exc}") from None
