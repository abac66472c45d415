"""Frame: one LiDAR scan with its pose, stamp, velocities and optional labels (the readers' output)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class DataError(ValueError):
    """A dataset file is missing, malformed or inconsistent; the message names the file."""


@dataclass
class Frame:
    """One scan as the readers deliver it; points in the sensor frame, pose world <- sensor."""

    points: np.ndarray  # (N, 4) float32: x, y, z [m], intensity; no-returns already dropped
    pose: np.ndarray  # (4, 4) float64: world <- sensor (KITTI convention)
    stamp: float  # [s]
    labels: np.ndarray | None = None  # (N,) uint32 SemanticKITTI encoding (semantic = & 0xFFFF)
    cmd_vel: np.ndarray | None = None  # (3,) float64 commanded [vx m/s, vy m/s, wz rad/s], body frame
    meas_vel: np.ndarray | None = None  # (3,) float64 measured [vx m/s, vy m/s, wz rad/s], body frame
    index: int = -1  # position of the scan in its sequence

    @property
    def semantic(self) -> np.ndarray | None:
        """Semantic class id per point, (N,) uint16, or None without labels."""
        if self.labels is None:
            return None
        return (self.labels & 0xFFFF).astype(np.uint16)


def finite_returns(points: np.ndarray) -> np.ndarray:
    """Mask (N,) of points that are real returns: finite and not exactly (0, 0, 0).

    |x| + |y| + |z| is NaN/inf when any coordinate is, and 0 only for the no-return point (contiguous
    column arithmetic: ~15x faster than testing the (N, 3) slice row by row).
    """
    s = np.abs(points[:, 0])
    s += np.abs(points[:, 1])
    s += np.abs(points[:, 2])
    return np.isfinite(s) & (s > 0)


@dataclass
class Sample:
    """One training/evaluation sample in the levelled, sensor-centred frame of its scan."""

    points: np.ndarray  # (N, 4) float32: x, y, z [m] levelled (z up, x = sensor heading), intensity
    traj: np.ndarray  # (K, 4) float32: supervising poses x, y, z [m], heading [rad], same frame
    tau: np.ndarray  # (K,) float32 traversability score of each supervising pose
    semantic: np.ndarray | None = None  # (N,) uint16 semantic class per point, or None
    sequence: str = ""
    index: int = -1  # scan index in its sequence
    stamp: float = 0.0  # [s]
