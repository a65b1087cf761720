"""Poses for propagation: each sequence's poses.txt, or KISS-ICP odometry stored in OUT, always
reported (length, first steps) and checked against poses.txt where both exist."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

import numpy as np
import numpy.typing as npt

from ..core.atomic import atomic_write_text
from ..io import format_poses, read_poses
from ._labeler import Labeler, odometry_path


def ensure_poses(lab: Labeler, out: Path, mode: str, *, log: Callable[[str], None]) -> dict[str, dict]:
    """Make sure every sequence has poses for propagation; returns a report per sequence.

    ``mode`` ``"poses"``: poses.txt where there is one, else KISS-ICP (computed once, stored as
    OUT/sequences/XX/poses.txt); ``"kiss-icp"``: KISS-ICP for every sequence, its drift against
    poses.txt reported where the sequence has one.
    """
    from ..odometry import kiss_icp_poses

    report = {}
    for seq in lab.dataset.sequences:
        frames = [f for f in lab.dataset.frames if f.sequence == seq]
        given = lab.dataset.poses.get(seq)
        if given is not None and mode == "poses":
            report[seq or "00"] = {"source": "poses.txt", "frames": len(given)}
            continue
        path = odometry_path(out, seq)
        if path.exists():
            poses = read_poses(path)
        else:
            why = "no poses.txt" if given is None else "--odometry kiss-icp"
            log(f"sequence {seq or '00'}: {why}: KISS-ICP odometry over {len(frames)} frames...")
            scans = (lab.dataset.load(f.index, labels=False) for f in frames)
            poses = kiss_icp_poses(s.points[s.valid] for s in scans)
            atomic_write_text(path, format_poses(poses))
        entry = odometry_report(poses, given)
        report[seq or "00"] = {"source": "kiss-icp", "file": str(path), **entry}
        log(f"sequence {seq or '00'}: {describe(entry)}")
    return report


def odometry_report(poses: npt.NDArray[np.float64], truth: Optional[npt.NDArray[np.float64]] = None) -> dict:
    """Length, steps and, against ``truth`` (both (F, 4, 4), each taken relative to its first
    pose), the position error per frame and the drift per 100 m travelled."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    path = float(steps.sum())
    median = float(np.median(steps)) if len(steps) else 0.0
    out = {"frames": len(poses), "path_m": round(path, 3), "first_steps_m": [round(float(v), 3) for v in steps[:3]],
           "median_step_m": round(median, 3),
           "start_deviation": round(float(np.abs(steps[:2] - median).max() / median), 3) if median > 0 else None}
    if truth is not None:
        n = min(len(poses), len(truth))
        rel = np.linalg.inv(truth[0]) @ truth[:n]
        est = np.linalg.inv(poses[0]) @ poses[:n]
        error = np.linalg.norm(est[:, :3, 3] - rel[:, :3, 3], axis=1)
        true_steps = np.linalg.norm(np.diff(rel[:, :3, 3], axis=0), axis=1)
        out["vs_poses"] = {"max_position_error_m": round(float(error.max()), 3),
                           "mean_position_error_m": round(float(error.mean()), 3),
                           "worst_frame": int(error.argmax()),
                           "max_step_error_m": round(float(np.abs(steps[: n - 1] - true_steps).max()), 3) if n > 1 else 0.0,
                           "drift_per_100m_pct": round(100 * float(error[-1]) / max(float(true_steps.sum()), 1e-9), 2)}
    return out


def describe(entry: dict) -> str:
    """One line for the terminal."""
    steps = ", ".join(f"{v:.2f}" for v in entry["first_steps_m"])
    line = f"odometry over {entry['frames']} frames, {entry['path_m']:.1f} m, first steps {steps} m " \
           f"(median {entry['median_step_m']:.2f} m)"
    if entry.get("start_deviation") and entry["start_deviation"] > 0.2:
        line += f"; its first steps differ from the median by {100 * entry['start_deviation']:.0f} %: check the " \
                "first frames' propagated labels"
    if "vs_poses" in entry:
        v = entry["vs_poses"]
        line += f"; against poses.txt: position error max {v['max_position_error_m']:.2f} m (frame " \
                f"{v['worst_frame']}), mean {v['mean_position_error_m']:.2f} m, drift {v['drift_per_100m_pct']:.1f} % " \
                "of the distance"
    return line
