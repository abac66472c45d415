"""Collation of per-sample pillars and grids into one batch."""

import numpy as np
import pytest
import torch

from gsat.batching import BatchItem, cell_values, collate, collate_items
from gsat.bev import Grid, pillarize


def _sample(seed, grid, n=400):
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.uniform(-1.4, 1.4, (n, 2)), rng.uniform(-1, 1, (n, 1))], 1).astype(np.float32)
    sup = np.full(grid.shape, -1.0, np.float32)
    sup[seed % grid.nx, :3] = 0.5
    return pillarize(pts, grid, seed=seed), sup


def test_collate_concatenates_pillars_and_stacks_grids():
    grid = Grid.centered(3.0, 3.0, 0.15)
    (p0, g0), (p1, g1) = _sample(0, grid, 300), _sample(1, grid, 50)
    lab = [np.zeros(grid.shape, np.uint8), np.ones(grid.shape, np.uint8)]
    batch = collate([p0, p1], [g0, g1], lab)
    n0, n1 = len(p0.counts), len(p1.counts)
    assert batch.features.shape == (n0 + n1, 32, 7) and batch.features.dtype == torch.float32
    assert batch.coords.dtype == torch.int64 and batch.coords.shape == (n0 + n1, 3)
    assert (batch.coords[:n0, 0] == 0).all() and (batch.coords[n0:, 0] == 1).all()
    np.testing.assert_array_equal(batch.coords[n0:, 1:].numpy(), p1.coords)
    np.testing.assert_array_equal(batch.features[n0:].numpy(), p1.features)
    np.testing.assert_array_equal(batch.counts.numpy(), np.concatenate([p0.counts, p1.counts]))
    assert batch.supervision.shape == (2, grid.nx, grid.ny)
    np.testing.assert_array_equal(batch.supervision[1].numpy(), g1)
    np.testing.assert_array_equal(batch.occupancy[0].numpy(), p0.occupied)
    np.testing.assert_array_equal(batch.occupancy[1].numpy(), p1.occupied)
    assert batch.labels.shape == (2, grid.nx, grid.ny) and int(batch.labels[1].min()) == 1
    assert batch.batch_size == 2
    # Values at the pillar cells: every pillar cell is occupied.
    assert cell_values(batch.occupancy, batch.coords).all()
    np.testing.assert_array_equal(cell_values(batch.supervision, batch.coords[:n0]).numpy(), g0[tuple(p0.coords.T)])


def test_collate_items_and_to():
    grid = Grid.centered(3.0, 3.0, 0.15)
    items = [BatchItem(*_sample(i, grid)) for i in range(3)]
    batch = collate_items(items).to("cpu")
    assert batch.labels is None and batch.batch_size == 3
    assert int(batch.occupancy.sum()) == len(batch.counts)


def test_collate_rejects_mismatched_grids():
    p0, g0 = _sample(0, Grid.centered(3.0, 3.0, 0.15))
    p1, g1 = _sample(1, Grid.centered(3.0, 3.0, 0.3))
    with pytest.raises(ValueError, match="grid"):
        collate([p0, p1], [g0, g1])
    with pytest.raises(ValueError):
        collate([], [])


def test_compact_batches_give_the_same_network_output_as_padded_ones():
    from gsat.bev import Grid, pillar_points
    from gsat.config import ModelConfig
    from gsat.model import build_model

    grid = Grid.centered(4.8, 3.6, 0.15)
    rng = np.random.default_rng(3)
    scans = [np.c_[rng.uniform(-2.4, 2.4, (n, 2)), rng.uniform(-1.5, 0.5, n)].astype(np.float32) for n in (4000, 900)]
    compact = [pillar_points(s, grid, max_points=8, seed=1) for s in scans]
    sup = [np.full(grid.shape, -1.0, np.float32)] * 2
    a, b = collate(compact, sup), collate([c.padded() for c in compact], sup)
    assert a.features.shape == (sum(int(c.counts.sum()) for c in compact), 7) and b.features.dim() == 3
    torch.testing.assert_close(a.features, b.features[point_mask_of(b)])
    torch.manual_seed(0)
    net = build_model(ModelConfig(), grid.nx, grid.ny)
    for mode in (net.train, net.eval):
        mode()
        torch.manual_seed(1)
        qa = net.feature_map(a.features, a.coords, a.counts, 2)
        torch.manual_seed(1)
        qb = net.feature_map(b.features, b.coords, b.counts, 2)
        torch.testing.assert_close(qa, qb)
    with pytest.raises(ValueError, match="mix"):
        collate([compact[0], compact[1].padded()], sup)


def point_mask_of(batch):
    """Mask (P, M) of the real points of a padded batch."""
    from gsat.model.pillar_encoder import point_mask

    return point_mask(batch.counts, batch.features.shape[1])
