"""Supervision: tau formula, levelling, windows, footprints and the supervision grid."""

import numpy as np
import pytest

from gsat.bev import Grid
from gsat.supervision import (
    SupervisionParams,
    level_points,
    poses_in_levelled_frame,
    scan_trajectory,
    select_sample_scans,
    sequence_tau,
    supervision_grid,
    tau_from_velocity,
    thin_by_distance,
    trajectory_window,
)


def _rot(axis, angle):
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_tau_values():
    # perfect tracking: sigmoid(20 * 0.2) = 0.982 (authors' constants)
    assert tau_from_velocity([[1.0, 0.0]], [[1.0, 0.0]])[0] == pytest.approx(1 / (1 + np.exp(-4.0)))
    # v_err == v_th: the midpoint 0.5
    assert tau_from_velocity([[1.0, 0.0]], [[1.0 - np.sqrt(0.4), 0.0]])[0] == pytest.approx(0.5)
    # stuck at 1 m/s: v_err = 0.5 -> sigmoid(-6)
    assert tau_from_velocity([[1.0, 0.0]], [[0.0, 0.0]])[0] == pytest.approx(1 / (1 + np.exp(6.0)))
    assert (sequence_tau(None, None, 4) == 1.0).all()


def test_levelling_removes_roll_pitch_keeps_heading():
    pose = np.eye(4)
    pose[:3, :3] = _rot("z", 0.7) @ _rot("y", 0.2) @ _rot("x", -0.1)
    pts = np.array([[1.0, 0.0, 0.0, 0.5], [0.0, 0.0, 1.0, 0.1]], np.float32)
    out = level_points(pts, pose)
    expected = (_rot("y", 0.2) @ _rot("x", -0.1) @ pts[:, :3].T).T
    np.testing.assert_allclose(out[:, :3], expected, atol=1e-6)
    np.testing.assert_array_equal(out[:, 3], pts[:, 3])


def test_trajectory_in_levelled_frame():
    ref = np.eye(4)
    ref[:3, :3] = _rot("z", np.pi / 2) @ _rot("y", 0.3)  # facing +y, pitched
    ref[:3, 3] = [1, 1, 0]
    other = np.eye(4)
    other[:3, :3] = _rot("z", np.pi / 2)
    other[:3, 3] = [1, 3, 0.5]
    traj = poses_in_levelled_frame(other[None], ref)
    np.testing.assert_allclose(traj[0], [2.0, 0.0, 0.5, 0.0], atol=1e-9)


def test_thinning_and_window():
    poses = np.tile(np.eye(4), (100, 1, 1))
    poses[:, 0, 3] = np.arange(100) * 0.05  # 5 cm steps
    kept = thin_by_distance(poses[:, :2, 3], 0.2)
    assert np.allclose(np.diff(poses[kept, 0, 3]), 0.2)
    idx = trajectory_window(poses, 10, window=50, min_gap=0.2, near_range=1.5)
    assert idx.min() > 10 and idx.max() <= 60
    assert (poses[idx, 0, 3] - poses[10, 0, 3] >= 1.5 - 1e-9).all()


def test_past_window_adds_the_poses_before_the_scan():
    poses = np.tile(np.eye(4), (200, 1, 1))
    poses[:, 0, 3] = np.arange(200) * 0.05  # 5 cm per pose, one pose per 0.1 s
    times = np.arange(200) * 0.1
    t = 100
    future = trajectory_window(poses, t, min_gap=0.2, near_range=1.5, times=times, span=6.0)
    both = trajectory_window(poses, t, min_gap=0.2, near_range=1.5, times=times, span=6.0, past=10, past_span=6.0)
    ahead = poses[both, 0, 3] - poses[t, 0, 3]
    assert (poses[future, 0, 3] > poses[t, 0, 3]).all()
    assert ahead.min() == pytest.approx(-3.0, abs=0.11) and ahead.max() == pytest.approx(3.0, abs=0.11)
    assert (np.abs(ahead) >= 1.5 - 1e-9).all()  # near-range poses still dropped, on both sides
    frames = trajectory_window(poses, t, window=40, min_gap=0.2, near_range=1.5, past=40)
    assert poses[frames, 0, 3].min() == pytest.approx(poses[t - 40, 0, 3])  # frames: the 40 poses before


def test_supervision_grid_straight_path():
    grid = Grid.centered(12, 12, 0.15)
    xs = np.arange(2.0, 5.0, 0.2)
    traj = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs), np.zeros_like(xs)], 1)
    g = supervision_grid(traj, np.full(len(xs), 0.8), grid, length=1.2, width=1.0)
    visited = g >= 0
    assert g.dtype == np.float32 and set(np.unique(g)) == {-1.0, np.float32(0.8)}
    cx, cy = grid.cell_centers()
    ys = cy[visited.any(0)]
    xs_cov = cx[visited.any(1)]
    assert ys.min() >= -0.5 and ys.max() <= 0.5 and len(ys) == 6  # 1.0 m wide = 6 cell centres
    assert xs_cov.min() >= 2.0 - 0.6 and xs_cov.max() <= xs[-1] + 0.6


def test_supervision_grid_mean_and_curve():
    grid = Grid.centered(12, 12, 0.15)
    # two poses on the same spot: the cell gets the mean
    traj = np.array([[3.0, 3.0, 0, 0], [3.0, 3.0, 0, 0]], np.float32)
    g = supervision_grid(traj, np.array([0.2, 0.6]), grid, 0.1, 0.1)
    assert g.max() == pytest.approx(0.4) and (g >= 0).sum() == 1
    # quarter circle of radius 3 m heading tangentially: visited cells stay near the arc
    a = np.linspace(0, np.pi / 2, 30)
    traj = np.stack([3 * np.cos(a), 3 * np.sin(a), 0 * a, a + np.pi / 2], 1)
    g = supervision_grid(traj, np.ones(30), grid, 1.2, 1.0)
    cx, cy = grid.cell_centers()
    r = np.hypot(*np.meshgrid(cx, cy, indexing="ij"))
    assert (np.abs(r[g >= 0] - 3.0) <= np.hypot(0.6, 0.5) + 0.01).all()
    assert (g >= 0).sum() > 100


def test_sample_selection():
    times = np.arange(20) * 0.1
    cmd = np.zeros((20, 3))
    cmd[5:, 0] = 1.0
    idx = select_sample_scans(times, cmd, period=0.3)
    assert idx[0] == 5 and np.all(np.diff(times[idx]) >= 0.3 - 1e-9)
    assert len(select_sample_scans(times, None, period=0.3)) == 7


def test_window_counted_in_samples_spans_n_sample_periods_of_frames():
    # 10 Hz frames at 1 m/s: 50 samples of 0.3 s = 15 s = 15 m of path; 50 frames would be 5 s = 5 m
    n = 300
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 0.1
    times = np.arange(n) * 0.1
    by_samples = SupervisionParams(window=50, sample_period=0.3, window_unit="samples")
    by_frames = SupervisionParams(window=50, sample_period=0.3, window_unit="frames")
    assert by_samples.window_span == pytest.approx(15.0) and by_frames.window_span is None
    traj_s, _ = scan_trajectory(poses, np.ones(n), 10, by_samples, times)
    traj_f, _ = scan_trajectory(poses, np.ones(n), 10, by_frames, times)
    assert traj_s[:, 0].max() == pytest.approx(15.0, abs=0.11)  # the last pose within 15 s
    assert traj_f[:, 0].max() == pytest.approx(5.0, abs=0.11)
    assert traj_s[:, 0].min() >= 1.5 - 1e-6 and np.allclose(np.diff(traj_s[:, 0]), 0.2, atol=0.11)
    with pytest.raises(ValueError, match="pose times"):
        scan_trajectory(poses, np.ones(n), 10, by_samples)
    with pytest.raises(ValueError, match="window_unit"):
        SupervisionParams(window_unit="seconds")
    with pytest.raises(ValueError, match="past_window"):
        SupervisionParams(past_window=-1)
    past = SupervisionParams(window=50, sample_period=0.3, window_unit="samples", past_window=20)
    assert past.past_span == pytest.approx(6.0)
    traj_p, tau_p = scan_trajectory(poses, np.arange(n) / n, 150, past, times)  # scan 150: 15 m along
    behind = traj_p[traj_p[:, 0] < 0]
    assert behind[:, 0].min() == pytest.approx(-6.0, abs=0.11) and behind[:, 0].max() <= -1.5 + 1e-6
    assert traj_p[:, 0].max() == pytest.approx(15.0, abs=0.21)  # the future window: as before (thinned from -6 m)
    assert np.all(np.diff(tau_p) > 0)  # each pose keeps its own tau, in path order
