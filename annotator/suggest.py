"""Suggestions for the rest of a scan: a small model of the labels people accepted, per point.

::

    s = suggest(prepared, labels)                 # labels: (N,) uint32 of the session
    s.labels, s.confidence                        # (N,) uint32 and float32; 0 where none

1. Every point is described by ``annotator.scan_geometry.point_features`` (local shape, heights
   above the local ground, surface texture, near-range reflectivity when the scan has intensity:
   physical units, no pixels), computed once per scan.
2. A small multilayer perceptron is trained on the labelled points (each class sampled alike,
   so a person's few clicks on a small class count), with samples from other labelled scans of
   the dataset when given (``extra``: a workspace's session passes the labelled frames nearest
   it, ``Workspace.dataset_samples``) where the scan's own labels of a class are too few: a
   scan's own labels describe it best, the others fill in the classes it lacks.
3. Its class probabilities are smoothed on the range image: each pixel takes in its
   neighbours' in proportion to how alike they are (``ScanGeometry.affinity``: no mixing across
   depth jumps, curbs or changes of texture and reflectivity), labelled pixels holding their
   class (a few mean-field steps). A region next to a labelled one of the same surface follows it.

The suggestion of a point is its most probable class; its confidence that probability, less for
a point unlike every labelled sample (``SuggestConfig.novelty_scale``: the model has seen nothing
like it, whatever its softmax says). Labelled points, invalid points and classes with too few
labelled points get none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import numpy.typing as npt
from threadpoolctl import threadpool_limits

from .core.labels import semantic_of
from .prepared import PreparedScan
from .scan_geometry import ScanGeometry, mean_field


@dataclass(frozen=True)
class SuggestConfig:
    """The model and the smoothing.

    Attributes:
        hidden: units of the perceptron's two hidden layers.
        steps, batch, learning_rate: Adam steps of ``batch`` samples.
        min_class_points: a class needs this many labelled points to be suggested.
        per_class: training samples drawn per class (with replacement when it has fewer).
        smoothing_steps: mean-field steps on the range image (0: none).
        smoothing_weight: how much the neighbours count against the point's own evidence.
        blas_threads: BLAS threads for the perceptron's products (``bench/suggest.py --busy``
            compares: with another process on a core, more threads wait on each other). The
            limit holds for the whole process while a model trains; the prediction, one pass of
            larger products, keeps BLAS's own.
        novelty_scale: a point unlike every labelled sample is not confidently any of their
            classes: the confidence is multiplied by exp(-d^2 / 2 s^2), d the point's distance to
            the nearest training sample in standard deviations of the training features, s this
            scale (0: off). Chosen on RELLIS-3D 000104 and the demo (bench/effort.py).
        seed: training is deterministic for a given seed and labels.
    """

    hidden: int = 64
    steps: int = 1000
    batch: int = 1024
    learning_rate: float = 1e-2
    min_class_points: int = 10
    per_class: int = 4000
    smoothing_steps: int = 10
    smoothing_weight: float = 3.0
    novelty_scale: float = 2.0
    blas_threads: int = 1
    seed: int = 0


@dataclass(frozen=True)
class Suggestions:
    """A class and a confidence for every point (0 where there is no suggestion).

    Attributes:
        labels: (N,) uint32 semantic ids (instance 0).
        confidence: (N,) float32 in [0, 1].
        classes: the semantic ids the model knew.
    """

    labels: npt.NDArray[np.uint32]
    confidence: npt.NDArray[np.float32]
    classes: tuple[int, ...] = ()


@dataclass(frozen=True)
class TrainingSamples:
    """Feature rows and their semantic ids, e.g. from another labelled scan of the dataset."""

    features: npt.NDArray[np.float32]
    semantic: npt.NDArray[np.int64]
    names: tuple[str, ...]


def training_samples(prepared: PreparedScan, labels: npt.ArrayLike, *, per_class: int = 2000,
                     seed: int = 0) -> TrainingSamples:
    """Up to ``per_class`` labelled points of each class of a scan, as training rows for another scan."""
    features = ScanGeometry.of(prepared).point_features
    semantic = semantic_of(np.asarray(labels, np.uint32)).astype(np.int64)
    idx = _balanced(semantic, prepared.scan.valid & (semantic > 0), per_class, np.random.default_rng(seed),
                    replace=False)
    return TrainingSamples(features.values[idx], semantic[idx], features.names)


def suggest(prepared: PreparedScan, labels: npt.ArrayLike, config: SuggestConfig = SuggestConfig(), *,
            extra: tuple[TrainingSamples, ...] = ()) -> Suggestions:
    """Suggestions for the unlabelled valid points of a scan from its labelled ones (and ``extra``)."""
    labels = np.asarray(labels, np.uint32)
    n = len(prepared.scan)
    none = Suggestions(np.zeros(n, np.uint32), np.zeros(n, np.float32))
    features = ScanGeometry.of(prepared).point_features
    semantic = semantic_of(labels).astype(np.int64)
    valid = prepared.scan.valid
    rows, targets = [features.values], [semantic]
    for sample in extra:
        if sample.names == features.names:  # features of another kind of scan (no intensity) do not mix
            rows.append(sample.features)
            targets.append(sample.semantic)
    x_all, y_all = np.concatenate(rows), np.concatenate(targets)
    own = np.zeros(len(y_all), bool)
    own[:n] = valid
    pool = (own | (np.arange(len(y_all)) >= n)) & (y_all > 0)
    counts = np.bincount(y_all[pool], minlength=1)
    classes = np.flatnonzero(counts >= config.min_class_points)
    classes = classes[classes > 0]
    if len(classes) < 2:
        return none
    rng = np.random.default_rng(config.seed)
    if len(y_all) > n:  # other scans' rows only top up what this scan's labels lack
        train = _topped_up(y_all, pool & np.isin(y_all, classes), n, config.per_class, rng)
    else:
        train = _balanced(y_all, pool & np.isin(y_all, classes), config.per_class, rng, replace=True)
    index = np.searchsorted(classes, y_all[train])
    todo = np.flatnonzero(valid & (semantic == 0))
    if not len(todo):
        return Suggestions(none.labels, none.confidence, tuple(int(c) for c in classes))
    model = _fit(x_all[train], index, len(classes), config)
    probs = np.zeros((n, len(classes)), np.float32)
    probs[todo] = model(features.values[todo])
    labelled = valid & np.isin(semantic, classes)
    probs[labelled, np.searchsorted(classes, semantic[labelled])] = 1.0
    if config.smoothing_steps:
        probs[todo] = _smoothed(prepared, probs, labelled, config)[todo]
    out_labels, confidence = none.labels.copy(), none.confidence.copy()
    out_labels[todo] = classes[probs[todo].argmax(axis=1)].astype(np.uint32)
    confidence[todo] = probs[todo].max(axis=1)
    if config.novelty_scale > 0:
        confidence[todo] *= np.exp(-0.5 * (_novelty(x_all[train], features.values[todo]) / config.novelty_scale) ** 2)
    return Suggestions(out_labels, confidence, tuple(int(c) for c in classes))


def majority_class(suggested: npt.ArrayLike, points: npt.ArrayLike) -> Optional[int]:
    """The semantic id suggested for more than half of ``points`` (indices or an (N,) bool mask
    into ``suggested``, (N,) suggested ids as ``Suggestions.labels``), or None: no class has them."""
    picked = np.asarray(suggested, np.uint32)[np.asarray(points)]
    if not picked.size:
        return None
    votes = np.bincount(semantic_of(picked).astype(np.int64))
    votes[0] = 0
    best = int(votes.argmax())
    return best if votes[best] > 0.5 * picked.size else None


def warm_up(prepared: PreparedScan) -> None:
    """Compute now, off a person's path, what the first ``suggest`` call of a scan would otherwise
    wait for: its features and affinities (once per scan)."""
    geometry = ScanGeometry.of(prepared)
    geometry.point_features  # noqa: B018 - computed once per scan
    geometry.affinity  # noqa: B018


NOVELTY_ROWS = 4000


def _novelty(train: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(M,) distance of each query row to its nearest training row, in units of the training
    rows' standard deviation per feature (open3d's k-d tree)."""
    import open3d.core as o3c

    mean, scale = train.mean(axis=0), train.std(axis=0) + 1e-6
    rows = np.unique(train, axis=0)
    rows = rows[np.random.default_rng(0).permutation(len(rows))[:NOVELTY_ROWS]]  # a few thousand answer alike
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(((rows - mean) / scale).astype(np.float32)))
    nns.knn_index()
    _, d2 = nns.knn_search(o3c.Tensor(((query - mean) / scale).astype(np.float32)), 1)
    return np.sqrt(d2.numpy()[:, 0])


def _balanced(semantic: np.ndarray, eligible: np.ndarray, per_class: int, rng: np.random.Generator, *,
              replace: bool) -> npt.NDArray[np.int64]:
    """Indices of up to ``per_class`` eligible rows of each class (exactly that many with ``replace``)."""
    out = []
    for c in np.unique(semantic[eligible]):
        members = np.flatnonzero(eligible & (semantic == c))
        k = per_class if replace else min(per_class, len(members))
        out.append(rng.choice(members, k, replace=replace or k > len(members)))
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def _topped_up(semantic: np.ndarray, eligible: np.ndarray, own: int, per_class: int, rng: np.random.Generator
               ) -> npt.NDArray[np.int64]:
    """``per_class`` eligible rows of each class: the scan's own (the first ``own`` rows) first, up
    to ``per_class`` of them, the rest drawn from the other scans' rows (from its own again when
    there are none): a scan's own labels describe it best, the others fill in what it lacks."""
    out = []
    for c in np.unique(semantic[eligible]):
        members = np.flatnonzero(eligible & (semantic == c))
        mine, others = members[members < own], members[members >= own]
        k = min(len(mine), per_class)
        picked = [rng.choice(mine, k, replace=False)]
        if k < per_class:
            picked.append(rng.choice(others if len(others) else mine, per_class - k, replace=True))
        out.append(np.concatenate(picked))
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def _fit(x: np.ndarray, y: np.ndarray, classes: int, config: SuggestConfig):
    """A (F -> hidden -> hidden -> classes) ReLU perceptron on standardised features, trained with
    Adam (torch's update, L2 weight decay) on the cross-entropy of ``batch`` samples a step;
    returns ``predict(x) -> (M, classes) float32`` probabilities.

    In numpy, gradients by hand: at this size each step is a dozen small products, and numpy
    calls cost a fraction of an autograd step's overhead (and no torch import on first use).
    ``config.blas_threads`` (1): more threads for products this small spin against whatever
    else holds the cores (SAM encoding a scan)."""
    rng = np.random.default_rng(config.seed)
    mean, scale = x.mean(axis=0), x.std(axis=0) + 1e-6
    xs = ((x - mean) / scale).astype(np.float32)
    sizes = (x.shape[1], config.hidden, config.hidden, classes)
    parts = []  # w1, b1, w2, b2, w3, b3 in torch.nn.Linear's initial ranges
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / np.sqrt(fan_in)
        parts += [rng.uniform(-bound, bound, (fan_in, fan_out)), rng.uniform(-bound, bound, fan_out)]
    flat = np.concatenate([p.ravel() for p in parts]).astype(np.float32)
    pieces = np.split(flat, np.cumsum([p.size for p in parts])[:-1])
    params = [piece.reshape(p.shape) for piece, p in zip(pieces, parts)]  # views of flat
    batch = min(config.batch, len(xs))
    with threadpool_limits(config.blas_threads, user_api="blas"):
        _train(flat, params, xs, y, batch, config, rng)

    def predict(rows: np.ndarray) -> np.ndarray:
        return _forward(params, ((rows - mean) / scale).astype(np.float32))[2]

    return predict


def _train(flat: np.ndarray, params: list, xs: np.ndarray, y: np.ndarray, batch: int, config: SuggestConfig,
           rng: np.random.Generator) -> None:
    """``config.steps`` Adam steps on ``flat`` (``params`` are views of it) in place, ``batch`` rows a step."""
    avg_grad, avg_square = np.zeros_like(flat), np.zeros_like(flat)  # Adam's moments, one array for all parameters
    for step in range(1, config.steps + 1):
        pick = rng.integers(0, len(xs), batch)
        g = np.concatenate([part.ravel() for part in _gradients(params, xs[pick], y[pick])])
        g += 1e-4 * flat  # weight decay
        avg_grad *= 0.9
        avg_grad += 0.1 * g
        avg_square *= 0.999
        avg_square += 0.001 * g * g
        step_size = config.learning_rate / (1 - 0.9 ** step)
        flat -= step_size * avg_grad / (np.sqrt(avg_square / (1 - 0.999 ** step)) + 1e-8)  # the views in params too


def _gradients(params: list, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
    """The gradients of the mean cross-entropy of rows ``x`` with classes ``y`` by each parameter."""
    h1, h2, d3 = _forward(params, x)
    _, _, w2, _, w3, _ = params
    d3[np.arange(len(y)), y] -= 1.0  # at the logits: softmax - one-hot
    d3 /= len(y)
    d2 = (d3 @ w3.T) * (h2 > 0)
    d1 = (d2 @ w2.T) * (h1 > 0)
    ones = np.ones(len(y), x.dtype)  # ones @ d: the column sums as one product (d.sum(0) is slower at this size)
    return x.T @ d1, ones @ d1, h1.T @ d2, ones @ d2, h2.T @ d3, ones @ d3


def _forward(params: list, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The perceptron's two hidden activations and its softmax probabilities for rows ``x``."""
    w1, b1, w2, b2, w3, b3 = params
    h1 = np.maximum(x @ w1 + b1, 0)
    h2 = np.maximum(h1 @ w2 + b2, 0)
    z = h2 @ w3 + b3
    z -= z.max(axis=1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=1, keepdims=True)
    return h1, h2, z


def _smoothed(prepared: PreparedScan, probs: np.ndarray, labelled: np.ndarray, config: SuggestConfig) -> np.ndarray:
    """(N, K) probabilities after mean-field steps on the range image (see the module docstring);
    points hidden behind a pixel's owner keep their own."""
    proj = prepared.projection
    filled = proj.filled
    owner = np.where(filled, proj.owner, 0)
    q = np.where(filled[..., None], probs[owner], 0.0).astype(np.float32)
    q = mean_field(q, ScanGeometry.of(prepared).affinity, steps=config.smoothing_steps,
                   weight=config.smoothing_weight, clamp=filled & labelled[owner])
    out = probs.copy()
    own = proj.is_owner
    out[own] = q[proj.pixel_row[own], proj.pixel_col[own]]
    return out
