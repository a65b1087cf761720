"""The synthetic demo sequence: layout, ground truth consistency, determinism and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from annotator.cli import main
from annotator.demo import CLASS_NAMES, GROUND_CLASSES, DemoConfig, generate_demo
from annotator.core.labels import instance_of, read_labels, semantic_of
from annotator.core.sensors import NearRangeModel, load_profile

N = 64 * 2048
FRAMES = 2


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    summary = generate_demo(out, DemoConfig(frames=FRAMES, seed=0))
    assert summary.frames == FRAMES and "2 demo frames" in summary.line()
    return out / "sequences" / "00"


def load(seq: Path, i: int):
    pts = np.fromfile(seq / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)
    labels = read_labels(seq / "labels" / f"{i:06d}.label", len(pts))
    rho = np.load(seq / "reflectivity" / f"{i:06d}.npy")
    normals = np.load(seq / "normals" / f"{i:06d}.npy")
    return pts, labels, rho, normals


def files_of(seq: Path) -> dict[str, bytes]:
    return {str(p.relative_to(seq)): p.read_bytes() for p in sorted(seq.rglob("*")) if p.is_file()}


def test_files_line_up(seq):
    for i in range(FRAMES):
        assert (seq / "velodyne" / f"{i:06d}.bin").stat().st_size == N * 16
        pts, labels, rho, normals = load(seq, i)
        assert labels.shape == rho.shape == (N,) and normals.shape == (N, 3)
        assert rho.dtype == normals.dtype == np.float32
    poses = np.loadtxt(seq / "poses.txt").reshape(-1, 3, 4)
    assert poses.shape[0] == FRAMES
    rot = poses[:, :, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-6)
    assert np.linalg.norm(poses[1, :, 3] - poses[0, :, 3]) == pytest.approx(1.0, abs=0.1)
    calib = (seq / "calib.txt").read_text().split()
    assert calib[0] == "Tr:" and np.allclose(np.array(calib[1:], float), np.eye(4)[:3].ravel())
    truth = json.loads((seq / "demo_truth.json").read_text())
    assert truth["seed"] == 0 and truth["frames"] == FRAMES
    assert {int(c) for c in truth["reflectivity"]} == set(CLASS_NAMES)


def test_no_returns_and_normals(seq):
    for i in range(FRAMES):
        pts, labels, rho, normals = load(seq, i)
        empty = np.all(pts == 0, axis=1)
        assert 0.2 < empty.mean() < 0.7
        assert np.array_equal(labels == 0, empty)
        assert np.all(rho[empty] == 0) and np.all(normals[empty] == 0)
        assert np.all((rho[~empty] > 0) & (rho[~empty] < 1))
        np.testing.assert_allclose(np.linalg.norm(normals[~empty], axis=1), 1.0, atol=1e-5)
        assert np.all(np.sum(normals[~empty] * pts[~empty, :3], axis=1) <= 1e-4)  # face the sensor
        r = np.linalg.norm(pts[~empty, :3], axis=1)
        assert r.min() >= 0.3 and r.max() <= 120.0


def test_organised_column_major(seq):
    pts = load(seq, 0)[0].reshape(2048, 64, 4)
    alt = np.asarray(load_profile("os1-64").beam_altitudes_deg)
    valid = np.any(pts != 0, axis=2)
    el = np.degrees(np.arcsin(pts[..., 2] / np.maximum(np.linalg.norm(pts[..., :3], axis=2), 1e-9)))
    np.testing.assert_allclose(el[valid], np.broadcast_to(alt, (2048, 64))[valid], atol=1e-3)
    az = np.arctan2(pts[..., 1], pts[..., 0])
    expect = np.angle(np.exp(-2j * np.pi * np.arange(2048) / 2048))[:, None]
    assert np.abs(np.angle(np.exp(1j * (az - expect)))[valid]).max() < 1e-4


def test_intensity_obeys_lidar_equation(seq):
    truth = json.loads((seq / "demo_truth.json").read_text())
    eta_model = NearRangeModel(**truth["near_range"])
    assert eta_model != load_profile("os1-64").near_range  # calibration must fit, not copy
    ratios, near = [], 0
    for i in range(FRAMES):
        pts, labels, rho, normals = load(seq, i)
        raw = np.rint(pts[:, 3].astype(np.float64) * truth["intensity_scale"])
        r = np.linalg.norm(pts[:, :3].astype(np.float64), axis=1)
        valid = r > 0
        assert np.mean(raw[valid] >= 65535) < 0.01
        cos = np.abs(np.sum(normals * pts[:, :3], axis=1)) / np.maximum(r, 1e-9)
        eta = eta_model.eta(r, floor=0.0)
        ok = valid & (raw >= 100) & (raw < 60000) & (eta > 0.05)
        near += np.count_nonzero(ok & (r < truth["near_range"]["r_n"]))
        ratios.append(raw[ok] * r[ok] ** 2 / (truth["intensity_constant"] * rho[ok] * cos[ok] * eta[ok]))
    ratios = np.concatenate(ratios)
    assert len(ratios) > 10000 and near > 5000
    assert np.median(ratios) == pytest.approx(1.0, abs=0.02)
    spread = np.subtract(*np.percentile(ratios, [84, 16])) / 2
    assert 0.5 * truth["noise_rel"] < spread < 2 * truth["noise_rel"]


def test_classes_and_instances(seq):
    seen = set()
    for i in range(FRAMES):
        labels = load(seq, i)[1]
        sem, inst = semantic_of(labels), instance_of(labels)
        seen |= set(np.unique(sem).tolist())
        ground = np.isin(sem, GROUND_CLASSES)
        assert np.all(inst[ground] == 0) and np.all(inst[~ground & (sem > 0)] > 0)
        vehicle = np.count_nonzero(sem == 8)
        people = np.unique(inst[sem == 17], return_counts=True)[1]
        assert vehicle >= 200 and people.max() >= 200, (i, vehicle, people.max())
        for k in np.unique(inst[inst > 0]):  # one class per instance
            assert len(np.unique(sem[inst == k])) == 1
    assert set(CLASS_NAMES) <= seen


def test_cli_regenerates_identical_bytes(seq, tmp_path, capsys):
    out = tmp_path / "again"
    assert main(["demo-data", str(out), "--frames", str(FRAMES), "--seed", "0"]) == 0
    assert "demo frames" in capsys.readouterr().out
    assert files_of(out / "sequences" / "00") == files_of(seq)
    # a previous demo output may be overwritten; stale frames beyond the new count go away
    assert main(["demo-data", str(out), "--frames", "1", "--seed", "3"]) == 0
    again = files_of(out / "sequences" / "00")
    assert "velodyne/000001.bin" not in again
    assert again["velodyne/000000.bin"] != (seq / "velodyne" / "000000.bin").read_bytes()


def test_cli_refuses_foreign_folder(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["demo-data", str(tmp_path), "--frames", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("annotator: error:") and "not empty" in err and "\n" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    assert main(["demo-data", str(tmp_path / "x"), "--frames", "0"]) == 2


def test_cli_sensor_must_be_a_packaged_name(tmp_path, capsys):
    """A profile .json is refused in one line: the demo's files are read back by the packaged name."""
    from annotator.core.sensors import asset_path

    custom = tmp_path / "mine.json"
    custom.write_text(asset_path("sensors", "vlp-32c.json").read_text())
    for bad in (str(custom), "nope"):
        assert main(["demo-data", str(tmp_path / "out"), "--frames", "1", "--sensor", bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("annotator: error:") and "vlp-32c" in err and "\n" not in err, err
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def street(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("street")
    assert main(["demo-data", str(out), "--frames", "1", "--scene", "urban"]) == 0
    return out / "sequences" / "00"


def test_the_street_is_labelled_in_semantic_kitti_classes(street):
    """Road, parking, sidewalk, terrain, buildings, vegetation, trunks, cars and poles in view, every
    class a SemanticKITTI id; the classes without instances have instance 0, every other object its own."""
    from annotator.core.ontology import load_ontology
    from annotator.demo import URBAN_CLASS_NAMES, URBAN_STUFF

    pts, labels, rho, normals = load(street, 0)
    sem, inst = semantic_of(labels), instance_of(labels)
    counts = dict(zip(*np.unique(sem[sem > 0], return_counts=True)))
    assert set(counts) <= set(URBAN_CLASS_NAMES) <= set(load_ontology("semantic-kitti").labels)
    for cls in (10, 40, 44, 48, 50, 70, 71, 72, 80):  # car, road, parking, sidewalk, building, ..., pole
        assert counts.get(cls, 0) >= 100, (cls, counts)
    stuff = np.isin(sem, URBAN_STUFF)
    assert np.all(inst[stuff] == 0) and np.all(inst[~stuff & (sem > 0)] > 0)
    truth = json.loads((street / "demo_truth.json").read_text())
    assert truth["scene"] == "urban" and truth["sensor_height_m"] == pytest.approx(1.73)
    assert {int(c) for c in truth["reflectivity"]} == set(URBAN_CLASS_NAMES)


def test_the_sidewalk_stands_a_curb_above_the_road_beside_it(street):
    """A sidewalk point whose 8 nearest road or parking points (across the ground) lie within a
    metre stands about ``curb_m`` above them: the step a stuff split has to find without intensity."""
    import open3d.core as o3c

    pts, labels, _, _ = load(street, 0)
    sem = semantic_of(labels)
    walk, road = pts[sem == 48, :3], pts[np.isin(sem, (40, 44)), :3]
    flat = lambda p: o3c.Tensor(np.c_[p[:, :2], np.zeros(len(p))].astype(np.float32))  # noqa: E731
    nns = o3c.nns.NearestNeighborSearch(flat(road))
    nns.knn_index()
    idx, d2 = (a.numpy() for a in nns.knn_search(flat(walk), 8))
    beside = d2.max(axis=1) < 1.0
    step = walk[beside, 2] - np.median(road[idx[beside].astype(np.int64), 2], axis=1)
    assert beside.sum() > 200
    assert np.median(step) == pytest.approx(DemoConfig().curb_m, abs=0.03)


def test_an_unknown_scene_is_one_line(tmp_path, capsys):
    with pytest.raises(Exception, match="--scene city: use one of offroad, urban"):
        DemoConfig(scene="city")
    assert main(["demo-data", str(tmp_path / "x"), "--scene", "city"]) == 2
    assert "\n" not in capsys.readouterr().err.strip()
    assert not (tmp_path / "x").exists()
