"""Geometric augmentations of training samples (paper Sec. III-D): flip, yaw, ground-based pitch.

One rotation-like matrix A = R_y(theta_r) @ R_z(psi) @ S_x is drawn per sample and applied to the points
AND to the supervising trajectory (positions and headings), so the supervision grid G rasterised after
augmentation stays aligned with the points. Training samples only: validation data and the hypersphere
centre/radius passes use the raw samples.

Pitch ("single ground segment" rule): a vectorized RANSAC fits the dominant near-horizontal plane to a
random subset of the points within `ground_range` of the sensor; the scan qualifies when
  1. that plane holds at least `min_ground_fraction` of the subset (it is the dominant ground),
  2. a second RANSAC on the remaining LOW points (within `ground_band` of the first plane) finds no plane
     with at least `second_min_fraction` x (first plane's inliers) inliers whose normal differs from the
     first by more than `second_normal_tol` (a second ground segment: ramp, hillside, terrace slope),
  3. the slope theta = acos(n . e_z) is below `max_ground_slope`.
Then theta_r ~ U[-theta, theta] and the scan is rotated by R_y(theta_r) (paper: f_g = R_y(theta_r) p).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from gsat.data.frame import Sample


@dataclass(frozen=True)
class AugmentParams:
    """Plain arguments of the augmentations (see `AugmentConfig`); angles in radians, lengths in metres."""

    flip: bool = True
    flip_prob: float = 0.5
    yaw: bool = True
    yaw_max: float = math.radians(90.0)  # psi ~ U[-yaw_max, yaw_max]
    pitch: bool = True
    max_ground_slope: float = math.radians(10.0)  # pitch only below this ground slope
    ransac_threshold: float = 0.1  # [m] inlier distance to a plane
    ransac_iterations: int = 64  # hypotheses, all evaluated at once
    ransac_points: int = 2000  # random subset size
    ground_range: float = 15.0  # [m] only points within this xy range of the sensor are fitted
    max_plane_tilt: float = math.radians(30.0)  # hypotheses steeper than this are not ground
    min_ground_fraction: float = 0.2  # rule 1
    ground_band: float = 1.0  # [m] rule 2: "low" points
    second_min_fraction: float = 0.1  # rule 2
    second_normal_tol: float = math.radians(3.0)  # rule 2


def augment_params(cfg) -> AugmentParams:
    """Factory: plain augmentation parameters from an `AugmentConfig`."""
    return AugmentParams(
        flip=cfg.flip,
        flip_prob=cfg.flip_prob,
        yaw=cfg.yaw,
        yaw_max=math.radians(cfg.yaw_max_deg),
        pitch=cfg.pitch,
        max_ground_slope=math.radians(cfg.pitch_max_ground_slope_deg),
        ransac_threshold=cfg.ransac_threshold,
        ransac_iterations=cfg.ransac_iterations,
    )


# ----------------------------------------------------------------------------- transforms


def flip_matrix() -> np.ndarray:
    """S_x = diag(-1, 1, 1): reflection x -> -x across the yz plane."""
    return np.diag([-1.0, 1.0, 1.0])


def rot_z(psi: float) -> np.ndarray:
    """R_z(psi), yaw [rad] about +z."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(theta: float) -> np.ndarray:
    """R_y(theta), pitch [rad] about +y (positive theta takes +x towards -z)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def transform_points(points: np.ndarray, a: np.ndarray) -> np.ndarray:
    """New array (N, C): xyz of points (N, >=3) mapped by a (3, 3); extra columns (intensity) kept."""
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, :3] = points[:, :3] @ a.T.astype(np.float32)
    return out


def transform_trajectory(traj: np.ndarray, a: np.ndarray) -> np.ndarray:
    """New trajectory (K, 4): positions mapped by a (3, 3), headings [rad] of the mapped direction (wrapped)."""
    out = np.array(traj, dtype=np.float32, copy=True)
    out[:, :3] = traj[:, :3] @ a.T.astype(np.float32)
    h = traj[:, 3].astype(np.float64)
    direction = np.stack([np.cos(h), np.sin(h), np.zeros_like(h)], axis=1) @ a.T  # (K, 3)
    out[:, 3] = np.arctan2(direction[:, 1], direction[:, 0])
    return out


# ----------------------------------------------------------------------------- ground plane


@dataclass
class GroundPlane:
    """Plane n . p + d = 0 with unit normal n (n_z > 0) and its inlier count on the fitted subset."""

    normal: np.ndarray  # (3,)
    offset: float  # d [m]
    inliers: int

    @property
    def slope(self) -> float:
        """theta = acos(n . e_z) [rad]."""
        return float(math.acos(min(1.0, abs(float(self.normal[2])))))

    def height(self, xyz: np.ndarray) -> np.ndarray:
        """Signed height (N,) [m] of points (N, 3) above the plane."""
        return xyz @ self.normal + self.offset


@dataclass
class GroundCheck:
    """Outcome of the single-ground-segment rule for one scan."""

    plane: GroundPlane | None
    second: GroundPlane | None  # a second ground segment, if found
    n_points: int  # size of the fitted subset
    eligible: bool  # pitch augmentation allowed
    reason: str  # "ok" or why not


def ransac_plane(
    xyz: np.ndarray, rng: np.random.Generator, iterations: int, threshold: float, max_tilt: float
) -> GroundPlane | None:
    """Best near-horizontal plane of points (S, 3): all hypotheses scored at once, then one LSQ refit."""
    s = len(xyz)
    if s < 3:
        return None
    tri = xyz[rng.integers(0, s, size=(iterations, 3))]  # (H, 3, 3) three points per hypothesis
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (H, 3)
    norm = np.linalg.norm(n, axis=1)  # (H,)
    n = n / np.maximum(norm, 1e-12)[:, None]
    n *= np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]  # orient up
    d = -(n * tri[:, 0]).sum(axis=1)  # (H,)
    valid = (norm > 1e-9) & (n[:, 2] >= math.cos(max_tilt))
    if not valid.any():
        return None
    score = (np.abs(xyz @ n.T + d[None, :]) < threshold).sum(axis=0)  # (H,) inliers per hypothesis
    score[~valid] = -1
    best = int(np.argmax(score))
    inl = np.abs(xyz @ n[best] + d[best]) < threshold  # (S,)
    if inl.sum() < 3:
        return None
    # Least-squares refit: normal = eigenvector of the smallest eigenvalue of the inliers' covariance.
    pts = xyz[inl]
    mu = pts.mean(axis=0)
    _, vecs = np.linalg.eigh((pts - mu).T @ (pts - mu))
    normal = vecs[:, 0] * (1.0 if vecs[2, 0] >= 0 else -1.0)
    if normal[2] < math.cos(max_tilt):  # degenerate refit: keep the hypothesis
        normal, offset = n[best], float(d[best])
    else:
        offset = float(-normal @ mu)
    count = int((np.abs(xyz @ normal + offset) < threshold).sum())
    return GroundPlane(normal=normal, offset=offset, inliers=count)


def normal_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle [rad] between two unit normals."""
    return float(math.acos(min(1.0, abs(float(a @ b)))))


def ground_check(points: np.ndarray, rng: np.random.Generator, params: AugmentParams) -> GroundCheck:
    """Fit the ground plane on a random subset and apply the single-ground-segment rule (module doc)."""
    if len(points) == 0:
        return GroundCheck(None, None, 0, False, "no points")
    sub = points[rng.integers(0, len(points), size=params.ransac_points), :3].astype(np.float64)  # (S, 3)
    sub = sub[sub[:, 0] ** 2 + sub[:, 1] ** 2 <= params.ground_range**2]
    fit = dict(iterations=params.ransac_iterations, threshold=params.ransac_threshold, max_tilt=params.max_plane_tilt)
    plane = ransac_plane(sub, rng, **fit)
    if plane is None:
        return GroundCheck(None, None, len(sub), False, "no ground plane")
    if plane.inliers < params.min_ground_fraction * len(sub):
        return GroundCheck(plane, None, len(sub), False, "ground plane not dominant")
    h = plane.height(sub)
    rest = sub[(np.abs(h) >= params.ransac_threshold) & (np.abs(h) <= params.ground_band)]  # low non-inliers
    second = ransac_plane(rest, rng, **fit)
    many = second is not None and second.inliers >= max(3, params.second_min_fraction * plane.inliers)
    if many and normal_angle(plane.normal, second.normal) > params.second_normal_tol:
        return GroundCheck(plane, second, len(sub), False, "second ground segment")
    if plane.slope >= params.max_ground_slope:
        return GroundCheck(plane, None, len(sub), False, "ground too steep")
    return GroundCheck(plane, None, len(sub), True, "ok")


# ----------------------------------------------------------------------------- augmentation


@dataclass
class AugmentRecord:
    """What was applied to one sample."""

    flipped: bool
    yaw: float  # psi [rad]
    pitch: float  # theta_r [rad], 0 when not applied
    max_pitch: float  # theta [rad] bounding |theta_r|, 0 when pitch not applied
    ground: GroundCheck | None  # None when pitch is switched off
    matrix: np.ndarray  # (3, 3) A applied to points and trajectory


def draw_augmentation(points: np.ndarray, rng: np.random.Generator, params: AugmentParams,
                      ground: GroundCheck | None = None) -> AugmentRecord:
    """Draw flip, yaw and pitch for one scan (N, >=3); always consumes 4 draws of `rng` (ablation-stable).

    ground: the scan's `ground_check` when already known (a property of the raw scan: the training data
    keeps one per sample, so RANSAC runs once per scan, not once per epoch); computed here otherwise.
    """
    u_flip, u_yaw, u_pitch = rng.random(3)
    ransac_seed = rng.integers(2**63)
    flipped = bool(params.flip and u_flip < params.flip_prob)
    psi = float(params.yaw_max * (2.0 * u_yaw - 1.0)) if params.yaw else 0.0
    theta, theta_r = 0.0, 0.0
    if not params.pitch:
        ground = None
    elif ground is None:
        ground = ground_check(points, np.random.default_rng(ransac_seed), params)
    if ground is not None and ground.eligible:
        theta = ground.plane.slope
        theta_r = float(theta * (2.0 * u_pitch - 1.0))  # U[-theta, theta]
    a = rot_y(theta_r) @ rot_z(psi) @ (flip_matrix() if flipped else np.eye(3))
    return AugmentRecord(flipped, psi, theta_r, theta, ground, a)


def augment(
    points: np.ndarray, traj: np.ndarray, rng: np.random.Generator, params: AugmentParams,
    ground: GroundCheck | None = None,
) -> tuple[np.ndarray, np.ndarray, AugmentRecord]:
    """Augmented points (N, C) and trajectory (K, 4), same point order, and the record of what was applied.

    ground: the raw scan's `ground_check`, if known (see `draw_augmentation`).
    """
    rec = draw_augmentation(points, rng, params, ground)
    if np.allclose(rec.matrix, np.eye(3)):
        return np.array(points, dtype=np.float32, copy=True), np.array(traj, dtype=np.float32, copy=True), rec
    return transform_points(points, rec.matrix), transform_trajectory(traj, rec.matrix), rec


def augment_sample(sample: Sample, rng: np.random.Generator, params: AugmentParams) -> tuple[Sample, AugmentRecord]:
    """Augmented copy of a training sample (points, traj; tau and per-point semantics unchanged)."""
    points, traj, rec = augment(sample.points, sample.traj, rng, params)
    return dataclasses.replace(sample, points=points, traj=traj), rec
