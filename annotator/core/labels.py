"""SemanticKITTI ``.label`` files: uint32 per point, semantic id in the low 16 bits, instance high."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .atomic import atomic_write
from .errors import FileAccessError, file_error, open_regular_file, os_problem

SEMANTIC_MASK = np.uint32(0xFFFF)


def pack_labels(semantic: npt.ArrayLike, instance: npt.ArrayLike | None = None) -> npt.NDArray[np.uint32]:
    """Combine semantic (N,) and instance (N,) ids (each < 65536) into uint32 labels."""
    sem = np.asarray(semantic)
    if sem.size and (sem.min() < 0 or sem.max() > 0xFFFF):
        raise ValueError("semantic ids must lie in 0..65535")
    packed = sem.astype(np.uint32)
    if instance is not None:
        inst = np.asarray(instance)
        if inst.shape != sem.shape:
            raise ValueError(f"instance shape {inst.shape} differs from semantic shape {sem.shape}")
        if inst.size and (inst.min() < 0 or inst.max() > 0xFFFF):
            raise ValueError("instance ids must lie in 0..65535")
        packed |= inst.astype(np.uint32) << np.uint32(16)
    return packed


def semantic_of(labels: npt.NDArray[np.uint32]) -> npt.NDArray[np.uint32]:
    """Semantic ids (low 16 bits) of packed labels."""
    return np.asarray(labels, dtype=np.uint32) & SEMANTIC_MASK


def instance_of(labels: npt.NDArray[np.uint32]) -> npt.NDArray[np.uint32]:
    """Instance ids (high 16 bits) of packed labels."""
    return np.asarray(labels, dtype=np.uint32) >> np.uint32(16)


def read_labels(path: str | Path, num_points: int | None = None) -> npt.NDArray[np.uint32]:
    """Read a ``.label`` file; with ``num_points``, check that it matches its scan.

    Anything but a readable regular file (a folder, a FIFO, a device, a broken or looping
    symlink) is refused with a one-line ``AnnotatorError``, never a hang.
    """
    path = Path(path)
    if not os.path.lexists(path):
        raise file_error(path, "label file not found")
    with open_regular_file(path, "label file") as f:
        size = os.fstat(f.fileno()).st_size
        if size % 4:
            raise file_error(path, f"size {size} B is not a multiple of 4 (uint32 labels): truncated file?")
        if num_points is not None and size // 4 != num_points:
            raise file_error(path, f"has {size // 4} labels but its scan has {num_points} points")
        try:
            labels = np.fromfile(f, dtype="<u4")
        except OSError as exc:
            raise FileAccessError(path, os_problem(exc, "label file"), exc.errno) from None
    if labels.size != size // 4:
        raise file_error(path, f"read {labels.size} labels of the {size // 4} its size promises: changed while read?")
    return labels.astype(np.uint32, copy=False)


def write_labels(path: str | Path, labels: npt.ArrayLike) -> Path:
    """Write packed uint32 labels atomically (temp file + rename): never a half-written file."""
    arr = np.ascontiguousarray(np.asarray(labels), dtype="<u4")
    if arr.ndim != 1:
        raise ValueError(f"labels must be 1-D, got shape {arr.shape}")
    return atomic_write(path, lambda f: f.write(arr.tobytes()))
