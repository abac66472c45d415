"""Classification metrics of BEV predictions: precision/recall/F1 of the normal class and AUROC."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import rankdata

from gsat.data.ontology import ANOMALOUS, NORMAL, UNKNOWN


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of `score` (higher = more positive) for boolean labels; NaN if one class."""
    score = np.asarray(score, np.float64).ravel()
    positive = np.asarray(positive, bool).ravel()
    n_pos = int(positive.sum())
    n_neg = positive.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(score)  # average ranks for ties (Mann-Whitney U)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def precision_recall_f1(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    """Precision, recall and F1 from counts (0 where undefined)."""
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return precision, recall, f1


@dataclass
class BinaryAccumulator:
    """Accumulates cells over scans; the positive class is `normal` (traversable), unknown cells excluded."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0
    scores: list = field(default_factory=list)  # anomaly scores of evaluated cells
    anomalous: list = field(default_factory=list)  # truth: cell is anomalous

    def add(self, pred_normal: np.ndarray, truth: np.ndarray, anomaly_score: np.ndarray | None = None,
            valid: np.ndarray | None = None) -> None:
        """Add one scan: predicted-normal mask, truth labels (0 unknown / 1 normal / 2 anomalous), score."""
        known = truth != UNKNOWN
        if valid is not None:
            known &= valid
        pred = np.asarray(pred_normal, bool)[known]
        is_normal = truth[known] == NORMAL
        self.tp += int((pred & is_normal).sum())
        self.fp += int((pred & ~is_normal).sum())
        self.fn += int((~pred & is_normal).sum())
        self.tn += int((~pred & ~is_normal).sum())
        if anomaly_score is not None:
            self.scores.append(np.asarray(anomaly_score, np.float32)[known])
            self.anomalous.append(truth[known] == ANOMALOUS)

    def result(self) -> dict:
        """Flat metrics: precision, recall, f1, auroc, cells, and the confusion counts."""
        precision, recall, f1 = precision_recall_f1(self.tp, self.fp, self.fn)
        out = {"precision": precision, "recall": recall, "f1": f1, "auroc": float("nan"),
               "cells": self.tp + self.fp + self.fn + self.tn, "tp": self.tp, "fp": self.fp, "fn": self.fn,
               "tn": self.tn}
        if self.scores:
            out["auroc"] = auroc(np.concatenate(self.scores), np.concatenate(self.anomalous))
        return out
