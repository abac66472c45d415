"""Metrics on hand-made grids."""

import numpy as np
import pytest

from gsat.metrics import BinaryAccumulator, auroc, precision_recall_f1


def test_prf_hand_computed():
    p, r, f = precision_recall_f1(tp=6, fp=2, fn=4)
    assert (p, r) == (0.75, 0.6) and f == pytest.approx(2 * 0.75 * 0.6 / 1.35)
    assert precision_recall_f1(0, 0, 0) == (0.0, 0.0, 0.0)


def test_auroc_known_values():
    assert auroc([0.1, 0.2, 0.8, 0.9], [False, False, True, True]) == 1.0
    assert auroc([0.9, 0.8, 0.2, 0.1], [False, False, True, True]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [False, True, False, True]) == 0.5
    assert auroc([0.1, 0.4, 0.35, 0.8], [False, False, True, True]) == 0.75
    assert np.isnan(auroc([1, 2], [True, True]))


def test_accumulator_excludes_unknown_cells():
    truth = np.array([[0, 1, 1], [2, 2, 1]], np.uint8)
    pred = np.array([[True, True, False], [True, False, True]])
    score = np.array([[9.0, 0.1, 0.6], [0.5, 0.9, 0.2]])
    acc = BinaryAccumulator()
    acc.add(pred, truth, score)
    acc.add(pred, truth, score, valid=np.zeros_like(pred))  # nothing valid: adds nothing
    res = acc.result()
    assert (res["tp"], res["fp"], res["fn"], res["tn"], res["cells"]) == (2, 1, 1, 1, 5)
    assert res["precision"] == pytest.approx(2 / 3) and res["recall"] == pytest.approx(2 / 3)
    # anomalous scores 0.5, 0.9 vs normal 0.1, 0.6, 0.2: 5 of 6 pairs ordered
    assert res["auroc"] == pytest.approx(5 / 6)
