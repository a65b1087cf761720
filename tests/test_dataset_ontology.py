"""Without ``--ontology``, ``serve`` and ``train`` take the packaged ontology the labels are in
(``annotator.io.labels_ontology``)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from annotator.app._serve import _ontology
from annotator.cli import main
from annotator.core.labels import write_labels


def _folder(root, ids, n=2, points=50):
    """A flat folder of ``n`` scans, each with a label file of class ``ids[k]`` (None: no file)."""
    root.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        np.random.default_rng(k).uniform(-20, 20, (points, 4)).astype(np.float32).tofile(root / f"{k:06d}.bin")
        if ids[k] is not None:
            write_labels(root / f"{k:06d}.label", np.full(points, ids[k], np.uint32))
    return root


def _args(path, labels_dir=None, ontology=None):
    return argparse.Namespace(path=str(path), labels_dir=None if labels_dir is None else str(labels_dir), ontology=ontology)


def test_the_ontology_comes_from_the_labels_class_ids(tmp_path):
    street = _folder(tmp_path / "street", [40, 48])  # road, sidewalk: SemanticKITTI only
    name, said = _ontology(_args(street))
    assert name == "semantic-kitti" and "semantic-kitti" in said and "--ontology" in said
    name, said = _ontology(_args(_folder(tmp_path / "trail", [3, 23])))  # grass, concrete: RELLIS-3D only
    assert name == "rellis" and "rellis" in said
    # no labels, or ids both hold (10 is a class in each): rellis, nothing said
    assert _ontology(_args(_folder(tmp_path / "bare", [None, None]))) == ("rellis", "")
    assert _ontology(_args(_folder(tmp_path / "both", [10, None]))) == ("rellis", "")
    assert _ontology(_args(street, ontology="rellis")) == ("rellis", "")


def test_the_labels_dir_counts_first_and_a_torn_file_is_left_out(tmp_path):
    street = _folder(tmp_path / "street", [40, 48])
    mine = tmp_path / "mine"
    assert _ontology(_args(street, labels_dir=mine))[0] == "semantic-kitti", "empty: the dataset's own labels"
    mine.mkdir()
    write_labels(mine / "000000.label", np.full(50, 23, np.uint32))  # concrete: RELLIS-3D only
    (mine / "000001.label").write_bytes(b"\x01\x02\x03")
    assert _ontology(_args(street, labels_dir=mine))[0] == "rellis"


def test_labels_of_no_packaged_ontology_are_one_line(tmp_path, capsys):
    odd = _folder(tmp_path / "odd", [4000, None])
    assert main(["serve", str(odd), "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(odd) in err and "give --ontology" in err, err
    with pytest.raises(Exception, match="4000"):
        _ontology(_args(odd))
