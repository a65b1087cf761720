"""SalsaNext pre-labels: the official network's shape and checkpoints, training, ONNX, KNN, resuming."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from annotator.cli import main
from annotator.core.errors import AnnotatorError
from annotator.core.ontology import load_ontology
from annotator.demo import DemoConfig, generate_demo
from annotator.prelabel import (INPUT_CONFIGS, Normalization, Prelabeler, SalsaNext, TrainConfig, class_weights,
                                count_parameters, knn_labels, labelled_frames, load_model, load_weights,
                                lovasz_softmax, official_state_dict, onnx_bytes, read_checkpoint, save_checkpoint,
                                train)
from annotator.prelabel._train import _crop

REPO = Path(__file__).resolve().parents[1]
RELLIS = load_ontology("rellis")


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("prelabel_demo")
    generate_demo(out, DemoConfig(frames=2, seed=1))
    return out


@pytest.fixture(scope="module")
def frames(demo):
    return labelled_frames(demo, "rxyzn", RELLIS)


@pytest.fixture(scope="module")
def trained(frames, tmp_path_factory) -> tuple[Path, dict]:
    """A width-8 rxyzn model trained for a few epochs on one demo frame, held out on the other."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("prelabel_model") / "model.pt"
    cfg = TrainConfig(config="rxyzn", width=8, epochs=6, crop_width=256, batch_size=2, lr=1e-2, threads=1)
    ckpt = train(frames[:1], frames[1:], cfg, RELLIS, out, log=lambda _: None)
    return out, ckpt


def test_official_width_has_the_papers_parameter_count():
    assert count_parameters(SalsaNext(num_classes=20, in_channels=5, width=32)) == 6_711_572
    assert count_parameters(SalsaNext(num_classes=20, in_channels=5, width=8)) == 422_900
    names = {n.split(".")[0] for n, _ in SalsaNext(width=8).named_parameters()}
    assert names == {"downCntx", "downCntx2", "downCntx3", *(f"resBlock{i}" for i in range(1, 6)),
                     *(f"upBlock{i}" for i in range(1, 5)), "logits"}


def test_official_checkpoint_loads_and_a_mismatched_one_is_named(tmp_path):
    torch.manual_seed(0)
    net = SalsaNext(num_classes=20, in_channels=5, width=4).eval()
    for m in net.modules():  # non-trivial batch-norm statistics, so a lost buffer would show
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
    path = tmp_path / "salsanext.pt"
    torch.save({"epoch": 3, "state_dict": official_state_dict(net)}, path)
    model, spec, _ = load_model(path)
    assert (spec.config, spec.width, spec.num_classes, spec.ontology) == ("rxyzi", 4, 20, "semantic-kitti")
    assert spec.normalization.mean[0] == pytest.approx(12.12)
    x = torch.randn(1, 5, 32, 64)
    with torch.no_grad():
        assert torch.equal(model(x), net(x))

    bad = official_state_dict(net)
    del bad["module.logits.bias"]
    bad["module.extra.weight"] = torch.zeros(1)
    bad["module.downCntx.conv1.weight"] = torch.zeros(4, 7, 1, 1)
    torch.save({"state_dict": bad}, tmp_path / "bad.pt")
    with pytest.raises(AnnotatorError) as err:
        load_weights(SalsaNext(num_classes=20, in_channels=5, width=4), bad, source="bad.pt")
    msg = str(err.value)
    assert msg.startswith("bad.pt:") and "\n" not in msg
    assert "logits.bias" in msg and "extra.weight" in msg and "downCntx.conv1.weight (4, 7, 1, 1) vs (4, 5, 1, 1)" in msg
    # a width-8 network refuses width-4 weights, listing the shapes
    with pytest.raises(AnnotatorError, match="shape mismatches"):
        load_weights(SalsaNext(num_classes=20, in_channels=5, width=8), official_state_dict(net))
    # the CLI reports a broken model file in one line
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert main(["export-onnx", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "x.onnx")]) == 2
    assert not (tmp_path / "x.onnx").exists()


def test_channels_follow_the_paper_and_are_z_scored(frames):
    assert len(INPUT_CONFIGS["rxyzirn"]) == 7 and INPUT_CONFIGS["rxyzi_gau"] == INPUT_CONFIGS["rxyzi"]
    f = frames[0]
    proj = f.prepared.projection
    # range channel = the range image; x of each owner pixel = its point's x
    np.testing.assert_allclose(np.nan_to_num(f.images[0]), proj.range_image, rtol=1e-6)
    owners = proj.owner[proj.filled]
    np.testing.assert_array_equal(f.images[1][proj.filled], f.prepared.scan.points[owners, 0])
    n = f.prepared.values("near_range_reflectivity")
    np.testing.assert_array_equal(f.images[4][proj.filled], n[owners])
    norm = Normalization.fit(INPUT_CONFIGS["rxyzn"], [fr.images for fr in frames])
    z = np.stack([norm.apply(fr.images) for fr in frames])
    filled = np.stack([np.isfinite(fr.images) for fr in frames])
    for c in range(5):
        vals = z[:, c][filled[:, c]]
        assert abs(vals.mean()) < 1e-3 and vals.std() == pytest.approx(1, abs=1e-3)
    assert np.all(z[~filled] == 0)
    # intensity and reflectivity are z-scored in log space (they span orders of magnitude)
    assert norm.log_offset[:4] == (0.0,) * 4 and norm.log_offset[4] > 0
    lin = Normalization.fit(INPUT_CONFIGS["rxyzn"], [fr.images for fr in frames], log_signal=False)
    assert lin.log_offset == (0.0,) * 5 and lin.mean[:4] == pytest.approx(norm.mean[:4])
    assert Normalization.from_dict(norm.to_dict()) == norm


def test_crop_augmentation_keeps_geometry_consistent(frames):
    """After the roll + rotation and the flip, every pixel's x, y still point along its column's azimuth."""
    f = frames[0]
    w = f.images.shape[-1]
    rng = np.random.default_rng(3)
    flips = set()

    def offsets(img, ok):
        """Column of each pixel's azimuth (SemanticKITTI formula) minus its column, wrapped."""
        col = np.broadcast_to(np.arange(img.shape[-1]), ok.shape)[ok]
        expect = 0.5 * (1 - np.arctan2(img[2][ok], img[1][ok]) / np.pi) * w
        return (expect - col + w / 2) % w - w / 2

    d0 = np.median(offsets(f.images, np.isfinite(f.images[1])))  # the scan's own column convention
    for _ in range(6):
        state = rng.bit_generator.state
        img, lab = _crop(f, 100, 256, rng, 0.0, INPUT_CONFIGS["rxyzn"])
        probe = np.random.default_rng()
        probe.bit_generator.state = state
        probe.integers(w)  # the roll: whatever it is, x and y turn with it
        flipped = bool(probe.random() < 0.5)
        flips.add(flipped)
        ok = np.isfinite(img[1]) & (lab > 0)
        # the crop reads as columns 100.. of a rotated scan, or of its mirror image
        offset = (w - 100 - 255 - d0) if flipped else (100 + d0)
        err = (offsets(img, ok) - offset + w / 2) % w - w / 2
        assert np.percentile(np.abs(err), 95) < 2.0, (flipped, np.median(err))
        assert np.isin(lab[ok], np.unique(f.labels)).all()
        assert img[0][ok].min() > 0  # range untouched
    assert flips == {True, False}
    _, lab = _crop(f, 0, 256, np.random.default_rng(0), 0.5, INPUT_CONFIGS["rxyzn"])
    assert 0 < np.mean(lab == 0) < 1


def test_a_tiny_model_trains_and_its_loss_falls(trained):
    path, ckpt = trained
    losses = [h["loss"] for h in ckpt["history"]]
    assert len(losses) == 6 and all(np.isfinite(losses))
    assert losses[-1] < 0.9 * losses[0], losses
    assert 0 < ckpt["history"][-1]["val_miou"] <= 1
    saved = read_checkpoint(path)
    assert saved["epoch"] == 6 and "optimizer" in saved and saved["model"]["config"] == "rxyzn"
    assert saved["model"]["normalization"]["channels"] == list(INPUT_CONFIGS["rxyzn"])


def test_the_same_seed_trains_the_same_weights(frames, tmp_path):
    """The seed fixes the first weights too (this torch seeds each process at random, so the draw
    must follow ``torch.manual_seed``): two runs with one seed end with the same network."""
    cfg = TrainConfig(config="rxyzn", width=4, epochs=1, crop_width=256, threads=1, seed=3)
    first = train(frames[:1], [], cfg, RELLIS, tmp_path / "a.pt", log=lambda _: None)
    torch.manual_seed(12345)  # whatever the process drew before
    second = train(frames[:1], [], cfg, RELLIS, tmp_path / "b.pt", log=lambda _: None)
    assert first["history"][0]["loss"] == second["history"][0]["loss"]
    for name, weights in first["state_dict"].items():
        assert torch.equal(weights, second["state_dict"][name]), name


def test_reflectivity_head_config_trains(demo, tmp_path):
    fr = labelled_frames(demo, "rxyzi_gau", RELLIS)
    cfg = TrainConfig(config="rxyzi_gau", width=4, epochs=1, crop_width=256, threads=1)
    ckpt = train(fr[:1], [], cfg, RELLIS, tmp_path / "gau.pt", log=lambda _: None)
    mean, std = ckpt["reflectivity_classes"]
    assert np.isfinite(ckpt["history"][0]["loss"]) and len(mean) == RELLIS.num_training_classes
    assert len({round(m, 3) for m, s in zip(mean, std) if s != 1.0}) > 3  # classes differ in reflectivity
    model, spec, _ = load_model(tmp_path / "gau.pt")
    assert spec.reflectivity_head and any(n.startswith("reflHead") for n, _ in model.named_parameters())
    labels = Prelabeler(tmp_path / "gau.pt").predict(fr[1].prepared)
    assert labels.shape == (len(fr[1].prepared),)


def test_onnx_gives_the_same_labels_as_torch(trained, frames, tmp_path):
    path, _ = trained
    assert main(["export-onnx", str(path), "--out", str(tmp_path / "m.onnx")]) == 0
    prepared = frames[1].prepared
    eager = Prelabeler(path, backend="torch").predict(prepared)
    onnx = Prelabeler(tmp_path / "m.onnx").predict(prepared)
    in_memory = Prelabeler(path).predict(prepared)  # a .pt runs through onnxruntime by default
    assert len(np.unique(eager[prepared.scan.valid])) >= 2  # a model that has learnt something
    np.testing.assert_array_equal(onnx, eager)
    np.testing.assert_array_equal(in_memory, eager)
    assert set(np.unique(eager)) <= set(RELLIS.labels)  # raw ids
    assert np.all(eager[~prepared.scan.valid] == 0)
    # exporting leaves the network as it was (the exporter once put it back into training mode)
    model, spec, _ = load_model(path)
    x = torch.from_numpy(Prelabeler(path).inputs(prepared))
    with torch.no_grad():
        before = model(x)
        onnx_bytes(model, spec)
        assert not model.training and torch.equal(model(x), before)
    # dynamic width: a narrower (padded) image runs too
    pl = Prelabeler(tmp_path / "m.onnx")
    x = pl.inputs(prepared)[..., :400]
    assert pl.logits(np.pad(x, [(0, 0), (0, 0), (0, 0), (0, 16)])).shape[-1] == 416


def test_losses_match_their_definitions():
    """Lovasz-softmax of one-hot predictions is the mean Jaccard loss of the classes present;
    the class weights are inverse square-root frequencies."""
    rng = np.random.default_rng(0)
    y = torch.from_numpy(rng.integers(0, 5, (2, 8, 16)))
    pred = torch.from_numpy(np.where(rng.random((2, 8, 16)) < 0.7, y.numpy(), rng.integers(1, 5, (2, 8, 16))))
    probs = torch.nn.functional.one_hot(pred, 5).permute(0, 3, 1, 2).float()
    keep = y > 0
    ious = [((pred == c) & (y == c) & keep).sum() / (((pred == c) | (y == c)) & keep).sum()
            for c in torch.unique(y[keep]).tolist()]
    assert float(lovasz_softmax(probs, y)) == pytest.approx(1 - float(torch.stack(ious).mean()), abs=1e-6)
    assert float(lovasz_softmax(torch.nn.functional.one_hot(y, 5).permute(0, 3, 1, 2).float(), y)) == 0
    w = class_weights([100, 400, 100, 0])
    assert w[0] == 0 and w[3] == 0 and w[2] / w[1] == pytest.approx(2.0) and w[1:3].mean() == pytest.approx(1.0)


def test_knn_labels_points_hidden_behind_a_pixel_owner():
    h, w = 8, 32
    rng_img = np.full((h, w), 20.0, np.float32)  # a wall at 20 m, class 2
    lab_img = np.full((h, w), 2, np.int64)
    rng_img[4, 10], lab_img[4, 10] = 5.0, 7  # a person at 5 m owns pixel (4, 10)
    rng_img[0, :] = 0  # an empty row
    rows = np.array([4, 4, 2, -1], np.int32)
    cols = np.array([10, 10, 31, -1], np.int32)
    ranges = np.array([5.0, 20.1, 20.0, 0.0], np.float32)  # owner, hidden wall point, seam point, invalid
    out = knn_labels(rng_img, lab_img, rows, cols, ranges, num_classes=10)
    assert out.tolist() == [7, 2, 2, 0]
    # with no neighbour within the cut-off, a hidden point keeps its pixel's label
    far = knn_labels(rng_img, lab_img, rows[1:2], cols[1:2], np.array([60.0], np.float32), num_classes=10)
    assert far.tolist() == [7]


def test_train_cli_refuses_bad_requests(demo, tmp_path, capsys):
    unlabelled = tmp_path / "flat"
    unlabelled.mkdir()
    scan = next((demo / "sequences" / "00" / "velodyne").glob("*.bin"))
    (unlabelled / scan.name).write_bytes(scan.read_bytes())
    assert main(["train", str(unlabelled), "--epochs", "1", "--out", str(tmp_path / "m.pt")]) == 2
    assert "no labelled frames" in capsys.readouterr().err
    (unlabelled / f"{scan.stem}.label").write_bytes(np.zeros(64 * 2048, np.uint32).tobytes())  # nothing labelled
    assert main(["train", str(unlabelled), "--epochs", "1", "--out", str(tmp_path / "m.pt")]) == 2
    assert "no labelled frames" in capsys.readouterr().err and not (tmp_path / "m.pt").exists()
    (unlabelled / f"{scan.stem}.label").write_bytes(np.full(64 * 2048, 40, np.uint32).tobytes())  # road: SemanticKITTI
    assert main(["train", str(unlabelled), "--epochs", "1", "--ontology", "rellis", "--out", str(tmp_path / "m.pt")]) == 2
    err = capsys.readouterr().err
    assert "none of its 1 label files has a training class of ontology rellis" in err and "--ontology" in err, err
    assert main(["train", str(demo), "--config", "rgb", "--epochs", "1", "--out", str(tmp_path / "m.pt")]) == 2
    assert "unknown input configuration" in capsys.readouterr().err
    assert main(["train", str(demo), "--out", str(tmp_path / "m.pt")]) == 2
    (tmp_path / "exists.pt").write_bytes(b"x")
    assert main(["train", str(demo), "--epochs", "1", "--out", str(tmp_path / "exists.pt")]) == 2
    assert "--resume" in capsys.readouterr().err


def test_a_killed_train_resumes(demo, tmp_path):
    out = tmp_path / "model.pt"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "annotator", "train", str(demo), "--width", "4", "--threads", "1",
           "--val-frames", "1", "--seed", "2", "--out", str(out)]
    proc = subprocess.Popen(cmd + ["--epochs", "100"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert out.exists(), proc.stderr.read().decode() if proc.poll() is not None else "no checkpoint in 60 s"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    killed = read_checkpoint(out)
    done = killed["epoch"]
    assert 1 <= done < 100
    res = subprocess.run(cmd + ["--epochs", str(done + 1), "--resume"], env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert f"resuming {out} after epoch {done}" in res.stdout
    assert f"epoch {done + 1}/{done + 1}" in res.stdout and "held-out mIoU" in res.stdout
    resumed = read_checkpoint(out)
    assert resumed["epoch"] == done + 1 and [h["epoch"] for h in resumed["history"]] == list(range(1, done + 2))
    assert resumed["model"] == killed["model"]  # the normalisation of the first run is kept
    assert resumed["val_frames"] == killed["val_frames"] == ["00/000001"]
    assert resumed["elapsed_s"] > killed["elapsed_s"]
    step = {k: v["step"] for k, v in resumed["optimizer"]["state"].items()}
    assert all(s > {k: v["step"] for k, v in killed["optimizer"]["state"].items()}[k] for k, s in step.items())


def test_save_checkpoint_is_atomic_and_readable(tmp_path):
    net = SalsaNext(num_classes=4, in_channels=5, width=4)
    path = save_checkpoint(tmp_path / "a.pt", {"state_dict": net.state_dict(), "rng": np.random.default_rng(1).bit_generator.state})
    assert read_checkpoint(path)["rng"]["state"]["state"] == np.random.default_rng(1).bit_generator.state["state"]["state"]
    assert [p.name for p in tmp_path.iterdir()] == ["a.pt"]
    with pytest.raises(AnnotatorError, match="no such model file"):
        read_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": 1}, tmp_path / "b.pt")
    with pytest.raises(AnnotatorError, match="state_dict"):
        read_checkpoint(tmp_path / "b.pt")


def test_checkpoints_load_into_the_official_dataparallel_as_saved(frames, tmp_path):
    """The official user.py: nn.DataParallel(SalsaNext(n)).load_state_dict(ckpt["state_dict"], strict=True);
    our SalsaNext has the official module names and shapes, so it stands in for the official class."""
    cfg = TrainConfig(config="rxyzi", width=32, epochs=1, minutes=0.05, crop_width=64, threads=1, log_signal=False)
    ckpt = train(frames[:1], [], cfg, RELLIS, tmp_path / "w32.pt", log=lambda _: None)
    saved = torch.load(tmp_path / "w32.pt", map_location="cpu")  # the official call (weights_only by default now)
    official = torch.nn.DataParallel(SalsaNext(num_classes=RELLIS.num_training_classes, in_channels=5, width=32))
    official.load_state_dict(saved["state_dict"], strict=True)
    assert all(k.startswith("module.") for k in ckpt["state_dict"])
    assert main(["export-checkpoint", str(tmp_path / "w32.pt"), "--official", "--out", str(tmp_path / "official")]) == 0
    exported = torch.load(tmp_path / "official" / "SalsaNext", map_location="cpu")
    assert set(exported) == {"epoch", "state_dict"}
    official.load_state_dict(exported["state_dict"], strict=True)
    # width 8 (the default) cannot be the official network: refused in one line, nothing written
    train(frames[:1], [], TrainConfig(config="rxyzn", width=8, epochs=1, crop_width=64, threads=1), RELLIS,
          tmp_path / "w8.pt", log=lambda _: None)
    assert main(["export-checkpoint", str(tmp_path / "w8.pt"), "--official", "--out", str(tmp_path / "no")]) == 2
    assert not (tmp_path / "no").exists()
