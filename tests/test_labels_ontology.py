from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from annotator.core.errors import AnnotatorError
from annotator.core.labels import instance_of, pack_labels, read_labels, semantic_of, write_labels
from annotator.core.ontology import available_ontologies, load_ontology


@settings(max_examples=30, deadline=None)
@given(arrays(np.uint32, st.integers(0, 2000), elements=st.integers(0, 2**32 - 1)))
def test_label_round_trip_is_bit_exact(tmp_path_factory, labels):
    path = tmp_path_factory.mktemp("lbl") / "x.label"
    write_labels(path, labels)
    back = read_labels(path, num_points=len(labels))
    assert back.dtype == np.uint32
    np.testing.assert_array_equal(back, labels)
    np.testing.assert_array_equal(pack_labels(semantic_of(back), instance_of(back)), labels)


def test_write_is_atomic_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "a.label"
    write_labels(path, np.arange(10, dtype=np.uint32))
    with pytest.raises(ValueError):
        write_labels(path, np.zeros((2, 2), np.uint32))
    np.testing.assert_array_equal(read_labels(path), np.arange(10))
    assert [p.name for p in tmp_path.iterdir()] == ["a.label"]


def test_label_length_mismatch_is_reported(tmp_path):
    path = write_labels(tmp_path / "a.label", np.zeros(10, np.uint32))
    with pytest.raises(AnnotatorError, match="has 10 labels but its scan has 11 points"):
        read_labels(path, num_points=11)


def test_pack_rejects_out_of_range():
    with pytest.raises(ValueError):
        pack_labels(np.array([70000]))


@pytest.mark.parametrize("name", ["semantic-kitti", "rellis"])
def test_ontology_maps_invert(name):
    onto = load_ontology(name)
    train = np.arange(onto.num_training_classes)
    np.testing.assert_array_equal(onto.to_training(onto.to_raw(train)), train)
    for raw, t in onto.learning_map.items():
        if t != 0:
            assert onto.learning_map[onto.learning_map_inv[t]] == t
    assert set(onto.colors_rgb) == set(onto.labels)


def test_ontology_facts():
    kitti = load_ontology("semantic-kitti")
    assert kitti.num_training_classes == 20
    assert tuple(kitti.colors([10])[0]) == (100, 150, 245)  # car: the yaml's BGR [245,150,100] as RGB
    assert kitti.to_training([252])[0] == kitti.to_training([10])[0] == 1  # moving-car -> car
    rellis = load_ontology("rellis")
    assert len(rellis.labels) == 20 and rellis.num_training_classes == 15
    assert tuple(rellis.colors([4])[0]) == (0, 255, 0)  # tree stays green: RELLIS values are RGB
    assert rellis.to_training([1, 7, 9, 10, 12]).tolist() == [0, 0, 0, 0, 0]
    assert rellis.to_training([17 | (5 << 16)])[0] == 7  # instance bits are ignored
    assert sorted(available_ontologies()) == ["rellis", "semantic-kitti"]


def test_ontology_from_kitti_yaml_is_bgr(tmp_path):
    y = tmp_path / "o.yaml"
    y.write_text("labels: {0: a, 1: b}\ncolor_map: {0: [0,0,0], 1: [255,0,0]}\n"
                 "learning_map: {0: 0, 1: 1}\nlearning_map_inv: {0: 0, 1: 1}\n")
    onto = load_ontology(y)
    assert tuple(onto.colors([1])[0]) == (0, 0, 255)


def test_bad_ontology_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"labels": {}}')
    with pytest.raises(AnnotatorError, match="not a valid ontology"):
        load_ontology(bad)
    with pytest.raises(AnnotatorError, match="unknown ontology"):
        load_ontology("nope")
