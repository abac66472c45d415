"""Dataset over cached samples: seeded augmentation per (seed, epoch, index), cached grids, sampler, cache helper."""

import numpy as np
import pytest
from torch.utils.data import DistributedSampler

from gsat.bev import Grid
from gsat.config import Config
from gsat.data.dataset import (
    EpochSampler,
    SampleDataset,
    cell_class_pairs,
    ensure_cache,
    is_cache,
    model_grid,
    sample_params,
    set_blas_threads,
    synthetic_drive,
)
from gsat.data.frame import DataError
from gsat.data.kitti import KittiSequence
from gsat.data.samples import load_sample_arrays


def _cfg(length=6.0):
    cfg = Config()
    cfg.grid.length_x = cfg.grid.length_y = length
    return cfg


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    synthetic_drive(root / "data", "00", frames=6, points=2000, extent=5.0, seed=0)
    return ensure_cache(root / "data", ["00"], root / "cache", _cfg(), progress=False)


def test_synthetic_drive_is_a_levelled_straight_drive(tmp_path):
    seq = KittiSequence(synthetic_drive(tmp_path, "07", frames=3, points=500, heading=0.7))
    assert len(seq) == 3 and seq[0].labels is not None
    np.testing.assert_allclose(np.diff(seq.poses[:, :2, 3], axis=0), [[0.3 * np.cos(0.7), 0.3 * np.sin(0.7)]] * 2,
                               atol=1e-9)
    frame = seq[1]
    ground = frame.semantic != 9
    np.testing.assert_allclose(frame.points[ground, 2], -1.0, atol=1e-5)  # ground 1 m below the sensor


def test_ensure_cache_prepares_once_and_accepts_a_cache(cache, tmp_path):
    assert is_cache(cache, ["00"]) and not is_cache(cache, ["00", "01"])
    assert ensure_cache(cache, ["00"], tmp_path / "unused", _cfg()) == cache
    assert not (tmp_path / "unused").exists()
    with pytest.raises(DataError, match="missing-dir"):
        ensure_cache(tmp_path / "missing-dir", ["00"], tmp_path / "c", _cfg())


def test_training_items_depend_on_seed_epoch_index_only(cache):
    cfg = _cfg()
    ds = SampleDataset(cache, ["00"], sample_params(cfg, model_grid(cfg), train=True, labels=False))
    a, b, c = ds[(3, 2)], ds[(3, 2)], ds[(4, 2)]
    np.testing.assert_array_equal(a.pillars.features, b.pillars.features)
    np.testing.assert_array_equal(a.supervision, b.supervision)
    assert a.labels is None
    assert not np.array_equal(a.supervision, c.supervision) or a.pillars.features.shape != c.pillars.features.shape
    # a fresh dataset object (another worker, a resumed run) gives the very same item
    again = SampleDataset(cache, ["00"], sample_params(cfg, model_grid(cfg), train=True, labels=False))[(3, 2)]
    np.testing.assert_array_equal(again.pillars.coords, a.pillars.coords)


def test_ground_check_runs_once_per_scan_and_matches_a_fresh_dataset(cache, monkeypatch):
    import gsat.data.dataset as dataset_module

    cfg = _cfg()
    params = sample_params(cfg, model_grid(cfg), train=True, labels=False)
    calls = []
    real = dataset_module.ground_check
    monkeypatch.setattr(dataset_module, "ground_check", lambda *a: calls.append(1) or real(*a))
    ds = SampleDataset(cache, ["00"], params)
    first = [ds[(epoch, 1)] for epoch in range(3)]
    assert len(calls) == 1 and set(ds.grounds) == {1}  # RANSAC once for the scan, not once per epoch
    fresh = SampleDataset(cache, ["00"], params)[(2, 1)]  # another worker or a resumed run: no cache yet
    np.testing.assert_array_equal(fresh.pillars.points, first[2].pillars.points)
    np.testing.assert_array_equal(fresh.supervision, first[2].supervision)
    plain = SampleDataset(cache, ["00"], sample_params(cfg, model_grid(cfg), train=False, labels=False))
    plain[(0, 1)]
    assert plain.grounds == {} and len(calls) == 2  # no augmentation: no ground check


def test_plain_items_reuse_cached_grids_and_recompute_on_another_grid(cache):
    cfg = _cfg()
    grid = model_grid(cfg)
    ds = SampleDataset(cache, ["00"], sample_params(cfg, grid, train=False, labels=True))
    item = ds[1]
    arr = load_sample_arrays(ds.files[1])
    np.testing.assert_array_equal(item.supervision, arr["supervision"])
    np.testing.assert_array_equal(item.labels, arr["bev_labels"])
    assert ds[1].pillars.features.tobytes() == item.pillars.features.tobytes()  # same pillars every pass
    small = Grid.centered(3.0, 3.0, 0.15)  # not the cache's grid: G and labels rasterised again
    sub = SampleDataset(cache, ["00"], sample_params(cfg, small, train=False, labels=True))[1]
    _, sx, sy = grid.crop(3.0, 3.0)
    np.testing.assert_array_equal(sub.supervision, arr["supervision"][sx, sy])
    np.testing.assert_array_equal(sub.labels, arr["bev_labels"][sx, sy])


def test_no_augmentation_config_gives_plain_samples(cache):
    cfg = _cfg()
    cfg.augment.flip = cfg.augment.yaw = cfg.augment.pitch = False
    assert sample_params(cfg, model_grid(cfg), train=True).augment is None


def test_epoch_sampler_yields_epoch_index_pairs_and_forwards_set_epoch():
    inner = DistributedSampler(range(10), num_replicas=2, rank=1, shuffle=True, seed=5)
    s = EpochSampler(inner)
    s.set_epoch(3)
    pairs = list(s)
    assert inner.epoch == 3 and len(pairs) == len(s) == 5
    assert {e for e, _ in pairs} == {3} and len({i for _, i in pairs}) == 5


def test_cell_class_pairs_are_unique_cells_and_classes():
    grid = Grid.centered(3.0, 3.0, 1.0)
    pts = np.array([[0.2, 0.2, 0], [0.3, 0.1, 0], [0.4, 0.4, 0], [-1.2, 0.0, 0], [9.0, 0.0, 0]], np.float32)
    sem = np.array([1, 1, 4, 3, 3], np.uint16)
    pairs = cell_class_pairs(pts, sem, grid, np.ones(5, bool))
    centre = 1 * grid.ny + 1
    assert pairs.tolist() == [[0 * grid.ny + 1, 3], [centre, 1], [centre, 4]]  # the point at x = 9 m is outside


def test_blas_threads_can_be_limited_and_restored():
    before = set_blas_threads(1)
    if before is None:
        pytest.skip("no OpenBLAS loaded in this process")
    assert set_blas_threads(before) == 1


def test_synthetic_obstacles_enter_training_items_only(cache):
    from gsat.synthetic_obstacles import SYNTHETIC_OBSTACLE

    cfg = _cfg()
    cfg.augment.flip = cfg.augment.yaw = cfg.augment.pitch = False  # obstacles alone still make training items
    cfg.augment.obstacles = 3
    grid = model_grid(cfg)
    train = SampleDataset(cache, ["00"], sample_params(cfg, grid, train=True, labels=False))
    plain = SampleDataset(cache, ["00"], sample_params(cfg, grid, train=False, labels=False))
    assert train.params.augment is None and train.params.obstacles.count == 3 and plain.params.obstacles is None
    item, ref = train[(0, 2)], plain[2]
    obstacle = item.supervision == SYNTHETIC_OBSTACLE
    assert obstacle.any() and not (ref.supervision == SYNTHETIC_OBSTACLE).any()
    np.testing.assert_array_equal(item.supervision[~obstacle], ref.supervision[~obstacle])  # positives untouched
    assert (ref.supervision[obstacle] == -1).all()
    # the obstacles' cells hold points above the flat ground (1 m below the sensor); the plain item's do not
    def top(pp):  # (nx, ny) highest z [m] per cell, NaN where empty
        out = np.full(grid.shape, np.nan)
        out[pp.coords[:, 0], pp.coords[:, 1]] = pp.z_max
        return out

    assert np.nanmax(top(item.pillars)[obstacle]) > -1.0 + 0.15
    assert np.nanmean(top(item.pillars)[obstacle]) > np.nanmean(top(ref.pillars)[obstacle]) + 0.05
    np.testing.assert_array_equal(train[(0, 2)].supervision, item.supervision)  # seeded by (seed, epoch, index)
    assert not np.array_equal(train[(1, 2)].supervision, item.supervision)
