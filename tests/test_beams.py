"""Point files from sensors with no packaged profile: the beams are read off the scan."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from annotator.core.beams import FIT_SHARE, POINTS_PER_PIXEL, beam_fit, infer_profile, uniform_profile
from annotator.core.projection import project
from annotator.core.sensors import load_profile
from annotator.core.errors import AnnotatorError
from annotator.io import load_scan, open_dataset

VLP16_ALTITUDES = np.arange(-15.0, 16.0, 2.0)  # no packaged profile has these beams


def spinning_scan(altitudes, columns=1800, seed=0, drop=0.3, height=1.2):
    """Points of a spinning sensor over flat ground and a ring of walls: one return per beam and
    azimuth step, ``drop`` of them missing (sky, absorbers); (N, 3) float32 and each point's beam."""
    rng = np.random.default_rng(seed)
    alt = np.radians(np.asarray(altitudes, float))
    az = -2 * np.pi * (np.arange(columns) + 0.5) / columns
    a, e = np.meshgrid(az, alt, indexing="ij")
    ring = np.broadcast_to(np.arange(len(alt)), a.shape)
    wall = rng.uniform(8.0, 40.0, columns)[:, None]  # metres to a wall in each direction
    ground = np.where(e < -1e-3, height / np.maximum(np.tan(-e), 1e-6), np.inf)
    r = np.minimum(wall / np.cos(e), ground / np.cos(e))
    keep = rng.random(a.shape) > drop
    x, y, z = r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)
    pts = np.stack([x[keep], y[keep], z[keep]], 1).astype(np.float32)
    return pts, ring[keep].astype(np.uint16)


def write_pcd(path, pts, ring=None, intensity=None):
    names = ["x", "y", "z", "intensity"] + (["ring"] if ring is not None else [])
    rec = np.zeros(len(pts), dtype=[(n, "<u2" if n == "ring" else "<f4") for n in names])
    rec["x"], rec["y"], rec["z"] = pts.T
    rec["intensity"] = np.full(len(pts), 40.0) if intensity is None else intensity
    if ring is not None:
        rec["ring"] = ring
    header = (f"VERSION 0.7\nFIELDS {' '.join(names)}\nSIZE {' '.join('2' if n == 'ring' else '4' for n in names)}\n"
              f"TYPE {' '.join('U' if n == 'ring' else 'F' for n in names)}\nCOUNT {' '.join('1' for _ in names)}\n"
              f"WIDTH {len(pts)}\nHEIGHT 1\nPOINTS {len(pts)}\nDATA binary\n")
    path.write_bytes(header.encode() + rec.tobytes())
    return path


def test_a_16_beam_pcd_gets_its_own_beams_not_an_hdl64(tmp_path):
    pts, beam = spinning_scan(VLP16_ALTITUDES)
    scan = load_scan(write_pcd(tmp_path / "vlp16.pcd", pts))
    prof = scan.sensor
    assert prof.name == "inferred-16x1800" and "inferred_from" in prof.extra
    np.testing.assert_allclose(sorted(prof.beam_altitudes_deg), VLP16_ALTITUDES, atol=0.01)
    beams_per_row = lambda proj: np.array([len(np.unique(beam[proj.pixel_row == k])) for k in range(proj.shape[0])])  # noqa: E731
    proj = project(scan)
    assert proj.shape[0] == 16 and (beams_per_row(proj) == 1).all()  # every beam a row of its own
    assert (proj.filled.sum(axis=1) > 0.8 * proj.shape[1]).all()
    # before, as an HDL-64E: the beams above +2 deg were clamped into row 0, and most rows empty
    old = project(load_scan(tmp_path / "vlp16.pcd", "hdl-64e"))
    assert beams_per_row(old)[0] == 7 and (beams_per_row(old) == 0).sum() > 40
    assert proj.owned_share > 2 * old.owned_share


def test_the_ring_field_gives_the_beams_whatever_their_numbers(tmp_path):
    pts, ring = spinning_scan(VLP16_ALTITUDES, seed=1)
    scan = load_scan(write_pcd(tmp_path / "r.pcd", pts, ring=ring + 1))  # numbered 1..16: no ring 0
    assert scan.sensor.rows == 16 and "ring field" in scan.sensor.description
    np.testing.assert_allclose(sorted(scan.sensor.beam_altitudes_deg), VLP16_ALTITUDES, atol=0.01)
    proj = project(scan)
    top = np.argmax(VLP16_ALTITUDES[ring])  # a point of the +15 deg beam is in row 0
    assert proj.pixel_row[top] == 0


def test_a_packaged_sensor_keeps_its_profile(tmp_path):
    vlp32 = load_profile("vlp-32c")
    pts, _ = spinning_scan(vlp32.beam_altitudes_deg, drop=0.2)
    scan = load_scan(write_pcd(tmp_path / "vlp32.pcd", pts))
    assert scan.sensor.name == "vlp-32c"  # its calibration and beams, not a copy read off the scan
    assert beam_fit(scan.points, scan.valid, vlp32) < 0.01


def non_repetitive_scan(n=30000, seed=3, height=1.2):
    """A forward-looking scanner without beams (a Livox-like rosette, integrated: directions
    strewn over 70 x 50 degrees) over flat ground and walls 8-40 m away; (N, 3) float32."""
    rng = np.random.default_rng(seed)
    a = np.radians(rng.uniform(-35.0, 35.0, n))
    e = np.radians(rng.uniform(-38.0, 12.0, n))
    wall = rng.uniform(8.0, 40.0)
    ground = np.where(e < -1e-3, height / np.maximum(np.tan(-e), 1e-6), np.inf)
    r = np.minimum(wall / (np.cos(e) * np.cos(a)), ground / np.cos(e))
    return np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], 1).astype(np.float32)


def test_a_scan_without_beams_gets_a_grid_over_its_own_field_of_view(tmp_path):
    pts = non_repetitive_scan()
    scan = load_scan(write_pcd(tmp_path / "livox.pcd", pts))
    prof = scan.sensor
    assert prof.inferred and prof.beam_altitudes_deg is None and "no beams" in prof.description
    assert prof.fov_up_deg == pytest.approx(12.0, abs=0.5) and prof.fov_down_deg == pytest.approx(-38.0, abs=0.5)
    proj = project(scan)
    assert proj.shape == (prof.rows, prof.columns)
    seen = np.unique(proj.pixel_col)
    step_az, step_el = 360.0 / prof.columns, (prof.fov_up_deg - prof.fov_down_deg) / prof.rows
    assert step_az == pytest.approx(step_el, rel=0.05)  # square pixels
    filled = proj.filled[:, seen]
    assert filled.mean() > 0.5  # most pixels where it looks see a point ...
    assert len(pts) / filled.sum() == pytest.approx(POINTS_PER_PIXEL, rel=0.25)  # ... each about this many
    # as an HDL-64E (what such a file was read as before): the 13 degrees below -25 clamped into the last row
    old = project(load_scan(tmp_path / "livox.pcd", "hdl-64e"))
    assert (old.pixel_row == old.shape[0] - 1).mean() > 0.2
    assert (proj.pixel_row == proj.shape[0] - 1).mean() < 0.02


def test_points_without_beams_lie_between_any_profiles_beams(tmp_path):
    rng = np.random.default_rng(2)
    pts = (rng.normal(size=(20000, 3)) * [20, 20, 2]).astype(np.float32)
    scan = load_scan(write_pcd(tmp_path / "cloud.pcd", pts))
    assert scan.sensor.inferred and scan.sensor.beam_altitudes_deg is None
    # elevations strewn between the beams sit a quarter of the spacing off them
    fit = beam_fit(scan.points, scan.valid, load_profile("os1-128"))
    assert 0.2 < fit < 0.3 and fit > FIT_SHARE
    assert uniform_profile(pts[:50], np.ones(50, bool)) is None  # too few points to size a grid: hdl-64e stays


def test_infer_profile_needs_beams():
    pts, ring = spinning_scan(VLP16_ALTITUDES)
    assert infer_profile(pts, np.ones(len(pts), bool), ring=np.zeros(len(pts), np.uint16)) is None
    assert infer_profile(pts[:3], np.ones(3, bool)) is None


def test_every_frame_of_a_dataset_gets_frame_0s_beams(tmp_path):
    folder = tmp_path / "scans"
    folder.mkdir()
    for k, drop in enumerate((0.3, 0.3)):
        alts = VLP16_ALTITUDES if k == 0 else VLP16_ALTITUDES[1:]  # frame 1: its top beam saw only sky
        write_pcd(folder / f"{k:06d}.pcd", spinning_scan(alts, seed=k, drop=drop)[0])
    ds = open_dataset(folder)
    second = ds.load(1)  # loaded first: still frame 0's beams
    first = ds.load(0)
    assert second.sensor == first.sensor and second.sensor.rows == 16
    alone = load_scan(folder / "000001.pcd")
    assert alone.sensor.rows == 15


def test_info_says_the_sensor_was_read_off_the_scan(tmp_path):
    path = write_pcd(tmp_path / "vlp16.pcd", spinning_scan(VLP16_ALTITUDES)[0])
    out = subprocess.run([sys.executable, "-m", "annotator", "info", str(path)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    line = next(l for l in out.stdout.splitlines() if l.strip().startswith("sensor "))
    assert "inferred from vlp16.pcd (its elevation histogram): 16 beams +15.0 to -15.0 deg" in line
    assert "--sensor PROFILE.json" in line
    saved = tmp_path / "mine.json"
    load_scan(path).sensor.save(saved)  # the profile passed back (as calibrate fit writes it): no such line
    given = subprocess.run([sys.executable, "-m", "annotator", "info", str(path), "--sensor", str(saved)],
                           capture_output=True, text=True)
    assert given.returncode == 0 and "inferred-16x1800" in given.stdout and "  sensor  " not in given.stdout


@pytest.mark.parametrize("columns", [1024, 1800])
def test_the_azimuth_steps_are_read_off_the_scan(tmp_path, columns):
    pts, _ = spinning_scan(VLP16_ALTITUDES, columns=columns, drop=0.4)
    scan = load_scan(write_pcd(tmp_path / f"c{columns}.pcd", pts))
    assert scan.sensor.columns == columns


def test_a_kitti_style_bin_of_another_sensor_gets_its_beams(tmp_path):
    """x, y, z, intensity float32 records, as tools converting a recording to KITTI's layout write
    them: before, an 8-bit intensity made any such file a VLP-32C, a 0-1 one an HDL-64E."""
    pts, _ = spinning_scan(VLP16_ALTITUDES)
    for name, intensity in (("eight_bit.bin", 40.0), ("remission.bin", 0.4)):
        path = tmp_path / name
        np.column_stack([pts, np.full(len(pts), intensity, np.float32)]).astype("<f4").tofile(path)
        scan = load_scan(path, labels=False)
        assert scan.sensor.rows == 16 and "inferred_from" in scan.sensor.extra, name
        assert scan.sensor.intensity_max == (255.0 if intensity > 1 else 1.0)
    np.save(tmp_path / "cloud.npy", pts)
    assert load_scan(tmp_path / "cloud.npy").sensor.rows == 16
    # the sensors we ship keep theirs
    vlp32, _ = spinning_scan(load_profile("vlp-32c").beam_altitudes_deg, drop=0.2)
    np.column_stack([vlp32, np.full(len(vlp32), 40.0, np.float32)]).astype("<f4").tofile(tmp_path / "vlp32.bin")
    assert load_scan(tmp_path / "vlp32.bin", labels=False).sensor.name == "vlp-32c"


HDL32_ALTITUDES = np.linspace(-30.67, 10.67, 32)  # nuScenes' HDL-32E


def test_a_nuscenes_pcd_bin_reads_its_five_fields_and_ring(tmp_path):
    pts, ring = spinning_scan(HDL32_ALTITUDES[::-1], columns=1084, drop=0.2, height=1.84)
    records = np.column_stack([pts, np.full(len(pts), 12.0), ring]).astype("<f4")  # x, y, z, intensity, ring
    path = tmp_path / "n008-2018-08-01-15-16-36-0400__LIDAR_TOP__1533151603547590.pcd.bin"
    records.tofile(path)
    scan = load_scan(path)
    assert scan.format == "nuscenes-bin" and len(scan) == len(pts)
    np.testing.assert_array_equal(scan.ring, ring)
    assert scan.sensor.rows == 32 and "ring field" in scan.sensor.description
    np.testing.assert_allclose(sorted(scan.sensor.beam_altitudes_deg), HDL32_ALTITUDES, atol=0.01)
    assert project(scan).pixel_row[np.argmax(HDL32_ALTITUDES[::-1][ring])] == 0  # the top beam's row
    # read as KITTI's four fields, a file of 4k points would have been garbage: now its name says five
    torn = tmp_path / "torn.pcd.bin"
    torn.write_bytes(records.tobytes()[:-4])
    with pytest.raises(AnnotatorError, match=r"torn.pcd.bin.*multiple of 20 B \(float32 x,y,z,intensity,ring records\)"):
        load_scan(torn)


def test_a_click_on_a_scan_without_beams_gets_its_object(tmp_path, sam_model):
    """The demo's scene seen by a forward-looking scanner without beams, as a PCD without rings:
    one click on the nearest tree gives that tree, with the real SAM model."""
    import cv2

    from annotator.core.labels import instance_of, semantic_of
    from annotator.demo import DemoConfig, DemoScene
    from annotator.segmenter import SamSegmenter
    from annotator.session import Session

    rng = np.random.default_rng(0)
    a, e = np.radians(rng.uniform(-35.0, 35.0, 40000)), np.radians(rng.uniform(-38.0, 38.0, 40000))
    rays = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1)
    frame = DemoScene(DemoConfig(frames=1)).frame(0, directions=rays)
    hit = frame.range > 0
    path = write_pcd(tmp_path / "ahead.pcd", frame.points[hit, :3], intensity=frame.raw[hit])
    truth = frame.labels[hit]
    session = Session.open(path, preset="rin", segmenter=SamSegmenter())
    assert session.scan.sensor.elevation_grid
    proj = session.prepared.projection
    trees = (semantic_of(truth) == 4) & (instance_of(truth) > 0)
    ids, counts = np.unique(instance_of(truth)[trees], return_counts=True)
    tree = trees & (instance_of(truth) == ids[np.argmax(counts)])  # the tree with the most points
    pix = proj.image_of(tree, fill=False) & proj.filled
    depth = cv2.distanceTransform(pix.astype(np.uint8), cv2.DIST_L2, 3)
    r, c = np.unravel_index(np.argmax(depth), depth.shape)
    mask = session.prompt().click(int(proj.owner[r, c]))
    assert (mask & tree).sum() / (mask | tree).sum() > 0.8
