"""CLI for the baselines: DEM-Trav on the golden GridMap bag; methods scored on the same cells."""

import json

import numpy as np
import pytest

from gsat.cli import main
from gsat.data.dataset import synthetic_drive
from gsat.fixtures import fixture

LAYERS = ("traversability_slope", "traversability_step", "traversability_roughness", "traversability")


def test_dem_trav_cli_matches_golden_layers(tmp_path):
    bag = fixture("dem_trav/elevation_map.bag")
    if bag is None:
        pytest.skip("../shared/fixtures/dem_trav is absent (a user's fresh clone has no fixtures)")
    from gsat.baselines.dem_trav import read_dem_trav_npz, read_grid_map_bag

    out = tmp_path / "trav.npz"
    assert main(["baseline", "dem-trav", "--grid-map-bag", str(bag), "--layer", "elevation", "--out", str(out)]) == 0
    layers, grid, _ = read_dem_trav_npz(out)
    _, ref_grid, meta = read_grid_map_bag(bag, "elevation")
    assert grid == ref_grid
    for name in LAYERS:
        ref = meta["arrays"][name]
        got = layers[name]
        assert np.array_equal(np.isnan(got), np.isnan(ref)), name
        assert np.nanmax(np.abs(got - ref)) <= 1e-5, name


def test_baselines_scored_on_the_same_cells_as_each_other(tmp_path):
    data = tmp_path / "data"
    synthetic_drive(data, "00", frames=8, points=2500, seed=3)
    results = {}
    for preset in ("wheeled", "legged"):
        js = tmp_path / f"{preset}.json"
        assert main(["evaluate", "--method", "dem-trav", "--preset", preset, "--data", str(data), "--seqs", "00",
                     "--cache", str(tmp_path / "cache"), "--json", str(js)]) == 0
        results[preset] = json.loads(js.read_text())
    cells = {r["cells"] for r in results.values()}
    assert len(cells) == 1 and cells.pop() > 100
    assert all(0.0 <= r["f1"] <= 1.0 for r in results.values())
