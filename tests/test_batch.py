"""Batch auto-labelling: propagation quality on the synthetic sequence, person labels kept,
a killed run resumed to the same bytes, a broken scan skipped, and Ray giving the local labels."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from annotator.batch import (SOURCE_NONE, SOURCE_PERSON, SOURCE_PROPAGATED, SOURCE_PROPOSAL, Autolabel, AutolabelConfig,
                             output_paths)
from annotator.core.errors import AnnotatorError
from annotator.core.labels import read_labels, semantic_of
from annotator.io import open_dataset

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


def _one_ground_ontology(tmp_path) -> Path:
    """RELLIS with grass as its only ground class: zero-shot can name the ground."""
    import json

    from web_assets import asset_path

    data = json.loads(Path(asset_path("ontologies", "rellis.json")).read_text())
    data["ground"], data["name"] = [3], "rellis-one-ground"
    path = tmp_path / "one-ground.json"
    path.write_text(json.dumps(data))
    return path


def test_person_labels_are_never_overwritten_by_proposals(demo, tmp_path):
    person = _person(tmp_path, demo, [0], keep=lambda lab: semantic_of(lab) == 17)  # only the people
    job = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=True, sam=False,
                                                            ontology=str(_one_ground_ontology(tmp_path))),
                    labels_dir=person)
    summary = job.run(progress=False)
    frame = job.labeler.dataset.frames[0]
    label, source, _ = output_paths(tmp_path / "out", frame)
    got, src = read_labels(label), np.fromfile(source, np.uint8)
    mine = semantic_of(_truth(demo, frame.name)) == 17
    assert (got[mine] == _truth(demo, frame.name)[mine]).all() and (src[mine] == SOURCE_PERSON).all()
    ground = src == SOURCE_PROPOSAL
    assert ground.sum() > 1000 and (semantic_of(got[ground]) == 3).all(), "the ground got the one ground class"
    assert summary["void_points_this_run"]["clusters, class not known"] > 0


def test_zero_shot_without_a_model_marks_no_void_point_as_proposal(demo, tmp_path):
    """RELLIS has six ground classes and no model names the clusters: only the ground's smoothest
    and roughest kinds get a class (concrete, grass: the ontology's ground_kinds), and the arrays
    and the summary say what stayed void, instead of 442k points of source "proposal" with class void."""
    summary = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=True, sam=False),
                        labels_dir=tmp_path / "nobody").run(progress=False)
    proposed = 0
    for f in open_dataset(demo).frames:
        label, source, confidence = output_paths(tmp_path / "out", f)
        got, src, conf = read_labels(label), np.fromfile(source, np.uint8), np.fromfile(confidence, "<f2")
        void = semantic_of(got) == 0
        assert (src[void] == SOURCE_NONE).all() and (conf[void] == 0).all() and (got[void] == 0).all()
        assert set(np.unique(semantic_of(got[src == SOURCE_PROPOSAL]))) <= {3, 23}
        proposed += int((src == SOURCE_PROPOSAL).sum())
    void = summary["void_points_this_run"]
    assert void["clusters, class not known"] > 10_000
    assert proposed > 100_000 and summary["points_per_source"] == {"none": 10 * 131072 - proposed, "proposal": proposed}


def test_a_broken_scan_is_skipped_and_reported(demo, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(demo, data)
    (data / "sequences" / "00" / "velodyne" / "000003.bin").write_bytes(b"\x00" * 10)
    summary = Autolabel(data, tmp_path / "out", AutolabelConfig(proposals=True, sam=False),
                        labels_dir=tmp_path / "nobody").run(progress=False)
    assert summary["labelled"] == 9 and summary["failed"] == 1 and list(summary["skipped"]) == ["000003"]
    assert "not a multiple" in summary["skipped"]["000003"]
    assert (tmp_path / "out" / "autolabel_summary.json").exists()
    cli = subprocess.run([sys.executable, "-m", "annotator", "autolabel", str(data), "--out", str(tmp_path / "o2"),
                          "--labels-dir", str(tmp_path / "nobody"), "--no-sam"], capture_output=True, text=True,
                         cwd=REPO, check=False)
    assert cli.returncode == 1 and "1 of 10 frames failed" in cli.stderr, "a failed frame is a failed run"
    # an output folder that cannot be made: one line, before any work
    (tmp_path / "file").write_text("x")
    bad = subprocess.run([sys.executable, "-m", "annotator", "autolabel", str(data), "--out", str(tmp_path / "file" / "o"),
                          "--labels-dir", str(tmp_path / "nobody"), "--no-sam"], capture_output=True, text=True,
                         cwd=REPO, check=False)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr, bad.stderr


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
    again = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, check=False)
    assert again.returncode == 2 and "--resume to continue it" in again.stderr, "a run in OUT is not redone silently"
    result = subprocess.run(cmd + ["--resume"], cwd=REPO, env=env, capture_output=True, text=True, check=False)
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


@pytest.fixture(scope="module")
def tiny_model(demo, tmp_path_factory):
    """A width-4 pre-label model trained for one epoch on two demo frames: labels to check paths with."""
    import torch

    from annotator.core.ontology import load_ontology
    from annotator.prelabel import TrainConfig, labelled_frames, train

    torch.set_num_threads(1)
    rellis = load_ontology("rellis")
    model = tmp_path_factory.mktemp("model") / "model.pt"
    train(labelled_frames(demo, "rxyzn", rellis)[:2], [], TrainConfig(config="rxyzn", width=4, epochs=1, crop_width=256,
          threads=1), rellis, model, log=lambda _: None)
    return model


def test_a_model_prelabels_keyframes_and_proposals_take_its_majority(demo, tmp_path, tiny_model):
    model = tiny_model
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


@pytest.mark.parametrize("proposals", [False, True])
def test_between_keyframes_the_model_labels_the_frame_itself_and_only_person_labels_are_carried(demo, tmp_path,
                                                                                                 tiny_model, proposals):
    from annotator.batch import SOURCE_MODEL
    from annotator.prelabel import Prelabeler
    from annotator.prepared import PreparedScan

    model = tiny_model
    person = _person(tmp_path, demo, [0], keep=lambda lab: semantic_of(lab) == 17)  # the person labelled one class
    job = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=proposals, sam=False, model=str(model),
                    propagate=5), labels_dir=person)
    job.run(progress=False)
    frame = job.labeler.dataset.frames[2]  # between keyframes 0 and 5, nearer 0
    label, source, _ = output_paths(tmp_path / "out", frame)
    got, src = read_labels(label), np.fromfile(source, np.uint8)
    carried = src == SOURCE_PROPAGATED
    assert carried.sum() > 100 and set(np.unique(semantic_of(got[carried]))) == {17}, "only the person's class is carried"
    guess = Prelabeler(model).predict(PreparedScan(job.labeler.dataset.load(2, labels=False)))
    mine = src == SOURCE_MODEL
    assert mine.sum() > 10_000 and np.array_equal(got[mine], guess[mine]), "the rest is the model's guess on this frame"
    made = src == SOURCE_PROPOSAL  # with proposals: the frame's own clusters, named by the model as on a keyframe
    assert made.any() == proposals
    for k in np.unique(got[made] >> 16):
        if k:
            assert len(np.unique(semantic_of(got[(got >> 16) == k]))) == 1 and (src[(got >> 16) == k] == SOURCE_PROPOSAL).all()


def test_the_datasets_ground_truth_is_not_taken_for_person_labels(demo, tmp_path):
    with pytest.raises(AnnotatorError, match="demo's labels beside its scans are its ground truth"):
        Autolabel(demo, tmp_path / "out", AutolabelConfig(sam=False))
    with pytest.raises(AnnotatorError, match="dataset's own label folder"):
        Autolabel(demo, tmp_path / "out", AutolabelConfig(sam=False), labels_dir=demo)
    assert not (tmp_path / "out").exists()
    job = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=False, propagate=5), truth_as_person=True)
    assert job.labeler.person_frames() == set(range(10)), "asked for: the truth is read as person labels"


def test_resume_refuses_another_configuration(demo, tmp_path):
    person = _person(tmp_path, demo, [0, 5])
    config = AutolabelConfig(proposals=False, propagate=5)
    Autolabel(demo, tmp_path / "out", config, labels_dir=person).run(progress=False)
    summary = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=False, propagate=5, threads=2),
                        labels_dir=person).run(progress=False)
    assert summary["already_done"] == 10 and summary["points_per_source"]["person"] > 0  # threads change no label
    with pytest.raises(AnnotatorError, match=r"another configuration \(config.propagate: 5 -> 2"):
        Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=False, propagate=2), labels_dir=person)
    with pytest.raises(AnnotatorError, match="--resume to continue it"):
        Autolabel(demo, tmp_path / "out", config, labels_dir=person, resume=False)
    redo = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=False, propagate=2), labels_dir=person,
                     force=True).run(progress=False)
    assert redo["labelled"] == 10 and redo["config"]["propagate"] == 2


def test_a_model_run_made_under_the_rules_before_is_not_resumed(demo, tmp_path, tiny_model):
    from annotator.batch import RUN_FILE

    person = _person(tmp_path, demo, [0])
    config = AutolabelConfig(proposals=False, model=str(tiny_model), propagate=5)
    before = dict(Autolabel(demo, tmp_path / "out", config, labels_dir=person).record)
    before.pop("model_rules")  # a run file written before a model's rules had a number
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / RUN_FILE).write_text(json.dumps(before))
    with pytest.raises(AnnotatorError, match=r"another configuration \(model_rules: None -> 2"):
        Autolabel(demo, tmp_path / "out", config, labels_dir=person)
    plain = AutolabelConfig(proposals=False, propagate=5)  # without a model nothing changed: it resumes
    record = dict(Autolabel(demo, tmp_path / "plain", plain, labels_dir=person).record)
    record.pop("model_rules")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / RUN_FILE).write_text(json.dumps(record))
    Autolabel(demo, tmp_path / "plain", plain, labels_dir=person)


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc (Linux)")
def test_pool_workers_die_with_a_killed_parent(demo, tmp_path):
    cmd = [sys.executable, "-m", "annotator", "autolabel", str(demo), "--out", str(tmp_path / "out"), "--labels-dir",
           str(tmp_path / "nobody"), "--no-sam", "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    t0 = time.time()
    while len(_descendants(proc.pid)) < 3 and time.time() - t0 < 120 and proc.poll() is None:  # 2 workers + tracker
        time.sleep(0.05)
    children = _descendants(proc.pid)
    assert len(children) >= 2, "the pool started"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.time()
    while any(map(_running, children)) and time.time() - t0 < 15:
        time.sleep(0.1)
    assert not any(map(_running, children)), f"orphans: {[c for c in children if _running(c)]}"


def test_odometry_is_reported_and_checked_against_poses(demo, tmp_path):
    pytest.importorskip("kiss_icp", reason="KISS-ICP is not installed")
    person = _person(tmp_path, demo, [0, 5])
    summary = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=False, propagate=5, odometry="kiss-icp"),
                        labels_dir=person).run(progress=False)
    odo = summary["odometry"]["00"]
    assert odo["source"] == "kiss-icp" and odo["frames"] == 10 and len(odo["first_steps_m"]) == 3
    truth = open_dataset(demo).poses["00"]
    true_path = float(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum())
    assert abs(odo["path_m"] - true_path) < 0.2 * true_path
    assert 0 <= odo["vs_poses"]["mean_position_error_m"] <= odo["vs_poses"]["max_position_error_m"] < 2.0
    plain = Autolabel(demo, tmp_path / "o2", AutolabelConfig(proposals=False, propagate=5), labels_dir=person)
    assert plain.run(progress=False)["odometry"]["00"]["source"] == "poses.txt"


def test_a_fully_labelled_keyframe_asks_sam_nothing(demo, tmp_path):
    from annotator.proposals import propose
    from annotator.prepared import PreparedScan

    job = Autolabel(demo, tmp_path / "out", AutolabelConfig(proposals=True, sam=True),
                    labels_dir=_person(tmp_path, demo, [0, 1]))
    assert job.labeler.run_frame(0, 0)[0] == "ok"
    assert job.labeler._segmenter is None, "every point a person's: no SAM, no proposals"
    label, source, _ = output_paths(tmp_path / "out", job.labeler.dataset.frames[0])
    assert read_labels(label).tobytes() == _truth(demo, "000000").tobytes()
    prepared = PreparedScan(open_dataset(demo).load(1, labels=False))
    people = semantic_of(_truth(demo, "000001")) == 17
    some = propose(prepared, None, exclude=people)
    assert some and not any(people[p.indices].any() for p in some), "no proposal holds a person-labelled point"


def test_the_ontology_comes_from_the_person_labels_and_a_resume_keeps_its_own(demo, tmp_path):
    from annotator.batch import RUN_FILE, run_ontology

    assert run_ontology(demo, tmp_path / "out", tmp_path / "nobody") == ("rellis", "ontology rellis, from the labels' class ids (--ontology to choose)")
    person = tmp_path / "person" / "00"
    person.mkdir(parents=True)
    road = np.where(semantic_of(_truth(demo, "000000")) > 0, 40, 0).astype(np.uint32)  # SemanticKITTI's road
    (person / "000000.label").write_bytes(road.tobytes())
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "annotator", "autolabel", str(demo), "--out", str(out), "--labels-dir",
           str(tmp_path / "person"), "--no-proposals", "--no-sam", "--propagate", "5"]
    first = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, check=False)
    assert first.returncode == 0, first.stderr
    assert "ontology semantic-kitti, from the labels' class ids" in first.stderr
    import json

    assert json.loads((out / RUN_FILE).read_text())["config"]["ontology"] == "semantic-kitti"
    # frame 5 labelled since with RELLIS-3D ids as well: the run's own ontology still resumes it
    (person / "000005.label").write_bytes(_truth(demo, "000005").tobytes())
    assert run_ontology(demo, out, tmp_path / "person", resume=True) == ("semantic-kitti", None)
    with pytest.raises(AnnotatorError, match="no packaged ontology has every class id"):
        run_ontology(demo, out, tmp_path / "person")
    again = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, cwd=REPO, check=False)
    assert again.returncode == 0, again.stderr
