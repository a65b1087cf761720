"""Cross-sensor reflectivity: the map as a sensor-profile field, applied by calibration for every
command, the two map forms, the second demo sensor, and the unfitted-profile warning.

Sensor A is the demo's OS1-64-like sensor, sensor B the same scene seen by the VLP-32-like one
(same seed and poses, so both have exact labels and co-located points with identity extrinsics).
The RELLIS-3D pair checks the forms on real data (skipped when ../shared/data is absent).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from annotator.cli import main
from annotator.core.errors import AnnotatorError
from annotator.core.sensors import CrossSensorModel, load_profile
from annotator.io import load_scan, open_dataset
from annotator.prepared import PreparedScan
from calibration import (alternate_sectors, calibrate, fit_cross_sensor, held_out_agreement, near_range_eta,
                         pair_points, read_extrinsics, spearman)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
IDENTITY_YAML = "b2a:\n  q: {w: 1.0, x: 0.0, y: 0.0, z: 0.0}\n  t: {x: 0.0, y: 0.0, z: 0.0}\n"


def shared(*parts: str) -> Path:
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real test data not found: {path} (../shared/data is absent)")
    return path


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """Demo frame 0 of sensor A (os1-64) and sensor B (vlp-32c), maps B -> A of both forms, and B profiles."""
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("xs")
    generate_demo(root / "a", DemoConfig(frames=1, seed=0))
    generate_demo(root / "b", DemoConfig(frames=1, seed=0, sensor="vlp-32c"))
    a = open_dataset(root / "a").load(0)
    b = open_dataset(root / "b", "vlp-32c").load(0)
    pairs = pair_points(b, a, np.eye(4), direction="as-given")
    train = alternate_sectors(b.points[pairs.source_index])
    maps = {form: fit_cross_sensor(b, a, pairs, a.sensor, train=train, form=form)
            for form in ("raw", "near_range_reflectivity")}
    profiles = {}
    for form, m in maps.items():
        profiles[form] = m.source_profile(b.sensor).save(root / f"b2a_{form}.json")
    return {"root": root, "a": a, "b": b, "pairs": pairs, "train": train, "maps": maps, "profiles": profiles}


# ------------------------------------------------------------------ the profile field

def test_profile_field_round_trips_and_names_the_target(pair):
    path = pair["profiles"]["near_range_reflectivity"]
    prof = load_profile(path)
    cmap = prof.cross_sensor
    assert isinstance(cmap, CrossSensorModel) and cmap.target == "os1-64" and cmap.form == "near_range_reflectivity"
    assert cmap.target_near_range == pair["a"].sensor.near_range and cmap.target_intensity_scale == 65535.0
    assert prof.rows == 32 and prof.name == "vlp-32c"  # the source geometry stays
    assert load_profile(prof.save(path.with_name("again.json"))) == prof
    assert not prof.calibration_fitted  # the packaged os1-64 target was never fitted


def _bad(tmp_path: Path, change) -> Path:
    data = json.loads(json.dumps(load_profile("vlp-32c").to_dict()))
    data["cross_sensor"] = {"target": "os1-64", "form": "raw", "intercept": 1.0, "slope": 0.5,
                            "knots": [0.0, 10.0], "weights": [0.1, -0.1], "target_intensity_max": 65535.0}
    change(data["cross_sensor"])
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("change, message", [
    (lambda c: c.update(form="reflectivity"), "form must be raw or near_range_reflectivity"),
    (lambda c: c.update(weights=[0.1]), "2 knots but 1 weights"),
    (lambda c: c.update(knots=[10.0, 0.0]), "knots must increase"),
    (lambda c: c.update(intercept=float("nan")), "intercept must be a finite number"),
    (lambda c: c.update(slope="1"), "slope must be a finite number"),
    (lambda c: c.update(target=""), "target must be a non-empty string"),
    (lambda c: c.update(colour=1), "unknown cross_sensor field"),
    (lambda c: c.pop("slope"), "missing field"),
    (lambda c: c.update(knots=5), "knots must be a list"),
    (lambda c: c.update(target_near_range={"k": -1, "d": 0, "r_n": 5}), "near_range.k must be a finite number above 0"),
    (lambda c: c.update(target_reflectivity_scale=[2.0, 1.0]), "low < high"),
    (lambda c: c.update(target_intensity_max=0), "target_intensity_max must be above 0"),
    (lambda c: c.update(target_fitted="yes"), "target_fitted must be true or false"),
])
def test_bad_cross_sensor_fields_are_one_line_errors(tmp_path, capsys, change, message):
    path = _bad(tmp_path, change)
    with pytest.raises(AnnotatorError, match=message) as err:
        load_profile(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    scan = tmp_path / "s.bin"
    np.ones((40, 4), np.float32).tofile(scan)
    assert main(["info", str(scan), "--sensor", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and message.split()[0] in captured.err and "Traceback" not in captured.err


# ------------------------------------------------------------------ applied in one place

def test_calibration_applies_the_raw_form_map_like_the_mapped_scan(pair):
    b, cmap = pair["b"], pair["maps"]["raw"]
    prof = load_profile(pair["profiles"]["raw"])
    cal = calibrate(b, prof)
    old = calibrate(cmap.apply(b))  # the mapped scan of fit-cross's first version
    assert np.allclose(cal.near_range_reflectivity, old.near_range_reflectivity, rtol=1e-5, atol=0)
    assert cal.profile.near_range == pair["a"].sensor.near_range and cal.profile.cross_sensor is None
    own = calibrate(b)
    assert not np.allclose(cal.near_range_reflectivity[cal.valid], own.near_range_reflectivity[cal.valid])


def test_reflectivity_target_map_applied_to_a_scan_calibrates_to_its_values(pair):
    b, cmap = pair["b"], pair["maps"]["near_range_reflectivity"]
    mapped = cmap.apply(b)  # the scan-level form bench/calibration_accuracy.py and fit-cross's report use
    assert mapped.sensor.cross_sensor is None and mapped.sensor.intensity_scale == 1.0
    again, direct = calibrate(mapped), calibrate(b, cmap.source_profile(b.sensor))
    v = again.valid & direct.valid
    assert v.sum() > 0.99 * direct.valid.sum()
    assert np.allclose(again.near_range_reflectivity[v], direct.near_range_reflectivity[v], rtol=1e-3)


def test_reflectivity_target_map_is_consistent_with_the_target_model(pair):
    b = pair["b"]
    prof = load_profile(pair["profiles"]["near_range_reflectivity"])
    cal = calibrate(b, prof)
    v = cal.valid
    expect = prof.cross_sensor.predict(b.raw_intensity, cal.range, cal.cos_incidence)
    assert np.allclose(cal.near_range_reflectivity[v], expect[v], rtol=1e-6)
    # reflectivity = n * eta_target(R), intensity = reflectivity * cos^gamma / (R^2 scale): the target's own relations
    eta = near_range_eta(cal.range, prof.cross_sensor.target_near_range)
    assert np.allclose(cal.reflectivity[v], (cal.near_range_reflectivity * eta)[v], rtol=1e-5)
    back = cal.intensity * cal.range ** 2 / np.maximum(cal.cos_incidence, 0.1)
    assert np.allclose(back[v], cal.reflectivity[v], rtol=1e-3)
    assert np.isfinite(cal.near_range_reflectivity).all() and (cal.near_range_reflectivity[~v] == 0).all()


def test_both_maps_agree_with_the_target_on_held_out_pairs(pair):
    a, b, pairs, train = pair["a"], pair["b"], pair["pairs"], pair["train"]
    got = held_out_agreement(b, a, pairs, list(pair["maps"].values()), a.sensor, ~train)
    assert got["pairs"] > 2000
    # Measured: unmapped 0.71, raw form 0.59 (B's coarser normals enter the target's R^2 / cos), reflectivity
    # target 0.83. The raw form is only required to rank positively; the direct fit must beat both.
    assert got["raw"] > 0.3
    assert got["near_range_reflectivity"] > got["unmapped"] + 0.05 and got["near_range_reflectivity"] > got["raw"] + 0.1


def test_prepared_scan_channels_are_mapped(pair):
    b = pair["b"]
    for form in ("raw", "near_range_reflectivity"):
        prof = load_profile(pair["profiles"][form])
        prepared = PreparedScan(b, prof)
        cal = calibrate(b, prof)
        n = prepared.values("near_range_reflectivity")
        assert np.allclose(n[cal.valid], cal.near_range_reflectivity[cal.valid])
        inten = prepared.values("intensity")
        assert np.allclose(inten[cal.valid], cal.intensity[cal.valid])
        assert not np.allclose(inten[cal.valid], b.raw_intensity[cal.valid])  # the target's units, not B's 8 bits
        assert np.allclose(prepared.stored_intensity(), inten / 65535.0)
        assert prepared.computed["calibration"] == 1
    plain = PreparedScan(b)
    assert plain.stored_intensity() is b.intensity


def _mapped_values(pair, form: str, points: int) -> np.ndarray:
    b = pair["b"]
    cal = calibrate(b, load_profile(pair["profiles"][form]))
    assert len(cal) == points
    return np.where(cal.valid, cal.near_range_reflectivity, np.nan)


def test_serve_workspace_sees_mapped_reflectivity(pair):
    from annotator.workspace import Workspace

    path = pair["profiles"]["near_range_reflectivity"]
    ws = Workspace(pair["root"] / "b", profile=str(path), autosave=False)
    got = ws.session(0).prepared.values("near_range_reflectivity")
    assert np.allclose(got, _mapped_values(pair, "near_range_reflectivity", len(got)), equal_nan=True)


def test_train_inputs_are_mapped(pair):
    from annotator.core.ontology import load_ontology
    from annotator.prelabel import labelled_frames

    path = pair["profiles"]["near_range_reflectivity"]
    (frame,) = labelled_frames(pair["root"] / "b", "rxyzn", load_ontology("rellis"), sensor=str(path))
    proj = frame.prepared.projection
    want = _mapped_values(pair, "near_range_reflectivity", len(proj.lin))
    got = frame.images[4][proj.filled]
    assert np.allclose(got, want[proj.owner[proj.filled]], equal_nan=True)
    (plain,) = labelled_frames(pair["root"] / "b", "rxyzn", load_ontology("rellis"), sensor="vlp-32c")
    assert not np.allclose(plain.images[4][proj.filled], got, equal_nan=True)


def test_autolabel_worker_sees_mapped_reflectivity(pair, tmp_path):
    from annotator.batch import AutolabelConfig, Labeler

    path = pair["profiles"]["raw"]
    labeler = Labeler(str(pair["root"] / "b"), str(tmp_path / "out"), AutolabelConfig(sam=False), sensor=str(path))
    scan = labeler.dataset.load(0, labels=False)
    got = PreparedScan(scan).values("near_range_reflectivity")  # what keyframe() hands the model and proposals
    assert np.allclose(got, _mapped_values(pair, "raw", len(got)), equal_nan=True)


def test_export_writes_mapped_intensity(pair, tmp_path):
    from annotator.core.labels import read_labels
    from annotator.core.ontology import load_ontology
    from annotator.export import export

    path = pair["profiles"]["raw"]
    ds = open_dataset(pair["root"] / "b", str(path))
    export(ds, lambda i: read_labels(ds.frames[i].label_path), load_ontology("rellis"), tmp_path / "out", mmdet3d=True)
    records = np.fromfile(tmp_path / "out" / "sequences" / "00" / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    index = np.fromfile(tmp_path / "out" / "sequences" / "00" / "point_index" / "000000.index", "<u4")
    cal = calibrate(pair["b"], load_profile(path))
    assert np.allclose(records[:, 3], (np.where(cal.valid, cal.intensity, 0) / 65535.0)[index])  # valid points only
    assert records[:, 3].max() < 1.0 + 1e-6  # the target's stored form (raw / 65535), not 0-255


def test_calibrate_apply_uses_the_map(pair, tmp_path, capsys):
    b_bin = pair["root"] / "b" / "sequences" / "00" / "velodyne" / "000000.bin"
    path = pair["profiles"]["near_range_reflectivity"]
    assert main(["calibrate", "apply", str(b_bin), "--profile", str(path), "--out", str(tmp_path / "o.npy"),
                 "--bin", str(tmp_path / "o.bin")]) == 0
    rec = np.load(tmp_path / "o.npy")
    cal = calibrate(pair["b"], load_profile(path))
    assert np.allclose(rec["near_range_reflectivity"], cal.near_range_reflectivity)
    xyzirn = np.fromfile(tmp_path / "o.bin", np.float32).reshape(-1, 6)
    # the mapped intensity as the target's files store it (raw / 65535), as export writes it; not the file's 8 bits
    assert np.allclose(xyzirn[:, 3], np.where(cal.valid, cal.intensity, 0) / 65535.0)
    assert np.array_equal(xyzirn[:, 3], PreparedScan(pair["b"], load_profile(path)).stored_intensity())
    # fitting eta on a mapped profile would write the source's constants under the target's map
    assert main(["calibrate", "fit", str(b_bin), "--profile", str(path), "--out", str(tmp_path / "f.json")]) == 2
    assert "cross_sensor" in capsys.readouterr().err


def test_cli_end_to_end_fit_cross_then_every_command(pair, tmp_path, capsys):
    root = pair["root"]
    a_bin = root / "a" / "sequences" / "00" / "velodyne" / "000000.bin"
    b_bin = root / "b" / "sequences" / "00" / "velodyne" / "000000.bin"
    yml = tmp_path / "b2a.yaml"
    yml.write_text(IDENTITY_YAML)
    out = tmp_path / "map.json"
    assert main(["calibrate", "fit-cross", "--source", str(b_bin), "--source-sensor", "vlp-32c", "--target", str(a_bin),
                 "--extrinsics", str(yml), "--direction", "as-given", "--form", "near_range_reflectivity",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "reflectivity-target map" in printed and "map.profile.json" in printed
    stats = json.loads(out.read_text())["stats"]["evaluation"]["forms"]
    assert stats["near_range_reflectivity"] > stats["unmapped"]
    prof_path = tmp_path / "map.profile.json"
    assert load_profile(prof_path).cross_sensor.form == "near_range_reflectivity"
    assert main(["info", str(b_bin), "--sensor", str(prof_path)]) == 0
    assert "whose reflectivity constants were not fitted" in capsys.readouterr().err
    # --sensor, as every other command takes it (the README says so)
    assert main(["calibrate", "apply", str(b_bin), "--sensor", str(prof_path), "--out", str(tmp_path / "o.npy")]) == 0
    rec = np.load(tmp_path / "o.npy")
    want = calibrate(load_scan(b_bin, "vlp-32c"), load_profile(prof_path)).near_range_reflectivity
    assert np.array_equal(rec["near_range_reflectivity"], want)
    assert main(["export", str(root / "b"), "--sensor", str(prof_path), "--out", str(tmp_path / "exp"),
                 "--format", "mmdet3d"]) == 0
    exported = np.fromfile(tmp_path / "exp" / "sequences" / "00" / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    assert exported[:, 3].max() < 1.0 + 1e-6 and exported[:, 3].max() > 0  # Ouster stored form


# ------------------------------------------------------------------ the second demo sensor

def test_second_demo_sensor_sees_the_same_scene(pair):
    root = pair["root"]
    a, b = pair["a"], pair["b"]
    assert b.sensor.name == "vlp-32c" and len(b) == 32 * 1800 and b.labels is not None
    v = b.valid
    i = b.intensity[v]
    assert i.max() <= 255 and np.array_equal(i, np.round(i)) and i.max() > 100  # vendor-style 8 bit
    truth_a = json.loads((root / "a" / "sequences" / "00" / "demo_truth.json").read_text())
    truth_b = json.loads((root / "b" / "sequences" / "00" / "demo_truth.json").read_text())
    assert "vendor" in truth_b and "vendor" not in truth_a and truth_a["instances"] == truth_b["instances"]
    assert (root / "a" / "sequences" / "00" / "poses.txt").read_text() == (root / "b" / "sequences" / "00" / "poses.txt").read_text()
    # co-located points carry the same class
    pairs = pair["pairs"]
    same = (a.labels[pairs.target_index] & 0xFFFF) == (b.labels[pairs.source_index] & 0xFFFF)
    assert same.mean() > 0.95
    # a different response: B's intensity ranks A's raw intensity poorly, its true reflectivity well
    rho_b = np.load(root / "b" / "sequences" / "00" / "reflectivity" / "000000.npy")
    si, ti = pairs.source_index, pairs.target_index
    assert spearman(b.intensity[si], rho_b[si]) > spearman(b.intensity[si], a.intensity[ti])


# ------------------------------------------------------------------ the unfitted-default warning

def test_info_warns_for_an_unfitted_profile_only(pair, tmp_path, capsys):
    a_bin = pair["root"] / "a" / "sequences" / "00" / "velodyne" / "000000.bin"
    assert main(["info", str(a_bin)]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'os1-64' is an unfitted default" in err and "calibrate fit" in err
    fitted = load_profile("os1-64")
    fitted = fitted.replace(extra={**fitted.extra, "calibration_fit": {"k": 0.03}})
    path = fitted.save(tmp_path / "fitted.json")
    assert main(["info", str(a_bin), "--sensor", str(path), "--json"]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and json.loads(captured.out)["sensor"] == "os1-64"


# ------------------------------------------------------------------ RELLIS-3D pair

def test_rellis_both_map_forms_beat_the_unmapped_intensity():
    vel = load_scan(shared("rellis", "vel000104.bin"))
    os1 = load_scan(shared("rellis", "000104.bin"))
    ext, _ = read_extrinsics(shared("rellis", "vel2os1.yaml"))
    pairs = pair_points(vel, os1, ext)
    train = alternate_sectors(vel.points[pairs.source_index])
    maps = [fit_cross_sensor(vel, os1, pairs, os1.sensor, train=train, form=f) for f in ("raw", "near_range_reflectivity")]
    got = held_out_agreement(vel, os1, pairs, maps, os1.sensor, ~train)
    assert got["pairs"] > 2000
    assert got["raw"] > got["unmapped"] + 0.1 and got["near_range_reflectivity"] > got["unmapped"] + 0.1


def test_one_rigid_transform_for_pairing_and_propagation():
    from annotator.core.geometry import transform_points as core
    from annotator.propagation import to_world
    from calibration import quaternion_matrix, transform_points

    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(0.9, 0.1, -0.2, 0.3)
    m[:3, 3] = [1000.0, -2000.0, 3.0]  # far from the origin: float64 keeps the centimetres
    p = np.random.default_rng(0).normal(0, 20, (100, 3)).astype(np.float32)
    want = p.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    assert core(p, m).dtype == np.float64 and np.allclose(core(p, m), want, atol=1e-9)
    assert np.array_equal(to_world(p, m), core(p, m))
    assert transform_points(p, m).dtype == np.float32 and np.array_equal(transform_points(p, m), core(p, m).astype(np.float32))
