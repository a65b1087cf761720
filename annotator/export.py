"""Training exports: SemanticKITTI-layout labels, the data config that goes with them, a
benchmark-style ``predictions/`` tree; the same code for ``annotator export`` and the app's button.

    entries = export_entries(dataset, labels_of, ontology)      # checked: counts, ids
    write_tree(entries, "/data/export")  or  zip_bytes(entries)
    data_config(ontology, entries, split={"train": ["00"], "valid": ["01"]}, stats=channel_stats(dataset))

Every label file is checked before anything is written: its count must equal its scan's point
count and every class id must be in the ontology; a failure names the frame and the problem.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import numpy.typing as npt

from .core.atomic import atomic_write_bytes, atomic_write_text
from .core.errors import AnnotatorError
from .core.labels import semantic_of
from .core.ontology import Ontology
from .io import Dataset, Frame
from .prepared import PreparedScan

LabelsOf = Callable[[int], Optional[npt.NDArray[np.uint32]]]  # frame index -> labels, or None when unlabelled


@dataclass(frozen=True)
class Entry:
    """One file of an export: its path inside the tree and its bytes, with the frame it belongs to."""

    path: str
    data: bytes
    frame: Optional[Frame] = None


def export_path(frame: Frame, *, submission: bool = False) -> str:
    """``Frame.export_path`` (``sequences/XX/labels/NAME.label``), ``.../predictions/...`` in a submission."""
    return frame.export_path.replace("/labels/", "/predictions/", 1) if submission else frame.export_path


def export_entries(dataset: Dataset, labels_of: LabelsOf, ontology: Optional[Ontology], *, submission: bool = False,
                   point_count: Optional[Callable[[int], int]] = None) -> list[Entry]:
    """The label files of an export, each checked against its scan and the ontology.

    Unlabelled frames are left out, except in a ``submission``, which needs every frame (zeros).
    ``point_count(i)`` gives frame i's number of points (default: load the scan).
    """
    count = point_count or (lambda i: len(dataset.load(i, labels=False)))
    known = np.zeros(0x10000, bool)
    known[list(ontology.labels) if ontology is not None else slice(None)] = True
    entries = []
    for i, frame in enumerate(dataset.frames):
        labels = labels_of(i)
        n = count(i)
        if labels is None:
            if not submission:
                continue
            labels = np.zeros(n, np.uint32)
        labels = np.asarray(labels, np.uint32)
        if labels.shape != (n,):
            raise AnnotatorError(f"{frame.name}: {labels.size} labels for a scan of {n} points; not exported")
        bad = np.unique(semantic_of(labels)[~known[semantic_of(labels)]])
        if bad.size:
            raise AnnotatorError(f"{frame.name}: class ids {bad[:8].tolist()} are not in the {ontology.name} "
                                 "ontology; not exported")
        entries.append(Entry(export_path(frame, submission=submission), labels.astype("<u4").tobytes(), frame))
    return entries


def folders_of(entries: list[Entry]) -> list[str]:
    """Every folder above the entries' files, parents first (``sequences/``, ``sequences/00/``, ...)."""
    folders = set()
    for e in entries:
        parts = e.path.split("/")[:-1]
        for k in range(1, len(parts) + 1):
            folders.add("/".join(parts[:k]) + "/")
    return sorted(folders, key=lambda f: (f.count("/"), f))


def zip_bytes(entries: list[Entry]) -> bytes:
    """The entries as a zip with its folder entries too (benchmark validators look for them)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for folder in folders_of(entries):
            zf.writestr(zipfile.ZipInfo(folder), b"")
        for e in entries:
            zf.writestr(e.path, e.data)
    return buf.getvalue()


def write_tree(entries: list[Entry], out: str | Path) -> int:
    """Write the entries under ``out`` (each file atomically); returns how many."""
    out = Path(out)
    for e in entries:
        atomic_write_bytes(out / e.path, e.data)
    return len(entries)


def channel_stats(dataset: Dataset, frames: Optional[list[int]] = None) -> dict[str, list[float]]:
    """Mean and std of range, x, y, z and intensity over the valid points of ``frames``
    (the ``img_means``/``img_stds`` a range-image network normalises its inputs with)."""
    total = np.zeros(5)
    square = np.zeros(5)
    n = 0
    for i in (range(len(dataset)) if frames is None else frames):
        scan = dataset.load(i, labels=False)
        pts = scan.points[scan.valid].astype(np.float64)
        intensity = PreparedScan(scan).stored_intensity()  # mapped when the profile has a cross-sensor map
        values = np.column_stack([np.linalg.norm(pts, axis=1), pts, intensity[scan.valid].astype(np.float64)])
        total += values.sum(axis=0)
        square += (values ** 2).sum(axis=0)
        n += len(values)
    if n == 0:
        raise AnnotatorError("no valid points to compute channel statistics from")
    mean = total / n
    std = np.sqrt(np.maximum(square / n - mean ** 2, 0.0))
    return {"channels": ["range", "x", "y", "z", "intensity"], "img_means": [round(float(v), 6) for v in mean],
            "img_stds": [round(float(v), 6) for v in std]}


def data_config(ontology: Ontology, entries: list[Entry], *, split: Optional[dict[str, list[str]]] = None,
                stats: Optional[dict] = None) -> str:
    """A data config in the semantic-kitti.yaml schema for the exported labels (as YAML text).

    ``content`` holds each raw class's share of the exported points; ``color_map`` is BGR as
    that schema has it; ``learning_ignore`` is True for the ignored training ids.
    """
    import yaml

    counts = np.zeros(0x10000, np.int64)
    for e in entries:
        counts += np.bincount(semantic_of(np.frombuffer(e.data, "<u4")), minlength=0x10000)
    total = max(1, int(counts.sum()))
    ids = sorted(ontology.labels)
    trainings = sorted(set(ontology.learning_map_inv))
    doc = {
        "name": ontology.name,
        "labels": {i: ontology.labels[i] for i in ids},
        "color_map": {i: list(ontology.colors_rgb.get(i, (0, 0, 0))[::-1]) for i in ids},
        "content": {i: round(float(counts[i]) / total, 8) for i in ids},
        "learning_map": {i: int(ontology.learning_map.get(i, 0)) for i in ids},
        "learning_map_inv": {t: int(ontology.learning_map_inv[t]) for t in trainings},
        "learning_ignore": {t: t in ontology.ignore_training_ids for t in trainings},
        "split": {name: [_sequence_value(s) for s in seqs] for name, seqs in (split or {}).items()},
    }
    if stats:
        doc["sensor"] = stats
    return yaml.safe_dump(doc, sort_keys=False)


def _sequence_value(seq: str):
    return int(seq) if seq.isdigit() else seq  # semantic-kitti.yaml lists sequences as numbers


def parse_split(values: list[str], sequences: list[str]) -> dict[str, list[str]]:
    """``["train=00,01", "valid=02"]`` -> {"train": ["00", "01"], "valid": ["02"]}, sequences checked."""
    split: dict[str, list[str]] = {}
    for value in values:
        name, sep, seqs = value.partition("=")
        if not sep or not name or not seqs:
            raise AnnotatorError(f"--split {value!r}: want NAME=SEQ[,SEQ...], e.g. train=00,01")
        name = {"val": "valid"}.get(name, name)
        chosen = [s.strip() for s in seqs.split(",") if s.strip()]
        unknown = [s for s in chosen if s not in sequences]
        if unknown:
            raise AnnotatorError(f"--split {value!r}: no sequence {', '.join(unknown)} (have {', '.join(sequences)})")
        split[name] = chosen
    return split


def mmdet3d_entries(dataset: Dataset, entries: list[Entry], split: Optional[dict[str, list[str]]] = None,
                    prefix: str = "semantickitti") -> list[Entry]:
    """What mmdetection3d's ``SemanticKittiDataset`` reads beside the labels: each labelled scan as a
    KITTI ``velodyne/NAME.bin`` (float32 x, y, z, intensity; no-returns kept, so labels line up)
    and ``{prefix}_infos_{split}.pkl`` (``metainfo`` + ``data_list`` with ``lidar_points``,
    ``pts_semantic_mask_path``, ``sample_id``), as its ``create_data.py`` writes them."""
    import pickle

    out: list[Entry] = []
    by_split: dict[str, list[dict]] = {}
    split_of = {seq: name for name, seqs in (split or {}).items() for seq in seqs}
    for e in entries:
        frame = e.frame
        if frame is None:
            continue
        scan = dataset.load(frame.index, labels=False)
        records = np.zeros((len(scan), 4), np.float32)
        records[:, :3] = scan.points
        records[:, 3] = PreparedScan(scan).stored_intensity()
        seq = frame.sequence or "00"
        lidar = f"sequences/{seq}/velodyne/{frame.name}.bin"
        out.append(Entry(lidar, records.tobytes(), frame))
        by_split.setdefault(split_of.get(frame.sequence, "train"), []).append({
            "lidar_points": {"lidar_path": lidar, "num_pts_feats": 4},
            "pts_semantic_mask_path": e.path, "sample_id": f"{seq}{frame.name}"})
    for name, data_list in by_split.items():
        info = {"metainfo": {"DATASET": "SemanticKITTI"}, "data_list": data_list}
        out.append(Entry(f"{prefix}_infos_{name}.pkl", pickle.dumps(info, protocol=4)))
    return out


def export(dataset: Dataset, labels_of: LabelsOf, ontology: Ontology, out: str | Path, *, split=None,
           submission: bool = False, as_zip: bool = False, stats: bool = True, mmdet3d: bool = False) -> dict:
    """Write a checked export to ``out`` (a folder, or ``out`` as a zip); returns a summary.

    ``mmdet3d``: also the scans as KITTI ``.bin`` and mmdetection3d's info pickles (``mmdet3d_entries``).
    """
    out = Path(out)
    entries = export_entries(dataset, labels_of, ontology, submission=submission)
    if not entries:
        raise AnnotatorError("no labelled frames to export")
    labelled = [e.frame.index for e in entries if e.frame is not None]
    config = data_config(ontology, entries, split=split, stats=channel_stats(dataset, labelled) if stats else None)
    name = "semantic-kitti.yaml" if ontology.name.lower().startswith("semantic") else f"{ontology.name}.yaml"
    if mmdet3d:
        entries = entries + mmdet3d_entries(dataset, entries, split)
    if as_zip:
        entries = entries + [Entry(name, config.encode())]
        atomic_write_bytes(out, zip_bytes(entries))
    else:
        write_tree(entries, out)
        atomic_write_text(out / name, config)
    return {"frames": len(labelled), "out": str(out), "config": name, "submission": submission,
            "format": "mmdet3d" if mmdet3d else "semantic-kitti"}
