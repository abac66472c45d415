"""Self-supervision: tau from velocity tracking (eqs. 2-3), trajectory windows, footprints, grid G."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsat.bev import Grid
from gsat.config import WINDOW_UNITS

UNVISITED = -1.0


# ----------------------------------------------------------------------------- tau


def tau_from_velocity(cmd: np.ndarray, meas: np.ndarray, eta: float = 20.0, v_th: float = 0.2) -> np.ndarray:
    """tau = sigmoid(-eta * (v_err - v_th)), v_err = 0.5 * |v_xy - v*_xy|^2, for (K, >=2) velocities [m/s]."""
    cmd = np.atleast_2d(np.asarray(cmd, dtype=np.float64))
    meas = np.atleast_2d(np.asarray(meas, dtype=np.float64))
    v_err = 0.5 * ((meas[:, 0] - cmd[:, 0]) ** 2 + (meas[:, 1] - cmd[:, 1]) ** 2)  # [m^2/s^2]
    return 1.0 / (1.0 + np.exp(eta * (v_err - v_th)))


def sequence_tau(
    cmd: np.ndarray | None, meas: np.ndarray | None, n: int, eta: float = 20.0, v_th: float = 0.2
) -> np.ndarray:
    """tau per pose (n,) of a sequence; 1 everywhere when commanded or measured velocities are missing."""
    if cmd is None or meas is None:
        return np.ones(n)
    return tau_from_velocity(cmd, meas, eta, v_th)


# ----------------------------------------------------------------------------- frames


def yaw_of(pose: np.ndarray) -> np.ndarray:
    """Heading [rad] of the x axis of pose(s) (..., 4, 4) projected on the world xy plane."""
    return np.arctan2(pose[..., 1, 0], pose[..., 0, 0])


def rot_z(yaw: float) -> np.ndarray:
    """3x3 rotation about z by `yaw` [rad]."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def levelling_rotation(pose: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) levelled <- sensor: removes roll and pitch, keeps the sensor's heading as x."""
    return rot_z(yaw_of(pose)).T @ pose[:3, :3]


def level_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (N, >=3) from the sensor frame into the levelled, sensor-centred frame (extra columns kept).

    Nine multiply-adds over contiguous columns: numpy's matmul on the strided (N, 3) slice of an (N, 4)
    array takes a slow loop (5-30 ms on a real scan).
    """
    rot = levelling_rotation(np.asarray(pose, dtype=np.float64)).astype(np.float32)  # (3, 3)
    out = np.array(points, dtype=np.float32, copy=True)  # (N, C)
    src = np.ascontiguousarray(np.asarray(points, dtype=np.float32)[:, :3].T)  # (3, N) x, y, z [m]
    for i in range(3):  # three output axes, not points
        col = rot[i, 0] * src[0]
        col += rot[i, 1] * src[1]
        col += rot[i, 2] * src[2]
        out[:, i] = col
    return out


def level_and_crop(raw: np.ndarray, pose: np.ndarray, grid: Grid, z_range: tuple[float, float]) -> np.ndarray:
    """Real returns of a raw scan (N, >=3), levelled, inside the grid and z range: (n, C) float32.

    = `finite_returns` + `level_points` + `crop_points` (bit for bit), in ~1 ms instead of 10-40 ms on a
    131k-point scan: levelling keeps distances to the sensor, so returns with a coordinate beyond the
    farthest grid corner (at the z limits) are dropped first; that test runs on the float bits (|v| as
    uint32 orders like the float, NaN above inf), and 0 < max |coordinate| also drops (0, 0, 0) no-returns.
    """
    raw = np.asarray(raw, dtype=np.float32)
    reach = np.sqrt(max(abs(grid.x_min), abs(grid.x_max)) ** 2 + max(abs(grid.y_min), abs(grid.y_max)) ** 2
                    + max(abs(z_range[0]), abs(z_range[1])) ** 2)  # [m] farthest levelled point kept
    bits = raw[:, :3].view(np.uint32)  # (N, 3) IEEE bits
    sign_off = np.uint32(0x7FFFFFFF)
    mag = bits[:, 0] & sign_off  # (N,) bits of max(|x|, |y|, |z|)
    np.maximum(mag, bits[:, 1] & sign_off, out=mag)
    np.maximum(mag, bits[:, 2] & sign_off, out=mag)
    mag -= np.uint32(1)  # all-zero points wrap to the top and fail the test below
    near = np.take(raw, np.flatnonzero(mag < np.float32(reach * (1 + 1e-5)).view(np.uint32)), axis=0)  # (n, C)
    rot = levelling_rotation(np.asarray(pose, dtype=np.float64)).astype(np.float32)  # (3, 3)
    src = np.ascontiguousarray(near[:, :3].T)  # (3, n) x, y, z [m]
    lev = np.empty_like(src)  # (3, n) levelled x, y, z [m], the same sums as `level_points`
    for i in range(3):
        np.multiply(src[0], rot[i, 0], out=lev[i])
        lev[i] += rot[i, 1] * src[1]
        lev[i] += rot[i, 2] * src[2]
    x, y, z = lev
    inside = (x >= grid.x_min) & (x < grid.x_max) & (y >= grid.y_min) & (y < grid.y_max)
    inside &= (z >= z_range[0]) & (z <= z_range[1])
    idx = np.flatnonzero(inside)  # (k,)
    out = np.take(near, idx, axis=0)  # (k, C) whole rows (extra columns), then the levelled x, y, z
    for i in range(3):
        out[:, i] = lev[i][idx]
    return out


def poses_in_levelled_frame(poses: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Positions and headings (K, 4) [x, y, z m, heading rad] of poses (K, 4, 4) in ref's levelled frame."""
    yaw_ref = yaw_of(ref)
    delta = poses[:, :3, 3] - ref[:3, 3]  # (K, 3) world frame
    xyz = delta @ rot_z(yaw_ref)  # = (Rz^T delta^T)^T
    heading = np.angle(np.exp(1j * (yaw_of(poses) - yaw_ref)))
    return np.concatenate([xyz, heading[:, None]], axis=1)


# ----------------------------------------------------------------------------- windows


def thin_by_distance(xy: np.ndarray, min_gap: float) -> np.ndarray:
    """Indices of a path (K, 2) kept so that kept poses lie about `min_gap` [m] apart along the path."""
    if len(xy) == 0 or min_gap <= 0:
        return np.arange(len(xy))
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    arclen = np.concatenate([[0.0], np.cumsum(step)])
    bins = np.floor(arclen / min_gap).astype(np.int64)
    first = np.flatnonzero(np.concatenate([[True], bins[1:] != bins[:-1]]))
    return first


def trajectory_window(
    poses: np.ndarray, t: int, window: int = 50, min_gap: float = 0.2, near_range: float = 1.5,
    times: np.ndarray | None = None, span: float | None = None, past: int = 0, past_span: float | None = None,
) -> np.ndarray:
    """Indices of the poses supervising scan t: the next `window` poses, thinned, near-range ones dropped.

    With `times` (one per pose [s]) and `span` [s], the window is every pose up to `span` seconds after
    scan t instead (then thinned): the authors count n = 50 rows of a log written once per sample
    (0.3 s), i.e. 15 s of driving, not 50 LiDAR frames (5 s at 10 Hz, which ends the positives ~4.5 m
    ahead of a 1 m/s robot and leaves the rest of the crop without a single positive cell).
    """
    first = t
    if times is not None and span is not None:
        stop = int(np.searchsorted(times, times[t] + span + 1e-9, side="right"))
        if past_span:
            first = int(np.searchsorted(times, times[t] - past_span - 1e-9, side="left"))
        idx = np.arange(first, max(stop, t + 1))
    else:
        idx = np.arange(max(t - past, 0), min(t + window + 1, len(poses)))
    pos = poses[idx, :3, 3]
    idx = idx[thin_by_distance(pos[:, :2], min_gap)]
    dist = np.linalg.norm(poses[idx, :2, 3] - poses[t, :2, 3], axis=1)
    return idx[dist >= near_range]


# ----------------------------------------------------------------------------- rasterisation


def footprint_mask(
    traj: np.ndarray, grid: Grid, length: float = 1.2, width: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Cells covered by a footprint at each pose of traj (K, >=4: x, y, z, heading).

    Returns pose indices (C,) and linear cell indices (C,) of every (pose, cell) pair whose cell centre
    lies inside the length x width [m] rectangle, plus the cell holding the pose itself.
    """
    k = len(traj)
    if k == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    res = grid.resolution
    reach = int(np.ceil(0.5 * np.hypot(length, width) / res)) + 1
    off = np.arange(-reach, reach + 1)
    oi, oj = np.meshgrid(off, off, indexing="ij")
    oi, oj = oi.ravel(), oj.ravel()  # (S,) cell offsets around the pose's cell
    pix = np.floor((traj[:, 0] - grid.x_min) / res).astype(np.int64)
    piy = np.floor((traj[:, 1] - grid.y_min) / res).astype(np.int64)
    ci = pix[:, None] + oi[None, :]  # (K, S)
    cj = piy[:, None] + oj[None, :]
    dx = grid.x_min + (ci + 0.5) * res - traj[:, 0:1]  # (K, S) [m]
    dy = grid.y_min + (cj + 0.5) * res - traj[:, 1:2]
    c, s = np.cos(traj[:, 3:4]), np.sin(traj[:, 3:4])
    along = c * dx + s * dy
    across = -s * dx + c * dy
    inside = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    inside |= (oi == 0)[None, :] & (oj == 0)[None, :]
    inside &= (ci >= 0) & (ci < grid.nx) & (cj >= 0) & (cj < grid.ny)
    pose_idx = np.broadcast_to(np.arange(k)[:, None], inside.shape)[inside]
    return pose_idx, (ci * grid.ny + cj)[inside]


def supervision_grid(
    traj: np.ndarray, tau: np.ndarray, grid: Grid, length: float = 1.2, width: float = 1.0
) -> np.ndarray:
    """Supervision grid G (nx, ny) float32: mean tau of the footprints covering a cell, -1 unvisited."""
    pose_idx, cell = footprint_mask(traj, grid, length, width)
    n = grid.nx * grid.ny
    total = np.bincount(cell, weights=np.asarray(tau, np.float64)[pose_idx], minlength=n)
    count = np.bincount(cell, minlength=n)
    out = np.full(n, UNVISITED, dtype=np.float32)
    hit = count > 0
    out[hit] = (total[hit] / count[hit]).astype(np.float32)
    return out.reshape(grid.nx, grid.ny)


# ----------------------------------------------------------------------------- samples


@dataclass
class SupervisionParams:
    """Plain arguments of the supervision step (see `SupervisionConfig`)."""

    eta: float = 20.0
    v_th: float = 0.2
    window: int = 50
    min_gap: float = 0.2
    near_range: float = 1.5
    footprint_length: float = 1.2
    footprint_width: float = 1.0
    sample_period: float = 0.3
    require_motion: bool = True
    window_unit: str = "samples"  # n counts samples (n x sample_period seconds of poses) or "frames"
    past_window: int = 0  # the same count of poses BEFORE the scan (0: the paper's future window only)

    def __post_init__(self):
        if self.window_unit not in WINDOW_UNITS:
            raise ValueError(f"supervision.window_unit {self.window_unit!r}: expected one of {', '.join(WINDOW_UNITS)}")
        if self.past_window < 0:
            raise ValueError(f"supervision.past_window must be >= 0 (poses before the scan), got {self.past_window}")

    @property
    def window_span(self) -> float | None:
        """Duration [s] of the trajectory window when it counts samples, None when it counts frames."""
        return self.window * self.sample_period if self.window_unit == "samples" else None

    @property
    def past_span(self) -> float | None:
        """Duration [s] of the past window when it counts samples, None when it counts frames."""
        return self.past_window * self.sample_period if self.window_unit == "samples" else None


def supervision_params(cfg) -> SupervisionParams:
    """Factory: plain supervision parameters from a `SupervisionConfig`."""
    return SupervisionParams(
        eta=cfg.eta, v_th=cfg.v_th, window=cfg.window, min_gap=cfg.min_gap, near_range=cfg.near_range,
        footprint_length=cfg.footprint_length, footprint_width=cfg.footprint_width,
        sample_period=cfg.sample_period, require_motion=cfg.require_motion, window_unit=cfg.window_unit,
        past_window=cfg.past_window,
    )


def select_sample_scans(
    times: np.ndarray, cmd: np.ndarray | None, period: float = 0.3, require_motion: bool = True
) -> np.ndarray:
    """Indices of scans used as training samples: at least `period` [s] apart, moving when commands exist."""
    moving = np.ones(len(times), dtype=bool)
    if require_motion and cmd is not None:
        moving = np.linalg.norm(np.nan_to_num(cmd[:, :2]), axis=1) > 1e-3
    cand = np.flatnonzero(moving)
    if period <= 0 or len(cand) == 0:
        return cand
    bins = np.floor((times[cand] - times[cand[0]]) / period + 1e-9).astype(np.int64)
    first = np.concatenate([[True], bins[1:] != bins[:-1]])
    return cand[first]


def scan_trajectory(
    poses: np.ndarray, tau: np.ndarray, t: int, params: SupervisionParams, times: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Supervising trajectory of scan t in its levelled frame: traj (K, 4) float32 and tau (K,) float32.

    `times` (one per pose [s]) is needed when the window counts samples (`params.window_unit`).
    """
    span = params.window_span
    if span is not None and times is None:
        raise ValueError("scan_trajectory: a window counted in samples needs the pose times")
    idx = trajectory_window(poses, t, params.window, params.min_gap, params.near_range, times, span,
                            params.past_window, params.past_span)
    traj = poses_in_levelled_frame(poses[idx], poses[t]).astype(np.float32)
    return traj, np.asarray(tau[idx], dtype=np.float32)
