"""Traversability mapping: per-scan robot-centric local maps and a world map fused along the trajectory.

Every method (GSAT, DEM-Trav, LeSTA) produces the same `LocalMap` layers from a levelled scan, so maps,
costmaps, bags and evaluations are built the same way for all of them:

  traversability  [0, 1], 1 = traversable (GSAT: the tau head), NaN unknown
  anomaly         GSAT: d / r (> 1 outside the positive hypersphere); baselines: 1 - traversability
  normal          1 where the method calls the cell traversable (GSAT: d <= r), 0 where not, NaN unknown
  elevation       highest point per cell [m] (local: above the sensor; world map: world z)
  observed        the cell holds at least one point

The world map fuses traversability in log-odds (clamped), so a single noisy scan cannot flip a cell,
and keeps running means of the other layers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gsat.bev import Grid

LAYERS = ("traversability", "anomaly", "normal", "elevation", "observed")


@dataclass
class LocalMap:
    """Map layers (nx, ny) on a grid; float32 with NaN = unknown, `observed` bool."""

    grid: Grid
    traversability: np.ndarray
    anomaly: np.ndarray
    normal: np.ndarray
    elevation: np.ndarray
    observed: np.ndarray

    def layers(self) -> dict[str, np.ndarray]:
        """The layers by name, in LAYERS order (for writers that iterate over layers)."""
        return {name: getattr(self, name) for name in LAYERS}


def elevation_layer(points: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Highest z per cell (nx, ny) float32 (NaN empty) and the observed mask of points (N, >=3)."""
    from gsat.baselines.elevation import elevation_grid

    elevation = elevation_grid(points, grid)
    return elevation, np.isfinite(elevation)


def steep_cells(points: np.ndarray, grid: Grid, limit_deg: float, radius: float = 0.45, r_min: float = 0.0,
                r_max: float = np.inf) -> np.ndarray:
    """Cells (nx, ny) bool whose local ground slope exceeds limit_deg [deg], at r_min..r_max [m] from the sensor.

    The slope is `gsat.bev.local_slope`: a least-squares plane through the lowest z of the occupied cells within
    half-width radius [m] of each cell, of a levelled scan (N, >=3) in the sensor frame (z up, the sensor at the
    grid's origin). Range is that of the cell centre; near the sensor a spinning LiDAR sees little ground and
    the plane is biased, so r_min keeps the test where the estimate holds (docs/results.md).
    """
    from gsat.baselines.elevation import cell_maxima
    from gsat.bev import local_slope

    pts = np.asarray(points)
    ix, iy, inside = grid.cell_index(pts)
    inside &= np.isfinite(pts[:, 2])
    low = -cell_maxima(ix[inside] * grid.ny + iy[inside], -pts[inside, 2], grid.nx * grid.ny)  # lowest z [m], NaN empty
    cells = np.flatnonzero(np.isfinite(low))  # (P,) occupied cells
    out = np.zeros(grid.nx * grid.ny, dtype=bool)
    if len(cells) == 0:
        return out.reshape(grid.shape)
    tan = local_slope(cells, low[cells], grid, radius)  # (P,)
    cx, cy = grid.cell_centers()
    rng = np.hypot(cx[cells // grid.ny], cy[cells % grid.ny])  # (P,) range of the cell centres [m]
    out[cells] = (tan > np.tan(np.radians(limit_deg))) & (rng >= r_min) & (rng <= r_max)
    return out.reshape(grid.shape)


def costmap_from_traversability(trav: np.ndarray) -> np.ndarray:
    """Occupancy costs (nx, ny) int8: round(100 * (1 - traversability)), -1 where unknown."""
    cost = np.full(trav.shape, -1, dtype=np.int8)
    known = np.isfinite(trav)
    cost[known] = np.rint(100.0 * (1.0 - np.clip(trav[known], 0.0, 1.0))).astype(np.int8)
    return cost


# ----------------------------------------------------------------------------- world map


def world_grid_for(poses: np.ndarray, local: Grid, resolution: float | None = None) -> Grid:
    """World-fixed grid covering every local map along poses (K, 4, 4), aligned to the resolution."""
    res = resolution or local.resolution
    reach = 0.5 * float(np.hypot(local.x_max - local.x_min, local.y_max - local.y_min)) + res
    xy = poses[:, :2, 3]
    lo = np.floor((xy.min(axis=0) - reach) / res) * res
    hi = np.ceil((xy.max(axis=0) + reach) / res) * res
    n = np.rint((hi - lo) / res).astype(int)
    return Grid(float(lo[0]), float(lo[1]), float(res), int(n[0]), int(n[1]))


def world_lookup(local: Grid, pose: np.ndarray, world: Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the world cells under a local map: world flat indices (C,), local flat indices (C,), and dz.

    Inverse mapping: each world cell whose centre falls inside the local grid (placed by the pose's yaw
    and translation, pose = world <- levelled sensor) takes the local cell under its centre, so a world
    map gets no holes from the rotation. dz is the pose's z [m] (local elevations are above the sensor).
    """
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    reach = 0.5 * float(np.hypot(local.x_max - local.x_min, local.y_max - local.y_min))
    x0, y0 = pose[0, 3], pose[1, 3]
    i0 = max(int(np.floor((x0 - reach - world.x_min) / world.resolution)), 0)
    i1 = min(int(np.ceil((x0 + reach - world.x_min) / world.resolution)) + 1, world.nx)
    j0 = max(int(np.floor((y0 - reach - world.y_min) / world.resolution)), 0)
    j1 = min(int(np.ceil((y0 + reach - world.y_min) / world.resolution)) + 1, world.ny)
    if i0 >= i1 or j0 >= j1:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.float64(pose[2, 3])
    wi, wj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
    wx = world.x_min + (wi.ravel() + 0.5) * world.resolution - x0  # (C,) [m] relative to the sensor
    wy = world.y_min + (wj.ravel() + 0.5) * world.resolution - y0
    lx = c * wx + s * wy  # rotate into the levelled sensor frame
    ly = -s * wx + c * wy
    li, lj, inside = local.cell_index(np.stack([lx, ly], axis=1))
    world_flat = (wi.ravel() * world.ny + wj.ravel())[inside]
    return world_flat, (li * local.ny + lj)[inside], np.float64(pose[2, 3])


@dataclass
class FusedMap:
    """World-fixed map: log-odds traversability, running means of anomaly/normal/elevation, hit counts."""

    grid: Grid
    p_clip: float = 0.1  # per-observation probabilities are clipped to [p_clip, 1 - p_clip]
    l_max: float = 3.5  # log-odds clamp (|L| <= l_max, p in [0.03, 0.97])
    logodds: np.ndarray = field(init=False)
    sums: dict = field(init=False)
    count: np.ndarray = field(init=False)  # scans that observed each cell
    trajectory: list = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        n = self.grid.nx * self.grid.ny
        self.logodds = np.zeros(n)
        self.sums = {name: np.zeros(n) for name in ("anomaly", "normal", "elevation")}
        self.count = np.zeros(n, dtype=np.int64)

    def add(self, local: LocalMap, pose: np.ndarray) -> None:
        """Fuse one local map; pose (4, 4) world <- sensor (only yaw and translation are used)."""
        self.trajectory.append(np.asarray(pose[:3, 3], dtype=np.float64))
        world, cell, dz = world_lookup(local.grid, pose, self.grid)
        trav = local.traversability.ravel()[cell]
        seen = local.observed.ravel()[cell] & np.isfinite(trav)
        world, cell, trav = world[seen], cell[seen], trav[seen]
        p = np.clip(trav.astype(np.float64), self.p_clip, 1.0 - self.p_clip)
        self.logodds[world] = np.clip(self.logodds[world] + np.log(p / (1.0 - p)), -self.l_max, self.l_max)
        self.count[world] += 1
        for name in ("anomaly", "normal"):
            self.sums[name][world] += np.nan_to_num(getattr(local, name).ravel()[cell], nan=0.0)
        self.sums["elevation"][world] += np.nan_to_num(local.elevation.ravel()[cell], nan=0.0) + dz

    def local_map(self) -> LocalMap:
        """The fused layers as a LocalMap on the world grid."""
        seen = self.count > 0
        n = np.maximum(self.count, 1)

        def mean(name: str) -> np.ndarray:
            return np.where(seen, self.sums[name] / n, np.nan).astype(np.float32).reshape(self.grid.shape)

        trav = np.where(seen, 1.0 / (1.0 + np.exp(-self.logodds)), np.nan).astype(np.float32)
        return LocalMap(self.grid, trav.reshape(self.grid.shape), mean("anomaly"), mean("normal"),
                        mean("elevation"), seen.reshape(self.grid.shape))



def map_frames(frames, predictor, world: Grid | None = None, on_scan=None, progress: bool = False,
               total: int | None = None) -> FusedMap | None:
    """Run a predictor over frames (sensor-frame scans with poses), streaming; returns the fused world map.

    `predictor.predict(levelled points) -> LocalMap`; `on_scan(frame, local_map)` is called for every scan
    (writers stream their outputs there, so memory stays flat in the length of the sequence). Without a
    world grid no global map is fused. A predictor with `grid` and `z_range` gets only the levelled points
    inside them (`level_and_crop`: the points its layers are built from, levelled alike, ~5x faster).
    """
    from tqdm import tqdm

    from gsat.supervision import level_and_crop, level_points

    crop = getattr(predictor, "grid", None), getattr(predictor, "z_range", None)
    fused = FusedMap(world) if world is not None else None
    for frame in tqdm(frames, total=total, desc="map", unit="scan", disable=None if progress else True):
        if crop[0] is not None and crop[1] is not None:
            levelled = level_and_crop(frame.points, frame.pose, crop[0], crop[1])
        else:
            levelled = level_points(frame.points, frame.pose)
        local = predictor.predict(levelled)
        if fused is not None:
            fused.add(local, frame.pose)
        if on_scan is not None:
            on_scan(frame, local)
    return fused
