"""BEV grid, pillarization (against a per-point reference), label projection and point counts."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from gsat.bev import (
    N_FEATURES,
    Grid,
    GridAlignmentError,
    _sort_by_cell,
    below_overhang,
    crop_points,
    feature_spread,
    local_ground,
    local_slope,
    pillar_points,
    pillarize,
    point_counts,
    project_labels,
)
from gsat.data.ontology import ANOMALOUS, NORMAL, UNKNOWN

M = 32


# ---------------------------------------------------------------------------------------------------
# Reference: one point at a time, plain Python floats. Slow and obviously correct.


def reference_pillars(points, grid, z_min=-2.0, z_max=2.0):
    """{(ix, iy): [(x, y, z), ...]} of all cropped points (float32 values, as the package crops them)."""
    cells = {}
    for x, y, z in np.asarray(points, dtype=np.float32)[:, :3].tolist():
        if not (grid.x_min <= x < grid.x_max and grid.y_min <= y < grid.y_max and z_min <= z <= z_max):
            continue
        ix = min(math.floor((x - grid.x_min) / grid.resolution), grid.nx - 1)
        iy = min(math.floor((y - grid.y_min) / grid.resolution), grid.ny - 1)
        cells.setdefault((ix, iy), []).append((x, y, z))
    return cells


def reference_features(cell, pts, grid):
    """(n, 7) eq.-4 features of every point of one pillar; mean and sigma over all its points."""
    ix, iy = cell
    cx = grid.x_min + (ix + 0.5) * grid.resolution
    cy = grid.y_min + (iy + 0.5) * grid.resolution
    n = len(pts)
    mx = sum(p[0] for p in pts) / n
    my = sum(p[1] for p in pts) / n
    mz = sum(p[2] for p in pts) / n
    sigma = math.sqrt(sum((p[2] - mz) ** 2 for p in pts) / n)
    return np.array([[x - cx, y - cy, z, x - mx, y - my, z - mz, sigma] for x, y, z in pts])


def sorted_rows(a):
    """Rows of a (n, 7) sorted lexicographically, to compare pillars as sets."""
    a = np.asarray(a, dtype=np.float64)
    return a[np.lexsort(a.T[::-1])]


def off_boundary_cloud(rng, grid, n, z_lo=-1.8, z_hi=1.8, cells=None):
    """Points (n, 4) at random cells, away from cell edges (float rounding cannot change the cell)."""
    if cells is None:
        ix, iy = rng.integers(0, grid.nx, n), rng.integers(0, grid.ny, n)
    else:
        pick = rng.integers(0, len(cells), n)
        ix, iy = np.asarray(cells)[pick].T
    off = rng.uniform(-0.45, 0.45, (n, 2))
    x = grid.x_min + (ix + 0.5 + off[:, 0]) * grid.resolution
    y = grid.y_min + (iy + 0.5 + off[:, 1]) * grid.resolution
    return np.stack([x, y, rng.uniform(z_lo, z_hi, n), rng.random(n)], 1).astype(np.float32)


def assert_matches_reference(pil, points, grid, z_min=-2.0, z_max=2.0, atol=1e-5):
    """Pillars equal the reference: cells, order, counts; exact sets below M, valid subsets above."""
    ref = reference_pillars(points, grid, z_min, z_max)
    cells = sorted(ref, key=lambda c: c[0] * grid.ny + c[1])
    np.testing.assert_array_equal(pil.coords, np.array(cells, dtype=np.int32).reshape(-1, 2))
    assert pil.features.shape == (len(cells), M, N_FEATURES) and pil.features.dtype == np.float32
    assert pil.coords.dtype == np.int32 and pil.counts.dtype == np.int32
    for p, cell in enumerate(cells):
        want = reference_features(cell, ref[cell], grid)
        k = pil.counts[p]
        assert k == min(len(want), M)
        got = pil.features[p, :k].astype(np.float64)
        assert not pil.features[p, k:].any(), "padding must be zero"
        if len(want) <= M:
            np.testing.assert_allclose(sorted_rows(got), sorted_rows(want), atol=atol)
        else:
            # Every kept row is a distinct real point of the pillar (its first 3 features identify it) ...
            dist = np.abs(got[:, None, :3] - want[None, :, :3]).max(axis=2)  # (k, n)
            match = dist.argmin(axis=1)
            assert (dist[np.arange(k), match] < atol).all()
            assert len(set(match.tolist())) == k
            # ... with the mean and sigma features over all points, not only the kept ones.
            np.testing.assert_allclose(got[:, 3:], want[match, 3:], atol=atol)


# ---------------------------------------------------------------------------------------------------
# Grid


def test_grid_centered_12m():
    grid = Grid.centered(12, 12, 0.15)
    assert grid.shape == (80, 80) and (grid.nx, grid.ny) == (80, 80)
    assert grid.x_min == pytest.approx(-6.0) and grid.y_min == pytest.approx(-6.0)
    assert grid.x_max == pytest.approx(6.0) and grid.resolution == 0.15
    cx, cy = grid.cell_centers()
    assert cx.shape == (80,) and cx[0] == pytest.approx(-6.0 + 0.075) and cy[-1] == pytest.approx(6.0 - 0.075)


def test_grid_crop_cuts_the_centre():
    big = Grid.centered(24, 24, 0.15)
    sub, sx, sy = big.crop(12, 12)
    assert sub.shape == (80, 80) and (sx, sy) == (slice(40, 120), slice(40, 120))
    assert big.x_min + sx.start * big.resolution == pytest.approx(sub.x_min)
    # A cell of the sub-grid is the same cell of the big grid.
    xy = np.array([[0.01, -2.3], [5.9, 5.9], [-6.0, 0.0]])
    bix, biy, _ = big.cell_index(xy)
    six, siy, inside = sub.cell_index(xy)
    assert inside.all()
    np.testing.assert_array_equal(bix - sx.start, six)
    np.testing.assert_array_equal(biy - sy.start, siy)
    with pytest.raises(ValueError):
        big.crop(30, 12)


def test_grid_crop_refuses_a_window_half_a_cell_off():
    model = Grid.centered(12, 12, 0.15)  # 80 x 80 cells
    with pytest.raises(GridAlignmentError, match="not aligned"):
        model.crop(8, 8)  # 53 x 53: centred, its cells would straddle two of the model's
    sub, sx, sy = model.crop(8.1, 8.1)  # 54 x 54: aligned
    assert sub.shape == (54, 54) and sx == slice(13, 67)
    assert model.x_min + sx.start * model.resolution == pytest.approx(sub.x_min)


def test_cell_index_and_crop_boundaries():
    grid = Grid.centered(12, 12, 0.15)
    pts = np.array([
        [grid.x_min, 0.0, 0.0],  # x == x_min: inside, first cell
        [grid.x_max, 0.0, 0.0],  # x == x_max: outside
        [0.0, grid.y_min, 0.0],  # y == y_min: inside
        [0.0, grid.y_max, 0.0],  # y == y_max: outside
        [0.0, 0.0, -2.0],  # z == z_min: inside
        [0.0, 0.0, 2.0],  # z == z_max: inside
        [0.0, 0.0, 2.01],
        [0.0, 0.0, -2.01],
    ], dtype=np.float32)
    np.testing.assert_array_equal(crop_points(pts, grid, -2.0, 2.0), [1, 0, 1, 0, 1, 1, 0, 0])
    ix, iy, inside = grid.cell_index(pts[:4])
    assert ix[0] == 0 and iy[2] == 0 and inside.tolist() == [True, False, True, False]


# ---------------------------------------------------------------------------------------------------
# Pillarization


def test_known_features_of_a_hand_made_pillar():
    grid = Grid(0.0, 0.0, 1.0, 2, 2)
    pts = np.array([[1.25, 0.25, 0.0], [1.75, 0.25, 1.0], [1.25, 0.75, 2.0], [1.75, 0.75, 3.0],
                    [0.5, 1.5, -0.5]], dtype=np.float32)
    pil = pillarize(pts, grid, z_min=-1.0, z_max=4.0)
    # Cells in linear order ix * ny + iy: (0, 1) = 1 before (1, 0) = 2.
    np.testing.assert_array_equal(pil.coords, [[0, 1], [1, 0]])
    np.testing.assert_array_equal(pil.counts, [1, 4])
    s = math.sqrt(1.25)  # population std of z = 0, 1, 2, 3
    want = np.array([
        [-0.25, -0.25, 0.0, -0.25, -0.25, -1.5, s],
        [0.25, -0.25, 1.0, 0.25, -0.25, -0.5, s],
        [-0.25, 0.25, 2.0, -0.25, 0.25, 0.5, s],
        [0.25, 0.25, 3.0, 0.25, 0.25, 1.5, s],
    ])
    np.testing.assert_allclose(sorted_rows(pil.features[1, :4]), sorted_rows(want), atol=1e-6)
    np.testing.assert_allclose(pil.features[0, 0], [0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0], atol=1e-7)
    assert not pil.features[0, 1:].any() and not pil.features[1, 4:].any()
    assert pil.occupied.tolist() == [[False, True], [True, False]]


def test_boundary_points_in_pillarize():
    grid = Grid.centered(12, 12, 0.15)
    below = np.nextafter(np.float32(grid.x_max), np.float32(0))  # largest float32 < x_max: last cell
    pts = np.array([[grid.x_min, 0.01, 0.0], [grid.x_max, 0.01, 0.0], [below, 0.01, 0.0],
                    [0.01, grid.y_max, 0.0], [0.01, 0.01, 2.0], [0.01, 0.01, 2.5]], dtype=np.float32)
    pil = pillarize(pts, grid)
    assert sorted(map(tuple, pil.coords.tolist())) == [(0, 40), (40, 40), (79, 40)]
    assert pil.counts.sum() == 3
    assert_matches_reference(pil, pts, grid)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_reference_below_the_cap(seed):
    rng = np.random.default_rng(seed)
    grid = Grid.centered(3.0, 2.4, 0.15)
    pts = off_boundary_cloud(rng, grid, 1500, z_lo=-2.5, z_hi=2.5)  # z beyond [-2, 2] is cropped
    far = rng.uniform(-10, 10, (200, 4)).astype(np.float32)  # mostly outside the grid
    far[:, :2] = np.where(np.abs(far[:, :2]) < 2, far[:, :2] + 4, far[:, :2])
    cloud = np.concatenate([pts, far])
    pil = pillarize(cloud, grid, seed=seed)
    assert pil.counts.max() <= M
    assert_matches_reference(pil, cloud, grid)


def test_matches_reference_with_capped_pillars():
    rng = np.random.default_rng(7)
    grid = Grid.centered(3.0, 3.0, 0.15)
    dense = [(3, 4), (10, 10), (19, 0)]
    cloud = np.concatenate([off_boundary_cloud(rng, grid, 600), off_boundary_cloud(rng, grid, 400, cells=dense)])
    pil = pillarize(cloud, grid, seed=3)
    assert (pil.counts == M).sum() >= 3
    assert_matches_reference(pil, cloud, grid)


def test_other_cap_and_z_range():
    rng = np.random.default_rng(11)
    grid = Grid(-1.0, 0.5, 0.2, 7, 9)
    cloud = np.concatenate([off_boundary_cloud(rng, grid, 300, -1, 1),
                            off_boundary_cloud(rng, grid, 60, -1, 1, cells=[(6, 8)])])
    pil = pillarize(cloud, grid, z_min=-0.5, z_max=0.8, max_points=5, seed=4)
    ref = reference_pillars(cloud, grid, -0.5, 0.8)
    assert pil.features.shape == (len(ref), 5, N_FEATURES)
    assert pil.counts.max() == 5 and pil.coords[-1].tolist() == [6, 8]
    for p, cell in enumerate(map(tuple, pil.coords.tolist())):
        want = reference_features(cell, ref[cell], grid)
        k = pil.counts[p]
        assert k == min(len(want), 5)
        if len(want) <= 5:
            np.testing.assert_allclose(sorted_rows(pil.features[p, :k]), sorted_rows(want), atol=1e-5)
        else:
            np.testing.assert_allclose(pil.features[p, :k, 6], want[0, 6], atol=1e-5)


def test_large_grid_uses_wide_keys():
    rng = np.random.default_rng(5)
    grid = Grid.centered(40.0, 40.0, 0.1)  # 400 x 400 = 160000 cells > 2 ** 16
    cloud = off_boundary_cloud(rng, grid, 2000)
    cloud = np.concatenate([cloud, off_boundary_cloud(rng, grid, 80, cells=[(399, 399)])])
    pil = pillarize(cloud, grid)
    assert pil.coords[-1].tolist() == [399, 399] and pil.counts[-1] == M
    assert_matches_reference(pil, cloud, grid)


def test_pillars_are_ordered_by_linear_index():
    rng = np.random.default_rng(2)
    grid = Grid.centered(6.0, 4.5, 0.15)
    pil = pillarize(off_boundary_cloud(rng, grid, 3000), grid)
    lin = pil.coords[:, 0].astype(np.int64) * grid.ny + pil.coords[:, 1]
    assert (np.diff(lin) > 0).all()


def test_same_seed_same_subset_other_seed_other_subset():
    rng = np.random.default_rng(9)
    grid = Grid.centered(3.0, 3.0, 0.15)
    cloud = np.concatenate([off_boundary_cloud(rng, grid, 300), off_boundary_cloud(rng, grid, 500, cells=[(5, 5)])])
    a, b, c = pillarize(cloud, grid, seed=1), pillarize(cloud, grid, seed=1), pillarize(cloud, grid, seed=2)
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.coords, c.coords)
    np.testing.assert_array_equal(a.counts, c.counts)
    full = np.flatnonzero(a.counts == M)
    assert len(full) == 1
    pa, pc = sorted_rows(a.features[full[0]]), sorted_rows(c.features[full[0]])
    assert not np.array_equal(pa, pc), "different seeds should pick different subsets"
    # Uncapped pillars do not depend on the seed (as sets).
    for p in np.flatnonzero(a.counts < M)[:20]:
        np.testing.assert_array_equal(sorted_rows(a.features[p]), sorted_rows(c.features[p]))
    # A Generator works as the seed, and a fresh Generator of the same seed repeats the result.
    g1 = pillarize(cloud, grid, seed=np.random.default_rng(4))
    g2 = pillarize(cloud, grid, seed=np.random.default_rng(4))
    np.testing.assert_array_equal(g1.features, g2.features)


def test_permuted_cloud_gives_the_same_pillars_bit_for_bit():
    rng = np.random.default_rng(12)
    grid = Grid.centered(3.0, 3.0, 0.15)
    cloud = np.concatenate([off_boundary_cloud(rng, grid, 400), off_boundary_cloud(rng, grid, 300, cells=[(4, 7)])])
    cloud = np.concatenate([cloud, cloud[:5]])  # duplicated points too
    a = pillarize(cloud, grid, seed=3)
    b = pillarize(cloud[rng.permutation(len(cloud))], grid, seed=3)
    assert a.counts.max() == M  # a capped pillar: its random subset must not depend on the order
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.coords, b.coords)
    np.testing.assert_array_equal(a.counts, b.counts)


def test_pillar_points_hold_the_kept_points_and_statistics_of_all_points():
    rng = np.random.default_rng(13)
    grid = Grid.centered(3.0, 3.0, 0.15)
    cloud = np.concatenate([off_boundary_cloud(rng, grid, 500), off_boundary_cloud(rng, grid, 200, cells=[(3, 9)])])
    pp = pillar_points(cloud, grid, seed=2)
    pil = pillarize(cloud, grid, seed=2)
    np.testing.assert_array_equal(pp.padded().features, pil.features)
    assert pp.points.shape == (3, int(pp.counts.sum())) and pp.counts.max() == M
    starts = np.cumsum(pp.counts) - pp.counts
    for p in range(len(pp.counts)):  # kept points = the tensor's first columns; statistics over all points
        k = pp.counts[p]
        np.testing.assert_array_equal(pp.points[:, starts[p]:starts[p] + k].T, pil.features[p, :k, :3])
        ix, iy = pp.coords[p]
        inside = (np.floor((cloud[:, 0] - grid.x_min) / grid.resolution) == ix) & (
            np.floor((cloud[:, 1] - grid.y_min) / grid.resolution) == iy)
        z = cloud[inside, 2]
        assert pp.z_max[p] == z.max()
        np.testing.assert_allclose(pp.offsets[p, 2:], [-z.mean(), z.std()], atol=1e-6)
    np.testing.assert_array_equal(pp.cell_index(), pp.coords[:, 0].astype(np.int64) * grid.ny + pp.coords[:, 1])
    empty = pillar_points(np.zeros((0, 3), np.float32), grid)
    assert empty.points.shape == (3, 0) and empty.padded().features.shape == (0, M, N_FEATURES)
    rows = np.full((len(pp.points.T) + 2, N_FEATURES), np.nan, np.float32)
    assert pp.point_features(out=rows[1:-1]) is not None  # written in place into a batch's rows
    np.testing.assert_array_equal(rows[1:-1], pp.point_features())
    assert np.isnan(rows[[0, -1]]).all()
    with pytest.raises(ValueError, match="C-contiguous float32"):
        pp.point_features(out=rows[:-1])


def test_subset_is_roughly_uniform():
    rng = np.random.default_rng(0)
    grid = Grid(0.0, 0.0, 1.0, 1, 1)
    n = 64
    cloud = np.stack([rng.uniform(0.1, 0.9, n), rng.uniform(0.1, 0.9, n), np.arange(n) / 100.0], 1)
    hits = np.zeros(n)
    for seed in range(200):
        kept = pillarize(cloud.astype(np.float32), grid, z_min=-1, z_max=1, seed=seed).features[0, :, 2]
        hits[np.rint(kept * 100).astype(int)] += 1
    # Each point is kept with probability M / n = 0.5: 100 of 200 draws, std ~7.
    assert hits.min() > 60 and hits.max() < 140


def test_float64_input_and_non_finite_points():
    rng = np.random.default_rng(3)
    grid = Grid.centered(3.0, 3.0, 0.15)
    cloud = off_boundary_cloud(rng, grid, 500)
    bad = np.array([[np.nan, 0, 0, 0], [0, np.nan, 0, 0], [0, 0, np.nan, 0], [np.inf, 0, 0, 0],
                    [-np.inf, 0, 0, 0], [0, -np.inf, 0, 0], [0, 0, np.inf, 0], [-1e30, 1e30, 0, 0]], np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dirty = pillarize(np.concatenate([bad, cloud, bad]).astype(np.float64), grid)
    clean = pillarize(cloud, grid)
    np.testing.assert_array_equal(dirty.coords, clean.coords)
    np.testing.assert_array_equal(dirty.counts, clean.counts)
    for p in range(len(clean.counts)):
        k = clean.counts[p]
        np.testing.assert_array_equal(sorted_rows(dirty.features[p, :k]), sorted_rows(clean.features[p, :k]))


def test_input_is_not_modified_and_extra_columns_are_ignored():
    rng = np.random.default_rng(8)
    grid = Grid.centered(3.0, 3.0, 0.15)
    cloud = off_boundary_cloud(rng, grid, 400)
    xyz_f = np.asfortranarray(cloud[:, :3])  # its transpose is C-contiguous: must still be copied
    before = xyz_f.copy()
    a, b = pillarize(xyz_f, grid), pillarize(cloud, grid)
    np.testing.assert_array_equal(xyz_f, before)
    np.testing.assert_array_equal(a.features, b.features)


def test_empty_and_fully_cropped_clouds():
    grid = Grid.centered(3.0, 3.0, 0.15)
    for pts in (np.zeros((0, 4), np.float32), np.array([[10.0, 0, 0], [0, 0, 5.0]], np.float32)):
        pil = pillarize(pts, grid)
        assert pil.features.shape == (0, M, N_FEATURES) and pil.coords.shape == (0, 2)
        assert pil.counts.shape == (0,) and not pil.occupied.any()


def test_single_point_pillars_have_zero_sigma():
    grid = Grid.centered(3.0, 3.0, 0.15)
    pts = np.array([[0.01, 0.01, 1.7], [1.0, -1.0, -1.3]], np.float32)
    pil = pillarize(pts, grid)
    assert (pil.features[:, 0, 6] == 0).all() and (pil.features[:, 0, 3:6] == 0).all()


def test_sort_by_cell_fallback_for_huge_index_spaces():
    rng = np.random.default_rng(0)
    key = rng.integers(0, 50, 300).astype(np.uint16)
    idx = np.arange(1000, 1300)
    for n_points in (2000, 2**60):  # packed-word path, then the lexsort fallback
        order, keys = _sort_by_cell(key, idx, 50, n_points, np.random.default_rng(1))
        assert sorted(order.tolist()) == idx.tolist()
        assert keys.dtype == np.uint64 and (np.diff(keys.astype(np.int64)) >= 0).all()
        np.testing.assert_array_equal(keys, key[order - 1000])


def test_real_scan_pillars(rellis_scan):
    bin_path, _ = rellis_scan
    raw = np.fromfile(bin_path, dtype="<f4").reshape(-1, 4)
    pts = raw[np.isfinite(raw[:, :3]).all(1) & (raw[:, :3] != 0).any(1)]
    grid = Grid.centered(12, 12, 0.15)
    pil = pillarize(pts, grid)
    keep = crop_points(pts, grid, -2.0, 2.0)
    ix, iy, _ = grid.cell_index(pts[keep])
    cells, counts = np.unique(ix * grid.ny + iy, return_counts=True)
    np.testing.assert_array_equal(pil.coords[:, 0] * grid.ny + pil.coords[:, 1], cells)
    np.testing.assert_array_equal(pil.counts, np.minimum(counts, M))
    # The densest pillar: mean and sigma over all of its points.
    p = int(np.argmax(counts))
    sel = pts[keep][(ix * grid.ny + iy) == cells[p]].astype(np.float64)
    f = pil.features[p].astype(np.float64)
    np.testing.assert_allclose(f[:, 2] - f[:, 5], sel[:, 2].mean(), atol=1e-5)
    np.testing.assert_allclose(f[:, 6], sel[:, 2].std(), atol=1e-5)


# ---------------------------------------------------------------------------------------------------
# Labels and counts


def test_project_labels_precedence():
    grid = Grid(0.0, 0.0, 1.0, 3, 2)
    pts = np.array([
        [0.5, 0.5, 0], [0.5, 0.6, 0], [0.5, 0.7, 0],  # cell (0, 0): normal + anomalous + ignored
        [1.5, 0.5, 0], [1.5, 0.5, 0],  # cell (1, 0): normal + ignored
        [2.5, 1.5, 0],  # cell (2, 1): ignored only
        [0.5, 1.5, 0],  # cell (0, 1): anomalous only
        [5.0, 0.5, 0], [-0.1, 0.5, 0],  # outside
    ], np.float32)
    cat = np.array([NORMAL, ANOMALOUS, UNKNOWN, NORMAL, UNKNOWN, UNKNOWN, ANOMALOUS, ANOMALOUS, NORMAL])
    lab = project_labels(pts, cat, grid)
    assert lab.shape == (3, 2) and lab.dtype == np.uint8
    np.testing.assert_array_equal(lab, [[ANOMALOUS, ANOMALOUS], [NORMAL, UNKNOWN], [UNKNOWN, UNKNOWN]])


def test_point_counts():
    grid = Grid(0.0, 0.0, 1.0, 2, 3)
    pts = np.array([[0.1, 0.1], [0.9, 0.9], [1.5, 2.5], [2.0, 0.5], [0.5, 3.0], [-0.01, 1.0], [1.0, 0.0]])
    cnt = point_counts(pts, grid)
    assert cnt.dtype == np.int32 and cnt.shape == (2, 3)
    np.testing.assert_array_equal(cnt, [[2, 0, 0], [1, 0, 1]])


def test_local_ground_is_the_lowest_point_within_the_radius():
    grid = Grid.centered(3.0, 3.0, 0.15)  # 20 x 20 cells
    cells = np.array([0, 1, 5 * 20 + 5, 5 * 20 + 7, 5 * 20 + 12])  # linear ix * ny + iy
    z_low = np.array([0.3, -0.2, 0.8, 0.1, -1.0], np.float32)
    ground = local_ground(cells, z_low, grid, radius=0.3)  # half-width 2 cells
    # (0,0) and (0,1) see each other; (5,5) sees (5,7) two cells away, not (5,12); (5,12) only itself.
    np.testing.assert_array_equal(ground, np.float32([-0.2, -0.2, 0.1, 0.1, -1.0]))
    assert (ground <= z_low).all()


def test_pillar_points_with_the_ground_feature_add_the_height_above_the_local_ground():
    grid = Grid.centered(3.0, 3.0, 0.15)
    xy = np.stack(np.meshgrid(np.linspace(-1.4, 1.4, 60), np.linspace(-1.4, 1.4, 60), indexing="ij"), -1).reshape(-1, 2)
    slope = 0.2 * xy[:, 0]  # a ramp: 0.2 m rise per m along x
    box = (np.abs(xy[:, 0]) < 0.3) & (np.abs(xy[:, 1]) < 0.3)
    cloud = np.c_[xy, slope + 0.5 * box].astype(np.float32)  # a 0.5 m box on the ramp
    plain = pillar_points(cloud, grid, seed=1)
    pp = pillar_points(cloud, grid, seed=1, ground_radius=0.6)
    assert (plain.n_features, pp.n_features) == (N_FEATURES, N_FEATURES + 1)
    f7, f8 = plain.point_features(), pp.point_features()
    np.testing.assert_array_equal(f8[:, :N_FEATURES], f7)  # eq. 4's columns unchanged
    kpid = np.repeat(np.arange(len(pp.counts)), pp.counts)
    np.testing.assert_allclose(f8[:, 7], pp.points[2] - pp.ground[kpid], atol=1e-6)
    np.testing.assert_array_equal(pp.padded().features[:, :, :N_FEATURES], plain.padded().features)
    assert pp.padded().features.shape[2] == 8 and pp.pillar_terms().shape == (len(pp.counts), 5)
    # The box top stands ~0.5 m above the ramp's local ground; the open ramp at most rise * radius * sqrt(2).
    cx, cy = grid.cell_centers()
    centre = np.c_[cx[pp.coords[:, 0]], cy[pp.coords[:, 1]]]
    top = np.abs(centre).max(axis=1) < 0.15  # the box's middle: its window holds only box cells and ramp beside
    ramp = np.abs(centre).min(axis=1) > 1.0  # open ramp far from the box
    height = -pp.offsets[:, 2] - pp.ground  # mean z above the local ground [m]
    assert top.sum() >= 4 and height[top].min() > 0.4
    assert height[ramp].max() < 0.2 * 0.6 * np.sqrt(2) + 0.02
    empty = pillar_points(np.zeros((0, 3), np.float32), grid, ground_radius=0.6)
    assert empty.padded().features.shape == (0, M, 8)


def test_pillar_points_with_the_permeability_add_it_as_a_per_pillar_column_after_the_ground():
    rng = np.random.default_rng(3)
    cloud = np.c_[rng.uniform(-1.4, 1.4, (5000, 2)), rng.uniform(-1.0, 0.0, 5000)].astype(np.float32)
    grid = Grid.centered(3.0, 3.0, 0.15)
    plain = pillar_points(cloud, grid, seed=1, ground_radius=0.6)
    pp = pillar_points(cloud, grid, seed=1, ground_radius=0.6, permeability=True)
    assert pp.n_features == N_FEATURES + 2 and (pp.permeability > 0).any()
    np.testing.assert_array_equal(pp.points, plain.points)
    f = pp.point_features()
    np.testing.assert_array_equal(f[:, :N_FEATURES + 1], plain.point_features())  # eq. 4 and z - ground first
    kpid = np.repeat(np.arange(len(pp.counts)), pp.counts)
    np.testing.assert_array_equal(f[:, N_FEATURES + 1], pp.permeability[kpid])  # constant over a pillar
    assert pp.pillar_terms().shape == (len(pp.counts), 6)
    padded = pp.padded()
    assert padded.features.shape[2] == 9
    np.testing.assert_array_equal(padded.features[:, :, :8], plain.padded().features)
    real = np.arange(M)[None, :] < pp.counts[:, None]  # (P, M)
    np.testing.assert_array_equal(padded.features[:, :, 8][~real], 0.0)  # padding stays zero
    only = pillar_points(cloud, grid, seed=1, permeability=True)  # without the ground: column 7
    np.testing.assert_array_equal(only.point_features()[:, N_FEATURES], pp.permeability[kpid])
    assert feature_spread(True, True).shape == (3, 9) and not feature_spread(True, True)[:, 8].any()


def test_local_slope_recovers_a_plane_and_needs_enough_cells():
    grid = Grid.centered(3.0, 3.0, 0.15)  # 20 x 20 cells
    ix, iy = np.meshgrid(np.arange(20), np.arange(20), indexing="ij")
    cx, cy = grid.cell_centers()
    z = 0.3 * cx[ix] - 0.4 * cy[iy] + 1.0  # tan(slope) = 0.5
    cells = (ix * 20 + iy).reshape(-1)
    slope = local_slope(cells, z.reshape(-1).astype(np.float32), grid, radius=0.45)
    assert slope.dtype == np.float32 and slope.shape == (400,)
    np.testing.assert_allclose(slope, 0.5, atol=1e-5)  # exact plane: every window, the edges' partial ones too
    flat = local_slope(cells, np.full(400, -0.7, np.float32), grid, radius=0.45)
    np.testing.assert_allclose(flat, 0.0, atol=1e-6)
    # A lone pillar, and a row of pillars (no slope across it), give no estimate.
    lone = local_slope(np.array([5 * 20 + 5]), np.float32([0.2]), grid, radius=0.45)
    row = np.arange(20) * 20 + 10  # ix = 0..19 at iy = 10: one line of cells
    line = local_slope(row, (0.5 * cx).astype(np.float32), grid, radius=0.45)
    np.testing.assert_array_equal(lone, [0.0])
    np.testing.assert_array_equal(line, np.zeros(20, np.float32))


def test_pillar_points_with_the_slope_add_it_as_the_last_per_pillar_column():
    rng = np.random.default_rng(4)
    xy = rng.uniform(-1.4, 1.4, (6000, 2))
    cloud = np.c_[xy, 0.25 * xy[:, 0] + rng.uniform(0.0, 0.01, 6000)].astype(np.float32)  # a 14 deg ramp
    grid = Grid.centered(3.0, 3.0, 0.15)
    plain = pillar_points(cloud, grid, seed=1, permeability=True)
    pp = pillar_points(cloud, grid, seed=1, permeability=True, slope_radius=0.45)
    assert pp.n_features == N_FEATURES + 2 and pp.pillar_terms().shape == (len(pp.counts), 6)
    np.testing.assert_array_equal(pp.points, plain.points)
    f = pp.point_features()
    np.testing.assert_array_equal(f[:, :N_FEATURES + 1], plain.point_features())  # eq. 4 and the permeability first
    kpid = np.repeat(np.arange(len(pp.counts)), pp.counts)
    np.testing.assert_array_equal(f[:, N_FEATURES + 1], pp.slope[kpid])  # constant over a pillar
    assert abs(float(np.median(pp.slope)) - 0.25) < 0.02  # the lowest points of each cell lie on the ramp
    assert pp.padded().features.shape[2] == N_FEATURES + 2
    assert feature_spread(True, True, True).shape == (3, 10) and not feature_spread(True, True, True)[:, 8:].any()
    empty = pillar_points(np.zeros((0, 3), np.float32), grid, slope_radius=0.45)
    assert empty.padded().features.shape == (0, M, N_FEATURES + 1)


def test_below_overhang_drops_what_floats_above_the_local_ground_and_keeps_a_ramp():
    grid = Grid.centered(3.0, 3.0, 0.15)  # 20 x 20 cells
    cells = np.array([0, 0, 1, 5 * 20 + 5, 5 * 20 + 8, 5 * 20 + 12, 5 * 20 + 12])  # linear ix * ny + iy
    z = np.float32([0.0, 1.0, 1.3, -0.5, 0.8, 2.0, 2.1])
    keep = below_overhang(cells, z, grid, height=1.2, radius=0.45)  # half-width 3 cells
    # cell 0 and 1 share the ground 0.0: 1.0 stays, 1.3 floats; (5,8) sees (5,5)'s -0.5, so 0.8 floats;
    # (5,12) is four cells from (5,8): its own lowest point is its ground.
    np.testing.assert_array_equal(keep, [True, True, False, True, False, True, True])
    ix, iy = np.meshgrid(np.arange(20), np.arange(20), indexing="ij")
    ramp = (0.45 * grid.cell_centers()[0][ix]).astype(np.float32).reshape(-1)  # a 24 deg ramp along x
    assert below_overhang((ix * 20 + iy).reshape(-1), ramp, grid, height=0.3, radius=0.45).all()


def test_pillar_points_with_an_overhang_height_drop_crowns_and_keep_trunks():
    rng = np.random.default_rng(5)
    grid = Grid.centered(4.0, 4.0, 0.2)
    ground = np.c_[rng.uniform(-2, 2, (8000, 2)), rng.uniform(-0.75, -0.74, 8000)]
    crown = np.c_[rng.uniform(0.2, 1.8, (1500, 2)), rng.uniform(1.0, 1.8, 1500)]  # 1.75-2.55 m above the ground
    trunk = np.c_[rng.uniform(-1.2, -1.0, (400, 2)), rng.uniform(-0.75, 1.9, 400)]
    cloud = np.vstack([ground, crown, trunk]).astype(np.float32)
    plain = pillar_points(cloud, grid, seed=1)
    pp = pillar_points(cloud, grid, seed=1, overhang_height=1.2)
    ref = pillar_points(cloud[below_overhang_ref(cloud, grid, 1.2, 0.45)], grid, seed=1)
    for a in ("points", "counts", "coords", "offsets", "z_max"):  # = the plain pillars of the kept points
        np.testing.assert_array_equal(getattr(pp, a), getattr(ref, a))
    cx, cy = grid.cell_centers()
    def beneath(p):  # cells well inside the crown's footprint
        x, y = cx[p.coords[:, 0]], cy[p.coords[:, 1]]
        return (x > 0.4) & (x < 1.6) & (y > 0.4) & (y < 1.6)

    assert pp.z_max[beneath(pp)].max() < -0.7 and plain.z_max[beneath(plain)].min() > 0.9
    stem = (cx[pp.coords[:, 0]] < -0.9) & (cx[pp.coords[:, 0]] > -1.3) & (cy[pp.coords[:, 1]] < -0.9) & (
        cy[pp.coords[:, 1]] > -1.3)
    assert pp.z_max[stem].max() == pytest.approx(0.45, abs=0.05)  # the trunk up to 1.2 m above the ground
    np.testing.assert_array_equal(pillar_points(cloud, grid, seed=1, overhang_height=0.0).points, plain.points)
    perm = rng.permutation(len(cloud))
    np.testing.assert_array_equal(pillar_points(cloud[perm], grid, seed=1, overhang_height=1.2).points, pp.points)


def below_overhang_ref(points: np.ndarray, grid: Grid, height: float, radius: float) -> np.ndarray:
    """Per-point reference of `below_overhang` on a cloud: loops over the occupied cells."""
    ix, iy, inside = grid.cell_index(points)
    half = int(round(radius / grid.resolution))
    keep = np.ones(len(points), dtype=bool)
    low = {}
    for i, j, z in zip(ix[inside], iy[inside], points[inside, 2], strict=True):
        low[(i, j)] = min(low.get((i, j), np.inf), z)
    for k in np.flatnonzero(inside):
        i, j = ix[k], iy[k]
        ground = min(v for (a, b), v in low.items() if abs(a - i) <= half and abs(b - j) <= half)
        keep[k] = points[k, 2] <= ground + np.float32(height)
    return keep
