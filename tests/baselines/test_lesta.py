"""LeSTA: features, path/step labels, risk weights, self-training stopping rule, log-odds fusion, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsat.baselines.elevation import elevation_grid, yaw_pose
from gsat.baselines.lesta import (
    NEGATIVE,
    POSITIVE,
    UNKNOWN,
    LestaDataset,
    LestaParams,
    LogOddsMap,
    lesta_features,
    lesta_labels,
    lesta_model,
    lesta_predict,
    load_lesta,
    log_odds_update,
    pseudo_labels,
    risk_weights,
    samples_from_cache,
    save_lesta,
    self_training,
    train_lesta,
)
from gsat.bev import Grid
from gsat.data.frame import DataError, Sample
from gsat.data.samples import sample_path, save_sample, write_index


def _logit(p):
    return math.log(p / (1 - p))


def test_features_of_plane_and_ramp():
    res, grad = 0.1, 0.25
    flat = lesta_features(np.full((8, 8), -1.0, np.float32), res)
    np.testing.assert_allclose(flat, 0.0, atol=1e-6)
    ix = np.arange(10)[:, None] * np.ones((1, 9))
    ramp = lesta_features((grad * res * ix).astype(np.float32), res)
    inner = ramp[2:-2, 2:-2]  # complete 5 x 5 disks
    np.testing.assert_allclose(inner[..., 0], 4 * res * grad, rtol=1e-5)  # step over +-2 cells
    np.testing.assert_allclose(inner[..., 1], np.degrees(np.arctan(grad)), rtol=1e-5)  # slope [deg]
    np.testing.assert_allclose(inner[..., 2:], 0.0, atol=1e-6)  # a plane: no roughness, no curvature


def test_features_need_four_cells_off_a_line():
    elev = np.full((7, 7), np.nan, np.float32)
    elev[3, 2:5] = [0.0, 0.1, 0.3]  # three cells on a line: no normal
    elev[0, 0] = elev[0, 1] = 0.0  # two cells only
    feats = lesta_features(elev, 0.1)
    assert np.isnan(feats).all()
    elev[4, 3] = 0.2  # a fourth cell off the line
    assert np.isfinite(lesta_features(elev, 0.1)[3, 3]).all()


def test_labels_from_path_with_step_negatives():
    grid = Grid(0.0, 0.0, 0.1, 10, 10)
    feats = np.zeros((10, 10, 4), np.float32)
    feats[..., 0] = 0.05  # step [m]
    feats[5, 5, 0] = 0.3  # a high step on the path
    feats[1, 9, 0] = 0.3  # a high step off the path
    feats[2, 4] = np.nan  # unmeasured cell on the path
    traj = np.stack([np.linspace(0.0, 1.0, 6), np.full(6, 0.52), np.zeros(6), np.zeros(6)], axis=1)
    labels = lesta_labels(feats, traj, grid)
    band = np.zeros((10, 10), bool)
    band[:, 2:8] = True  # cell centres y = 0.25 ... 0.75 lie within 0.3 m of y = 0.52
    expected = np.where(band, POSITIVE, UNKNOWN)
    expected[5, 5] = expected[1, 9] = NEGATIVE
    expected[2, 4] = UNKNOWN
    np.testing.assert_array_equal(labels, expected)
    assert (lesta_labels(feats, np.zeros((0, 4)), grid) != POSITIVE).all()  # no path, no positives


def test_risk_weights_by_hand():
    ln3 = math.log(3.0)
    feats = np.array([[0, 0, 0, 0], [ln3, 0, 0, 0], [-ln3, 0, 0, 0], [5, 5, 5, 5], [1, 1, 1, 1]], dtype=np.float64)
    labels = np.array([POSITIVE, POSITIVE, POSITIVE, NEGATIVE, UNKNOWN])
    w = risk_weights(feats, labels, np.zeros(4), np.ones(4))
    # r = 2.0, 2.25, 1.75; CDF rank c = 2/3, 1, 1/3; r * c = 4/3, 2.25, 7/12
    rc = np.array([4 / 3, 2.25, 7 / 12])
    expected = 1.0 + (rc - rc.min()) / (rc.max() - rc.min()) * rc.max()
    np.testing.assert_allclose(w[:3], expected, rtol=1e-6)
    np.testing.assert_allclose(w[:3], [2.0125, 3.25, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(w[3:], 1.0)  # negatives and unknowns weigh 1
    np.testing.assert_array_equal(risk_weights(feats[:1], labels[:1], np.zeros(4), np.ones(4)), 1.0)


def test_pseudo_label_thresholds():
    confident, labels = pseudo_labels(np.array([0.95, 0.949, 0.5, 0.051, 0.05, 0.0]), 0.95)
    np.testing.assert_array_equal(confident, [True, False, False, False, True, True])
    np.testing.assert_array_equal(labels[confident], [1, 0, 0])


def _cluster_dataset(rng, n=200):
    pos = rng.normal([0.02, 2.0, 0.005, 0.01], [0.01, 1.0, 0.002, 0.005], (n, 4))
    neg = rng.normal([0.5, 30.0, 0.1, 0.2], [0.1, 5.0, 0.02, 0.05], (n, 4))
    unk = np.concatenate([pos + rng.normal(0, 1e-3, pos.shape), neg + rng.normal(0, 1e-3, neg.shape)])
    feats = np.concatenate([pos, neg, unk]).astype(np.float32)
    labels = np.concatenate([np.full(n, POSITIVE), np.full(n, NEGATIVE), np.full(len(unk), UNKNOWN)])
    return LestaDataset(feats, labels.astype(np.int8), 1)


def test_self_training_stops_by_its_rule():
    labels = np.array([POSITIVE, NEGATIVE] + [UNKNOWN] * 10, dtype=np.int8)
    # round 0: 5 of 10 unknowns confident (3 positives, 2 negatives); round 1: 0 of 5 -> stop
    probs = [np.array([0.99, 0.97, 0.95, 0.01, 0.05, 0.5, 0.6, 0.4, 0.94, 0.06]), np.full(5, 0.5)]
    fitted = []

    def fit(rnd, lab):
        fitted.append((rnd, int((lab != UNKNOWN).sum())))

    def predict(cells):
        return probs[len(fitted) - 1][: len(cells)]

    out, rounds, reason = self_training(labels, fit, predict, LestaParams())
    assert reason == "few_confident" and fitted == [(0, 2), (1, 7)]
    assert [r["ratio"] for r in rounds] == [0.5, 0.0]
    np.testing.assert_array_equal(out[2:7], [1, 1, 1, 0, 0])
    assert (out[7:] == UNKNOWN).all() and (labels[2:] == UNKNOWN).all()  # input untouched
    # exactly 10 % confident is not "fewer than 10 %": the loop goes on, up to max_rounds
    ten = [np.r_[0.99, np.full(9, 0.5)], np.r_[0.01, np.full(8, 0.5)], np.full(8, 0.5)]
    fitted.clear()
    probs[:] = ten
    _, rounds, reason = self_training(labels, fit, predict, LestaParams(max_rounds=2))
    assert reason == "max_rounds" and len(rounds) == 2
    # nothing left to label
    _, rounds, reason = self_training(np.ones(4, np.int8), fit, predict, LestaParams())
    assert reason == "no_unknowns" and len(rounds) == 1


def test_self_training_end_to_end_follows_the_rule():
    data = _cluster_dataset(np.random.default_rng(1), n=100)
    params = LestaParams(max_rounds=2, batch_size=32, lr=1e-2)
    _, hist = train_lesta([], Grid(0, 0, 1, 1, 1), params, seed=0, dataset=data)
    ratios = [r["ratio"] for r in hist["rounds"]]
    assert len(hist["epochs"]) == 4 * len(ratios)  # rounds of 4 epochs
    assert all(r >= 0.1 for r in ratios[:-1])
    if hist["stop_reason"] == "few_confident":
        assert ratios[-1] < 0.1
    else:
        assert hist["stop_reason"] == "max_rounds" and len(ratios) == 2 and ratios[-1] >= 0.1
    lrs = [e["lr"] for e in hist["epochs"]]
    np.testing.assert_allclose(lrs[1] / lrs[0], 0.98)  # ExponentialLR per epoch
    assert hist["final_labelled"] == 200 + sum(r["confident"] for r in hist["rounds"])


def test_log_odds_fusion_clamps():
    p = LestaParams()
    logodds = log_odds_update(np.zeros(3), np.array([0.9, 0.1, np.nan]), p)
    np.testing.assert_allclose(logodds, [0.7 * _logit(0.8), -0.7 * _logit(0.8), 0.0])
    for _ in range(10):
        logodds = log_odds_update(logodds, np.array([0.99, 0.01, 0.5]), p)
    np.testing.assert_allclose(logodds, [_logit(0.95), _logit(0.05), 0.0])


def test_log_odds_map_in_world_frame():
    world = Grid(-2.0, -2.0, 1.0, 4, 4)
    fused = LogOddsMap(world)
    local = Grid(0.0, 0.0, 1.0, 1, 1)  # one cell, centre (0.5, 0.5) in the sensor frame
    fused.add(np.array([[0.9]]), local, yaw_pose(1.0, 0.0, 0.0, np.pi / 2))  # -> world (0.5, 0.5)
    prob = fused.probability
    assert np.isclose(prob[2, 2], 1 / (1 + math.exp(-0.7 * _logit(0.8))))
    assert np.isfinite(prob).sum() == 1


def _scan(seed: int) -> Sample:
    rng = np.random.default_rng(seed)
    n = 8000
    x, y = rng.uniform(-3, 3, n), rng.uniform(-3, 3, n)
    z = -1.0 + 0.01 * rng.standard_normal(n)
    box = (np.abs(x - 1.5) < 0.5) & (np.abs(y - 1.5) < 0.5)
    z[box] += 0.4 + 0.4 * rng.random(box.sum())
    pts = np.stack([x, y, z, np.zeros(n)], axis=1).astype(np.float32)
    traj = np.stack([np.linspace(-2.5, 2.5, 20), np.full(20, -1.0), np.zeros(20), np.zeros(20)], 1)
    return Sample(points=pts, traj=traj.astype(np.float32), tau=np.ones(20, np.float32))


def test_train_from_cache_predict_and_checkpoint_round_trip(tmp_path):
    grid = Grid.centered(6.0, 6.0, 0.15)
    samples = [_scan(0), _scan(1)]
    cache = tmp_path / "cache"
    for k, sample in enumerate(samples):  # the layout `gsat prepare` writes and `gsat train` reads
        save_sample(sample_path(cache, "00", k), sample, np.zeros(grid.shape, np.float32), None)
    write_index(cache, "00", {"version": 1, "samples": [0, 1]})
    params = LestaParams(max_rounds=1, epochs_per_round=2)
    state, hist = train_lesta(samples_from_cache(cache, ["00"]), grid, params, seed=3)
    assert hist["scans"] == 2 and hist["initial_positives"] > 0 and hist["initial_negatives"] > 0
    prob = lesta_predict(lesta_model(state, params), samples[0].points, grid, params)
    assert prob.shape == grid.shape and prob.dtype == np.float32
    assert np.nanmin(prob) >= 0.0 and np.nanmax(prob) <= 1.0
    elev = elevation_grid(samples[0].points, grid)
    assert np.nanmean(prob[elev > -0.7]) < np.nanmean(prob[elev < -0.9])  # the box is less traversable
    path = save_lesta(tmp_path / "lesta.pt", state, params, hist)
    assert path.is_file() and not list(tmp_path.glob(".*.tmp"))  # atomic: no temporary file left
    model, loaded_params, rest = load_lesta(path)
    assert loaded_params == params and rest["history"]["scans"] == 2
    np.testing.assert_array_equal(lesta_predict(model, samples[0].points, grid, loaded_params), prob)
    torch.save({"not": "lesta"}, tmp_path / "other.pt")
    with pytest.raises(DataError, match="not a LeSTA checkpoint"):
        load_lesta(tmp_path / "other.pt")
    (tmp_path / "corrupt.pt").write_bytes(b"garbage")
    with pytest.raises(DataError, match="corrupt.pt: not a readable LeSTA checkpoint"):
        load_lesta(tmp_path / "corrupt.pt")


def test_train_needs_positives():
    data = LestaDataset(np.zeros((5, 4), np.float32), np.full(5, UNKNOWN, np.int8), 1)
    with pytest.raises(ValueError, match="no positive labels"):
        train_lesta([], Grid(0, 0, 1, 1, 1), dataset=data)
