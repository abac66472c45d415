"""Per-scan predictors: the baselines on a pose-fused elevation map (`FusedElevationPredictor`)."""

from __future__ import annotations

import numpy as np
import pytest

from gsat.baselines.dem_trav import dem_trav_preset
from gsat.bev import Grid
from gsat.mapping import LocalMap
from gsat.predict import DemTravPredictor, FusedElevationPredictor

LOCAL = Grid.centered(8.0, 8.0, 0.15)  # the benchmark's local map: 53 x 53 cells
# a world extent whose 0.15 m cells coincide with the local grid's at a pose on the origin
WORLD = Grid(LOCAL.x_min - 40 * 0.15, LOCAL.y_min - 40 * 0.15, 0.3, 67, 67)


def ledge_scan(x_from: float, x_to: float, sensor_height: float = 0.75) -> np.ndarray:
    """Points (N, 3) of a levelled scan: ground at 0 m for x < 0, a 0.5 m ledge for x >= 0, seen over [x_from, x_to)."""
    xs = np.arange(x_from + 0.025, x_to, 0.05)
    ys = np.arange(-3.9, 3.9, 0.05)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    z = np.where(gx >= 0.0, 0.5, 0.0) - sensor_height
    return np.stack([gx.ravel(), gy.ravel(), z.ravel()], axis=1)


def pose_at(x: float, z: float = 0.75, yaw: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = (x, 0.0, z)
    return pose


def test_fused_baseline_sees_the_ledge_a_later_scan_shows_one_side_of():
    per_scan = DemTravPredictor(LOCAL, dem_trav_preset("husky"))
    fused = FusedElevationPredictor(DemTravPredictor(LOCAL, dem_trav_preset("husky")), WORLD)
    assert fused.name == "dem-trav" and fused.map_grid.resolution == pytest.approx(0.15)

    both = ledge_scan(-3.9, 3.9)  # scan 1 sees both sides of the ledge
    first = fused.predict_at(both, pose_at(0.0)).traversability
    np.testing.assert_allclose(first, per_scan.predict(both).traversability, atol=1e-5, equal_nan=True)

    upper = ledge_scan(0.0, 3.9)  # scan 2, from the same place, sees only the ledge's top
    alone = per_scan.predict(upper).traversability
    again = fused.predict_at(upper, pose_at(0.0)).traversability
    edge = (np.arange(LOCAL.nx) * 0.15 + LOCAL.x_min + 0.075)[:, None] * np.ones((1, LOCAL.ny))
    top_edge = (edge > 0.0) & (edge < 0.15)  # the ledge's first row of cells
    assert (alone[top_edge] > 0.9).all()  # flat on its own: the step's foot is not in this scan
    assert (again[top_edge] < 0.5).all()  # the fused map still holds the foot: a 0.5 m step, an obstacle
    assert np.isnan(again[edge < 0.0]).all()  # cells this scan did not see stay unknown
    np.testing.assert_array_equal(np.isfinite(again), np.isfinite(alone))

    fused.reset()  # a new mission: the foot is forgotten
    np.testing.assert_allclose(fused.predict_at(upper, pose_at(0.0)).traversability, alone, atol=1e-5,
                               equal_nan=True)


def test_fused_map_lives_in_the_world_frame():
    """The same ground seen from two poses (moved and turned) fuses into one map: heights relative to each sensor."""
    fused = FusedElevationPredictor(DemTravPredictor(LOCAL, dem_trav_preset("husky")), WORLD)
    fused.predict_at(ledge_scan(-3.9, 3.9), pose_at(0.0))
    # 1.5 m further along x, turned by 180 deg and 0.2 m higher: the ledge lies at local x = +1.5 m behind it
    moved = pose_at(1.5, z=0.95, yaw=np.pi)
    elev = fused.fused.local_elevation(LOCAL, moved)  # (53, 53) [m] relative to the moved sensor
    cx = np.arange(LOCAL.nx) * 0.15 + LOCAL.x_min + 0.075
    world_x = 1.5 - cx  # local x -> world x for a sensor turned by pi
    expect = np.where(world_x >= 0.0, 0.5, 0.0) - 0.95
    inside = (np.abs(world_x) < 3.8) & (np.abs(world_x) > 0.15)
    np.testing.assert_allclose(elev[inside, LOCAL.ny // 2], expect[inside], atol=1e-5)


def test_fused_predictor_needs_an_elevation_baseline():
    from gsat.sim.nav import BlindPredictor

    with pytest.raises(TypeError, match="fused elevation"):
        FusedElevationPredictor(BlindPredictor(LOCAL), WORLD)


def test_fused_lesta_on_one_scan_is_lesta_on_that_scan():
    from gsat.baselines.lesta import build_lesta_model, lesta_preset
    from gsat.predict import LestaPredictor

    params = lesta_preset("husky")
    lesta = LestaPredictor(build_lesta_model(params).eval(), params, LOCAL)
    scan = ledge_scan(-3.9, 3.9)
    fused = FusedElevationPredictor(lesta, WORLD).predict_at(scan, pose_at(0.0)).traversability
    alone = lesta.predict(scan).traversability
    assert np.isfinite(alone).sum() > 1000
    np.testing.assert_allclose(fused, alone, atol=1e-5, equal_nan=True)


def _local_map(tau, normal, anomaly):
    from gsat.mapping import LocalMap

    grid = Grid.centered(0.3, 0.3, 0.15)  # 2 x 2
    f = np.float32
    tau, normal, anomaly = (np.asarray(a, f).reshape(2, 2) for a in (tau, normal, anomaly))
    known = np.isfinite(tau)
    return LocalMap(grid, tau, anomaly, normal, np.where(known, 0.1, np.nan).astype(f), known)


def test_average_maps_means_tau_and_anomaly_and_votes_normal():
    from gsat.predict import average_maps

    nan = np.nan
    a = _local_map([0.2, 0.9, nan, 0.4], [0, 1, nan, 1], [2.0, 0.5, nan, 1.0])
    b = _local_map([0.6, 0.7, nan, nan], [1, 1, nan, nan], [1.0, 0.3, nan, nan])
    c = _local_map([0.1, 0.8, nan, 0.8], [0, 0, nan, 0], [3.0, 1.2, nan, 0.6])
    m = average_maps([a, b, c])
    np.testing.assert_allclose(m.traversability.ravel(), [0.3, 0.8, nan, 0.6], rtol=1e-6)
    np.testing.assert_allclose(m.anomaly.ravel(), [2.0, 2.0 / 3.0, nan, 0.8], rtol=1e-6)
    # normal where the mean d / r is <= 1, whatever the members' own votes (cell 1: 2 of 3 normal, mean 0.67)
    np.testing.assert_array_equal(m.normal.ravel(), [0.0, 1.0, nan, 1.0])
    m2 = average_maps([a, _local_map([0.5, 0.5, nan, 0.5], [1, 1, nan, 1], [0.9, 0.9, nan, 1.3])])
    np.testing.assert_array_equal(m2.normal.ravel(), [0.0, 1.0, nan, 0.0])  # (2.0+0.9)/2, (0.5+0.9)/2, (1+1.3)/2
    np.testing.assert_array_equal(m.observed.ravel(), [True, True, False, True])


def test_ensemble_predictor_is_the_mean_of_its_members():
    from gsat.bench import fresh_predictor
    from gsat.export import synthetic_scan
    from gsat.predict import EnsemblePredictor

    grid = Grid.centered(6.0, 6.0, 0.15)
    members = [fresh_predictor(grid, seed) for seed in (0, 1, 2)]
    scan = synthetic_scan(seed=3, n_ground=20_000, max_range=5.0)
    ens = EnsemblePredictor(members)
    assert ens.shared  # alike members pillarize the scan once
    got = ens.predict(scan)
    maps = [m.predict(scan) for m in members]
    known = np.isfinite(maps[0].traversability)
    assert known.sum() > 200 and all((np.isfinite(m.traversability) == known).all() for m in maps)
    np.testing.assert_allclose(got.traversability[known], np.mean([m.traversability[known] for m in maps], axis=0),
                               rtol=1e-6)
    assert np.isnan(got.traversability[~known]).all()
    spread = np.ptp([m.traversability[known] for m in maps], axis=0)
    assert spread.max() > 1e-3  # the members differ, so the mean is a real average
    # members that pillarize differently still average (each pillarizes for itself)
    members[1].permeability = True
    assert not EnsemblePredictor(members).shared


def test_ensemble_predictor_rejects_mixed_grids_and_one_member():
    from gsat.bench import fresh_predictor
    from gsat.predict import EnsemblePredictor, checkpoint_paths

    a, b = fresh_predictor(Grid.centered(6.0, 6.0, 0.15)), fresh_predictor(Grid.centered(4.5, 4.5, 0.15))
    with pytest.raises(ValueError, match="different grids"):
        EnsemblePredictor([a, b])
    with pytest.raises(ValueError, match="at least 2"):
        EnsemblePredictor([a])
    assert [p.name for p in checkpoint_paths("runs/a/best.pt, runs/b/best.pt,")] == ["best.pt", "best.pt"]
    with pytest.raises(ValueError, match="no checkpoint"):
        checkpoint_paths(" , ")


def test_slope_gate_blocks_only_observed_steep_cells_and_passes_reset_on():
    from gsat.predict import SlopeGatedPredictor

    class Flat:  # a method that calls every observed cell free and counts its resets
        name, grid, resets = "flat", LOCAL, 0

        def predict(self, points):
            from gsat.mapping import elevation_layer

            elev, observed = elevation_layer(points, self.grid)
            t = np.where(observed, 1.0, np.nan).astype(np.float32)
            return LocalMap(self.grid, t, 1 - t, t.copy(), elev, observed)

        def reset(self):
            self.resets += 1

    xs = np.arange(-3.975, 3.975, 0.05)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    z = np.where(gx > 2.5, np.tan(np.radians(35.0)) * (gx - 2.5), 0.0) - 0.75  # a 35 deg bank from x = 2.5 m
    scan = np.stack([gx.ravel(), gy.ravel(), z.ravel()], axis=1)
    inner = Flat()
    gated = SlopeGatedPredictor(inner, 29.0)
    assert gated.name == "flat" and gated.grid is LOCAL
    lm = gated.predict_at(scan, pose_at(0.0))
    cx, _ = LOCAL.cell_centers()
    blocked = lm.traversability == 0.0  # (nx, ny)
    assert blocked[cx > 3.0].mean() > 0.5  # on the bank within the range band
    assert not blocked[cx < 2.0].any()  # flat ground and the foot of the bank stay free
    assert gated.gated == int(blocked.sum()) and np.array_equal(lm.observed, inner.predict(scan).observed)
    gated.reset()
    assert inner.resets == 1
    with pytest.raises(ValueError, match="limit 95.0 deg"):
        SlopeGatedPredictor(inner, 95.0)
    with pytest.raises(ValueError, match="r_min 3.0 < r_max 2.0"):
        SlopeGatedPredictor(inner, 29.0, r_min=3.0, r_max=2.0)
