"""Synthetic obstacles: ray-ellipsoid hits, the cast-in surface, labelled cells, and their place in the losses."""

import numpy as np
import torch

from gsat.bev import Grid
from gsat.losses import anomaly_loss, cell_sets, regression_loss
from gsat.synthetic_obstacles import SYNTHETIC_OBSTACLE, ObstacleParams, add_obstacles, ellipsoid_hits

GROUND = -1.0  # [m] flat ground below the sensor


def flat_scan(n_az: int = 720, n_el: int = 40) -> np.ndarray:
    """Returns (N, 4) of a sensor at the origin over flat ground: rays at -2..-25 deg elevation."""
    az = np.linspace(0, 2 * np.pi, n_az, endpoint=False)
    el = np.radians(np.linspace(-25, -2, n_el))
    a, e = (v.ravel() for v in np.meshgrid(az, el, indexing="ij"))
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=1)
    t = GROUND / d[:, 2]
    pts = d * t[:, None]
    keep = np.hypot(pts[:, 0], pts[:, 1]) < 9.0
    return np.c_[pts[keep], np.full(keep.sum(), 0.1)].astype(np.float32)


def test_ellipsoid_hits_a_sphere_on_axis():
    dirs = np.array([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0]])
    t, which = ellipsoid_hits(dirs, np.array([10.0, 10.0, 2.0]), np.array([[3.0, 0, 0]]), np.array([[0.5, 0.5, 0.5]]),
                              np.array([0.3]))
    assert np.isclose(t[0], 2.5) and which[0] == 0
    assert np.isinf(t[1]) and which[1] == -1  # misses
    assert np.isinf(t[2]) and which[2] == -1  # its return (2 m) lies before the sphere


def test_ellipsoid_hits_respect_yaw():
    # semi-axes 1 m along the ellipsoid's x, 0.2 m along y; yawed 90 deg its long axis lies along world y
    t, _ = ellipsoid_hits(np.array([[1.0, 0, 0]]), np.array([10.0]), np.array([[5.0, 0, 0]]),
                          np.array([[1.0, 0.2, 0.5]]), np.array([np.pi / 2]))
    assert np.isclose(t[0], 4.8)


def test_obstacles_stand_on_the_ground_with_their_drawn_height():
    grid = Grid.centered(12.0, 12.0, 0.15)
    pts = flat_scan()
    g = np.full(grid.shape, -1.0, np.float32)
    params = ObstacleParams(count=3, height_min=0.25, height_max=0.45, width_min=0.5, width_max=0.9)
    out, cells = add_obstacles(pts, g, grid, np.random.default_rng(0), params)
    assert out.shape == pts.shape and out.dtype == np.float32
    moved = np.any(out[:, :3] != pts[:, :3], axis=1)
    assert moved.sum() > 20
    assert np.allclose(out[~moved], pts[~moved]) and np.allclose(out[:, 3], pts[:, 3])  # intensity kept
    # every moved point lies on its ray, nearer than its return, between the ground and the top
    r0, r1 = np.linalg.norm(pts[moved, :3], axis=1), np.linalg.norm(out[moved, :3], axis=1)
    assert np.all(r1 < r0)
    cos = (out[moved, :3] * pts[moved, :3]).sum(axis=1) / (r0 * r1)
    assert np.allclose(cos, 1.0, atol=1e-5)
    h = out[moved, 2] - GROUND
    assert h.min() >= -0.03 and h.max() <= 0.45 + 1e-3 and h.max() >= 0.2
    # the surface points' cells are labelled, and cells are labelled only near moved points
    ix, iy, inside = grid.cell_index(out[moved])
    assert cells[ix[inside], iy[inside]].all()
    lab = np.argwhere(cells)
    cx, cy = grid.cell_centers()
    near = np.min(np.hypot(cx[lab[:, 0], None] - out[moved, 0][None], cy[lab[:, 1], None] - out[moved, 1][None]),
                  axis=1)
    assert near.max() < 0.5


def test_obstacles_keep_clear_of_positive_cells_and_are_seeded():
    grid = Grid.centered(12.0, 12.0, 0.15)
    pts = flat_scan()
    g = np.full(grid.shape, -1.0, np.float32)
    g[:, 36:44] = 0.9  # a driven corridor along x through the sensor
    params = ObstacleParams(count=6, clearance=0.6)
    a, cells = add_obstacles(pts, g, grid, np.random.default_rng(3), params)
    b, cells_b = add_obstacles(pts, g, grid, np.random.default_rng(3), params)
    assert np.array_equal(a, b) and np.array_equal(cells, cells_b)
    assert cells.any() and not (cells & (g >= 0)).any()
    moved = np.any(a[:, :3] != pts[:, :3], axis=1)
    ix, iy, _ = grid.cell_index(a[moved])
    # obstacle centres lie >= 0.6 m from the corridor; their surfaces reach at most their half width further
    assert np.all((iy < 36 - 1) | (iy > 43 + 1))


def test_no_candidates_no_obstacles():
    grid = Grid.centered(12.0, 12.0, 0.15)
    pts = flat_scan()
    g = np.full(grid.shape, 0.8, np.float32)  # every cell driven
    out, cells = add_obstacles(pts, g, grid, np.random.default_rng(0), ObstacleParams(count=3))
    assert np.array_equal(out, pts) and not cells.any()
    out, cells = add_obstacles(pts, -np.ones(grid.shape, np.float32), grid, np.random.default_rng(0), ObstacleParams())
    assert np.array_equal(out, pts) and not cells.any()  # count 0: off


def test_synthetic_cells_are_their_own_anomalous_set_in_every_mode():
    target = torch.tensor([0.9, -1.0, -1.0, SYNTHETIC_OBSTACLE, SYNTHETIC_OBSTACLE])
    occupied = torch.ones(5, dtype=torch.bool)
    dist = torch.tensor([0.1, 0.2, 3.0, 0.1, 3.0])  # the first synthetic cell lies deep inside the sphere
    for mode in ("none", "all_unlabeled", "anomalous_only", "normal_anomalous"):
        s = cell_sets(target, occupied, dist, 1.0, mode)
        assert s.synthetic.tolist() == [False, False, False, True, True]
        assert not (s.normal | s.anomalous | s.unlabeled | s.positive)[3:].any()
    s = cell_sets(target, occupied, dist, 1.0, "normal_anomalous")
    assert s.normal.tolist() == [False, True, False, False, False]
    assert s.anomalous.tolist() == [False, False, True, False, False]
    assert cell_sets(target[:3], occupied[:3], dist[:3], 1.0).synthetic is None  # none in the batch: the paper's sets


def test_synthetic_cells_add_their_own_mean_to_eqs_10_and_12():
    target = torch.tensor([0.9, -1.0, -1.0, SYNTHETIC_OBSTACLE])
    occupied = torch.ones(4, dtype=torch.bool)
    sq = torch.tensor([0.01, 0.04, 9.0, 0.25])
    s = cell_sets(target, occupied, sq.sqrt(), 1.0, "normal_anomalous")
    zeta = 1e-6
    want = 0.01 + 0.04 + 1.0 / (9.0 + zeta) + 1.0 / (0.25 + zeta)
    assert torch.isclose(anomaly_loss(sq, s, zeta), torch.tensor(want))
    tau = torch.tensor([0.8, 0.7, 0.3, 0.6])
    assert torch.isclose(regression_loss(tau, target, s), torch.tensor((0.8 - 0.9) ** 2 + 0.3**2 + 0.6**2))


def test_ellipsoid_exits_lie_beyond_the_entries():
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    t, which, t_exit = ellipsoid_hits(dirs, np.array([10.0, 10.0]), np.array([[3.0, 0.0, 0.0]]),
                                      np.array([[0.5, 0.5, 0.5]]), np.zeros(1), exits=True)
    np.testing.assert_allclose([t[0], t_exit[0]], [2.5, 3.5])  # through the sphere's centre
    assert which[1] == -1 and np.isinf(t_exit[1])


def test_porous_obstacles_stop_part_of_their_rays_inside_and_let_the_rest_pass():
    grid = Grid.centered(12.0, 12.0, 0.15)
    pts = flat_scan(n_az=1440, n_el=80)
    g = np.full(grid.shape, -1.0, np.float32)
    solid = ObstacleParams(count=3, height_min=0.25, height_max=0.45, width_min=0.5, width_max=0.9)
    rocks, rock_cells = add_obstacles(pts, g, grid, np.random.default_rng(0), solid)
    both = ObstacleParams(count=3, height_min=0.25, height_max=0.45, width_min=0.5, width_max=0.9, bushes=2,
                          bush_height_min=1.0, bush_height_max=1.2, bush_width_min=1.2, bush_width_max=1.4,
                          bush_density=1.6)
    out, cells = add_obstacles(pts, g, grid, np.random.default_rng(0), both)
    assert (cells & rock_cells).sum() == rock_cells.sum() and cells.sum() > rock_cells.sum()  # rocks unchanged
    bush = np.any(out[:, :3] != rocks[:, :3], axis=1)  # points the bushes moved
    assert bush.sum() > 50
    r0, r1 = np.linalg.norm(pts[bush, :3], axis=1), np.linalg.norm(out[bush, :3], axis=1)
    assert np.all(r1 < r0)  # on their rays, short of their returns
    h = out[bush, 2] - GROUND
    assert h.min() >= 0.0 and h.max() <= 1.2 + 1e-3 and h.max() > 0.4  # inside the foliage (rays fall from 1 m)
    # Some rays pass through the foliage to the ground inside or behind the bush: cells of the bushes hold
    # returns at the ground as well as foliage points (a solid rock's cells hold only its surface).
    ix, iy, inside = grid.cell_index(out)
    flat = np.where(inside, ix * grid.ny + iy, -1)
    bush_cells = np.unique(flat[bush & inside])
    on_ground = np.isin(flat, bush_cells) & (np.abs(out[:, 2] - GROUND) < 1e-3)
    assert on_ground.sum() > 0.2 * bush.sum()
    again, _ = add_obstacles(pts, g, grid, np.random.default_rng(0), both)
    np.testing.assert_array_equal(again, out)  # seeded
