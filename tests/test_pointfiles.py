"""PCD and PLY readers keep every field; the RELLIS-3D layout and --format override."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from annotator.cli import main
from annotator.io import load_scan, open_dataset

from conftest import shared_file


def _cloud(n=300, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    inten = rng.uniform(0, 255, n).astype(np.float32)
    ring = rng.integers(0, 32, n).astype(np.uint16)
    return xyz, inten, ring


def _write_pcd(path, xyz, inten, ring, kind):
    header = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\n"
              f"COUNT 1 1 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA {kind}\n")
    if kind == "ascii":
        body = "\n".join(f"{a:.6f} {b:.6f} {c:.6f} {i:.3f} {r}" for (a, b, c), i, r in zip(xyz, inten, ring)) + "\n"
        path.write_bytes(header.encode() + body.encode())
    else:
        rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")])
        rec["x"], rec["y"], rec["z"] = xyz.T
        rec["intensity"], rec["ring"] = inten, ring
        path.write_bytes(header.encode() + rec.tobytes())


@pytest.mark.parametrize("kind", ["ascii", "binary"])
def test_pcd_fields(tmp_path, kind):
    xyz, inten, ring = _cloud()
    xyz[5] = np.nan  # organised PCDs mark no-returns with NaN: invalid, slot kept
    path = tmp_path / f"c_{kind}.pcd"
    _write_pcd(path, xyz, inten, ring, kind)
    scan = load_scan(path)
    assert scan.format == "pcd" and len(scan) == 300 and scan.num_valid == 299 and not scan.valid[5]
    np.testing.assert_allclose(scan.points[scan.valid], xyz[scan.valid], atol=1e-5)
    np.testing.assert_allclose(scan.intensity, inten, atol=1e-3)
    np.testing.assert_array_equal(scan.ring, ring)
    assert np.isfinite(scan.points).all()


def test_pcd_binary_compressed_through_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    xyz, inten, _ = _cloud()
    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(xyz)
    pcd.point.intensity = o3d.core.Tensor(inten[:, None])
    path = tmp_path / "c.pcd"
    o3d.t.io.write_point_cloud(str(path), pcd, compressed=True)
    assert b"binary_compressed" in path.read_bytes()[:400]
    scan = load_scan(path)
    np.testing.assert_allclose(scan.points, xyz, atol=1e-6)
    np.testing.assert_allclose(scan.intensity, inten, atol=1e-4)


def test_ply_ascii(tmp_path):
    xyz, inten, _ = _cloud(20)
    lines = ["ply", "format ascii 1.0", "element vertex 20", "property float x", "property float y",
             "property float z", "property float intensity", "property ushort reflectivity", "end_header"]
    lines += [f"{a} {b} {c} {i} {k}" for k, ((a, b, c), i) in enumerate(zip(xyz, inten))]
    path = tmp_path / "a.ply"
    path.write_text("\n".join(lines) + "\n")
    scan = load_scan(path)
    np.testing.assert_allclose(scan.points, xyz, rtol=1e-5)
    assert scan.extra["reflectivity"].tolist() == list(range(20))


def test_truncated_ply_is_reported(tmp_path, rellis_ply, capsys):
    path = tmp_path / "t.ply"
    path.write_bytes(rellis_ply.read_bytes()[:100_000])
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and str(path) in err


def test_rellis_layout_and_format_override(tmp_path, rellis_bin, capsys):
    seq = tmp_path / "Rellis-3D" / "00004"
    (seq / "os1_cloud_node_kitti_bin").mkdir(parents=True)
    (seq / "os1_cloud_node_semantickitti_label_id").mkdir()
    os.symlink(rellis_bin, seq / "os1_cloud_node_kitti_bin" / "000104.bin")
    os.symlink(shared_file("rellis", "000104.label"), seq / "os1_cloud_node_semantickitti_label_id" / "000104.label")
    (seq / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    ds = open_dataset(tmp_path / "Rellis-3D")
    assert ds.layout == "rellis" and len(ds) == 1 and ds.sequences == ["00004"]
    scan = ds[0]
    assert scan.labels is not None and scan.pose is not None and scan.organized
    # forcing the KITTI loader reads the same file as an unorganised HDL-64 cloud
    assert main(["info", str(seq / "os1_cloud_node_kitti_bin" / "000104.bin"), "--format", "kitti-bin", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "kitti-bin" and not info["organized"] and info["has_labels"]
    assert info["label_counts"]["17"] == 1310


def test_info_json_of_rellis(rellis_bin, capsys):
    assert main(["info", str(rellis_bin), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {k: info[k] for k in ("format", "points", "valid_points", "organized", "rows", "columns", "has_labels")} == {
        "format": "rellis-ouster-bin", "points": 131072, "valid_points": 77708, "organized": True,
        "rows": 64, "columns": 2048, "has_labels": True}
    assert sum(info["label_counts"].values()) == 131072
