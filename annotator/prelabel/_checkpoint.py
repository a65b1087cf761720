"""Model checkpoints: what a saved model holds, atomic saving, and loading official weights.

Our checkpoints are the official layout (a dict with ``state_dict``, keys prefixed ``module.`` as
the official code saves them from DataParallel, so a width-32 five-input checkpoint loads into the
official ``user.py`` as saved) plus what inference needs:
``model`` (a ``ModelSpec`` dict: configuration, width, classes, normalisation, id map) and, for
resuming, ``optimizer``, ``epoch``, ``elapsed_s``, ``rng``. A checkpoint of the official code
(``state_dict`` only, keys prefixed ``module.`` by DataParallel) loads as an ``rxyzi`` model on
SemanticKITTI with the official HDL-64E statistics.
"""

from __future__ import annotations

import io
import pickle
from dataclasses import asdict, dataclass, field
from pathlib import Path
import torch

from ..core.atomic import atomic_write_bytes
from ..core.errors import file_error
from ..core.ontology import load_ontology
from ._channels import INPUT_CONFIGS, OFFICIAL_MEAN, OFFICIAL_STD, Normalization, check_config
from ._model import SalsaNext


@dataclass(frozen=True)
class ModelSpec:
    """Everything inference needs besides the weights.

    Attributes:
        config: input configuration (``rxyzi``, ``rxyzn``, ``rxyzirn``, ``rxyzi_gau``).
        width: SalsaNext base width (32 official).
        num_classes: training ids, 0 included.
        normalization: per-channel mean/std of the training data.
        learning_map_inv: training id -> raw label id.
        ontology: name of the ontology the ids belong to.
    """

    config: str
    width: int
    num_classes: int
    normalization: Normalization
    learning_map_inv: dict[int, int] = field(default_factory=dict)
    ontology: str = ""

    @property
    def in_channels(self) -> int:
        return len(INPUT_CONFIGS[self.config])

    @property
    def reflectivity_head(self) -> bool:
        return self.config.endswith("_gau")

    def build(self) -> SalsaNext:
        """A fresh network of this shape."""
        return SalsaNext(self.num_classes, self.in_channels, self.width, reflectivity_head=self.reflectivity_head)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["normalization"] = self.normalization.to_dict()
        d["learning_map_inv"] = {str(k): int(v) for k, v in self.learning_map_inv.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelSpec":
        return cls(config=check_config(str(d["config"])), width=int(d["width"]), num_classes=int(d["num_classes"]),
                   normalization=Normalization.from_dict(d["normalization"]),
                   learning_map_inv={int(k): int(v) for k, v in d.get("learning_map_inv", {}).items()},
                   ontology=str(d.get("ontology", "")))


def strip_module_prefix(state_dict: dict) -> dict:
    """Keys without DataParallel's ``module.`` prefix."""
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state_dict.items()}


def _first(names: list[str], n: int = 4) -> str:
    return ", ".join(names[:n]) + (f" (+{len(names) - n} more)" if len(names) > n else "")


def load_weights(model: torch.nn.Module, state_dict: dict, *, source: str = "checkpoint") -> None:
    """Load ``state_dict`` (``module.`` prefixes allowed) into ``model``, or raise an
    ``AnnotatorError`` naming the missing and unexpected keys and the shape mismatches."""
    sd = strip_module_prefix(state_dict)
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [f"{k} {tuple(sd[k].shape)} vs {tuple(own[k].shape)}" for k in own
              if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys: {_first(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys: {_first(unexpected)}")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches (checkpoint vs model): {_first(shapes, 3)}")
        desc = f"SalsaNext(width={getattr(model, 'width', '?')}, inputs={getattr(model, 'in_channels', '?')}, " \
               f"classes={getattr(model, 'nclasses', '?')})"
        raise file_error(source, f"checkpoint does not fit {desc}: " + "; ".join(parts))
    model.load_state_dict(sd, strict=True)


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict of ``path`` (tensors on the CPU); only plain data is unpickled."""
    path = Path(path)
    if not path.is_file():
        raise file_error(path, "no such model file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise file_error(path, f"not a readable torch checkpoint: {first}") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise file_error(path, "not a SalsaNext checkpoint: want a dict with a 'state_dict' entry")
    return ckpt


def spec_of(ckpt: dict, *, source: str = "checkpoint") -> ModelSpec:
    """The checkpoint's ``ModelSpec``; for an official checkpoint, inferred from the weights."""
    if "model" in ckpt:
        try:
            return ModelSpec.from_dict(ckpt["model"])
        except (KeyError, TypeError, ValueError) as exc:
            raise file_error(source, f"model description is damaged: {exc}") from None
    sd = strip_module_prefix(ckpt["state_dict"])
    try:
        first, logits = sd["downCntx.conv1.weight"], sd["logits.weight"]
    except KeyError as exc:
        raise file_error(source, f"not a SalsaNext state_dict: no {exc.args[0]}") from None
    width, in_ch, num_classes = int(first.shape[0]), int(first.shape[1]), int(logits.shape[0])
    if in_ch != 5:
        raise file_error(source, f"official checkpoint with {in_ch} input channels: only 5 (range, x, y, z, remission) is known")
    kitti = load_ontology("semantic-kitti")
    inv = kitti.learning_map_inv if num_classes == kitti.num_training_classes else {}
    return ModelSpec("rxyzi", width, num_classes, Normalization(INPUT_CONFIGS["rxyzi"], OFFICIAL_MEAN, OFFICIAL_STD),
                     dict(inv), kitti.name if inv else "")


def load_model(path: str | Path) -> tuple[SalsaNext, ModelSpec, dict]:
    """(network in eval mode, spec, checkpoint dict) of a ``.pt`` file."""
    ckpt = read_checkpoint(path)
    spec = spec_of(ckpt, source=str(path))
    model = spec.build()
    load_weights(model, ckpt["state_dict"], source=str(path))
    return model.eval(), spec, ckpt


def save_checkpoint(path: str | Path, ckpt: dict) -> Path:
    """Write ``ckpt`` atomically (readers see the previous checkpoint or this one)."""
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    return atomic_write_bytes(path, buf.getvalue())


def official_state_dict(model: torch.nn.Module) -> dict:
    """The state_dict as the official code saves it from DataParallel (``module.`` keys), on the CPU."""
    return {"module." + k: v.detach().cpu() for k, v in model.state_dict().items()}


OFFICIAL_WIDTH, OFFICIAL_INPUTS = 32, 5  # SalsaNext.py hard-codes both


def official_checkpoint(ckpt: dict, *, source: str = "checkpoint") -> tuple[dict, list[str]]:
    """The checkpoint as the official SalsaNext ``user.py`` / ``trainer.py`` load it
    (``nn.DataParallel(SalsaNext(n)).load_state_dict(ckpt["state_dict"], strict=True)``), and the
    ways the model's inputs differ from what the official code feeds it (empty when none).

    Raises an ``AnnotatorError`` for a network the official code cannot build (it hard-codes
    width 32 and 5 inputs; the learned-reflectivity head is ours).
    """
    spec = spec_of(ckpt, source=source)
    shape = []
    if spec.width != OFFICIAL_WIDTH:
        shape.append(f"width {spec.width} (train with --width 32)")
    if spec.in_channels != OFFICIAL_INPUTS:
        shape.append(f"{spec.in_channels} input channels (the official network takes 5)")
    if spec.reflectivity_head:
        shape.append("the learned-reflectivity head (rxyzi_gau is not in the official code)")
    if shape:
        raise file_error(source, "the official SalsaNext cannot load this model: " + "; ".join(shape))
    differences = []
    if spec.config != "rxyzi":
        differences.append(f"its 5th channel is {spec.normalization.channels[-1]}, the official code feeds the "
                           ".bin remission (train --config rxyzi, or export scans with that channel)")
    if any(spec.normalization.log_offset):
        differences.append("it z-scores intensity in log space, the official code linearly (train --linear-signal)")
    state = {"module." + k if not k.startswith("module.") else k: v for k, v in ckpt["state_dict"].items()}
    return {"epoch": int(ckpt.get("epoch", 0)), "state_dict": state}, differences
