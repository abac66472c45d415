"""Speed benchmark: the fast read/level/crop steps equal the reference ones; the bench JSON has its keys."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gsat.bench import (
    _map_sequence,
    bench,
    flat_summary,
    level_and_crop,
    synthetic_bin,
)
from gsat.bev import Grid, crop_points
from gsat.data.frame import finite_returns
from gsat.supervision import level_points


def _pose() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [0.12, -0.2, 0.9]).as_matrix()
    pose[:3, 3] = [3.0, -1.0, 0.5]
    return pose


def _raw(n: int = 4000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    raw = np.c_[rng.uniform(-8, 8, (n, 3)), rng.uniform(0, 1, n)].astype(np.float32)
    raw[::7, :3] = 0.0  # no-returns
    raw[3, 1], raw[5, 2], raw[9, 0] = np.nan, np.inf, -np.inf
    raw[11, :3] = [0.0, -0.0, 1e-30]  # a real (tiny) return
    return raw


def test_fast_filter_level_and_crop_equal_the_reference_steps():
    raw, pose = _raw(), _pose()
    reference = np.isfinite(raw[:, :3]).all(1) & ~(raw[:, :3] == 0).all(1)
    np.testing.assert_array_equal(finite_returns(raw), reference)
    kept = raw[finite_returns(raw)]
    from gsat.supervision import levelling_rotation

    expected = kept[:, :3].astype(np.float64) @ levelling_rotation(pose).T
    np.testing.assert_allclose(level_points(kept, pose)[:, :3], expected, atol=1e-4, rtol=0)
    grid = Grid.centered(8.0, 6.0, 0.15)
    ref = level_points(kept, pose)
    ref = ref[crop_points(ref, grid, -2.0, 2.0)]
    got = level_and_crop(raw, pose, grid, (-2.0, 2.0))
    assert len(got) == len(ref) > 100
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)


def test_bench_returns_the_json_keys_on_a_tiny_synthetic_scan(tmp_path):
    scan = synthetic_bin(tmp_path, seed=0, n_ground=6000, max_range=5.0, height=1.0)
    result = bench(scans=[scan], grids=(3.0,), backends=("torch", "onnx"), repeats=2, warmup=1, sim_frames=0,
                   workdir=tmp_path / "work")
    json.dumps(result)  # serialisable
    assert result["benchmark"] == "map" and result["threads"] == 1
    assert [(r["grid"], r["backend"]) for r in result["results"]] == [("20x20", "torch"), ("20x20", "onnx")]
    for r in result["results"]:
        for key in ("median_ms", "min_ms", "max_ms", "cpu_median_ms", "points", "points_in_grid", "pillars",
                    "read_level_median_ms", "pillarize_median_ms", "network_median_ms", "layers_median_ms"):
            assert key in r, key
        assert 0 < r["min_ms"] <= r["median_ms"] <= r["max_ms"]
        assert r["points"] > r["points_in_grid"] > 0 and r["pillars"] > 0 and r["kind"] == "synthetic"
    flat = flat_summary(result)
    assert all(not isinstance(v, (dict, list)) for v in flat.values())
    assert flat["synthetic_0.20x20.onnx.pillars"] == result["results"][1]["pillars"]
    with pytest.raises(ValueError, match="backends"):
        bench(scans=[scan], backends=("tensorrt",))


def test_streamed_mapping_run_reports_memory_and_writes_its_files(tmp_path):
    run = _map_sequence(3, str(tmp_path), 3.0, 1)
    assert run["frames"] == 3 and run["tracemalloc_peak_mib"] > 0 and run["rss_peak_mib"] > 0
    assert {p.name for p in tmp_path.iterdir()} == {"maps.bag", "world.npz", "world.png", "world.yaml"}
