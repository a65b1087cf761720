"""Reflectivity calibration: normals, incidence, eta fitting, scaling, cross-sensor, CLI, bad input.

Synthetic scenes with exact geometry check correctness; the RELLIS-3D frame checks behaviour on
real data (skipped with a message when ../shared/data is absent). No timing assertions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from annotator.cli import main
from annotator.core.errors import AnnotatorError
from annotator.core import Scan
from annotator.core.projection import row_shifts
from annotator.io import load_scan
from annotator.core.sensors import NearRangeModel, SensorProfile, load_profile
from calibration import (Calibration, Samples, calibrate, class_statistics, coefficient_of_variation, collect_samples,
                         estimate_normals, fit_cross_sensor, fit_incidence_exponent, fit_near_range, near_range_eta,
                         pair_points, quaternion_matrix, rankdata, read_extrinsics, spearman)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TRUE_ETA = NearRangeModel(k=0.05, d=-1.2, r_n=12.0)
C = 2.0e5  # LiDAR-equation constant of the synthetic scenes


def shared(*parts: str) -> Path:
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real test data not found: {path} (../shared/data is absent)")
    return path


# ------------------------------------------------------------------ synthetic scenes

def _profile(rows: int = 32, columns: int = 512, organization="column_major", **kw) -> SensorProfile:
    return SensorProfile(name="synthetic", rows=rows, columns=columns, fov_up_deg=10.0, fov_down_deg=-25.0,
                         organization=organization, intensity_scale=1.0, intensity_max=65535.0, min_range=0.3,
                         max_range=80.0, near_range=kw.pop("near_range", NearRangeModel()), **kw)


def _rays(profile: SensorProfile, stagger: np.ndarray | None = None) -> np.ndarray:
    """Unit rays (columns * rows, 3), column-major, SemanticKITTI azimuth convention per column."""
    h, w = profile.rows, profile.columns
    el = np.radians(np.linspace(profile.fov_up_deg, profile.fov_down_deg, h))
    col = np.arange(w)[:, None] + (np.zeros(h) if stagger is None else stagger)[None, :]
    az = np.pi * (1 - 2 * (col + 0.5) / w)
    el = np.broadcast_to(el[None, :], az.shape)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    return d.reshape(-1, 3)


def _scene(profile: SensorProfile, *, stagger=None, origin=(0.0, 0.0, 0.0), height: float = 1.5):
    """Ray cast ground (z = -height, two materials) and a slanted wall; returns geometry and truth.

    Returns points (N, 3) in the sensor frame, true normals (N, 3), rho (N,), labels (N,).
    """
    o = np.asarray(origin, float)
    d = _rays(profile, stagger)
    n_pts = len(d)
    t = np.full(n_pts, np.inf)
    normal = np.zeros((n_pts, 3))
    label = np.zeros(n_pts, np.uint32)
    # ground z = -height (world), class 1 (y > 0) / 2 (y <= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = (-height - o[2]) / d[:, 2]
    hit = (tg > 0) & (tg < t)
    t[hit] = tg[hit]
    normal[hit] = (0, 0, 1)
    p = o + d * tg[:, None]
    label[hit] = np.where(p[hit, 1] > 0, 1, 2)
    # wall x - 0.5 y = 10 (world), class 3
    wn = np.array([1.0, -0.5, 0.0]) / np.sqrt(1.25)
    with np.errstate(divide="ignore", invalid="ignore"):
        tw = (10.0 / np.sqrt(1.25) - o @ wn) / (d @ wn)
    hit = (tw > 0) & (tw < t)
    t[hit] = tw[hit]
    normal[hit] = wn
    label[hit] = 3
    valid = np.isfinite(t) & (t <= profile.max_range)
    t = np.where(valid, t, 0.0)
    normal = np.where(valid[:, None], normal, 0.0)
    normal *= np.where(np.sum(normal * d, axis=1) > 0, -1.0, 1.0)[:, None]
    rho = np.select([label == 1, label == 2, label == 3], [0.3, 0.5, 0.7], 0.0) * valid
    return (d * t[:, None]).astype(np.float32), normal.astype(np.float32), rho, np.where(valid, label, 0)


def _scan(profile: SensorProfile, points, intensity, labels=None, organised: bool = True) -> Scan:
    n = len(points)
    r = np.linalg.norm(points, axis=1)
    valid = (r >= profile.min_range) & (r <= profile.max_range)
    ring = column = None
    if organised:
        idx = np.arange(n)
        ring, column = (idx % profile.rows).astype(np.int32), (idx // profile.rows).astype(np.int32)
    return Scan(points=np.where(valid[:, None], points, 0).astype(np.float32), intensity=intensity.astype(np.float32),
                valid=valid, sensor=profile, format="synthetic", ring=ring, column=column,
                labels=None if labels is None else labels.astype(np.uint32))


def _lidar_intensity(points, normals, rho, eta=TRUE_ETA, noise: float = 0.0, seed: int = 0):
    r = np.linalg.norm(points, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.abs(np.sum(normals * points, axis=1)) / r
        raw = C * eta.eta(r, floor=0.0) * rho * cos / r ** 2
    raw = np.nan_to_num(raw) * (1 + noise * np.random.default_rng(seed).standard_normal(len(r)))
    return np.maximum(raw, 0)


def _angles(a, b):
    return np.degrees(np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0, 1)))


@pytest.fixture(scope="module")
def scene():
    prof = _profile()
    pts, nrm, rho, lab = _scene(prof)
    scan = _scan(prof, pts, _lidar_intensity(pts, nrm, rho), lab)
    return prof, scan, nrm, rho


# ------------------------------------------------------------------ normals and incidence

def test_range_image_normals_exact_on_planes(scene):
    prof, scan, truth, _ = scene
    est = estimate_normals(scan)
    v = scan.valid
    assert est.method == "range_image"
    err = _angles(est.normals[v], truth[v])
    assert np.median(err) < 0.5 and np.percentile(err, 90) < 5
    assert np.all(np.sum(est.normals[v] * scan.points[v], axis=1) <= 1e-6), "normals must face the sensor"
    assert np.allclose(np.linalg.norm(est.normals[v], axis=1), 1, atol=1e-4)
    assert not est.normals[~v].any()


def test_staggered_rows_are_destaggered():
    prof = _profile()
    stagger = (np.arange(prof.rows) % 4) * 5  # ring r fires (r % 4) * 5 columns late
    pts, nrm, rho, lab = _scene(prof, stagger=stagger)
    scan = _scan(prof, pts, _lidar_intensity(pts, nrm, rho), lab)
    shifts = row_shifts(scan.points, scan.ring, scan.column, scan.valid, prof.rows, prof.columns)
    assert np.array_equal((shifts - shifts[0]) % prof.columns, stagger % prof.columns)
    err = _angles(estimate_normals(scan).normals[scan.valid], nrm[scan.valid])
    assert np.median(err) < 0.5


def test_knn_fallback_for_clouds_that_do_not_project():
    prof = _profile(organization=None)
    pts, nrm, _, _ = _scene(prof)
    keep = np.linalg.norm(pts, axis=1) > 0
    rng = np.random.default_rng(1)
    # Three jittered copies per return: most points share a pixel with others.
    cloud = np.concatenate([pts[keep] + rng.normal(0, 0.002, pts[keep].shape) for _ in range(3)]).astype(np.float32)
    scan = _scan(prof, cloud, np.ones(len(cloud)), organised=False)
    est = estimate_normals(scan)
    assert est.method == "knn"
    err = _angles(est.normals[scan.valid], np.concatenate([nrm[keep]] * 3)[scan.valid])
    assert np.median(err) < 3


def test_calibration_recovers_constant_reflectivity(scene):
    prof, scan, _, rho = scene
    cal = calibrate(scan, prof.replace(near_range=TRUE_ETA))
    assert isinstance(cal, Calibration) and cal.normal_method == "range_image"
    for name in ("range", "cos_incidence", "intensity", "reflectivity", "near_range_reflectivity"):
        arr = getattr(cal, name)
        assert arr.dtype == np.float32 and arr.shape == (len(scan),) and np.isfinite(arr).all()
        assert not arr[~cal.valid].any(), f"{name} must be 0 for invalid points"
    m = cal.valid & (cal.cos_incidence > 0.15)  # away from the clamp
    ratio = cal.near_range_reflectivity[m] / (C * rho[m])
    assert np.median(np.abs(ratio - 1)) < 0.005
    # without the near-range model the near points are too dark by eta(R)
    near = m & (cal.range < 6)
    assert np.median(cal.reflectivity[near] / (C * rho[near])) < 0.7
    # raw intensity is strongly range dependent, the calibrated value is not
    assert abs(spearman(cal.near_range_reflectivity[m & (scan.labels == 3)], cal.range[m & (scan.labels == 3)])) < 0.2


def test_grazing_and_near_points_stay_finite():
    prof = _profile(rows=8, columns=64)
    pts = np.zeros((prof.points_per_scan, 3), np.float32)
    pts[:, 0] = np.linspace(0.2, 30, len(pts))  # a line of points: degenerate neighbourhoods
    pts[::7, 2] = 1e-4
    pts[5] = (0.35, 0, 0)  # valid for the loader (>= 0.3 m) but below calibrate's min_range
    inten = np.full(len(pts), 1e4, np.float32)
    cal = calibrate(_scan(prof, pts, inten), prof)
    for arr in (cal.cos_incidence, cal.reflectivity, cal.near_range_reflectivity):
        assert np.isfinite(arr).all()
    assert not cal.valid[5] and cal.near_range_reflectivity[5] == 0
    assert (cal.cos_incidence[cal.valid] >= 0.1 - 1e-7).all() and (cal.cos_incidence <= 1).all()


def test_near_range_eta_matches_profile_model():
    r = np.linspace(0, 20, 2001).astype(np.float32)
    for model in (NearRangeModel(), TRUE_ETA, NearRangeModel(k=0.5, d=2.0, r_n=5.0)):
        assert np.allclose(near_range_eta(r, model), model.eta(r), atol=1e-6)
    assert (near_range_eta(r, None) == 1).all()


def test_scale_comes_from_the_profile_not_the_scan(scene):
    prof, scan, _, _ = scene
    scaled = prof.replace(reflectivity_scale=(100.0, 5.0e4))
    a = calibrate(scan, prof)
    b = calibrate(scan, scaled)
    assert b.scale == pytest.approx(1 / 5.0e4) and b.scaled and not a.scaled
    assert np.allclose(b.reflectivity, a.reflectivity / 5.0e4, rtol=1e-5)
    # a brighter scan keeps its values relative to the same scale (no per-scan maximum)
    bright = _scan(prof, scan.points, scan.intensity * 3, scan.labels)
    assert np.allclose(calibrate(bright, scaled).near_range_reflectivity, 3 * b.near_range_reflectivity, rtol=1e-4)


# ------------------------------------------------------------------ fitting eta(R)

def test_fit_eta_curve_recovers_the_model_from_samples():
    rng = np.random.default_rng(0)
    n = 60_000
    label = rng.integers(1, 5, n).astype(np.int32)
    r = rng.uniform(1.0, 40.0, n).astype(np.float32)
    rho = np.array([0, 0.2, 0.4, 0.6, 0.8])[label]
    value = (C * rho * TRUE_ETA.eta(r, floor=0.0) * (1 + 0.05 * rng.standard_normal(n))).astype(np.float32)
    value[:500] *= 20  # outliers
    s = Samples(label=label, range=r, intensity=value, value=value, cos_incidence=np.ones(n, np.float32),
                all_value=value, all_range=r, scans=1)
    fit = fit_near_range(s, r_n=12.0)
    assert fit.model.k == pytest.approx(TRUE_ETA.k, rel=0.05)
    assert fit.model.d == pytest.approx(TRUE_ETA.d, abs=0.1)
    assert fit.amplitude == pytest.approx(1.0, abs=0.03)
    assert {c.label for c in fit.classes} == {1, 2, 3, 4}
    assert all(abs(c.median_residual) < 0.03 for c in fit.classes)
    profile = fit.apply_to(_profile())
    assert profile.near_range == fit.model and profile.reflectivity_scale == fit.reflectivity_scale
    assert SensorProfile.from_dict(json.loads(json.dumps(profile.to_dict()))).near_range == fit.model


def _angle_samples(gamma: float, n: int = 40_000, log_cos_noise: float = 0.0, seed: int = 1) -> Samples:
    """Labelled samples of I ~ rho cos^gamma / R^2 (eta = 1 beyond 12 m); value is I R^2 / cos as collected."""
    rng = np.random.default_rng(seed)
    label = rng.integers(1, 5, n).astype(np.int32)
    r = rng.uniform(12.5, 60.0, n).astype(np.float32)
    cos = rng.uniform(0.15, 1.0, n)
    rho = np.array([0, 0.2, 0.4, 0.6, 0.8])[label]
    i_r2 = C * rho * cos ** gamma * (1 + 0.03 * rng.standard_normal(n))
    measured_cos = np.clip(cos * np.exp(log_cos_noise * rng.standard_normal(n)), 0.1, 1.0)
    value = (i_r2 / measured_cos).astype(np.float32)
    return Samples(label=label, range=r, intensity=(i_r2 / r ** 2).astype(np.float32), value=value,
                   cos_incidence=measured_cos.astype(np.float32), all_value=value, all_range=r,
                   all_cos=measured_cos.astype(np.float32), scans=1)


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0, 1.4])
def test_incidence_exponent_is_recovered(gamma):
    fit = fit_incidence_exponent(_angle_samples(gamma), r_n=12.0)
    assert fit.gamma == pytest.approx(gamma, abs=0.03)
    assert fit.classes == (1, 2, 3, 4) and fit.spread_at(fit.gamma) <= fit.spread_at(1.0)


def test_incidence_exponent_stays_lambertian_without_evidence():
    # noisy normals pull the raw minimum below 1, but the gain is small: gamma stays 1
    fit = fit_incidence_exponent(_angle_samples(1.0, log_cos_noise=0.08), r_n=12.0)
    assert fit.gamma == 1.0 and not fit.fitted and "kept at 1" in fit.reason
    assert fit.grid[np.argmin(fit.spread)] < 1.0
    # no spread of incidence angles: nothing to measure
    s = _angle_samples(0.5)
    s.cos_incidence[:] = 0.5
    assert fit_incidence_exponent(s, r_n=12.0).gamma == 1.0


def test_incidence_exponent_enters_the_calibration_and_the_profile(scene):
    prof, scan, _, _ = scene
    flat = calibrate(scan, prof.replace(incidence_exponent=0.0))
    lambert = calibrate(scan, prof)
    v = flat.valid
    assert np.allclose(flat.reflectivity[v], flat.intensity[v] * flat.range[v] ** 2, rtol=1e-5)
    assert np.allclose(lambert.reflectivity[v] * lambert.cos_incidence[v], flat.reflectivity[v], rtol=1e-5)
    half = fit_near_range(_with_near(_angle_samples(0.5)), r_n=12.0)
    r = np.linspace(3, 11, 30)
    assert np.max(np.abs(half.model.eta(r) - TRUE_ETA.eta(r))) < 0.05
    profile = half.apply_to(prof)
    assert profile.incidence_exponent == pytest.approx(0.5, abs=0.03)
    assert SensorProfile.from_dict(json.loads(json.dumps(profile.to_dict()))).incidence_exponent == profile.incidence_exponent
    given = fit_near_range(_with_near(_angle_samples(0.5)), r_n=12.0, incidence_exponent=1.0)
    assert given.incidence.gamma == 1.0 and not given.incidence.fitted
    with pytest.raises(AnnotatorError, match="incidence_exponent"):
        SensorProfile.from_dict({**prof.to_dict(), "incidence_exponent": 3.0})


def _with_near(far: Samples) -> Samples:
    """``far`` plus near-range samples of the same classes (eta = TRUE_ETA), so eta can be fitted."""
    near = _angle_samples(0.5, seed=2)
    r = np.random.default_rng(3).uniform(1.5, 12.0, len(near.range)).astype(np.float32)
    eta = TRUE_ETA.eta(r, floor=0.0)
    cat = lambda a, b: np.concatenate([a, b])  # noqa: E731
    value = cat(far.value, near.value * eta)
    cos = cat(far.cos_incidence, near.cos_incidence)
    rng_m = cat(far.range, r)
    return Samples(label=cat(far.label, near.label), range=rng_m, intensity=value * cos / rng_m ** 2, value=value,
                   cos_incidence=cos, all_value=value, all_range=rng_m, all_cos=cos, scans=1)


def test_fit_from_a_synthetic_scan(scene):
    prof, _, nrm, rho = scene
    pts, nrm, rho, lab = _scene(prof)
    scan = _scan(prof, pts, _lidar_intensity(pts, nrm, rho, noise=0.02), lab)
    fit = fit_near_range(collect_samples([scan], prof), r_n=12.0)
    r = np.linspace(3, 11, 50)
    assert np.max(np.abs(fit.model.eta(r) - TRUE_ETA.eta(r))) < 0.05


def test_fit_without_labels_is_a_clear_error(scene):
    prof, scan, _, _ = scene
    unlabelled = _scan(prof, scan.points, scan.intensity)
    with pytest.raises(AnnotatorError, match="no labels"):
        collect_samples([unlabelled], prof)


# ------------------------------------------------------------------ statistics

def test_rank_statistics():
    assert np.array_equal(rankdata([10, 20, 20, 5]), [2, 3.5, 3.5, 1])
    x = np.arange(100.0)
    assert spearman(x, x ** 3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    stats = class_statistics({"v": np.r_[np.ones(50), np.arange(1, 51)]}, np.r_[x[:50], x[:50]],
                             np.r_[np.full(50, 1), np.full(50, 2)], {1: "flat", 2: "rising"})
    assert stats[0].cv == pytest.approx(0) and stats[1].spearman_range == pytest.approx(1)


# ------------------------------------------------------------------ cross-sensor

def test_quaternion_and_extrinsics(tmp_path):
    assert np.allclose(quaternion_matrix(1, 0, 0, 0), np.eye(3))
    assert np.allclose(quaternion_matrix(0, 0, 0, 1), np.diag([-1, -1, 1]))
    yml = tmp_path / "e.yaml"
    yml.write_text("a2b:\n  q: {w: 0.0, x: 0.0, y: 0.0, z: 1.0}\n  t: {x: 1.0, y: 2.0, z: 3.0}\n")
    m, key = read_extrinsics(yml)
    assert key == "a2b" and np.allclose(m[:3, 3], [1, 2, 3]) and np.allclose(m[:3, :3], np.diag([-1, -1, 1]))
    yml.write_text("a2b:\n  q: {w: 1.0}\n")
    with pytest.raises(AnnotatorError, match="needs q"):
        read_extrinsics(yml)


def test_cross_sensor_mapping_recovers_the_range_dependence():
    target_p = _profile(near_range=TRUE_ETA)
    source_p = _profile(rows=24, columns=400, organization=None).replace(name="source", intensity_max=255.0)
    offset = np.array([0.3, -0.2, 0.1])
    t_pts, t_n, t_rho, _ = _scene(target_p)
    s_pts_world, _, s_rho, _ = _scene(source_p, origin=offset)  # source sensor sits at +offset, same axes
    s_pts = s_pts_world  # points relative to the source origin
    facing = -t_pts / np.maximum(np.linalg.norm(t_pts, axis=1, keepdims=True), 1e-9)  # cos 1: only R and rho matter
    target = _scan(target_p, t_pts, _lidar_intensity(t_pts, facing, t_rho))
    source = _scan(source_p, s_pts, np.round(200 * s_rho), organised=False)  # vendor-calibrated 8 bit
    ext = np.eye(4)
    ext[:3, 3] = offset  # source -> target
    pairs = pair_points(source, target, ext, max_distance=0.15)
    assert pairs.direction == "as-given" and pairs.nn_median["as-given"] < pairs.nn_median["inverse"]
    assert pair_points(source, target, np.linalg.inv(ext), max_distance=0.15).direction == "inverse"
    cmap = fit_cross_sensor(source, target, pairs, target_p)
    mapped = cmap.apply(source)
    si, ti = pairs.source_index, pairs.target_index
    before = spearman(source.intensity[si], target.intensity[ti])
    after = spearman(mapped.intensity[si], target.intensity[ti])
    assert after > 0.95 and after > before + 0.2
    assert mapped.sensor.near_range == TRUE_ETA and mapped.sensor.intensity_scale == 1.0
    # the mapped scan is calibrated like the target, incidence exponent included
    fitted_target = target_p.replace(incidence_exponent=0.3)
    assert fit_cross_sensor(source, target, pairs, fitted_target).apply(source).sensor.incidence_exponent == 0.3


# ------------------------------------------------------------------ CLI and bad input

def _write_scan(path: Path, scan: Scan) -> Path:
    np.column_stack([scan.points, scan.intensity]).astype("<f4").tofile(path)
    return path


def test_cli_bad_input_writes_nothing(tmp_path, capsys, scene):
    prof, scan, _, _ = scene
    prof_path = tmp_path / "p.json"
    prof.save(prof_path)
    scan_path = _write_scan(tmp_path / "s.bin", scan)
    out = tmp_path / "out"
    # no labels
    assert main(["calibrate", "fit", str(scan_path), "--profile", str(prof_path), "--out", str(out / "f.json")]) == 2
    assert "no labels" in capsys.readouterr().err
    # labels that do not match the scan
    (tmp_path / "s.label").write_bytes(np.zeros(10, "<u4").tobytes())
    assert main(["calibrate", "fit", str(scan_path), "--profile", str(prof_path), "--out", str(out / "f.json")]) == 2
    assert "labels" in capsys.readouterr().err
    (tmp_path / "s.label").unlink()
    # a profile with missing / wrong fields
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "x", "rows": 4}))
    assert main(["calibrate", "apply", str(scan_path), "--profile", str(bad), "--out", str(out / "a.npy")]) == 2
    assert "missing" in capsys.readouterr().err
    bad.write_text(json.dumps({**prof.to_dict(), "near_range": {"k": "fast"}}))
    assert main(["calibrate", "apply", str(scan_path), "--profile", str(bad), "--out", str(out / "a.npy")]) == 2
    bad.write_text(json.dumps({**prof.to_dict(), "incidence_exponent": -1}))
    assert main(["calibrate", "apply", str(scan_path), "--profile", str(bad), "--out", str(out / "a.npy")]) == 2
    assert "incidence_exponent" in capsys.readouterr().err
    assert main(["calibrate", "fit", str(scan_path), "--profile", str(prof_path), "--out", str(out / "f.json"),
                 "--incidence-exponent", "steep"]) == 2
    assert "--incidence-exponent" in capsys.readouterr().err
    # a scan without intensity, and an all-invalid scan
    xyz = tmp_path / "xyz.npy"
    np.save(xyz, scan.points[scan.valid][:1000])
    assert main(["calibrate", "apply", str(xyz), "--out", str(out / "a.npy")]) == 2
    assert "no intensity" in capsys.readouterr().err
    zeros = tmp_path / "zeros.bin"
    np.zeros((1000, 4), "<f4").tofile(zeros)
    assert main(["calibrate", "apply", str(zeros), "--out", str(out / "a.npy")]) == 2
    assert not out.exists()


def test_cli_fit_apply_report_on_rellis(tmp_path, capsys):
    scan_path = shared("rellis", "000104.bin")
    prof = tmp_path / "os1.json"
    assert main(["calibrate", "fit", str(scan_path), "--out", str(prof)]) == 0
    fitted = load_profile(prof)
    assert fitted.near_range is not None and fitted.reflectivity_scale is not None
    report = json.loads((tmp_path / "os1.fit.json").read_text())
    assert report["profile"]["near_range"]["k"] == fitted.near_range.k
    assert {c["name"] for c in report["fit"]["classes"]} >= {"grass", "tree", "bush", "concrete"}
    assert main(["calibrate", "apply", str(scan_path), "--profile", str(prof), "--out", str(tmp_path / "c.npy"),
                 "--bin", str(tmp_path / "c.bin")]) == 0
    rec = np.load(tmp_path / "c.npy")
    assert rec.shape == (131072,) and int(rec["valid"].sum()) == 77708
    xyzirn = np.fromfile(tmp_path / "c.bin", "<f4").reshape(-1, 6)
    assert np.allclose(xyzirn[:, 5], rec["near_range_reflectivity"])
    pytest.importorskip("matplotlib")
    assert main(["calibrate", "report", str(scan_path), "--profile", str(prof), "--out", str(tmp_path / "r.png"),
                 "--classes", "grass,tree,concrete"]) == 0
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"
    out = capsys.readouterr().out
    assert "concrete" in out and "incidence exponent on these scans" in out


# ------------------------------------------------------------------ real data

@pytest.fixture(scope="module")
def rellis():
    return load_scan(shared("rellis", "000104.bin"))


def test_rellis_is_destaggered_and_calibrated(rellis):
    shifts = row_shifts(rellis.points, rellis.ring, rellis.column, rellis.valid, 64, 2048)
    step = np.diff(shifts[:8])  # the OS1-64 fires 4 column groups ~12 columns apart
    assert np.all(np.abs(np.abs(step[[0, 1, 2, 4, 5, 6]]) - 12) <= 1)
    cal = calibrate(rellis)
    assert int(cal.valid.sum()) == 77708 and cal.normal_ok[cal.valid].mean() > 0.95
    assert np.isfinite(cal.near_range_reflectivity).all()


def test_rellis_fit_makes_reflectivity_less_range_dependent(rellis):
    fit = fit_near_range(collect_samples([rellis], rellis.sensor), r_n=12.0)
    assert 0.005 < fit.model.k < 0.2 and fit.residual_rms < 0.1
    cal = calibrate(rellis, fit.apply_to(rellis.sensor))
    lab = rellis.labels & 0xFFFF
    # this OS1-64 hardly follows Lambert's cosine: the fit finds a small incidence exponent
    assert fit.incidence.fitted and fit.incidence.gamma < 0.3
    for cls in (3, 4, 19, 23, 33):  # grass, tree, bush, concrete, mud
        m = cal.valid & (lab == cls)
        raw = spearman(cal.intensity[m], cal.range[m])
        assert abs(spearman(cal.near_range_reflectivity[m], cal.range[m])) < abs(raw)
        if cls != 19:  # bush: two returns at 107.7 m (45x and 180x its median) dominate the plain CV
            assert coefficient_of_variation(cal.near_range_reflectivity[m]) < coefficient_of_variation(cal.intensity[m])


def test_rellis_cross_sensor_direction():
    vel = load_scan(shared("rellis", "vel000104.bin"))
    os1 = load_scan(shared("rellis", "000104.bin"))
    ext, _ = read_extrinsics(shared("rellis", "vel2os1.yaml"))
    pairs = pair_points(vel, os1, ext, max_distance=0.1)
    assert pairs.direction == "as-given"  # the file maps Velodyne points into the Ouster frame
    assert pairs.source_index.size > 3000


def test_demo_sequence_normals_and_fit(tmp_path):
    demo = pytest.importorskip("annotator.demo")
    demo.generate_demo(tmp_path / "demo", demo.DemoConfig(frames=2, seed=3))
    from annotator.io import open_dataset

    root = tmp_path / "demo" / "sequences" / "00"
    truth = json.loads((root / "demo_truth.json").read_text())["near_range"]
    ds = open_dataset(tmp_path / "demo")
    scans = [ds[i] for i in range(len(ds))]
    err = np.concatenate([_angles(estimate_normals(s).normals[s.valid],
                                  np.load(root / "normals" / f"{i:06d}.npy")[s.valid]) for i, s in enumerate(scans)])
    assert np.median(err) < 2.0
    fit = fit_near_range(collect_samples(scans, scans[0].sensor))
    r = np.linspace(3, 11, 30)
    assert np.max(np.abs(fit.model.eta(r) - NearRangeModel(**truth).eta(r))) < 0.05


def _random_cloud(profile: SensorProfile, n: int, rng: np.random.Generator) -> Scan:
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(profile.fov_down_deg, profile.fov_up_deg, n))
    r = rng.uniform(2.0, 30.0, n)
    p = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1).astype(np.float32)
    return Scan(points=p, intensity=rng.uniform(1, 200, n).astype(np.float32), valid=np.ones(n, bool),
                sensor=profile, format="synthetic")


def test_many_scans_in_one_process_calibrate_as_one_at_a_time():
    """Scans of many sizes in one thread (and in two at once) give the values of a fresh thread each.

    Hundreds of sizes overflow the per-thread scratch workspace; it used to be emptied in the
    middle of a call, so a later lookup of "pts" (or a quadrant's diagonal offsets) got a fresh,
    unfilled array: wrong values, inf or garbage, for a few scans per process.
    """
    import threading

    profile = SensorProfile(name="cloud", rows=8, columns=64, fov_up_deg=10.0, fov_down_deg=-20.0, intensity_max=255.0)
    rng = np.random.default_rng(0)
    scans = [_random_cloud(profile, 300 + 3 * k, rng) for k in range(700)]

    def in_fresh_thread(scan: Scan) -> np.ndarray:
        out = {}
        t = threading.Thread(target=lambda: out.setdefault("n", calibrate(scan, normals="range_image").near_range_reflectivity))
        t.start()
        t.join()
        return out["n"]

    alone = [in_fresh_thread(s) for s in scans]
    results: dict[int, np.ndarray] = {}

    def run(indices) -> None:
        for i in indices:
            results[i] = calibrate(scans[i], normals="range_image").near_range_reflectivity

    run(range(len(scans)))
    wrong = [i for i in range(len(scans)) if not np.array_equal(results[i], alone[i])]
    assert not wrong, f"{len(wrong)} scans calibrated in one thread differ from one at a time: {wrong[:5]}"
    threads = [threading.Thread(target=run, args=(range(k, len(scans), 2),)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wrong = [i for i in range(len(scans)) if not np.array_equal(results[i], alone[i])]
    assert not wrong, f"{len(wrong)} scans calibrated in two threads differ from one at a time: {wrong[:5]}"
