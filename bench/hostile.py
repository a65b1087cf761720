"""Hostile inputs against the real CLI: every one must be refused with one clean line.

Writes a few hundred hostile inputs into a temp folder (truncated, garbage, empty, huge- and
negative-count, NaN/inf files of every format the loaders read; FIFOs, sockets, devices,
folders where files are expected; unreadable files and folders; broken and self-looping
symlinks; output paths that are folders; profiles and ontologies with every field out of
range), runs ``python -m annotator info|eval|calibrate apply`` on each in a subprocess with a
timeout, and classifies every run:

- ``clean``: exit 2 with one line on stderr, ``annotator: error: ...``, naming the file;
- ``traceback``: a Python traceback, or any exit code other than 0 and 2;
- ``hang``: still running at the timeout (killed);
- ``garbage-ok``: exit 0 on an input that should have been refused;
- ``other``: exit 2 with several lines, or a line that does not name the file;
- ``control``: a hostile-looking but valid input (NaN no-returns in a PCD, a big-endian PLY, ...)
  that must exit 0; ``control-refused`` when it does not.

Run as root, ``chmod 000`` does not stop reads: the unreadable cases then run the CLI under
``setpriv --bounding-set=-dac_override,-dac_read_search`` (root without its permission-bypass
capabilities); without setpriv they are skipped and the table says so.

    .venv/bin/python bench/hostile.py [--repo PATH] [--timeout 15] [--workers 2] [--json out.json]

``--repo`` points the subprocesses at another checkout (e.g. the commit before the fixes,
unpacked with ``git archive``), so before and after run the same cases.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _common import REPO, SHARED

CLASSES = ("clean", "traceback", "hang", "garbage-ok", "other", "control", "control-refused", "skipped")


@dataclass
class Case:
    """One hostile input and the CLI runs made on it."""

    category: str
    name: str
    runs: list[list[str]]
    names: tuple[str, ...]  # the error line must contain one of these (the file's path or name)
    accept: bool = False  # a valid control: must exit 0
    unreadable: bool = False  # needs permission checks that root bypasses
    results: list[dict] = field(default_factory=list)


class Builder:
    """Writes the inputs into ``root`` and collects the cases."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.cases: list[Case] = []
        self.rng = np.random.default_rng(14)
        self.n = 0
        self.good_bin = self._good_bin()
        self.good_label = self.file("good.label", self._labels(len(self._points)).tobytes())
        self.gt_label = self.file("gt.label", self._labels(len(self._points), seed=1).tobytes())
        self.good_profile = self.file("good_profile.json", (REPO / "web_assets/sensors/hdl-64e.json").read_bytes())
        self.profile_dict = json.loads(self.good_profile.read_text())
        self.onto_dict = json.loads((REPO / "web_assets/ontologies/rellis.json").read_text())

    # -- helpers --------------------------------------------------------------------------
    def path(self, name: str) -> Path:
        self.n += 1
        d = self.root / f"c{self.n:04d}"
        d.mkdir()
        return d / name

    def file(self, name: str, data: bytes | str) -> Path:
        p = self.root / name
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        return p

    def add(self, category, name, runs, target: Path, *, accept=False, unreadable=False, names=()):
        self.cases.append(Case(category, name, [[str(a) for a in r] for r in runs],
                               names or (str(target), target.name), accept, unreadable))

    def _good_bin(self) -> Path:
        n = 4000
        az = self.rng.uniform(-np.pi, np.pi, n)
        el = self.rng.uniform(-0.4, 0.03, n)
        r = self.rng.uniform(2, 40, n)
        self._points = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                                 self.rng.uniform(0, 1, n)], 1).astype(np.float32)
        return self.file("good.bin", self._points.tobytes())

    def _labels(self, n: int, seed: int = 0) -> np.ndarray:
        ids = np.array([0, 3, 4, 17, 19], np.uint32)
        return ids[np.random.default_rng(seed).integers(0, len(ids), n)]

    def scan_runs(self, p: Path, out_dir: Path | None = None) -> list[list]:
        out = (out_dir or p.parent) / "out.npy"
        return [["info", p], ["calibrate", "apply", p, "--out", out]]

    def scan(self, category: str, name: str, suffix: str, data: bytes, *, accept=False) -> Path:
        p = self.path(f"{name}{suffix}")
        p.write_bytes(data)
        self.add(category, name, self.scan_runs(p), p, accept=accept)
        return p

    # -- generic byte mutations of one valid file --------------------------------------------
    def mutations(self, category: str, suffix: str, valid: bytes, *, header_len: int = 0) -> None:
        rng = np.random.default_rng(len(valid))
        variants = {
            "empty": b"",
            "one-byte": valid[:1],
            "truncated-10pc": valid[: len(valid) // 10 + 7],
            "truncated-50pc": valid[: len(valid) // 2 + 7],
            "truncated-tail": valid[:-12],
            "garbage-16": rng.bytes(16),
            "garbage-1000": rng.bytes(1000),
            "garbage-4096": rng.bytes(4096),
            "all-ff": b"\xff" * 4096,
            "all-zero": b"\0" * 4096,
            "text": b"hello world\n" * 50,
        }
        if header_len:
            variants["header-only"] = valid[:header_len]
            variants["header-cut-in-half"] = valid[: header_len // 2]
            variants["header-magic-broken"] = b"xyz" + valid[3:]
            variants["header-then-garbage"] = valid[:header_len] + rng.bytes(999)
        for name, data in variants.items():
            self.scan(category, f"{category}-{name}", suffix, data)

    # -- non-regular files everywhere --------------------------------------------------------
    def non_regular(self, category: str, suffix: str, runs_of) -> None:
        """FIFO, socket, folder, device, broken and looping symlinks, unreadable file in place of a file."""
        fifo = self.path(f"fifo{suffix}")
        os.mkfifo(fifo)
        self.add(category, f"{category}-fifo", runs_of(fifo), fifo)
        sock_path = self.path(f"sock{suffix}")
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(sock_path))
        s.close()
        self.add(category, f"{category}-socket", runs_of(sock_path), sock_path)
        folder = self.path(f"folder{suffix}")
        folder.mkdir()
        (folder / "inner.txt").write_text("x")
        self.add(category, f"{category}-folder", runs_of(folder), folder)
        for dev in ("/dev/zero", "/dev/urandom", "/dev/null"):
            link = self.path(f"dev{suffix}")
            link.symlink_to(dev)
            self.add(category, f"{category}-symlink-to-{Path(dev).name}", runs_of(link), link)
        loop = self.path(f"loop{suffix}")
        loop.symlink_to(loop.name)
        self.add(category, f"{category}-self-loop-symlink", runs_of(loop), loop)
        dangling = self.path(f"dangling{suffix}")
        dangling.symlink_to("nowhere" + suffix)
        self.add(category, f"{category}-dangling-symlink", runs_of(dangling), dangling)
        locked = self.path(f"locked{suffix}")
        locked.write_bytes(self.good_bin.read_bytes() if suffix in (".bin", "") else b"{}")
        locked.chmod(0)
        self.add(category, f"{category}-unreadable", runs_of(locked), locked, unreadable=True)

    # -- the formats -------------------------------------------------------------------------
    def bins(self) -> None:
        valid = self._points.tobytes()
        self.mutations("bin", ".bin", valid)
        self.non_regular("bin", ".bin", self.scan_runs)
        for name, fn in {
            "nan-xyz": lambda a: a.__setitem__((5, 0), np.nan),
            "inf-xyz": lambda a: a.__setitem__((7, 2), np.inf),
            "nan-intensity": lambda a: a.__setitem__((9, 3), np.nan),
            "inf-intensity": lambda a: a.__setitem__((9, 3), -np.inf),
            "all-no-returns": lambda a: a.__setitem__(slice(None), 0.0),
            "all-beyond-max-range": lambda a: a.__setitem__((slice(None), slice(0, 3)), 1e30),
        }.items():
            a = self._points.copy()
            fn(a)
            self.scan("bin", f"bin-{name}", ".bin", a.tobytes())
        self.scan("bin", "bin-one-point", ".bin", self._points[:1].tobytes(), accept=True)
        d = self.path("frame.bin")
        d.write_bytes(valid)
        for frame in ("999", "-1", "1"):
            self.add("bin", f"bin-info-frame-{frame}", [["info", d, "--frame", frame]], d, names=("--frame",))

    def labels(self) -> None:
        scan = self.path("s.bin")
        scan.write_bytes(self.good_bin.read_bytes())
        lbl = scan.with_suffix(".label")
        for name, data in {"empty": b"", "truncated": self.good_label.read_bytes()[:-2],
                           "short": self.good_label.read_bytes()[:400], "garbage": self.rng.bytes(4002)}.items():
            lbl.write_bytes(data)
            copy = self.path("s.bin")
            shutil.copy(scan, copy)
            copy.with_suffix(".label").write_bytes(data)
            self.add("label", f"label-{name}-beside-scan", [["info", copy]], copy.with_suffix(".label"))
        lbl.unlink()
        for name, data in {"empty": b"", "truncated": self.good_label.read_bytes()[:-1],
                           "garbage-odd": self.rng.bytes(1001), "other-length": self.good_label.read_bytes()[:40]}.items():
            p = self.path(f"{name}.label")
            p.write_bytes(data)
            self.add("label", f"label-eval-{name}", [["eval", p, self.gt_label], ["eval", self.good_label, p]], p)
        # eval of two empty files, and of ground truth that is all unlabelled (nothing to score)
        e1, e2 = self.path("a.label"), self.path("b.label")
        e1.touch()
        e2.touch()
        self.add("label", "label-eval-two-empty", [["eval", e1, e2]], e2, names=(str(e1), str(e2)))
        z = self.path("zeros.label")
        z.write_bytes(np.zeros(4000, np.uint32).tobytes())
        self.add("label", "label-eval-gt-all-void", [["eval", self.good_label, z]], z)
        self.add("label", "label-eval-control", [["eval", self.good_label, self.gt_label]], self.gt_label, accept=True)
        big = self.path("ids.label")
        big.write_bytes((self._labels(4000) | (np.uint32(70000 & 0xFFFF) << 16)).tobytes())
        self.add("label", "label-eval-instance-bits-control", [["eval", big, self.gt_label]], big, accept=True)
        self.non_regular("label", ".label", lambda p: [["eval", p, self.gt_label], ["eval", self.good_label, p]])
        # a folder of predictions holding a FIFO and a looping symlink named like labels
        for kind in ("fifo", "loop"):
            d = self.path("preds")
            d.mkdir()
            g = d.parent / "gt"
            g.mkdir()
            shutil.copy(self.gt_label, g / "000000.label")
            bad = d / "000000.label"
            os.mkfifo(bad) if kind == "fifo" else bad.symlink_to(bad.name)
            self.add("label", f"label-folder-with-{kind}", [["eval", d, g]], bad)
        empty = self.path("nolabels")
        empty.mkdir()
        self.add("label", "label-eval-empty-folder", [["eval", empty, empty]], empty)
        locked = self.path("lockeddir")
        locked.mkdir()
        shutil.copy(self.gt_label, locked / "000000.label")
        locked.chmod(0)
        self.add("label", "label-eval-unreadable-folder", [["eval", locked, locked]], locked, unreadable=True)
        # a self-linked label file one folder down, beside good ones
        d = self.path("nested")
        (d / "p" / "00").mkdir(parents=True)
        (d / "g" / "00").mkdir(parents=True)
        shutil.copy(self.good_label, d / "p" / "00" / "000000.label")
        shutil.copy(self.gt_label, d / "g" / "00" / "000000.label")
        shutil.copy(self.gt_label, d / "g" / "00" / "000001.label")
        (d / "p" / "00" / "000001.label").symlink_to("000001.label")
        self.add("label", "label-eval-nested-self-link", [["eval", d / "p", d / "g"]], d / "p" / "00" / "000001.label")
        # a scan inside a folder that may not be searched: the file itself is named
        folder = self.path("closed")
        folder.mkdir()
        shutil.copy(self.good_bin, folder / "scan.bin")
        folder.chmod(0)
        self.add("bin", "bin-in-unsearchable-folder", [["info", folder / "scan.bin"]], folder / "scan.bin",
                 unreadable=True)

    def npys(self) -> None:
        import io

        def npy(arr) -> bytes:
            buf = io.BytesIO()
            np.save(buf, arr, allow_pickle=True)
            return buf.getvalue()

        pts = self._points
        valid = npy(pts)
        self.mutations("npy", ".npy", valid, header_len=128)
        self.non_regular("npy", ".npy", self.scan_runs)
        arrays = {
            "complex": pts.astype(np.complex64), "bool": pts > 0, "object": pts.astype(object),
            "strings": pts.astype("<U8"), "structured": np.zeros(10, [("x", "f4"), ("y", "f4"), ("z", "f4")]),
            "1d": pts[:, 0], "3d": pts.reshape(1000, 4, 4), "5-columns": np.hstack([pts, pts[:, :1]]),
            "zero-rows": pts[:0], "nan": np.where(np.arange(4000)[:, None] == 3, np.nan, pts),
            "inf": np.where(np.arange(4000)[:, None] == 3, np.inf, pts), "scalar": np.float32(3.0),
            "datetime": pts[:, :3].astype("datetime64[s]"), "void": np.zeros((10, 3), "V4"),
        }
        for name, arr in arrays.items():
            self.scan("npy", f"npy-{name}", ".npy", npy(arr))
        for name, arr in {"float16": pts.astype(np.float16), "float64": pts.astype(np.float64),
                          "int32": (pts * 10).astype(np.int32), "big-endian": pts.astype(">f4"),
                          "fortran": np.asfortranarray(pts)}.items():
            self.scan("npy", f"npy-{name}-control", ".npy", npy(arr), accept=True)
        header = valid[: valid.index(b"\n") + 1]
        for name, shape in {"huge-shape": "(1000000000000, 4)", "negative-shape": "(-5, 4)",
                            "shape-words": "('a', 4)"}.items():
            h = header.replace(b"(4000, 4)", shape.encode())
            self.scan("npy", f"npy-header-{name}", ".npy", h + valid[len(header):])
        buf = io.BytesIO()
        np.savez(buf, points=pts)
        self.scan("npy", "npy-npz-content", ".npy", buf.getvalue())

    def _pcd(self, *, kind="ascii", fields="x y z intensity", size="4 4 4 4", type_="F F F F",
             count="1 1 1 1", width=None, height="1", points=None, data=None, body=None) -> bytes:
        pts = self._points[:500]
        n = len(pts)
        header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\n"
                  f"WIDTH {n if width is None else width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
                  f"POINTS {n if points is None else points}\nDATA {data or kind}\n").encode()
        if body is None:
            body = ("\n".join(" ".join(f"{v:.5f}" for v in row) for row in pts) + "\n").encode() if kind == "ascii" \
                else pts.tobytes()
        return header + body

    def pcds(self) -> None:
        for kind in ("ascii", "binary"):
            valid = self._pcd(kind=kind)
            self.mutations(f"pcd-{kind}", ".pcd", valid, header_len=valid.index(b"DATA") + 11)
            variants = {
                "negative-points": dict(points="-5"), "negative-width": dict(width="-500", points="-500"),
                "points-vs-width": dict(width="10", points="500"), "huge-points": dict(points="1000000000000"),
                "huge-width": dict(width="999999999999", points="999999999999"), "zero-points": dict(points="0", width="0"),
                "points-words": dict(points="many"), "duplicate-fields": dict(fields="x y z x"),
                "no-x": dict(fields="a y z intensity"), "size-count-mismatch": dict(size="4 4 4"),
                "type-unknown": dict(type_="F F Q F"), "size-2-float": dict(size="2 4 4 4"),
                "count-zero": dict(count="0 1 1 1"), "count-negative": dict(count="-1 1 1 1"),
                "count-words": dict(count="a b c d"), "fields-empty": dict(fields=""),
                "data-unknown": dict(data="zip"), "height-zero": dict(height="0"),
                "width-float": dict(width="500.5"),
            }
            for name, kw in variants.items():
                self.scan(f"pcd-{kind}", f"pcd-{kind}-{name}", ".pcd", self._pcd(kind=kind, **kw))
            nan_pts = self._points[:500].copy()
            nan_pts[::7, :3] = np.nan
            body = (("\n".join(" ".join(f"{v:.5f}" for v in row) for row in nan_pts) + "\n").encode()
                    if kind == "ascii" else nan_pts.tobytes())
            self.scan(f"pcd-{kind}", f"pcd-{kind}-nan-no-returns-control", ".pcd", self._pcd(kind=kind, body=body),
                      accept=True)
        ascii_rows = ("\n".join(" ".join(f"{v:.5f}" for v in row) for row in self._points[:500])).splitlines()
        for name, body in {
            "words-in-body": "\n".join(ascii_rows[:100] + ["one two three four"] + ascii_rows[101:]),
            "short-rows": "\n".join(r.rsplit(" ", 1)[0] for r in ascii_rows),
            "hex-values": "\n".join(["0x1 0x2 0x3 0x4"] * 500),
            "huge-exponents": "\n".join(["1e400 1e400 1e400 1"] * 500),
            "nan-words": "\n".join(["nan nan nan nan"] * 500),
            "inf-everywhere": "\n".join(["inf -inf inf inf"] * 500),
        }.items():
            self.scan("pcd-ascii", f"pcd-ascii-{name}", ".pcd", self._pcd(kind="ascii", body=(body + "\n").encode()))
        ring = self._pcd(kind="ascii", fields="x y z intensity ring", size="4 4 4 4 2", type_="F F F F U",
                         count="1 1 1 1 1", body=("\n".join(r + " 999" for r in ascii_rows) + "\n").encode())
        self.scan("pcd-ascii", "pcd-ascii-ring-beyond-rows", ".pcd", ring)
        ring = self._pcd(kind="ascii", fields="x y z intensity ring", size="4 4 4 4 4", type_="F F F F I",
                         count="1 1 1 1 1", body=("\n".join(r + " -3" for r in ascii_rows) + "\n").encode())
        self.scan("pcd-ascii", "pcd-ascii-ring-negative", ".pcd", ring)
        comp = self._pcd(kind="binary", data="binary_compressed", body=self.rng.bytes(300))
        self.scan("pcd-binary", "pcd-compressed-garbage", ".pcd", comp)
        comp = self._pcd(kind="binary", data="binary_compressed", body=np.array([10, 10**9], "<u4").tobytes() + b"x" * 10)
        self.scan("pcd-binary", "pcd-compressed-huge-size", ".pcd", comp)
        self.non_regular("pcd", ".pcd", self.scan_runs)

    def _ply(self, *, fmt="ascii", version="1.0", count=None, props=None, extra_header="", body=None,
             end=b"end_header\n") -> bytes:
        pts = self._points[:500]
        props = props if props is not None else ["property float x", "property float y", "property float z",
                                                 "property float intensity"]
        header = ("ply\n" + (f"format {fmt} {version}\n" if fmt is not None else "") + extra_header +
                  f"element vertex {len(pts) if count is None else count}\n" + "".join(p + "\n" for p in props)).encode()
        if body is None:
            if fmt == "ascii":
                body = ("\n".join(" ".join(f"{v:.5f}" for v in row) for row in pts) + "\n").encode()
            else:
                body = pts.astype(">f4" if fmt == "binary_big_endian" else "<f4").tobytes()
        return header + end + body

    def plys(self) -> None:
        for fmt in ("ascii", "binary_little_endian"):
            short = "ascii" if fmt == "ascii" else "binary"
            valid = self._ply(fmt=fmt)
            self.mutations(f"ply-{short}", ".ply", valid, header_len=valid.index(b"end_header") + 11)
            variants = {
                "negative-count": dict(count="-5"), "huge-count": dict(count="1000000000000"),
                "count-words": dict(count="lots"), "count-missing": dict(count=""), "zero-count": dict(count="0"),
                "count-float": dict(count="500.5"),
                "duplicate-property": dict(props=["property float x", "property float y", "property float z",
                                                  "property float x"]),
                "property-no-name": dict(props=["property float x", "property float y", "property float"]),
                "property-no-type": dict(props=["property", "property float y", "property float z"]),
                "property-unknown-type": dict(props=["property quad x", "property float y", "property float z"]),
                "list-property": dict(props=["property list uchar int x", "property float y", "property float z"]),
                "no-properties": dict(props=[]), "no-xyz": dict(props=["property float a", "property float b"]),
                "no-end-header": dict(end=b""), "end-header-no-newline": dict(end=b"end_header"),
                "face-before-vertex": dict(extra_header="element face 3\nproperty list uchar int vertex_indices\n"),
                "format-missing": dict(fmt=None), "format-no-value": dict(fmt="", version=""),
                "format-unknown": dict(fmt="binary_middle_endian"), "element-no-name": dict(extra_header="element\n"),
            }
            for name, kw in variants.items():
                self.scan(f"ply-{short}", f"ply-{short}-{name}", ".ply", self._ply(**({"fmt": fmt} | kw)))
        rows = ("\n".join(" ".join(f"{v:.5f}" for v in row) for row in self._points[:500])).splitlines()
        for name, body in {"words-in-body": rows[:50] + ["a b c d"] + rows[51:], "nan-words": ["nan nan nan nan"] * 500,
                           "hex-values": ["0x10 0x2 0x3 0"] * 500}.items():
            self.scan("ply-ascii", f"ply-ascii-{name}", ".ply", self._ply(body=("\n".join(body) + "\n").encode()))
        self.scan("ply-binary", "ply-big-endian-control", ".ply", self._ply(fmt="binary_big_endian"), accept=True)
        self.scan("ply-ascii", "ply-comments-control", ".ply",
                  self._ply(extra_header="comment made by hand\nobj_info nothing\n"), accept=True)
        pts = self._points[:500]
        rec = np.zeros(500, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "u1")])
        rec["x"], rec["y"], rec["z"], rec["ring"] = pts[:, 0], pts[:, 1], pts[:, 2], 255
        self.scan("ply-binary", "ply-binary-ring-beyond-rows", ".ply",
                  self._ply(fmt="binary_little_endian", props=["property float x", "property float y",
                                                               "property float z", "property uchar ring"],
                            body=rec.tobytes()))
        self.non_regular("ply", ".ply", self.scan_runs)

    def pcaps(self) -> None:
        for name, data in {"stub-100B": self.rng.bytes(100), "empty-magic": b"\xd4\xc3\xb2\xa1" + b"\0" * 20,
                           "garbage-4k": self.rng.bytes(4096)}.items():
            for meta in ("none", "garbage-json", "empty-json"):
                p = self.path(f"{name}.pcap")
                p.write_bytes(data)
                if meta == "garbage-json":
                    p.with_suffix(".json").write_text('{"not": "a sensor"}')
                elif meta == "empty-json":
                    p.with_suffix(".json").write_text("")
                self.add("pcap", f"pcap-{name}-{meta}", [["info", p]], p, names=(str(p), p.name, p.stem))
        osf = self.path("garbage.osf")
        osf.write_bytes(self.rng.bytes(2000))
        self.add("pcap", "osf-garbage", [["info", osf]], osf)
        real = SHARED / "ouster" / "OS-1-32-G_v2.1.1_1024x10.pcap"
        if real.exists():
            link = self.path(real.name)
            link.symlink_to(real)
            link.with_suffix(".json").symlink_to(real.with_suffix(".json"))
            for frame in ("999", "-1"):
                self.add("pcap", f"pcap-real-frame-{frame}", [["info", link, "--frame", frame]], link,
                         names=("--frame", "frame"))
            self.add("pcap", "pcap-real-frame-0-control", [["info", link, "--frame", "0"]], link, accept=True)
            meta = json.loads(real.with_suffix(".json").read_text())
            for key in ("columns_per_frame", "pixels_per_column"):  # the sensor's own pcap, metadata of no size
                zero = self.path(real.name)
                zero.symlink_to(real)
                bad = json.loads(json.dumps(meta))
                bad["data_format"][key] = 0
                zero.with_suffix(".json").write_text(json.dumps(bad))
                self.add("pcap", f"pcap-real-json-zero-{key}", [["info", zero]], zero.with_suffix(".json"),
                         names=(str(zero), zero.name, zero.stem))
        fifo = self.path("fifo.pcap")
        os.mkfifo(fifo)
        self.add("pcap", "pcap-fifo", [["info", fifo]], fifo)

    def _dataset(self, calib: bytes | None, poses: bytes | None, special: str = "") -> Path:
        root = self.path("ds")
        seq = root / "sequences" / "00"
        (seq / "velodyne").mkdir(parents=True)
        shutil.copy(self.good_bin, seq / "velodyne" / "000000.bin")
        for name, data in (("calib.txt", calib), ("poses.txt", poses)):
            if data is not None:
                (seq / name).write_bytes(data)
        if special == "calib-fifo":
            os.mkfifo(seq / "calib.txt")
        elif special == "poses-fifo":
            os.mkfifo(seq / "poses.txt")
        elif special == "calib-folder":
            (seq / "calib.txt").mkdir()
        elif special == "poses-folder":
            (seq / "poses.txt").mkdir()
        elif special == "poses-loop":
            (seq / "poses.txt").symlink_to("poses.txt")
        return root

    def calib_poses(self) -> None:
        eye = "1 0 0 0 0 1 0 0 0 0 1 0\n"
        cam = "P0: " + eye
        for name, text in {"Tr-3-numbers": cam + "Tr: 1 2 3\n", "Tr-words": cam + "Tr: a b c d e f g h i j k l\n",
                           "Tr-nan": cam + "Tr: nan 0 0 0 0 1 0 0 0 0 1 0\n", "Tr-inf": cam + "Tr: inf 0 0 0 0 1 0 0 0 0 1 0\n",
                           "Tr-singular": cam + "Tr: 0 0 0 0 0 0 0 0 0 0 0 0\n", "Tr-13-numbers": cam + "Tr: " + eye.strip() + " 5\n",
                           "Tr-empty": cam + "Tr:\n", "binary": None}.items():
            data = self.rng.bytes(500) if text is None else text.encode()
            root = self._dataset(data, eye.encode())
            self.add("calib.txt", f"calib-{name}", [["info", root]], root / "sequences/00/calib.txt")
        for special in ("calib-fifo", "calib-folder"):
            root = self._dataset(None, eye.encode(), special)
            self.add("calib.txt", special, [["info", root]], root / "sequences/00/calib.txt")
        root = self._dataset(b"P0: 1 0 0\n", eye.encode())
        self.add("calib.txt", "calib-without-Tr-control", [["info", root]], root, accept=True)
        for name, text in {"words": "a b c\n", "11-columns": "1 0 0 0 0 1 0 0 0 0 1\n", "nan": eye.replace("1", "nan", 1),
                           "inf": eye.replace("1", "inf", 1), "empty": "", "ragged": eye + "1 2 3\n",
                           "binary": None, "huge-line": " ".join(["1"] * 100000) + "\n"}.items():
            data = self.rng.bytes(500) if text is None else text.encode()
            root = self._dataset(None, data)
            self.add("poses.txt", f"poses-{name}", [["info", root]], root / "sequences/00/poses.txt")
        for special in ("poses-fifo", "poses-folder", "poses-loop"):
            root = self._dataset(None, None, special)
            self.add("poses.txt", special, [["info", root]], root / "sequences/00/poses.txt")
        root = self._dataset(None, (eye * 3).encode())
        self.add("poses.txt", "poses-more-than-frames-control", [["info", root]], root, accept=True)
        # folders: unreadable dataset, unreadable scan folder, a FIFO as the dataset
        root = self._dataset(None, None)
        (root / "sequences/00/velodyne").chmod(0)
        self.add("dataset", "dataset-unreadable-velodyne", [["info", root]], root / "sequences/00/velodyne",
                 unreadable=True)
        root = self._dataset(None, None)
        root.chmod(0)
        self.add("dataset", "dataset-unreadable-root", [["info", root]], root, unreadable=True)
        root = self._dataset(None, None)
        (root / "sequences/00/velodyne/000000.bin").chmod(0)
        self.add("dataset", "dataset-unreadable-scan", [["info", root]], root / "sequences/00/velodyne/000000.bin",
                 unreadable=True)
        empty = self.path("emptyds")
        empty.mkdir()
        self.add("dataset", "dataset-empty-folder", [["info", empty]], empty)

    def profiles(self) -> None:
        base = self.profile_dict
        bad_values = {
            "rows": [0, -1, 64.5, "64", None, True, [64], 10**7, float("nan")],
            "columns": [0, -2048, 2048.5, "x", None, 10**9, float("inf")],
            "fov_up_deg": [float("nan"), float("inf"), 1000, "up", None, [2]],
            "fov_down_deg": [float("nan"), -1000, {"a": 1}],
            "beam_altitudes_deg": [[1.0, 2.0], "many", [float("nan")] * 64, 5, [1000.0] * 64, [True] * 64],
            "beam_heights_m": [[0.1] * 3, [float("inf")] * 64, "h"],
            "organization": ["diagonal", 3, ["column_major"]],
            "intensity_scale": [0, -1, float("nan"), float("inf"), "x", [1]],
            "intensity_max": [0, -5, float("nan"), None],
            "min_range": [-1, float("nan"), float("inf"), 500.0],
            "max_range": [0, -10, float("nan"), float("inf"), 0.1],
            "near_range": [[0.031, -1.4, 12], "k", 5, {"k": float("nan"), "d": 0, "r_n": 12}, {"k": 0, "d": 0, "r_n": 12},
                           {"k": -1, "d": 0, "r_n": 12}, {"k": 0.03, "d": 0, "r_n": -12},
                           {"k": 0.03, "d": float("inf"), "r_n": 12}, {"k": 0.03, "zz": 1}, {"k": "x"}],
            "reflectivity_scale": [[0, 0], [1], [5, 1], [float("nan"), 1], [0, float("inf")], "wide", [1, 2, 3],
                                   {"lo": 0}],
            "incidence_exponent": [float("nan"), -1, 3, "one", None],
            "name": [None, 5, ["a"], ""],
            "vendor": [5, ["v"]],
            "extra": ["x", [1]],
        }
        for key, values in bad_values.items():
            for k, v in enumerate(values):
                d = dict(base)
                d[key] = v
                if key == "beam_altitudes_deg" and v is not None:
                    d.pop("beam_heights_m", None)
                text = json.dumps(d, allow_nan=True)
                self._profile(f"profile-{key}-{k}", text)
        for name, text in {"not-json": "{name: x", "list": "[1, 2]", "number": "3", "null": "null",
                           "empty": "", "depth-bomb": "[" * 100000 + "]" * 100000,
                           "binary": self.rng.bytes(300), "unknown-field": json.dumps(base | {"colour": "red"}),
                           "missing-rows": json.dumps({k: v for k, v in base.items() if k != "rows"}),
                           "min-above-max": json.dumps(base | {"min_range": 50.0, "max_range": 10.0}),
                           "fov-inverted": json.dumps(base | {"fov_up_deg": -30.0, "fov_down_deg": 5.0}),
                           "organised-wrong-size": json.dumps(base | {"organization": "column_major"}),  # the pair
                           "utf16": json.dumps(base).encode("utf-16")}.items():
            self._profile(f"profile-{name}", text)
        self._profile("profile-control", json.dumps(base), accept=True)

        def runs(p):
            return [["info", self.good_bin, "--sensor", p],
                    ["calibrate", "apply", self.good_bin, "--profile", p, "--out", p.parent / "out.npy"]]
        self.non_regular("profile", ".json", runs)

    def _profile(self, name: str, text: str | bytes, *, accept=False) -> None:
        p = self.path("profile.json")
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        # a valid profile that does not fit the scan (organised, another size): the error names the scan
        names = (str(p), p.name, self.good_bin.name) if "organised" in name else ()
        self.add("profile", name, [["info", self.good_bin, "--sensor", p],
                                   ["calibrate", "apply", self.good_bin, "--profile", p, "--out", p.parent / "o.npy"]],
                 p, accept=accept, names=names)

    def ontologies(self) -> None:
        base = self.onto_dict
        variants = {
            "learning-map-70000": base | {"learning_map": base["learning_map"] | {"70000": 1}},
            "learning-map-negative": base | {"learning_map": base["learning_map"] | {"-1": 1}},
            "learning-map-float-id": base | {"learning_map": base["learning_map"] | {"3.5": 1}},
            "learning-map-to-unknown-training": base | {"learning_map": base["learning_map"] | {"3": 99}},
            "learning-map-training-huge": base | {"learning_map": base["learning_map"] | {"3": 10**9},
                                                  "learning_map_inv": base["learning_map_inv"] | {str(10**9): 3}},
            "learning-map-inv-empty": base | {"learning_map_inv": {}},
            "learning-map-inv-raw-70000": base | {"learning_map_inv": base["learning_map_inv"] | {"1": 70000}},
            "learning-map-inv-negative-key": base | {"learning_map_inv": base["learning_map_inv"] | {"-3": 3}},
            "labels-id-70000": base | {"labels": base["labels"] | {"70000": "big"}},
            "labels-list": base | {"labels": ["void", "dirt"]},
            "colors-two-components": base | {"colors_rgb": base["colors_rgb"] | {"3": [1, 2]}},
            "colors-300": base | {"colors_rgb": base["colors_rgb"] | {"3": [300, 0, 0]}},
            "colors-negative": base | {"colors_rgb": base["colors_rgb"] | {"3": [-1, 0, 0]}},
            "colors-id-70000": base | {"colors_rgb": base["colors_rgb"] | {"70000": [1, 2, 3]}},
            "colors-string": base | {"colors_rgb": base["colors_rgb"] | {"3": "red"}},
            "stuff-70000": base | {"stuff": [70000]}, "ground-words": base | {"ground": ["grass"]},
            "ignore-99": base | {"ignore_training_ids": [99]}, "ignore-string": base | {"ignore_training_ids": "0"},
            "missing-learning-map": {k: v for k, v in base.items() if k != "learning_map"},
            "learning-map-bool": base | {"learning_map": base["learning_map"] | {"3": True}},
        }
        for name, d in variants.items():
            self._onto(f"ontology-{name}", ".json", json.dumps(d))
        for name, text in {"not-json": "{labels", "list": "[]", "number": "7", "empty": "", "binary": self.rng.bytes(200),
                           "depth-bomb": "[" * 100000 + "]" * 100000}.items():
            self._onto(f"ontology-json-{name}", ".json", text)
        import yaml

        # SemanticKITTI-style yaml over the ids the test labels use (0, 3, 4, 17, 19)
        kitti_like = {"labels": {0: "unlabeled", 3: "grass", 4: "tree", 17: "person", 19: "bush"},
                      "color_map": {0: [0, 0, 0], 3: [0, 255, 0], 4: [0, 100, 0], 17: [255, 0, 0], 19: [0, 50, 0]},
                      "learning_map": {0: 0, 3: 1, 4: 2, 17: 3, 19: 4},
                      "learning_map_inv": {0: 0, 1: 3, 2: 4, 3: 17, 4: 19}}
        for name, text in {"syntax-error": "labels: [unclosed\n", "tab-indent": "labels:\n\t0: x\n",
                           "list": "- 1\n- 2\n", "scalar": "hello\n", "empty": "",
                           "learning-map-70000": yaml.safe_dump(kitti_like | {"learning_map": {0: 0, 3: 1, 70000: 2}}),
                           "ids-yes-no": yaml.safe_dump(kitti_like).replace("17:", "yes:"),
                           "python-tag": "!!python/object/apply:os.system ['true']\n",
                           "anchors-bomb": "a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
                                           "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nlabels: [*c, *c, *c, *c, *c]\n",
                           "binary": self.rng.bytes(300)}.items():
            self._onto(f"ontology-yaml-{name}", ".yaml", text)
        self._onto("ontology-yaml-control", ".yaml", yaml.safe_dump(kitti_like), accept=True)
        self._onto("ontology-json-control", ".json", json.dumps(base), accept=True)
        self.non_regular("ontology", ".yaml", lambda p: [["eval", self.good_label, self.gt_label, "--ontology", p]])

    def _onto(self, name: str, suffix: str, text: str | bytes, *, accept=False) -> None:
        p = self.path(f"onto{suffix}")
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        self.add("ontology", name, [["eval", self.good_label, self.gt_label, "--ontology", p]], p, accept=accept)

    def outputs(self) -> None:
        def apply(out, *extra):
            return [["calibrate", "apply", self.good_bin, "--out", out, *extra]]

        d = self.path("folder.npy")
        d.mkdir()
        self.add("output", "out-is-a-folder", apply(d), d)
        d = self.path("o.npy")
        (d.parent / "bin-folder.bin").mkdir()
        self.add("output", "bin-is-a-folder", apply(d, "--bin", d.parent / "bin-folder.bin"), d.parent / "bin-folder.bin")
        d = self.path("o.npy")
        (d.parent / "o.profile.json").mkdir()
        self.add("output", "profile-beside-out-is-a-folder", apply(d), d.parent / "o.profile.json")
        f = self.path("plainfile")
        f.write_text("x")
        self.add("output", "out-parent-is-a-file", apply(f / "o.npy"), f / "o.npy", names=(str(f),))
        fifo = self.path("fifo.npy")
        os.mkfifo(fifo)
        self.add("output", "out-is-a-fifo", apply(fifo), fifo)
        locked = self.path("lockeddir")
        locked.mkdir()
        locked.chmod(0o555)
        self.add("output", "out-in-read-only-folder", apply(locked / "o.npy"), locked / "o.npy", unreadable=True,
                 names=(str(locked),))
        d = self.path("o.npy")
        self.add("output", "out-control", apply(d), d, accept=True)
        d = self.path("o.txt")
        self.add("output", "out-wrong-suffix", apply(d), d, names=("o.txt",))

    def build(self) -> list[Case]:
        for part in (self.bins, self.labels, self.npys, self.pcds, self.plys, self.pcaps, self.calib_poses,
                     self.profiles, self.ontologies, self.outputs):
            part()
        return self.cases


def _drop_dac() -> list[str] | None:
    """A command prefix that runs as root without the permission-bypass capabilities, or None."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    probe = subprocess.run([setpriv, "--bounding-set=-dac_override,-dac_read_search", "true"], capture_output=True)
    return [setpriv, "--bounding-set=-dac_override,-dac_read_search"] if probe.returncode == 0 else None


def classify(case: Case, argv: list[str], proc_rc: int | None, stderr: str) -> str:
    if proc_rc is None:
        return "hang"
    if case.accept:
        return "control" if proc_rc == 0 else "control-refused"
    if "Traceback" in stderr or proc_rc not in (0, 2):
        return "traceback"
    if proc_rc == 0:
        return "garbage-ok"
    lines = stderr.strip().splitlines()
    if len(lines) == 1 and lines[0].startswith("annotator: error: ") and any(n in lines[0] for n in case.names):
        return "clean"
    return "other"


def run_case(case: Case, repo: Path, timeout: float, prefix: list[str] | None) -> None:
    env = dict(os.environ, PYTHONPATH=str(repo), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE",
               ANNOTATOR_EMBEDDING_CACHE="")
    for argv in case.runs:
        if case.unreadable and prefix is None:
            case.results.append({"argv": argv, "class": "skipped", "rc": None, "stderr": "", "s": 0.0})
            continue
        cmd = (prefix if case.unreadable else []) + [sys.executable, "-m", "annotator", *argv]
        t = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, errors="replace", timeout=timeout,
                                  env=env, cwd=repo, stdin=subprocess.DEVNULL)
            rc, err = proc.returncode, proc.stderr
        except subprocess.TimeoutExpired as exc:
            rc, err = None, (exc.stderr or b"").decode(errors="replace") if isinstance(exc.stderr, bytes) else ""
        case.results.append({"argv": argv, "class": classify(case, argv, rc, err), "rc": rc,
                             "stderr": err.strip()[-600:], "s": round(time.perf_counter() - t, 2)})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", type=Path, default=REPO, help="checkout whose annotator the CLI runs (default: this one)")
    ap.add_argument("--timeout", type=float, default=15.0, help="seconds before a run counts as a hang")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, help="write every run (argv, class, exit code, stderr) here")
    ap.add_argument("--show", default="traceback,hang,garbage-ok,other,control-refused",
                    help="classes whose runs are listed after the table")
    args = ap.parse_args()
    prefix = _drop_dac()
    with tempfile.TemporaryDirectory(prefix="hostile-") as tmp:
        cases = Builder(Path(tmp)).build()
        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.workers) as pool:
            list(pool.map(lambda c: run_case(c, args.repo.resolve(), args.timeout, prefix), cases))
        wall = time.perf_counter() - t0
        for root, dirs, _ in os.walk(tmp):  # give the locked folders back their bits so cleanup works
            for d in dirs:
                os.chmod(os.path.join(root, d), stat.S_IRWXU)
    runs = [r for c in cases for r in c.results]
    print(f"repo {args.repo.resolve()}: {len(cases)} hostile inputs ({sum(c.accept for c in cases)} valid controls), "
          f"{len(runs)} CLI runs, {wall:.0f} s")
    if os.geteuid() == 0:
        print("running as root: chmod 000 does not stop root's reads, so the unreadable cases "
              + ("ran under setpriv without CAP_DAC_OVERRIDE/CAP_DAC_READ_SEARCH" if prefix is not None
                 else "were skipped (no setpriv)"))
    cats = sorted({c.category for c in cases}, key=[c.category for c in cases].index)
    print(f"\n{'category':<12} {'inputs':>6} {'runs':>5} " + " ".join(f"{k:>9}" for k in CLASSES[:-1]))
    for cat in cats + ["total"]:
        sel = [c for c in cases if cat in ("total", c.category)]
        counts = Counter(r["class"] for c in sel for r in c.results)
        print(f"{cat:<12} {len(sel):>6} {sum(len(c.results) for c in sel):>5} "
              + " ".join(f"{counts.get(k, 0):>9}" for k in CLASSES[:-1]))
    total = Counter(r["class"] for r in runs)
    if total.get("skipped"):
        print(f"skipped: {total['skipped']}")
    show = set(args.show.split(","))
    listed = [(c, r) for c in cases for r in c.results if r["class"] in show]
    if listed:
        print()
    for c, r in listed:
        last = r["stderr"].splitlines()[-1] if r["stderr"] else ""
        print(f"[{r['class']}] {c.name}: annotator {' '.join(Path(a).name if '/' in a else a for a in r['argv'])} "
              f"-> rc {r['rc']}: {last[:160]}")
    if args.json:
        args.json.write_text(json.dumps([{"category": c.category, "name": c.name, "accept": c.accept,
                                          "results": c.results} for c in cases], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
