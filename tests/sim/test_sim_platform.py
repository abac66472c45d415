"""Platform tracking model and ground-truth tau: per-platform statistics and known answers."""

from __future__ import annotations

import numpy as np
import pytest

from gsat.bev import Grid
from gsat.sim.config import legged_defaults, wheeled_defaults
from gsat.sim.platform import PlatformModel, terrain_factors
from gsat.sim.terrain import cell_centres
from gsat.sim.world import build_world
from gsat.supervision import tau_from_velocity

PERFECT = float(tau_from_velocity([1.0, 0.0], [1.0, 0.0])[0])  # 0.982


@pytest.fixture(scope="module")
def hill():
    """A small hill world (low bushes beside the trail, high bushes, rocks, slopes)."""
    return build_world("hill", 2, overrides=["world.size=60"])


def _cells_xy(w, mask: np.ndarray) -> np.ndarray:
    X, Y = cell_centres(w.grid)
    return np.c_[X[mask], Y[mask]]


def test_legged_walks_through_low_bushes(hill):
    low = hill.rasters["veg_kind"] == 2
    assert low.sum() > 100
    assert np.median(hill.rasters["gt_legged"][low]) >= 0.7
    taus = hill.models["legged"].tau_samples(_cells_xy(hill, low), np.random.default_rng(0))
    assert np.median(taus) >= 0.7


def test_wheeled_is_stuck_in_bushes(hill):
    bush = np.isin(hill.rasters["veg_kind"], (2, 3))
    assert np.median(hill.rasters["gt_wheeled"][bush]) <= 0.3
    taus = hill.models["wheeled"].tau_samples(_cells_xy(hill, bush), np.random.default_rng(0))
    assert np.median(taus) <= 0.3


def test_nobody_enters_high_bushes_or_solid_objects(hill):
    r = hill.rasters
    for name in ("wheeled", "legged"):
        assert (r[f"gt_{name}"][r["veg_kind"] == 3] == 0).all()
        assert (r[f"gt_{name}"][r["obstacle_height"] > 0.5] == 0).all()


def test_legged_copes_better_with_terrain(hill):
    r = hill.rasters
    free = (r["veg_kind"] <= 1) & (r["obstacle_height"] == 0)
    assert r["gt_legged"][free].mean() > r["gt_wheeled"][free].mean() + 0.05
    assert (r["gt_wheeled"][free] == 0).mean() > (r["gt_legged"][free] == 0).mean()


def _flat_factors(n: int = 80, slope: float = 0.0, rho: float = 0.0):
    g = Grid(-n / 10, -n / 10, 0.2, n, n)
    X, _ = cell_centres(g)
    h = slope * X
    z = np.zeros((n, n))
    f = terrain_factors(g, h, np.full((n, n), 1, np.uint8), z, np.zeros((n, n), np.uint8), z)
    f.rho[:] = rho
    return f


def test_perfect_tracking_on_flat_ground():
    for cfg in (wheeled_defaults(), legged_defaults()):
        m = PlatformModel("x", cfg, _flat_factors())
        gt = m.gt_raster()
        np.testing.assert_allclose(gt[20:-20, 20:-20], PERFECT, atol=1e-6)
        eta, slip = m.efficiency(0.0, 0.0, 0.3)
        assert eta == pytest.approx(1.0) and slip == pytest.approx(0.0, abs=1e-9)


def test_slope_along_the_heading_slows_uphill_more_than_downhill():
    cfg = wheeled_defaults()
    m = PlatformModel("wheeled", cfg, _flat_factors(slope=np.tan(np.radians(15.0))))
    up, _ = m.efficiency(0.0, 0.0, 0.0)  # +x is uphill
    down, _ = m.efficiency(0.0, 0.0, np.pi)
    across, slip = m.efficiency(0.0, 0.0, np.pi / 2)
    expected_up = 1 - (15 - cfg.slope_free_deg) / (cfg.slope_stop_deg - cfg.slope_free_deg)
    assert up == pytest.approx(expected_up, abs=0.02)
    assert up < down <= 1.0 and across == pytest.approx(1.0, abs=1e-3)
    assert slip == pytest.approx(cfg.side_slip * np.sin(np.radians(15.0)), abs=0.01)  # slides downhill (-y)


def test_roughness_hurts_the_wheeled_platform_more():
    rho = 0.03
    w = PlatformModel("wheeled", wheeled_defaults(), _flat_factors(rho=rho)).static_eta[40, 40]
    leg = PlatformModel("legged", legged_defaults(), _flat_factors(rho=rho)).static_eta[40, 40]
    assert w == pytest.approx(1 / (1 + (rho / wheeled_defaults().roughness_scale) ** 2))
    assert w < leg


def test_measured_velocity_noise_is_seeded():
    m = PlatformModel("legged", legged_defaults(), _flat_factors())
    cmd = np.array([1.0, 0.0, 0.2])
    a = m.measured(cmd, 0.0, 0.0, 0.0, 0.35, np.random.default_rng(3))
    b = m.measured(cmd, 0.0, 0.0, 0.0, 0.35, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert abs(a[0] - 1.0) < 0.25 and abs(a[2] - 0.2) < 0.2


@pytest.mark.parametrize(
    ("height", "legged_ok", "wheeled_ok"), [(0.06, True, True), (0.15, True, False), (0.25, False, False)]
)
def test_steps_legged_climbs_higher_ones(height, legged_ok, wheeled_ok):
    n = 80
    g = Grid(-8.0, -8.0, 0.2, n, n)
    X, _ = cell_centres(g)
    h = np.where(X > 0.0, height, 0.0)  # a straight step across the grid
    z = np.zeros((n, n))
    f = terrain_factors(g, h, np.full((n, n), 1, np.uint8), z, np.zeros((n, n), np.uint8), z)
    edge = (slice(39, 41), slice(20, 60))  # the cells beside the step
    for cfg, ok in ((legged_defaults(), legged_ok), (wheeled_defaults(), wheeled_ok)):
        gt = PlatformModel("x", cfg, f).gt_raster()
        assert (gt[edge] > 0).all() == ok, (cfg.max_step, height)
        assert gt[10, 40] == pytest.approx(PERFECT, abs=1e-6)  # flat ground away from the step


def test_slide_near_the_limit_takes_the_tracking_down_in_every_heading():
    import dataclasses

    from gsat.sim.config import husky_defaults

    off = husky_defaults()
    assert off.slide_gain == 0.0  # off unless a platform sets it
    cfg = dataclasses.replace(off, slide_onset_deg=22.0, slide_gain=1.0)  # the setting measured in docs/results.md
    headings = np.radians([0.0, 45.0, 90.0, 135.0, 180.0])

    def taus(c, deg):
        m = PlatformModel("husky", c, _flat_factors(slope=np.tan(np.radians(deg))))
        eta, slip = m.slope_terms(np.full(5, np.tan(np.radians(deg))), np.zeros(5), headings)
        return tau_from_velocity(np.c_[np.ones(5), np.zeros(5)], np.c_[eta, slip])

    below = np.radians(cfg.slide_onset_deg - 1.0)
    np.testing.assert_allclose(taus(cfg, np.degrees(below)), taus(off, np.degrees(below)))  # no slide below the onset
    assert taus(off, 26.0)[2] > 0.9  # without the slide the Husky tracks across a 26 deg slope
    assert taus(cfg, 26.0).max() < 0.1  # with it no heading tracks there
    m = PlatformModel("husky", cfg, _flat_factors(slope=np.tan(np.radians(26.0))))
    _, slip = m.efficiency(0.0, 0.0, np.pi / 2)  # across the slope, ground rising to the right (+x)
    share = ((26.0 - cfg.slide_onset_deg) / (cfg.max_slope_deg - cfg.slide_onset_deg)) ** 2
    assert slip == pytest.approx(cfg.side_slip * np.sin(np.radians(26.0)) + cfg.slide_gain * share, abs=0.02)
    with pytest.raises(ValueError, match="slide_onset_deg 27.0 must lie in"):
        PlatformModel("husky", dataclasses.replace(cfg, slide_onset_deg=27.0), _flat_factors())
