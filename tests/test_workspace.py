"""Workspace and Session as a core without the app: eviction, history, threads, export names."""

from __future__ import annotations

import threading
import zipfile
import io as _io

import numpy as np
import pytest

from annotator.core.labels import read_labels, semantic_of
from annotator.prepared import PreparedScan
from annotator.session import Session
from annotator.workspace import Workspace


class DiskSegmenter:
    """A deterministic 2D segmenter for threading tests: pixels within 3 of a positive click,
    minus those within 1 of a negative one. It reads the scan's pseudo-RGB image as SAM would."""

    def __init__(self) -> None:
        self.calls = 0
        self.lock = threading.Lock()

    def predict(self, prepared, preset, positive, negative=(), *, new=None, box=None, state=None, suggested=None):
        image = prepared.pseudo_rgb(preset)
        h, w = image.shape[:2]
        rr, cc = np.indices((h, w))
        mask = np.zeros((h, w), bool)
        for r, c in np.asarray(positive).reshape(-1, 2):
            mask |= (abs(rr - r) <= 3) & (abs(cc - c) <= 3)
        for r, c in np.asarray(negative).reshape(-1, 2):
            mask &= ~((abs(rr - r) <= 1) & (abs(cc - c) <= 1))
        with self.lock:
            self.calls += 1
        from annotator.candidates import Candidate
        from annotator.segmenter import Segmentation

        return Segmentation([Candidate(mask & prepared.projection.filled, 1.0, "segment")], {}, 0,
                            np.zeros((0, 2)), np.zeros(0))


def _scans(folder, n=6, points=3000):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    for k in range(n):
        pts = np.zeros((points, 4), np.float32)
        pts[:, :3] = rng.uniform(-30, 30, (points, 3))
        pts[:, 2] = rng.uniform(-2, 2, points)
        pts[:, 3] = rng.uniform(0, 1, points)
        pts.tofile(folder / f"{k:06d}.bin")
    return folder


def test_eviction_keeps_unsaved_edits_and_open_prompts(tmp_path):
    ws = Workspace(_scans(tmp_path / "scans"), labels_dir=tmp_path / "labels", keep=2, autosave=False,
                   segmenter=DiskSegmenter())
    s0 = ws.session(0)
    s0.assign(np.arange(100), semantic=3, instance=0)
    handle = ws.session(1).prompt()
    for k in range(2, 6):
        ws.session(k)
    open_now = ws.open_sessions()
    assert 0 in open_now, "a session with unsaved edits must never be evicted"
    assert 1 in open_now, "a session with an open prompt must never be evicted"
    assert ws.session(0) is s0 and s0.dirty
    handle.close()
    s0.save()
    ws.session(2), ws.session(3)
    assert 0 not in ws.open_sessions() and 1 not in ws.open_sessions()


def test_evicted_history_comes_back(tmp_path):
    ws = Workspace(_scans(tmp_path / "scans"), labels_dir=tmp_path / "labels", keep=1, segmenter=DiskSegmenter())
    s0 = ws.session(0)
    s0.assign(np.arange(50), semantic=3, instance=0)
    s0.assign(np.arange(50, 80), semantic=17)
    assert not s0.dirty, "autosave writes each edit"
    ws.session(1)
    assert 0 not in ws.open_sessions()
    again = ws.session(0)
    assert again is not s0
    np.testing.assert_array_equal(again.labels, s0.labels)  # from disk
    assert again.undo().description.startswith("assign 17")  # the history came back with it
    assert not semantic_of(again.labels[50:80]).any()
    np.testing.assert_array_equal(read_labels(tmp_path / "labels" / "000000.label"), again.labels)


def test_two_threads_prompt_and_assign_on_one_session(tmp_path):
    seg = DiskSegmenter()
    ws = Workspace(_scans(tmp_path / "scans", n=1, points=20000), labels_dir=tmp_path / "labels",
                   segmenter=seg)
    s = ws.session(0)
    valid = np.flatnonzero(s.scan.valid & s.projection.is_owner)
    errors, edits = [], []
    barrier = threading.Barrier(2)

    def work(t: int) -> None:
        try:
            p = s.prompt()
            barrier.wait()
            for k in range(40):
                p.clear()
                p.click(int(valid[(t * 997 + k * 131) % len(valid)]))
                edits.append(s.assign(p.mask, semantic=10 + t, instance=0))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert s.revision == sum(1 for e in edits if e.size)
    np.testing.assert_array_equal(read_labels(s.label_path), s.labels)  # disk equals memory
    while s.undo():
        pass
    assert not s.labels.any(), "undoing every edit of both threads restores the start"


def test_prompt_failure_takes_back_that_click_only(tmp_path):
    class FailOnNegative(DiskSegmenter):
        def predict(self, prepared, preset, positive, negative=(), **kw):
            if len(np.asarray(negative).reshape(-1, 2)):
                raise RuntimeError("decoder failed")
            return super().predict(prepared, preset, positive, negative, **kw)

    ws = Workspace(_scans(tmp_path / "scans", n=1), labels_dir=tmp_path / "labels", segmenter=FailOnNegative())
    s = ws.session(0)
    valid = np.flatnonzero(s.scan.valid)
    p = s.prompt()
    p.click(int(valid[0]))
    p.click(int(valid[1]))
    with pytest.raises(RuntimeError):
        p.click(int(valid[2]), positive=False)
    assert p.clicks == [(int(valid[0]), True), (int(valid[1]), True)], "the failing negative goes, the positives stay"


def test_preparation_reports_errors(tmp_path):
    folder = _scans(tmp_path / "scans", n=2)
    (folder / "000001.bin").write_bytes(b"\x00" * 10)  # corrupt
    ws = Workspace(folder, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    assert ws.prepare(0).stage == "ready"
    failed = ws.prepare(1)
    assert failed.stage == "failed" and "000001.bin" in failed.error


class WindowedSegmenter(DiskSegmenter):
    """DiskSegmenter with one SAM window to encode (nothing to compute), as the real one has several."""

    def windows(self, prepared, preset):
        return type("Windows", (), {"views": [None]})()

    def encode_order(self, prepared, preset, near_column=None):
        return iter([0])

    def encode_view(self, prepared, preset, k, cancel=None):
        return None


def test_preparation_warms_the_suggestions_and_survives_their_failure(tmp_path, monkeypatch):
    """After its SAM windows a prepared frame has its suggestion features; when computing them
    fails the frame is ready all the same (the suggestions report their own failure when asked)."""
    import annotator.workspace as workspace
    from annotator.scan_geometry import point_features

    ws = Workspace(_scans(tmp_path / "scans", n=2), labels_dir=tmp_path / "labels", segmenter=WindowedSegmenter())
    assert ws.prepare(0).stage == "ready"
    ws.session(0).prepared.derived((point_features,), lambda: pytest.fail("computed again after prepare"))

    def broken(prepared):
        raise RuntimeError("no features today")

    monkeypatch.setattr(workspace, "warm_up", broken)
    assert ws.prepare(1).stage == "ready"
    ws.close()


def test_prepared_scan_computes_each_item_once(kitti_bin):
    from annotator.io import load_scan

    prepared = PreparedScan(load_scan(kitti_bin))
    barrier = threading.Barrier(3)

    def use() -> None:
        barrier.wait()
        prepared.pseudo_rgb("rin")
        prepared.values("near_range_reflectivity")
        prepared.pseudo_rgb("rrr")

    threads = [threading.Thread(target=use) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert prepared.computed["calibration"] == 1 and prepared.computed["projection"] == 1
    assert prepared.computed["pseudo_rgb:rin"] == 1 and prepared.computed["pseudo_rgb:rrr"] == 1
    # what the app colours by is what SAM's image holds: the same arrays
    assert prepared.image("near_range_reflectivity") is prepared.image("near_range_reflectivity")


def test_retired_preset_names_are_refused(tmp_path):
    from annotator.core.errors import AnnotatorError

    path = _scans(tmp_path / "scans", n=1) / "000000.bin"
    with pytest.raises(AnnotatorError, match="now called 'rin'"):
        Session.open(path, preset="rir")
    with pytest.raises(AnnotatorError, match="three letters"):
        Session.open(path, preset="rq")


def _export_names(ws: Workspace) -> list[str]:
    """The zip's files; its folder entries must be there too (benchmark validators look for them)."""
    with zipfile.ZipFile(_io.BytesIO(ws.export_zip())) as zf:
        names = zf.namelist()
    files = sorted(n for n in names if not n.endswith("/"))
    for f in files:
        parts = f.split("/")[:-1]
        assert all("/".join(parts[:k]) + "/" in names for k in range(1, len(parts) + 1)), names
    return files


def test_export_names_match_label_files_for_a_rellis_sequence(tmp_path, rellis_bin):
    seq = tmp_path / "Rellis-3D" / "00000"
    scans = seq / "os1_cloud_node_kitti_bin"
    scans.mkdir(parents=True)
    (scans / "000104.bin").symlink_to(rellis_bin)
    ws = Workspace(tmp_path / "Rellis-3D", labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    frame = ws.frames[0]
    assert frame.label_path == tmp_path / "labels" / "00000" / "000104.label"
    ws.session(0).assign(np.arange(10), semantic=3, instance=0)
    assert _export_names(ws) == ["sequences/00/labels/000104.label"]  # two-digit sequences, as the readers want
    # the Velodyne layout's labels live in its own label folder, in the listing and beside a scan
    from annotator.io import default_label_path

    vel = seq / "vel_cloud_node_kitti_bin"
    vel.mkdir()
    (vel / "000104.bin").symlink_to(rellis_bin.with_name("vel000104.bin"))
    assert default_label_path(vel / "000104.bin") == seq / "vel_cloud_node_semantickitti_label_id" / "000104.label"


def test_export_names_match_label_files_for_a_pcap_recording(tmp_path):
    from conftest import shared_file

    pcap = shared_file("ouster", "OS-1-128_v2.3.0_1024x10_lb_n3.pcap")
    pytest.importorskip("ouster.sdk")
    ws = Workspace(pcap, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    assert len(ws) == 3
    stem = pcap.stem
    assert [f.name for f in ws.frames] == [f"{stem}_{k:06d}" for k in range(3)]
    for k in (0, 2):  # frame 0 used to be exported as <stem>.label, its file is <stem>_000000.label
        ws.session(k).assign(np.flatnonzero(ws.session(k).scan.valid)[:5], semantic=3, instance=0)
    on_disk = sorted(p.name for p in (tmp_path / "labels").glob("*.label"))
    assert on_disk == [f"{stem}_000000.label", f"{stem}_000002.label"]
    # exported under the six-digit names every SemanticKITTI reader accepts (annotator export's names)
    assert _export_names(ws) == ["sequences/00/labels/000000.label", "sequences/00/labels/000002.label"]


def test_undo_survives_a_restart_and_a_torn_journal(tmp_path):
    from annotator._journal import journal_path

    scans, labels = _scans(tmp_path / "scans", n=1), tmp_path / "labels"
    ws = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter())
    s = ws.session(0)
    s.assign(np.arange(40), semantic=3, instance=0)
    s.assign(np.arange(20, 60), semantic=17)
    s.undo()  # one edit on the redo stack
    s.assign(np.arange(100, 110), semantic=4, instance=0)  # clears it
    expected = s.labels.copy()
    ws.close()
    # a new server: the labels from disk and their history from the journal
    again = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    np.testing.assert_array_equal(again.labels, expected)
    assert again.undo().description.startswith("assign 4")
    assert again.undo().description.startswith("assign 3")
    assert again.undo() is None and not again.labels.any()
    again.redo()
    # a crash left a half-written record, and the labels changed after the journal's last
    # record: the history is cut at the last record that fits the labels on disk
    path = journal_path(again.label_path)
    with open(path, "ab") as f:
        f.write(b"\x10\x00\x00\x00garbage")
    third = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    assert [e.description for e in third.history.done] == ["assign 3/0"]
    assert third.history.undone and third.redo().description.startswith("assign 4")
    from annotator.core.labels import write_labels

    write_labels(third.label_path, np.full(len(third.labels), 9, np.uint32))  # another tool wrote them
    fourth = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    assert fourth.undo() is None, "a history that does not fit the labels is dropped, never applied"


def test_eviction_keeps_the_frame_being_opened_and_retires_what_it_closes(tmp_path):
    from annotator.core.errors import AnnotatorError

    ws = Workspace(_scans(tmp_path / "scans", n=3), labels_dir=tmp_path / "labels", keep=1, segmenter=DiskSegmenter())
    pinned = ws.session(0).prompt()  # frame 0 cannot go
    s1 = ws.session(1)
    assert ws.session(1) is s1, "the frame just opened is never the one evicted"
    s2 = ws.session(2)  # now frame 1 can go
    assert 1 not in ws.open_sessions() and {0, 2} <= set(ws.open_sessions())
    with pytest.raises(AnnotatorError, match="closed to free memory"):
        s1.assign(np.arange(3), semantic=3, instance=0)
    pinned.close()
    assert s2.assign(np.arange(3), semantic=3, instance=0).size == 3


def test_a_journal_without_its_header_is_started_afresh(tmp_path):
    from annotator._journal import MAGIC, journal_path

    scans, labels = _scans(tmp_path / "scans", n=1), tmp_path / "labels"
    labels.mkdir()
    journal_path(labels / "000000.label").write_bytes(b"")  # emptied by some tool
    s = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    s.assign(np.arange(5), semantic=3, instance=0)
    assert journal_path(s.label_path).read_bytes().startswith(MAGIC)
    again = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    assert again.undo() is not None


def test_close_while_a_prefetch_is_starting_its_thread(tmp_path, monkeypatch):
    """close() racing prefetch() must join only started threads (CI once saw 'cannot join thread
    before it is started' when close listed a thread that prefetch had registered but not yet started)."""
    folder = _scans(tmp_path / "scans", n=2)
    ws = Workspace(folder, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    closer_errors: list[BaseException] = []

    def close_in_background():
        try:
            ws.close()
        except BaseException as exc:  # noqa: BLE001 - the test reports it
            closer_errors.append(exc)

    closer = threading.Thread(target=close_in_background)
    real_start = threading.Thread.start

    def slow_start(thread):
        if thread.name.startswith("prepare-") and not closer.is_alive():
            real_start(closer)  # close() runs while this thread is not yet started
            closer.join(0.3)
        real_start(thread)

    monkeypatch.setattr(threading.Thread, "start", slow_start)
    ws.prefetch(0)
    closer.join(30)
    assert not closer.is_alive() and closer_errors == []


def test_normal_presets_work_on_a_scan_without_intensity(tmp_path):
    """Normals are geometry: an x,y,z-only scan cannot be calibrated, but it has normals, and the
    normals it gets are the ones calibration gives the same points with an intensity field."""
    from annotator.core.errors import AnnotatorError
    from annotator.io import load_scan

    folder = _scans(tmp_path / "scans", n=1, points=20000)
    with_intensity = np.fromfile(folder / "000000.bin", np.float32).reshape(-1, 4)
    np.save(tmp_path / "xyz.npy", with_intensity[:, :3])
    xyz = PreparedScan(load_scan(tmp_path / "xyz.npy"))
    with pytest.raises(AnnotatorError, match="intensity"):
        xyz.calibration
    image = xyz.pseudo_rgb("xyz")
    assert image.shape[:2] == xyz.projection.shape and image[xyz.projection.filled].any()
    calibrated = PreparedScan(load_scan(folder / "000000.bin"))
    assert xyz.projection.shape == calibrated.projection.shape
    np.testing.assert_allclose(xyz.values("normal_z"), calibrated.values("normal_z"), atol=1e-5)
    assert xyz.computed["normals"] == 1


def test_a_scan_without_intensity_opens_with_the_range_preset(tmp_path):
    """rin needs intensity: an x,y,z-only scan defaults to rrr (an explicit preset stays as asked)."""
    folder = _scans(tmp_path / "scans", n=1, points=5000)
    xyz = tmp_path / "xyz" / "000000.npy"
    xyz.parent.mkdir()
    np.save(xyz, np.fromfile(folder / "000000.bin", np.float32).reshape(-1, 4)[:, :3])
    assert Session.open(folder / "000000.bin").preset == "rin"
    s = Session.open(xyz)
    assert s.preset == "rrr" and s.prepared.pseudo_rgb(s.preset).any()
    assert Session.open(xyz, preset="hhh").preset == "hhh"
    ws = Workspace(xyz.parent, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    assert ws.prepare(0).stage == "ready" and ws.session(0).preset == "rrr"
    assert Workspace(folder, labels_dir=tmp_path / "labels2", segmenter=DiskSegmenter()).session(0).preset == "rin"


def test_class_shares_count_the_labels_here_else_the_datasets_own(tmp_path):
    from annotator.core.labels import write_labels

    scans = _scans(tmp_path / "scans", n=4)
    own = np.zeros(3000, np.uint32)
    own[:300], own[300:400] = 3, 17  # the dataset's own labels beside scan 0: grass 3x person
    write_labels(scans / "000000.label", own)
    ws = Workspace(scans, labels_dir=tmp_path / "labels", import_labels=True)
    assert ws.class_shares() == pytest.approx({3: 0.75, 17: 0.25})
    mine = np.zeros(3000, np.uint32)
    mine[:100] = 4
    write_labels(tmp_path / "labels" / "000001.label", mine)  # the user's own file of another frame counts too
    assert ws.class_shares() == pytest.approx({3: 300 / 500, 17: 100 / 500, 4: 100 / 500})
    (tmp_path / "labels" / "000002.label").write_bytes(b"\x01\x02\x03")  # a torn file is left out
    assert ws.class_shares() == pytest.approx({3: 300 / 500, 17: 100 / 500, 4: 100 / 500})
    assert Workspace(_scans(tmp_path / "bare", n=2)).class_shares() == {}
    ws.close()


def test_far_labelled_frames_are_found_from_their_folder_listing(tmp_path):
    """Past the nearest frames the walk looks label files up in their folder's listing: a far
    frame's labels still count, an empty label file does not, and a file written after one look
    counts at the next."""
    from annotator.core.labels import write_labels
    from annotator.workspace import _STAT_FRAMES

    n = _STAT_FRAMES + 24
    ws = Workspace(_scans(tmp_path / "scans", n=n, points=40), labels_dir=tmp_path / "labels")
    try:
        labels = tmp_path / "labels"
        labels.mkdir()
        write_labels(labels / f"{n - 1:06d}.label", np.full(40, 3, np.uint32))
        (labels / f"{n - 2:06d}.label").write_bytes(b"")  # an empty file is no labels
        assert [j for j, _ in ws.dataset_key(0)] == [n - 1]
        write_labels(labels / f"{n - 3:06d}.label", np.full(40, 3, np.uint32))
        assert [j for j, _ in ws.dataset_key(0)] == [n - 3, n - 1]
    finally:
        ws.close()


def test_the_nearby_labels_key_changes_with_them_and_leaves_out_a_frame_that_cannot_be_read(tmp_path):
    """``dataset_key`` is what ``dataset_samples`` read, without reading: a torn label file counts
    only until it was found torn, and another frame's new labels change it."""
    from annotator.core.labels import write_labels

    scans = _scans(tmp_path / "scans", n=4)
    ws = Workspace(scans, labels_dir=tmp_path / "labels")
    try:
        assert ws.dataset_key(2) == () and ws.session(2).suggestion_inputs() == (0, ())
        mine = np.zeros(3000, np.uint32)
        mine[:200], mine[200:400] = 3, 17
        write_labels(tmp_path / "labels" / "000000.label", mine)
        (tmp_path / "labels" / "000001.label").write_bytes(b"\x01\x02\x03")  # torn: not 4 bytes a point
        assert [j for j, _ in ws.dataset_key(2)] == [1, 0], "not read yet: the torn frame counts"
        key, samples = ws.dataset_samples(2)
        assert [j for j, _ in key] == [0] and len(samples) == 1
        assert ws.dataset_key(2) == key, "the torn frame is known now"
        s3 = ws.session(3)
        s3.assign(np.arange(50), 3)
        assert [j for j, _ in ws.dataset_key(2)] == [3, 0] != [j for j, _ in key]
    finally:
        ws.close()
