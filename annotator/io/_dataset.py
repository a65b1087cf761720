"""Datasets: SemanticKITTI and RELLIS-3D layouts, or a flat folder of scans. Listing is lazy."""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..core.errors import AnnotatorError, FileAccessError, check_regular_file, file_error, os_problem, read_regular_text
from ..core.scan import Scan
from ..core.sensors import SensorProfile
from ._formats import LAYOUT_DIRS, SCAN_SUFFIXES, default_label_path, load_scan
from ._pointfiles import _is_float


@dataclass(frozen=True)
class Frame:
    """One scan of a dataset, without its data.

    Attributes:
        index: position in the dataset (0-based, over all sequences).
        sequence: sequence name (``"00"``), or ``""`` for a flat folder.
        scan_path: the scan file.
        label_path: where its labels live (they may not exist yet).
        recording_frame: frame number inside a multi-frame recording (Ouster pcap/osf), else None.
        seq_index: position inside its sequence (the row of ``poses.txt``).
    """

    index: int
    sequence: str
    scan_path: Path
    label_path: Path
    recording_frame: Optional[int] = None
    seq_index: int = 0

    @property
    def name(self) -> str:
        """The frame's name: the stem of its label file (``000104``, ``street_000002`` for a pcap frame)."""
        return self.label_path.stem

    @property
    def export_path(self) -> str:
        """Where the frame's labels go in a SemanticKITTI-layout export: ``sequences/XX/labels/NAME.label``."""
        return f"sequences/{self.sequence or '00'}/labels/{self.name}.label"


class Dataset:
    """An ordered list of frames with their label paths and poses; scans load on demand."""

    def __init__(self, root: Path, layout: str, frames: list[Frame], poses: dict[str, np.ndarray],
                 *, sensor=None) -> None:
        self.root = root
        self.layout = layout
        self.frames = frames
        self.poses = poses
        self.sensor = sensor
        self._detected: Optional[SensorProfile] = None  # the sensor frame 0 was read with, when none is given

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Scan:
        return self.load(i)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self.load(i)

    @property
    def sequences(self) -> list[str]:
        return sorted({f.sequence for f in self.frames})

    def pose(self, i: int) -> Optional[np.ndarray]:
        """(4, 4) sensor-to-world pose of frame ``i``, or None without poses."""
        f = self.frames[i]
        poses = self.poses.get(f.sequence)
        if poses is None:
            return None
        return poses[f.seq_index] if f.seq_index < len(poses) else None

    def load(self, i: int, *, labels: bool = True) -> Scan:
        """Load frame ``i`` with its labels (when they exist) and pose."""
        f = self.frames[i]
        label = f.label_path if labels and os.path.lexists(f.label_path) else False
        first = self.frames[0]
        if self.sensor is None and self._detected is None and f is not first:
            # no sensor given: every frame gets the one frame 0 is read with, whichever loads first
            # (one grid for SAM, propagation and training, the same in every process)
            try:
                self._detected = load_scan(first.scan_path, labels=False, frame=first.recording_frame or 0).sensor
            except AnnotatorError:  # frame 0 unreadable: its own message comes when it is opened
                pass
        scan = load_scan(f.scan_path, self.sensor or self._detected, labels=label, frame=f.recording_frame or 0)
        if self.sensor is None and self._detected is None:  # frame 0 itself (or frame 0 unreadable)
            self._detected = scan.sensor
        scan.pose = self.pose(i)
        return scan


def format_poses(poses: np.ndarray) -> str:
    """KITTI ``poses.txt`` text of (F, 4, 4) poses: one row-major 3x4 matrix per line (``read_poses`` reads it)."""
    return "".join(" ".join(f"{v:.9e}" for v in p[:3].ravel()) + "\n" for p in poses)


def read_poses(path: Path, calib: Optional[Path] = None) -> np.ndarray:
    """KITTI ``poses.txt``: (F, 4, 4); with a ``calib.txt`` holding ``Tr``, poses move to the LiDAR frame."""
    rows = [line.split() for line in read_regular_text(path, "KITTI poses file").splitlines() if line.strip()]
    if not rows:
        raise file_error(path, "has no poses (expected one line of 12 numbers per frame)")
    for number, row in enumerate(rows, start=1):
        if len(row) != 12:
            raise file_error(path, f"each pose line needs 12 numbers (3x4 row-major), line {number} has {len(row)}")
    values = _numbers(path, [t for row in rows for t in row], "pose")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = values.reshape(-1, 3, 4)
    tr = _read_tr(calib) if calib is not None and os.path.lexists(calib) else None
    if tr is not None:
        poses = np.linalg.inv(tr) @ poses @ tr
    return poses


def _numbers(path: Path, tokens: list[str], what: str) -> np.ndarray:
    """float64 values of text tokens; words, NaN and inf are errors naming the file."""
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise file_error(path, f"{what} value {bad[:20]!r} is not a number") from None
    if not np.isfinite(values).all():
        raise file_error(path, f"{what} values must be finite, found {values[~np.isfinite(values)][0]}")
    return values


def _read_tr(calib: Path) -> Optional[np.ndarray]:
    """The ``Tr`` (velodyne -> camera) matrix of a KITTI ``calib.txt``, or None when it has none."""
    for line in read_regular_text(calib, "KITTI calib file").splitlines():
        key, _, vals = line.partition(":")
        if key.strip() == "Tr":
            tokens = vals.split()
            if len(tokens) != 12:
                raise file_error(calib, f"Tr needs 12 numbers (3x4 row-major), found {len(tokens)}")
            m = np.eye(4)
            m[:3, :4] = _numbers(calib, tokens, "Tr").reshape(3, 4)
            if abs(np.linalg.det(m[:3, :3])) < 1e-6:
                raise file_error(calib, "Tr has a singular rotation part: not a rigid transform")
            return m
    return None


def _scan_files(folder: Path) -> list[Path]:
    return sorted(p for p in _list_dir(folder) if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)


def _list_dir(folder: Path) -> list[Path]:
    """The entries of a folder; one that cannot be listed is an error naming it."""
    try:
        return list(folder.iterdir())
    except OSError as exc:
        raise FileAccessError(folder, os_problem(exc, "folder"), exc.errno) from None


def _sequence_frames(seq_dir: Path, seq: str, layout: str, labels_root: Optional[Path], start: int) -> list[Frame]:
    scan_dir, label_dir = LAYOUT_DIRS[layout]
    out = []
    for k, p in enumerate(_scan_files(seq_dir / scan_dir)):
        lbl_dir = (_labels_folder(labels_root, seq) if labels_root else seq_dir / label_dir)
        out.append(Frame(start + k, seq, p, lbl_dir / f"{p.stem}.label", seq_index=k))
    return out


def _detect_sequence_layout(seq_dir: Path) -> Optional[str]:
    for layout, (scan_dir, _) in LAYOUT_DIRS.items():
        if (seq_dir / scan_dir).is_dir():
            return layout
    return None


def open_dataset(path: str | Path, sensor=None, *, labels_dir: "str | Path | None" = None) -> Dataset:
    """Open a dataset folder or a single scan without loading any scan.

    Understood: a SemanticKITTI root (``sequences/XX/velodyne``), one sequence folder
    (``velodyne/`` or RELLIS ``os1_cloud_node_kitti_bin/``), a RELLIS-3D root (sequence folders),
    a flat folder of scan files, or a single scan file. ``labels_dir`` redirects where labels are
    read and written (``labels_dir/<sequence>/<stem>.label``).
    """
    root = Path(path)
    labels_root = Path(labels_dir) if labels_dir else None
    if not os.path.lexists(root):
        raise file_error(root, "no such file or folder")
    if not root.is_dir():
        check_regular_file(root, "scan")  # FIFOs, devices, broken or looping symlinks: a clear error
        label = (_labels_folder(labels_root, "") / f"{root.stem}.label") if labels_root else default_label_path(root)
        frames = [Frame(0, "", root, label)]
        if root.suffix.lower() in (".pcap", ".osf"):
            from ._ouster import count_frames

            n = count_frames(root)
            folder = _labels_folder(labels_root, "") if labels_root else root.parent
            frames = [Frame(k, "", root, folder / f"{root.stem}_{k:06d}.label", recording_frame=k)
                      for k in range(n)]
        return Dataset(root, "single", frames, {}, sensor=sensor)
    try:
        frames, poses, layout = _list_frames(root, labels_root)
    except PermissionError as exc:  # is_dir() raises it for folders we may not search
        raise FileAccessError(exc.filename or root, os_problem(exc, "folder"), exc.errno) from None
    if not frames:
        raise file_error(root, f"no scans found (looked for {', '.join(SCAN_SUFFIXES)} files and SemanticKITTI/RELLIS-3D layouts)")
    return Dataset(root, layout, frames, poses, sensor=sensor)


def _labels_folder(labels_root: Path, seq: str) -> Path:
    """Where ``--labels-dir`` keeps a sequence's labels: ``DIR/<seq>/``, or ``DIR/sequences/<seq>/labels/``
    when DIR is a SemanticKITTI-layout tree (an ``annotator autolabel`` or ``export`` output)."""
    if (labels_root / "sequences").is_dir():
        return labels_root / "sequences" / (seq or "00") / "labels"
    return labels_root / seq if seq else labels_root


def _list_frames(root: Path, labels_root: Optional[Path]) -> tuple[list[Frame], dict[str, np.ndarray], str]:
    """The frames, poses per sequence and layout name of a dataset folder."""
    seq_dirs = _sequence_dirs(root)
    frames: list[Frame] = []
    poses: dict[str, np.ndarray] = {}
    layout = "flat"
    for seq, seq_dir in seq_dirs:
        seq_layout = _detect_sequence_layout(seq_dir)
        if seq_layout is None:
            continue
        layout = seq_layout
        frames += _sequence_frames(seq_dir, seq, seq_layout, labels_root, len(frames))
        if os.path.lexists(seq_dir / "poses.txt"):
            poses[seq] = read_poses(seq_dir / "poses.txt", seq_dir / "calib.txt")
    if not seq_dirs:
        for k, p in enumerate(_scan_files(root)):
            label = (_labels_folder(labels_root, "") / f"{p.stem}.label") if labels_root else default_label_path(p)
            frames.append(Frame(k, "", p, label))
    return frames, poses, layout


def _sequence_dirs(root: Path) -> list[tuple[str, Path]]:
    """(name, folder) of each sequence under a dataset root: a SemanticKITTI root, one sequence, or RELLIS-3D."""
    if (root / "sequences").is_dir():
        return [(d.name, d) for d in sorted(_list_dir(root / "sequences")) if d.is_dir()]
    if _detect_sequence_layout(root):
        return [(root.name, root)]
    return [(d.name, d) for d in sorted(_list_dir(root)) if d.is_dir() and _detect_sequence_layout(d)]


LABEL_FILES_FOR_ONTOLOGY = 20  # label files read to tell a dataset's ontology


def labels_ontology(path: str | Path, *, labels_dir: "str | Path | None" = None,
                    default: str = "rellis") -> tuple[str, bool]:
    """(packaged ontology name, whether the labels chose it) for the dataset at ``path``: the one
    that defines every class id of its labels (``labels_dir``'s files when they have any, else the
    dataset's own; up to ``LABEL_FILES_FOR_ONTOLOGY`` of them, a file that cannot be read left
    out); ``default`` when there are none or more than one packaged ontology defines them.

    Raises:
        AnnotatorError: no packaged ontology defines them all (the caller needs an ontology file).
    """
    from ..core.errors import AnnotatorError
    from ..core.labels import read_labels, semantic_of
    from ..core.ontology import ontologies_defining

    ids: set[int] = set()
    for folder in ([labels_dir] if labels_dir else []) + [None]:
        frames = open_dataset(path, labels_dir=folder).frames
        found = (f.label_path for f in frames if f.label_path.is_file())
        for label_path in itertools.islice(found, LABEL_FILES_FOR_ONTOLOGY):
            try:
                ids |= set(np.unique(semantic_of(read_labels(label_path))).tolist())
            except AnnotatorError:
                continue
        ids.discard(0)
        if ids:
            break
    fits = ontologies_defining(ids)
    if not fits:
        raise AnnotatorError(f"{labels_dir or path}: no packaged ontology has every class id of its labels "
                             f"({sorted(ids)[:12]}); give --ontology FILE")
    return (fits[0], True) if len(fits) == 1 else (default, False)
