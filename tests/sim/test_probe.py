"""Obstacle probe: walls ray-cast into scans (known answers on hand-made rays)."""

import numpy as np
import pytest

from gsat.bev import Grid
from gsat.sim.probe import insert_wall, wall_cells, wall_ground


def flat_ground(h: float = 0.6, n_az: int = 72) -> np.ndarray:
    """Points (N, 4) of a flat ground h below the sensor on rings 1-8 m [m]."""
    ranges = np.arange(1.0, 8.0, 0.25)
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)
    r, a = np.meshgrid(ranges, az, indexing="ij")
    return np.c_[r.ravel() * np.cos(a.ravel()), r.ravel() * np.sin(a.ravel()), np.full(r.size, -h),
                 np.arange(r.size, dtype=float)].astype(np.float32)


def test_ray_through_wall_is_cut_at_the_wall():
    # one ray straight ahead ending at (6, 0, 0): a wall at x = 3 from ground -0.6 up to +0.4 cuts it at (3, 0, 0)
    pts = np.array([[6.0, 0.0, 0.0, 7.0]], dtype=np.float32)
    out, cut = insert_wall(pts, 3.0, 0.0, 0.0, 1.0, ground_z=-0.6)
    assert cut.tolist() == [True]
    np.testing.assert_allclose(out[0], [3.0, 0.0, 0.0, 7.0], atol=1e-6)  # intensity column kept


def test_rays_that_end_before_miss_or_pass_over_are_untouched():
    pts = np.array([[2.0, 0.0, -0.6, 1],   # ends before the wall
                    [6.0, 3.0, -0.6, 2],   # crosses x = 3 at y = 1.5: beside a 1.5 m wide wall
                    [6.0, 0.0, 2.0, 3],    # crosses x = 3 at z = 1.0: above a wall up to 1.0 - 0.6 = 0.4
                    [-6.0, 0.0, -0.6, 4]],  # behind the sensor
                   dtype=np.float32)
    out, cut = insert_wall(pts, 3.0, 0.0, 0.0, 1.0, width=1.5, ground_z=-0.6)
    assert not cut.any()
    np.testing.assert_array_equal(out, pts)


def test_yawed_wall_and_its_cells():
    yaw = np.pi / 2  # wall across the +y axis at y = 2.5
    pts = np.array([[0.0, 5.0, -0.2, 0]], dtype=np.float32)
    out, cut = insert_wall(pts, 2.5, yaw, 0.0, 1.0, ground_z=-0.6)
    assert cut[0]
    np.testing.assert_allclose(out[0, :3], [0.0, 2.5, -0.1], atol=1e-6)
    grid = Grid.centered(12.0, 12.0, 0.15)
    ix, iy = wall_cells(grid, 2.5, yaw, width=1.5)
    y = grid.y_min + (iy + 0.5) * grid.resolution
    x = grid.x_min + (ix + 0.5) * grid.resolution
    assert np.all(np.abs(y - 2.5) <= grid.resolution)  # one row of cells at the wall
    assert np.abs(x).max() <= 0.75 + grid.resolution and len(ix) >= 10


def test_wall_on_a_scan_keeps_counts_and_casts_a_shadow():
    pts = flat_ground()
    out, cut = insert_wall(pts, 3.0, 0.0, 0.0, 0.5)
    assert out.shape == pts.shape and cut.any()
    assert wall_ground(pts, 3.0) == pytest.approx(-0.6)
    moved = out[cut]
    np.testing.assert_allclose(moved[:, 0], 3.0, atol=1e-5)  # every cut ray now ends on the plane x = 3
    assert np.all(moved[:, 2] <= -0.1 + 1e-5) and np.all(np.abs(moved[:, 1]) <= 0.75 + 1e-5)
    behind = (pts[:, 0] > 3.2) & (np.abs(pts[:, 1] / pts[:, 0]) < 0.2)  # ground returns in the wall's shadow
    assert behind.any() and cut[behind].all()


def test_bad_walls_raise():
    pts = flat_ground()
    with pytest.raises(ValueError, match="z_top"):
        insert_wall(pts, 3.0, 0.0, 0.5, 0.5)
    with pytest.raises(ValueError, match="positive"):
        insert_wall(pts, -1.0, 0.0, 0.0, 0.5)


def test_wall_probe_dem_trav_sees_a_wall_that_flat_ground_lacks():
    from gsat.baselines.dem_trav import dem_trav_preset
    from gsat.predict import DemTravPredictor
    from gsat.sim.probe import wall_probe

    rng = np.random.default_rng(0)
    az, r = rng.uniform(-np.pi, np.pi, 60000), np.sqrt(rng.uniform(1.0, 36.0, 60000))  # dense flat ground
    scan = np.c_[r * np.cos(az), r * np.sin(az), np.full(r.size, -0.6), np.zeros(r.size)].astype(np.float32)
    pred = DemTravPredictor(Grid.centered(8.1, 8.1, 0.15), dem_trav_preset("husky"))
    res = wall_probe({"dem-trav": pred}, [scan], distances=[2.5], heights=[0.05, 1.0], seed=1)["dem-trav"]
    low, high = res["2.5m_0.05m"], res["2.5m_1m"]
    assert high["cells"] >= 8 and low["cells"] >= 8
    assert high["traversable_without"] > 0.9 and low["traversable_without"] > 0.9  # flat ground everywhere
    assert high["traversable"] < 0.2  # a 1 m wall is a step no preset passes
    assert low["traversable"] > 0.9  # a 5 cm lip is below the Husky's 0.3 m step limit
