"""Operator routes: biased goals along the main trail, shortest paths on a platform cost raster.

The operator drives the main loop in one direction (chosen by the route seed), keeping mostly to
one side of the trail. Both operators leave the trail for a share of their goals, as a human operator of
an off-road platform does: the wheeled one onto open grass it can drive on, the legged one into low
bushes, rough ground and grass. Without such experience no self-supervised method can learn that grass,
labelled normal by the ontology, is traversable. Optionally (`drive.cross_country_share`, `drive.slope_share`,
a lower `drive.tau_cost`) the operator also heads across the hillsides: goals anywhere within 6-15 m and on
climbable slopes, as the navigation benchmark's recordings do. Paths between goals are Dijkstra shortest
paths on an 8-connected planning grid whose cells keep `radius` clearance to every cell the platform cannot
enter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from gsat.bev import Grid
from gsat.sim.config import DriveConfig
from gsat.sim.platform import GRASS_VEG, LOW_BUSH_VEG, PlatformModel
from gsat.sim.terrain import POINT_STEP, bilinear, cell_centres, resample_polyline

ROUTE_STEP = 0.1  # [m] spacing of route points


@dataclass
class Route:
    """A drivable polyline and how it was chosen."""

    points: np.ndarray  # (M, 2) [m], ROUTE_STEP apart
    direction: int  # +1 along the loop's point order, -1 against it
    side: int  # preferred side: +1 left, -1 right of the direction of travel
    goals: np.ndarray  # (G, 2) [m] goals actually reached
    excursions: int  # goals off the trail (legged)


@dataclass
class Planner:
    """Cost raster, allowed mask and clearance of one platform on one world (fine resolution)."""

    grid: Grid
    cost: np.ndarray  # (nx, ny) cost per metre, inf where not allowed
    clearance: np.ndarray  # (nx, ny) [m] distance to the nearest blocked cell
    allowed: np.ndarray  # (nx, ny) bool


def make_planner(world, model: PlatformModel, cfg: DriveConfig, direction: int, side: int) -> Planner:
    """Platform cost raster: tau, off-trail and bush penalties, the preferred side, clearance."""
    r = world.rasters
    t = world.terrain
    grid = world.grid
    clearance = ndimage.distance_transform_edt(~model.blocked) * grid.resolution  # [m]
    allowed = clearance >= model.cfg.radius
    gt = r[f"gt_{model.name}"]
    on = t.on_trail
    hw = np.maximum(t.trail_half_width, 0.5)
    lat_pref = side * direction * cfg.side_offset * hw
    main = on & (t.trail_id == 0)
    cost = (
        1.0
        + cfg.tau_cost * (1.0 - gt)
        + model.cfg.off_trail_cost * ~on
        + model.cfg.bush_cost * (r["veg_kind"] == LOW_BUSH_VEG)
        + 4.0 * main * ((t.trail_lat - lat_pref) / hw) ** 2
        + cfg.clearance_cost * np.clip(cfg.clearance_soft - clearance, 0.0, cfg.clearance_soft)
    )
    cost = np.where(allowed, cost, np.inf)
    return Planner(grid, cost, clearance, allowed)


def shortest_path(
    planner: Planner, start: np.ndarray, goal: np.ndarray, factor: int, margin: float = 10.0
) -> np.ndarray | None:
    """Path (M, 2) [m] from start to goal through planning cells (factor x factor fine cells), or None."""
    g = planner.grid
    res = g.resolution * factor
    lo = np.minimum(start, goal) - margin
    hi = np.maximum(start, goal) + margin
    i0 = max(int((lo[0] - g.x_min) / res), 0)
    j0 = max(int((lo[1] - g.y_min) / res), 0)
    i1 = min(int((hi[0] - g.x_min) / res) + 1, g.nx // factor)
    j1 = min(int((hi[1] - g.y_min) / res) + 1, g.ny // factor)
    if i1 - i0 < 2 or j1 - j0 < 2:
        return None
    block = planner.cost[i0 * factor : i1 * factor, j0 * factor : j1 * factor]
    nx, ny = i1 - i0, j1 - j0
    cost = block.reshape(nx, factor, ny, factor).mean(axis=(1, 3))  # inf if any fine cell is not allowed
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, w = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        i_a, i_b = max(0, -di), nx - max(0, di)  # rows of a; b = a shifted by (di, dj)
        j_a, j_b = max(0, -dj), ny - max(0, dj)
        a = idx[i_a:i_b, j_a:j_b]
        b = idx[i_a + di : i_b + di, j_a + dj : j_b + dj]
        ca, cb = cost.ravel()[a.ravel()], cost.ravel()[b.ravel()]
        ok = np.isfinite(ca) & np.isfinite(cb)
        rows.append(a.ravel()[ok])
        cols.append(b.ravel()[ok])
        w.append(0.5 * (ca[ok] + cb[ok]) * res * np.hypot(di, dj))
    graph = csr_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(nx * ny,) * 2)

    def node(p: np.ndarray) -> int | None:
        """Planning node of a point: its cell if allowed, else the nearest allowed cell within 1 m."""
        ci = int(np.clip((p[0] - g.x_min) / res - i0, 0, nx - 1))
        cj = int(np.clip((p[1] - g.y_min) / res - j0, 0, ny - 1))
        if np.isfinite(cost[ci, cj]):
            return ci * ny + cj
        # Nearest allowed planning cell within 1 m.
        ii, jj = np.nonzero(np.isfinite(cost))
        if len(ii) == 0:
            return None
        d = np.hypot(ii - ci, jj - cj)
        k = int(np.argmin(d))
        return int(ii[k] * ny + jj[k]) if d[k] * res <= 1.0 else None

    src, dst = node(start), node(goal)
    if src is None or dst is None:
        return None
    dist, pred = dijkstra(graph, directed=False, indices=src, return_predecessors=True)
    if not np.isfinite(dist[dst]):
        return None
    chain = [dst]
    while chain[-1] != src:  # walk the predecessor chain (one step per planning cell of the path)
        chain.append(int(pred[chain[-1]]))
    cells = np.asarray(chain[::-1])
    ci, cj = np.divmod(cells, ny)
    return np.stack([g.x_min + (i0 + ci + 0.5) * res, g.y_min + (j0 + cj + 0.5) * res], axis=1)


def smooth_path(points: np.ndarray, planner: Planner, radius: float, window: float = 1.6) -> np.ndarray:
    """Path resampled at ROUTE_STEP and smoothed by a moving average, kept where it stays clear."""
    pts = resample_polyline(points, ROUTE_STEP, loop=False)
    k = max(int(window / ROUTE_STEP) | 1, 3)
    if len(pts) <= k:
        return pts
    sm = np.stack([ndimage.uniform_filter1d(pts[:, d], k, mode="nearest") for d in range(2)], axis=1)
    clear = bilinear(planner.grid, planner.clearance, sm)
    ok = ndimage.binary_erosion(clear >= radius, iterations=3, border_value=1)
    return np.where(ok[:, None], sm, pts)


GOAL_CLEARANCE = 0.8  # [m] an operator's goal keeps this distance to every cell the platform cannot enter


def _goal_ring(world, planner: Planner, centre: np.ndarray, d_min: float, d_max: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell centres X, Y (nx, ny) [m] and the clear, allowed cells d_min-d_max [m] from `centre` (nx, ny) bool."""
    X, Y = cell_centres(world.grid)
    d = np.hypot(X - centre[0], Y - centre[1])
    return X, Y, planner.allowed & (planner.clearance >= GOAL_CLEARANCE) & (d > d_min) & (d < d_max)


def _draw_goal(X: np.ndarray, Y: np.ndarray, flat: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """The centre (2,) [m] of one of the raveled cells `flat`, drawn uniformly, or None when there is none."""
    if len(flat) == 0:
        return None
    c = int(rng.choice(flat))
    return np.array([X.ravel()[c], Y.ravel()[c]])


def excursion_goal(world, planner: Planner, anchor: np.ndarray, rng: np.random.Generator,
                   legged: bool = True, low_bush_share: float = 0.5, slope_share: float = 0.0,
                   slope_deg: tuple[float, float] = (12.0, 24.0)) -> np.ndarray | None:
    """A reachable off-trail cell 2-10 m from `anchor`, or None: low bushes, slopes, rough ground or grass
    (legged), open grass the platform drives on well (wheeled).

    Legged: with probability `low_bush_share` the goal lies in a low bush when one is in reach (low
    bushes are ~2 % of the off-trail cells: drawn uniformly, the goals were almost always grass and the
    recorded legged data held no low-bush positives at all); otherwise, with probability `slope_share`,
    on ground whose slope lies in `slope_deg` [deg] (the route planner prefers gentle ground, so without
    such goals the navigation benchmark's drives climbed a median 3-11 deg; its test routes cross 15 deg).
    """
    r = world.rasters
    X, Y, reach = _goal_ring(world, planner, anchor, 2.0, 10.0)
    grass = (r["veg_kind"] == GRASS_VEG) & ~world.terrain.on_trail
    if not legged:
        return _draw_goal(X, Y, np.flatnonzero(reach & grass & (r["gt_wheeled"] >= 0.9)), rng)
    bush = np.flatnonzero(reach & (r["veg_kind"] == LOW_BUSH_VEG))
    other = np.flatnonzero(reach & ((world.factors.rho > 0.02) | grass))
    if len(bush) and (rng.random() < low_bush_share or len(other) == 0):
        return _draw_goal(X, Y, bush, rng)
    if slope_share > 0 and rng.random() < slope_share:
        tan = np.hypot(world.factors.gx, world.factors.gy)  # (nx, ny) ground slope (tan)
        lo, hi = np.tan(np.radians(slope_deg))
        steep = np.flatnonzero(reach & (tan >= lo) & (tan <= hi))
        if len(steep):
            return _draw_goal(X, Y, steep, rng)
    return _draw_goal(X, Y, other, rng)


def cross_country_goal(world, planner: Planner, pos: np.ndarray, rng: np.random.Generator,
                       min_distance: float = 6.0, max_distance: float = 15.0) -> np.ndarray | None:
    """A cell the platform can reach `min_distance`-`max_distance` [m] from `pos`, drawn uniformly, or None."""
    X, Y, reach = _goal_ring(world, planner, pos, min_distance, max_distance)
    return _draw_goal(X, Y, np.flatnonzero(reach), rng)


def bush_goal(world, planner: Planner, pos: np.ndarray, rng: np.random.Generator,
              min_distance: float = 3.0, max_distance: float = 25.0) -> np.ndarray | None:
    """A low-bush cell the platform can enter `min_distance`-`max_distance` [m] from `pos`, drawn uniformly, or None.

    Low bushes cover ~2 % of a world, so goals near the route seldom fall in one (`excursion_goal`'s reach is
    10 m); an operator told to cross the low bushes heads for the patches further away.
    """
    X, Y, reach = _goal_ring(world, planner, pos, min_distance, max_distance)
    return _draw_goal(X, Y, np.flatnonzero(reach & (world.rasters["veg_kind"] == LOW_BUSH_VEG)), rng)


def plan_route(world, model: PlatformModel, cfg: DriveConfig, rng: np.random.Generator, length: float) -> Route:
    """A route of at least `length` [m] (if the world allows) along the main loop, biased in side and direction."""
    loop = world.terrain.trails[0]
    direction = int(rng.choice([-1, 1]))
    side = -1 if rng.random() < 0.7 else 1
    planner = make_planner(world, model, cfg, direction, side)
    factor = max(1, int(round(cfg.plan_resolution / world.grid.resolution)))
    m = len(loop.points)
    k = int(rng.integers(0, m))
    step = max(1, int(cfg.goal_spacing / POINT_STEP))
    tang = np.gradient(np.concatenate([loop.points[-1:], loop.points, loop.points[:1]]), axis=0)[1:-1]
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    left = np.c_[-tang[:, 1], tang[:, 0]]

    def trail_goal(i: int) -> np.ndarray:
        """Goal beside loop point i: on the preferred side with probability side_keep."""
        s = side if rng.random() < cfg.side_keep else -side
        lat = s * direction * cfg.side_offset * loop.half_width[i] * rng.uniform(0.6, 1.3)
        return loop.points[i] + lat * left[i]

    pos = trail_goal(k)
    if bilinear(world.grid, planner.clearance, pos[None])[0] < model.cfg.radius:
        pos = loop.points[k]
    pieces, goals, excursions, total, misses = [pos[None]], [], 0, 0.0, 0
    while total < length and misses < 12:
        k = (k + direction * step) % m
        goal = None
        if cfg.bush_goal_share > 0 and rng.random() < cfg.bush_goal_share:
            goal = bush_goal(world, planner, pos, rng)
        if goal is None and cfg.cross_country_share > 0 and rng.random() < cfg.cross_country_share:
            goal = cross_country_goal(world, planner, pos, rng)
        share = cfg.excursion_share if model.name == "legged" else cfg.grass_share
        if goal is None and rng.random() < share:
            goal = excursion_goal(world, planner, loop.points[k], rng, legged=model.name == "legged",
                                  low_bush_share=cfg.low_bush_share, slope_share=cfg.slope_share,
                                  slope_deg=(cfg.slope_min_deg, model.cfg.max_slope_deg - cfg.slope_margin_deg))
        off_trail = goal is not None
        goal = trail_goal(k) if goal is None else goal
        path = shortest_path(planner, pos, goal, factor)
        if path is None:
            misses += 1
            continue
        misses = 0
        excursions += off_trail
        pieces.append(path)
        goals.append(goal)
        total += float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        pos = path[-1]
    pts = np.concatenate(pieces)
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6]
    pts = smooth_path(pts[keep], planner, model.cfg.radius)
    return Route(pts, direction, side, np.asarray(goals).reshape(-1, 2), excursions)
