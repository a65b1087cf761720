"""Readers for PLY and PCD point files that keep every per-point field (open3d drops most)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import file_error

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_ply_fields(path: Path) -> dict[str, np.ndarray]:
    """All vertex properties of a PLY file (ascii or binary), as (N,) arrays by name."""
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise file_error(path, "not a PLY file (no 'ply' magic or no end_header)")
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    body_start = raw.index(b"\n", end) + 1
    fmt, count, props, in_vertex = None, 0, [], False
    for line in header:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                count = int(parts[2])
            elif not props and count == 0:
                # Elements before the vertex element are not supported (rare in scans).
                raise file_error(path, f"PLY element {parts[1]!r} before 'vertex' is not supported")
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list":
                raise file_error(path, "PLY vertex list properties are not supported")
            if parts[1] not in _PLY_TYPES:
                raise file_error(path, f"unknown PLY property type {parts[1]!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if not props:
        raise file_error(path, "PLY file has no vertex properties")
    if fmt == "ascii":
        text = raw[body_start:].split(maxsplit=count * len(props))
        if len(text) < count * len(props):
            raise file_error(path, f"PLY body is truncated: expected {count} vertices")
        table = np.array(text[: count * len(props)], dtype=np.float64).reshape(count, len(props))
        return {name: table[:, i].astype(dt) for i, (name, dt) in enumerate(props)}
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


def read_pcd_fields(path: Path) -> tuple[dict[str, np.ndarray], tuple[int, int]]:
    """All fields of a PCD file as (N,) arrays, and its (height, width) organisation."""
    raw = path.read_bytes()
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
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        width, height = int(header["WIDTH"][0]), int(header.get("HEIGHT", ["1"])[0])
        npts = int(header.get("POINTS", [width * height])[0])
        data_kind = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as exc:
        raise file_error(path, f"bad PCD header: {exc}") from None
    cols = []
    for name, size, typ, cnt in zip(names, sizes, types, counts):
        if (typ, size) not in _PCD_TYPES:
            raise file_error(path, f"unsupported PCD field type {typ}{size} for {name!r}")
        cols.append((name, _PCD_TYPES[(typ, size)], cnt))
    if data_kind == "ascii":
        flat = np.array(raw[pos:].split(), dtype=np.float64)
        per = sum(c for _, _, c in cols)
        if flat.size < npts * per:
            raise file_error(path, f"PCD body is truncated: expected {npts} points")
        table = flat[: npts * per].reshape(npts, per)
        out, k = {}, 0
        for name, dt, cnt in cols:
            out[name] = table[:, k].astype(dt)
            k += cnt
        return out, (height, width)
    if data_kind == "binary":
        dtype = np.dtype([(n if c == 1 else n, "<" + dt, (c,) if c > 1 else ()) for n, dt, c in cols])
        if len(raw) - pos < npts * dtype.itemsize:
            raise file_error(path, f"PCD body is truncated: expected {npts} points of {dtype.itemsize} B")
        table = np.frombuffer(raw, dtype=dtype, count=npts, offset=pos)
        return {n: np.ascontiguousarray(table[n]) for n, _, c in cols if c == 1}, (height, width)
    if data_kind == "binary_compressed":
        return _read_pcd_compressed_open3d(path), (height, width)
    raise file_error(path, f"unknown PCD DATA kind {data_kind!r}")


def _read_pcd_compressed_open3d(path: Path) -> dict[str, np.ndarray]:
    """binary_compressed PCDs (LZF) go through open3d's tensor reader, which keeps custom fields."""
    import open3d as o3d

    pcd = o3d.t.io.read_point_cloud(str(path))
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
