"""Elevation maps for the geometric baselines: per-scan highest point per cell, pose-fused running mean.

Per scan (LeSTA, ETH elevation mapping's simplest form): each cell keeps the highest point that falls in
it, NaN where no point does. Over scans: a world-fixed grid keeps the running mean of the per-scan
elevations of every cell it has seen (sum and count, so adding a scan is two `bincount`s).
All grids are `Grid` values with arrays indexed [ix, iy] (DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gsat.bev import Grid


def cell_maxima(cells: np.ndarray, z: np.ndarray, n: int) -> np.ndarray:
    """Highest z (n,) float32 [m] per flat cell index of points in cells (K,) with heights z (K,); NaN where none."""
    flat = np.full(n, -np.inf)
    np.maximum.at(flat, cells, z)
    flat[np.isneginf(flat)] = np.nan
    return flat.astype(np.float32)


def elevation_grid(points: np.ndarray, grid: Grid, z_min: float = -np.inf, z_max: float = np.inf) -> np.ndarray:
    """Highest z [m] per cell (nx, ny) float32 of points (N, >=3) with z in [z_min, z_max]; NaN where empty."""
    pts = np.asarray(points)
    z = pts[:, 2].astype(np.float64)
    ix, iy, inside = grid.cell_index(pts)
    keep = inside & (z >= z_min) & (z <= z_max) & np.isfinite(z)
    return cell_maxima(ix[keep] * grid.ny + iy[keep], z[keep], grid.nx * grid.ny).reshape(grid.nx, grid.ny)


def transform_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (N, >=3) through a 4x4 pose (target <- source); extra columns kept, float64."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[:, :3] = out[:, :3] @ np.asarray(pose)[:3, :3].T + np.asarray(pose)[:3, 3]
    return out


def yaw_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """4x4 pose (world <- levelled sensor) from a position [m] and a heading [rad]."""
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = (x, y, z)
    return pose


def local_cell_lookup(local: Grid, pose: np.ndarray, world: Grid) -> tuple[np.ndarray, np.ndarray]:
    """World cell (flat index, (nx*ny,) int64) under each local cell centre and the mask of those inside.

    `pose` is world <- local (levelled sensor frame: only its yaw and translation are used).
    """
    cx, cy = local.cell_centers()
    gx, gy = np.meshgrid(cx, cy, indexing="ij")  # (nx, ny) local cell centres [m]
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    wx = c * gx - s * gy + pose[0, 3]
    wy = s * gx + c * gy + pose[1, 3]
    ix, iy, inside = world.cell_index(np.stack([wx.ravel(), wy.ravel()], axis=1))
    return np.where(inside, ix * world.ny + iy, 0), inside


@dataclass
class FusedElevationMap:
    """World-fixed elevation map: running mean over scans of each scan's highest point per cell."""

    grid: Grid  # world frame
    z_min: float = -np.inf  # [m] crop of the points, in the sensor's levelled frame
    z_max: float = np.inf  # [m]
    total: np.ndarray = field(init=False)  # (nx, ny) float64 sum of per-scan elevations [m]
    count: np.ndarray = field(init=False)  # (nx, ny) int64 number of scans that saw the cell
    scans: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.total = np.zeros(self.grid.shape)
        self.count = np.zeros(self.grid.shape, dtype=np.int64)

    def add_scan(self, points: np.ndarray, pose: np.ndarray) -> None:
        """Fuse one scan: points (N, >=3) in the sensor frame, pose (4, 4) world <- sensor."""
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        # crop in the levelled sensor frame: z measured along gravity from the sensor
        rot = np.asarray(pose, dtype=np.float64)[:3, :3]
        z_level = pts @ rot[2]  # (N,) world-aligned height above the sensor [m]
        keep = (z_level >= self.z_min) & (z_level <= self.z_max)
        world = transform_points(pts[keep], pose)
        ix, iy, inside = self.grid.cell_index(world)
        inside &= np.isfinite(world[:, 2])
        ix, iy, z = ix[inside], iy[inside], world[inside, 2]
        if len(z) == 0:
            self.scans += 1
            return
        # the scan's highest point per cell on its bounding box of cells only (not the whole world grid)
        x0, y0 = int(ix.min()), int(iy.min())
        w, h = int(ix.max()) - x0 + 1, int(iy.max()) - y0 + 1
        self.add_elevation(cell_maxima((ix - x0) * h + (iy - y0), z, w * h).reshape(w, h), at=(x0, y0))

    def add_elevation(self, elevation: np.ndarray, at: tuple[int, int] = (0, 0)) -> None:
        """Fuse one per-scan elevation grid (w, h) [m] of this map's cells from cell `at` on; NaN cells are ignored."""
        x0, y0 = at
        w, h = elevation.shape
        seen = np.isfinite(elevation)
        self.total[x0 : x0 + w, y0 : y0 + h][seen] += elevation[seen]
        self.count[x0 : x0 + w, y0 : y0 + h][seen] += 1
        self.scans += 1

    @property
    def elevation(self) -> np.ndarray:
        """Mean elevation (nx, ny) float32 [m], NaN where no scan saw the cell."""
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(self.count > 0, self.total / np.maximum(self.count, 1), np.nan)
        return out.astype(np.float32)

    def local_elevation(self, local: Grid, pose: np.ndarray) -> np.ndarray:
        """The fused map resampled on a robot-centric grid (nx, ny) float32 [m], heights relative to the sensor.

        `pose` (4, 4) world <- sensor; the local grid is the sensor's levelled frame (yaw kept), so the
        result is what a per-scan `elevation_grid` of the levelled scan would show, but fused.
        """
        cell, inside = local_cell_lookup(local, pose, self.grid)
        count = np.where(inside, self.count.ravel()[cell], 0)  # only the looked-up cells are averaged
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = (self.total.ravel()[cell] / np.maximum(count, 1)).astype(np.float32).astype(np.float64)
        out = np.where(count > 0, mean, np.nan) - pose[2, 3]
        return out.reshape(local.shape).astype(np.float32)
