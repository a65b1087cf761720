"""Training export: scans without no-returns and labels to match, names every SemanticKITTI
reader accepts, a data config whose split the official tools read, mmdetection3d's files with
the ontology's mapping, confidence and weights, outputs that never land on the dataset, and a
submission tree that passes validate_submission.py's checks."""

from __future__ import annotations

import csv
import io
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from annotator.core.errors import AnnotatorError
from annotator.core.labels import read_labels
from annotator.core.ontology import load_ontology
from annotator.export import (ExportOptions, Piece, export, export_entries, mmdet3d_metainfo, parse_split, plan_export,
                              zip_bytes)
from annotator.io import open_dataset

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("seq")
    generate_demo(root / "data", DemoConfig(frames=3, seed=0))
    return root / "data"


def _labels_of(dataset):
    return lambda i: read_labels(dataset.frames[i].label_path) if dataset.frames[i].label_path.exists() else None


def _cli(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "annotator", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, check=False)


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_export_writes_valid_points_labels_to_match_and_the_way_back(demo, tmp_path):
    dataset = open_dataset(demo)
    rellis = load_ontology("rellis")
    summary = export(dataset, _labels_of(dataset), rellis, tmp_path / "out", split={"train": ["00"]})
    assert summary["frames"] == 3 and summary["dropped_points"] > 0
    seq = tmp_path / "out" / "sequences" / "00"
    for f in dataset.frames:
        scan = dataset.load(f.index, labels=False)
        truth = read_labels(f.label_path)
        points = np.fromfile(seq / "velodyne" / f"{f.name}.bin", "<f4").reshape(-1, 4)
        labels = read_labels(seq / "labels" / f"{f.name}.label")
        index = np.fromfile(seq / "point_index" / f"{f.name}.index", "<u4")
        assert len(points) == len(labels) == len(index) == int(scan.valid.sum()) < len(scan)
        assert np.linalg.norm(points[:, :3], axis=1).min() > 0, "no (0, 0, 0) no-return is exported"
        np.testing.assert_array_equal(points[:, :3], scan.points[index])  # the index leads back to the file
        np.testing.assert_array_equal(labels, truth[index])
    config = yaml.safe_load((tmp_path / "out" / "rellis.yaml").read_text())
    assert set(config) >= {"labels", "color_map", "content", "learning_map", "learning_map_inv", "learning_ignore",
                           "split", "sensor"}
    assert config["name"] == "kitti" and config["ontology"] == "rellis"  # SalsaNext loads dataset/<name>/parser.py
    assert config["color_map"][17] == list(rellis.colors_rgb[17][::-1]), "color_map is BGR"
    assert abs(sum(config["content"].values()) - 1.0) < 1e-6 and config["content"][3] > 0.1  # grass
    assert config["learning_ignore"][0] is True and config["learning_ignore"][1] is False
    assert config["split"] == {"train": [0], "valid": [], "test": []}
    assert len(config["sensor"]["img_means"]) == 5 and all(s > 0 for s in config["sensor"]["img_stds"])
    assert load_ontology(tmp_path / "out" / "rellis.yaml").colors_rgb == rellis.colors_rgb  # reads back as RGB
    rows = list(csv.DictReader((tmp_path / "out" / "export_frames.csv").open()))
    assert [(r["sequence"], r["name"], r["scan_path"]) for r in rows] == \
        [("00", f.name, str(f.scan_path)) for f in dataset.frames]


def test_the_default_split_names_train_valid_and_test_and_says_so(demo, tmp_path):
    result = _cli("export", demo, "--out", tmp_path / "out", "--no-stats")
    assert result.returncode == 0, result.stderr
    config = yaml.safe_load((tmp_path / "out" / "rellis.yaml").read_text())
    assert config["split"] == {"train": [0], "valid": [0], "test": []}  # count.py reads all three, SalsaNext two
    assert "no --split: every sequence is in train and in valid" in result.stderr
    assert "ontology rellis (detected from the labels" in result.stderr
    assert "export: frame 3/3" in result.stderr, "progress while it reads the scans"
    assert "detected" in _cli("export", "--help").stdout


def test_a_failed_export_writes_nothing(demo, tmp_path):
    dataset = open_dataset(demo)
    rellis = load_ontology("rellis")
    n = len(dataset.load(0, labels=False))
    with pytest.raises(AnnotatorError, match="labels for a scan of"):
        export_entries(dataset, lambda i: np.zeros(n - 1, np.uint32) if i == 0 else None, rellis)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("mine")
    last = len(dataset) - 1  # the bad frame comes last: the good ones were already staged
    bad = lambda i: np.full(n, 2, np.uint32) if i == last else read_labels(dataset.frames[i].label_path)  # noqa: E731
    with pytest.raises(AnnotatorError, match=r"class ids \[2\]"):
        export(dataset, bad, rellis, tmp_path / "out")
    assert _tree(tmp_path / "out") == {"keep.txt": b"mine"}, "nothing lands unless every frame passed"
    with pytest.raises(AnnotatorError, match="no sequence 07"):
        parse_split(["train=00,07"], dataset.sequences)
    with pytest.raises(AnnotatorError, match="NAME=SEQ"):
        parse_split(["train"], dataset.sequences)
    with pytest.raises(AnnotatorError, match="train, valid"):
        parse_split(["training=00"], dataset.sequences)
    with pytest.raises(AnnotatorError, match="share frames"):
        plan_export(dataset, parse_split(["train=00:0-1", "valid=00:1-"], dataset.sequences))


def test_out_that_resolves_onto_the_dataset_is_refused(demo, tmp_path):
    data = tmp_path / "DATA"
    shutil.copytree(demo, data)
    before = _tree(data)
    mine = tmp_path / "mine" / "00"
    mine.mkdir(parents=True)
    for f in open_dataset(data).frames:
        (mine / f"{f.name}.label").write_bytes(np.zeros(131072, "<u4").tobytes())
    # the case: the sequence folder as dataset, its root as --out
    result = _cli("export", data / "sequences" / "00", "--out", data, "--labels-dir", tmp_path / "mine", "--no-stats",
                  "--ontology", "rellis")
    assert result.returncode == 2 and "would overwrite the dataset's" in result.stderr, result.stderr
    assert "\n" not in result.stderr.strip()
    link = tmp_path / "link"
    link.symlink_to(data)
    for out in (data, data / "sequences" / "export", link):  # inside it, or a symlink to it
        result = _cli("export", data, "--out", out, "--labels-dir", tmp_path / "mine", "--no-stats")
        assert result.returncode == 2 and "inside the dataset" in result.stderr, (out, result.stderr)
    assert _tree(data) == before, "the ground truth is untouched"


def test_frame_ranges_split_one_sequence_and_mmdet3d_gets_every_split(demo, tmp_path):
    dataset = open_dataset(demo)
    result = _cli("export", demo, "--out", tmp_path / "mm", "--format", "mmdet3d", "--no-stats",
                  "--split", "train=00:0-1", "val=00:2-")
    assert result.returncode == 0, result.stderr
    out = tmp_path / "mm"
    config = yaml.safe_load((out / "rellis.yaml").read_text())
    assert config["split"] == {"train": [0], "valid": [1], "test": []}
    assert sorted(p.name for p in (out / "sequences" / "00" / "labels").iterdir()) == ["000000.label", "000001.label"]
    assert sorted(p.name for p in (out / "sequences" / "01" / "labels").iterdir()) == ["000002.label"]
    infos = {name: pickle.loads((out / f"semantickitti_infos_{name}.pkl").read_bytes()) for name in ("train", "val", "test")}
    assert [len(i["data_list"]) for i in infos.values()] == [2, 1, 0]
    item = infos["val"]["data_list"][0]
    points = np.fromfile(out / item["lidar_points"]["lidar_path"], np.float32).reshape(-1, 4)
    labels = read_labels(out / item["pts_semantic_mask_path"])
    scan = dataset.load(2, labels=False)
    assert item["lidar_points"]["num_pts_feats"] == 4 and len(points) == len(labels) == int(scan.valid.sum())
    np.testing.assert_array_equal(points[:, :3], scan.points[scan.valid])
    # the mapping mmdetection3d's dataset needs: RELLIS grass is grass, not SemanticKITTI's car
    rellis = load_ontology("rellis")
    meta = mmdet3d_metainfo(rellis)
    assert meta["classes"][meta["seg_label_mapping"][3]] == "grass" and meta["classes"][meta["seg_label_mapping"][17]] == "person"
    assert meta["seg_label_mapping"][0] == meta["ignore_index"] == len(meta["classes"]) == 14
    assert meta["seg_label_mapping"][7] == meta["ignore_index"], "sky is ignored in training"
    assert meta["max_label"] == 34 and infos["train"]["metainfo"]["seg_label_mapping"] == meta["seg_label_mapping"]
    text = (out / "mmdet3d_dataset.py").read_text()
    namespace: dict = {}
    exec(compile(text.replace("_base_ =", "_base = "), "mmdet3d_dataset.py", "exec"), namespace)  # plain Python
    assert namespace["metainfo"]["seg_label_mapping"] == meta["seg_label_mapping"]
    assert namespace["val_dataloader"]["dataset"]["ann_file"] == "semantickitti_infos_val.pkl"
    assert namespace["data_root"] == str(out.resolve()) + "/" and namespace["dataset_type"] == "RellisSegDataset"
    assert "class RellisSegDataset(SemanticKittiDataset)" in (out / "mmdet3d_classes.py").read_text()
    assert "'grass', 'tree'" in (out / "mmdet3d_classes.py").read_text()
    # a sequence in two splits is in both (no split is dropped)
    both = _cli("export", demo, "--out", tmp_path / "both", "--format", "mmdet3d", "--no-stats",
                "--split", "train=00", "valid=00")
    assert both.returncode == 0, both.stderr
    assert all(len(pickle.loads((tmp_path / "both" / f"semantickitti_infos_{n}.pkl").read_bytes())["data_list"]) == 3
               for n in ("train", "val"))


def test_mmdetection3d_reads_our_classes_right(demo, tmp_path):
    """mmdetection3d's own SemanticKittiDataset and transforms on the export (when installed)."""
    pytest.importorskip("mmdet3d", reason="mmdetection3d is not installed (optional: see bench/interop.py)")
    from mmengine.config import Config
    from mmdet3d.registry import DATASETS
    from mmdet3d.utils import register_all_modules

    register_all_modules()
    out = tmp_path / "mm"
    assert _cli("export", demo, "--out", out, "--format", "mmdet3d", "--no-stats").returncode == 0
    from mmengine.utils import import_modules_from_strings

    sys.path.insert(0, str(out))  # the export's dataset class, as a training run's custom_imports finds it
    cfg = Config.fromfile(out / "mmdet3d_dataset.py")
    import_modules_from_strings(**cfg.custom_imports)
    cfg.train_dataloader.dataset.pipeline = [p for p in cfg.test_pipeline if p["type"] != "Pack3DDetInputs"]
    ds = DATASETS.build(cfg.train_dataloader.dataset)
    rellis = load_ontology("rellis")
    meta = mmdet3d_metainfo(rellis)
    for k, f in enumerate(open_dataset(demo).frames):
        item = ds[k]
        truth = rellis.to_training(read_labels(out / "sequences" / "00" / "labels" / f"{f.name}.label"))
        want = np.array([meta["classes"].index(rellis.training_name(t)) if t else meta["ignore_index"] for t in range(15)])
        np.testing.assert_array_equal(item["pts_semantic_mask"], want[truth])


def test_names_every_semantickitti_reader_accepts(tmp_path):
    from annotator.demo import DemoConfig, generate_demo

    generate_demo(tmp_path / "demo", DemoConfig(frames=2, seed=1))
    flat = tmp_path / "flat"
    flat.mkdir()
    for f, name in zip(open_dataset(tmp_path / "demo").frames, ("street_a", "street_b")):
        shutil.copy(f.scan_path, flat / f"{name}.bin")
        shutil.copy(f.label_path, flat / f"{name}.label")
    result = _cli("export", flat, "--out", tmp_path / "out", "--no-stats", "--ontology", "rellis")
    assert result.returncode == 0, result.stderr
    seq = tmp_path / "out" / "sequences" / "00"
    assert sorted(p.name for p in (seq / "labels").iterdir()) == ["000000.label", "000001.label"]
    assert sorted(p.name for p in (seq / "velodyne").iterdir()) == ["000000.bin", "000001.bin"]
    rows = list(csv.DictReader((tmp_path / "out" / "export_frames.csv").open()))
    assert [r["source_name"] for r in rows] == ["street_a", "street_b"] and "renamed" in result.stderr


def test_with_confidence_exports_source_confidence_and_weight(demo, tmp_path):
    from annotator.batch import SOURCE_PERSON, Autolabel, AutolabelConfig

    person = tmp_path / "person" / "00"
    person.mkdir(parents=True)
    truth = read_labels(demo / "sequences" / "00" / "labels" / "000000.label")
    (person / "000000.label").write_bytes(np.where((truth & 0xFFFF) == 17, truth, 0).astype("<u4").tobytes())
    auto = tmp_path / "auto"
    Autolabel(demo, auto, AutolabelConfig(proposals=False, propagate=2), labels_dir=tmp_path / "person").run(progress=False)
    result = _cli("export", demo, "--labels-dir", auto, "--out", tmp_path / "out", "--with-confidence", "--no-stats",
                  "--ontology", "rellis")
    assert result.returncode == 0, result.stderr
    seq = tmp_path / "out" / "sequences" / "00"
    dataset = open_dataset(demo)
    for f in dataset.frames:
        index = np.fromfile(seq / "point_index" / f"{f.name}.index", "<u4")
        label_path = auto / "sequences" / "00" / "labels" / f"{f.name}.label"
        src = np.fromfile(label_path.with_suffix(".source"), np.uint8)[index]
        conf = np.fromfile(label_path.with_suffix(".confidence"), "<f2")[index].astype(np.float32)
        got_src = np.fromfile(seq / "source" / f"{f.name}.source", np.uint8)
        got_conf = np.fromfile(seq / "confidence" / f"{f.name}.confidence", "<f4")
        weight = np.fromfile(seq / "weight" / f"{f.name}.weight", "<f4")
        labelled = (read_labels(seq / "labels" / f"{f.name}.label") & 0xFFFF) != 0
        np.testing.assert_array_equal(got_src, src)
        np.testing.assert_array_equal(got_conf, conf)
        np.testing.assert_array_equal(weight[~labelled], 0)
        assert (weight[labelled & (src == SOURCE_PERSON)] == 1).all()
        machine = labelled & (src != SOURCE_PERSON)
        np.testing.assert_allclose(weight[machine], conf[machine])
    hint = _cli("export", demo, "--labels-dir", auto, "--out", tmp_path / "o2", "--no-stats", "--ontology", "rellis")
    assert "--with-confidence exports them" in hint.stderr


def _validate_submission(data: bytes, dataset) -> None:
    """validate_submission.py's checks (semantic-kitti-api), written out: the zip holds the folder
    entries, sequences/XX/predictions/ for every sequence, one .label per scan, each with as
    many uint32 labels as its scan has points."""
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        names = set(zf.namelist())
        assert "sequences/" in names
        for seq in dataset.sequences:
            assert f"sequences/{seq}/" in names and f"sequences/{seq}/predictions/" in names
        files = sorted(n for n in names if n.endswith(".label"))
        assert len(files) == len(dataset), "one prediction per scan"
        for f in dataset.frames:
            name = f"sequences/{f.sequence}/predictions/{f.name}.label"
            assert name in names, f"{name} missing"
            raw = zf.read(name)
            assert len(raw) % 4 == 0 and len(raw) // 4 == len(dataset.load(f.index, labels=False))


def test_submission_has_every_frame_and_folder_entries(demo, tmp_path):
    dataset = open_dataset(demo)
    labelled_one = lambda i: read_labels(dataset.frames[i].label_path) if i == 1 else None  # noqa: E731
    entries = export_entries(dataset, labelled_one, load_ontology("rellis"), submission=True)
    _validate_submission(zip_bytes(entries), dataset)
    result = _cli("export", demo, "--out", tmp_path / "s.zip", "--zip", "--submission", "--no-stats")
    assert result.returncode == 0, result.stderr
    _validate_submission((tmp_path / "s.zip").read_bytes(), dataset)
    bad = _cli("export", demo, "--out", tmp_path / "x", "--split", "train=42")
    assert bad.returncode == 2 and bad.stderr.startswith("annotator: error: --split")
    assert not (tmp_path / "x").exists()


def test_pieces_and_plan_keep_names_that_already_fit(demo):
    dataset = open_dataset(demo)
    assert parse_split(["train=00:0-1", "valid=00:2-"], dataset.sequences) == \
        {"train": [Piece("00", 0, 1)], "valid": [Piece("00", 2, None)]}
    plan = plan_export(dataset)
    assert [(ef.sequence, ef.name) for ef in plan.frames] == [("00", f.name) for f in dataset.frames]
    assert plan.default_split and plan.split == {"train": ["00"], "valid": ["00"], "test": []}
    with pytest.raises(AnnotatorError, match="predictions only"):
        ExportOptions(submission=True, mmdet3d=True)
