"""Simulated Ouster LiDAR: beam table, RELLIS-3D organization, no-returns, porous vegetation."""

from __future__ import annotations

import numpy as np
import pytest

from gsat.sim.config import LidarConfig
from gsat.sim.lidar import (
    OS1_64_AZIMUTH,
    OS1_64_ELEVATION,
    Raycaster,
    sensor_model,
    simulate_scan,
    trace,
)
from gsat.sim.shapes import box, place, sphere
from gsat.sim.terrain import bilinear
from gsat.sim.world import WorldMesh, build_world


@pytest.fixture(scope="module")
def world():
    """A small trail world and its ray caster."""
    w = build_world("trail", 5, overrides=["world.size=50"])
    return w, Raycaster(w.mesh)


def _sensor_pose(w, index: int = 0, height: float = 0.6) -> np.ndarray:
    p = w.terrain.trails[0].points[index]
    pose = np.eye(4)
    pose[:3, 3] = [p[0], p[1], bilinear(w.grid, w.terrain.height, p[None])[0] + height]
    return pose


def _angles(points: np.ndarray, columns: int, beams: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Elevation, azimuth [deg] (W, B) and the return mask of an organized scan."""
    p = points.reshape(columns, beams, 4).astype(np.float64)
    valid = ~(p[..., :3] == 0).all(-1)
    r = np.linalg.norm(p[..., :3], axis=-1)
    el = np.degrees(np.arcsin(np.where(valid, p[..., 2] / np.maximum(r, 1e-9), np.nan)))
    az = np.degrees(np.arctan2(p[..., 1], p[..., 0]))
    return el, az, valid


def test_beam_table_matches_real_rellis_scan(rellis_scan):
    pts = np.fromfile(rellis_scan[0], dtype="<f4").reshape(-1, 4)
    el, az, valid = _angles(pts, 2048, 64)
    r = np.linalg.norm(pts[:, :3].reshape(2048, 64, 3), axis=-1)
    far = valid & (r > 5)
    np.testing.assert_allclose(np.nanmedian(np.where(far, el, np.nan), axis=0), OS1_64_ELEVATION, atol=0.01)
    nominal = -360.0 * np.arange(2048)[:, None] / 2048
    off = (az - nominal + 180) % 360 - 180
    np.testing.assert_allclose(np.nanmedian(np.where(far, off, np.nan), axis=0), OS1_64_AZIMUTH, atol=0.01)
    assert OS1_64_ELEVATION[0] == pytest.approx(17.0, abs=0.05)
    assert OS1_64_ELEVATION[-1] == pytest.approx(-16.4, abs=0.05)


@pytest.mark.parametrize(("lidar", "columns"), [("os1-64", 1024), ("os1-64", 2048), ("os1-32", 1024)])
def test_scan_is_organized_like_rellis(world, lidar, columns):
    w, caster = world
    sensor = sensor_model(lidar, columns)
    pose = _sensor_pose(w)
    scan = simulate_scan(caster, sensor, pose, None, LidarConfig(), np.random.default_rng(0))
    n = columns * sensor.beams
    assert scan.points.shape == (n, 4) and scan.points.dtype == np.float32
    assert scan.labels.shape == (n,) and scan.labels.dtype == np.uint32
    el, az, valid = _angles(scan.points, columns, sensor.beams)
    assert 0.3 < valid.mean() < 0.95
    # Every return lies exactly on its beam's cone and column's azimuth (noise is along the ray).
    expected_el = np.broadcast_to(sensor.elevation_deg, el.shape)
    np.testing.assert_allclose(el[valid], expected_el[valid], atol=1e-3)
    expected_az = -360.0 * np.arange(columns)[:, None] / columns + sensor.azimuth_offset_deg[None, :]
    d_az = (az - expected_az + 180) % 360 - 180
    np.testing.assert_allclose(d_az[valid], 0.0, atol=1e-3)
    # No-return convention: exactly (0, 0, 0, 0) with label 0; every return has a class.
    flat_valid = valid.reshape(-1)
    assert (scan.points[~flat_valid] == 0).all()
    assert (scan.labels[~flat_valid] == 0).all()
    assert ((scan.labels[flat_valid] & 0xFFFF) > 0).all()
    r = np.linalg.norm(scan.points[flat_valid, :3], axis=1)
    assert r.min() >= 0.8 and r.max() <= 120.0
    inten = scan.points[flat_valid, 3]
    assert inten.min() > 0 and np.median(inten) < 0.02  # raw / 65535 like RELLIS-3D


def test_os1_32_beams():
    s = sensor_model("os1-32", 1024)
    assert s.beams == 32 and s.elevation_deg[0] == pytest.approx(15.9) and s.elevation_deg[-1] == pytest.approx(-16.9)
    with pytest.raises(ValueError):
        sensor_model("vlp-16")


def test_scan_is_seeded(world):
    w, caster = world
    s = sensor_model("os1-64", 1024)
    pose = _sensor_pose(w, 200)
    a = simulate_scan(caster, s, pose, None, LidarConfig(), np.random.default_rng(7))
    b = simulate_scan(caster, s, pose, None, LidarConfig(), np.random.default_rng(7))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)


def test_scan_does_not_depend_on_the_cast_threads(world):
    w, one = world
    s = sensor_model("os1-64", 1024)
    pose = _sensor_pose(w, 200)
    a = simulate_scan(Raycaster(w.mesh, threads=1), s, pose, None, LidarConfig(), np.random.default_rng(3))
    for threads in (2, 3):
        caster = Raycaster(w.mesh, threads=threads)
        assert caster.threads == threads
        b = simulate_scan(caster, s, pose, None, LidarConfig(), np.random.default_rng(3))
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.labels, b.labels)
    rng = np.random.default_rng(0)
    org = np.repeat(pose[:3, 3][None], 9001, axis=0) - one.origin  # an odd count: unequal shares
    dirs = rng.normal(size=(9001, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    reach = np.full(9001, 30.0, np.float32)
    t1, f1, c1 = Raycaster(w.mesh, threads=1).hit_with_cos(org, dirs, reach)
    t3, f3, c3 = Raycaster(w.mesh, threads=3).hit_with_cos(org, dirs, reach)
    np.testing.assert_array_equal(t1, t3)
    np.testing.assert_array_equal(f1, f3)
    np.testing.assert_array_equal(c1, c3)
    np.testing.assert_array_equal(reach, 30.0)  # the caller's distances are not overwritten
    assert np.isfinite(t1).any() and (f1 >= 0).any()
    with pytest.raises(ValueError, match="threads"):
        Raycaster(w.mesh, threads=0)


def _mesh(parts: list[tuple[np.ndarray, np.ndarray, int, float, float]]) -> WorldMesh:
    """WorldMesh from (vertices, faces, class, density, layer) parts."""
    verts, faces, cls, dens, layer, base = [], [], [], [], [], 0
    for v, f, c, d, lay in parts:
        verts.append(v)
        faces.append(f + base)
        cls.append(np.full(len(f), c, np.uint8))
        dens.append(np.full(len(f), d, np.float32))
        layer.append(np.full(len(f), lay, np.float32))
        base += len(v)
    return WorldMesh(
        np.concatenate(verts).astype(np.float32),
        np.concatenate(faces).astype(np.int32),
        np.concatenate(cls),
        np.zeros(sum(len(f) for f in faces), np.uint32),
        np.concatenate(dens),
        np.concatenate(layer),
        layer_density=2.5,
    )


def _plane(z: float = 0.0, half: float = 50.0):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_rays_reach_behind_a_low_bush():
    # A bush blob (radius 0.5 m, density 1.3 / m) at 5 m, a wall behind it at 8 m.
    v, f = sphere(2)
    bush = place((v, f), np.array([[0.5, 0.5, 0.5]]), np.array([[5.0, 0.0, 0.5]])).flat()[:2]
    wall = place(box(), np.array([[0.2, 6.0, 3.0]]), np.array([[8.1, 0.0, 1.5]])).flat()[:2]
    mesh = _mesh([(*_plane(), 1, 0.0, 0.0), (*bush, 19, 1.3, 0.0), (*wall, 12, 0.0, 0.0)])
    caster = Raycaster(mesh)
    n = 20000
    origins = np.tile([0.0, 0.0, 0.5], (n, 1))
    dirs = np.tile([1.0, 0.0, 0.0], (n, 1))
    t, face, _ = trace(caster, origins, dirs, 120.0, 4, np.random.default_rng(0))
    cls = mesh.cls[face]
    through = np.mean(cls == 12)
    # Beer-Lambert through the 1 m chord: exp(-1.3) ~ 0.27 reach the wall.
    assert through == pytest.approx(np.exp(-1.3 * 0.99), abs=0.03)
    inside = cls == 19
    assert inside.mean() > 0.6
    assert t[inside].min() >= 4.49 and t[inside].max() <= 5.51  # returns from inside the blob
    np.testing.assert_allclose(t[cls == 12], 8.0, atol=1e-3)


def test_rays_reach_the_ground_under_grass():
    layer = 0.05
    mesh = _mesh([(*_plane(), 3, 0.0, layer)])
    caster = Raycaster(mesh)
    n = 20000
    el = np.radians(-10.0)
    origins = np.tile([0.0, 0.0, 1.0], (n, 1))
    dirs = np.tile([np.cos(el), 0.0, np.sin(el)], (n, 1))
    t, face, _ = trace(caster, origins, dirs, 120.0, 4, np.random.default_rng(0))
    assert (face >= 0).all()
    z = 1.0 + t * np.sin(el)
    ground = np.abs(z) < 1e-3
    chord = layer / np.sin(-el)
    assert ground.mean() == pytest.approx(np.exp(-2.5 * chord), abs=0.03)
    assert z.max() <= layer + 1e-3 and z[~ground].min() > 0  # the rest scatter inside the layer


def test_motion_distortion_moves_the_origin_per_column():
    # A wall 10 m ahead; the sensor moves 1 m towards it during the sweep.
    wall = place(box(), np.array([[0.2, 40.0, 20.0]]), np.array([[10.1, 0.0, 0.0]])).flat()[:2]
    caster = Raycaster(_mesh([(*wall, 12, 0.0, 0.0)]))
    s = sensor_model("os1-64", 1024)
    pose0, pose1 = np.eye(4), np.eye(4)
    pose1[0, 3] = 1.0
    cfg = LidarConfig(range_noise=0.0, dropout=0.0, far_dropout=0.0, grazing_dropout=0.0)
    scan = simulate_scan(caster, s, pose0, pose1, cfg, np.random.default_rng(1))
    pts = scan.points.reshape(1024, 64, 4)
    beam = int(np.argmin(np.abs(s.elevation_deg)))  # the most horizontal beam
    first, last = pts[0, beam], pts[-1, beam]
    cos0 = np.cos(np.radians(s.elevation_deg[beam])) * np.cos(np.radians(s.azimuth_offset_deg[beam]))
    assert first[0] == pytest.approx(10.0, abs=1e-3) and abs(first[0] / cos0 - np.linalg.norm(first[:3])) < 1e-3
    assert last[0] == pytest.approx(10.0 - 1.0 * 1023 / 1024, abs=0.02)  # fired near the end of the sweep
    still = simulate_scan(caster, s, pose0, None, cfg, np.random.default_rng(1))
    assert still.points.reshape(1024, 64, 4)[-1, beam, 0] == pytest.approx(10.0, abs=1e-3)


def test_slerp_rotations_is_scipys_slerp():
    from scipy.spatial.transform import Rotation, Slerp

    from gsat.sim.lidar import slerp_rotations

    rng = np.random.default_rng(0)
    s = np.arange(512) / 512
    for i, step in enumerate([0.3, 1e-7, 0.0, 2.5]):  # a turn, a tiny one, none, a large one [rad]
        r0 = Rotation.random(random_state=i).as_matrix()
        r1 = r0 @ Rotation.from_rotvec(step * rng.normal(size=3) / np.sqrt(3)).as_matrix()
        ref = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([r0, r1])))(s).as_matrix()
        got = slerp_rotations(r0, r1, s)
        assert got.shape == (512, 3, 3)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
