"""Training exports that the trainers people use load as they are: SemanticKITTI-layout scans and
labels, the data config that goes with them, mmdetection3d's info files and dataset config, and a
benchmark-style ``predictions/`` tree; the same code for ``annotator export`` and the app's button.

    plan = plan_export(dataset, parse_split(["train=00:0-23", "valid=00:24-29"], dataset.sequences))
    summary = export(dataset, labels_of, ontology, "/data/export", split=...)   # streams frame by frame

What a consumer finds (each rule from its own loading code, REFERENCE.md section 7):

- ``sequences/SS/velodyne/NNNNNN.bin`` (float32 x, y, z, intensity) holds only the points the
  sensor profile counts valid: no (0, 0, 0) no-returns, which SalsaNext's ``laserscan.py``
  projects to NaN pixel indices. ``labels/NNNNNN.label`` follows the same points, and
  ``point_index/NNNNNN.index`` (uint32) gives each one's position in the original scan file.
  ``scans=False`` writes labels alone, in the original file order, for use beside the original scans.
- Names every SemanticKITTI reader accepts: two-digit sequence folders (the official readers
  format ``int(seq)`` with ``%02d``) and six-digit frame names; a sequence is renumbered when its
  names are not already so (a pcap's ``street_000002``, a flat folder's), or when a split cuts it
  into frame ranges (each range its own sequence). ``export_frames.csv`` maps every exported
  frame back to its scan.
- The data config (semantic-kitti.yaml schema, ``name: kitti``, the parser SalsaNext loads) always
  has ``train``, ``valid`` and ``test`` lists.
- ``mmdet3d``: ``semantickitti_infos_{train,val,test}.pkl``, ``mmdet3d_dataset.py`` (the dataset
  settings: classes, ``seg_label_mapping`` with unlabelled as the last index, ``max_label``,
  ``ignore_index``) and ``mmdet3d_classes.py`` (a dataset class with the ontology's classes),
  what mmdetection3d needs to read this ontology's ids right.
- ``with_confidence``: ``source/NNNNNN.source`` (uint8, ``annotator.batch`` codes),
  ``confidence/NNNNNN.confidence`` and ``weight/NNNNNN.weight`` (float32 per point: 1 for a
  person's labels, the confidence for machine labels, 0 for unlabelled points).

Every label file is checked (count against its scan, ids against the ontology) and written to
a staging folder inside ``out`` (or a temp zip beside it); only when every frame passed are the
files moved into place, so a failure leaves ``out`` as it was. Memory stays at one frame.
"""

from __future__ import annotations

import csv
import io
import os
import pickle
import re
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np
import numpy.typing as npt

from .core.errors import AnnotatorError, FileAccessError, os_problem
from .core.labels import semantic_of
from .core.ontology import Ontology
from .io import Dataset, Frame
from .prepared import PreparedScan

LabelsOf = Callable[[int], Optional[npt.NDArray[np.uint32]]]  # frame index -> labels, or None when unlabelled
# frame index -> (source codes uint8, confidence float) per point, or None (person labels: confidence 1)
SourcesOf = Callable[[int], Optional[tuple[npt.NDArray[np.uint8], npt.NDArray[np.floating]]]]
SPLITS = ("train", "valid", "test")
MMDET3D_SPLIT = {"train": "train", "valid": "val", "test": "test"}  # mmdetection3d's file names
SOURCE_PERSON = 1  # the code of annotator.batch (one layer up: not imported)


# -- splits and names -----------------------------------------------------------------------
@dataclass(frozen=True)
class Piece:
    """A dataset sequence, or the frames ``first``..``last`` (positions in it, inclusive) of one."""

    sequence: str
    first: int = 0
    last: Optional[int] = None

    @property
    def whole(self) -> bool:
        return self.first == 0 and self.last is None

    def holds(self, frame: Frame) -> bool:
        return frame.sequence == self.sequence and self.first <= frame.seq_index and (
            self.last is None or frame.seq_index <= self.last)

    def __str__(self) -> str:
        return self.sequence if self.whole else f"{self.sequence}:{self.first}-{'' if self.last is None else self.last}"


Split = dict[str, list[Piece]]


def parse_split(values: list[str], sequences: list[str]) -> Split:
    """``["train=00,01", "valid=02"]`` or ``["train=00:0-23", "val=00:24-"]`` -> {split: pieces}.

    Names are ``train``, ``valid`` (``val`` accepted) and ``test``; a piece is a sequence or a
    frame range of one (positions in the sequence, inclusive; ``24-`` runs to its end).
    """
    split: Split = {}
    for value in values:
        name, sep, spec = value.partition("=")
        if not sep or not name or not spec:
            raise AnnotatorError(f"--split {value!r}: want NAME=SEQ[:FIRST-LAST][,...], e.g. train=00,01 or "
                                 "train=00:0-99 valid=00:100-")
        name = {"val": "valid"}.get(name, name)
        if name not in SPLITS:
            raise AnnotatorError(f"--split {value!r}: the split is train, valid (or val) or test, not {name!r}")
        pieces = [_piece(value, s.strip(), sequences) for s in spec.split(",") if s.strip()]
        split.setdefault(name, []).extend(p for p in pieces if p not in split.get(name, []))
    return split


def _piece(value: str, text: str, sequences: list[str]) -> Piece:
    seq, colon, frames = text.partition(":")
    if seq not in sequences:
        have = ", ".join(s or "(flat folder: 00)" for s in sequences)
        if not (seq == "00" and sequences == [""]):
            raise AnnotatorError(f"--split {value!r}: no sequence {seq} (have {have})")
        seq = ""
    if not colon:
        return Piece(seq)
    first, dash, last = frames.partition("-")
    try:
        piece = Piece(seq, int(first or 0), int(last) if last else None)
    except ValueError:
        raise AnnotatorError(f"--split {value!r}: frame range {frames!r} is not FIRST-LAST (whole numbers)") from None
    if not dash or piece.first < 0 or (piece.last is not None and piece.last < piece.first):
        raise AnnotatorError(f"--split {value!r}: frame range {frames!r} is not FIRST-LAST with FIRST <= LAST")
    return piece


@dataclass(frozen=True)
class ExportFrame:
    """One dataset frame as the export names it: ``sequences/{sequence}/labels/{name}.label``."""

    frame: Frame
    sequence: str
    name: str

    def path(self, folder: str, suffix: str) -> str:
        return f"sequences/{self.sequence}/{folder}/{self.name}{suffix}"


@dataclass(frozen=True)
class ExportPlan:
    """Which frames go where, and the split by export sequence ids.

    Attributes:
        frames: every frame the export may hold, in dataset order.
        split: split name -> export sequence ids (all three names always present).
        left_out: frames of a split sequence outside every one of its ranges.
        default_split: True when no split was given (every sequence in train and valid).
    """

    frames: list[ExportFrame]
    split: dict[str, list[str]]
    left_out: int = 0
    default_split: bool = False


def plan_export(dataset: Dataset, split: Optional[Split] = None) -> ExportPlan:
    """Export names for ``dataset`` under ``split`` (None: every sequence in train and valid;
    sequence names stand for whole sequences)."""
    split = {name: [p if isinstance(p, Piece) else Piece(p) for p in pieces] for name, pieces in (split or {}).items()}
    pieces = _pieces(dataset, split)
    keep_ids = all(p.whole for p in pieces) and _numeric_ids([p.sequence for p in pieces])
    frames, left_out = [], 0
    seq_id = {}
    for k, piece in enumerate(pieces):
        seq_id[piece] = f"{int(piece.sequence or 0):02d}" if keep_ids else f"{k:02d}"
        members = [f for f in dataset.frames if piece.holds(f)]
        names = [f.name for f in members]
        keep_names = all(len(n) == 6 and n.isdigit() for n in names) and len(set(names)) == len(names)
        frames += [ExportFrame(f, seq_id[piece], f.name if keep_names else f"{j:06d}") for j, f in enumerate(members)]
    if split:
        covered = {ef.frame.index for ef in frames}
        named = {p.sequence for p in pieces}
        left_out = sum(1 for f in dataset.frames if f.sequence in named and f.index not in covered)
        frames.sort(key=lambda ef: ef.frame.index)
        ids = {name: [seq_id[p] for p in split.get(name, [])] for name in SPLITS}
    else:
        every = [seq_id[p] for p in pieces]
        ids = {"train": every, "valid": list(every), "test": []}
    return ExportPlan(frames, ids, left_out, default_split=not split)


def _pieces(dataset: Dataset, split: Optional[Split]) -> list[Piece]:
    """The export sequences: each piece a split names (ranges of one sequence disjoint), then
    every sequence no split names, whole."""
    pieces: list[Piece] = []
    for name in SPLITS:
        pieces += [p for p in (split or {}).get(name, []) if p not in pieces]
    for a in pieces:
        for b in pieces:
            if a is not b and a.sequence == b.sequence and _overlap(a, b):
                raise AnnotatorError(f"--split: {a} and {b} share frames; give ranges that do not overlap")
    named = {p.sequence for p in pieces}
    pieces += [Piece(s) for s in dataset.sequences if s not in named]
    return pieces


def _overlap(a: Piece, b: Piece) -> bool:
    inf = float("inf")
    return max(a.first, b.first) <= min(inf if a.last is None else a.last, inf if b.last is None else b.last)


def _numeric_ids(sequences: list[str]) -> bool:
    """Sequence names that keep their meaning as two-digit ids (``00``, ``08``, RELLIS ``00000``)."""
    if sequences == [""]:
        return True
    ids = [int(s) for s in sequences if s.isdigit()]
    return len(ids) == len(sequences) and len(set(ids)) == len(ids) and max(ids) < 100


# -- one frame --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExportOptions:
    """What an export writes.

    Attributes:
        split: the data config's split (None: every sequence in train and valid, with a warning).
        submission: benchmark layout (``predictions/``, every frame, unlabelled ones 0, no scans).
        as_zip: one zip file (with folder entries) instead of a folder.
        stats: per-channel mean/std in the data config (``sensor``: ``img_means``, ``img_stds``).
        scans: the scans as ``velodyne/*.bin`` (valid points only) with labels to match; False:
            labels alone, in the original scans' point order.
        mmdet3d: also mmdetection3d's info pickles and dataset config.
        with_confidence: also per-point source, confidence and weight files.
    """

    split: Optional[Split] = None
    submission: bool = False
    as_zip: bool = False
    stats: bool = True
    scans: bool = True
    mmdet3d: bool = False
    with_confidence: bool = False

    def __post_init__(self) -> None:
        if self.submission and (self.mmdet3d or self.with_confidence or self.split):
            raise AnnotatorError("--submission writes predictions only: no --format mmdet3d, --with-confidence "
                                 "or --split with it")
        if self.mmdet3d and not self.scans:
            raise AnnotatorError("--format mmdet3d reads the scans from the export: drop --no-scans")

    @property
    def filtered(self) -> bool:
        """Whether labels follow the exported (valid) points rather than the original file."""
        return self.scans and not self.submission


def _checked(ef: ExportFrame, labels: npt.ArrayLike, n: int, known: npt.NDArray[np.bool_],
             ontology: Optional[Ontology]) -> npt.NDArray[np.uint32]:
    labels = np.asarray(labels, np.uint32)
    if labels.shape != (n,):
        raise AnnotatorError(f"{ef.frame.name}: {labels.size} labels for a scan of {n} points; not exported")
    sem = semantic_of(labels)
    bad = np.unique(sem[~known[sem]])
    if bad.size:
        raise AnnotatorError(f"{ef.frame.name}: class ids {bad[:8].tolist()} are not in the "
                             f"{ontology.name if ontology else ''} ontology; not exported")
    return labels


def _known_ids(ontology: Optional[Ontology]) -> npt.NDArray[np.bool_]:
    known = np.zeros(0x10000, bool)
    known[list(ontology.labels) if ontology is not None else slice(None)] = True
    return known


def _weights(labels, sources) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """(source, confidence, weight) per point: labelled points without a source file are a person's."""
    labelled = semantic_of(labels) != 0
    if sources is None:
        source = np.where(labelled, SOURCE_PERSON, 0).astype(np.uint8)
        confidence = labelled.astype(np.float32)
    else:
        source, confidence = np.asarray(sources[0], np.uint8), np.asarray(sources[1], np.float32)
        if source.shape != labels.shape or confidence.shape != labels.shape:
            raise AnnotatorError(f"source/confidence files hold {source.size}/{confidence.size} values for "
                                 f"{labels.size} labels")
    weight = np.where(labelled, np.where(source == SOURCE_PERSON, 1.0, np.clip(confidence, 0, 1)), 0.0)
    return source, confidence, weight.astype(np.float32)


@dataclass
class _Totals:
    """What the export gathers over its frames: class counts, channel sums, mmdet3d records."""

    counts: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0x10000, np.int64))
    sums: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(5))
    squares: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(5))
    n: int = 0
    records: dict[str, list[dict]] = field(default_factory=dict)
    rows: list[list] = field(default_factory=list)
    dropped_points: int = 0

    def add_channels(self, points: npt.NDArray[np.float32], intensity: npt.NDArray[np.float32]) -> None:
        pts = points.astype(np.float64)
        values = np.column_stack([np.linalg.norm(pts, axis=1), pts, intensity.astype(np.float64)])
        self.sums += values.sum(axis=0)
        self.squares += (values ** 2).sum(axis=0)
        self.n += len(values)

    def stats(self) -> dict:
        if self.n == 0:
            raise AnnotatorError("no valid points to compute channel statistics from")
        mean = self.sums / self.n
        std = np.sqrt(np.maximum(self.squares / self.n - mean ** 2, 0.0))
        return {"channels": ["range", "x", "y", "z", "intensity"], "img_means": [round(float(v), 6) for v in mean],
                "img_stds": [round(float(v), 6) for v in std]}


def frame_files(dataset: Dataset, ef: ExportFrame, labels, opts: ExportOptions, totals: _Totals,
                ontology: Optional[Ontology], sources=None) -> list[tuple[str, bytes]]:
    """The files of one exported frame (checked), its counts and records added to ``totals``."""
    scan = dataset.load(ef.frame.index, labels=False)
    n = len(scan)
    if labels is None:  # a submission's unlabelled frame
        labels = np.zeros(n, np.uint32)
    labels = _checked(ef, labels, n, _known_ids(ontology), ontology)
    keep = scan.valid if opts.filtered else np.ones(n, bool)
    kept = labels[keep]
    folder = "predictions" if opts.submission else "labels"
    files = [(ef.path(folder, ".label"), kept.astype("<u4").tobytes())]
    totals.counts += np.bincount(semantic_of(kept), minlength=0x10000)
    totals.dropped_points += int(n - keep.sum())
    if opts.stats or opts.filtered:
        intensity = PreparedScan(scan).stored_intensity()  # mapped when the profile has a cross-sensor map
        if opts.stats:
            totals.add_channels(scan.points[scan.valid], intensity[scan.valid])
        if opts.filtered:
            records = np.column_stack([scan.points[keep], intensity[keep]]).astype("<f4")
            files.append((ef.path("velodyne", ".bin"), records.tobytes()))
            files.append((ef.path("point_index", ".index"), np.flatnonzero(keep).astype("<u4").tobytes()))
    if opts.with_confidence:
        source, confidence, weight = (a[keep] for a in _weights(labels, sources))
        files += [(ef.path("source", ".source"), source.astype(np.uint8).tobytes()),
                  (ef.path("confidence", ".confidence"), confidence.astype("<f4").tobytes()),
                  (ef.path("weight", ".weight"), weight.astype("<f4").tobytes())]
    totals.rows.append([ef.sequence, ef.name, ef.frame.sequence, ef.frame.name, str(ef.frame.scan_path),
                        "" if ef.frame.recording_frame is None else ef.frame.recording_frame, n, int(keep.sum())])
    return files

# -- where the files go ---------------------------------------------------------------------
class _FolderSink:
    """Files staged in a hidden folder inside ``out``, moved into place by ``commit``."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self._made_out = not out.exists()
        try:
            out.mkdir(parents=True, exist_ok=True)
            self.stage = Path(tempfile.mkdtemp(prefix=".annotator-export-", dir=out))
        except OSError as exc:
            raise FileAccessError(out, os_problem(exc, "output folder"), exc.errno) from None
        self.paths: list[str] = []

    def add(self, path: str, data: bytes) -> None:
        target = self.stage / path
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        except OSError as exc:
            raise FileAccessError(self.out / path, os_problem(exc, "export file"), exc.errno) from None
        self.paths.append(path)

    def commit(self) -> None:
        try:
            for path in self.paths:
                (self.out / path).parent.mkdir(parents=True, exist_ok=True)
                with open(self.stage / path, "rb+") as f:
                    os.fsync(f.fileno())
                os.replace(self.stage / path, self.out / path)
        except OSError as exc:
            raise FileAccessError(self.out / path, os_problem(exc, "export file"), exc.errno) from None
        finally:
            shutil.rmtree(self.stage, ignore_errors=True)

    def abort(self) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)
        if self._made_out:
            try:
                self.out.rmdir()
            except OSError:
                pass


class _ZipSink:
    """A zip written to a temp file beside ``out``, with every folder entry, renamed by ``commit``."""

    def __init__(self, out: Path) -> None:
        self.out = out
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
        except OSError as exc:
            raise FileAccessError(out, os_problem(exc, "zip file"), exc.errno) from None
        os.close(fd)
        self.tmp = Path(tmp)
        self.zf = zipfile.ZipFile(self.tmp, "w", zipfile.ZIP_DEFLATED)
        self.paths: list[str] = []

    def add(self, path: str, data: bytes) -> None:
        try:
            self.zf.writestr(path, data)
        except OSError as exc:
            self.abort()
            raise FileAccessError(self.out, os_problem(exc, "zip file"), exc.errno) from None
        self.paths.append(path)

    def commit(self) -> None:
        for folder in folders_of(self.paths):
            self.zf.writestr(zipfile.ZipInfo(folder), b"")
        self.zf.close()
        try:
            os.chmod(self.tmp, 0o666 & ~_umask())
            os.replace(self.tmp, self.out)
        except OSError as exc:
            self.tmp.unlink(missing_ok=True)
            raise FileAccessError(self.out, os_problem(exc, "zip file"), exc.errno) from None

    def abort(self) -> None:
        try:
            self.zf.close()
        except (OSError, ValueError):
            pass
        self.tmp.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def folders_of(paths: Iterable[str]) -> list[str]:
    """Every folder above the files, parents first (``sequences/``, ``sequences/00/``, ...)."""
    folders = set()
    for path in paths:
        parts = path.split("/")[:-1]
        for k in range(1, len(parts) + 1):
            folders.add("/".join(parts[:k]) + "/")
    return sorted(folders, key=lambda f: (f.count("/"), f))


def check_output(out: str | Path, dataset: Dataset, plan: ExportPlan, *, protect: Iterable[Path] = (),
                 as_zip: bool = False) -> None:
    """Refuse an ``out`` that resolves inside the dataset, or any output file that resolves onto
    one of its scans or label files (or onto ``protect``), symlinks followed."""
    out = Path(out).resolve()
    root = Path(dataset.root).resolve()
    if out == root or root in out.parents:
        raise AnnotatorError(f"{out}: --out lies inside the dataset {root}; export somewhere else")
    protected = {Path(p).resolve() for f in dataset.frames for p in (f.scan_path, f.label_path)}
    protected |= {Path(p).resolve() for p in protect}
    targets = [out] if as_zip else [out / ef.path(folder, suffix) for ef in plan.frames
                                    for folder, suffix in (("labels", ".label"), ("predictions", ".label"),
                                                           ("velodyne", ".bin"))]
    for target in targets:
        if target.resolve() in protected:
            raise AnnotatorError(f"{target}: the export would overwrite the dataset's {target.resolve()}; "
                                 "choose another --out")


# -- the data config and mmdetection3d's files ---------------------------------------------
def data_config(ontology: Ontology, counts: npt.NDArray[np.int64], split: dict[str, list[str]], *,
                stats: Optional[dict] = None) -> str:
    """A data config in the semantic-kitti.yaml schema for the exported labels (as YAML text).

    ``name`` is ``kitti`` (SalsaNext loads the parser of that name); ``ontology`` names ours.
    ``content`` holds each raw class's share of the exported points; ``color_map`` is BGR as
    that schema has it; ``learning_ignore`` is True for the ignored training ids; ``split`` has
    ``train``, ``valid`` and ``test`` (``count.py`` reads all three, SalsaNext's parser the first two).
    """
    import yaml

    total = max(1, int(counts.sum()))
    ids = sorted(ontology.labels)
    trainings = sorted(set(ontology.learning_map_inv))
    doc = {
        "name": "kitti",
        "ontology": ontology.name,
        "labels": {i: ontology.labels[i] for i in ids},
        "color_map": {i: list(ontology.colors_rgb.get(i, (0, 0, 0))[::-1]) for i in ids},
        "content": {i: round(float(counts[i]) / total, 8) for i in ids},
        "learning_map": {i: int(ontology.learning_map.get(i, 0)) for i in ids},
        "learning_map_inv": {t: int(ontology.learning_map_inv[t]) for t in trainings},
        "learning_ignore": {t: t in ontology.ignore_training_ids for t in trainings},
        "split": {name: [int(s) for s in split.get(name, [])] for name in SPLITS},
        "stuff": sorted(ontology.stuff_ids),
        "ground": sorted(ontology.ground_ids),
    }
    if stats:
        doc["sensor"] = stats
    return yaml.safe_dump(doc, sort_keys=False)


def mmdet3d_metainfo(ontology: Ontology) -> dict:
    """mmdetection3d's dataset ``metainfo`` for ``ontology``: ``classes`` (the training classes but
    the ignored), ``seg_label_mapping`` (every raw id -> 0..C-1, ignored ones -> C, unlabelled as
    the last index as mmdetection3d has it) and ``max_label`` (the largest raw id)."""
    kept = [t for t in sorted(set(ontology.learning_map_inv)) if t not in ontology.ignore_training_ids]
    index = {t: k for k, t in enumerate(kept)}
    ignore = len(kept)
    mapping = {int(raw): index.get(int(ontology.learning_map.get(raw, 0)), ignore) for raw in sorted(ontology.labels)}
    return {"classes": [ontology.training_name(t) for t in kept], "seg_label_mapping": mapping,
            "max_label": int(max(ontology.labels)), "ignore_index": ignore}


def mmdet3d_infos(records: dict[str, list[dict]], ontology: Ontology, prefix: str = "semantickitti") -> list[tuple[str, bytes]]:
    """``{prefix}_infos_{train,val,test}.pkl`` as mmdetection3d's converter writes them (every split,
    an empty one too)."""
    meta = {"DATASET": "SemanticKITTI", "ontology": ontology.name, **mmdet3d_metainfo(ontology)}
    return [(f"{prefix}_infos_{MMDET3D_SPLIT[name]}.pkl",
             pickle.dumps({"metainfo": meta, "data_list": records.get(name, [])}, protocol=4)) for name in SPLITS]


def mmdet3d_class_name(ontology: Ontology) -> str:
    """``RellisSegDataset`` for ``rellis``: the dataset class the export registers for its ontology."""
    return "".join(part.capitalize() for part in re.split(r"[^0-9A-Za-z]+", ontology.name) if part) + "SegDataset"


def mmdet3d_module(ontology: Ontology) -> str:
    """``mmdet3d_classes.py``: a ``SemanticKittiDataset`` with this ontology's classes. mmdetection3d
    takes a config's ``classes`` only as a subset of its dataset class's own, so another ontology
    needs its own class (its documented way to add a dataset)."""
    meta = mmdet3d_metainfo(ontology)
    kept = [t for t in sorted(set(ontology.learning_map_inv)) if t not in ontology.ignore_training_ids]
    palette = [list(ontology.colors_rgb.get(ontology.learning_map_inv[t], (0, 0, 0))) for t in kept]
    return "\n".join([
        f'"""mmdetection3d dataset class of the {ontology.name} ontology (written by annotator export)."""',
        "from mmdet3d.datasets import SemanticKittiDataset",
        "from mmdet3d.registry import DATASETS", "", "",
        "@DATASETS.register_module(force=True)",
        f"class {mmdet3d_class_name(ontology)}(SemanticKittiDataset):",
        f"    METAINFO = dict(classes={tuple(meta['classes'])!r}, palette={palette!r},",
        f"                    seg_valid_class_ids=tuple(range({len(kept)})), seg_all_class_ids=tuple(range({len(kept)})))",
        ""])


def mmdet3d_config(ontology: Ontology, out: Path, prefix: str = "semantickitti") -> str:
    """``mmdet3d_dataset.py``: mmdetection3d's stock SemanticKITTI dataset settings with this
    export's root, files, dataset class and ontology mapping (without them every raw id is read
    through SemanticKITTI's table)."""
    meta = mmdet3d_metainfo(ontology)
    loaders = []
    for loader, split in (("train", "train"), ("val", "valid"), ("test", "test")):
        loaders.append(f"{loader}_dataloader = dict(dataset=dict(type=dataset_type, data_root=data_root, "
                       f"ann_file='{prefix}_infos_{MMDET3D_SPLIT[split]}.pkl', metainfo=metainfo, "
                       f"ignore_index={meta['ignore_index']}))")
    return "\n".join([
        f"# mmdetection3d dataset settings for this export ({ontology.name} ontology), written by annotator export.",
        "# Use as a base of a model config (the export folder on PYTHONPATH, for its dataset class):",
        "#   _base_ = ['<this export>/mmdet3d_dataset.py', <model>, <schedule>]",
        "_base_ = ['mmdet3d::_base_/datasets/semantickitti.py']",
        "custom_imports = dict(imports=['mmdet3d_classes'], allow_failed_imports=False)",
        f"dataset_type = {mmdet3d_class_name(ontology)!r}",
        f"data_root = {str(out.resolve()) + '/'!r}",
        f"class_names = {meta['classes']!r}",
        f"labels_map = {meta['seg_label_mapping']!r}  # raw id -> class index; {meta['ignore_index']} = ignored",
        "# _delete_: replace the base's SemanticKITTI metainfo, not merge into it (its ids reach 259)",
        f"metainfo = dict(_delete_=True, classes=class_names, seg_label_mapping=labels_map, max_label={meta['max_label']})",
        *loaders, "", ])


# -- the export ---------------------------------------------------------------------------
def config_name(ontology: Ontology) -> str:
    return "semantic-kitti.yaml" if ontology.name.lower().startswith("semantic") else f"{ontology.name}.yaml"


def export(dataset: Dataset, labels_of: LabelsOf, ontology: Ontology, out: str | Path,
           options: Optional[ExportOptions] = None, *, sources_of: Optional[SourcesOf] = None,
           progress: Optional[Callable[[int, int], None]] = None, protect: Iterable[Path] = (), **kwargs) -> dict:
    """Write a checked export to ``out`` (a folder, or a zip with ``as_zip``) frame by frame; returns a summary.

    ``options`` (or its fields as keywords): see ``ExportOptions``. ``sources_of(i)``: frame i's
    per-point source and confidence for ``with_confidence``. ``progress(done, total)`` after each
    frame. ``protect``: more files no output may land on (the dataset's own labels when the labels
    come from elsewhere).
    """
    opts = options or ExportOptions(**kwargs)
    out = Path(out)
    plan = plan_export(dataset, opts.split)
    check_output(out, dataset, plan, protect=protect, as_zip=opts.as_zip)
    sink = _ZipSink(out) if opts.as_zip else _FolderSink(out)
    try:
        totals = _export_frames(dataset, plan, labels_of, ontology, opts, sink, sources_of, progress)
        if not totals.rows:
            raise AnnotatorError("no labelled frames to export")
        _export_extras(sink, plan, totals, ontology, opts, out)
    except BaseException:
        sink.abort()
        raise
    sink.commit()
    return {"frames": len(totals.rows), "out": str(out), "config": config_name(ontology), "ontology": ontology.name,
            "submission": opts.submission, "format": "mmdet3d" if opts.mmdet3d else "semantic-kitti",
            "split": plan.split, "default_split": plan.default_split, "left_out_frames": plan.left_out,
            "renamed": sum(1 for r in totals.rows if (r[2] or "00", r[3]) != (r[0], r[1])),
            "dropped_points": totals.dropped_points if opts.filtered else 0}


def _export_frames(dataset, plan, labels_of, ontology, opts, sink, sources_of, progress) -> _Totals:
    totals = _Totals()
    for k, ef in enumerate(plan.frames):
        labels = labels_of(ef.frame.index)
        if labels is not None or opts.submission:
            sources = sources_of(ef.frame.index) if (opts.with_confidence and sources_of) else None
            for path, data in frame_files(dataset, ef, labels, opts, totals, ontology, sources):
                sink.add(path, data)
            if opts.mmdet3d:
                record = {"lidar_points": {"lidar_path": ef.path("velodyne", ".bin"), "num_pts_feats": 4},
                          "pts_semantic_mask_path": ef.path("labels", ".label"), "sample_id": f"{ef.sequence}{ef.name}"}
                for name, seqs in plan.split.items():
                    if ef.sequence in seqs:
                        totals.records.setdefault(name, []).append(record)
        if progress:
            progress(k + 1, len(plan.frames))
    return totals


def _export_extras(sink, plan: ExportPlan, totals: _Totals, ontology: Ontology, opts: ExportOptions, out: Path) -> None:
    """The data config, the frame map and mmdetection3d's files, once every frame is in."""
    config = data_config(ontology, totals.counts, plan.split, stats=totals.stats() if opts.stats else None)
    sink.add(config_name(ontology), config.encode())
    if not opts.submission:
        text = io.StringIO()
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(["sequence", "name", "source_sequence", "source_name", "scan_path", "recording_frame",
                         "points", "exported_points"])
        writer.writerows(totals.rows)
        sink.add("export_frames.csv", text.getvalue().encode())
    if opts.mmdet3d:
        for path, data in mmdet3d_infos(totals.records, ontology):
            sink.add(path, data)
        sink.add("mmdet3d_dataset.py", mmdet3d_config(ontology, out).encode())
        sink.add("mmdet3d_classes.py", mmdet3d_module(ontology).encode())


# -- in memory, for the app's download button -------------------------------------------------
@dataclass(frozen=True)
class Entry:
    """One file of an export: its path inside the tree and its bytes, with the frame it belongs to."""

    path: str
    data: bytes
    frame: Optional[Frame] = None


def export_entries(dataset: Dataset, labels_of: LabelsOf, ontology: Optional[Ontology], *, submission: bool = False,
                   point_count: Optional[Callable[[int], int]] = None) -> list[Entry]:
    """The label files of an export in the original point order (no scans), each checked against
    its scan and the ontology, named as ``annotator export`` names them.

    Unlabelled frames are left out, except in a ``submission``, which needs every frame (zeros).
    ``point_count(i)`` gives frame i's number of points (default: load the scan).
    """
    count = point_count or (lambda i: len(dataset.load(i, labels=False)))
    known = _known_ids(ontology)
    folder = "predictions" if submission else "labels"
    entries = []
    for ef in plan_export(dataset).frames:
        labels = labels_of(ef.frame.index)
        if labels is None and not submission:
            continue
        n = count(ef.frame.index)
        labels = _checked(ef, np.zeros(n, np.uint32) if labels is None else labels, n, known, ontology)
        entries.append(Entry(ef.path(folder, ".label"), labels.astype("<u4").tobytes(), ef.frame))
    return entries


def zip_bytes(entries: list[Entry]) -> bytes:
    """The entries as a zip with its folder entries too (benchmark validators look for them)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for folder in folders_of(e.path for e in entries):
            zf.writestr(zipfile.ZipInfo(folder), b"")
        for e in entries:
            zf.writestr(e.path, e.data)
    return buf.getvalue()

