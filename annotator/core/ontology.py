"""Label ontologies: class names, RGB colours, raw id <-> training id maps."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import numpy.typing as npt

from web_assets import asset_path, list_assets

from .errors import AnnotatorError, file_error, read_regular_text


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
        content: raw id -> the class's usual share of a dataset's points (a prior, e.g. for the
            app's key table before a dataset's own labels are counted); may be empty.
        source_colors_rgb: the colours as the source yaml gave them, where ``colors_rgb`` changed
            some to read apart (``bench/palette.py``); may be empty.
        ground_kinds: ``"smooth"`` / ``"rough"`` -> the raw id a zero-shot pre-label gives the
            smoothest and the roughest kind of ground a scan splits into (e.g. concrete and grass).
    """

    name: str
    labels: dict[int, str]
    colors_rgb: dict[int, tuple[int, int, int]]
    learning_map: dict[int, int]
    learning_map_inv: dict[int, int]
    ignore_training_ids: tuple[int, ...] = (0,)
    stuff_ids: frozenset[int] = frozenset()
    ground_ids: frozenset[int] = frozenset()
    content: dict[int, float] = field(default_factory=dict)
    source_colors_rgb: dict[int, tuple[int, int, int]] = field(default_factory=dict)
    ground_kinds: dict[str, int] = field(default_factory=dict)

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
        """Build from our JSON layout or a SemanticKITTI-style yaml dict (``color_map``, BGR).

        Every id is checked: raw ids must fit the 16-bit semantic half of a ``.label``, training
        ids lie in 0..1023 and each one ``learning_map`` uses must be in ``learning_map_inv``.
        """
        if not isinstance(data, dict):
            raise file_error(source, "not a valid ontology: expected a mapping with labels, colours, "
                                     f"learning_map and learning_map_inv, not {type(data).__name__}")
        try:
            labels = {_raw_id(k, "labels"): str(v) for k, v in _mapping(data, "labels").items()}
            ckey = "colors_rgb" if "colors_rgb" in data else "color_map"
            colors = {_raw_id(k, ckey): _rgb(v, f"{ckey}[{k}]") for k, v in _mapping(data, ckey).items()}
            if bgr and ckey == "color_map":
                colors = {k: v[::-1] for k, v in colors.items()}
            lmap = {_raw_id(k, "learning_map"): _training_id(v, "learning_map")
                    for k, v in _mapping(data, "learning_map").items()}
            linv = {_training_id(k, "learning_map_inv"): _raw_id(v, "learning_map_inv")
                    for k, v in _mapping(data, "learning_map_inv").items()}
            stuff = frozenset(_raw_id(k, "stuff") for k in _id_list(data, "stuff", ()))
            ground = frozenset(_raw_id(k, "ground") for k in _id_list(data, "ground", ()))
            content = {_raw_id(k, "content"): _share(v, f"content[{k}]") for k, v in data.get("content", {}).items()} \
                if isinstance(data.get("content"), dict) else {}
            source_rgb = {_raw_id(k, "source_colors_rgb"): _rgb(v, f"source_colors_rgb[{k}]")
                      for k, v in data.get("source_colors_rgb", {}).items()} \
                if isinstance(data.get("source_colors_rgb"), dict) else {}
            kinds_given = data.get("ground_kinds", {})
            if not isinstance(kinds_given, dict):
                raise ValueError("ground_kinds must be a mapping of 'smooth' / 'rough' to class ids")
            kinds = {str(k): _raw_id(v, f"ground_kinds[{k}]") for k, v in kinds_given.items()}
            if set(kinds) - {"smooth", "rough"}:
                raise ValueError("ground_kinds maps 'smooth' and 'rough' to ground classes, nothing else")
            kinds = {k: v for k, v in kinds.items() if v in ground}  # a file that narrows 'ground' drops the rest
            if "ignore_training_ids" not in data and isinstance(data.get("learning_ignore"), dict):
                # a semantic-kitti.yaml: learning_ignore maps training ids to True when ignored
                ignore = tuple(sorted(_training_id(k, "learning_ignore") for k, v in data["learning_ignore"].items()
                                      if v is True))
            else:
                ignore = tuple(_training_id(i, "ignore_training_ids") for i in _id_list(data, "ignore_training_ids", (0,)))
            if not linv:
                raise ValueError("learning_map_inv is empty")
            unknown = sorted((set(lmap.values()) | set(ignore)) - set(linv))
            if unknown:
                raise ValueError(f"training id(s) {', '.join(map(str, unknown[:5]))} used by learning_map or "
                                 "ignore_training_ids are missing from learning_map_inv")
        except ValueError as exc:
            raise file_error(source, f"not a valid ontology: {exc}") from None
        return cls(
            name=str(data.get("name", Path(source).stem)),
            labels=labels,
            colors_rgb=colors,
            learning_map=lmap,
            learning_map_inv=linv,
            ignore_training_ids=ignore,
            stuff_ids=stuff,
            ground_ids=ground,
            content=content,
            source_colors_rgb=source_rgb,
            ground_kinds=kinds,
        )


def _colours_given_as_rgb(data) -> bool:
    """Whether a yaml's ``color_map`` holds RGB despite the schema's BGR.

    RELLIS-3D's own ``rellis.yaml`` says "bgr" but holds RGB triples (read as BGR, 15 of its 20
    colours flip): when a packaged ontology has the same classes, the order that reproduces its
    colours on more classes wins; otherwise the schema's BGR.
    """
    try:
        names = {int(k): str(v) for k, v in data["labels"].items()}
        given = {int(k): tuple(int(c) for c in v) for k, v in data["color_map"].items()}
    except (KeyError, TypeError, ValueError, AttributeError):
        return False
    for name in available_ontologies():
        known = load_ontology(name)
        shared = [k for k in names if known.labels.get(k) == names[k] and k in given and k in known.colors_rgb]
        if len(shared) < 0.8 * max(1, len(names)):
            continue
        # against the colours as shipped and as their source gave them (bench/palette.py parted some)
        ref = [(known.colors_rgb[k], known.source_colors_rgb.get(k, known.colors_rgb[k])) for k in shared]
        as_rgb = sum(given[k] in r for k, r in zip(shared, ref))
        as_bgr = sum(given[k][::-1] in r for k, r in zip(shared, ref))
        return as_rgb > as_bgr
    return False


# Training ids index a confusion matrix (C x C): a few hundred classes at most in practice.
MAX_TRAINING_ID = 1023


def _whole(v: object, where: str) -> int:
    """A whole number from a JSON/yaml id (an int, an integral float or a decimal string), never a bool."""
    if isinstance(v, bool):
        raise ValueError(f"{where}: id {v!r} is a boolean, not a number")
    if isinstance(v, str):
        text = v.strip()
        if not text.lstrip("-").isdigit():
            raise ValueError(f"{where}: id {v!r} is not a whole number")
        return int(text)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)) and float(v).is_integer():
        return int(v)
    raise ValueError(f"{where}: id {v!r} is not a whole number")


def _raw_id(v: object, where: str) -> int:
    i = _whole(v, where)
    if not 0 <= i <= 0xFFFF:
        raise ValueError(f"{where}: class id {i} does not fit the 16-bit semantic label (0..65535)")
    return i


def _training_id(v: object, where: str) -> int:
    i = _whole(v, where)
    if not 0 <= i <= MAX_TRAINING_ID:
        raise ValueError(f"{where}: training id {i} outside 0..{MAX_TRAINING_ID}")
    return i


def _mapping(data: dict, key: str) -> dict:
    if key not in data:
        raise ValueError(f"{key} is missing (needs labels, colours, learning_map, learning_map_inv)")
    if not isinstance(data[key], dict):
        raise ValueError(f"{key} must be a mapping of ids, not {type(data[key]).__name__}")
    return data[key]


def _id_list(data: dict, key: str, default: tuple) -> list:
    v = data.get(key, default)
    if not isinstance(v, (list, tuple)):
        raise ValueError(f"{key} must be a list of ids, not {v!r}")
    return list(v)


def _share(v: object, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
        raise ValueError(f"{where}: a share of the points must be a number in 0..1, not {v!r}")
    return float(v)


def _rgb(v: object, where: str) -> tuple[int, int, int]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise ValueError(f"{where}: a colour needs three components, not {v!r}")
    rgb = tuple(_whole(c, where) for c in v)
    if not all(0 <= c <= 255 for c in rgb):
        raise ValueError(f"{where}: colour components must lie in 0..255, not {list(rgb)}")
    return rgb  # type: ignore[return-value]


def available_ontologies() -> list[str]:
    """Names of the packaged ontologies."""
    return list_assets("ontologies")


def ontologies_defining(ids: "set[int]") -> list[str]:
    """Names of the packaged ontologies that define every class id in ``ids``."""
    return [name for name in available_ontologies() if set(ids) <= set(load_ontology(name).labels)]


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
        if not os.path.lexists(path):
            raise AnnotatorError(
                f"unknown ontology {text!r}: use one of {', '.join(available_ontologies())} or a .json/.yaml file"
            )
    text = read_regular_text(path, "ontology")
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            problem = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise file_error(path, f"cannot read ontology: not valid YAML ({problem})") from None
        except RecursionError:
            raise file_error(path, "cannot read ontology: YAML nested too deeply") from None
        return Ontology.from_dict(data, source=str(path), bgr=not _colours_given_as_rgb(data))
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise file_error(path, f"cannot read ontology: not valid JSON ({exc})") from None
    except RecursionError:
        raise file_error(path, "cannot read ontology: JSON nested too deeply") from None
    return Ontology.from_dict(data, source=str(path))
