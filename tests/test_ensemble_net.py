"""Grouped ensemble forward: each member's tau and distance as its own network gives them; the ensemble map."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gsat.bev import Grid
from gsat.config import ModelConfig
from gsat.ensemble_net import GroupedEnsembleNet, can_group
from gsat.export import fused_predictor, synthetic_scan
from gsat.model import build_model
from gsat.predict import SLOT_MAJOR_POINTS, EnsemblePredictor, GSATPredictor, average_maps

GRID = Grid.centered(6.0, 6.0, 0.15)


def _member(seed: int, **model) -> GSATPredictor:
    """A BN-folded predictor of an untrained network whose BN statistics are not the identity."""
    torch.manual_seed(seed)
    net = build_model(ModelConfig(**model), GRID.nx, GRID.ny)
    for m in net.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    center = 0.1 * torch.randn(net.latent_dim)
    cfg = ModelConfig(**model)
    return fused_predictor(GSATPredictor(net.eval(), center, 0.5 + seed, GRID, ground_radius=cfg.ground_radius,
                                         permeability=cfg.permeability, slope_radius=cfg.slope_radius))


@pytest.mark.parametrize("model", [{}, {"cell_skip": "none"}, {"cell_skip": "stats"},
                                   {"latent_activation": False}, {"ground_radius": 0.45, "permeability": True},
                                   {"permeability": True, "slope_radius": 0.45}])
def test_each_member_gets_its_own_networks_outputs(model):
    members = [_member(s, **model) for s in (0, 1, 2)]
    scan = synthetic_scan(seed=3, n_ground=20_000, max_range=5.0)
    pp = members[0].pillar_points(scan)
    grouped = GroupedEnsembleNet([m.net for m in members], [m.center for m in members])
    counts = torch.from_numpy(pp.counts.astype(np.int64))
    offsets = torch.from_numpy(pp.pillar_terms())
    points = torch.from_numpy(pp.points.T)
    cells = torch.from_numpy(pp.cell_index())
    with torch.inference_mode():
        tau, dist = grouped.cell_outputs(grouped.encode_pillar_points(points, offsets, counts), cells, offsets)
        assert tau.shape == dist.shape == (len(cells), 3)
        for k, m in enumerate(members):
            pillar = m.net.encode_pillar_points(points, offsets, counts)
            _, tau_k, dist_k = m.net.cell_outputs(pillar, cells, m.center, offsets)
            torch.testing.assert_close(tau[:, k], tau_k, rtol=0, atol=2e-6)
            torch.testing.assert_close(dist[:, k], dist_k, rtol=1e-5, atol=2e-6)
    assert float(tau.std(dim=1).max()) > 1e-3  # the members differ: nothing was shared by mistake


@pytest.mark.parametrize("n_ground", [8_000, 40_000])  # below and above SLOT_MAJOR_POINTS kept points
def test_ensemble_predictor_runs_grouped_and_equals_the_mean_of_its_members(n_ground):
    members = [_member(s) for s in (0, 1, 2)]
    ens = EnsemblePredictor(members)
    assert ens.grouped is not None
    scan = synthetic_scan(seed=4, n_ground=n_ground, max_range=5.5)
    pp = members[0].pillar_points(scan)
    assert (pp.points.shape[1] >= SLOT_MAJOR_POINTS) == (n_ground > 20_000)
    got = ens.predict(scan)
    ref = average_maps([m.predict(scan) for m in members])
    for layer in ("traversability", "anomaly", "elevation"):
        a, b = getattr(got, layer), getattr(ref, layer)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-6, equal_nan=True)
    np.testing.assert_array_equal(got.observed, ref.observed)
    clear = np.abs(ref.anomaly - 1.0) > 1e-4  # off the d / r = 1 boundary the votes agree exactly
    np.testing.assert_array_equal(got.normal[clear], ref.normal[clear])
    empty = ens.predict(np.zeros((0, 3), np.float32))
    assert np.isnan(empty.traversability).all() and not empty.observed.any()


def test_members_that_differ_are_not_grouped():
    a, b = _member(0), _member(1, cell_skip="none")
    assert not can_group([a.net, b.net]) and can_group([a.net, _member(2).net])
    assert EnsemblePredictor([a, b]).grouped is None  # still an ensemble, member by member
    with pytest.raises(ValueError, match="one architecture"):
        GroupedEnsembleNet([a.net, b.net], [a.center, b.center])
    torch.manual_seed(0)
    unfused = GSATPredictor(build_model(ModelConfig(), GRID.nx, GRID.ny).eval(), torch.zeros(8), 1.0, GRID)
    assert EnsemblePredictor([unfused, _member(1)]).grouped is None
