"""Per-scan and fused elevation grids of hand-made clouds."""

from __future__ import annotations

import numpy as np

from gsat.baselines.elevation import FusedElevationMap, elevation_grid, yaw_pose
from gsat.bev import Grid


def test_highest_point_per_cell_nan_where_empty():
    grid = Grid(0.0, 0.0, 1.0, 3, 2)
    pts = np.array(
        [
            [0.5, 0.5, 1.0],
            [0.2, 0.9, 3.0],  # same cell (0, 0), higher
            [2.5, 1.5, -0.5],  # cell (2, 1)
            [3.0, 0.5, 9.0],  # x == x_max: outside
            [1.5, 0.5, 7.0],  # cell (1, 0), cropped by z_max below
        ],
        dtype=np.float32,
    )
    elev = elevation_grid(pts, grid, z_max=5.0)
    assert elev.shape == (3, 2) and elev.dtype == np.float32
    assert elev[0, 0] == 3.0 and elev[2, 1] == -0.5
    assert np.isnan(elev[1, 0]) and np.isnan(elev[0, 1]) and np.isnan(elev[1, 1]) and np.isnan(elev[2, 0])
    assert np.isnan(elevation_grid(np.zeros((0, 3)), grid)).all()


def test_fused_map_is_running_mean_of_scans_in_world_frame():
    world = Grid(-5.0, -5.0, 1.0, 10, 10)
    fused = FusedElevationMap(world)
    cloud = np.array([[0.5, 0.5, -1.0], [1.5, 0.5, -1.2]])  # sensor frame
    fused.add_scan(cloud, yaw_pose(0.0, 0.0, 1.0, 0.0))  # world z = 0.0, -0.2
    fused.add_scan(cloud + [0.0, 0.0, 0.4], yaw_pose(0.0, 0.0, 1.0, 0.0))  # world z = 0.4, 0.2
    elev = fused.elevation
    assert np.isclose(elev[5, 5], 0.2) and np.isclose(elev[6, 5], 0.0)
    assert np.isfinite(elev).sum() == 2 and fused.scans == 2
    # a scan rotated by 90 deg about z: sensor x -> world y
    fused.add_scan(np.array([[0.5, -0.5, -1.0]]), yaw_pose(0.0, 0.0, 1.0, np.pi / 2))  # world (0.5, 0.5, 0.0)
    assert np.isclose(fused.elevation[5, 5], (0.0 + 0.4 + 0.0) / 3)
    # resampled in a robot-centric grid of a sensor at (1, 0, 1) facing +y: heights relative to the sensor
    local = Grid(-1.0, -1.0, 1.0, 2, 2)
    loc = fused.local_elevation(local, yaw_pose(1.0, 0.0, 1.0, np.pi / 2))
    # local cell (0, 1) centre (-0.5, 0.5) -> world (1 - 0.5, -0.5) = cell (5, 4): unseen; (1, 1) centre (0.5, 0.5)
    # -> world (0.5, 0.5) = cell (5, 5)
    assert np.isclose(loc[1, 1], fused.elevation[5, 5] - 1.0) and np.isnan(loc[0, 1])


def test_fused_map_ignores_nan_cells():
    world = Grid(0.0, 0.0, 1.0, 2, 2)
    fused = FusedElevationMap(world)
    fused.add_elevation(np.array([[1.0, np.nan], [np.nan, np.nan]], np.float32))
    fused.add_elevation(np.array([[3.0, 2.0], [np.nan, np.nan]], np.float32))
    assert fused.elevation[0, 0] == 2.0 and fused.elevation[0, 1] == 2.0 and np.isnan(fused.elevation[1, 1])
