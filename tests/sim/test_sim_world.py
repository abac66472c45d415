"""Simulator worlds: determinism, preset contents, overrides, rasters and world.npz."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from gsat.config import ConfigError
from gsat.sim.config import PRESET_CLASSES, PRESETS, sim_config
from gsat.sim.io import load_npz, save_npz
from gsat.sim.world import build_world

SMALL = ["world.size=50"]


@pytest.fixture(scope="module")
def worlds():
    """One small world per preset (seed 3)."""
    return {p: build_world(p, 3, overrides=SMALL) for p in PRESETS}


def test_world_is_identical_for_identical_arguments(worlds):
    again = build_world("trail", 3, overrides=SMALL)
    assert again.digest() == worlds["trail"].digest()
    other = build_world("trail", 4, overrides=SMALL)
    assert other.digest() != worlds["trail"].digest()


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_contains_its_classes(worlds, preset):
    w = worlds[preset]
    mesh_classes = set(np.unique(w.mesh.cls).tolist())
    raster_classes = set(np.unique(w.rasters["classes"]).tolist())
    missing = set(PRESET_CLASSES[preset]) - mesh_classes
    assert not missing, f"{preset}: mesh lacks classes {sorted(missing)}"
    # Surfaces and object footprints appear in the class raster too (poles may be thinner than a cell).
    assert set(PRESET_CLASSES[preset]) - {5} <= raster_classes | {5}
    # Every object instance is unique and instance 0 is the terrain only.
    inst = w.objects["instance"]
    assert len(np.unique(inst)) == len(inst) and inst.min() >= 1
    assert set(np.unique(w.mesh.instance[w.mesh.instance > 0]).tolist()) <= set(inst.tolist())


def test_terrain_shapes_and_ranges(worlds):
    for preset, w in worlds.items():
        r = w.rasters
        shape = (w.grid.nx, w.grid.ny)
        assert w.grid.nx == 250 and w.grid.resolution == pytest.approx(0.2)
        for key in ("height", "classes", "surface", "veg_height", "veg_kind", "gt_wheeled", "gt_legged"):
            assert r[key].shape == shape, key
        assert set(np.unique(r["surface"]).tolist()) <= {1, 3, 10, 23, 31, 33}
        grass = r["grass_height"][r["surface"] == 3]
        assert grass.min() >= 0.05 - 1e-6 and grass.max() <= 0.3 + 1e-6, preset
        for key in ("gt_wheeled", "gt_legged"):
            assert 0.0 <= r[key].min() and r[key].max() <= 0.99
        hw = np.concatenate([t.half_width for t in w.terrain.trails])
        assert hw.min() >= 1.0 - 1e-6 and hw.max() <= 2.0 + 1e-6  # bands 2-4 m wide
        low = r["veg_kind"] == 2
        if low.any():
            assert r["veg_height"][low].max() < 0.6


def test_hill_preset_has_steep_slopes():
    w = build_world("hill", 1, overrides=["world.size=80"])
    gx, gy = np.gradient(w.rasters["height"].astype(np.float64), w.grid.resolution)
    slope = np.degrees(np.arctan(np.hypot(gx, gy)))
    assert 20.0 <= np.percentile(slope, 99) <= 40.0
    assert np.median(slope[w.rasters["on_trail"]]) < 12.0  # trails stay drivable


def test_overrides_are_typed_and_checked():
    cfg = sim_config("hill", ["terrain.hill_amplitude=3.0", "world.size=80", "platform.max_step=0.25"], "legged")
    assert cfg.terrain.hill_amplitude == 3.0 and cfg.world.size == 80.0
    assert cfg.legged.max_step == 0.25 and cfg.wheeled.max_step != 0.25
    assert sim_config("park", {"objects.trees": 5}).objects.trees == 5
    with pytest.raises(ConfigError, match="unknown key"):
        sim_config("trail", ["terrain.no_such_key=1"])
    with pytest.raises(ConfigError, match="unknown section"):
        sim_config("trail", ["nosection.size=1"])
    with pytest.raises(ConfigError, match="expected a number"):
        sim_config("trail", ["world.size=big"])
    with pytest.raises(ConfigError, match="preset"):
        sim_config("moon")
    with pytest.raises(ConfigError, match=r"drive.bush_goal_share: must lie in \[0, 1\]"):
        sim_config("hill", ["drive.bush_goal_share=1.5"])
    with pytest.raises(ConfigError, match=r"legged.slide_onset_deg: 40.0 must lie in \[0, max_slope_deg"):
        sim_config("hill", ["platform.slide_gain=1.0", "platform.slide_onset_deg=40"], "legged")
    sliding = sim_config("hill", ["platform.slide_gain=1.0", "platform.slide_onset_deg=20"], "legged")
    assert sliding.legged.slide_gain == 1.0 and sliding.wheeled.slide_gain == 0.0


def test_world_npz_is_reproducible(worlds, tmp_path):
    arrays = worlds["park"].npz_arrays()
    a = save_npz(tmp_path / "a.npz", arrays)
    b = save_npz(tmp_path / "b.npz", arrays)
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()
    back = load_npz(a)
    assert back["resolution"].shape == () and float(back["resolution"]) == pytest.approx(0.2)
    np.testing.assert_allclose(back["origin"], [-25.0, -25.0])
    np.testing.assert_array_equal(back["gt_legged"], arrays["gt_legged"])
    assert str(back["meta_preset"]) == "park"
