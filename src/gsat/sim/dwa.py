"""Dynamic Window Approach (Fox, Burgard and Thrun 1997) on a traversability costmap, all rollouts as one array.

One planning cycle, in the order of the functions below (PythonRobotics' `dwa_control` structure):

1. `dynamic_window`: the velocities reachable within one control period from the current ones under the
   acceleration limits, intersected with the robot's limits: v in (0, v_max], w in [-w_max, w_max].
2. `sample_velocities`: a (v, w) lattice over the window at `v_resolution` x `w_resolution`.
3. `predict_trajectories`: every sample rolled out at constant (v, w) with the unicycle model,
   `dt` steps over `horizon` seconds, as one (R, N, 3) array.
4. `trajectory_clearance`: distance from every rolled-out pose to the nearest obstacle cell, read from the
   costmap's Euclidean distance transform (`Costmap.clearance`).
5. `score_trajectories`: a rollout is invalid if any pose comes within `robot_radius` of an obstacle
   (or, when the robot already stands closer than that, any closer than it stands now); valid rollouts
   score heading_weight * heading + clearance_weight * clearance + velocity_weight * velocity, each term
   min-max normalised over the valid rollouts (weights of Ikhyeon-Cho/dwa_planner: 2.0 / 0.2 / 0.2).
   As in that planner: heading = 1 - |bearing of the goal from the final pose - final heading| / pi;
   clearance = d * exp(d) of the final pose's distance d to the nearest obstacle (capped at
   `clearance_max`); velocity = v; and while some rollouts of the window are invalid (an obstacle is in
   reach) the heading weight is scaled by `caution_heading_scale` (0.1). Unlike that planner the window
   is acceleration-limited (Fox et al.) and there is no near-goal mode. Like every DWA this is a local
   method: an obstacle right across the line to the goal makes it slow down and creep (the closed loop's
   stuck recovery handles that), and gaps far off that line are not found.
6. `plan`: the best rollout's (v, w); when none is valid, a braking command (v and w towards 0 at the
   acceleration limits) and `valid.any() == False`.

Costmap (`Costmap.from_traversability`): cells with traversability < threshold (0.5) are obstacles;
unknown (NaN) cells are free by default (`unknown="free"`) or obstacles (`unknown="obstacle"`).
Poses outside the costmap count as free (clearance = clearance_max).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from gsat.bev import Grid

UNKNOWN_POLICIES = ("free", "obstacle")


@dataclass
class DWAParams:
    """DWA parameters (Husky-class defaults); units in the comments."""

    v_max: float = 1.0  # [m/s] largest forward speed (samples lie in (0, v_max])
    w_max: float = 1.0  # [rad/s] largest yaw rate
    accel_v: float = 1.0  # [m/s^2] linear acceleration limit (PythonRobotics: 0.2)
    accel_w: float = 2.0  # [rad/s^2] angular acceleration limit
    v_resolution: float = 0.02  # [m/s] sample spacing of v
    w_resolution: float = 0.02  # [rad/s] sample spacing of w
    control_period: float = 0.1  # [s] the window spans what the limits allow within one period
    dt: float = 0.1  # [s] rollout step
    horizon: float = 3.0  # [s] rollout length
    robot_radius: float = 0.6  # [m] circle around the base centre (Husky: half its diagonal)
    heading_weight: float = 2.0
    clearance_weight: float = 0.2
    velocity_weight: float = 0.2
    caution_heading_scale: float = 0.1  # heading weight factor while some rollouts of the window are invalid
    clearance_max: float = 2.0  # [m] clearances beyond this score the same

    def __post_init__(self) -> None:
        if min(self.v_max, self.w_max, self.accel_v, self.accel_w) <= 0:
            raise ValueError("dwa: v_max, w_max, accel_v and accel_w must be positive")
        if min(self.v_resolution, self.w_resolution, self.control_period, self.dt, self.horizon) <= 0:
            raise ValueError("dwa: resolutions, control_period, dt and horizon must be positive")
        if self.robot_radius < 0 or self.clearance_max <= 0:
            raise ValueError("dwa: robot_radius must be >= 0 and clearance_max > 0 [m]")

    @property
    def steps(self) -> int:
        """Poses per rollout N = horizon / dt."""
        return max(1, int(round(self.horizon / self.dt)))


@dataclass
class Costmap:
    """Obstacle mask and clearance [m] on a world-aligned grid (arrays [ix, iy])."""

    grid: Grid
    obstacle: np.ndarray  # (nx, ny) bool
    clearance: np.ndarray  # (nx, ny) float32 [m] distance from each cell centre to the nearest obstacle cell centre

    @classmethod
    def from_traversability(
        cls, grid: Grid, traversability: np.ndarray, threshold: float = 0.5, unknown: str = "free"
    ) -> Costmap:
        """Costmap of a traversability layer (nx, ny) in [0, 1], NaN unknown: obstacle where < threshold."""
        if unknown not in UNKNOWN_POLICIES:
            raise ValueError(f"unknown={unknown!r}: expected one of {', '.join(UNKNOWN_POLICIES)}")
        trav = np.asarray(traversability)
        known = np.isfinite(trav)
        obstacle = known & (np.where(known, trav, 1.0) < threshold)
        if unknown == "obstacle":
            obstacle |= ~known
        return cls(grid, obstacle, clearance_map(obstacle, grid.resolution))


@dataclass
class DWAResult:
    """One planning cycle: the command, the chosen rollout and every rollout with its validity and score."""

    v: float  # [m/s] command
    w: float  # [rad/s]
    best: int  # index of the chosen rollout, -1 when none is valid
    samples: np.ndarray  # (R, 2) [v m/s, w rad/s]
    trajectories: np.ndarray  # (R, N, 3) [x m, y m, yaw rad]
    valid: np.ndarray  # (R,) bool
    score: np.ndarray  # (R,) float, -inf where invalid

    @property
    def trajectory(self) -> np.ndarray | None:
        """The chosen rollout (N, 3), or None when no rollout was valid."""
        return None if self.best < 0 else self.trajectories[self.best]


def clearance_map(obstacle: np.ndarray, resolution: float) -> np.ndarray:
    """Distance [m] (nx, ny) float32 from each cell centre to the nearest obstacle cell (inf when none)."""
    if not obstacle.any():
        return np.full(obstacle.shape, np.inf, dtype=np.float32)
    return (ndimage.distance_transform_edt(~obstacle) * resolution).astype(np.float32)


def dynamic_window(v: float, w: float, p: DWAParams) -> tuple[float, float, float, float]:
    """(v_lo, v_hi, w_lo, w_hi): velocities reachable in one control period, within (0, v_max] x [-w_max, w_max]."""
    dv, dw = p.accel_v * p.control_period, p.accel_w * p.control_period
    v_hi = float(np.clip(v + dv, p.v_resolution, p.v_max))
    v_lo = float(np.clip(v - dv, p.v_resolution, v_hi))
    w_lo = float(np.clip(w - dw, -p.w_max, p.w_max))
    w_hi = float(np.clip(w + dw, w_lo, p.w_max))
    return v_lo, v_hi, w_lo, w_hi


def sample_velocities(window: tuple[float, float, float, float], p: DWAParams) -> np.ndarray:
    """(v, w) lattice (R, 2) over the window at the parameters' resolutions (ends included)."""
    v_lo, v_hi, w_lo, w_hi = window
    nv = int(round((v_hi - v_lo) / p.v_resolution)) + 1
    nw = int(round((w_hi - w_lo) / p.w_resolution)) + 1
    vs = np.linspace(v_lo, v_hi, max(nv, 1))
    ws = np.linspace(w_lo, w_hi, max(nw, 1))
    vv, ww = np.meshgrid(vs, ws, indexing="ij")
    return np.stack([vv.ravel(), ww.ravel()], axis=1)


def predict_trajectories(pose: np.ndarray, samples: np.ndarray, p: DWAParams) -> np.ndarray:
    """Rollouts (R, N, 3) [x, y, yaw] of constant (v, w) samples (R, 2) from pose (3,) (PythonRobotics' motion)."""
    k = np.arange(1, p.steps + 1)  # (N,)
    yaw = pose[2] + samples[:, 1:2] * (k * p.dt)  # (R, N) yaw updated before the position, as in PythonRobotics
    step = samples[:, 0:1] * p.dt  # (R, 1) [m] per step
    x = pose[0] + np.cumsum(step * np.cos(yaw), axis=1)
    y = pose[1] + np.cumsum(step * np.sin(yaw), axis=1)
    return np.stack([x, y, yaw], axis=-1)


def point_clearance(xy: np.ndarray, costmap: Costmap, outside: float) -> np.ndarray:
    """Clearance [m] (...,) of points (..., 2) from the costmap's distance transform; `outside` off the map."""
    g = costmap.grid
    ix = np.floor((xy[..., 0] - g.x_min) / g.resolution).astype(np.int64)
    iy = np.floor((xy[..., 1] - g.y_min) / g.resolution).astype(np.int64)
    inside = (ix >= 0) & (ix < g.nx) & (iy >= 0) & (iy < g.ny)
    out = np.full(ix.shape, outside, dtype=np.float64)
    out[inside] = costmap.clearance[ix[inside], iy[inside]]
    return out


def trajectory_clearance(trajectories: np.ndarray, costmap: Costmap, p: DWAParams) -> np.ndarray:
    """Clearance [m] (R, N) of every rolled-out pose (poses off the map: clearance_max)."""
    return point_clearance(trajectories[..., :2], costmap, p.clearance_max)


def _minmax(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Min-max normalisation (R,) over the valid entries (0 where all valid values are equal or none is valid)."""
    if not valid.any():
        return np.zeros_like(values)
    lo, hi = values[valid].min(), values[valid].max()
    return (values - lo) / (hi - lo) if hi > lo else np.zeros_like(values)


def score_trajectories(
    trajectories: np.ndarray,
    samples: np.ndarray,
    clearance: np.ndarray,
    goal: np.ndarray,
    p: DWAParams,
    current_clearance: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Scores (R,) (-inf where invalid) and validity (R,) of rollouts against a goal (2,) [m].

    Invalid: a pose closer to an obstacle than robot_radius, or than `current_clearance` [m] when the
    robot already stands within robot_radius (so it may move away from an obstacle it is too close to).
    While some rollouts are invalid the heading weight is scaled by caution_heading_scale.
    """
    min_clear = clearance.min(axis=1)  # (R,)
    valid = min_clear >= min(p.robot_radius, current_clearance)
    final = trajectories[:, -1]  # (R, 3)
    bearing = np.arctan2(goal[1] - final[:, 1], goal[0] - final[:, 0])
    heading = 1.0 - np.abs(np.angle(np.exp(1j * (bearing - final[:, 2])))) / np.pi  # 1 = facing the goal
    d = np.minimum(clearance[:, -1], p.clearance_max)  # [m] final pose to the nearest obstacle
    w_heading = p.heading_weight * (p.caution_heading_scale if not valid.all() else 1.0)
    score = (
        w_heading * _minmax(heading, valid)
        + p.clearance_weight * _minmax(d * np.exp(d), valid)
        + p.velocity_weight * _minmax(samples[:, 0], valid)
    )
    return np.where(valid, score, -np.inf), valid


def brake(v: float, w: float, p: DWAParams) -> tuple[float, float]:
    """Command (v, w) that slows down towards standstill at the acceleration limits."""
    dv, dw = p.accel_v * p.control_period, p.accel_w * p.control_period
    return float(np.sign(v) * max(abs(v) - dv, 0.0)), float(np.sign(w) * max(abs(w) - dw, 0.0))


def plan(
    pose: np.ndarray, velocity: tuple[float, float], goal: np.ndarray, costmap: Costmap, p: DWAParams
) -> DWAResult:
    """One DWA cycle from pose (3,) [x, y, yaw] at velocity (v, w) towards goal (2,) on a costmap."""
    pose = np.asarray(pose, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    v, w = float(velocity[0]), float(velocity[1])
    samples = sample_velocities(dynamic_window(v, w, p), p)
    traj = predict_trajectories(pose, samples, p)
    clearance = trajectory_clearance(traj, costmap, p)
    here = float(point_clearance(pose[None, :2], costmap, p.clearance_max)[0])
    score, valid = score_trajectories(traj, samples, clearance, goal, p, here)
    if not valid.any():
        bv, bw = brake(v, w, p)
        return DWAResult(bv, bw, -1, samples, traj, valid, score)
    best = int(np.argmax(score))
    return DWAResult(float(samples[best, 0]), float(samples[best, 1]), best, samples, traj, valid, score)
