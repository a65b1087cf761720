"""Batch auto-labelling of a dataset: pre-labels per scan, propagation across frames, on one
machine or spread with Ray.

One pipeline, two passes, the same code whoever runs it::

    run = Autolabel("/data/sequences", out="/data/auto", config=AutolabelConfig(propagate=5))
    summary = run.run(engine="local", workers=2)

1. *Keyframes*: every frame when ``propagate`` is 0; else every ``propagate``-th frame of a
   sequence and every frame a person has labelled. Each gets its person labels (never
   changed), and pre-labels in its unlabelled points: zero-shot proposals
   (``annotator.proposals``) and/or a trained model (``annotator.prelabel``). With both, each
   cluster takes the model's majority class when it holds over half its points (one class per
   object, an instance id per thing) and the ground keeps the model's per-point classes: on the
   synthetic sequence (seed 3, a model trained on seed 0) mIoU 0.742 model alone, 0.775 with
   proposals; the majority over the ground too gave 0.519 (``bench/autolabel.py --model``).
2. *Propagated frames* (the others): labels carried from the nearer keyframes, in world
   coordinates (the sequence's poses, or KISS-ICP's): ``annotator.propagation.propagate``.

Every frame writes, atomically and in this order, ``NAME.source`` (uint8 per point: 0 none,
1 person, 2 propagated, 3 model, 4 proposal), ``NAME.confidence`` (float16 in [0, 1]) and
last ``NAME.label`` (SemanticKITTI), under ``OUT/sequences/XX/labels/``; a frame whose label
file exists is done, so ``resume`` after a kill redoes only the frame that was in flight.

``Labeler`` is the unit of work: a callable class that opens the dataset and its models once,
then labels the frames of each batch it is handed. The local engine runs it in-process or in
a process pool; the Ray engine hands it to ``ray.data.Dataset.map_batches`` unchanged, on the
cluster ``RAY_ADDRESS`` names or on a local one. Ray workers write into ``OUT`` themselves, so
on a cluster ``OUT`` and the dataset must be on a shared file system.
"""

from __future__ import annotations

import bisect
import json
import os
import sys
import time
from collections import Counter, OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import numpy.typing as npt

from .core.atomic import atomic_write, atomic_write_text
from .core.errors import AnnotatorError
from .core.labels import instance_of, pack_labels, read_labels, semantic_of, write_labels
from .core.ontology import load_ontology
from .io import Dataset, Frame, format_poses, open_dataset, read_poses
from .prepared import PreparedScan, check_preset, default_preset
from .propagation import PropagationConfig, keyframe_points, propagate_scan

SOURCE_NONE, SOURCE_PERSON, SOURCE_PROPAGATED, SOURCE_MODEL, SOURCE_PROPOSAL = 0, 1, 2, 3, 4
SOURCE_NAMES = {SOURCE_NONE: "none", SOURCE_PERSON: "person", SOURCE_PROPAGATED: "propagated",
                SOURCE_MODEL: "model", SOURCE_PROPOSAL: "proposal"}


@dataclass(frozen=True)
class AutolabelConfig:
    """What auto-labelling does.

    Attributes:
        proposals: pre-label keyframes with zero-shot proposals (ground + clusters).
        sam: trim the proposals with SAM click + box (slow: about 6 s a scan on 2 cores).
        model: a pre-label model (``annotator train`` / ``export-onnx``), or None.
        propagate: keyframe spacing K; 0 labels every frame on its own.
        propagation: how labels are carried (``annotator.propagation.PropagationConfig``).
        ontology: class ids of the ground guess and of the summary's class names.
        preset: pseudo-RGB channels SAM sees; None: each scan's ``annotator.prepared.default_preset``.
        threads: onnxruntime / torch threads per worker.
    """

    proposals: bool = True
    sam: bool = True
    model: Optional[str] = None
    propagate: int = 0
    propagation: PropagationConfig = PropagationConfig()
    ontology: str = "rellis"
    preset: Optional[str] = None
    threads: int = 1

    def __post_init__(self) -> None:
        if self.propagate < 0:
            raise AnnotatorError(f"--propagate {self.propagate}: must be 0 (off) or a keyframe spacing >= 1")
        p = self.propagation
        if not (p.gate_m >= 0 and p.gate_rel >= 0 and p.consensus_gate >= 1 and p.consensus_k >= 1):
            raise AnnotatorError("propagation gates must be >= 0, the consensus gate >= 1 and k >= 1")
        if self.threads < 1:
            raise AnnotatorError(f"threads {self.threads}: must be at least 1")
        if self.preset is not None:
            check_preset(self.preset)
        if not (self.proposals or self.model or self.propagate):
            raise AnnotatorError("nothing to do: enable proposals, give a model or propagate labels")


@dataclass
class FrameLabels:
    """The outcome for one frame: (N,) packed labels, source codes and confidences."""

    labels: npt.NDArray[np.uint32]
    source: npt.NDArray[np.uint8]
    confidence: npt.NDArray[np.float16]


def output_paths(out: Path, frame: Frame) -> tuple[Path, Path, Path]:
    """(labels, source, confidence) files of ``frame`` under ``out``."""
    label = out / frame.export_path
    return label, label.with_suffix(".source"), label.with_suffix(".confidence")


def odometry_path(out: Path, sequence: str) -> Path:
    """Where the KISS-ICP poses of a sequence without poses.txt are stored: OUT/sequences/XX/poses.txt."""
    return out / "sequences" / (sequence or "00") / "poses.txt"


def keyframes(dataset: Dataset, person: set[int], propagate: int) -> list[int]:
    """Frames labelled on their own: all (``propagate`` 0), else every K-th of a sequence and the person-labelled."""
    if propagate == 0:
        return list(range(len(dataset)))
    return [f.index for f in dataset.frames if f.seq_index % propagate == 0 or f.index in person]


class Labeler:
    """Labels frames of one dataset into ``out``; made once per worker (Ray's callable-class form).

    Args:
        dataset: the dataset folder (as ``annotator autolabel`` gets it).
        out: output folder.
        config: what to do.
        labels_dir: where person labels live (default: beside the scans).
        sensor: sensor profile name or file (default: detected).
    """

    def __init__(self, dataset: str, out: str, config: AutolabelConfig, labels_dir: Optional[str] = None,
                 sensor: Optional[str] = None) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", str(config.threads))
        self.dataset = open_dataset(dataset, sensor, labels_dir=labels_dir)
        self.out = Path(out)
        self.config = config
        self.ontology = load_ontology(config.ontology)
        self._segmenter = None
        self._model = None
        self._odometry: dict[str, Optional[npt.NDArray[np.float64]]] = {}
        self._keys: Optional[dict[str, list[tuple[int, int]]]] = None
        self._key_points: OrderedDict = OrderedDict()  # keyframe -> (world points, labels), the last few

    # -- the Ray / pool entry point -----------------------------------------------------
    def __call__(self, batch: dict[str, npt.NDArray]) -> dict[str, npt.NDArray]:
        """Label the frames ``batch["index"]`` (``batch["stage"]``: 0 keyframe, 1 propagated); returns their status."""
        indices, stages = np.asarray(batch["index"]), np.asarray(batch["stage"])
        status, seconds = [], []
        for i, stage in zip(indices.tolist(), stages.tolist()):
            t0 = time.perf_counter()
            status.append(self.run_frame(int(i), int(stage)))
            seconds.append(time.perf_counter() - t0)
        return {"index": indices, "status": np.array(status, dtype=object), "seconds": np.array(seconds)}

    def run_frame(self, i: int, stage: int) -> str:
        """Label and write frame ``i``; returns "ok" or the one-line reason it was skipped."""
        try:
            result = self.keyframe(i) if stage == 0 else self.propagated(i)
            self.write(i, result)
            return "ok"
        except AnnotatorError as exc:
            return str(exc)
        except Exception as exc:  # a bug or a broken file: the run goes on, the summary says which
            return f"{self.dataset.frames[i].scan_path}: {type(exc).__name__}: {exc}"

    # -- the two kinds of frame ---------------------------------------------------------
    def pose(self, i: int) -> Optional[npt.NDArray[np.float64]]:
        """Frame ``i``'s pose: the dataset's (poses.txt), else the KISS-ICP one ``Autolabel`` stored in OUT."""
        pose = self.dataset.pose(i)
        if pose is not None:
            return pose
        frame = self.dataset.frames[i]
        if frame.sequence not in self._odometry:
            path = odometry_path(self.out, frame.sequence)
            self._odometry[frame.sequence] = read_poses(path) if path.exists() else None
        poses = self._odometry[frame.sequence]
        return poses[frame.seq_index] if poses is not None and frame.seq_index < len(poses) else None

    def person_labels(self, i: int, num_points: int) -> Optional[npt.NDArray[np.uint32]]:
        path = self.dataset.frames[i].label_path
        return read_labels(path, num_points) if path.exists() else None

    def keyframe(self, i: int) -> FrameLabels:
        """Person labels, with model and/or proposal pre-labels in the points they leave unlabelled."""
        scan = self.dataset.load(i, labels=False)
        n = len(scan)
        labels = np.zeros(n, np.uint32)
        source = np.zeros(n, np.uint8)
        confidence = np.zeros(n, np.float16)
        person = self.person_labels(i, n)
        prepared = PreparedScan(scan)
        model_labels = None
        if self.config.model:
            model_labels, model_conf = self.model.predict_with_confidence(prepared)
            free = model_labels != 0
            labels[free], source[free], confidence[free] = model_labels[free], SOURCE_MODEL, model_conf[free]
        if self.config.proposals:  # instance ids above the person's, so no two objects share one
            first = int(instance_of(person).max(initial=0)) if person is not None else 0
            self._add_proposals(prepared, labels, source, confidence, model_labels, first)
        if person is not None:
            mine = semantic_of(person) != 0
            labels[mine], source[mine], confidence[mine] = person[mine], SOURCE_PERSON, 1.0
        return FrameLabels(labels, source, confidence)

    def _add_proposals(self, prepared: PreparedScan, labels, source, confidence, model_labels,
                       first_instance: int) -> None:
        from .proposals import ProposalConfig, propose

        segmenter = self.segmenter if self.config.sam else None
        preset = self.config.preset or default_preset(prepared.scan)
        proposals = propose(prepared, segmenter, ProposalConfig(preset=preset), ontology=self.ontology)
        instance = first_instance
        for p in proposals:
            idx = p.indices
            semantic = p.semantic
            if model_labels is not None:
                if p.kind == "ground":  # the ground holds several classes (grass, mud, asphalt): the model's stay
                    continue
                inside = semantic_of(model_labels[idx])
                inside = inside[inside != 0]
                if not inside.size:
                    continue
                votes = np.bincount(inside)
                if votes.max() < 0.5 * inside.size:  # no clear majority: a mixed cluster keeps the model's labels
                    continue
                semantic = int(votes.argmax())  # a cluster takes the model's majority class: one class per object
            is_stuff = p.kind == "ground" or self.ontology.is_stuff(semantic)
            if not is_stuff:
                instance += 1
            labels[idx] = pack_labels(np.full(len(idx), semantic), np.full(len(idx), 0 if is_stuff else instance))
            source[idx] = SOURCE_PROPOSAL
            confidence[idx] = p.score

    def propagated(self, i: int) -> FrameLabels:
        """Labels carried from the nearer keyframes of the sequence (person labels win)."""
        frame = self.dataset.frames[i]
        scan = self.dataset.load(i, labels=False)
        scan.pose = self.pose(i)
        n = len(scan)
        if scan.pose is None:
            raise AnnotatorError(f"{frame.scan_path}: no pose for this frame (poses.txt or KISS-ICP's)")
        keys = [key for key in map(self._keyframe_points, self._nearest_keyframes(frame)) if key is not None]
        labels, conf = propagate_scan(keys, scan.points, scan.valid, scan.pose, self.config.propagation)
        confidence = conf.astype(np.float16)
        valid = scan.valid
        source = np.where(labels != 0, SOURCE_PROPAGATED, SOURCE_NONE).astype(np.uint8)
        todo = valid & (labels == 0)
        if self.config.model and todo.any():  # what no keyframe reaches: the model's guess
            model_labels, model_conf = self.model.predict_with_confidence(PreparedScan(scan))
            fill = todo & (model_labels != 0)
            labels[fill], source[fill], confidence[fill] = model_labels[fill], SOURCE_MODEL, model_conf[fill]
        person = self.person_labels(i, n)
        if person is not None:
            mine = semantic_of(person) != 0
            labels[mine], source[mine], confidence[mine] = person[mine], SOURCE_PERSON, 1.0
        return FrameLabels(labels, source, confidence)

    def _keyframe_points(self, k: int) -> Optional[tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]]:
        """(world points, labels) of keyframe ``k``'s labelled points, None without a pose; the frames
        between two keyframes all read them, so the last few are kept."""
        if k not in self._key_points:
            scan = self.dataset.load(k, labels=False)
            pose = self.pose(k)
            entry = None
            if pose is not None:
                labels = read_labels(output_paths(self.out, self.dataset.frames[k])[0], len(scan))
                entry = keyframe_points(scan.points, scan.valid, labels, pose)
            self._key_points[k] = entry
            while len(self._key_points) > 3:
                self._key_points.popitem(last=False)
        return self._key_points[k]

    def _nearest_keyframes(self, frame: Frame) -> list[int]:
        """The sequence's keyframes just before and after ``frame`` that have output, nearer first."""
        if self._keys is None:  # per sequence, keyframes sorted by position: found by bisection, not a scan
            self._keys = {}
            person = self.person_frames()
            for k in keyframes(self.dataset, person, self.config.propagate):
                f = self.dataset.frames[k]
                self._keys.setdefault(f.sequence, []).append((f.seq_index, k))
            for entries in self._keys.values():
                entries.sort()
        entries = self._keys.get(frame.sequence, [])
        at = bisect.bisect_left(entries, (frame.seq_index, -1))
        before = entries[max(0, at - 1): at]
        after = [e for e in entries[at: at + 2] if e[0] > frame.seq_index][:1]
        near = [k for _, k in sorted(before + after, key=lambda e: abs(e[0] - frame.seq_index))]
        return [k for k in near if output_paths(self.out, self.dataset.frames[k])[0].exists()]

    def person_frames(self) -> set[int]:
        """Frames with labels a person made (label files where person labels are read)."""
        return {f.index for f in self.dataset.frames if f.label_path.exists()}

    # -- models, made on first use in each worker ---------------------------------------
    @property
    def segmenter(self):
        if self._segmenter is None:
            from .segmenter import SamSegmenter, SegmenterConfig

            self._segmenter = SamSegmenter(SegmenterConfig(threads=self.config.threads))
        return self._segmenter

    @property
    def model(self):
        if self._model is None:
            from .prelabel import Prelabeler

            self._model = Prelabeler(self.config.model, threads=self.config.threads)
        return self._model

    # -- output -------------------------------------------------------------------------
    def write(self, i: int, result: FrameLabels) -> None:
        """Write a frame's source, confidence and, last, labels (each atomically)."""
        label, source, confidence = output_paths(self.out, self.dataset.frames[i])
        atomic_write(source, lambda f: f.write(result.source.astype(np.uint8).tobytes()))
        atomic_write(confidence, lambda f: f.write(result.confidence.astype("<f2").tobytes()))
        write_labels(label, result.labels)


class Autolabel:
    """One auto-labelling run over a dataset (``annotator autolabel``).

    Args:
        dataset: dataset folder; out: output folder; config: what to do.
        labels_dir: where person labels live (default beside the scans).
        sensor: sensor profile.
        resume: skip frames whose labels are already in ``out`` (default); False redoes all.
    """

    def __init__(self, dataset: str | Path, out: str | Path, config: AutolabelConfig = AutolabelConfig(), *,
                 labels_dir: "str | Path | None" = None, sensor: Optional[str] = None, resume: bool = True) -> None:
        self.args = (str(dataset), str(out), config, str(labels_dir) if labels_dir else None, sensor)
        self.labeler = Labeler(*self.args)  # the main process's: plans, and labels when in-process
        self.out = Path(out)
        self.config = config
        self.resume = resume
        if self.out.exists() and not self.out.is_dir():
            raise AnnotatorError(f"{self.out}: --out is a file, not a folder")
        if self.out.resolve() == Path(dataset).resolve():
            raise AnnotatorError(f"{self.out}: --out must not be the dataset folder (its labels are the truth)")

    def plan(self) -> tuple[list[int], list[int]]:
        """(keyframes, propagated frames) still to do."""
        lab = self.labeler
        keys = keyframes(lab.dataset, lab.person_frames(), self.config.propagate)
        rest = sorted(set(range(len(lab.dataset))) - set(keys))
        done = (lambda i: output_paths(self.out, lab.dataset.frames[i])[0].exists()) if self.resume else (lambda i: False)
        return [i for i in keys if not done(i)], [i for i in rest if not done(i)]

    def ensure_poses(self) -> list[str]:
        """Compute (KISS-ICP) and store in OUT the poses of every sequence without poses.txt; returns those sequences."""
        from .odometry import kiss_icp_poses

        lab = self.labeler
        made = []
        for seq in lab.dataset.sequences:
            frames = [f for f in lab.dataset.frames if f.sequence == seq]
            if lab.dataset.pose(frames[0].index) is not None or odometry_path(self.out, seq).exists():
                continue
            scans = (lab.dataset.load(f.index, labels=False) for f in frames)
            poses = kiss_icp_poses(s.points[s.valid] for s in scans)
            atomic_write_text(odometry_path(self.out, seq), format_poses(poses))
            made.append(seq)
        return made

    def run(self, *, engine: str = "local", workers: int = 1, progress: bool = True) -> dict:
        """Label every frame still to do; returns (and writes as ``autolabel_summary.json``) the summary."""
        if engine not in ("local", "ray"):
            raise AnnotatorError(f"--engine {engine}: want local or ray")
        if workers < 1:
            raise AnnotatorError(f"--workers {workers}: must be at least 1")
        t0 = time.perf_counter()
        keys, rest = self.plan()
        if rest:
            self.ensure_poses()
        total = len(keys) + len(rest)
        bar = _Progress(total, enabled=progress)
        results: dict[int, str] = {}
        for stage, frames in ((0, keys), (1, rest)):  # propagation reads the keyframes' output
            if not frames:
                continue
            for i, status in self._run_stage(engine, workers, stage, frames):
                results[i] = status
                bar.step()
        bar.close()
        return self._summary(results, time.perf_counter() - t0, engine, workers)

    def _run_stage(self, engine: str, workers: int, stage: int, frames: list[int]):
        if engine == "ray":
            yield from _run_ray(self.args, stage, frames, workers)
        elif workers == 1:
            for i in frames:
                yield i, self.labeler.run_frame(i, stage)
        else:
            from concurrent.futures import ProcessPoolExecutor
            import multiprocessing

            ctx = multiprocessing.get_context("spawn")  # onnxruntime and torch do not survive fork
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_pool_init, initargs=self.args) as pool:
                for i, status in zip(frames, pool.map(_pool_run, frames, [stage] * len(frames))):
                    yield i, status

    def _summary(self, results: dict[int, str], seconds: float, engine: str, workers: int) -> dict:
        lab = self.labeler
        counts: Counter = Counter()
        sources: Counter = Counter()
        for i, status in results.items():
            if status != "ok":
                continue
            label, source, _ = output_paths(self.out, lab.dataset.frames[i])
            ids, n = np.unique(semantic_of(read_labels(label)), return_counts=True)
            counts.update({lab.ontology.labels.get(int(k), str(int(k))): int(c) for k, c in zip(ids, n)})
            codes, m = np.unique(np.fromfile(source, np.uint8), return_counts=True)
            sources.update({SOURCE_NAMES.get(int(k), str(int(k))): int(c) for k, c in zip(codes, m)})
        skipped = {lab.dataset.frames[i].name: status for i, status in results.items() if status != "ok"}
        summary = {
            "scans": len(lab.dataset), "labelled": sum(s == "ok" for s in results.values()),
            "already_done": len(lab.dataset) - len(results), "skipped": skipped,
            "seconds": round(seconds, 2),
            "scans_per_minute": round(60 * len(results) / seconds, 2) if seconds > 0 and results else None,
            "engine": engine, "workers": workers, "config": asdict(self.config),
            "points_per_class": dict(sorted(counts.items())), "points_per_source": dict(sorted(sources.items())),
        }
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out / "autolabel_summary.json", json.dumps(summary, indent=1) + "\n")
        return summary


_POOL_LABELER: Optional[Labeler] = None


def _pool_init(*args) -> None:
    global _POOL_LABELER
    _POOL_LABELER = Labeler(*args)


def _pool_run(i: int, stage: int) -> str:
    assert _POOL_LABELER is not None
    return _POOL_LABELER.run_frame(i, stage)


def _run_ray(args: tuple, stage: int, frames: list[int], workers: int):
    """The frames through ``ray.data``'s ``map_batches`` with ``Labeler`` as the callable class."""
    try:
        import ray
    except ImportError:
        raise AnnotatorError("--engine ray needs Ray: pip install 'lidar-annotator[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS"), include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    items = ray.data.from_items([{"index": i, "stage": stage} for i in frames])
    done = items.map_batches(Labeler, fn_constructor_args=args, batch_size=1, concurrency=workers,
                             num_cpus=1)
    for row in done.iter_rows():
        yield int(row["index"]), str(row["status"])


class _Progress:
    """A one-line progress bar on stderr: frames done, rate, ETA."""

    def __init__(self, total: int, *, enabled: bool) -> None:
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        self.enabled = enabled and total > 0

    def step(self) -> None:
        self.done += 1
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        width = 30
        filled = int(width * self.done / self.total)
        sys.stderr.write(f"\rautolabel [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} "
                         f"{rate * 60:.1f} scans/min, ETA {eta:.0f} s ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
