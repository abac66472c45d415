"""Ontology: the DESIGN.md mapping and YAML overrides."""

import numpy as np
import pytest

from gsat.data.frame import DataError
from gsat.data.ontology import ANOMALOUS, NORMAL, UNKNOWN, Ontology, class_name, load_ontology


def test_default_mapping():
    onto = Ontology()
    ids = np.array([0, 1, 3, 4, 7, 10, 19, 23, 31, 33, 34, 99])
    expected = [UNKNOWN, NORMAL, NORMAL, ANOMALOUS, UNKNOWN, NORMAL, ANOMALOUS, NORMAL, NORMAL, NORMAL,
                ANOMALOUS, ANOMALOUS]
    assert onto.category(ids).tolist() == expected
    assert class_name(19) == "bush" and class_name(500) == "class-500"


def test_yaml_override(tmp_path):
    path = tmp_path / "onto.yaml"
    path.write_text("normal: [dirt, 19]\nignored: [void]\n")
    onto = load_ontology(path)
    assert onto.category(np.array([1, 3, 19, 0, 7])).tolist() == [NORMAL, ANOMALOUS, NORMAL, UNKNOWN, ANOMALOUS]


@pytest.mark.parametrize("text, message", [
    ("normal: [flowers]\n", "not a class id"),
    ("normal: 3\n", "must be a list"),
    ("colour: [1]\n", "unknown keys"),
    ("normal: [1]\nignored: [1]\n", "both normal and ignored"),
])
def test_bad_ontology_file(tmp_path, text, message):
    path = tmp_path / "o.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=message):
        load_ontology(path)
