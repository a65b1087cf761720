"""The unit of auto-labelling work: ``Labeler`` labels frames of one dataset into an output
folder, the same object in-process, in a process pool or as a Ray actor (see ``annotator.batch``)."""

from __future__ import annotations

import bisect
import json
import os
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import numpy.typing as npt

from ..core.atomic import atomic_write
from ..core.errors import AnnotatorError
from ..core.labels import read_labels, semantic_of, write_labels
from ..core.ontology import load_ontology
from ..io import Dataset, Frame, open_dataset, read_poses
from ..prepared import PreparedScan, check_preset, default_preset
from ..propagation import PropagationConfig, keyframe_points, propagate_scan

SOURCE_NONE, SOURCE_PERSON, SOURCE_PROPAGATED, SOURCE_MODEL, SOURCE_PROPOSAL = 0, 1, 2, 3, 4
# How a model's labels make a frame's (a keyframe's pre-labels, what is carried between frames): raised when
# a change makes the same configuration with a model label otherwise, so no run resumes into a mix of both.
MODEL_RULES = 2
SOURCE_NAMES = {SOURCE_NONE: "none", SOURCE_PERSON: "person", SOURCE_PROPAGATED: "propagated",
                SOURCE_MODEL: "model", SOURCE_PROPOSAL: "proposal"}


@dataclass(frozen=True)
class AutolabelConfig:
    """What auto-labelling does.

    Attributes:
        proposals: pre-label keyframes with zero-shot proposals (ground + clusters).
        sam: trim the proposals with SAM click + box (slow: about 6 s a scan on 2 cores); not with
            a model, whose labels name the clusters (``bench/RESULTS.md``, "One pre-label rule").
        model: a pre-label model (``annotator train`` / ``export-onnx``), or None.
        propagate: keyframe spacing K; 0 labels every frame on its own.
        propagation: how labels are carried (``annotator.propagation.PropagationConfig``).
        ontology: class ids of the ground guess and of the summary's class names.
        preset: pseudo-RGB channels SAM sees; None: each scan's ``annotator.prepared.default_preset``.
        threads: onnxruntime / torch threads per worker (no effect on the labels).
        odometry: ``"poses"``: each sequence's poses.txt, KISS-ICP where there is none;
            ``"kiss-icp"``: KISS-ICP for every sequence, its drift against poses.txt reported
            where there is one.
    """

    proposals: bool = True
    sam: bool = True
    model: Optional[str] = None
    propagate: int = 0
    propagation: PropagationConfig = PropagationConfig()
    ontology: str = "rellis"
    preset: Optional[str] = None
    threads: int = 1
    odometry: str = "poses"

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
        if self.odometry not in ("poses", "kiss-icp"):
            raise AnnotatorError(f"--odometry {self.odometry}: want poses or kiss-icp")
        if not (self.proposals or self.model or self.propagate):
            raise AnnotatorError("nothing to do: enable proposals, give a model or propagate labels")


    def labels_key(self) -> dict:
        """The settings that decide the labels (a resumed run must match them): all but ``threads``."""
        return {k: v for k, v in asdict(self).items() if k != "threads"}


@dataclass
class FrameLabels:
    """The outcome for one frame: (N,) packed labels, source codes and confidences, and how many
    valid points were left void and why (``void``: reason -> points)."""

    labels: npt.NDArray[np.uint32]
    source: npt.NDArray[np.uint8]
    confidence: npt.NDArray[np.float16]
    void: dict = field(default_factory=dict)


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
        """Label the frames ``batch["index"]`` (``batch["stage"]``: 0 keyframe, 1 propagated); returns
        their status, the void points by reason (JSON) and seconds."""
        indices, stages = np.asarray(batch["index"]), np.asarray(batch["stage"])
        status, void, seconds = [], [], []
        for i, stage in zip(indices.tolist(), stages.tolist()):
            t0 = time.perf_counter()
            result = self.run_frame(int(i), int(stage))
            status.append(result[0])
            void.append(json.dumps(result[1]))
            seconds.append(time.perf_counter() - t0)
        return {"index": indices, "status": np.array(status, dtype=object), "void": np.array(void, dtype=object),
                "seconds": np.array(seconds)}

    def run_frame(self, i: int, stage: int) -> tuple[str, dict]:
        """Label and write frame ``i``; returns ("ok" or the one-line reason it failed, void points by reason)."""
        try:
            result = self.keyframe(i) if stage == 0 else self.propagated(i)
            self.write(i, result)
            return "ok", result.void
        except AnnotatorError as exc:
            return str(exc), {}
        except Exception as exc:  # a bug or a broken file: the run goes on, the summary says which
            return f"{self.dataset.frames[i].scan_path}: {type(exc).__name__}: {exc}", {}

    # -- the two kinds of frame ---------------------------------------------------------
    def pose(self, i: int) -> Optional[npt.NDArray[np.float64]]:
        """Frame ``i``'s pose: the dataset's (poses.txt), else (or with ``odometry="kiss-icp"`` first)
        the KISS-ICP one ``Autolabel`` stored in OUT."""
        pose = self.dataset.pose(i)
        if pose is not None and self.config.odometry == "poses":
            return pose
        frame = self.dataset.frames[i]
        if frame.sequence not in self._odometry:
            path = odometry_path(self.out, frame.sequence)
            self._odometry[frame.sequence] = read_poses(path) if path.exists() else None
        poses = self._odometry[frame.sequence]
        return poses[frame.seq_index] if poses is not None and frame.seq_index < len(poses) else pose

    def person_labels(self, i: int, num_points: int) -> Optional[npt.NDArray[np.uint32]]:
        path = self.dataset.frames[i].label_path
        return read_labels(path, num_points) if path.exists() else None

    def keyframe(self, i: int) -> FrameLabels:
        """Person labels, with model and/or proposal pre-labels in the valid points they leave
        unlabelled (none at all when a person labelled every valid point)."""
        scan = self.dataset.load(i, labels=False)
        n = len(scan)
        out = FrameLabels(np.zeros(n, np.uint32), np.zeros(n, np.uint8), np.zeros(n, np.float16))
        person = self.person_labels(i, n)
        mine = semantic_of(person) != 0 if person is not None else np.zeros(n, bool)
        if (scan.valid & ~mine).any():
            self._prelabel(PreparedScan(scan), out, person, mine)
        if person is not None:
            out.labels[mine], out.source[mine], out.confidence[mine] = person[mine], SOURCE_PERSON, 1.0
        left = scan.valid & (semantic_of(out.labels) == 0)
        out.void["no pre-label"] = int(left.sum()) - sum(out.void.values())
        return out

    def _prelabel(self, prepared: PreparedScan, out: FrameLabels, kept: Optional[npt.NDArray[np.uint32]],
                  mine: npt.NDArray[np.bool_]) -> None:
        """Model and/or proposal pre-labels into ``out``: the keyframe's rule, also used for what
        propagation leaves on a frame between. ``mine``: points the caller overwrites with
        ``kept`` (person or carried labels); proposals leave them out, and their instance ids
        follow ``kept``'s."""
        model_labels = None
        if self.config.model:
            model_labels, model_conf = self.model.predict_with_confidence(prepared)
            free = model_labels != 0
            out.labels[free], out.source[free], out.confidence[free] = model_labels[free], SOURCE_MODEL, model_conf[free]
        if self.config.proposals:
            self._add_proposals(prepared, out, model_labels, kept, mine)

    def _add_proposals(self, prepared: PreparedScan, out: FrameLabels, model_labels,
                       kept: Optional[npt.NDArray[np.uint32]], mine: npt.NDArray[np.bool_]) -> None:
        """Proposals of the points not in ``mine`` (SAM skips clusters a person labelled): with a
        model, its clusters named by the model (``named_by_model``; the ground keeps the model's
        per-point classes), else as ``annotator.proposals`` names them (the ground's regions by
        the ontology's smooth and rough ground classes, clusters unknown). Instance ids follow
        ``kept``'s in ``mine``; what has no class stays void."""
        from ..proposals import ProposalConfig, named_by_model, prelabels, propose

        segmenter = self.segmenter if self.config.sam and model_labels is None else None  # a model names them
        preset = self.config.preset or default_preset(prepared.scan)
        proposals = propose(prepared, segmenter, ProposalConfig(preset=preset), ontology=self.ontology, exclude=mine)
        if model_labels is not None:
            proposals = named_by_model(proposals, model_labels)
        for p in proposals:
            if not p.semantic:
                reason = "ground, class not known" if p.kind == "ground" else "clusters, class not known"
                out.void[reason] = out.void.get(reason, 0) + int((out.labels[p.indices] == 0).sum())
        named = [p for p in proposals if p.semantic]
        base = np.where(mine, kept, 0).astype(np.uint32) if kept is not None else np.zeros(len(out.labels), np.uint32)
        labels = prelabels(named, base, self.ontology)
        for p in named:
            out.labels[p.indices] = labels[p.indices]
            out.source[p.indices] = SOURCE_PROPOSAL
            out.confidence[p.indices] = p.score

    def propagated(self, i: int) -> FrameLabels:
        """Labels carried from the nearer keyframes of the sequence (person labels win); with a model,
        what they do not reach gets the pre-labels a keyframe gets (``_prelabel``: the model's, and
        with proposals its clusters named by it), made on this frame (``_keyframe_points``: with a
        model only a keyframe's person labels are carried)."""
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
        source = np.where(semantic_of(labels) != 0, SOURCE_PROPAGATED, SOURCE_NONE).astype(np.uint8)
        todo = valid & (labels == 0)
        if self.config.model and todo.any():  # what no keyframe reaches: the pre-labels a keyframe gets
            guess = FrameLabels(np.zeros(n, np.uint32), np.zeros(n, np.uint8), np.zeros(n, np.float16))
            self._prelabel(PreparedScan(scan), guess, labels, ~todo)
            fill = todo & (guess.labels != 0)
            labels[fill], source[fill], confidence[fill] = guess.labels[fill], guess.source[fill], guess.confidence[fill]
        person = self.person_labels(i, n)
        if person is not None:
            mine = semantic_of(person) != 0
            labels[mine], source[mine], confidence[mine] = person[mine], SOURCE_PERSON, 1.0
        void = {"not reached from a keyframe": int((valid & (semantic_of(labels) == 0)).sum())}
        return FrameLabels(labels, source, confidence, void)

    def _keyframe_points(self, k: int) -> Optional[tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]]:
        """(world points, labels) of keyframe ``k``'s labelled points, None without a pose; the frames
        between two keyframes all read them, so the last few are kept.

        With a model, only the person's labels are carried: the machine's pre-labels (the model's,
        and the proposals it named) are made on each frame itself, since carried from another
        frame they add propagation's errors to their own (bench/RESULTS.md, "A model's labels
        between keyframes" and "One pre-label rule"). Without a model the proposals' labels are
        carried."""
        if k not in self._key_points:
            scan = self.dataset.load(k, labels=False)
            pose = self.pose(k)
            entry = None
            if pose is not None:
                label_path, source_path, _ = output_paths(self.out, self.dataset.frames[k])
                labels = read_labels(label_path, len(scan))
                if self.config.model:
                    labels[np.fromfile(source_path, np.uint8) != SOURCE_PERSON] = 0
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
            from ..segmenter import SamSegmenter, SegmenterConfig

            self._segmenter = SamSegmenter(SegmenterConfig(threads=self.config.threads))
        return self._segmenter

    @property
    def model(self):
        if self._model is None:
            from ..prelabel import Prelabeler

            self._model = Prelabeler(self.config.model, threads=self.config.threads)
        return self._model

    # -- output -------------------------------------------------------------------------
    def write(self, i: int, result: FrameLabels) -> None:
        """Write a frame's source, confidence and, last, labels (each atomically)."""
        label, source, confidence = output_paths(self.out, self.dataset.frames[i])
        atomic_write(source, lambda f: f.write(result.source.astype(np.uint8).tobytes()))
        atomic_write(confidence, lambda f: f.write(result.confidence.astype("<f2").tobytes()))
        write_labels(label, result.labels)

