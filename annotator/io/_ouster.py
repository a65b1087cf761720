"""Ouster pcap / osf recordings through the optional ouster-sdk."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..core.errors import AnnotatorError, check_regular_file, file_error
from ..core.sensors import SensorProfile


def _sdk():
    try:
        from ouster.sdk import core, open_source  # noqa: F401
    except ImportError:
        raise AnnotatorError(
            "reading Ouster pcap/osf needs ouster-sdk: pip install 'lidar-annotator[ouster]'"
        ) from None
    return core, open_source


def find_metadata(path: Path) -> Optional[Path]:
    """The sensor json beside a pcap: same stem, else the longest common-prefix json in the folder."""
    same = path.with_suffix(".json")
    if same.exists():
        return same
    candidates = sorted(path.parent.glob("*.json"))
    best, best_len = None, 0
    for cand in candidates:
        n = len(_common_prefix(cand.stem, path.stem))
        if n > best_len:
            best, best_len = cand, n
    return best


def _common_prefix(a: str, b: str) -> str:
    i = 0
    while i < min(len(a), len(b)) and a[i] == b[i]:
        i += 1
    return a[:i]


def profile_from_metadata(info, name: str, path: Optional[Path] = None) -> SensorProfile:
    """A sensor profile built from the sensor's own metadata (rows, columns, beam angles)."""
    rows = int(info.format.pixels_per_column)
    cols = int(info.format.columns_per_frame)
    alts = tuple(float(a) for a in info.beam_altitude_angles)
    if not alts:
        raise file_error(path or "recording", "sensor metadata has no beam altitude angles")
    try:
        return SensorProfile(
            name=name, rows=rows, columns=cols, fov_up_deg=max(alts), fov_down_deg=min(alts),
            beam_altitudes_deg=alts, organization="row_major", intensity_scale=1.0,
            intensity_max=65535.0, vendor="ouster", description=f"{info.prod_line} from recording metadata",
        )
    except AnnotatorError as exc:
        raise file_error(path or "recording", f"sensor metadata: {exc}") from None


def count_frames(path: Path, meta: Optional[Path] = None) -> int:
    """Number of complete frames in a recording (decodes it; recordings here are small)."""
    return sum(1 for _ in _iter_frames(path, meta))


def _iter_frames(path: Path, meta: Optional[Path]):
    check_regular_file(path, "Ouster recording")
    core, open_source = _sdk()
    meta = meta or find_metadata(path)
    if meta is not None:
        check_regular_file(meta, "sensor metadata")
    kwargs = {"meta": [str(meta)]} if meta and path.suffix.lower() == ".pcap" else {}
    if path.suffix.lower() == ".pcap" and not meta:
        raise file_error(path, "no sensor metadata .json found beside the pcap: put the sensor's metadata file next to it, named like the pcap with .json")
    try:
        source = open_source(str(path), **kwargs)
    except Exception as exc:  # the sdk raises plain RuntimeErrors for unreadable files
        # the sdk's messages span several lines: one line for the CLI
        raise file_error(path, f"ouster-sdk cannot open it: {' '.join(str(exc).split())[:300]}") from None
    info = source.sensor_info[0]
    rows, cols = int(info.format.pixels_per_column), int(info.format.columns_per_frame)
    if rows <= 0 or cols <= 0:  # the sdk would raise a ValueError on the first frame
        raise file_error(meta or path, f"sensor metadata gives {rows} rows x {cols} columns per frame: "
                                       f"not a sensor's ({path.name} cannot be decoded with it)")
    frames_of = iter(source)
    while True:
        try:
            frames = next(frames_of)
        except StopIteration:
            return
        except (RuntimeError, ValueError) as exc:  # corrupt packets part way through, or metadata that do not fit
            raise file_error(path, f"ouster-sdk cannot decode it: {' '.join(str(exc).split())[:300]}") from None
        # ouster-sdk >= 0.14 yields one FrameSet (a list of per-sensor frames) per sweep.
        frame = frames if type(frames).__name__ == "LidarFrame" else frames[0]
        if frame is None:
            continue
        yield core, info, frame


def read_ouster_frame(path: Path, frame_index: int = 0, meta: Optional[Path] = None):
    """Decode one frame: returns (points (H*W,3), fields {name: (H*W,)}, info), destaggered, row-major."""
    for k, (core, info, frame) in enumerate(_iter_frames(path, meta)):
        if k != frame_index:
            continue
        lut = core.XYZLut(info)
        xyz = core.destagger(info, lut(frame)).reshape(-1, 3).astype(np.float32)
        fields = {}
        for name in frame.fields:
            fields[str(name).lower()] = core.destagger(info, frame.field(name)).reshape(-1)
        return xyz, fields, info
    raise file_error(path, f"has no frame {frame_index}")
