from __future__ import annotations

import json

import numpy as np
import pytest

from annotator.cli import main
from annotator.evaluation import Confusion
from annotator.core.labels import pack_labels, write_labels
from annotator.core.ontology import load_ontology


def test_iou_protocol():
    onto = load_ontology("rellis")
    gt = np.array([3, 3, 3, 4, 4, 0, 0, 1])  # 0 void and 1 dirt are ignored in ground truth
    pred = np.array([3, 3, 4, 4, 4, 4, 3, 3])
    conf = Confusion.empty(onto).add(pred, gt)
    iou = conf.iou()
    grass, tree = onto.to_training([3])[0], onto.to_training([4])[0]
    assert iou[grass] == pytest.approx(2 / 3)  # tp 2, fn 1
    assert iou[tree] == pytest.approx(2 / 3)  # tp 2, fp 1
    assert conf.miou() == pytest.approx(2 / 3)
    assert np.isnan(iou[0])


def test_eval_cli_on_dataset_folders(tmp_path, capsys):
    rng = np.random.default_rng(1)
    for root in ("gt", "pred"):
        (tmp_path / root / "sequences" / "00" / "labels").mkdir(parents=True)
    for k in range(3):
        gt = rng.choice([3, 4, 19, 23], 1000)
        pred = gt.copy()
        pred[:100] = 4
        write_labels(tmp_path / "gt" / "sequences" / "00" / "labels" / f"{k:06d}.label", pack_labels(gt, np.full(1000, 7)))
        write_labels(tmp_path / "pred" / "sequences" / "00" / "labels" / f"{k:06d}.label", pred)
    assert main(["eval", str(tmp_path / "pred"), str(tmp_path / "gt"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["scans"] == 3 and 0.8 < res["miou"] < 1.0 and res["iou"]["tree"] < res["iou"]["grass"]


def test_eval_missing_ground_truth(tmp_path, capsys):
    (tmp_path / "p").mkdir()
    (tmp_path / "g").mkdir()
    write_labels(tmp_path / "p" / "000001.label", np.zeros(3, np.uint32))
    assert main(["eval", str(tmp_path / "p"), str(tmp_path / "g")]) == 2
    assert "no matching ground-truth" in capsys.readouterr().err


def _official_iou_eval(pred_train, gt_train, n_classes, ignore):
    """semantic-kitti-api's iouEval, written out (numpy): conf[pred, gt]; gt-ignored columns zeroed."""
    conf = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(conf, (pred_train, gt_train), 1)
    conf = conf.astype(np.float64)
    conf[:, ignore] = 0
    tp = np.diag(conf)
    fp = conf.sum(axis=1) - tp
    fn = conf.sum(axis=0) - tp
    include = [c for c in range(n_classes) if c not in ignore]
    iou = tp / (tp + fp + fn + 1e-15)
    acc = tp.sum() / (tp[include].sum() + fp[include].sum() + 1e-15)
    return iou, iou[include].mean(), acc


def test_official_numbers_match_the_semantic_kitti_evaluator(tmp_path):
    from annotator.core.ontology import load_ontology
    from annotator.evaluation import Confusion

    kitti = load_ontology("semantic-kitti")
    rng = np.random.default_rng(0)
    raw_ids = np.array(sorted(kitti.labels))
    conf = Confusion.empty(kitti)
    preds, gts = [], []
    for _ in range(4):  # several frames, some classes absent, predictions corrupted
        gt = rng.choice(raw_ids[:12], 5000)
        pred = gt.copy()
        flip = rng.random(5000) < 0.3
        pred[flip] = rng.choice(raw_ids, int(flip.sum()))
        conf.add(pred, gt)
        preds.append(kitti.to_training(pred))
        gts.append(kitti.to_training(gt))
    iou, miou, acc = _official_iou_eval(np.concatenate(preds), np.concatenate(gts), kitti.num_training_classes,
                                        list(kitti.ignore_training_ids))
    official = conf.official()
    np.testing.assert_allclose(official["iou"], iou, atol=1e-6)
    assert abs(official["miou"] - miou) < 1e-6 and abs(official["accuracy"] - acc) < 1e-6
    assert official["miou"] < conf.miou(), "absent classes count 0 in the official mean"


def test_eval_matches_by_sequence_and_detects_the_ontology(tmp_path):
    import subprocess
    import sys

    from annotator.core.labels import write_labels

    for root, folder in (("gt", "labels"), ("pred", "predictions")):
        for seq, value in (("01", 10), ("05", 40)):  # both sequences have a frame 000000
            write_labels(tmp_path / root / "sequences" / seq / folder / "000000.label", np.full(100, value, np.uint32))
    run = lambda *a: subprocess.run([sys.executable, "-m", "annotator", "eval", *map(str, a)],  # noqa: E731
                                    capture_output=True, text=True, check=False)
    ok = run(tmp_path / "pred", tmp_path / "gt")
    assert ok.returncode == 0, ok.stderr
    assert "semantic-kitti" in ok.stdout and "mIoU official" in ok.stdout
    assert "car              100.0" in ok.stdout, ok.stdout  # sequence 05's car is scored against 05, not 01
    flat = tmp_path / "flat"
    write_labels(flat / "000000.label", np.full(100, 10, np.uint32))
    ambiguous = run(flat, tmp_path / "gt")
    assert ambiguous.returncode == 2 and "several sequences" in ambiguous.stderr
    write_labels(tmp_path / "odd" / "a.label", np.full(10, 3, np.uint32))  # 3: RELLIS grass, not a KITTI id
    write_labels(tmp_path / "odd" / "b.label", np.full(10, 252, np.uint32))  # KITTI moving-car, not RELLIS
    assert "give --ontology" in run(tmp_path / "odd", tmp_path / "odd").stderr


def test_rellis_yaml_colours_are_read_as_the_rgb_they_are(tmp_path):
    import yaml

    from annotator.core.ontology import load_ontology

    rellis = load_ontology("rellis")
    doc = {"labels": rellis.labels, "color_map": {k: list(v) for k, v in rellis.colors_rgb.items()},  # RGB, as RELLIS ships
           "learning_map": rellis.learning_map, "learning_map_inv": rellis.learning_map_inv,
           "learning_ignore": {t: t == 0 for t in rellis.learning_map_inv}}
    (tmp_path / "rellis.yaml").write_text(yaml.safe_dump(doc))
    loaded = load_ontology(tmp_path / "rellis.yaml")
    assert loaded.colors_rgb == rellis.colors_rgb and loaded.ignore_training_ids == (0,)
    doc["learning_ignore"] = {t: t in (0, 1) for t in rellis.learning_map_inv}
    doc["color_map"] = {k: list(v[::-1]) for k, v in rellis.colors_rgb.items()}  # the schema's BGR
    (tmp_path / "bgr.yaml").write_text(yaml.safe_dump(doc))
    loaded = load_ontology(tmp_path / "bgr.yaml")
    assert loaded.colors_rgb == rellis.colors_rgb and loaded.ignore_training_ids == (0, 1)
