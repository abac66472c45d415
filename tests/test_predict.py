"""Per-scan predictors: the baselines on a pose-fused elevation map (`FusedElevationPredictor`)."""

from __future__ import annotations

import numpy as np
import pytest

from gsat.baselines.dem_trav import dem_trav_preset
from gsat.bev import Grid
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
