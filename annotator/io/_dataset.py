"""Datasets: SemanticKITTI and RELLIS-3D layouts, or a flat folder of scans. Listing is lazy."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..core.errors import file_error
from ..core.scan import Scan
from ._formats import LAYOUT_DIRS, SCAN_SUFFIXES, default_label_path, load_scan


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
        label = f.label_path if labels and f.label_path.exists() else False
        scan = load_scan(f.scan_path, self.sensor, labels=label, frame=f.recording_frame or 0)
        scan.pose = self.pose(i)
        return scan


def read_poses(path: Path, calib: Optional[Path] = None) -> np.ndarray:
    """KITTI ``poses.txt``: (F, 4, 4); with a ``calib.txt`` holding ``Tr``, poses move to the LiDAR frame."""
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise file_error(path, f"not a KITTI poses file: {exc}") from None
    if rows.shape[1] != 12:
        raise file_error(path, f"each pose line needs 12 numbers (3x4 row-major), found {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    tr = _read_tr(calib) if calib is not None and calib.exists() else None
    if tr is not None:
        poses = np.linalg.inv(tr) @ poses @ tr
    return poses


def _read_tr(calib: Path) -> Optional[np.ndarray]:
    for line in calib.read_text().splitlines():
        key, _, vals = line.partition(":")
        if key.strip() == "Tr":
            m = np.eye(4)
            m[:3, :4] = np.array(vals.split(), dtype=np.float64).reshape(3, 4)
            return m
    return None


def _scan_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)


def _sequence_frames(seq_dir: Path, seq: str, layout: str, labels_root: Optional[Path], start: int) -> list[Frame]:
    scan_dir, label_dir = LAYOUT_DIRS[layout]
    out = []
    for k, p in enumerate(_scan_files(seq_dir / scan_dir)):
        lbl_dir = (labels_root / seq if labels_root else seq_dir / label_dir)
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
    if not root.exists():
        raise file_error(root, "no such file or folder")
    if root.is_file():
        label = (labels_root / f"{root.stem}.label") if labels_root else default_label_path(root)
        frames = [Frame(0, "", root, label)]
        if root.suffix.lower() in (".pcap", ".osf"):
            from ._ouster import count_frames

            n = count_frames(root)
            frames = [Frame(k, "", root, (labels_root or root.parent) / f"{root.stem}_{k:06d}.label", recording_frame=k)
                      for k in range(n)]
        return Dataset(root, "single", frames, {}, sensor=sensor)

    seq_dirs: list[tuple[str, Path]] = []
    if (root / "sequences").is_dir():
        seq_dirs = [(d.name, d) for d in sorted((root / "sequences").iterdir()) if d.is_dir()]
    elif _detect_sequence_layout(root):
        seq_dirs = [(root.name, root)]
    else:
        seq_dirs = [(d.name, d) for d in sorted(root.iterdir()) if d.is_dir() and _detect_sequence_layout(d)]

    frames: list[Frame] = []
    poses: dict[str, np.ndarray] = {}
    layout = "flat"
    for seq, seq_dir in seq_dirs:
        seq_layout = _detect_sequence_layout(seq_dir)
        if seq_layout is None:
            continue
        layout = seq_layout
        frames += _sequence_frames(seq_dir, seq, seq_layout, labels_root, len(frames))
        if (seq_dir / "poses.txt").exists():
            poses[seq] = read_poses(seq_dir / "poses.txt", seq_dir / "calib.txt")
    if not seq_dirs:
        for k, p in enumerate(_scan_files(root)):
            label = (labels_root / f"{p.stem}.label") if labels_root else default_label_path(p)
            frames.append(Frame(k, "", p, label))
    if not frames:
        raise file_error(root, f"no scans found (looked for {', '.join(SCAN_SUFFIXES)} files and SemanticKITTI/RELLIS-3D layouts)")
    return Dataset(root, layout, frames, poses, sensor=sensor)
