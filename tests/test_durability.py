"""No label lost across processes, frames and disks: real ``annotator`` processes, real signals, a real
read-only disk.

- one writer per labels folder: a second ``serve`` (or ``autolabel``, ``export``, ``train``) is
  refused in one line naming the holder, ``--read-only`` still opens, a killed holder's lock is
  taken over;
- a label file changed behind the server's back is never overwritten blindly, nor labels written
  over a scan replaced on disk;
- edits a read-only disk refuses at shutdown go to a recovery file, named on stderr, and the next
  start offers them back (``--restore``);
- SIGINT at any moment (cold start, mid-encode, mid-click) exits 0 or 2, never an abort;
- journal records with a valid CRC and bad contents end the replay, never the start.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest

from annotator.core.labels import read_labels, semantic_of, write_labels

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A 2-frame synthetic dataset (real sensor geometry, 131,072 points a frame)."""
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("demo")
    generate_demo(root / "data", DemoConfig(frames=2, seed=0))
    return root / "data"


class Server:
    """``annotator serve`` as its own process; ``port`` from the URL it prints."""

    started: list["Server"] = []  # killed after each test if still running (a test failed before stop)

    def __init__(self, *args: str, env: dict | None = None, timeout_s: float = 120.0) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "annotator", "serve", *args, "--port", "0"],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                                     env={**os.environ, **(env or {})})
        Server.started.append(self)
        self.line = self.proc.stdout.readline()
        found = re.search(r"serving .* at (http://\S+)", self.line)
        if not found:
            out, err = self.proc.communicate(timeout=timeout_s)
            raise AssertionError(f"serve did not start (exit {self.proc.returncode}): {self.line}{out}{err}")
        self.url = found.group(1)
        self.port = urlsplit(self.url).port

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 120.0) -> tuple[int, str]:
        """Send ``sig``; (exit code, stderr)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        _, err = self.proc.communicate(timeout=timeout_s)
        return self.proc.returncode, err


@pytest.fixture(autouse=True)
def _no_server_left():
    yield
    while Server.started:
        server = Server.started.pop()
        if server.proc.poll() is None:
            server.proc.kill()
            server.proc.communicate()


def _cli(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "annotator", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout_s)


def _one_error_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("annotator: error: "), result.stderr
    return lines[0]


# -- one writer per labels folder ---------------------------------------------------------------
def test_one_writer_per_labels_folder(demo, tmp_path):
    labels = tmp_path / "labels"
    first = Server(str(demo), "--labels-dir", str(labels))
    try:
        second = _cli("serve", str(demo), "--labels-dir", str(labels), "--port", "0")
        line = _one_error_line(second)
        assert f"pid {first.proc.pid}" in line and "'annotator serve'" in line and "--read-only" in line
        assert "serving" not in second.stdout
        # the same files reached another way: the dataset's sequence folder instead of its root
        assert f"pid {first.proc.pid}" in _one_error_line(
            _cli("serve", str(demo / "sequences" / "00"), "--labels-dir", str(labels), "--port", "0"))
        # other writers of the same folder: autolabel into it, export into it
        assert f"pid {first.proc.pid}" in _one_error_line(
            _cli("autolabel", str(demo), "--out", str(labels), "--no-sam", "--truth-as-person"))
        exported = _cli("export", str(demo), "--labels-dir", str(labels), "--out", str(labels), "--no-stats",
                        "--ontology", "rellis")
        assert f"pid {first.proc.pid}" in _one_error_line(exported)
        # looking is allowed
        viewer = Server(str(demo), "--labels-dir", str(labels), "--read-only")
        assert "read-only" in viewer.line
        assert viewer.stop()[0] == 0
    finally:
        code, err = first.stop()
    assert code == 0, err
    assert not list(labels.rglob(".annotator.lock")), "a stopped holder leaves no lock behind"


def test_a_killed_holders_lock_is_stale_and_taken_over(demo, tmp_path):
    labels = tmp_path / "labels"
    first = Server(str(demo), "--labels-dir", str(labels))
    first.proc.kill()  # SIGKILL: no chance to remove its lock file
    first.proc.communicate()
    assert list(labels.rglob(".annotator.lock")), "the killed server's lock file is still there"
    second = Server(str(demo), "--labels-dir", str(labels))
    code, err = second.stop()
    assert code == 0 and f"stale writer lock of 'annotator serve' (pid {first.proc.pid}" in err, err


def test_train_on_one_checkpoint_is_one_writer(tmp_path):
    from annotator.core.lock import file_lock, writer_lock

    out = tmp_path / "model.pt"
    with writer_lock([file_lock(out)], "serve"):  # e.g. serve --learn writes this model
        result = _cli("train", str(tmp_path), "--out", str(out), "--epochs", "1", "--resume")
    assert "'annotator serve'" in _one_error_line(result) and f"pid {os.getpid()}" in result.stderr


# -- the journal ----------------------------------------------------------------------------------
def _journal_body(kind: int, n: int, crc: int, back: int, arrays: bytes, text: bytes = b"\x01\x00x\x00\x00") -> bytes:
    import struct
    import zlib

    body = struct.pack("<BIII", kind, n, crc, back) + text + arrays
    return struct.pack("<II", len(body), zlib.crc32(body)) + body


def _edited(tmp_path, n_edits: int = 3):
    """A workspace of one small scan with ``n_edits`` saved edits; (scans, labels folder, session)."""
    from test_workspace import DiskSegmenter, _scans

    from annotator.workspace import Workspace

    scans, labels = _scans(tmp_path / "scans", n=1), tmp_path / "labels"
    s = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    for k in range(n_edits):
        s.assign(np.arange(100 * k, 100 * k + 150), semantic=[3, 17, 4, 19][k % 4], instance=0)
    return scans, labels, s


@pytest.mark.parametrize("bad", ["index 10^9", "n 10^8", "kind 9", "undo of nothing", "indices decreasing",
                                 "text past the end", "undo of points it lacks"])
def test_a_journal_record_with_a_valid_crc_and_bad_contents_ends_the_replay_there(tmp_path, bad):
    from test_workspace import DiskSegmenter

    from annotator._journal import EDIT, UNDO, journal_path, labels_crc
    from annotator.workspace import Workspace

    scans, labels, s = _edited(tmp_path)
    good = s.labels.copy()
    crc = labels_crc(good)
    u4 = lambda *v: np.array(v, "<u4").tobytes()  # noqa: E731
    record = {
        "index 10^9": _journal_body(EDIT, 1, crc, 0, u4(10**9, 0, 3)),
        "n 10^8": _journal_body(EDIT, 10**8, crc, 0, u4(1, 0, 3)),
        "kind 9": _journal_body(9, 1, crc, 0, u4(1, 0, 3)),
        "undo of nothing": _journal_body(UNDO, 1, crc, 50, u4(1, 3, 0)),
        "indices decreasing": _journal_body(EDIT, 2, crc, 0, u4(5, 4, 0, 0, 3, 3)),
        "text past the end": _journal_body(EDIT, 1, crc, 0, u4(1, 0, 3), text=b"\xff\x00x"),
        "undo of points it lacks": _journal_body(UNDO, 1, crc, 0, u4(2999, 0, 0)),
    }[bad]
    path = journal_path(s.label_path)
    with open(path, "ab") as f:  # then one more good edit's record after it: never replayed
        f.write(record)
    again = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    np.testing.assert_array_equal(again.labels, good)
    assert [e.description for e in again.history.done] == [e.description for e in s.history.done]
    while again.undo() is not None:
        pass
    assert not again.labels.any(), "the history before the bad record undoes exactly"


def test_a_bad_journal_record_does_not_stop_serve(demo, tmp_path):
    from annotator._journal import EDIT, journal_path

    labels = tmp_path / "labels" / "00"
    labels.mkdir(parents=True)
    journal_path(labels / "000000.label").write_bytes(
        b"LAJ2" + _journal_body(EDIT, 1, 0, 0, np.array([10**9, 0, 3], "<u4").tobytes())
        + _journal_body(EDIT, 10**8, 0, 0, np.array([1, 0, 3], "<u4").tobytes()))
    code, err = Server(str(demo), "--labels-dir", str(tmp_path / "labels")).stop()
    assert code == 0 and "Traceback" not in err, err


def test_a_truncated_journal_keeps_the_history_up_to_the_tear(tmp_path):
    from test_workspace import DiskSegmenter

    from annotator._journal import journal_path
    from annotator.workspace import Workspace

    scans, labels, s = _edited(tmp_path, n_edits=6)
    path = journal_path(s.label_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a copy cut short: the last three records lost, the labels on disk whole
    again = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    np.testing.assert_array_equal(again.labels, s.labels)
    kept = [e.description for e in again.history.done]
    assert kept[:2] == [e.description for e in s.history.done[:2]] and len(kept) >= 3, kept
    assert kept[-1] == "changes whose journal records were lost"
    assert again.undo().description == "changes whose journal records were lost"
    while again.undo() is not None:
        pass
    reach = 100 * (len(kept) - 2) + 150  # the points of the kept edits (edit k labels 100k .. 100k + 149)
    assert not again.labels[:reach].any(), "the kept edits undo exactly once the lost ones are bridged"
    assert again.labels[reach:650].all(), "the points only lost records touched keep their labels"


def test_a_journal_path_that_is_a_folder_is_refused_at_start(demo, tmp_path):
    from annotator._journal import journal_path

    labels = tmp_path / "labels" / "00"
    journal_path(labels / "000000.label").mkdir(parents=True)
    result = _cli("serve", str(demo), "--labels-dir", str(tmp_path / "labels"), "--port", "0", timeout_s=120)
    assert "journal" in _one_error_line(result) and ".000000.history" in result.stderr


def test_the_journal_is_compacted_when_it_outgrows_the_history(tmp_path):
    from test_workspace import DiskSegmenter

    from annotator._journal import COMPACT_FACTOR, COMPACT_SLACK, journal_path
    from annotator.workspace import Workspace

    scans, labels, s = _edited(tmp_path, n_edits=1)
    s.history.limit = 20
    path = journal_path(s.label_path)
    rng = np.random.default_rng(0)
    sizes = []
    for k in range(150):  # edits beyond the history's limit, and undo/redo pairs: 5.4 MB of records
        if k % 3 == 2:
            s.undo()
            s.redo()
        else:
            s.assign(np.arange(3000), semantic=int(rng.choice([3, 4, 17, 19])), instance=0)
        sizes.append(path.stat().st_size)
    need = sum(12 * e.size + 64 for e in s.history.done + s.history.undone)
    assert max(sizes) <= COMPACT_FACTOR * need + COMPACT_SLACK + 40_000, (max(sizes), need)
    assert min(sizes[50:]) < max(sizes[50:]), "it was rewritten"
    again = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    np.testing.assert_array_equal(again.labels, s.labels)
    mine = [(e.description, e.indices.tolist()) for e in s.history.done]  # the reopened one keeps 500, so maybe more
    assert [(e.description, e.indices.tolist()) for e in again.history.done][-len(mine):] == mine


# -- clean shutdown ------------------------------------------------------------------------------
def test_sigint_at_any_moment_exits_cleanly(demo, tmp_path):
    """20 SIGINTs (some SIGTERMs) at random moments: during start-up, while the cold first frame's SAM
    windows encode, while a tab's click waits for SAM; twice in a row now and then. Every run exits 0
    (or 2 with the unsaved frames named), never aborts, never shows a traceback."""
    from _viser_tab import ViserTab, visible_points

    targets = visible_points(demo)
    rng = np.random.default_rng(27)
    seen = {"start-up": 0, "encoding": 0, "click": 0}
    for run in range(20):
        moment = ("start-up", "encoding", "click")[run % 3]
        env = {**os.environ, "ANNOTATOR_EMBEDDING_CACHE": str(tmp_path / f"emb{run}")}  # cold: SAM encodes
        proc = subprocess.Popen([sys.executable, "-m", "annotator", "serve", str(demo), "--port", "0",
                                 "--labels-dir", str(tmp_path / "labels")], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
        sig = signal.SIGTERM if run % 4 == 3 else signal.SIGINT
        tab = None
        if moment == "start-up":
            time.sleep(float(rng.uniform(0.05, 2.0)))
        else:
            line = proc.stdout.readline()
            assert "serving" in line, proc.communicate()
            if moment == "click":
                tab = ViserTab(urlsplit(re.search(r"(http://\S+)", line).group(1)).port)
                tab.wait(lambda s: True, 60)
                tab.click_point(targets[rng.integers(len(targets))])
                tab.wait(lambda s: s["busy"].startswith("segmenting") or s["mask_seq"] > 0, 60)  # SAM has the click
            time.sleep(float(rng.uniform(0.0, 1.5)))
        seen[moment] += 1
        proc.send_signal(sig)
        if rng.random() < 0.3:  # impatient: again while it stops
            time.sleep(float(rng.uniform(0.0, 0.3)))
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        if tab is not None:
            tab.close()
        assert proc.returncode in (0, 2), f"run {run} ({moment}): exit {proc.returncode}\n{err}"
        for bad in ("Traceback", "terminate called", "Fatal Python error", "bad_alloc"):
            assert bad not in err, f"run {run} ({moment}): {bad}\n{err}"
    assert min(seen.values()) >= 6


# -- a disk that refuses writes at shutdown ----------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A 4 MiB tmpfs (needs root, as in CI): a real disk that can be made read-only under a running server."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)], capture_output=True,
                          check=False)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (not root?): {made.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def _brush(tab: "ViserTab", xyz) -> int:
    """One brush dab at ``xyz`` through the tab; the revision it gave."""
    rev = tab.wait()["revision"]
    tab.click_point(xyz)
    return tab.wait(lambda s: s["revision"] > rev, 60)["revision"]


def test_edits_a_read_only_disk_refuses_at_shutdown_are_recovered(demo, tmp_path, small_disk, monkeypatch):
    from _viser_tab import ViserTab, visible_points

    from annotator import _recovery

    monkeypatch.setenv("ANNOTATOR_RECOVERY_DIR", str(tmp_path / "recovery"))
    labels = small_disk / "labels"
    targets = visible_points(demo)
    server = Server(str(demo), "--labels-dir", str(labels))
    with ViserTab(server.port) as tab:
        tab.wait()
        tab.set("Click tool (T)", "brush")
        tab.wait(lambda s: s["tool"] == "brush")
        tab.command("1")  # the class on key 1: an edit needs a class
        tab.wait(lambda s: s["class"] is not None)
        _brush(tab, targets[100])
        saved = read_labels(labels / "00" / "000000.label")
        subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
        _brush(tab, targets[len(targets) // 2])  # accepted in memory; the disk refuses it
        assert tab.wait(lambda s: s["unsaved"])["save_error"]
    code, err = server.stop()
    assert code == 2, err
    line = next(line for line in err.splitlines() if line.startswith("annotator: error:"))
    found = re.search(r"kept in (\S+\.npz)", line)
    assert found and "Read-only" in line, err
    recovery = Path(found.group(1))
    [(entry, kept)] = _recovery.read(recovery)
    assert entry.label_path == str(labels / "00" / "000000.label")
    assert (kept != 0).sum() > (saved != 0).sum() and (kept[saved != 0] == saved[saved != 0]).all()
    np.testing.assert_array_equal(read_labels(labels / "00" / "000000.label"), saved)  # the disk as it was

    subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], check=True)
    code, err = Server(str(demo), "--labels-dir", str(labels)).stop()
    assert code == 0 and f"{recovery} holds labels of 1 frame(s) (000000)" in err and "--restore" in err, err
    code, err = Server(str(demo), "--labels-dir", str(labels), "--restore").stop()
    assert code == 0 and "000000: restored" in err, err
    np.testing.assert_array_equal(read_labels(labels / "00" / "000000.label"), kept)
    assert not recovery.exists(), "a recovery file fully restored is removed"


# -- files changed behind the server's back --------------------------------------------------------
def test_a_label_file_changed_behind_the_session_is_never_overwritten_blindly(tmp_path):
    from test_workspace import DiskSegmenter, _scans

    from annotator.core.errors import SaveError
    from annotator.workspace import Workspace

    ws = Workspace(_scans(tmp_path / "scans", n=1), labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    s = ws.session(0)
    s.assign(np.arange(100), semantic=3, instance=0)
    os.utime(s.label_path)  # touched, not changed: no conflict
    s.assign(np.arange(100, 150), semantic=4, instance=0)
    mine = s.labels.copy()
    theirs = np.full(len(mine), 17, np.uint32)
    write_labels(s.label_path, theirs)  # a script, another autolabel...
    assert list(ws.check_disk()) == [0] and "changed on disk" in s.conflict
    with pytest.raises(SaveError, match="changed on disk"):
        s.assign(np.arange(200, 250), semantic=19, instance=0)
    mine[200:250] = 19
    np.testing.assert_array_equal(read_labels(s.label_path), theirs)  # not overwritten
    assert ws.save_all() and s.dirty, "the retry does not overwrite either"

    assert "reloaded" in s.resolve_conflict(keep_mine=False)
    np.testing.assert_array_equal(s.labels, theirs)
    np.testing.assert_array_equal(read_labels(s.label_path), theirs)
    assert not s.dirty and s.conflict is None and ws.check_disk() == {}
    s.undo()  # the reload was an edit: mine come back, and are saved
    np.testing.assert_array_equal(read_labels(s.label_path), mine)

    write_labels(s.label_path, theirs)
    assert "written over the file" in s.resolve_conflict(keep_mine=True)
    np.testing.assert_array_equal(read_labels(s.label_path), mine)
    np.testing.assert_array_equal(read_labels(s.label_path.with_name(".000000.label.replaced")), theirs)
    s.label_path.unlink()  # deleted: a change too
    with pytest.raises(SaveError, match="was deleted"):
        s.assign(np.arange(300, 310), semantic=3, instance=0)


def test_no_labels_are_written_over_a_scan_replaced_on_disk(tmp_path):
    from test_workspace import DiskSegmenter, _scans

    from annotator.core.errors import SaveError
    from annotator.workspace import Workspace

    scans = _scans(tmp_path / "scans", n=2)
    ws = Workspace(scans, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    s = ws.session(0)
    s.assign(np.arange(100), semantic=3, instance=0)
    np.zeros((1000, 4), np.float32).tofile(scans / "000000.bin")  # another scan under the same name
    with pytest.raises(SaveError, match="scan changed on disk"):
        s.assign(np.arange(100, 200), semantic=4, instance=0)
    assert len(read_labels(s.label_path)) == 3000, "nothing written for the new scan"
    with pytest.raises(SaveError, match="recovery"):
        ws.close()
    again = Workspace(scans, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    assert again.session(1) is not None, "the other frames still open"


def test_a_frame_that_fails_to_open_is_remembered_until_its_files_change(tmp_path, monkeypatch):
    from test_workspace import DiskSegmenter, _scans

    from annotator.core.errors import AnnotatorError
    from annotator.workspace import Workspace

    labels = tmp_path / "labels"
    labels.mkdir()
    np.full(131076, 3, "<u4").tofile(labels / "000001.label")  # the wrong-length label
    ws = Workspace(_scans(tmp_path / "scans", n=2), labels_dir=labels, segmenter=DiskSegmenter())
    loads = []
    real_load = ws.dataset.load
    monkeypatch.setattr(ws.dataset, "load", lambda i, **kw: loads.append(i) or real_load(i, **kw))
    for _ in range(3):
        with pytest.raises(AnnotatorError, match="has 131076 labels but its scan has 3000 points"):
            ws.session(1)
    assert loads == [1] and ws.preparation(1).stage == "failed"
    assert "131076" in ws.prepare(1).error
    np.full(3000, 3, "<u4").tofile(labels / "000001.label")  # fixed: opened again
    assert (semantic_of(ws.session(1).labels) == 3).all() and loads == [1, 1]


# -- the app through a real server: bad frames, conflicts, fairness ----------------------------------
def test_next_onto_a_frame_that_fails_keeps_the_tab_usable(demo, tmp_path):
    from _viser_tab import ViserTab, visible_points

    labels = tmp_path / "labels"
    (labels / "00").mkdir(parents=True)
    np.full(131076, 3, "<u4").tofile(labels / "00" / "000001.label")  # wrong length for frame 1
    targets = visible_points(demo)
    server = Server(str(demo), "--labels-dir", str(labels))
    try:
        with ViserTab(server.port) as tab, ViserTab(server.port) as other:
            tab.wait(lambda s: s["stage"] == "ready", 120)
            other.wait()
            tab.button("Go", "Next")
            st = tab.wait(lambda s: s["message"].startswith("error: frame 000001"), 60)
            assert st["frame"] == 0 and "131076 labels" in st["message"] and st["stage"] == "ready"
            tab.set("Click tool (T)", "brush")
            tab.wait(lambda s: s["tool"] == "brush")
            tab.command("1")  # the class on key 1: an edit needs a class
            tab.wait(lambda s: s["class"] is not None)
            assert _brush(tab, targets[10]) == 1, "the tab still edits its frame"
            assert other.wait(lambda s: s["revision"] == 1, 30)["frame"] == 0, "the other tab sees it"
            tab.command("pagedown")  # the same bad frame again: the same message, not a wedge
            tab.wait(lambda s: s["message"].startswith("error: frame 000001") and s["revision"] == 1, 30)
            t0 = time.monotonic()
            with ViserTab(server.port) as late:
                assert late.wait(timeout_s=30)["frame"] == 0
            assert time.monotonic() - t0 < 30
    finally:
        code, err = server.stop()
    assert code == 0 and "Traceback" not in err, err


def test_the_tab_is_told_of_a_label_file_changed_behind_the_server(demo, tmp_path):
    from _viser_tab import ViserTab, visible_points

    labels = tmp_path / "labels"
    targets = visible_points(demo)
    server = Server(str(demo), "--labels-dir", str(labels))
    path = labels / "00" / "000000.label"
    try:
        with ViserTab(server.port) as tab:
            tab.wait()
            tab.set("Click tool (T)", "brush")
            tab.wait(lambda s: s["tool"] == "brush")
            tab.command("1")  # the class on key 1: an edit needs a class
            tab.wait(lambda s: s["class"] is not None)
            _brush(tab, targets[10])
            mine = read_labels(path)
            theirs = np.full(len(mine), 17, np.uint32)
            write_labels(path, theirs)  # a script writes the file while the server runs
            st = tab.wait(lambda s: "changed on disk" in s["conflict"], 30)  # told without editing
            assert not st["unsaved"]
            tab.click_point(targets[2000])  # an edit now: kept in memory, the file is not overwritten
            tab.wait(lambda s: s["revision"] == 2 and s["unsaved"], 30)
            np.testing.assert_array_equal(read_labels(path), theirs)
            tab.button("Label file changed on disk", "Keep mine")
            tab.wait(lambda s: not s["conflict"] and not s["unsaved"], 30)
            kept = read_labels(path)
            assert (kept[mine != 0] == mine[mine != 0]).all() and (kept != 0).sum() > (mine != 0).sum()
            np.testing.assert_array_equal(read_labels(path.with_name(".000000.label.replaced")), theirs)
            write_labels(path, theirs)
            tab.wait(lambda s: s["conflict"], 30)
            tab.button("Label file changed on disk", "Reload from disk")
            tab.wait(lambda s: not s["conflict"] and s["message"].startswith("reloaded"), 30)
            np.testing.assert_array_equal(read_labels(path), theirs)
            tab.click_point(targets[10])  # the same dab on the same points again: nothing changes
            tab.wait(lambda s: "nothing changed" in s["message"], 30)
    finally:
        code, err = server.stop()
    assert code == 0 and "Traceback" not in err, err


def test_one_flooding_tab_does_not_starve_the_others(demo, tmp_path, sam_model):
    """300 clicks sent at once from one tab: its SAM clicks coalesce (the newest wins), another tab's
    click still gets its mask, and a tab that connects meanwhile gets its status (before: 113 s)."""
    from _viser_tab import ViserTab, visible_points

    targets = visible_points(demo)
    server = Server(str(demo), "--labels-dir", str(tmp_path / "labels"))
    try:
        with ViserTab(server.port) as flood, ViserTab(server.port) as other:
            flood.wait(lambda s: s["stage"] == "ready", 180)
            other.wait()
            rng = np.random.default_rng(0)
            for _ in range(300):
                flood.click_point(targets[rng.integers(len(targets))])
            other.click_point(targets[500])
            t0 = time.monotonic()
            with ViserTab(server.port) as late:
                late.wait(timeout_s=60)
                arrived = time.monotonic() - t0
            other.wait(lambda s: s["mask_seq"] >= 1, 60)
            final = flood.wait(lambda s: s["mask_seq"] >= 1 and s["queued"] == 0 and not s["busy"].startswith("seg"), 120)
            print(f"flood: {final['mask_seq']} masks for 300 clicks; a new tab waited {arrived:.1f} s")
            assert final["mask_seq"] < 100, f"{final['mask_seq']} SAM runs for 300 clicks: they did not coalesce"
            assert final["positive"] >= 1
        assert arrived < 20, f"a new tab's first status took {arrived:.1f} s during the flood"
        many = [ViserTab(server.port) for _ in range(10)]  # ten tabs with blinking masks leave at once
        for tab in many:
            tab.wait()
            tab.click_point(targets[rng.integers(len(targets))])
        for tab in many:
            tab.wait(lambda s: s["mask_seq"] >= 1, 120)
        for tab in many:
            tab.ws.close()
        time.sleep(2.0)  # their tickers and queued events meet removed handles now
    finally:
        code, err = server.stop()
    assert code == 0 and "Traceback" not in err, err


def test_a_tabs_events_run_one_at_a_time_in_order_and_sam_clicks_coalesce():
    import threading

    from annotator.app._events import LIMIT, TabEvents

    ran, release, started = [], threading.Event(), threading.Event()
    dropped = []
    events = TabEvents(dropped=dropped.append)

    def slow(name):
        started.set()
        release.wait(10)
        ran.append(name)

    first = threading.Thread(target=events.submit, args=(slow, "click 1"), kwargs={"key": "sam click"})
    first.start()
    assert started.wait(10)
    events.submit(ran.append, "click 2", key="sam click")  # returns at once: queued
    events.submit(ran.append, "click 3", key="sam click")  # replaces click 2
    events.submit(ran.append, "accept")
    events.submit(ran.append, "click 4", key="sam click")  # after the accept: kept
    events.submit(ran.append, "dab 1")
    events.submit(ran.append, "dab 2")  # no key: each one counts
    for k in range(LIMIT):
        events.submit(ran.append, f"key {k}")
    assert dropped, "beyond the limit events are dropped, and the tab told"
    release.set()
    first.join(10)
    assert ran[:6] == ["click 1", "click 3", "accept", "click 4", "dab 1", "dab 2"]
    assert events.pending == 0 and events.coalesced == 1
    events.close()
    events.submit(ran.append, "after close")
    assert ran[-1] != "after close"


def test_an_accept_that_changes_nothing_says_so(tmp_path):
    from _fake_viser import connect
    from test_workspace import DiskSegmenter, _scans

    from annotator.app import AnnotationApp

    app = AnnotationApp(_scans(tmp_path / "scans", n=1), labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    client, ui = connect(app)
    point = int(np.flatnonzero(ui.session.projection.is_owner)[100])
    first, other = sorted(k for k in app.ontology.labels if k)[:2]
    ui.choose_class(first)
    ui.add_prompt(point)
    client.press("enter")
    assert ui.status()["message"].startswith("accept: ") and ui.status()["revision"] == 1
    ui.choose_class(other)
    ui.add_prompt(point)  # the same object again as another class, protect on: every point is labelled already
    client.press("enter")
    st = ui.status()
    assert st["revision"] == 1 and "nothing changed" in st["message"] and "Protect labelled points" in st["message"]
    assert ui._mask_cloud is None and st["mask_points"] == 0, "the preview goes, as after any accept"
    app.workspace.close()


def test_a_lock_of_another_host_counts_while_its_heartbeat_is_fresh(tmp_path):
    """flock need not reach across a network file system: a lock file naming another host is held
    while it is younger than STALE_S, stale after; one naming a live annotator here is held too."""
    import json

    from annotator.core.errors import AnnotatorError
    from annotator.core.lock import STALE_S, folder_lock, writer_lock

    lock = folder_lock(tmp_path)
    lock.write_text(json.dumps({"command": "serve", "user": "ann", "host": "elsewhere", "pid": 4242,
                                "started": time.time()}))
    with pytest.raises(AnnotatorError, match="pid 4242, user ann, host elsewhere"):
        with writer_lock([lock], "autolabel"):
            pass
    old = time.time() - STALE_S - 10
    os.utime(lock, (old, old))
    notes = []
    from annotator.core.lock import WriterLock

    with WriterLock([lock], "autolabel", log=notes.append):
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert notes and "stale" in notes[0] and not lock.exists()
    here = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "annotator"])  # a live 'annotator'
    try:
        while b"annotator" not in Path(f"/proc/{here.pid}/cmdline").read_bytes():  # exec'd
            time.sleep(0.05)
        lock.write_text(json.dumps({"command": "serve", "user": "ann", "host": os.uname().nodename, "pid": here.pid,
                                    "started": time.time()}))
        with pytest.raises(AnnotatorError, match=f"pid {here.pid}"):
            with writer_lock([lock], "serve"):
                pass
    finally:
        here.kill()
        here.wait()
    with writer_lock([lock], "serve"):  # gone now: stale
        pass
