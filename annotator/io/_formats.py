"""``load_scan``: one entry point over every scan format, chosen by extension and content."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

import os
import tokenize

import numpy as np

from ..core.beams import FIT_SHARE, beam_fit, infer_profile, uniform_profile
from ..core.errors import AnnotatorError, FileAccessError, file_error, open_regular_file, os_problem
from ..core.labels import read_labels
from ..core.sensors import SensorProfile, available_profiles, load_profile
from . import _ouster
from ._pointfiles import read_pcd_fields, read_ply_fields
from ..core.scan import Scan

FORMATS = ("kitti-bin", "rellis-ouster-bin", "vlp-bin", "nuscenes-bin", "ply", "pcd", "npy", "ouster")
SCAN_SUFFIXES = (".bin", ".ply", ".pcd", ".npy", ".pcap", ".osf")

# (scan folder, label folder) of each known layout, inside one sequence folder.
LAYOUT_DIRS = {
    "semantic-kitti": ("velodyne", "labels"),
    "rellis": ("os1_cloud_node_kitti_bin", "os1_cloud_node_semantickitti_label_id"),
    "rellis-velodyne": ("vel_cloud_node_kitti_bin", "vel_cloud_node_semantickitti_label_id"),
}
# The label folder beside each scan folder name.
_LABEL_DIRS = dict(LAYOUT_DIRS.values())


def detect_format(path: Path) -> str:
    """Guess the format from the extension and, for ``.bin``, from the content."""
    suffix = path.suffix.lower()
    if path.name.lower().endswith(".pcd.bin"):
        return "nuscenes-bin"
    if suffix == ".bin":
        return _detect_bin(path)
    by_suffix = {".ply": "ply", ".pcd": "pcd", ".npy": "npy", ".pcap": "ouster", ".osf": "ouster"}
    if suffix not in by_suffix:
        raise file_error(path, f"unknown scan extension {suffix or '(none)'!r}: expected one of {', '.join(SCAN_SUFFIXES)} (annotator info --format forces a loader)")
    return by_suffix[suffix]


_BIN_SENSORS = {"kitti-bin": "hdl-64e", "rellis-ouster-bin": "os1-64", "vlp-bin": "vlp-32c"}


def _detect_bin(path: Path, data: Optional[np.ndarray] = None) -> str:
    """KITTI-style float32 x,y,z,i records: organised OS1-64 (RELLIS), VLP (0-255) or HDL-64.

    ``data`` is the file's (N, 4) records when the caller has read them already.
    """
    if "vel_cloud_node" in path.parent.name:
        return "vlp-bin"
    if "os1_cloud_node" in path.parent.name:
        return "rellis-ouster-bin"
    if data is None:
        data = _read_records(path, 4)
    os1 = load_profile("os1-64")
    if len(data) == os1.points_per_scan and _looks_column_major(data[:, :3], os1.rows):
        return "rellis-ouster-bin"
    if np.nanmax(data[:, 3]) > 1.5:  # Velodyne 8-bit calibrated intensity; KITTI remission is 0-1
        return "vlp-bin"
    return "kitti-bin"


def _looks_column_major(xyz: np.ndarray, rows: int) -> bool:
    """True when index % rows behaves as a ring: elevation falls with the index in every column."""
    r = np.linalg.norm(xyz, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        elev = np.where(r > 0.5, xyz[:, 2] / r, np.nan).reshape(-1, rows)
    med = np.nanmedian(elev, axis=0) if np.isfinite(elev).any() else None
    if med is None or np.isnan(med).mean() > 0.5:
        return False
    med = med[np.isfinite(med)]
    return bool(np.mean(np.diff(med) < 0) > 0.9)


def find_label_file(scan_path: Path) -> Optional[Path]:
    """The ``.label`` file of a scan: beside it, or in the sibling labels folder of the layout."""
    stem = scan_path.stem
    beside = scan_path.with_suffix(".label")
    # lexists: a broken or looping symlink, or a FIFO, is reported by read_labels, not ignored
    if os.path.lexists(beside):
        return beside
    sibling = _LABEL_DIRS.get(scan_path.parent.name)
    if sibling:
        cand = scan_path.parent.parent / sibling / f"{stem}.label"
        if os.path.lexists(cand):
            return cand
    return None


def default_label_path(scan_path: Path) -> Path:
    """Where a scan's labels are, or go when new: its label file, the layout's label folder, or beside it."""
    found = find_label_file(scan_path)
    if found:
        return found
    sibling = _LABEL_DIRS.get(scan_path.parent.name)
    if sibling:
        return scan_path.parent.parent / sibling / f"{scan_path.stem}.label"
    return scan_path.with_suffix(".label")


def load_scan(
    path: str | Path,
    sensor: "str | SensorProfile | None" = None,
    *,
    format: Optional[str] = None,
    labels: "str | Path | bool | None" = None,
    frame: int = 0,
) -> Scan:
    """Read one scan in its original point order.

    Args:
        path: a scan file (``.bin``, ``.ply``, ``.pcd``, ``.npy``, ``.pcap``/``.osf``).
        sensor: profile name or object; default: guessed from the format and content.
        format: force a loader (one of ``FORMATS``); default: detected.
        labels: a ``.label`` path, ``False`` to skip labels, or ``None`` to look for a matching file.
        frame: frame index inside an Ouster recording.

    Raises:
        AnnotatorError: a missing, empty, truncated or corrupt file, or labels that do not match.
    """
    path = Path(path)
    with open_regular_file(path, "scan", hint="use open_dataset for folders") as f:
        if os.fstat(f.fileno()).st_size == 0:
            raise file_error(path, "file is empty")
    if frame < 0:
        raise AnnotatorError(f"frame {frame}: frames of a recording are numbered from 0")
    if format is not None and format not in FORMATS:
        raise AnnotatorError(f"unknown format {format!r}: use one of {', '.join(FORMATS)}")
    profile = load_profile(sensor) if sensor is not None else None
    if format == "nuscenes-bin" or (format is None and path.name.lower().endswith(".pcd.bin")):
        scan = _load_nuscenes(path, profile)
    elif format in _BIN_SENSORS or (format is None and path.suffix.lower() == ".bin"):
        data = _read_records(path, 4)  # read once: detection looks at the same records
        scan = _scan_from_bin(data, format or _detect_bin(path, data), profile, path)
    else:
        scan = _LOADERS[format or detect_format(path)](path, profile, frame)
    scan.path = path
    label_path = Path(labels) if isinstance(labels, (str, Path)) else (find_label_file(path) if labels is None else None)
    if label_path is not None:
        scan.labels = read_labels(label_path, num_points=len(scan))
        scan.label_path = label_path
    if scan.num_valid == 0:
        raise file_error(path, "has no valid points (all no-returns or out of range)")
    return scan


def _valid_mask(points: np.ndarray, profile: SensorProfile) -> np.ndarray:
    finite = np.isfinite(points).all(axis=1)
    with np.errstate(invalid="ignore", over="ignore"):  # 1e30 coordinates are out of range, not an error
        r = np.linalg.norm(np.where(finite[:, None], points, 0.0), axis=1)
    return finite & (r >= profile.min_range) & (r <= profile.max_range)


def _read_records(path: Path, width: int, fields: str = "x,y,z,intensity") -> np.ndarray:
    """(N, width) float32 records of a KITTI-style ``.bin``; NaN/inf anywhere in a record is corruption."""
    record = 4 * width
    with open_regular_file(path, "scan") as f:
        size = os.fstat(f.fileno()).st_size
        if size % record:
            raise file_error(path, f"size {size} B is not a multiple of {record} B (float32 {fields} records): truncated file?")
        try:
            data = np.fromfile(f, dtype="<f4")
        except OSError as exc:
            raise FileAccessError(path, os_problem(exc, "scan"), exc.errno) from None
    if data.size * 4 != size:
        raise file_error(path, f"read {data.size * 4} B of {size} B: the file changed while being read")
    data = data.reshape(-1, width)
    bad = ~np.isfinite(data[:, :3]).all(axis=1)
    if bad.any():
        raise file_error(path, f"{int(bad.sum())} points have NaN/inf coordinates: corrupt scan")
    bad = ~np.isfinite(data[:, 3:]).all(axis=1)
    if bad.any():
        raise file_error(path, f"{int(bad.sum())} points have NaN/inf intensity: corrupt scan")
    return data


def _organised_index(n: int, profile: SensorProfile) -> tuple[np.ndarray, np.ndarray]:
    idx = np.arange(n, dtype=np.int64)
    if profile.organization == "column_major":
        return (idx % profile.rows).astype(np.int32), (idx // profile.rows).astype(np.int32)
    return (idx // profile.columns).astype(np.int32), (idx % profile.columns).astype(np.int32)


def _scan_from_arrays(points, intensity, profile, fmt, *, organised, extra=None, valid=None, path=None) -> Scan:
    with np.errstate(over="ignore"):  # float64 beyond float32's range becomes inf: an invalid point
        points = np.ascontiguousarray(points, dtype=np.float32)
        inten = np.asarray(intensity, dtype=np.float32)
    ring = column = None
    if organised:
        if len(points) != profile.points_per_scan:
            raise file_error(path or "scan", f"sensor {profile.name!r} is organised {profile.rows}x{profile.columns} "
                                             f"but the scan has {len(points)} points")
        ring, column = _organised_index(len(points), profile)
    mask = _valid_mask(points, profile) if valid is None else (valid & _valid_mask(points, profile))
    clean = np.where(mask[:, None], points, np.float32(0.0)).astype(np.float32)  # NaN-free for callers
    inten = np.nan_to_num(inten, nan=0.0, posinf=0.0, neginf=0.0)
    return Scan(points=clean, intensity=inten, valid=mask, sensor=profile, format=fmt,
                ring=ring, column=column, extra=extra or {})


def _scan_from_bin(data: np.ndarray, fmt: str, profile: Optional[SensorProfile], path: Optional[Path] = None) -> Scan:
    """A scan from (N, 4) x,y,z,i records; Velodyne files are never organised (firing order)."""
    by_beams = profile is None and not load_profile(_BIN_SENSORS[fmt]).organized
    if by_beams:  # a KITTI-style .bin from any spinning sensor: its beams say which (the file order is no grid)
        profile = _profile_from_beams(path or Path("scan.bin"), data[:, :3], None, data[:, 3], _BIN_SENSORS[fmt])
    profile = profile or load_profile(_BIN_SENSORS[fmt])
    organised = profile.organized and fmt != "vlp-bin" and not by_beams
    return _scan_from_arrays(data[:, :3], data[:, 3], profile, fmt, organised=organised, path=path)


def _load_nuscenes(path: Path, profile: Optional[SensorProfile]) -> Scan:
    """A nuScenes ``.pcd.bin``: float32 x, y, z, intensity (0-255), ring index records, in the
    sensor frame; its beams decide the profile (nuScenes' HDL-32E is not packaged)."""
    data = _read_records(path, 5, "x,y,z,intensity,ring")
    ring = _ring_field(path, data[:, 4])
    xyz, intensity = data[:, :3], data[:, 3]
    if profile is None:
        profile = _profile_from_beams(path, xyz, ring, intensity, "hdl-64e")
    _check_ring(path, ring, profile)
    scan = _scan_from_arrays(xyz, intensity, profile, "nuscenes-bin", organised=False, path=path)
    scan.ring = ring
    return scan


def _load_npy(path: Path, profile: Optional[SensorProfile], frame: int) -> Scan:
    data = _read_npy(path)
    intensity = data[:, 3] if data.shape[1] == 4 else np.zeros(len(data), np.float32)
    profile = profile or _profile_from_beams(path, data[:, :3], None, intensity, "hdl-64e")
    scan = _scan_from_arrays(data[:, :3], intensity, profile, "npy", organised=False, path=path)
    if data.shape[1] == 3:
        scan.extra["no_intensity"] = np.ones(1, bool)  # marker: the file carried no intensity
    return scan


def _read_npy(path: Path) -> np.ndarray:
    """An (N, 3) or (N, 4) real-valued array from a ``.npy``, its header checked before any data is read."""
    fmt = np.lib.format
    with open_regular_file(path, "scan") as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(4) == b"PK\x03\x04":
            raise file_error(path, "is a .npz archive, not a .npy array: save the points with np.save")
        f.seek(0)
        try:
            version = fmt.read_magic(f)
            shape, fortran, dtype = (fmt.read_array_header_1_0(f) if version == (1, 0)
                                     else fmt.read_array_header_2_0(f))
        except (ValueError, SyntaxError, TypeError, EOFError, OverflowError, tokenize.TokenError) as exc:
            # numpy parses the header dict with tokenize and ast: these are its ways to say "garbage"
            raise file_error(path, f"not a readable .npy array: {(str(exc).splitlines() or [''])[0][:200]}") from None
        if dtype.hasobject or dtype.kind not in "fiu" or dtype.fields is not None:
            raise file_error(path, f"holds {dtype} values: expected real numbers (float or integer x,y,z[,intensity])")
        if len(shape) != 2 or shape[1] not in (3, 4):
            raise file_error(path, f"expected an (N,3) or (N,4) array, got shape {shape}")
        if shape[0] == 0:
            raise file_error(path, "array has no points")
        need = shape[0] * shape[1] * dtype.itemsize
        if size - f.tell() < need:
            raise file_error(path, f"array data is truncated: {size - f.tell()} B for shape {shape} of {dtype}")
        try:
            data = np.fromfile(f, dtype=dtype, count=shape[0] * shape[1])
        except OSError as exc:
            raise FileAccessError(path, os_problem(exc, "scan"), exc.errno) from None
    data = data.reshape(shape[::-1]).T if fortran else data.reshape(shape)
    data = data.astype(data.dtype.newbyteorder("="), copy=False)
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        raise file_error(path, f"{int(bad.sum())} points have NaN/inf coordinates or intensity: corrupt scan")
    return data


def _point_file_scan(path, fields, profile, fmt, organised_hint) -> Scan:
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise file_error(path, f"has no {'/'.join(missing)} field")
    xyz = np.stack([fields["x"], fields["y"], fields["z"]], axis=1).astype(np.float32)
    n = len(xyz)
    intensity = next((fields[k] for k in ("intensity", "remission", "signal", "reflectance") if k in fields), None)
    extra = {k: v for k, v in fields.items() if k not in ("x", "y", "z")}
    if intensity is None:
        intensity = np.zeros(n, np.float32)
        extra["no_intensity"] = np.ones(1, bool)
    ring = _ring_field(path, fields.get("ring"))
    if profile is None:
        profile = (_guess_organised_profile(n, int(ring.max()) + 1 if ring is not None and n else 0)
                   or _profile_from_beams(path, xyz, ring, intensity, "hdl-64e"))
        # Point files carry the sensor's raw intensity; only RELLIS-3D's .bin stores raw / 65535.
        profile = profile.replace(intensity_scale=1.0)
    _check_ring(path, ring, profile)
    organised = False
    if n == profile.points_per_scan and profile.organized:
        if ring is not None:
            expect, _ = _organised_index(n, profile)
            organised = bool(np.array_equal(ring, expect))
        else:
            organised = organised_hint
    scan = _scan_from_arrays(xyz, intensity, profile, fmt, organised=organised, extra=extra, path=path)
    if ring is not None and not organised:
        scan.ring = ring  # rings without a column grid still help projection
    return scan


def _check_ring(path: Path, ring: Optional[np.ndarray], profile: SensorProfile) -> None:
    """A ring beyond the profile's rows is an error, except for beams read off the scan (their rows
    are the rings present, whatever their numbers)."""
    if ring is not None and len(ring) and int(ring.max()) >= profile.rows and not profile.inferred:
        raise file_error(path, f"ring field reaches {int(ring.max())} but sensor {profile.name!r} has {profile.rows} rows: "
                               "pass --sensor with a profile of that many beams")


def _ring_field(path: Path, ring: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """A file's ``ring`` field as int32 beam numbers; negative, fractional or NaN rings are corruption."""
    if ring is None:
        return None
    r = np.asarray(ring)
    if r.dtype.kind == "f":
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(r) | (r != np.round(r))
        if bad.any():
            raise file_error(path, f"ring field holds {r[bad][0]!r}: rings are whole beam numbers")
    if r.size and (r.min() < 0 or r.max() > 0xFFFF):
        raise file_error(path, f"ring field holds {r.min() if r.min() < 0 else r.max()}: rings are beam numbers 0..rows-1")
    return r.astype(np.int32)


def _profile_from_beams(path: Path, xyz: np.ndarray, ring: Optional[np.ndarray], intensity: np.ndarray,
                        default: str) -> SensorProfile:
    """The sensor of an unorganised file that names none: the format's ``default`` profile when
    its beams fit the file's elevations (``core.beams.FIT_SHARE``), else the packaged profile
    that fits best when one fits, else the beams read off the scan when they fit, else, for a file
    without a ring field, a uniform grid over the scan's elevations (``core.beams.uniform_profile``:
    a scan without beams), else ``default`` (a ring field says there are beams: its rings are then
    checked against the default's rows)."""
    with np.errstate(invalid="ignore", over="ignore"):
        r = np.linalg.norm(xyz, axis=1)
    valid = np.isfinite(r) & (r > 0.3)
    guess = load_profile(default)
    if beam_fit(xyz, valid, guess) <= FIT_SHARE:
        return guess  # the usual case: the other profiles are not read
    others = [load_profile(name) for name in available_profiles() if name != default]
    fits = [beam_fit(xyz, valid, p) for p in others]
    if fits and min(fits) <= FIT_SHARE:
        return others[int(np.argmin(fits))]
    inferred = infer_profile(xyz, valid, ring=ring, intensity=intensity, source=path)
    if inferred is not None and beam_fit(xyz, valid, inferred) <= FIT_SHARE:
        return inferred
    if ring is None:
        return uniform_profile(xyz, valid, intensity=intensity, source=path) or guess
    return guess


def _guess_organised_profile(n: int, rings: int) -> Optional[SensorProfile]:
    """The packaged organised profile with ``rings`` beams and ``n`` points per scan, if any."""
    for name in available_profiles():
        p = load_profile(name)
        if p.organized and p.rows == rings and p.points_per_scan == n:
            return p
    return None


def _load_ply(path: Path, profile: Optional[SensorProfile], frame: int) -> Scan:
    return _point_file_scan(path, read_ply_fields(path), profile, "ply", organised_hint=False)


def _load_pcd(path: Path, profile: Optional[SensorProfile], frame: int) -> Scan:
    fields, (height, width) = read_pcd_fields(path)
    return _point_file_scan(path, fields, profile, "pcd", organised_hint=height > 1)


def _load_ouster(path: Path, profile: Optional[SensorProfile], frame: int) -> Scan:
    xyz, fields, info = _ouster.read_ouster_frame(path, frame)
    guessed = str(info.prod_line).lower().replace("os-", "os")  # "OS-1-128" -> packaged "os1-128"
    meta_profile = _ouster.profile_from_metadata(info, name=profile.name if profile else guessed, path=path)
    if profile is None and guessed in available_profiles():
        profile = load_profile(guessed)
    if profile is not None:
        meta_profile = profile.replace(rows=meta_profile.rows, columns=meta_profile.columns,
                                       beam_altitudes_deg=meta_profile.beam_altitudes_deg,
                                       fov_up_deg=meta_profile.fov_up_deg, fov_down_deg=meta_profile.fov_down_deg,
                                       organization="row_major")
    # SIGNAL is the raw return strength; low-bandwidth profiles only carry REFLECTIVITY.
    key = "signal" if "signal" in fields else "reflectivity"
    if key not in fields:
        raise file_error(path, "the recording has neither a SIGNAL nor a REFLECTIVITY field")
    extra = {k: v for k, v in fields.items()}
    extra["intensity_source"] = np.array([key])
    rng = fields.get("range")
    valid = rng > 0 if rng is not None else None
    return _scan_from_arrays(xyz, fields[key].astype(np.float32), meta_profile, "ouster", organised=True, extra=extra,
                             valid=valid, path=path)


_LOADERS: dict[str, Callable[[Path, Optional[SensorProfile], int], Scan]] = {
    "ply": _load_ply,
    "pcd": _load_pcd,
    "npy": _load_npy,
    "ouster": _load_ouster,
}
