"""Readers for PLY and PCD point files that keep every per-point field (open3d drops most)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import AnnotatorError, file_error, read_regular_bytes

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _count(path: Path, text: str, what: str) -> int:
    """A non-negative whole number from a header (a point count, a size): anything else is an error."""
    if not (text.isascii() and text.isdigit()):
        raise file_error(path, f"bad header: {what} must be a whole number >= 0, not {text!r}")
    return int(text)


def _typed(path: Path, values: np.ndarray, dtype: str, name: str) -> np.ndarray:
    """Cast parsed ascii values to a field's type; integer fields must hold integers that fit it."""
    dt = np.dtype(dtype)
    if dt.kind in "iu":
        info = np.iinfo(dt)
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(values) | (values != np.round(values)) | (values < info.min) | (values > info.max)
        if bad.any():
            raise file_error(path, f"field {name!r} ({dt.name}) holds {values[bad][0]!r}: not an integer of that type")
    return values.astype(dt)


def _parse_ascii(path: Path, tokens: list[bytes], expected: int, kind: str) -> np.ndarray:
    """float64 values of an ascii body's whitespace-separated tokens, exactly ``expected`` of them."""
    if len(tokens) != expected:
        problem = "truncated" if len(tokens) < expected else "longer than its header says"
        raise file_error(path, f"{kind} ascii body is {problem}: {len(tokens)} values, the header needs {expected}")
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise file_error(path, f"{kind} ascii body holds {bad[:20].decode('ascii', 'replace')!r}, not a number") from None


def _is_float(token: "bytes | str") -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def read_ply_fields(path: Path) -> dict[str, np.ndarray]:
    """All vertex properties of a PLY file (ascii or binary), as (N,) arrays by name."""
    raw = read_regular_bytes(path, "PLY scan")
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise file_error(path, "not a PLY file (no 'ply' magic or no end_header)")
    nl = raw.find(b"\n", end)
    if nl < 0:
        raise file_error(path, "PLY file ends after end_header: truncated file?")
    body_start = nl + 1
    header = raw[:end].decode("ascii", errors="replace").splitlines()[1:]
    fmt, count, props, element, seen_vertex = None, 0, [], None, False
    for number, line in enumerate(header, start=2):
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        where = f"PLY header line {number} ({line.strip()[:40]!r})"
        if parts[0] == "format":
            if len(parts) != 3:
                raise file_error(path, f"{where}: 'format' needs a format and a version")
            fmt = parts[1]
        elif parts[0] == "element":
            if len(parts) != 3:
                raise file_error(path, f"{where}: 'element' needs a name and a count")
            element = parts[1]
            n = _count(path, parts[2], f"the count of element {element!r}")
            if element == "vertex":
                if seen_vertex:
                    raise file_error(path, f"{where}: a second 'vertex' element")
                seen_vertex, count = True, n
            elif not seen_vertex:
                # Elements before the vertex element are not supported (rare in scans).
                raise file_error(path, f"PLY element {element!r} before 'vertex' is not supported")
        elif parts[0] == "property":
            if element is None:
                raise file_error(path, f"{where}: a property before any element")
            if element != "vertex":
                continue  # faces and other elements after the vertices are not read
            if len(parts) > 1 and parts[1] == "list":
                raise file_error(path, "PLY vertex list properties are not supported")
            if len(parts) != 3:
                raise file_error(path, f"{where}: 'property' needs a type and a name")
            if parts[1] not in _PLY_TYPES:
                raise file_error(path, f"unknown PLY property type {parts[1]!r}")
            if any(parts[2] == name for name, _ in props):
                raise file_error(path, f"{where}: vertex property {parts[2]!r} appears twice")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
        else:
            raise file_error(path, f"{where}: unknown PLY header keyword {parts[0]!r}")
    if fmt is None:
        raise file_error(path, "PLY header has no 'format' line")
    if not props:
        raise file_error(path, "PLY file has no vertex properties")
    if fmt == "ascii":
        need = count * len(props)
        tokens = raw[body_start:].split(maxsplit=need)  # later elements (faces) follow the vertices
        if len(tokens) < need:
            raise file_error(path, f"PLY body is truncated: expected {count} vertices")
        table = _parse_ascii(path, tokens[:need], need, "PLY").reshape(count, len(props))
        return {name: _typed(path, table[:, i], dt, name) for i, (name, dt) in enumerate(props)}
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise file_error(path, f"unknown PLY format {fmt!r}")
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(name, order + dt) for name, dt in props])
    need = count * dtype.itemsize
    if len(raw) - body_start < need:
        raise file_error(path, f"PLY body is truncated: {len(raw) - body_start} B for {count} vertices of {dtype.itemsize} B")
    table = np.frombuffer(raw, dtype=dtype, count=count, offset=body_start)
    return {name: np.ascontiguousarray(table[name]).astype(table[name].dtype.newbyteorder("=")) for name, _ in props}


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
              ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("U", 8): "u8", ("I", 8): "i8"}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def read_pcd_fields(path: Path) -> tuple[dict[str, np.ndarray], tuple[int, int]]:
    """All fields of a PCD file as (N,) arrays, and its (height, width) organisation."""
    raw = read_regular_bytes(path, "PCD scan")
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise file_error(path, "not a PCD file (no DATA line in the header)")
        line = raw[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        key = key.upper()
        if key not in _PCD_KEYS:
            raise file_error(path, f"not a PCD file: unknown header line {line[:40]!r}")
        if key in header:
            raise file_error(path, f"bad PCD header: {key} appears twice")
        header[key] = vals
        if key == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "DATA"):
        if not header.get(key):
            raise file_error(path, f"bad PCD header: no {key} line (or an empty one)")
    names = header["FIELDS"]
    n_fields = len(names)
    sizes = [_count(path, s, "SIZE") for s in header["SIZE"]]
    types = header["TYPE"]
    counts = [_count(path, c, "COUNT") for c in header.get("COUNT", ["1"] * n_fields)]
    if not len(sizes) == len(types) == len(counts) == n_fields:
        raise file_error(path, f"bad PCD header: {n_fields} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE "
                               f"and {len(counts)} COUNT entries")
    if min(counts) < 1:
        raise file_error(path, "bad PCD header: every COUNT must be at least 1")
    real = [n for n in names if n != "_"]  # "_" marks padding in PCL's binary files
    dup = sorted({n for n in real if real.count(n) > 1})
    if dup:
        raise file_error(path, f"bad PCD header: field {dup[0]!r} appears twice in FIELDS")
    for key in ("HEIGHT", "POINTS"):  # optional, but a line of the key without its value is a broken header
        if key in header and not header[key]:
            raise file_error(path, f"bad PCD header: an empty {key} line")
    width = _count(path, header["WIDTH"][0], "WIDTH")
    height = _count(path, header.get("HEIGHT", ["1"])[0], "HEIGHT")
    npts = _count(path, header["POINTS"][0], "POINTS") if "POINTS" in header else width * height
    if npts != width * height:
        raise file_error(path, f"bad PCD header: POINTS {npts} differs from WIDTH x HEIGHT = {width} x {height}")
    data_kind = header["DATA"][0].lower()
    cols = []
    for i, (name, size, typ, cnt) in enumerate(zip(names, sizes, types, counts)):
        if (typ, size) not in _PCD_TYPES:
            raise file_error(path, f"unsupported PCD field type {typ}{size} for {name!r}")
        cols.append((name if name != "_" else f"_pad{i}", _PCD_TYPES[(typ, size)], cnt))
    keep = [(n, dt, c) for n, dt, c in cols if not n.startswith("_pad")]
    if data_kind == "ascii":
        per = sum(c for _, _, c in cols)
        table = _parse_ascii(path, raw[pos:].split(), npts * per, "PCD").reshape(npts, per)
        out, k = {}, 0
        for name, dt, cnt in cols:
            if not name.startswith("_pad"):
                out[name] = _typed(path, table[:, k], dt, name)
            k += cnt
        return out, (height, width)
    dtype = np.dtype([(n, "<" + dt, (c,) if c > 1 else ()) for n, dt, c in cols])
    if data_kind == "binary":
        if len(raw) - pos < npts * dtype.itemsize:
            raise file_error(path, f"PCD body is truncated: expected {npts} points of {dtype.itemsize} B")
        table = np.frombuffer(raw, dtype=dtype, count=npts, offset=pos)
        return {n: np.ascontiguousarray(table[n]) for n, _, c in keep if c == 1}, (height, width)
    if data_kind == "binary_compressed":
        sizes_of = np.frombuffer(raw, "<u4", count=2, offset=pos) if len(raw) - pos >= 8 else None
        if sizes_of is None or int(sizes_of[0]) > len(raw) - pos - 8 or int(sizes_of[1]) != npts * dtype.itemsize:
            raise file_error(path, "PCD binary_compressed body is truncated or does not match its header")
        return _read_pcd_compressed_open3d(path), (height, width)
    raise file_error(path, f"unknown PCD DATA kind {data_kind!r}")


def _read_pcd_compressed_open3d(path: Path) -> dict[str, np.ndarray]:
    """binary_compressed PCDs (LZF) go through open3d's tensor reader, which keeps custom fields."""
    try:
        import open3d as o3d
    except ImportError:
        raise AnnotatorError("reading binary_compressed PCD files needs open3d: pip install open3d") from None

    try:
        pcd = o3d.t.io.read_point_cloud(str(path))
    except (RuntimeError, ValueError) as exc:
        raise file_error(path, f"open3d cannot read this compressed PCD: {str(exc).splitlines()[0][:200]}") from None
    out: dict[str, np.ndarray] = {}
    for key in pcd.point:
        arr = pcd.point[key].numpy()
        if key == "positions":
            out["x"], out["y"], out["z"] = (arr[:, i].astype(np.float32) for i in range(3))
        elif arr.ndim == 2 and arr.shape[1] == 1:
            out[key] = arr[:, 0]
    if "x" not in out:
        raise file_error(path, "open3d could not read positions from this compressed PCD")
    return out
