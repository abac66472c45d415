"""Synthetic obstacles ray-cast into training scans (an option beyond the paper; off by default).

GSAT learns obstacles only from what the robot never drove over, and the split files an unlabeled cell
as anomalous only when its latent is already far from the positives. Small solid obstacles (rocks a
little taller than the platform can step over) look like the low vegetation it drives through and stay
inside the sphere. This augmentation adds such obstacles to a training scan and labels their cells as
known anomalies (supervision value `SYNTHETIC_OBSTACLE`), which the losses push out of the sphere and
regress to tau = 0, whatever their distance (`gsat.losses.cell_sets`).

Each obstacle is an ellipsoid standing on a flat, solid ground point of the scan (yawed, partly sunk).
The scan's own rays are cast against it from the sensor at the origin of the levelled frame: a ray that
meets the ellipsoid above the ground before its return moves its point onto the surface. So the faces
get the sensor's real ray density, and the ground behind falls into the obstacle's shadow. No obstacle
is put on or within `clearance` of a positive cell. Vectorized over points x obstacles.

Porous obstacles (`bushes`, beyond the solid ones): vegetation taller than the platform can push through,
the same ellipsoids with foliage in place of a surface. A ray that enters one stops at a depth drawn from
Exp(`bush_density`) [1/m] when that lies before the ellipsoid's exit and before its own return, and passes
on to its return otherwise, as the simulator's LiDAR treats bushes. Labelled as the solid ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsat.baselines.elevation import cell_maxima
from gsat.bev import Grid

SYNTHETIC_OBSTACLE = -2.0  # supervision grid value of a synthetic obstacle's cell (-1: unvisited, >= 0: tau)


@dataclass(frozen=True)
class ObstacleParams:
    """Plain arguments of the synthetic obstacles (see `AugmentConfig.obstacles*`); lengths in metres."""

    count: int = 0  # obstacles per training scan (0: off)
    height_min: float = 0.2  # top above the ground, drawn uniformly
    height_max: float = 0.5
    width_min: float = 0.3  # largest horizontal extent, drawn uniformly
    width_max: float = 1.0
    range_min: float = 1.2  # xy distance of the obstacle's centre from the sensor
    range_max: float = 6.0
    clearance: float = 0.6  # no obstacle centre this close to a positive cell
    flat: float = 0.08  # a candidate ground point's cell spans at most this much height
    # porous obstacles: vegetation taller than the platform pushes through (cast after the solid ones)
    bushes: int = 0  # per training scan (0: none)
    bush_height_min: float = 0.8
    bush_height_max: float = 1.6
    bush_width_min: float = 0.6
    bush_width_max: float = 1.6
    bush_density: float = 1.6  # [1/m] extinction: a ray stops within depth d of foliage with p = 1 - exp(-k d)


def obstacle_params(cfg) -> ObstacleParams | None:
    """Factory: obstacle parameters from an `AugmentConfig`; None when `obstacles` and `obstacle_bushes` are 0
    (the paper)."""
    if cfg.obstacles <= 0 and cfg.obstacle_bushes <= 0:
        return None
    return ObstacleParams(count=int(cfg.obstacles), height_min=cfg.obstacle_height_min,
                          height_max=cfg.obstacle_height_max, width_min=cfg.obstacle_width_min,
                          width_max=cfg.obstacle_width_max, bushes=int(cfg.obstacle_bushes),
                          bush_height_min=cfg.obstacle_bush_height_min, bush_height_max=cfg.obstacle_bush_height_max,
                          bush_width_min=cfg.obstacle_bush_width_min, bush_width_max=cfg.obstacle_bush_width_max,
                          bush_density=cfg.obstacle_bush_density)  # ranges checked with the config (`gsat.config`)


def ellipsoid_hits(dirs: np.ndarray, reach: np.ndarray, centres: np.ndarray, axes: np.ndarray,
                   yaw: np.ndarray, exits: bool = False) -> tuple[np.ndarray, ...]:
    """First entry t (N,) [m] of rays from the origin into any of K yawed ellipsoids, and which (N,).

    dirs (N, 3) unit directions, reach (N,) [m]: only entries with 0 < t < reach count (inf / -1 otherwise).
    centres (K, 3), axes (K, 3) semi-axes, yaw (K,) [rad] about +z. exits: also the exit t (N,) [m] from
    that ellipsoid (inf where none is entered).
    """
    c, s = np.cos(yaw), np.sin(yaw)  # (K,)
    o = -centres  # (K, 3) ray origin relative to each centre
    # into each ellipsoid's frame: rotate by -yaw, then scale to the unit sphere
    o_l = np.stack([c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1], o[:, 2]], axis=1) / axes  # (K, 3)
    dx, dy, dz = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]  # (N, 1)
    d_l = np.stack([(c * dx + s * dy) / axes[:, 0], (-s * dx + c * dy) / axes[:, 1],
                    np.broadcast_to(dz / axes[:, 2], (len(dirs), len(yaw)))], axis=2)  # (N, K, 3)
    a = (d_l * d_l).sum(axis=2)  # (N, K)
    b = (d_l * o_l[None]).sum(axis=2)
    cc = (o_l * o_l).sum(axis=1) - 1.0  # (K,)
    disc = b * b - a * cc
    root = np.sqrt(np.maximum(disc, 0.0))
    t = (-b - root) / a  # (N, K) near root
    ok = (disc > 0) & (t > 0) & (t < reach[:, None])
    t = np.where(ok, t, np.inf)
    which = np.argmin(t, axis=1)
    rows = np.arange(len(t))
    t_min = t[rows, which]
    entered = np.isfinite(t_min)
    if not exits:
        return t_min, np.where(entered, which, -1)
    t_exit = np.where(entered, ((-b + root) / a)[rows, which], np.inf)  # far root of the entered ellipsoid
    return t_min, np.where(entered, which, -1), t_exit


def cell_min_span(points: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point: its flat cell id (N,) (-1 outside); per cell (nx*ny,): lowest z and z span [m], NaN if empty."""
    ix, iy, inside = grid.cell_index(points)
    cell = np.where(inside, ix * grid.ny + iy, -1)
    n, z = grid.nx * grid.ny, points[inside, 2]
    hi = cell_maxima(cell[inside], z, n)  # NaN where empty
    lo = -cell_maxima(cell[inside], -z, n)
    return cell, lo, hi - lo


def _draw_shapes(rng: np.random.Generator, cand: np.ndarray, count: int, width: tuple[float, float],
                 height: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """Up to `count` obstacles on distinct candidate points: (pick, width, height, sink, yaw, aspect), each (k,).

    height is the top above the ground [m]; sink the share of the vertical semi-axis the centre lies below
    the ground; aspect the second horizontal semi-axis over the first.
    """
    k = min(count, len(cand))
    pick = rng.choice(cand, size=k, replace=False) if k else np.zeros(0, np.int64)
    return (pick, rng.uniform(*width, k), rng.uniform(*height, k), rng.uniform(0.1, 0.4, k),
            rng.uniform(0.0, 2.0 * np.pi, k), rng.uniform(0.6, 1.0, k))


def add_obstacles(points: np.ndarray, supervision: np.ndarray, grid: Grid, rng: np.random.Generator,
                  params: ObstacleParams) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, C) with `params.count` solid and `params.bushes` porous obstacles cast in (same order; each ray
    meets the first one it enters), and their cells (nx, ny) bool.

    points: levelled, sensor-centred frame (the sensor at the origin); supervision: G (nx, ny), >= 0 on
    positive cells. Fewer obstacles (or none) when the scan has fewer candidate ground points.
    """
    out = np.array(points, dtype=np.float32, copy=True)
    cells = np.zeros(grid.shape, dtype=bool)
    if (params.count <= 0 and params.bushes <= 0) or len(points) == 0:
        return out, cells
    xyz = out[:, :3].astype(np.float64)
    cell, lo, span = cell_min_span(out, grid)
    # candidates: points at the bottom of a flat cell, in the range band, away from every positive cell
    r_xy = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = (cell >= 0) & (r_xy >= params.range_min) & (r_xy <= params.range_max)
    safe = np.ones(grid.nx * grid.ny, dtype=bool)
    if (supervision >= 0).any():
        from scipy import ndimage

        k = int(np.ceil(params.clearance / grid.resolution))
        near = ndimage.binary_dilation(supervision >= 0, structure=np.ones((2 * k + 1, 2 * k + 1), bool))
        safe = ~near.ravel()
    c0 = np.maximum(cell, 0)
    keep &= safe[c0] & (span[c0] <= params.flat) & (out[:, 2] <= lo[c0] + 0.02)
    cand = np.flatnonzero(keep)
    shapes = _draw_shapes(rng, cand, params.count, (params.width_min, params.width_max),
                          (params.height_min, params.height_max))
    k_solid = len(shapes[0])
    if params.bushes > 0:  # drawn after the solid ones: their streams do not depend on the bushes
        bushes = _draw_shapes(rng, np.setdiff1d(cand, shapes[0]), params.bushes,
                              (params.bush_width_min, params.bush_width_max),
                              (params.bush_height_min, params.bush_height_max))
        shapes = tuple(np.concatenate([a, b]) for a, b in zip(shapes, bushes, strict=True))
    pick, width, height, sink, yaw, aspect = shapes
    k_obs = len(pick)
    if k_obs == 0:
        return out, cells
    porous = np.arange(k_obs) >= k_solid  # (K,)
    axes = np.stack([0.5 * width, 0.5 * width * aspect, height / (1.0 - sink)], axis=1)  # (K, 3)
    ground = xyz[pick, 2]
    centres = np.stack([xyz[pick, 0], xyz[pick, 1], ground + height - axes[:, 2]], axis=1)
    # rays whose xy line passes within an obstacle's largest semi-axis, beyond the sensor (a few percent)
    r_xy = np.maximum(r_xy, 1e-9)
    cross = np.abs(xyz[:, 0:1] * centres[None, :, 1] - xyz[:, 1:2] * centres[None, :, 0]) / r_xy[:, None]  # (N, K)
    ahead = xyz[:, 0:1] * centres[None, :, 0] + xyz[:, 1:2] * centres[None, :, 1] > 0
    near_ray = np.flatnonzero(((cross <= axes[None, :, 0]) & ahead).any(axis=1))
    reach = np.linalg.norm(xyz[near_ray], axis=1)  # (n,)
    dirs = xyz[near_ray] / np.maximum(reach, 1e-9)[:, None]
    t, which, t_exit = ellipsoid_hits(dirs, reach, centres, axes, yaw, exits=True)
    ok = which >= 0
    ok[ok] &= (dirs[ok, 2] * t[ok]) >= ground[which[ok]] - 0.02  # above the obstacle's ground
    if porous.any():  # foliage: a ray stops at an exponential depth, or passes on to its own return
        depth = rng.standard_exponential(len(t)) / params.bush_density  # (n,) [m]
        soft = ok & porous[np.maximum(which, 0)]
        stop = t + depth
        stops = soft & (stop < np.minimum(t_exit, reach)) & (dirs[:, 2] * stop >= ground[np.maximum(which, 0)])
        t = np.where(soft, stop, t)
        ok &= ~soft | stops
    hit = near_ray[ok]
    out[hit, :3] = (dirs[ok] * t[ok, None]).astype(np.float32)
    # labelled cells: those with a surface point, and those whose centre the ground footprint covers
    ix, iy, inside = grid.cell_index(out[hit])
    cells[ix[inside], iy[inside]] = True
    cx, cy = grid.cell_centers()
    gx, gy = np.meshgrid(cx, cy, indexing="ij")  # (nx, ny)
    foot = np.sqrt(1.0 - sink**2)  # ground-level section / equator (a dome: no overhang)
    cs, sn = np.cos(yaw), np.sin(yaw)
    for j in range(k_obs):  # K obstacles, each a whole-grid array operation
        u = cs[j] * (gx - centres[j, 0]) + sn[j] * (gy - centres[j, 1])
        v = -sn[j] * (gx - centres[j, 0]) + cs[j] * (gy - centres[j, 1])
        cells |= (u / (axes[j, 0] * foot[j])) ** 2 + (v / (axes[j, 1] * foot[j])) ** 2 <= 1.0
    cells &= supervision < 0  # never over a positive cell
    return out, cells
