"""Ray permeability: a hand-counted cell, invariances, and a solid box against foliage on cast rays."""

import numpy as np
import pytest

from gsat.bev import Grid, pillar_points
from gsat.permeability import ray_permeability

GRID = Grid(-4.0, -4.0, 0.5, 16, 16)  # 0.5 m cells, the sensor at a cell corner


def _perm_of_cell(points: np.ndarray, grid: Grid, xy: tuple[float, float]) -> float:
    pp = pillar_points(points, grid, permeability=True)
    ix, iy, _ = grid.cell_index(np.float32([[xy[0], xy[1], 0.0]]))
    hit = (pp.coords[:, 0] == ix[0]) & (pp.coords[:, 1] == iy[0])
    assert hit.sum() == 1
    return float(pp.permeability[hit][0])


def test_a_hand_counted_cell():
    # The cell centred at (2.25, 0.25) holds points at z -1.0 (its lowest), -0.7 and -0.5 (its top): two end in
    # its band (-0.95, -0.5) (the floor 0.05 m above the lowest point). Rays to (4.5, 0.5, z) cross the
    # centre's range at half their height z / 2.
    cell = [(2.25, 0.25, -1.0), (2.25, 0.25, -0.7), (2.2, 0.3, -0.5)]
    through = [(4.5, 0.5, -1.5)] * 3  # at -0.75: in the band, 3 passes
    below, above = (4.5, 0.5, -2.2), (4.5, 0.5, 0.4)  # at -1.1 and 0.2: under and over the band
    elsewhere = (4.5, -3.0, -1.5)  # another azimuth
    short = (2.3, 0.25, -0.8)  # ends inside the cell: an end, not a pass
    far = (9.0, 1.0, -3.0)  # outside the grid and below the crop, still a ray: at -0.75, a pass
    pts = np.float32(cell + through + [below, above, elsewhere, short, far])
    assert _perm_of_cell(pts, GRID, (2.25, 0.25)) == pytest.approx(4 / (4 + 3))


def test_flat_ground_and_empty_scans_are_zero():
    xy = np.random.default_rng(0).uniform(-3.9, 3.9, (4000, 2))
    flat = np.c_[xy, np.full(len(xy), -1.0)].astype(np.float32)
    pp = pillar_points(flat, GRID, permeability=True)
    assert pp.permeability.shape == pp.counts.shape and not pp.permeability.any()
    empty = pillar_points(np.zeros((0, 3), np.float32), GRID, permeability=True)
    assert empty.permeability.shape == (0,) and empty.n_features == 8
    assert ray_permeability(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0),
                            GRID).shape == (0,)


def test_invariant_to_point_order_and_a_quarter_turn():
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-3.9, 3.9, (6000, 2)), rng.uniform(-1.2, 0.2, 6000)].astype(np.float32)
    pp = pillar_points(pts, GRID, permeability=True)
    assert (pp.permeability > 0).sum() > 30
    np.testing.assert_array_equal(pillar_points(pts[rng.permutation(len(pts))], GRID, permeability=True)
                                  .permeability, pp.permeability)
    turned = np.c_[-pts[:, 1], pts[:, 0], pts[:, 2]]  # (x, y) -> (-y, x): cells map onto cells
    pt = pillar_points(turned, GRID, permeability=True)
    by_cell = dict(zip(map(tuple, pt.coords.tolist()), pt.permeability, strict=True))
    want = [by_cell[(GRID.nx - 1 - iy, ix)] for ix, iy in pp.coords.tolist()]
    np.testing.assert_allclose(want, pp.permeability, atol=1e-6)


def _cast(ground: float = -1.0) -> np.ndarray:
    """Returns (N, 3) [m] of a ring LiDAR at the origin over flat ground, a solid box at +x and foliage at +y."""
    el = np.deg2rad(np.linspace(-40, -2, 64))
    az = np.deg2rad(np.arange(0, 360, 0.25))
    el, az = (a.ravel() for a in np.meshgrid(el, az, indexing="ij"))
    d = np.c_[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]  # (N, 3) unit rays
    t = (ground / d[:, 2])  # ground return
    lo, hi = np.array([-0.4, -0.4, ground]), np.array([0.4, 0.4, ground + 0.45])  # a 0.8 m cube, 0.45 m tall

    def entry(centre):  # ray-box slabs: entry and exit distance [m], inf when missed
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (centre + lo - 0) / d, (centre + hi) / d
        t0, t1 = np.minimum(a, b).max(axis=1), np.maximum(a, b).min(axis=1)
        return np.where((t1 > t0) & (t1 > 0), t0, np.inf), t1

    rock_in, _ = entry(np.array([2.75, 0.25, 0.0]))
    t = np.minimum(t, rock_in)  # the rock stops every ray that meets it
    bush_in, bush_out = entry(np.array([0.25, 2.75, 0.0]))
    rng = np.random.default_rng(2)
    stop = np.isfinite(bush_in) & (rng.random(len(d)) < 0.25)  # foliage stops a quarter of the rays
    span = np.where(stop, bush_out - bush_in, 0.0)
    depth = np.where(stop, bush_in, np.inf) + rng.random(len(d)) * span
    t = np.where(stop & (depth < t), depth, t)
    return (d * t[:, None]).astype(np.float32)


def test_a_solid_box_stops_the_rays_foliage_lets_them_through():
    pts = _cast()
    rock = _perm_of_cell(pts, GRID, (2.25, 0.25))  # the cell of the rock's front face and the ground before it
    bush = _perm_of_cell(pts, GRID, (0.25, 2.75))
    assert rock < 0.2 and bush > 0.6, (rock, bush)
    ix, iy, _ = GRID.cell_index(pts)
    face = pts[(ix == 12) & (iy == 8), 2]  # the rock's cell: the face rises 0.45 m above the ground before it
    assert face.max() - face.min() > 0.4


def test_non_finite_rays_and_rays_on_the_sensor_axis_are_skipped():
    cell = [(2.25, 0.25, -1.0), (2.25, 0.25, -0.7), (2.2, 0.3, -0.5)]
    through = [(4.5, 0.5, -1.5)] * 3
    pts = np.float32(cell + through)
    junk = np.float32([(np.nan, 1.0, -1.0), (np.inf, 0.0, -1.0), (4.5, 0.5, np.nan), (0.0, 0.0, -1.0),
                       (4.5, -np.inf, -1.5)])
    pp = pillar_points(pts, GRID, permeability=True)
    ix, iy, _ = GRID.cell_index(np.float32([[2.25, 0.25, 0.0]]))
    row = np.flatnonzero((pp.coords[:, 0] == ix[0]) & (pp.coords[:, 1] == iy[0]))
    low, top, ends = np.float32([-1.0]), np.float32([-0.5]), np.int64([2])
    cells = pp.cell_index()[row]
    clean = ray_permeability(pts, cells, low, top, ends, GRID)
    dirty = ray_permeability(np.concatenate([junk[:2], pts, junk[2:]]), cells, low, top, ends, GRID)
    assert clean[0] == pytest.approx(3 / 5) and dirty[0] == clean[0]
