"""No silent loss: failed saves are kept, shown and retried; killed writers leave nothing behind;
every acknowledged edit and its undo history survive a SIGKILL of the server at any moment.

Failures are real ones (the label folder replaced by a file), not mocked calls.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from annotator.core.errors import AnnotatorError, SaveError
from annotator.core.labels import read_labels, semantic_of
from annotator.workspace import Workspace
from test_workspace import DiskSegmenter, _scans

REPO = Path(__file__).resolve().parents[1]


def _break(folder: Path) -> None:
    """Make ``folder`` unwritable for real, even as root: a file takes its place."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.move(folder, folder.with_name(folder.name + ".moved"))
    folder.write_text("not a folder")


def _mend(folder: Path) -> None:
    folder.unlink()
    shutil.move(folder.with_name(folder.name + ".moved"), folder)


def test_a_failed_save_is_kept_reported_and_retried(tmp_path):
    labels = tmp_path / "labels"
    ws = Workspace(_scans(tmp_path / "scans", n=2), labels_dir=labels, segmenter=DiskSegmenter())
    s = ws.session(0)
    s.assign(np.arange(30), semantic=3, instance=0)
    _break(labels)
    with pytest.raises(SaveError, match="labels not saved"):
        s.assign(np.arange(30, 90), semantic=17)
    assert s.dirty and "labels not saved" in s.save_error
    assert semantic_of(s.labels[30:90]).tolist() == [17] * 60, "the edit stays in memory"
    assert ws.unsaved() == [0] and ws.save_all(), "retrying while the disk still refuses fails again"
    with pytest.raises(SaveError, match="not on disk"):
        ws.close()  # shutdown says so (serve exits non-zero)

    _mend(labels)
    assert ws.save_all() == [] and not s.dirty and s.save_error is None
    np.testing.assert_array_equal(read_labels(labels / "000000.label"), s.labels)
    # the journal that could not be written is rebuilt on that save: undo survives a restart
    again = Workspace(tmp_path / "scans", labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    assert again.undo().description.startswith("assign 17")
    assert again.undo().description.startswith("assign 3")


def test_stale_temp_files_are_removed_at_start_and_fresh_ones_kept(tmp_path):
    labels = tmp_path / "labels"
    labels.mkdir()
    stale, fresh = labels / ".000000.label.abc123.tmp", labels / ".000001.label.def456.tmp"
    stale.write_bytes(b"")
    fresh.write_bytes(b"")
    old = time.time() - 3600
    os.utime(stale, (old, old))
    keep = labels / "notes.tmp"  # not ours: not hidden
    keep.write_text("mine")
    Workspace(_scans(tmp_path / "scans", n=2), labels_dir=labels, segmenter=DiskSegmenter())
    assert not stale.exists() and fresh.exists() and keep.exists()


def test_class_ids_outside_the_ontology_are_refused(tmp_path):
    from annotator.core.ontology import load_ontology

    ws = Workspace(_scans(tmp_path / "scans", n=1), labels_dir=tmp_path / "labels", segmenter=DiskSegmenter(),
                   ontology=load_ontology("rellis"))
    s = ws.session(0)
    s.assign(np.arange(5), semantic=17)
    for bad in (2, 65535, 65536, -1, "abc", True, 3.5):
        with pytest.raises(AnnotatorError):
            s.assign(np.arange(5, 10), semantic=bad)
    with pytest.raises(AnnotatorError):
        s.assign(np.arange(5, 10), semantic=17, instance=70000)
    assert s.revision == 1 and not s.labels[5:10].any()


_EDITOR = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, {tests!r})
    from test_workspace import DiskSegmenter
    from annotator.workspace import Workspace
    ws = Workspace({scans!r}, labels_dir={labels!r}, segmenter=DiskSegmenter())
    s = ws.session(0)
    rng = np.random.default_rng(int(sys.argv[1]))
    print("ready", s.history.done.__len__(), flush=True)
    if len(sys.argv) > 2:  # fill the history up to a length and stop (no kill)
        while len(s.history.done) < int(sys.argv[2]):
            start = int(rng.integers(0, 2900))
            s.assign(np.arange(start, start + int(rng.integers(1, 100))), semantic=int(rng.choice([3, 17, 4])))
        sys.exit(0)
    while True:
        if rng.random() < 0.3 and s.history.done:  # the history reaches its limit: old edits drop off
            s.undo()
        else:
            start = int(rng.integers(0, 2900))
            s.assign(np.arange(start, start + int(rng.integers(1, 100))), semantic=int(rng.choice([3, 17, 4])))
        # acknowledged: the edit is on disk (autosave) and its journal record fsynced
        print("ack", s.revision, len(s.history.done), int(s.labels.astype(np.uint64).sum()), "end", flush=True)
""")


def test_sigkill_at_random_moments_loses_no_acknowledged_edit_nor_its_history(tmp_path):
    scans, labels = _scans(tmp_path / "scans", n=1), tmp_path / "labels"
    script = tmp_path / "editor.py"
    script.write_text(_EDITOR.format(tests=str(REPO / "tests"), scans=str(scans), labels=str(labels)))
    rng = np.random.default_rng(0)
    kills = checked = reached = 0
    # The history starts a little below its limit, so the killed runs cross it on any machine speed
    # (each run gains about 0.4 edits of history per step; a slow machine made too few steps).
    limit = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0).history.limit
    subprocess.run([sys.executable, str(script), "99", str(limit - 30)], check=True, cwd=REPO,
                   stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=600)
    for round_ in range(22):
        proc = subprocess.Popen([sys.executable, str(script), str(round_)], stdout=subprocess.PIPE, text=True,
                                cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
        assert proc.stdout.readline().startswith("ready")
        time.sleep(float(rng.uniform(0.05, 0.4)))
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate()
        kills += 1
        acks = [line.split() for line in out.splitlines() if line.startswith("ack") and line.endswith(" end")]
        if not acks:
            continue
        _, _, done, checksum, _ = acks[-1]
        reached = max(reached, max(int(a[2]) for a in acks))
        s = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
        # the last acknowledged state, or one edit past it (killed between its write and its ack)
        on_disk = int(s.labels.astype(np.uint64).sum())
        history = len(s.history.done)
        if on_disk != int(checksum):  # the edit (+1, or none at the history's limit) or undo (-1) in flight
            in_flight = {int(done) - 1, int(done) + 1} | ({int(done)} if int(done) == s.history.limit else set())
            assert history in in_flight, "only the edit in flight may differ from the last ack"
        else:
            assert history == int(done), "the undo history came back whole"
        before = s.labels.copy()
        if history:  # the history fits the labels: undoing and redoing the last edit is exact
            edit = s.undo()
            np.testing.assert_array_equal(s.labels[edit.indices], edit.before)
            s.redo()
            np.testing.assert_array_equal(s.labels, before)
        assert len(read_labels(labels / "000000.label")) == len(s.labels), "never a half-written label file"
        checked += 1
    assert kills >= 20 and checked >= 15
    assert reached == limit, "the run reached History.limit, so dropping old edits was replayed too"


def test_the_tab_shows_a_failed_save_until_a_retry_writes_it(tmp_path):
    from _fake_viser import connect

    from annotator.app import AnnotationApp

    labels = tmp_path / "labels"
    app = AnnotationApp(_scans(tmp_path / "scans", n=1), labels_dir=labels, segmenter=DiskSegmenter())
    client, ui = connect(app)
    other_client, other = connect(app)
    ui.add_prompt(int(np.flatnonzero(ui.session.projection.is_owner)[100]))
    _break(labels)
    ui._gui_class.value = "3 grass"
    client.press("enter")
    status = ui.status()
    assert status["unsaved"] and "labels not saved" in status["save_error"]
    assert "NOT SAVED" in ui._gui_status.content and "NOT SAVED" in other._gui_status.content
    assert "error:" in status["message"]
    _mend(labels)
    assert app.workspace.save_all() == []  # what the server's retry thread does every few seconds
    assert not ui.status()["unsaved"] and "NOT SAVED" not in ui._gui_status.content
    np.testing.assert_array_equal(read_labels(labels / "000000.label"), ui.session.labels)
    app.workspace.close()


def test_a_hostile_tab_cannot_break_the_others_nor_write_foreign_classes(tmp_path):
    from _fake_viser import connect

    from annotator.app import AnnotationApp

    app = AnnotationApp(_scans(tmp_path / "scans", n=1), labels_dir=tmp_path / "labels", segmenter=DiskSegmenter())
    bad_client, bad = connect(app)
    good_client, good = connect(app)
    bad._gui_mode.value = "no-such-mode"
    bad._gui_mode.fire("update")
    assert "unknown colour mode" in bad.status()["message"]
    bad._gui_class.value = "65535 forged"
    bad.add_prompt(int(np.flatnonzero(bad.session.projection.is_owner)[50]))
    bad_client.press("enter")
    assert "not in the ontology" in bad.status()["message"] and not bad.session.labels.any()
    good.add_prompt(int(np.flatnonzero(good.session.projection.is_owner)[300]))
    good._gui_class.value = "3 grass"
    good_client.press("enter")
    assert good.session.labels.any() and good.status()["revision"] == 1
    app.workspace.close()


def test_each_tab_undoes_its_own_edits_and_keeps_the_others(tmp_path):
    from _fake_viser import connect

    from annotator.app import AnnotationApp

    scans, labels = _scans(tmp_path / "scans", n=1), tmp_path / "labels"
    app = AnnotationApp(scans, labels_dir=labels, segmenter=DiskSegmenter())
    a_client, a = connect(app)
    b_client, b = connect(app)
    s = a.session
    s.assign(np.arange(0, 100), semantic=3, instance=0, author=a.author)
    s.assign(np.arange(50, 150), semantic=17, author=b.author)  # overlaps a's edit
    a_client.press("Z")  # a undoes its own edit, not b's newer one
    assert a.status()["message"].startswith("undid assign 3")
    assert not s.labels[:50].any(), "a's points nobody else touched go back"
    assert (semantic_of(s.labels[50:150]) == 17).all(), "b's edit, on top of a's, stays"
    a_client.press("Z")
    assert a.status()["message"] == "nothing to undo"
    a_client.press("Y")
    assert (semantic_of(s.labels[:50]) == 3).all() and (semantic_of(s.labels[50:150]) == 17).all()
    b_client.press("Z")
    assert not s.labels[100:150].any() and (semantic_of(s.labels[:50]) == 3).all()
    assert not s.labels[50:100].any(), "a undid its edit there: b's undo must not bring it back"
    expected = s.labels.copy()
    app.workspace.close()

    # a restart: the tabs are new, the edits are of tabs that left: anyone may undo them, newest first
    again = AnnotationApp(scans, labels_dir=labels, segmenter=DiskSegmenter())
    c_client, c = connect(again)
    np.testing.assert_array_equal(c.session.labels, expected)
    c_client.press("Y")
    assert c.status()["message"].startswith("redid assign 17")
    c_client.press("Z")
    c_client.press("Z")
    assert c.status()["message"].startswith("undid assign 3") and not c.session.labels.any()
    again.workspace.close()


@pytest.mark.parametrize("seed", range(4))
def test_the_journal_gives_back_the_exact_history_of_several_authors(tmp_path, seed):
    scans, labels = _scans(tmp_path / "scans", n=1, points=400), tmp_path / "labels"
    s = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    rng = np.random.default_rng(seed)
    authors = ["tab-1", "tab-2", ""]
    for _ in range(60):
        me = str(rng.choice(authors))
        others = [a for a in authors if a != me]
        op = rng.random()
        if op < 0.3:
            s.undo(others=others)
        elif op < 0.45:
            s.redo(others=others)
        else:
            start = int(rng.integers(0, 380))
            s.assign(np.arange(start, min(400, start + int(rng.integers(1, 60)))), semantic=int(rng.integers(1, 30)),
                     author=me)
    again = Workspace(scans, labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    np.testing.assert_array_equal(again.labels, s.labels)
    for mine, back in ((s.history.done, again.history.done), (s.history.undone, again.history.undone)):
        assert [(e.author, e.description) for e in mine] == [(e.author, e.description) for e in back]
        for a, b in zip(mine, back):
            np.testing.assert_array_equal(a.indices, b.indices)
            np.testing.assert_array_equal(a.before, b.before)
            np.testing.assert_array_equal(a.after, b.after)
    while again.undo() is not None:  # undoing everything, whoever made it, gives the empty scan back
        pass
    assert not again.labels.any()


@pytest.fixture
def small_disk(tmp_path):
    """A 256 KiB tmpfs (needs root, as in CI): a real full disk and a real read-only folder."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True,
                          check=False)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (not root?): {made.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_full_disk_and_a_read_only_folder_lose_nothing(tmp_path, small_disk):
    labels = small_disk / "labels"
    ws = Workspace(_scans(tmp_path / "scans", n=1), labels_dir=labels, segmenter=DiskSegmenter())
    s = ws.session(0)
    s.assign(np.arange(100), semantic=3, instance=0)
    filler = small_disk / "filler"
    with open(filler, "wb", buffering=0) as f:  # fill the disk to the last block
        try:
            while True:
                f.write(b"\0" * 1024)
        except OSError:
            pass
    with pytest.raises(SaveError, match="labels not saved"):
        s.assign(np.arange(100, 200), semantic=17)
    assert s.dirty and "No space left" in s.save_error
    assert not [p for p in labels.iterdir() if p.name.endswith(".tmp")], "no temp file left on the full disk"
    filler.unlink()
    assert ws.save_all() == [] and not s.dirty
    np.testing.assert_array_equal(read_labels(labels / "000000.label"), s.labels)

    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    with pytest.raises(SaveError, match="labels not saved"):
        s.assign(np.arange(200, 300), semantic=4, instance=0)
    assert "Read-only" in s.save_error
    subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], check=True)
    assert ws.save_all() == []
    np.testing.assert_array_equal(read_labels(labels / "000000.label"), s.labels)
    again = Workspace(tmp_path / "scans", labels_dir=labels, segmenter=DiskSegmenter()).session(0)
    assert [e.description.split("/")[0] for e in again.history.done] == ["assign 3", "assign 17", "assign 4"]
