"""Every real file in ../shared/data loads with its exact counts."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.io import load_scan, open_dataset
from annotator.core.labels import semantic_of

from conftest import shared_file


def test_rellis_ouster_bin(rellis_bin):
    scan = load_scan(rellis_bin)
    assert scan.format == "rellis-ouster-bin" and scan.sensor.name == "os1-64"
    assert len(scan) == 131_072 and scan.num_valid == 77_708
    assert scan.organized and (scan.sensor.rows, scan.sensor.columns) == (64, 2048)
    # column-major: index = column * 64 + ring
    assert scan.ring[65] == 1 and scan.column[65] == 1
    assert scan.points.dtype == np.float32 and scan.intensity.dtype == np.float32
    assert not scan.valid[np.all(scan.points == 0, axis=1)].any()
    assert scan.labels is not None and scan.labels.dtype == np.uint32
    counts = dict(zip(*np.unique(semantic_of(scan.labels), return_counts=True)))
    assert counts[17] == 1_310  # person
    assert set(counts) == {0, 3, 4, 17, 18, 19, 23, 31, 33}
    assert scan.raw_intensity.max() == pytest.approx(754.0, abs=0.01)


def test_rellis_ply_is_the_same_scan_with_firmware_reflectivity(rellis_bin, rellis_ply):
    ply = load_scan(rellis_ply)
    ref = load_scan(rellis_bin)
    assert ply.format == "ply" and len(ply) == 131_072 and ply.num_valid == 77_708
    assert ply.organized and ply.sensor.name == "os1-64"
    np.testing.assert_array_equal(ply.points, ref.points)
    assert {"reflectivity", "ring", "range", "t", "noise"} <= set(ply.extra)
    assert ply.extra["reflectivity"].dtype == np.uint16 and ply.extra["reflectivity"].max() > 0
    np.testing.assert_array_equal(ply.ring, ref.ring)
    # PLY stores raw intensity; the bin stores raw / 65535.
    np.testing.assert_allclose(ply.intensity, ref.intensity * 65535, rtol=1e-5)


def test_kitti_bin(kitti_bin):
    scan = load_scan(kitti_bin)
    assert scan.format == "kitti-bin" and scan.sensor.name == "hdl-64e"
    assert len(scan) == 123_266 and not scan.organized and scan.labels is None
    assert 0 <= scan.intensity.min() and scan.intensity.max() <= 1.0


def test_velodyne_vlp32c():
    scan = load_scan(shared_file("rellis", "vel000104.bin"))
    assert scan.format == "vlp-bin" and scan.sensor.name == "vlp-32c"
    assert len(scan) == 37_334 and scan.intensity.max() > 1.5


def test_semantickitti_layout_with_labels():
    root = shared_file("semantickitti")
    ds = open_dataset(root)
    assert ds.layout == "semantic-kitti" and len(ds) == 1 and ds.sequences == ["00"]
    scan = ds[0]
    assert len(scan) == 50 and scan.labels is not None
    assert set(np.unique(semantic_of(scan.labels))) <= {0, 50, 52, 70, 71, 80}


def test_o3dml_npy_xyz_only():
    scan = load_scan(shared_file("semantickitti-o3dml", "000750_points.npy"))
    assert scan.format == "npy" and len(scan) == 86_139
    assert "no_intensity" in scan.extra and not scan.intensity.any()


def test_ouster_pcap_three_frames_of_128x1024():
    pytest.importorskip("ouster.sdk", reason="ouster-sdk not installed")
    pcap = shared_file("ouster", "OS-1-128_v2.3.0_1024x10_lb_n3.pcap")
    ds = open_dataset(pcap)
    assert len(ds) == 3
    for i in range(3):
        scan = ds[i]
        assert scan.format == "ouster" and scan.organized
        assert (scan.sensor.rows, scan.sensor.columns) == (128, 1024) and len(scan) == 131_072
        assert 100_000 < scan.num_valid < 115_000
    # rows come from the sensor: ring 0 looks up (about +21 deg), the last ring down.
    elev = np.degrees(np.arcsin(scan.points[:, 2] / np.maximum(np.linalg.norm(scan.points, axis=1), 1e-6)))
    top = scan.valid & (scan.ring == 0)
    bottom = scan.valid & (scan.ring == 127)
    assert np.median(elev[top]) > 19 and np.median(elev[bottom]) < -19


def test_ouster_os1_32_pcap():
    pytest.importorskip("ouster.sdk", reason="ouster-sdk not installed")
    scan = load_scan(shared_file("ouster", "OS-1-32-G_v2.1.1_1024x10.pcap"))
    assert (scan.sensor.rows, scan.sensor.columns) == (32, 1024) and len(scan) == 32 * 1024


def test_dataset_listing_is_lazy(tmp_path, monkeypatch):
    src = np.zeros((10, 4), np.float32)
    src[:, 0] = np.arange(1, 11)
    seq = tmp_path / "sequences" / "00" / "velodyne"
    seq.mkdir(parents=True)
    for k in range(5):
        src.tofile(seq / f"{k:06d}.bin")
    import annotator.io._dataset as dsmod

    calls = []
    monkeypatch.setattr(dsmod, "load_scan", lambda *a, **k: calls.append(a))
    ds = open_dataset(tmp_path)
    assert len(ds) == 5 and calls == []
    assert ds.frames[3].label_path == tmp_path / "sequences" / "00" / "labels" / "000003.label"


def test_poses_with_calibration(tmp_path):
    seq = tmp_path / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    np.array([[1, 0, 0, 0]], np.float32).tofile(seq / "velodyne" / "000000.bin")
    (seq / "poses.txt").write_text("1 0 0 5 0 1 0 0 0 0 1 0\n")
    # Tr swaps axes: velodyne x -> camera z
    (seq / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 0 -1 0 0 0 0 -1 0 1 0 0 0\n")
    ds = open_dataset(tmp_path)
    pose = ds.pose(0)
    tr = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
    cam = np.eye(4)
    cam[0, 3] = 5
    np.testing.assert_allclose(pose, np.linalg.inv(tr) @ cam @ tr)
    assert ds[0].pose is not None
