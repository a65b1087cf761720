"""Pre-labels from a model in the app, and the background learner that trains it on accepted labels."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from _fake_viser import connect
from annotator.core.labels import read_labels, semantic_of
from annotator.learning import BackgroundLearner, LearnerConfig
from test_workspace import DiskSegmenter


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("learn")
    generate_demo(root / "data", DemoConfig(frames=2, seed=1))
    return root / "data"


@pytest.fixture(scope="module")
def model(demo, tmp_path_factory):
    import torch

    from annotator.core.ontology import load_ontology
    from annotator.prelabel import TrainConfig, labelled_frames, train

    torch.set_num_threads(1)
    rellis = load_ontology("rellis")
    path = tmp_path_factory.mktemp("model") / "model.pt"
    train(labelled_frames(demo, "rxyzn", rellis), [], TrainConfig(config="rxyzn", width=4, epochs=2, crop_width=256,
                                                                   threads=1), rellis, path, log=lambda _: None)
    return path


def test_prelabel_button_uses_the_model_and_keeps_accepted_labels(demo, model, tmp_path):
    from annotator.app import AnnotationApp

    app = AnnotationApp(demo, labels_dir=tmp_path / "labels", segmenter=DiskSegmenter(), model=model)
    client, ui = connect(app)
    s = ui.session
    s.assign(np.arange(200), semantic=17, author=ui.author)
    accepted = s.labels.copy()
    ui.prelabel_scan(wait=True)
    assert f"(model {model.name})" in ui.status()["message"], ui.status()["message"]
    assert (s.labels[:200] == accepted[:200]).all() and (semantic_of(s.labels[200:]) != 0).sum() > 1000
    client.press("Z")  # pre-labels are one edit
    np.testing.assert_array_equal(s.labels, accepted)
    app.workspace.close()


def _state(pid: int) -> str:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("State:"):
            return line.split()[1]
    return "?"


def test_background_learner_trains_on_accepted_labels_and_yields_to_sam(demo, tmp_path):
    labels = tmp_path / "labels" / "00"
    labels.mkdir(parents=True)
    for name in ("000000", "000001"):  # what a person accepted
        (labels / f"{name}.label").write_bytes((demo / "sequences" / "00" / "labels" / f"{name}.label").read_bytes())
    model = tmp_path / "model.pt"
    learner = BackgroundLearner(demo, model, labels_dir=tmp_path / "labels",
                                config=LearnerConfig(width=4, round_minutes=0.15, settle_s=0.0)).start()
    try:
        learner.labels_changed()
        t0 = time.time()
        while not learner.training and time.time() - t0 < 30:
            time.sleep(0.05)
        assert learner.training, learner.last_error
        pid = learner._process.pid
        learner.pause()
        time.sleep(0.3)
        assert _state(pid) == "T", "paused while SAM encodes"
        learner.resume()
        time.sleep(0.3)
        assert _state(pid) in ("R", "S", "D")
        while learner.rounds == 0 and time.time() - t0 < 240:
            time.sleep(0.2)
        assert learner.rounds == 1 and not learner.last_error, learner.log_path.read_text()[-2000:]
        assert model.exists()
        assert "--resume" in learner.command(), "the next round continues the model"
    finally:
        learner.stop()
    from annotator.prelabel import Prelabeler
    from annotator.io import open_dataset
    from annotator.prepared import PreparedScan

    scan = open_dataset(demo).load(0)
    got = Prelabeler(model).predict(PreparedScan(scan))
    assert got.shape == (len(scan),) and (semantic_of(got) != 0).any()
    assert read_labels(labels / "000000.label").shape == got.shape
