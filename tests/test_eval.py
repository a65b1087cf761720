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
