"""Augmentations: known answers, point/supervision alignment, pitch bounds and the ground rule."""

import math

import numpy as np
import pytest

from gsat.augment import (
    AugmentParams,
    augment,
    augment_params,
    augment_sample,
    draw_augmentation,
    flip_matrix,
    ground_check,
    rot_y,
    rot_z,
    transform_points,
    transform_trajectory,
)
from gsat.bev import Grid, pillarize
from gsat.config import AugmentConfig
from gsat.data.frame import Sample
from gsat.supervision import supervision_grid

DEG = math.pi / 180


def scan(rng, n=20_000, slope_deg=0.0, ramp_deg=None, ramp_from=3.0):
    """Synthetic scan (n, 4): ground sloped along x (optional second segment beyond x > ramp_from), clutter."""
    n_obj = n // 8
    r = 2.0 + 28.0 * rng.random(n - n_obj) ** 2
    a = rng.uniform(-math.pi, math.pi, n - n_obj)
    x, y = r * np.cos(a), r * np.sin(a)
    ox, oy = rng.uniform(-12, 12, (2, n_obj))
    x, y = np.concatenate([x, ox]), np.concatenate([y, oy])
    z = -1.7 + math.tan(slope_deg * DEG) * x + rng.normal(0, 0.02, n)
    if ramp_deg is not None:
        z += np.where(x > ramp_from, (x - ramp_from) * math.tan(ramp_deg * DEG), 0.0)
    z[n - n_obj :] += rng.uniform(0.2, 2.0, n_obj)  # clutter above the ground
    return np.stack([x, y, z, rng.random(n)], 1).astype(np.float32)


def test_flip_known_answer():
    pts = np.array([[1.0, 2.0, 3.0, 0.5]], np.float32)
    np.testing.assert_allclose(transform_points(pts, flip_matrix()), [[-1.0, 2.0, 3.0, 0.5]])
    traj = np.array([[1.0, 2.0, 0.0, 0.3], [0.0, 1.0, 0.0, math.pi / 2]], np.float32)
    out = transform_trajectory(traj, flip_matrix())
    np.testing.assert_allclose(out[:, :3], [[-1.0, 2.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(out[:, 3], [math.pi - 0.3, math.pi / 2], atol=1e-6)  # heading -> pi - heading


def test_yaw_and_pitch_known_answers():
    pts = np.array([[1.0, 0.0, 0.0, 0.0]], np.float32)
    np.testing.assert_allclose(transform_points(pts, rot_z(math.pi / 2))[0, :3], [0.0, 1.0, 0.0], atol=1e-7)
    traj = np.array([[1.0, 0.0, 0.0, 0.2]], np.float32)
    out = transform_trajectory(traj, rot_z(math.pi / 2))
    np.testing.assert_allclose(out[0], [0.0, 1.0, 0.0, 0.2 + math.pi / 2], atol=1e-6)
    th = 0.1
    np.testing.assert_allclose(transform_points(pts, rot_y(th))[0, :3], [math.cos(th), 0, -math.sin(th)], atol=1e-7)
    heads = np.array([[0, 0, 0, 0.0], [0, 0, 0, math.pi / 2]], np.float32)
    np.testing.assert_allclose(transform_trajectory(heads, rot_y(th))[:, 3], [0.0, math.pi / 2], atol=1e-6)


def test_points_and_supervision_stay_aligned():
    grid = Grid.centered(12.0, 12.0, 0.15)
    k = 30
    traj = np.zeros((k, 4), np.float32)
    traj[:, 0] = np.linspace(1.5, 5.5, k)
    traj[:, 1] = 0.3 * np.sin(traj[:, 0])
    traj[:, 2] = -1.7 + math.tan(5 * DEG) * traj[:, 0]
    traj[:, 3] = np.arctan(0.3 * np.cos(traj[:, 0]))
    applied = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        pts = np.concatenate([scan(rng, 5000, slope_deg=5.0), np.c_[traj[:, :3], np.zeros(k)]]).astype(np.float32)
        out_pts, out_traj, rec = augment(pts, traj, rng, AugmentParams())
        applied += rec.pitch != 0.0
        np.testing.assert_allclose(out_pts[-k:, :3], out_traj[:, :3], atol=1e-5)  # same map for both
        g = supervision_grid(out_traj, np.full(k, 0.8), grid)
        ix, iy, inside = grid.cell_index(out_pts[-k:])
        assert inside.all()
        assert (g[ix, iy] >= 0).all()  # each pose's point lies in a visited cell
        occupied = pillarize(out_pts, grid).occupied
        assert occupied[ix, iy].all()
    assert applied >= 15  # the 5 deg single-ground scan qualifies for pitch


def test_pitch_stays_within_the_ground_slope():
    rng = np.random.default_rng(0)
    pts = scan(rng, slope_deg=6.0)
    params = AugmentParams(flip=False, yaw=False)
    recs = [draw_augmentation(pts, rng, params) for _ in range(60)]
    theta = np.array([r.max_pitch for r in recs])
    pitch = np.array([r.pitch for r in recs])
    np.testing.assert_allclose(theta, 6.0 * DEG, atol=0.3 * DEG)  # RANSAC slope
    assert (np.abs(pitch) <= theta).all()
    assert pitch.min() < -0.5 * theta.mean() and pitch.max() > 0.5 * theta.mean()  # both directions
    for r in recs[:5]:
        np.testing.assert_allclose(r.matrix, rot_y(r.pitch))


@pytest.mark.parametrize(
    "kwargs,reason",
    [
        ({"slope_deg": 12.0}, "ground too steep"),
        ({"ramp_deg": 8.0}, "second ground segment"),
        ({"ramp_deg": -8.0}, "second ground segment"),
        ({"slope_deg": 3.0}, "ok"),
    ],
)
def test_single_ground_segment_rule(kwargs, reason):
    rng = np.random.default_rng(1)
    pts = scan(rng, **kwargs)
    checks = [ground_check(pts, rng, AugmentParams()) for _ in range(10)]
    assert [c.reason for c in checks].count(reason) >= 9
    rec = draw_augmentation(pts, rng, AugmentParams(flip=False, yaw=False))
    assert (rec.pitch == 0.0) == (reason != "ok")


def test_flip_and_yaw_distributions_and_switches():
    rng = np.random.default_rng(0)
    pts = scan(rng, 2000)
    recs = [draw_augmentation(pts, rng, AugmentParams(pitch=False)) for _ in range(400)]
    assert 0.4 < np.mean([r.flipped for r in recs]) < 0.6
    yaw = np.array([r.yaw for r in recs])
    assert (np.abs(yaw) <= math.pi / 2).all() and yaw.min() < -1.3 and yaw.max() > 1.3
    off = draw_augmentation(pts, rng, AugmentParams(flip=False, yaw=False, pitch=False))
    np.testing.assert_array_equal(off.matrix, np.eye(3))
    assert off.ground is None


def test_seeded_and_ablation_stable():
    pts = scan(np.random.default_rng(0), 3000, slope_deg=4.0)
    traj = np.zeros((5, 4), np.float32)
    a = augment(pts, traj, np.random.default_rng(7), AugmentParams())
    b = augment(pts, traj, np.random.default_rng(7), AugmentParams())
    np.testing.assert_array_equal(a[0], b[0])
    # Switching yaw off does not change the flips or pitches drawn for the same seed.
    c = augment(pts, traj, np.random.default_rng(7), AugmentParams(yaw=False))
    assert (a[2].flipped, a[2].pitch) == (c[2].flipped, c[2].pitch)


def test_augment_sample_copies_and_keeps_labels():
    rng = np.random.default_rng(3)
    pts = scan(rng, 1000)
    sem = rng.integers(0, 20, len(pts)).astype(np.uint16)
    s = Sample(points=pts.copy(), traj=np.zeros((3, 4), np.float32), tau=np.ones(3, np.float32), semantic=sem)
    out, rec = augment_sample(s, np.random.default_rng(0), AugmentParams(flip_prob=1.0))
    assert rec.flipped
    np.testing.assert_array_equal(s.points, pts)  # input untouched
    assert out.semantic is s.semantic and out.tau is s.tau
    np.testing.assert_allclose(out.points[:, 3], pts[:, 3])  # intensity kept
    assert augment_params(AugmentConfig()).yaw_max == pytest.approx(math.pi / 2)
