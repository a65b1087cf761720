"""Training SalsaNext on a dataset's labelled frames, resumable after a kill.

One epoch shows the network every training frame once, cut into crops of ``crop_width``
columns (full height: rows are sensor rows) at a random offset. Each crop is augmented as a
range-image model needs: a rotation about z (a column roll with x, y rotated to match), a
horizontal flip (columns reversed, y negated) and point dropout (pixels emptied, their labels
ignored). The loss is weighted cross-entropy (inverse square-root class frequency) plus
Lovasz-softmax; ``rxyzi_gau`` adds 0.1 x the per-class Gaussian NLL of its reflectivity head.
After every epoch the held-out frames are labelled point by point (KNN included), the mIoU is
printed and a checkpoint is written atomically with the optimizer state, epoch, elapsed time
and random state, so ``resume=True`` continues where a killed run stopped.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import numpy.typing as npt
import torch

from ..core.errors import AnnotatorError, file_error
from ..core.ontology import Ontology, load_ontology
from ..evaluation import Confusion
from ..io import open_dataset
from ..prepared import PreparedScan
from ._channels import INPUT_CONFIGS, REFLECTIVITY_TARGET, Normalization, channel_images, check_config, pad_to_16
from ._checkpoint import ModelSpec, load_weights, official_state_dict, read_checkpoint, save_checkpoint
from ._knn import knn_labels
from ._loss import class_gaussian_nll, class_weights, segmentation_loss
from ._predict import predict_image_labels


@dataclass(frozen=True)
class TrainConfig:
    """How to train. ``epochs`` and ``minutes`` may both be set: whichever comes first stops it.

    Attributes:
        config: input configuration (see ``INPUT_CONFIGS``).
        width: SalsaNext width (32 official, 8 a quarter).
        epochs: total epochs (resumed runs count the earlier ones).
        minutes: total training time budget (resumed runs count the earlier time).
        batch_size, crop_width: crops per step and their width in columns (a multiple of 16).
        lr, weight_decay: Adam; the learning rate decays along a cosine over the run.
        point_dropout: largest share of pixels emptied per crop.
        reflectivity_weight: weight of the reflectivity head's loss (``rxyzi_gau``).
        log_signal: z-score intensity and reflectivity in log space (they span orders of
            magnitude); False z-scores them linearly, as the paper describes.
        seed: numpy and torch seed.
        threads: torch threads; None leaves one core free.
        device: ``"auto"`` (CUDA when present), ``"cpu"`` or ``"cuda"``.
    """

    config: str = "rxyzn"
    width: int = 8
    epochs: Optional[int] = None
    minutes: Optional[float] = None
    batch_size: int = 2
    crop_width: int = 512
    lr: float = 1e-2
    weight_decay: float = 1e-4
    point_dropout: float = 0.1
    reflectivity_weight: float = 0.1
    log_signal: bool = True
    seed: int = 0
    threads: Optional[int] = None
    device: str = "auto"

    def __post_init__(self) -> None:
        check_config(self.config)
        if self.width < 4 or self.width % 4:
            raise AnnotatorError(f"--width must be a positive multiple of 4, not {self.width}")
        if self.epochs is not None and self.epochs < 1:
            raise AnnotatorError(f"--epochs must be at least 1, not {self.epochs}")
        if self.minutes is not None and self.minutes <= 0:
            raise AnnotatorError(f"--minutes must be positive, not {self.minutes}")
        if self.crop_width < 16 or self.crop_width % 16:
            raise AnnotatorError(f"crop width must be a positive multiple of 16, not {self.crop_width}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise AnnotatorError(f"--device must be auto, cpu or cuda, not {self.device!r}")


@dataclass
class LabelledFrame:
    """One labelled scan as training sees it.

    Attributes:
        name: frame name (label file stem, with its sequence).
        prepared: the prepared scan (projection, calibration); ``train_dataset`` drops it for
            training frames once their images are made, to keep memory per frame small.
        point_labels: (N,) training ids per point.
        images: (C, H, W) raw input channels (NaN where empty).
        target: (H, W) raw reflectivity target of the ``_gau`` head, or None.
        labels: (H, W) training ids per pixel (0 where empty or unlabelled).
    """

    name: str
    prepared: Optional[PreparedScan]
    point_labels: npt.NDArray[np.int32]
    images: npt.NDArray[np.float32]
    target: Optional[npt.NDArray[np.float32]]
    labels: npt.NDArray[np.int64]


def labelled_frames(dataset: str | Path, config: str, ontology: Ontology, *, labels_dir=None,
                    sensor=None) -> list[LabelledFrame]:
    """Every frame of ``dataset`` that has a label file, as training data; frames without are skipped."""
    ds = open_dataset(dataset, sensor, labels_dir=labels_dir)
    channels = INPUT_CONFIGS[check_config(config)]
    out, label_files = [], 0
    for i, frame in enumerate(ds.frames):
        if not frame.label_path.exists():
            continue
        label_files += 1
        scan = ds.load(i)
        point_labels = ontology.to_training(scan.labels)
        if not (point_labels > 0).any():
            continue  # a label file with nothing labelled in this ontology's training classes
        prepared = PreparedScan(scan)
        proj = prepared.projection
        target = channel_images(prepared, (REFLECTIVITY_TARGET,))[0] if config.endswith("_gau") else None
        out.append(LabelledFrame(f"{frame.sequence}/{frame.name}" if frame.sequence else frame.name, prepared,
                                 point_labels, channel_images(prepared, channels), target,
                                 proj.image_of(point_labels.astype(np.int64), fill=0)))
    if not out and label_files:
        raise file_error(dataset, f"no labelled frames to train on: none of its {label_files} label files has a "
                                  f"training class of ontology {ontology.name} (see --ontology)")
    if not out:
        raise file_error(dataset, "no labelled frames to train on (no .label files found; see --labels-dir)")
    return out


def _class_gaussians(frames: list[LabelledFrame], norm: Normalization, num_classes: int) -> tuple[list[float], list[float]]:
    """Mean and std (C,) of each class's normalised reflectivity target over the training pixels."""
    keep = [(f.labels > 0) & np.isfinite(f.target) for f in frames]
    vals = np.concatenate([norm.apply(f.target[None])[0][k] for f, k in zip(frames, keep)])
    labs = np.concatenate([f.labels[k] for f, k in zip(frames, keep)])
    n = np.bincount(labs, minlength=num_classes).astype(np.float64)
    s1 = np.bincount(labs, vals, minlength=num_classes)
    s2 = np.bincount(labs, vals.astype(np.float64) ** 2, minlength=num_classes)
    mean = np.where(n > 0, s1 / np.maximum(n, 1), 0.0)
    std = np.sqrt(np.maximum(np.where(n > 0, s2 / np.maximum(n, 1) - mean**2, 1.0), 0.0))
    return [float(v) for v in mean], [float(max(v, 0.05)) for v in std]  # floor: a class of one value


def _crop(frame: LabelledFrame, start: int, width: int, rng: np.random.Generator, p_drop: float,
          channels: tuple[str, ...]):
    """One augmented crop: raw images (C, H, width) (NaN where empty) and labels (H, width)."""
    w = frame.images.shape[-1]
    k = int(rng.integers(w))  # rotation about z as a column roll by k
    cols = (start - k + np.arange(width)) % w
    img = frame.images[:, :, cols].copy()
    lab = frame.labels[:, cols].copy()
    theta = -2 * np.pi * k / w  # a roll by +k columns is this rotation of the azimuth
    xi, yi = channels.index("x"), channels.index("y")
    x, y = img[xi].copy(), img[yi].copy()
    img[xi] = np.cos(theta) * x - np.sin(theta) * y
    img[yi] = np.sin(theta) * x + np.cos(theta) * y
    if rng.random() < 0.5:  # horizontal flip: the scene mirrored about the x-z plane
        img, lab = img[:, :, ::-1].copy(), lab[:, ::-1].copy()
        img[yi] = -img[yi]
    drop = rng.random(lab.shape) < rng.uniform(0, p_drop)
    img[:, drop] = np.nan
    lab[drop] = 0
    return img, lab


def _lr(cfg: TrainConfig, epochs_done: float, seconds: float, budget: float) -> float:
    """Cosine decay from ``cfg.lr`` to a twentieth of it over the run (epochs or time, whichever
    is further along), so a resumed run continues the same schedule."""
    progress = max(epochs_done / cfg.epochs if cfg.epochs else 0.0, seconds / budget if math.isfinite(budget) else 0.0)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


class _History(list):
    def last(self, key: str):
        return self[-1][key] if self else None


def resolve_device(name: str) -> torch.device:
    """The torch device for ``auto`` / ``cpu`` / ``cuda``."""
    if name == "cuda" and not torch.cuda.is_available():
        raise AnnotatorError("--device cuda: no CUDA device is available")
    return torch.device("cuda" if name != "cpu" and torch.cuda.is_available() else "cpu")


def predict_frame(model: torch.nn.Module, spec: ModelSpec, prepared: PreparedScan,
                  device: torch.device) -> npt.NDArray[np.int64]:
    """(N,) training ids of a scan from an in-memory network (eval mode, KNN included)."""
    raw = channel_images(prepared, INPUT_CONFIGS[spec.config])
    x = torch.from_numpy(pad_to_16(spec.normalization.apply(raw))[None]).to(device)
    with torch.inference_mode():
        logits = model(x).float().cpu().numpy()
    proj = prepared.projection
    image = predict_image_labels(logits, proj.shape)
    return knn_labels(proj.range_image, image, proj.pixel_row, proj.pixel_col, prepared.ranges, spec.num_classes)


def evaluate(model: torch.nn.Module, spec: ModelSpec, frames: list[LabelledFrame], ontology: Ontology,
             device: torch.device) -> Confusion:
    """Confusion of the network's per-point labels against ``frames``' labels (SemanticKITTI protocol)."""
    conf = Confusion.empty(ontology)
    was_training = model.training
    model.eval()
    for f in frames:
        pred = predict_frame(model, spec, f.prepared, device)
        conf.add(ontology.to_raw(pred), ontology.to_raw(f.point_labels))
    model.train(was_training)
    return conf


@dataclass
class _Targets:
    """What a run learns against, fixed at its start (a resumed run reads it from its checkpoint):
    the model's spec, the class weights of the loss and, with a reflectivity head, the per-class
    Gaussians of its target and that target's normalisation."""

    spec: ModelSpec
    weights: npt.NDArray[np.float32]
    gauss: Optional[tuple[list[float], list[float]]] = None
    target_norm: Optional[Normalization] = None


def _targets(train_frames: list[LabelledFrame], cfg: TrainConfig, ontology: Ontology, out: Path,
             ckpt: Optional[dict]) -> _Targets:
    """The resumed checkpoint's targets (refused when it holds another model), or new ones fitted
    on ``train_frames``."""
    channels = INPUT_CONFIGS[cfg.config]
    num_classes = ontology.num_training_classes
    if ckpt is not None:
        spec = ModelSpec.from_dict(ckpt["model"])
        if (spec.config, spec.width, spec.num_classes) != (cfg.config, cfg.width, num_classes):
            raise file_error(out, f"holds a {spec.config} model of width {spec.width} with {spec.num_classes} classes; "
                                  f"asked to resume {cfg.config} width {cfg.width} with {num_classes}: "
                                  "give the same --config, --width and --ontology, or a new --out")
        norm = ckpt.get("target_normalization")
        return _Targets(spec, np.asarray(ckpt["class_weights"], np.float32), ckpt.get("reflectivity_classes"),
                        Normalization.from_dict(norm) if norm else None)
    norm = Normalization.fit(channels, [f.images for f in train_frames], log_signal=cfg.log_signal)
    spec = ModelSpec(cfg.config, cfg.width, num_classes, norm, dict(ontology.learning_map_inv), ontology.name)
    counts = np.bincount(np.concatenate([f.labels.ravel() for f in train_frames]), minlength=num_classes)
    targets = _Targets(spec, class_weights(counts[:num_classes], ontology.ignore_training_ids))
    if spec.reflectivity_head:
        targets.target_norm = Normalization.fit((REFLECTIVITY_TARGET,), [f.target[None] for f in train_frames],
                                                log_signal=cfg.log_signal)
        targets.gauss = _class_gaussians(train_frames, targets.target_norm, num_classes)
    return targets


def train(train_frames: list[LabelledFrame], val_frames: list[LabelledFrame], cfg: TrainConfig, ontology: Ontology,
          out: str | Path, *, resume: bool = False, log: Callable[[str], None] = print) -> dict:
    """Train on ``train_frames``, evaluate on ``val_frames`` after each epoch, checkpoint to ``out``.

    Returns the last checkpoint dict (``history`` lists epoch, loss, val mIoU, seconds).
    """
    out = Path(out)
    if cfg.epochs is None and cfg.minutes is None:
        raise AnnotatorError("give --epochs or --minutes (or both)")
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 2) - 1))
    device = resolve_device(cfg.device)
    ckpt: Optional[dict] = read_checkpoint(out) if resume and out.exists() else None
    targets = _targets(train_frames, cfg, ontology, out, ckpt)
    torch.manual_seed(cfg.seed)  # before the weights are drawn: this torch seeds each process at random
    model = targets.spec.build().to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    epoch, elapsed, history = 0, 0.0, _History()
    if ckpt is not None:
        load_weights(model, ckpt["state_dict"], source=str(out))
        optimizer.load_state_dict(ckpt["optimizer"])
        epoch, elapsed, history = int(ckpt["epoch"]), float(ckpt["elapsed_s"]), _History(ckpt.get("history", []))
        rng.bit_generator.state = ckpt["rng"]["numpy"]
        torch.set_rng_state(ckpt["rng"]["torch"])
        log(f"resuming {out} after epoch {epoch} ({elapsed / 60:.1f} min trained)")
    budget = cfg.minutes * 60 if cfg.minutes is not None else math.inf
    last = ckpt

    def done() -> bool:
        return (cfg.epochs is not None and epoch >= cfg.epochs) or elapsed >= budget

    if done():
        log(f"{out} already holds {epoch} epoch(s), {elapsed / 60:.1f} min: raise --epochs or --minutes to go on")
    while not done():
        epoch += 1
        t0 = time.perf_counter()
        losses = _epoch(model, optimizer, targets, train_frames, cfg, rng, device, epoch, elapsed, budget)
        miou = evaluate(model, targets.spec, val_frames, ontology, device).miou() if val_frames else float("nan")
        seconds = time.perf_counter() - t0
        elapsed += seconds
        history.append({"epoch": epoch, "loss": float(np.mean(losses)), "val_miou": miou, "seconds": seconds,
                        "steps": len(losses)})
        last = _checkpoint(model, optimizer, targets, cfg, rng, epoch, elapsed, history, train_frames, val_frames)
        save_checkpoint(out, last)
        total = f"/{cfg.epochs}" if cfg.epochs is not None else ""
        val = f"{miou:.3f}" if np.isfinite(miou) else "-"
        log(f"epoch {epoch}{total}  loss {history.last('loss'):.4f}  held-out mIoU {val}  "
            f"{seconds:.1f} s  ({elapsed / 60:.1f} min)  saved {out}")
    return last or {}


def _epoch(model: torch.nn.Module, optimizer: torch.optim.Optimizer, targets: _Targets,
           train_frames: list[LabelledFrame], cfg: TrainConfig, rng: np.random.Generator, device: torch.device,
           epoch: int, elapsed: float, budget: float) -> list[float]:
    """One epoch (the ``epoch``-th, ``elapsed`` seconds trained before it): every training frame
    once, in random crops, batch by batch; stops early when the time ``budget`` ends. Returns
    each step's loss."""
    t0 = time.perf_counter()
    spec, channels = targets.spec, INPUT_CONFIGS[cfg.config]
    w_t = torch.from_numpy(targets.weights).to(device)
    g_mean, g_std = ((torch.tensor(targets.gauss[0], device=device), torch.tensor(targets.gauss[1], device=device))
                     if targets.gauss else (None, None))
    width = min(cfg.crop_width, train_frames[0].images.shape[-1] // 16 * 16 or 16)
    model.train()
    jobs = [(fi, int(rng.integers(f.images.shape[-1])))
            for fi, f in enumerate(train_frames) for _ in range(math.ceil(f.images.shape[-1] / width))]
    order = rng.permutation(len(jobs))
    losses = []
    for b in range(0, len(order), cfg.batch_size):
        crops = [_crop(train_frames[jobs[j][0]], jobs[j][1], width, rng, cfg.point_dropout, channels)
                 for j in order[b:b + cfg.batch_size]]
        x = torch.from_numpy(pad_to_16(spec.normalization.apply(np.stack([c[0] for c in crops])))).to(device)
        y = torch.from_numpy(pad_to_16(np.stack([c[1] for c in crops]))).to(device)
        for group in optimizer.param_groups:
            group["lr"] = _lr(cfg, epoch - 1 + b / max(len(order), 1), elapsed + time.perf_counter() - t0, budget)
        logits, refl = model(x, return_reflectivity=True)
        loss = segmentation_loss(logits, y, w_t)
        if spec.reflectivity_head:
            loss = loss + cfg.reflectivity_weight * class_gaussian_nll(refl, y, g_mean, g_std)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        if elapsed + time.perf_counter() - t0 >= budget:
            break  # the time budget ends this epoch early
    return losses


def _checkpoint(model: torch.nn.Module, optimizer: torch.optim.Optimizer, targets: _Targets, cfg: TrainConfig,
                rng: np.random.Generator, epoch: int, elapsed: float, history: "_History",
                train_frames: list[LabelledFrame], val_frames: list[LabelledFrame]) -> dict:
    """Everything a resumed run needs to go on as if never stopped."""
    return {
        "state_dict": official_state_dict(model),  # ``module.`` keys: the official loader takes it as saved
        "model": targets.spec.to_dict(),
        "optimizer": optimizer.state_dict(),
        "epoch": epoch,
        "elapsed_s": elapsed,
        "rng": {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()},
        "history": list(history),
        "class_weights": targets.weights.tolist(),
        "reflectivity_classes": targets.gauss,
        "target_normalization": targets.target_norm.to_dict() if targets.target_norm else None,
        "train_config": asdict(cfg),
        "train_frames": [f.name for f in train_frames],
        "val_frames": [f.name for f in val_frames],
    }


def split_frames(frames: list[LabelledFrame], val_frames: Optional[int],
                 previous_val: Optional[list[str]] = None) -> tuple[list[LabelledFrame], list[LabelledFrame]]:
    """(train, held out): the last ``val_frames`` labelled frames are held out (default a tenth,
    none with a single frame); a resumed run keeps the frames it held out before."""
    if previous_val is not None:
        names = set(previous_val)
        return [f for f in frames if f.name not in names], [f for f in frames if f.name in names]
    k = (len(frames) // 10 or (1 if len(frames) > 1 else 0)) if val_frames is None else val_frames
    if k < 0 or k >= len(frames):
        raise AnnotatorError(f"--val-frames {k}: want 0 to {len(frames) - 1} of the {len(frames)} labelled frames")
    return frames[: len(frames) - k], frames[len(frames) - k:]


def train_dataset(dataset: str | Path, cfg: TrainConfig, out: str | Path, *, resume: bool = False,
                  labels_dir=None, ontology: str | Ontology = "rellis", val_frames: Optional[int] = None,
                  sensor=None, log: Callable[[str], None] = print) -> dict:
    """``annotator train``: load the labelled frames of ``dataset``, split, train, checkpoint."""
    out = Path(out)
    if out.exists() and not resume:
        raise file_error(out, "exists: pass --resume to continue training it, or choose another --out")
    onto = load_ontology(ontology)
    previous = read_checkpoint(out).get("val_frames") if resume and out.exists() else None
    frames = labelled_frames(dataset, cfg.config, onto, labels_dir=labels_dir, sensor=sensor)
    train_set, val_set = split_frames(frames, val_frames, previous)
    if not train_set:
        raise file_error(dataset, "every labelled frame is held out: nothing left to train on")
    for f in train_set:
        f.prepared = None  # training reads only the images; held-out frames keep theirs for evaluation
    log(f"{len(train_set)} training frame(s), {len(val_set)} held out, config {cfg.config}, width {cfg.width}, "
        f"ontology {onto.name}")
    return train(train_set, val_set, cfg, onto, out, resume=resume, log=log)
