"""Training export: SemanticKITTI layout checked against scans and ontology, the data config in
the semantic-kitti.yaml schema, and a submission tree that passes validate_submission.py's checks."""

from __future__ import annotations

import io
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
from annotator.export import export, export_entries, parse_split, zip_bytes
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


def test_export_tree_and_its_data_config(demo, tmp_path):
    dataset = open_dataset(demo)
    rellis = load_ontology("rellis")
    summary = export(dataset, _labels_of(dataset), rellis, tmp_path / "out", split={"train": ["00"]})
    assert summary["frames"] == 3
    for f in dataset.frames:
        assert (tmp_path / "out" / f.export_path).read_bytes() == f.label_path.read_bytes()
    config = yaml.safe_load((tmp_path / "out" / "rellis.yaml").read_text())
    assert set(config) >= {"labels", "color_map", "content", "learning_map", "learning_map_inv", "learning_ignore",
                           "split", "sensor"}
    assert config["color_map"][17] == list(rellis.colors_rgb[17][::-1]), "color_map is BGR"
    assert abs(sum(config["content"].values()) - 1.0) < 1e-6 and config["content"][3] > 0.1  # grass
    assert config["learning_ignore"][0] is True and config["learning_ignore"][1] is False
    assert config["split"] == {"train": [0]}
    assert len(config["sensor"]["img_means"]) == 5 and all(s > 0 for s in config["sensor"]["img_stds"])
    assert load_ontology(tmp_path / "out" / "rellis.yaml").colors_rgb == rellis.colors_rgb  # reads back as RGB


def test_export_refuses_wrong_counts_and_unknown_ids(demo):
    dataset = open_dataset(demo)
    rellis = load_ontology("rellis")
    n = len(dataset.load(0, labels=False))
    with pytest.raises(AnnotatorError, match="labels for a scan of"):
        export_entries(dataset, lambda i: np.zeros(n - 1, np.uint32) if i == 0 else None, rellis)
    with pytest.raises(AnnotatorError, match=r"class ids \[2\]"):
        export_entries(dataset, lambda i: np.full(n, 2, np.uint32) if i == 0 else None, rellis)
    with pytest.raises(AnnotatorError, match="no sequence 07"):
        parse_split(["train=00,07"], dataset.sequences)
    with pytest.raises(AnnotatorError, match="NAME=SEQ"):
        parse_split(["train"], dataset.sequences)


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
    result = subprocess.run([sys.executable, "-m", "annotator", "export", str(demo), "--out", str(tmp_path / "s.zip"),
                             "--zip", "--submission", "--no-stats"], capture_output=True, text=True, cwd=REPO,
                            check=False)
    assert result.returncode == 0, result.stderr
    _validate_submission((tmp_path / "s.zip").read_bytes(), dataset)
    bad = subprocess.run([sys.executable, "-m", "annotator", "export", str(demo), "--out", str(tmp_path / "x"),
                          "--split", "train=42"], capture_output=True, text=True, cwd=REPO, check=False)
    assert bad.returncode == 2 and bad.stderr.startswith("annotator: error: --split")


def test_mmdet3d_format_writes_scans_and_info_pickles(demo, tmp_path):
    import pickle

    dataset = open_dataset(demo)
    result = subprocess.run([sys.executable, "-m", "annotator", "export", str(demo), "--out", str(tmp_path / "mm"),
                             "--format", "mmdet3d", "--split", "train=00", "--no-stats"], capture_output=True,
                            text=True, cwd=REPO, check=False)
    assert result.returncode == 0, result.stderr
    info = pickle.loads((tmp_path / "mm" / "semantickitti_infos_train.pkl").read_bytes())
    assert info["metainfo"]["DATASET"] == "SemanticKITTI" and len(info["data_list"]) == len(dataset)
    for item, frame in zip(info["data_list"], dataset.frames):
        points = np.fromfile(tmp_path / "mm" / item["lidar_points"]["lidar_path"], np.float32).reshape(-1, 4)
        labels = read_labels(tmp_path / "mm" / item["pts_semantic_mask_path"])
        scan = dataset.load(frame.index, labels=False)
        assert item["lidar_points"]["num_pts_feats"] == 4 and len(points) == len(labels) == len(scan)
        np.testing.assert_array_equal(points[:, :3], scan.points)
