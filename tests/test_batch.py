"""Batch auto-labelling: propagation quality on the synthetic sequence, person labels kept,
a killed run resumed to the same bytes, a broken scan skipped, and Ray giving the local labels."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from annotator.batch import SOURCE_PERSON, SOURCE_PROPAGATED, SOURCE_PROPOSAL, Autolabel, AutolabelConfig, output_paths
from annotator.core.errors import AnnotatorError
from annotator.core.labels import read_labels, semantic_of

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("seq")
    generate_demo(root / "data", DemoConfig(frames=10, seed=0))
    return root / "data"


def _truth(demo, name):
    return read_labels(demo / "sequences" / "00" / "labels" / f"{name}.label")


def _person(tmp_path, demo, frames, keep=None):
    person = tmp_path / "person" / "00"
    person.mkdir(parents=True)
    for i in frames:
        labels = _truth(demo, f"{i:06d}")
        if keep is not None:
            labels = np.where(keep(labels), labels, 0).astype(np.uint32)
        (person / f"{i:06d}.label").write_bytes(labels.tobytes())
    return tmp_path / "person"


def _outputs(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()
            and p.suffix in (".label", ".source", ".confidence")}


def test_propagation_covers_the_sequence_accurately(demo, tmp_path):
    job = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=False, propagate=5),
                    labels_dir=_person(tmp_path, demo, [0, 5]))
    summary = job.run(progress=False)
    assert summary["labelled"] == 10 and not summary["skipped"]
    covered = right = total = 0
    for f in job.labeler.dataset.frames:
        truth = semantic_of(_truth(demo, f.name))
        label, source, confidence = output_paths(tmp_path / "out", f)
        got, src = semantic_of(read_labels(label)), np.fromfile(source, np.uint8)
        conf = np.fromfile(confidence, "<f2")
        assert len(src) == len(conf) == len(got) == len(truth)
        if f.seq_index in (0, 5):
            assert (src[truth != 0] == SOURCE_PERSON).all() and (got == truth).all()
            continue
        carried = (src == SOURCE_PROPAGATED) & (truth != 0)
        assert ((conf[src == SOURCE_PROPAGATED] > 0) & (conf[src == SOURCE_PROPAGATED] <= 1)).all()
        total += int((truth != 0).sum())
        covered += int(carried.sum())
        right += int((got[carried] == truth[carried]).sum())
    assert covered / total >= 0.93 and right / covered >= 0.98, (covered / total, right / covered)


def test_a_sequence_without_poses_gets_kiss_icp_odometry(demo, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(demo, data)
    (data / "sequences" / "00" / "poses.txt").unlink()
    job = Autolabel(data, tmp_path / "out", AutolabelConfig(proposals=False, propagate=5),
                    labels_dir=_person(tmp_path, demo, [0, 5]))
    summary = job.run(progress=False)
    assert summary["labelled"] == 10 and (tmp_path / "out" / "sequences" / "00" / "poses.txt").exists()
    right = covered = total = 0
    for f in job.labeler.dataset.frames:
        if f.seq_index in (0, 5):
            continue
        truth = semantic_of(_truth(demo, f.name))
        label, source, _ = output_paths(tmp_path / "out", f)
        got, src = semantic_of(read_labels(label)), np.fromfile(source, np.uint8)
        carried = (src == SOURCE_PROPAGATED) & (truth != 0)
        total, covered = total + int((truth != 0).sum()), covered + int(carried.sum())
        right += int((got[carried] == truth[carried]).sum())
    assert covered / total >= 0.9 and right / covered >= 0.97, (covered / total, right / covered)


def test_person_labels_are_never_overwritten_by_proposals(demo, tmp_path):
    person = _person(tmp_path, demo, [0], keep=lambda lab: semantic_of(lab) == 17)  # only the people
    job = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=True, sam=False), labels_dir=person)
    job.run(progress=False)
    frame = job.labeler.dataset.frames[0]
    label, source, _ = output_paths(tmp_path / "out", frame)
    got, src = read_labels(label), np.fromfile(source, np.uint8)
    mine = semantic_of(_truth(demo, frame.name)) == 17
    assert (got[mine] == _truth(demo, frame.name)[mine]).all() and (src[mine] == SOURCE_PERSON).all()
    assert (src[~mine] == SOURCE_PROPOSAL).sum() > 1000, "the rest got proposals"


def test_a_broken_scan_is_skipped_and_reported(demo, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(demo, data)
    (data / "sequences" / "00" / "velodyne" / "000003.bin").write_bytes(b"\x00" * 10)
    summary = Autolabel(data, tmp_path / "out", AutolabelConfig(proposals=True, sam=False),
                        labels_dir=tmp_path / "nobody").run(progress=False)
    assert summary["labelled"] == 9 and list(summary["skipped"]) == ["000003"]
    assert "not a multiple" in summary["skipped"]["000003"]
    assert (tmp_path / "out" / "autolabel_summary.json").exists()


def test_bad_options_are_one_line_errors(demo, tmp_path):
    with pytest.raises(AnnotatorError):
        AutolabelConfig(propagate=-1)
    with pytest.raises(AnnotatorError):
        AutolabelConfig(proposals=False)
    with pytest.raises(AnnotatorError, match="dataset folder"):
        Autolabel(demo, demo, AutolabelConfig())
    result = subprocess.run([sys.executable, "-m", "annotator", "autolabel", str(demo), "--out", str(tmp_path / "o"),
                             "--workers", "0", "--no-sam"], capture_output=True, text=True, cwd=REPO, check=False)
    assert result.returncode == 2 and result.stderr.strip().startswith("annotator: error: --workers 0")


def test_a_killed_run_resumes_to_the_same_bytes(demo, tmp_path):
    person = _person(tmp_path, demo, [0, 5])
    reference = tmp_path / "reference"
    Autolabel(demo, reference, AutolabelConfig(proposals=True, sam=False, propagate=5),
              labels_dir=person).run(progress=False)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "annotator", "autolabel", str(demo), "--out", str(out), "--labels-dir", str(person),
           "--no-sam", "--propagate", "5"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while len(list(out.rglob("*.label"))) < 3 and time.time() - t0 < 120 and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list(out.rglob("*.label")))
    assert 0 < done_before < 10, "the kill must land mid-run"
    for label in out.rglob("*.label"):  # whatever was written is whole
        assert label.stat().st_size == (reference / label.relative_to(out)).stat().st_size
    result = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
    assert f'"already_done": {done_before}' in result.stdout
    assert _outputs(out) == _outputs(reference)


def test_ray_engine_gives_the_local_labels_bit_for_bit(demo, tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'lidar-annotator[ray]')")
    person = _person(tmp_path, demo, [0, 5])
    config = AutolabelConfig(proposals=True, sam=False, propagate=5)
    Autolabel(demo, tmp_path / "local", config, labels_dir=person).run(progress=False)
    summary = Autolabel(demo, tmp_path / "ray", config, labels_dir=person).run(engine="ray", workers=2,
                                                                             progress=False)
    assert summary["labelled"] == 10 and summary["engine"] == "ray"
    assert _outputs(tmp_path / "ray") == _outputs(tmp_path / "local")


def test_the_autolabel_output_opens_as_the_apps_labels_dir(demo, tmp_path):
    from annotator.workspace import Workspace

    Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=True, sam=False),
              labels_dir=tmp_path / "nobody").run(progress=False)
    ws = Workspace(demo, labels_dir=tmp_path / "out", segmenter=object())
    session = ws.session(2)
    assert session.label_path == tmp_path / "out" / "sequences" / "00" / "labels" / "000002.label"
    np.testing.assert_array_equal(session.labels, read_labels(session.label_path))  # review them in the app


def test_a_model_prelabels_keyframes_and_proposals_take_its_majority(demo, tmp_path):
    import torch

    from annotator.core.ontology import load_ontology
    from annotator.prelabel import TrainConfig, labelled_frames, train

    torch.set_num_threads(1)
    rellis = load_ontology("rellis")
    frames = labelled_frames(demo, "rxyzn", rellis)
    model = tmp_path / "model.pt"
    train(frames[:2], [], TrainConfig(config="rxyzn", width=4, epochs=1, crop_width=256, threads=1), rellis, model,
          log=lambda _: None)
    person = _person(tmp_path, demo, [0], keep=lambda lab: semantic_of(lab) == 17)
    job = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=True, sam=False, model=str(model)),
                    labels_dir=person)
    job.run(progress=False)
    from annotator.batch import SOURCE_MODEL

    for f in job.labeler.dataset.frames[:2]:
        label, source, confidence = output_paths(tmp_path / "out", f)
        got, src, conf = read_labels(label), np.fromfile(source, np.uint8), np.fromfile(confidence, "<f2")
        assert (src == SOURCE_MODEL).sum() > 1000 and ((conf[src == SOURCE_MODEL] > 0) & (conf[src == SOURCE_MODEL] <= 1)).all()
        for k in np.unique(got[src == SOURCE_PROPOSAL] >> 16):
            if k:  # each thing proposal carries one class (the model's majority) and its own instance id
                assert len(np.unique(semantic_of(got[(got >> 16) == k]))) == 1
                assert (src[(got >> 16) == k] == SOURCE_PROPOSAL).all(), "no instance id shared with the person's"
        if f.seq_index == 0:  # the person's labels stay
            mine = semantic_of(_truth(demo, f.name)) == 17
            assert (src[mine] == SOURCE_PERSON).all()
