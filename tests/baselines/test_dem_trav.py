"""DEM-Trav: golden layers of ETH's fixture, known answers (plane, ramp, step), NaN handling, grid_map layout."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gsat.baselines.dem_trav import (
    LAYERS,
    ROUGHNESS,
    SLOPE,
    STEP,
    TRAVERSABILITY,
    DemTravParams,
    array_to_grid_map,
    dem_trav_from_bag,
    dem_trav_layers,
    dem_trav_predict,
    dem_trav_preset,
    grid_map_to_array,
    params_with_overrides,
    read_dem_trav_npz,
    read_grid_map_bag,
    step_layer,
    surface_normals,
)
from gsat.baselines.windows import disk_offsets, sym3_smallest_eig, window_moments
from gsat.bev import Grid
from gsat.config import ConfigError
from gsat.fixtures import fixture

RES = 0.15  # [m] the BEV grid's cells


@pytest.fixture
def golden_bag():
    """The ETH elevation_map.bag; skips when ../shared/fixtures is absent."""
    bag = fixture("dem_trav/elevation_map.bag")
    if bag is None:
        pytest.skip("../shared/fixtures/dem_trav is absent (a user's fresh clone has no fixtures)")
    return bag


def test_golden_layers_match_reference(golden_bag, tmp_path):
    out = tmp_path / "dem.npz"
    layers = dem_trav_from_bag(golden_bag, "elevation", out=out)
    _, grid, meta = read_grid_map_bag(golden_bag, "elevation")
    assert grid.shape == (100, 133) and grid.resolution == pytest.approx(0.03)
    for name in LAYERS:
        ref = meta["arrays"][name]
        np.testing.assert_array_equal(np.isnan(layers[name]), np.isnan(ref), err_msg=name)
        known = ~np.isnan(ref)
        assert np.abs(layers[name][known] - ref[known]).max() <= 1e-5, name
    saved, saved_grid, saved_meta = read_dem_trav_npz(out)
    assert saved_grid == grid and saved_meta["input_layer"] == "elevation"
    np.testing.assert_array_equal(saved[TRAVERSABILITY], layers[TRAVERSABILITY])
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write left nothing behind


def test_golden_needs_the_legacy_normal_rule(golden_bag):
    elevation, grid, meta = read_grid_map_bag(golden_bag, "elevation")
    modern = dem_trav_layers(
        elevation, grid.resolution, dataclasses.replace(dem_trav_preset("eth"), legacy_normals=False)
    )
    diff = np.abs(modern[SLOPE] - meta["arrays"][SLOPE])
    assert 0 < (diff > 1e-5).sum() < 10  # exactly planar tilted windows: the old grid_map fell back to (0, 0, 1)


def test_disk_windows_are_inclusive_like_circle_iterator():
    assert len(disk_offsets(0.05, 0.03)) == 9  # 3 x 3: diagonal 0.042 <= 0.05 < 0.06
    assert len(disk_offsets(0.04, 0.03)) == 5  # centre and 4 neighbours
    assert len(disk_offsets(0.05, 0.15)) == 1  # a 0.05 m radius at 0.15 m cells holds only the centre
    assert len(disk_offsets(0.30, 0.15)) == 13  # centres exactly on the circle count
    assert len(disk_offsets(0.2 * np.sqrt(2), 0.1)) == 25


@pytest.mark.parametrize("legacy", [False, True])
def test_flat_plane_is_fully_traversable(legacy):
    elevation = np.full((12, 10), 0.3, dtype=np.float32)
    params = dataclasses.replace(dem_trav_preset("wheeled"), legacy_normals=legacy)
    layers = dem_trav_layers(elevation, RES, params, with_normals=True)
    for name in LAYERS:
        np.testing.assert_array_equal(layers[name], 1.0, err_msg=name)
    np.testing.assert_array_equal(layers["surface_normal_z"], 1.0)


@pytest.mark.parametrize("axis", [0, 1])
def test_ramp_slope_is_atan_of_gradient(axis):
    grad = 0.3
    ix, iy = np.meshgrid(np.arange(14), np.arange(12), indexing="ij")
    coord = (ix if axis == 0 else iy) * RES  # [m] along the ramp
    elevation = (grad * coord).astype(np.float32)
    params = dem_trav_preset("wheeled")
    normals = surface_normals(elevation, RES, params.normal_radius)
    inner = (slice(1, -1), slice(1, -1))
    expected = np.zeros(3)
    expected[axis] = -grad
    expected[2] = 1.0
    expected /= np.linalg.norm(expected)  # uphill towards +x (or +y): the normal leans towards -x (-y)
    np.testing.assert_allclose(normals[inner], np.broadcast_to(expected, normals[inner].shape), atol=1e-5)
    slope = np.arctan(grad)
    layers = dem_trav_layers(elevation, RES, params)
    np.testing.assert_allclose(layers[SLOPE][inner], 1.0 - slope / params.slope_critical, atol=1e-5)
    np.testing.assert_allclose(layers[ROUGHNESS][inner], 1.0, atol=1e-5)  # a plane has no roughness


def test_single_step_height_near_the_edge():
    height = 0.3  # [m]
    elevation = np.zeros((20, 8), dtype=np.float32)
    elevation[10:] = height  # edge between ix = 9 and ix = 10
    params = DemTravParams(step_critical=0.12, step_first_radius=0.2, step_second_radius=0.2, step_critical_cells=4)
    step = step_layer(elevation, RES, 0.12, 0.2, 0.2, 4)[:, 1:-1]  # away from the map's side borders
    np.testing.assert_allclose(step[[9, 10]], height, rtol=1e-6)  # both sides of the edge
    np.testing.assert_allclose(step[[8, 11]], height / 4, rtol=1e-6)  # one critical cell in reach, 4 needed
    np.testing.assert_array_equal(step[:7], 0.0)
    np.testing.assert_array_equal(step[13:], 0.0)
    t_step = dem_trav_layers(elevation, RES, params)[STEP][:, 1:-1]
    np.testing.assert_array_equal(t_step[[9, 10]], 0.0)
    np.testing.assert_allclose(t_step[[8, 11]], 1.0 - (height / 4) / 0.12, atol=1e-6)
    np.testing.assert_array_equal(t_step[:7], 1.0)


def test_nan_cells_are_skipped_and_stay_unknown():
    rng = np.random.default_rng(0)
    ix, iy = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
    full = (0.1 * ix * RES + 0.02 * rng.standard_normal((16, 16))).astype(np.float32)
    holes = full.copy()
    holes[5, 5] = holes[9, 3] = holes[0, :] = np.nan
    params = dem_trav_preset("husky")
    layers = dem_trav_layers(holes, RES, params)
    for name in (SLOPE, ROUGHNESS, TRAVERSABILITY):
        np.testing.assert_array_equal(np.isnan(layers[name]), np.isnan(holes), err_msg=name)
    assert np.isfinite(layers[STEP][5, 5])  # ETH's second step pass also covers unknown cells next to known ones
    for name in LAYERS:
        assert np.nanmin(layers[name]) >= 0.0 and np.nanmax(layers[name]) <= 1.0
    # windows that hold no hole give the same values as on the full map
    ref = dem_trav_layers(full, RES, params)
    far = np.zeros((16, 16), bool)
    far[3:14, 8:14] = True
    np.testing.assert_allclose(layers[TRAVERSABILITY][far], ref[TRAVERSABILITY][far], atol=1e-6)
    # an isolated cell: normal (0, 0, 1), roughness undefined (N - 1 = 0) -> t_rough = 0
    lone = np.full((5, 5), np.nan, np.float32)
    lone[2, 2] = 1.0
    single = dem_trav_layers(lone, RES, params)
    assert single[SLOPE][2, 2] == 1.0 and single[ROUGHNESS][2, 2] == 0.0


def test_predict_from_points_on_a_grid():
    grid = Grid.centered(3.0, 3.0, RES)
    xs = np.arange(-1.45, 0.0, 0.05)
    pts = np.array([[x, y, -1.2, 0.0] for x in xs for y in np.arange(-1.45, 1.5, 0.05)], np.float32)
    trav = dem_trav_predict(pts, grid, dem_trav_preset("legged"))
    assert trav.shape == grid.shape and trav.dtype == np.float32
    measured = np.isfinite(trav)
    assert measured[: grid.nx // 2].all() and not measured[grid.nx // 2 + 1 :].any()
    np.testing.assert_array_equal(trav[measured], 1.0)


def test_grid_map_layout_round_trip_and_orientation():
    rows, cols = 4, 3
    ours = np.arange(rows * cols, dtype=np.float32).reshape(rows, cols)  # [ix, iy]
    flat = array_to_grid_map(ours)
    labels = ("column_index", "row_index")
    np.testing.assert_array_equal(grid_map_to_array(flat, rows, cols, labels), ours)
    # grid_map buffer (0, 0) is the (+x, +y) corner: our last cell; column-major storage
    assert flat[0] == ours[-1, -1] and flat[1] == ours[-2, -1]
    # a circular buffer start index is unrolled
    buffer = flat.reshape(cols, rows).T  # (rows, cols) grid_map matrix
    shifted = np.roll(buffer, (1, 2), axis=(0, 1))  # the same map stored with start index (1, 2)
    back = grid_map_to_array(shifted.T.ravel(), rows, cols, labels, start=(1, 2))
    np.testing.assert_array_equal(back, ours)


def test_params_overrides_and_presets():
    p = params_with_overrides(dem_trav_preset("wheeled"), ["step_critical=0.4", "dem_trav.legacy_normals=true"])
    assert p.step_critical == 0.4 and p.legacy_normals and p.roughness_critical == 0.05
    assert dem_trav_preset("legged").step_critical == 1.4 and dem_trav_preset("husky").step_critical == 0.3
    with pytest.raises(ConfigError, match="unknown key"):
        params_with_overrides(p, ["step_crit=1"])
    with pytest.raises(ConfigError, match="slope_critical"):
        params_with_overrides(p, ["slope_critical=2.0"])
    with pytest.raises(ValueError, match="unknown DEM-Trav preset"):
        dem_trav_preset("tank")


def test_batched_eigensolver_matches_lapack():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(500, 3, 6)) * np.array([0.2, 0.2, 0.03])[None, :, None]
    cov = a @ a.transpose(0, 2, 1)
    s = np.stack([cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2], cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]])
    lam, vec = sym3_smallest_eig(s)
    w, v = np.linalg.eigh(cov)
    np.testing.assert_allclose(lam.T, w, atol=1e-12)
    np.testing.assert_allclose(np.abs((vec.T * v[:, :, 0]).sum(axis=1)), 1.0, atol=1e-9)
    # repeated smallest eigenvalue: the eigenvector closest to +z
    lam, vec = sym3_smallest_eig(np.array([[2.0], [1.0], [1.0], [0.0], [0.0], [0.0]]))
    np.testing.assert_allclose(vec[:, 0], [0.0, 0.0, 1.0])


@pytest.mark.parametrize("radius", [0.15, 0.3, 0.45])  # 5, 13 and 29 cells (the last without the pattern table)
def test_window_moments_match_brute_force(radius):
    rng = np.random.default_rng(2)
    z = rng.normal(0.0, 0.1, (9, 8))
    z[rng.random(z.shape) < 0.3] = np.nan
    z[4, 4] = z[4, 5] = 0.5
    offsets = disk_offsets(radius, RES)
    cells = np.flatnonzero(np.isfinite(z))
    mom = window_moments(z, offsets, RES, cells)
    for m, cell in enumerate(cells):
        i, j = divmod(cell, z.shape[1])
        pts = [
            ((i + di) * RES, (j + dj) * RES, z[i + di, j + dj])
            for di, dj in offsets
            if 0 <= i + di < z.shape[0] and 0 <= j + dj < z.shape[1] and np.isfinite(z[i + di, j + dj])
        ]
        p = np.array(pts)
        scatter = (p - p.mean(0)).T @ (p - p.mean(0))
        assert mom.count[m] == len(p)
        got = mom.scatter[:, m]
        np.testing.assert_allclose(got[[0, 1, 2]], np.diag(scatter), atol=1e-12)
        np.testing.assert_allclose(got[[3, 4, 5]], scatter[[0, 0, 1], [1, 2, 2]], atol=1e-12)
        assert mom.flat[m] == (np.ptp(p[:, 2]) == 0)
        assert mom.collinear[m] == (np.linalg.matrix_rank(p[:, :2] - p[:, :2].mean(0)) < 2)


@pytest.mark.parametrize("legacy", [False, True])
def test_flat_windows_stay_exact_far_from_zero(legacy):
    # constant elevation far from 0 with holes: centre-relative float64 sums give exact zeros (no cancellation)
    elevation = np.full((20, 17), 1234.567, dtype=np.float32)
    elevation[3, 4] = elevation[10, :5] = elevation[15, 12] = np.nan
    z = elevation.astype(np.float64)
    cells = np.flatnonzero(np.isfinite(z))
    for radius in (0.15, 0.25, 0.45):  # 5, 9 and 29 cells (the last without the pattern table)
        mom = window_moments(z, disk_offsets(radius, RES), RES, cells)
        np.testing.assert_array_equal(mom.scatter[[2, 4, 5]], 0.0)
        assert mom.flat.all()
    params = dataclasses.replace(dem_trav_preset("wheeled"), legacy_normals=legacy)
    layers = dem_trav_layers(elevation, RES, params, with_normals=True)
    known = np.isfinite(elevation)
    for name in (SLOPE, ROUGHNESS, TRAVERSABILITY):
        np.testing.assert_array_equal(layers[name][known], 1.0, err_msg=name)
        assert np.isnan(layers[name][~known]).all(), name
    np.testing.assert_array_equal(layers["surface_normal_z"][known], 1.0)


def test_layers_do_not_share_reused_work_buffers():
    rng = np.random.default_rng(4)
    params = dem_trav_preset("husky")
    first = (0.2 * rng.standard_normal((30, 25))).astype(np.float32)
    layers = dem_trav_layers(first, RES, params, with_normals=True)
    kept = {name: layer.copy() for name, layer in layers.items()}
    other = (0.5 * rng.standard_normal((30, 25))).astype(np.float32)
    other[rng.random(other.shape) < 0.4] = np.nan
    for z in (other, other[:20], first[::-1].copy()):  # same and other shapes, partial and full grids
        dem_trav_layers(z, RES, params, with_normals=True)
        step_layer(z, RES, 0.3, 0.2, 0.2, 4)
    for name, layer in layers.items():
        np.testing.assert_array_equal(layer, kept[name], err_msg=name)
    again = dem_trav_layers(first, RES, params, with_normals=True)
    for name, layer in again.items():
        np.testing.assert_array_equal(layer, kept[name], err_msg=name)


def test_full_grid_path_matches_selected_cells():
    from gsat.baselines.windows import scratch, window_moments_into

    rng = np.random.default_rng(6)
    z = rng.normal(0.0, 0.1, (11, 9)) + 40.0
    offsets = disk_offsets(0.25, RES)
    ref = window_moments(z, offsets, RES, np.arange(z.size))
    with scratch() as buf:
        every = window_moments_into(z, offsets, RES, None, buf)  # the fully observed grid's path
        for field in ("count", "scatter", "collinear", "flat"):
            np.testing.assert_array_equal(getattr(every, field), getattr(ref, field), err_msg=field)
    # a grid with one hole takes the selected-cells path: windows away from the hole give the same layers
    holes = z.astype(np.float32)
    holes[0, 0] = np.nan
    full, part = dem_trav_layers(z.astype(np.float32), RES), dem_trav_layers(holes, RES)
    for name in LAYERS:
        np.testing.assert_array_equal(full[name][3:, 3:], part[name][3:, 3:], err_msg=name)
