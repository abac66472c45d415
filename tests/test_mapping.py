"""Mapping: costmap values, world lookup geometry, log-odds fusion, world grid extent."""

import numpy as np

from gsat.bev import Grid
from gsat.mapping import FusedMap, LocalMap, costmap_from_traversability, elevation_layer, world_grid_for, world_lookup


def _pose(x, y, z, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = (x, y, z)
    return pose


def _local(grid, trav):
    shape = grid.shape
    t = np.full(shape, trav, np.float32)
    return LocalMap(grid, t, 1 - t, (t >= 0.5).astype(np.float32), np.zeros(shape, np.float32),
                    np.ones(shape, bool))


def test_costmap_values():
    trav = np.array([[1.0, 0.0], [0.504, np.nan]], np.float32)
    assert costmap_from_traversability(trav).tolist() == [[0, 100], [50, -1]]


def test_elevation_layer_highest_point():
    grid = Grid.centered(1.5, 1.5, 0.15)
    pts = np.array([[0.01, 0.01, -0.5], [0.02, 0.03, 0.25], [0.5, -0.5, 1.0]], np.float32)
    elev, observed = elevation_layer(pts, grid)
    ix, iy, _ = grid.cell_index(pts)
    assert elev[ix[0], iy[0]] == np.float32(0.25) and elev[ix[2], iy[2]] == 1.0
    assert observed.sum() == 2 and np.isnan(elev[0, 0])


def test_world_lookup_places_local_cells_by_yaw_and_translation():
    local = Grid.centered(3.0, 3.0, 0.15)
    world = Grid(-10.0, -10.0, 0.15, 134, 134)
    pose = _pose(2.0, 1.0, 0.5, np.pi / 2)  # facing +y
    wcell, lcell, dz = world_lookup(local, pose, world)
    assert dz == 0.5 and len(wcell) > 0
    # the local cell 1 m ahead of the sensor lies 1 m in +y from the pose in the world
    cx, cy = local.cell_centers()
    lx, ly = cx[16], cy[11]  # a local cell centre about 1 m ahead
    li, lj, _ = local.cell_index(np.array([[lx, ly]]))
    wi, wj, _ = world.cell_index(np.array([[2.0 - ly, 1.0 + lx]]))  # rotated by +90 deg, then shifted
    hit = wcell[lcell == li[0] * local.ny + lj[0]]
    assert wi[0] * world.ny + wj[0] in hit


def test_fusion_one_noisy_scan_does_not_flip_a_cell():
    local = Grid.centered(3.0, 3.0, 0.15)
    poses = np.stack([_pose(0, 0, 0, 0)] * 6)
    world = world_grid_for(poses, local)
    fused = FusedMap(world)
    for _ in range(5):
        fused.add(_local(local, 0.9), poses[0])
    fused.add(_local(local, 0.0), poses[0])  # one bad scan
    out = fused.local_map()
    inner = out.observed
    assert inner.sum() > 300 and (out.traversability[inner] > 0.7).all()
    assert np.isnan(out.traversability[~inner]).all()
    np.testing.assert_allclose(out.anomaly[inner], (5 * 0.1 + 1.0) / 6, atol=1e-6)


def test_world_grid_covers_trajectory():
    local = Grid.centered(8.0, 8.0, 0.15)
    poses = np.stack([_pose(x, -x, 0, 0) for x in np.linspace(-20, 30, 11)])
    world = world_grid_for(poses, local)
    assert world.x_min <= -20 - 5.6 and world.x_max >= 30 + 5.6 and world.y_min <= -30 - 5.6


def _plane_scan(deg: float, n: int = 40000, seed: int = 0) -> np.ndarray:
    """Points (n, 3) on a plane rising along x at deg [deg], 0.7 m below the sensor at the origin."""
    xy = np.random.default_rng(seed).uniform(-4.0, 4.0, (n, 2))
    return np.c_[xy, np.tan(np.radians(deg)) * xy[:, 0] - 0.7]


def test_steep_cells_find_planes_beyond_the_limit_only_in_the_range_band():
    from gsat.mapping import steep_cells

    grid = Grid.centered(8.1, 8.1, 0.15)
    cx, cy = grid.cell_centers()
    r = np.hypot(cx[:, None], cy[None, :])  # (nx, ny) [m]
    band = (r >= 2.0) & (r <= 3.5)
    for deg in (0.0, 20.0, 27.0):
        assert not steep_cells(_plane_scan(deg), grid, 29.0, 0.45, 2.0).any(), deg
    steep = steep_cells(_plane_scan(32.0), grid, 29.0, 0.45, 2.0, 3.5)
    assert steep[band].mean() > 0.99 and not steep[~band].any()
    steep = steep_cells(_plane_scan(32.0), grid, 29.0)  # no band: everywhere the window holds enough cells
    assert steep[r < 2.0].mean() > 0.99
    assert not steep_cells(np.zeros((0, 3)), grid, 29.0).any()
    empty = _plane_scan(32.0)
    empty[:, 2] = np.nan  # no finite heights: no slope
    assert not steep_cells(empty, grid, 29.0).any()
