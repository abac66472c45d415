"""DWA: dynamic window, rollouts, scoring, and closed-loop behaviour on hand-made costmaps (perfect kinematics)."""

from __future__ import annotations

import numpy as np
import pytest

from gsat.bev import Grid
from gsat.sim.dwa import (
    Costmap,
    DWAParams,
    dynamic_window,
    plan,
    predict_trajectories,
    sample_velocities,
    score_trajectories,
    trajectory_clearance,
)

GRID = Grid(-2.0, -5.0, 0.15, 80, 67)  # x in [-2, 10), y in [-5, 5.05)


def _cells():
    cx, cy = GRID.cell_centers()
    return np.meshgrid(cx, cy, indexing="ij")


def _drive(costmap: Costmap, start, goal, p: DWAParams, steps: int = 300, tol: float = 0.5):
    """Closed loop with perfect unicycle kinematics at 10 Hz; returns poses (K, 3) and the last command."""
    pose = np.asarray(start, dtype=np.float64)
    v = w = 0.0
    poses = [pose]
    for _ in range(steps):
        res = plan(pose, (v, w), np.asarray(goal), costmap, p)
        v, w = res.v, res.w
        yaw = pose[2] + w * 0.1
        pose = np.array([pose[0] + v * np.cos(yaw) * 0.1, pose[1] + v * np.sin(yaw) * 0.1, yaw])
        poses.append(pose)
        if np.hypot(*(pose[:2] - goal)) < tol:
            break
    return np.asarray(poses), (v, w)


def _clearance_along(costmap: Costmap, poses: np.ndarray) -> np.ndarray:
    ix = np.floor((poses[:, 0] - GRID.x_min) / GRID.resolution).astype(int)
    iy = np.floor((poses[:, 1] - GRID.y_min) / GRID.resolution).astype(int)
    return costmap.clearance[ix, iy]


def test_dynamic_window_respects_acceleration_and_limits():
    p = DWAParams(v_max=1.0, w_max=1.0, accel_v=1.0, accel_w=2.0, control_period=0.1)
    assert dynamic_window(0.5, 0.0, p) == pytest.approx((0.4, 0.6, -0.2, 0.2))
    v_lo, v_hi, w_lo, w_hi = dynamic_window(0.0, 0.95, p)
    assert v_lo == pytest.approx(p.v_resolution) and v_hi == pytest.approx(0.1)  # v stays in (0, v_max]
    assert (w_lo, w_hi) == pytest.approx((0.75, 1.0))
    samples = sample_velocities(dynamic_window(0.5, 0.0, p), p)
    assert samples.shape == (11 * 21, 2)
    assert (samples[:, 0] > 0).all() and (np.abs(samples[:, 1]) <= 0.2 + 1e-12).all()
    assert np.any(np.all(np.isclose(samples, [0.5, 0.0]), axis=1))  # the current velocity is a sample


def test_rollouts_straight_and_arc():
    p = DWAParams(dt=0.1, horizon=3.0)
    traj = predict_trajectories(np.array([1.0, 2.0, 0.0]), np.array([[0.5, 0.0], [0.5, 0.5]]), p)
    assert traj.shape == (2, 30, 3)
    np.testing.assert_allclose(traj[0, -1], [2.5, 2.0, 0.0], atol=1e-12)
    assert traj[1, -1, 2] == pytest.approx(1.5)
    radius = np.hypot(traj[1, :, 0] - 1.0, traj[1, :, 1] - 3.0)  # circle of radius v / w = 1 m about (1, 3)
    np.testing.assert_allclose(radius, 1.0, atol=0.03)


def test_invalid_rollouts_come_within_the_radius_and_score_minus_inf():
    X, _ = _cells()
    trav = np.where((X >= 2.0) & (X <= 2.3), 0.0, 1.0).astype(np.float32)
    cm = Costmap.from_traversability(GRID, trav)
    p = DWAParams()
    samples = np.array([[1.0, 0.0], [0.2, 0.0]])
    traj = predict_trajectories(np.zeros(3), samples, p)
    clearance = trajectory_clearance(traj, cm, p)
    score, valid = score_trajectories(traj, samples, clearance, np.array([5.0, 0.0]), p)
    assert valid.tolist() == [False, True]  # 3 m straight ahead reaches the wall, 0.6 m does not
    assert score[0] == -np.inf and np.isfinite(score[1])


def test_costmap_threshold_and_unknown_policy():
    trav = np.full(GRID.shape, np.nan, dtype=np.float32)
    trav[10, 10], trav[20, 20] = 0.49, 0.5
    free = Costmap.from_traversability(GRID, trav)
    assert free.obstacle.sum() == 1 and free.obstacle[10, 10]
    assert free.clearance[10, 13] == pytest.approx(3 * 0.15)
    blocked = Costmap.from_traversability(GRID, trav, unknown="obstacle")
    assert blocked.obstacle.sum() == trav.size - 1  # everything but the one known traversable cell
    assert np.isinf(Costmap.from_traversability(GRID, np.ones(GRID.shape)).clearance).all()
    with pytest.raises(ValueError):
        Costmap.from_traversability(GRID, trav, unknown="maybe")


def test_drives_straight_to_a_goal_on_an_empty_map():
    cm = Costmap.from_traversability(GRID, np.ones(GRID.shape, np.float32))
    poses, _ = _drive(cm, [0.0, 0.0, 0.0], np.array([6.0, 0.0]), DWAParams())
    assert np.hypot(*(poses[-1, :2] - [6.0, 0.0])) < 0.5
    assert np.abs(poses[:, 1]).max() < 0.02 and np.abs(poses[:, 2]).max() < 0.02
    assert len(poses) < 110  # about 1 m/s after the acceleration ramp: well under 11 s for 6 m


def test_stops_before_a_wall():
    X, _ = _cells()
    trav = np.where((X >= 4.0) & (X <= 4.3), 0.0, 1.0).astype(np.float32)  # wall across the whole map
    cm = Costmap.from_traversability(GRID, trav)
    p = DWAParams()
    poses, (v, _) = _drive(cm, [0.0, 0.0, 0.0], np.array([8.0, 0.0]), p, steps=250)
    assert poses[:, 0].max() < 4.0 - p.robot_radius  # never within the radius of the wall
    assert _clearance_along(cm, poses).min() >= p.robot_radius - 0.15
    assert v < 0.1  # (almost) stopped in front of it
    assert poses[-1, 0] > 1.5  # ... having driven up to it


def test_finds_the_gap_between_two_obstacles():
    X, Y = _cells()
    # Two blocks at x in [3, 3.6]: below y = -0.3 and above y = 1.3 (a 1.6 m gap centred on y = 0.5);
    # the straight line y = 0 to the goal passes 0.3 m from the lower block, closer than the radius.
    trav = np.where((X >= 3.0) & (X <= 3.6) & ((Y <= -0.3) | (Y >= 1.3)), 0.0, 1.0).astype(np.float32)
    cm = Costmap.from_traversability(GRID, trav)
    p = DWAParams()
    poses, _ = _drive(cm, [0.0, 0.0, 0.0], np.array([8.0, 0.0]), p)
    assert np.hypot(*(poses[-1, :2] - [8.0, 0.0])) < 0.5  # reached the goal behind the obstacles
    at_gap = poses[(poses[:, 0] >= 3.0) & (poses[:, 0] <= 3.6)]
    assert len(at_gap) and (at_gap[:, 1] > -0.3 + 0.4).all() and (at_gap[:, 1] < 1.3 - 0.4).all()
    assert _clearance_along(cm, poses).min() > 0.4  # kept (about) its radius to both blocks


def test_too_close_to_an_obstacle_it_may_only_move_away():
    _, Y = _cells()
    trav = np.where((Y >= 0.3) & (Y <= 0.6), 0.0, 1.0).astype(np.float32)  # wall along x, 0.3 m to the left
    cm = Costmap.from_traversability(GRID, trav)
    p = DWAParams(robot_radius=0.6)
    res = plan(np.array([0.0, -0.0749, 0.0]), (0.5, 0.0), np.array([5.0, 0.0]), cm, p)
    assert res.valid.any() and not res.valid.all()
    here = cm.clearance[13, 32]  # the robot's cell
    assert here < p.robot_radius
    clearance = trajectory_clearance(res.trajectories, cm, p)
    assert (clearance[res.valid].min(axis=1) >= here - 1e-6).all()  # never closer than it stands now
    assert res.w <= 0.0  # turning away from the wall (or straight along it)


def test_no_valid_rollout_brakes():
    X, _ = _cells()
    cm = Costmap.from_traversability(GRID, np.where(np.abs(X - 0.5) < 0.1, 0.0, 1.0).astype(np.float32))
    res = plan(np.array([0.0, 0.0, 0.0]), (0.8, 0.0), np.array([5.0, 0.0]), cm, DWAParams())
    assert not res.valid.any() and res.best == -1 and res.trajectory is None
    assert res.v == pytest.approx(0.7) and res.w == 0.0  # braking at 1 m/s^2 over 0.1 s
