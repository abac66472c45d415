"""Obstacle probes: a vertical wall ray-cast into a recorded scan (does a method map what stands on the ground?).

A wall is a vertical rectangle in the levelled sensor frame (the frame of the cached samples): centred
`distance` [m] from the sensor along the heading `yaw` [rad], perpendicular to it, `width` [m] wide,
from `z_bottom` to `z_top` [m] above the local ground. Every ray (sensor origin -> point) that meets
the wall before its own return is cut at the wall, so the scan keeps its point count and ordering and
gains the wall's face and the shadow behind it; rays that end before the wall are untouched. The local
ground is the median z of the returns within `ground_band` of the wall's range. Nothing else of the
scene changes, so a method's prediction at the wall cells can be compared with its prediction at the
same cells without the wall (`benchmarks/bench_obstacles.py`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from gsat.bev import Grid


def wall_ground(points: np.ndarray, distance: float, band: float = 0.75) -> float:
    """Median z [m] of the returns whose horizontal range lies within `band` of `distance` (nan when none)."""
    rng = np.hypot(points[:, 0], points[:, 1])
    near = np.abs(rng - distance) < band
    return float(np.median(points[near, 2])) if near.any() else float("nan")


def insert_wall(points: np.ndarray, distance: float, yaw: float, z_bottom: float, z_top: float,
                width: float = 1.5, ground_z: float | None = None, ground_band: float = 0.75
                ) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, C) with the wall ray-cast in (same N, columns after xyz kept) and the mask (N,) of cut rays.

    points (N, >=3) [m] in the levelled sensor frame; z_bottom < z_top [m] above the ground (`ground_z`, or
    estimated with `wall_ground`). The wall plane is x' = distance in the frame rotated by yaw.
    """
    if not z_top > z_bottom:
        raise ValueError(f"wall z_top ({z_top}) must lie above z_bottom ({z_bottom})")
    if distance <= 0 or width <= 0:
        raise ValueError(f"wall distance ({distance}) and width ({width}) must be positive")
    g = wall_ground(points, distance, ground_band) if ground_z is None else float(ground_z)
    if not np.isfinite(g):
        return points.copy(), np.zeros(len(points), dtype=bool)
    xyz = points[:, :3].astype(np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    along = c * xyz[:, 0] + s * xyz[:, 1]  # (N,) [m] along the heading
    lateral = -s * xyz[:, 0] + c * xyz[:, 1]  # (N,) [m]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(along > 1e-9, distance / along, np.inf)  # (N,) fraction of the ray at the plane
        y_hit, z_hit = t * lateral, t * xyz[:, 2]  # nan / inf where the ray never meets the plane
    cut = (t < 1.0) & (np.abs(y_hit) <= 0.5 * width) & (z_hit >= g + z_bottom) & (z_hit <= g + z_top)
    out = points.copy()
    out[cut, :3] = (xyz[cut] * t[cut, None]).astype(points.dtype)
    return out, cut


def wall_cells(grid: Grid, distance: float, yaw: float, width: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Unique cells (ix, iy) of `grid` that the wall's footprint segment crosses (inside the grid only)."""
    n = max(2, int(np.ceil(4 * width / grid.resolution)) + 1)
    u = np.linspace(-0.5 * width, 0.5 * width, n)
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = c * distance - s * u, s * distance + c * u
    ix = np.floor((x - grid.x_min) / grid.resolution).astype(np.int64)
    iy = np.floor((y - grid.y_min) / grid.resolution).astype(np.int64)
    inside = (ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)
    flat = np.unique(ix[inside] * grid.ny + iy[inside])
    return flat // grid.ny, flat % grid.ny


def wall_probe(predictors: Mapping, scans: Iterable[np.ndarray], distances: list[float], heights: list[float],
               width: float = 1.5, seed: int = 0) -> dict:
    """Per method and wall: the share of the wall's cells called traversable with the wall and without it.

    predictors: {name: object with `.grid` and `.predict(points) -> LocalMap`}; scans: point arrays (N, >=3)
    in the levelled sensor frame. Each scan gets one wall per distance [m] (random heading, drawn from
    `seed`) for each height [m], from the ground up. Returns {name: {"<d>m_<h>m": {"cells",
    "traversable", "traversable_without", "normal", "normal_without"}}} over the cells observed in both
    predictions ("normal": the predictor's `normal` layer, d <= r for GSAT; NaN layers count as 0).
    """
    counts: dict = {}
    rng = np.random.default_rng(seed)
    for pts in scans:
        base = {name: p.predict(pts) for name, p in predictors.items()}
        for dist in distances:
            yaw = float(rng.uniform(-np.pi, np.pi))
            ground = wall_ground(pts, dist)  # the same for every height of this wall
            cells = {name: wall_cells(p.grid, dist, yaw, width) for name, p in predictors.items()}
            for h in heights:
                walled, cut = insert_wall(pts, dist, yaw, 0.0, h, width, ground_z=ground)
                if not cut.any():
                    continue
                for name, p in predictors.items():
                    ix, iy = cells[name]
                    m0, m1 = base[name], p.predict(walled)
                    seen = m1.observed[ix, iy] & m0.observed[ix, iy]  # (C,) cells both predictions hold
                    row = counts.setdefault(name, {}).setdefault(f"{dist:g}m_{h:g}m", np.zeros(5))
                    row += [seen.sum(), (m1.traversability[ix, iy][seen] >= 0.5).sum(),
                            (m0.traversability[ix, iy][seen] >= 0.5).sum(),
                            np.nan_to_num(m1.normal[ix, iy][seen]).sum(), np.nan_to_num(m0.normal[ix, iy][seen]).sum()]
    out: dict = {}
    for name, rows in counts.items():
        for key, (n, t1, t0, n1, n0) in rows.items():
            k = max(n, 1)
            out.setdefault(name, {})[key] = {"cells": int(n), "traversable": t1 / k, "traversable_without": t0 / k,
                                             "normal": n1 / k, "normal_without": n0 / k}
    return out
