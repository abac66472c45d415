"""Terrain of a world: multi-octave heightfield, trail / road / path bands, surfaces, patches, grass.

Rasters are indexed [ix, iy] on a `gsat.bev.Grid` (cell centres at x_min + (ix + 0.5) * res).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from gsat.bev import Grid
from gsat.sim.config import TerrainConfig
from gsat.sim.noise import lattice_noise, noise_1d, rng_for

DIRT, GRASS, ASPHALT, CONCRETE, PUDDLE, MUD = 1, 3, 10, 23, 31, 33
TRAIL_SURFACES = {"dirt": DIRT, "concrete": CONCRETE, "asphalt": ASPHALT}
POINT_STEP = 0.1  # [m] spacing of trail centreline points
SHOULDER = 1.0  # [m] least blend zone between a flattened trail and the hills
EMBANKMENT_DEG = 20.0  # [deg] steepest cut / fill slope beside a trail (up to MAX_SHOULDER wide)
MAX_SHOULDER = 8.0  # [m]


@dataclass
class Trail:
    """A drivable band: centreline points ~0.1 m apart, half width per point, surface class."""

    points: np.ndarray  # (M, 2) [m]
    half_width: np.ndarray  # (M,) [m]
    surface: int  # RELLIS-3D class id
    loop: bool
    kind: str  # loop | trail | road | path


@dataclass
class Terrain:
    """Ground of a world and the trail geometry the operator and the object placement use."""

    grid: Grid
    height: np.ndarray  # (nx, ny) float64 ground height [m]
    surface: np.ndarray  # (nx, ny) uint8 RELLIS-3D surface class
    grass_height: np.ndarray  # (nx, ny) float32 [m] porous grass layer (0 = none)
    trails: list[Trail]
    trail_id: np.ndarray  # (nx, ny) int16 nearest trail
    trail_index: np.ndarray  # (nx, ny) int32 nearest centreline point of that trail
    trail_dist: np.ndarray  # (nx, ny) float32 [m] distance to the nearest centreline
    trail_lat: np.ndarray  # (nx, ny) float32 [m] signed offset, left of the direction of travel > 0
    trail_half_width: np.ndarray  # (nx, ny) float32 [m] half width of the nearest trail there
    rough: np.ndarray  # (nx, ny) float32 [m] std of the added relief (rough patches, uneven trails)

    @property
    def on_trail(self) -> np.ndarray:
        """Mask (nx, ny) of cells inside a trail band."""
        return self.trail_dist <= self.trail_half_width


def world_grid(size: float, res: float) -> Grid:
    """Square grid of side `size` [m] centred on the origin."""
    n = int(round(size / res))
    return Grid(-n * res / 2.0, -n * res / 2.0, float(res), n, n)


def cell_centres(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates X, Y (nx, ny) [m] of the cell centres."""
    cx, cy = grid.cell_centers()
    return np.meshgrid(cx, cy, indexing="ij")


def bilinear(grid: Grid, raster: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Raster values (N,) at points (N, 2) [m], bilinear between cell centres, clamped at the border."""
    fx = np.clip((xy[:, 0] - grid.x_min) / grid.resolution - 0.5, 0, grid.nx - 1.000001)
    fy = np.clip((xy[:, 1] - grid.y_min) / grid.resolution - 0.5, 0, grid.ny - 1.000001)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    ax, ay = fx - ix, fy - iy
    ix1, iy1 = np.minimum(ix + 1, grid.nx - 1), np.minimum(iy + 1, grid.ny - 1)
    return (
        raster[ix, iy] * (1 - ax) * (1 - ay)
        + raster[ix1, iy] * ax * (1 - ay)
        + raster[ix, iy1] * (1 - ax) * ay
        + raster[ix1, iy1] * ax * ay
    )


def nearest_cell(grid: Grid, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell indices (ix, iy) (N,) of points (N, 2), clamped into the grid."""
    ix = np.clip(np.floor((xy[:, 0] - grid.x_min) / grid.resolution), 0, grid.nx - 1).astype(np.int64)
    iy = np.clip(np.floor((xy[:, 1] - grid.y_min) / grid.resolution), 0, grid.ny - 1).astype(np.int64)
    return ix, iy


def smoothstep(x: np.ndarray) -> np.ndarray:
    """3x^2 - 2x^3 on [0, 1], clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ----------------------------------------------------------------------------- trails


def resample_polyline(points: np.ndarray, step: float, loop: bool) -> np.ndarray:
    """Points (M, 2) evenly `step` [m] apart along a polyline (closed if `loop`)."""
    pts = np.concatenate([points, points[:1]]) if loop else points
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(arc[-1] / step), 2)
    s = np.arange(n) * (arc[-1] / n) if loop else np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], axis=1)


def _half_widths(rng: np.random.Generator, n: int, cfg: TerrainConfig) -> np.ndarray:
    """Half widths (n,) [m] varying smoothly between the configured trail widths."""
    u = 0.5 * (1.0 + np.tanh(0.9 * noise_1d(rng, n, POINT_STEP, 40.0)))
    return 0.5 * (cfg.trail_width_min + (cfg.trail_width_max - cfg.trail_width_min) * u)


def loop_trail(rng: np.random.Generator, size: float, cfg: TerrainConfig) -> Trail:
    """The main closed trail: a circle of `loop_radius * size` with low harmonic wiggles."""
    radius = cfg.loop_radius * size
    centre = rng.uniform(-0.04, 0.04, 2) * size
    phi = np.linspace(0.0, 2 * np.pi, 2048, endpoint=False)
    k = np.arange(2, 6)[:, None]
    amp = rng.uniform(0.0, 0.07, (len(k), 1))
    phase = rng.uniform(0.0, 2 * np.pi, (len(k), 1))
    r = radius * (1.0 + (amp * np.cos(k * phi + phase)).sum(axis=0))
    pts = centre + np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    pts = np.clip(pts, -size / 2 + 5.0, size / 2 - 5.0)
    pts = resample_polyline(pts, POINT_STEP, loop=True)
    return Trail(pts, _half_widths(rng, len(pts), cfg), TRAIL_SURFACES[cfg.trail_kind], True, "loop")


def line_trail(
    rng: np.random.Generator,
    size: float,
    cfg: TerrainConfig,
    kind: str,
    surface: int,
    offset: float,
    wiggle: float,
    half_width: float | None = None,
) -> Trail:
    """An open trail across the world: a line `offset` [m] from the centre, with lateral wiggle [m]."""
    angle = rng.uniform(0.0, np.pi)
    d = np.array([np.cos(angle), np.sin(angle)])
    nrm = np.array([-d[1], d[0]])
    s = np.arange(-size, size, POINT_STEP)
    lat = offset + wiggle * noise_1d(rng, len(s), POINT_STEP, 30.0)
    pts = s[:, None] * d + lat[:, None] * nrm + rng.uniform(-0.05, 0.05, 2) * size
    inside = np.all(np.abs(pts) < size / 2 - 1.0, axis=1)
    idx = np.flatnonzero(inside)
    pts = pts[idx[0] : idx[-1] + 1] if len(idx) else pts[:2]
    pts = resample_polyline(pts, POINT_STEP, loop=False)
    hw = np.full(len(pts), half_width) if half_width else _half_widths(rng, len(pts), cfg)
    return Trail(pts, hw, surface, False, kind)


def make_trails(rng: np.random.Generator, size: float, cfg: TerrainConfig) -> list[Trail]:
    """Main loop, side trails, concrete paths and asphalt roads of a world."""
    trails = [loop_trail(rng, size, cfg)]
    for _ in range(cfg.side_trails):
        off = rng.uniform(-0.1, 0.1) * size
        trails.append(line_trail(rng, size, cfg, "trail", TRAIL_SURFACES[cfg.trail_kind], off, 3.0))
    for _ in range(cfg.paths):
        off = rng.uniform(-0.2, 0.2) * size
        trails.append(line_trail(rng, size, cfg, "path", CONCRETE, off, 2.0))
    for _ in range(cfg.roads):
        off = rng.choice([-1.0, 1.0]) * rng.uniform(0.38, 0.43) * size
        trails.append(line_trail(rng, size, cfg, "road", ASPHALT, off, 0.5, half_width=2.0))
    return trails


def rasterize_trails(grid: Grid, trails: list[Trail]) -> dict[str, np.ndarray]:
    """Nearest-trail rasters: trail id, point index, fractional index, distance, lateral offset, half width.

    The nearest centreline point comes from a distance transform of the points' cells and is refined
    by projecting each cell onto the polyline segments around it, so that every raster varies
    continuously along the trail.
    """
    pts = np.concatenate([t.points for t in trails])  # (P, 2)
    tid = np.concatenate([np.full(len(t.points), i) for i, t in enumerate(trails)])
    start = np.cumsum([0] + [len(t.points) for t in trails])[:-1][tid]  # first global index of each trail
    length = np.asarray([len(t.points) for t in trails])[tid]
    loop = np.asarray([t.loop for t in trails])[tid]
    ix, iy = nearest_cell(grid, pts)
    seed = np.full(grid.shape, -1, dtype=np.int64)
    seed[ix, iy] = np.arange(len(pts))  # last point per cell wins (points are 0.1 m apart)
    _, (nix, niy) = ndimage.distance_transform_edt(seed < 0, return_indices=True)
    g = seed[nix, niy].ravel()  # (C,) global index of a near trail point
    X, Y = cell_centres(grid)
    q = np.stack([X.ravel(), Y.ravel()], axis=1)  # (C, 2)

    def local(k: np.ndarray, gi: np.ndarray) -> np.ndarray:
        """Global index of local point k of the trail of global point gi (wrapped or clipped)."""
        n, s0 = length[gi], start[gi]
        return s0 + np.where(loop[gi], np.mod(k, n), np.clip(k, 0, n - 1))

    k0 = g - start[g]  # local index
    offs = np.arange(-3, 4)
    cand = local(k0[:, None] + offs[None, :], g[:, None])  # (C, 7)
    best = np.argmin(((pts[cand] - q[:, None, :]) ** 2).sum(axis=2), axis=1)
    kb = k0 + offs[best]  # local index of the nearest point
    frac = np.zeros(len(q))
    dist = np.full(len(q), np.inf)
    tangent = np.zeros((len(q), 2))
    for side in (-1, 0):  # segments (kb - 1, kb) and (kb, kb + 1)
        a, b = local(kb + side, g), local(kb + side + 1, g)
        ab = pts[b] - pts[a]
        den = np.maximum((ab**2).sum(axis=1), 1e-12)
        u = np.clip(((q - pts[a]) * ab).sum(axis=1) / den, 0.0, 1.0)
        foot = pts[a] + u[:, None] * ab
        d = np.hypot(*(q - foot).T)
        better = d < dist
        dist = np.where(better, d, dist)
        frac = np.where(better, kb + side + u, frac)
        tangent = np.where(better[:, None], ab / np.sqrt(den)[:, None], tangent)
    offset = q - (
        pts[local(np.floor(frac).astype(np.int64), g)]
        + (frac - np.floor(frac))[:, None]
        * (pts[local(np.floor(frac).astype(np.int64) + 1, g)] - pts[local(np.floor(frac).astype(np.int64), g)])
    )
    lat = tangent[:, 0] * offset[:, 1] - tangent[:, 1] * offset[:, 0]  # cross(tangent, offset): left > 0
    hw_all = np.concatenate([t.half_width for t in trails])
    k_lo = np.floor(frac).astype(np.int64)
    w = frac - k_lo
    hw = (1 - w) * hw_all[local(k_lo, g)] + w * hw_all[local(k_lo + 1, g)]
    shape = grid.shape
    return {
        "trail_id": tid[g].reshape(shape).astype(np.int16),
        "trail_index": np.mod(np.round(frac).astype(np.int64), length[g]).reshape(shape).astype(np.int32),
        "trail_s": frac.reshape(shape),  # fractional local index along the nearest trail
        "trail_dist": dist.reshape(shape).astype(np.float32),
        "trail_lat": lat.reshape(shape).astype(np.float32),
        "trail_half_width": hw.reshape(shape).astype(np.float32),
        "global_index": local(np.round(frac).astype(np.int64), g).reshape(shape),
    }


def along_trail(values: np.ndarray, s: np.ndarray, loop: bool) -> np.ndarray:
    """Per-point values (M,) of one trail interpolated at fractional indices s (any shape)."""
    m = len(values)
    if loop:
        return np.interp(s, np.arange(m + 1), np.r_[values, values[:1]], period=m)
    return np.interp(s, np.arange(m), values)


# ----------------------------------------------------------------------------- heights


def hills(rng: np.random.Generator, grid: Grid, cfg: TerrainConfig) -> np.ndarray:
    """Multi-octave hills plus incline (nx, ny) [m], scaled so the 99th-percentile slope <= max_slope_deg."""
    base = np.zeros(grid.shape)
    amp = cfg.hill_amplitude
    for k in range(cfg.octaves):
        lam = cfg.hill_wavelength / 2.0**k
        if lam < 4.0 * grid.resolution:
            break
        base += amp * lattice_noise(rng, grid.shape, grid.resolution, lam)
        amp *= cfg.persistence
    X, Y = cell_centres(grid)
    a = rng.uniform(0.0, 2 * np.pi)
    incline = np.tan(np.radians(cfg.incline_deg)) * (np.cos(a) * X + np.sin(a) * Y)
    limit = np.tan(np.radians(cfg.max_slope_deg))

    def p99(scale: float) -> float:
        """99th-percentile slope (tan) with the hills scaled by `scale`."""
        gx, gy = np.gradient(scale * base + incline, grid.resolution)
        return float(np.percentile(np.hypot(gx, gy), 99))

    scale = 1.0
    if p99(1.0) > limit:  # bisection on the hills' scale (the incline is kept)
        lo, hi = 0.0, 1.0
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if p99(mid) <= limit else (lo, mid)
        scale = lo
    return scale * base + incline


def flatten_trails(grid: Grid, height: np.ndarray, trails: list[Trail], smoothing: float) -> np.ndarray:
    """Trail bands follow the hills' profile along the centreline smoothed with sigma `smoothing` [m].

    Trails are flattened in order; where a later trail crosses an earlier one its profile is pinned
    to the earlier trail's surface. Cut and fill blend into the hills over an embankment at most
    EMBANKMENT_DEG steep.
    """
    out = height.copy()
    done = np.zeros(grid.shape)  # (nx, ny) blend weight of the trails flattened so far
    sigma = smoothing / POINT_STEP
    for t in trails:
        tr = rasterize_trails(grid, [t])
        raw = bilinear(grid, out, t.points)
        mode = "wrap" if t.loop else "nearest"
        profile = ndimage.gaussian_filter1d(raw, sigma, mode=mode)
        pinned = bilinear(grid, done, t.points)
        pin = np.clip(2.0 * ndimage.gaussian_filter1d(pinned, 2.0 / POINT_STEP, mode=mode), 0.0, 1.0)
        pin = np.maximum(pin, pinned)
        profile = pin * raw + (1.0 - pin) * profile
        delta = along_trail(profile, tr["trail_s"], t.loop) - out
        shoulder = np.minimum(SHOULDER + 1.5 * np.abs(delta) / np.tan(np.radians(EMBANKMENT_DEG)), MAX_SHOULDER)
        w = smoothstep((tr["trail_half_width"] + shoulder - tr["trail_dist"]) / shoulder)
        out = out + w * delta
        done = np.maximum(done, w)
    return ndimage.gaussian_filter(out, 1.0)


def add_ledges(rng: np.random.Generator, grid: Grid, height: np.ndarray, free: np.ndarray, cfg) -> np.ndarray:
    """Terraces off the trails: a sharp step edge of 0.08..ledge_height m, ramps on the other sides."""
    X, Y = cell_centres(grid)
    cand = np.flatnonzero(free.ravel())
    out = height.copy()
    if len(cand) == 0:
        return out
    for c in rng.choice(cand, size=cfg.ledges, replace=True):
        cx, cy = X.ravel()[c], Y.ravel()[c]
        a = rng.uniform(0, 2 * np.pi)
        length, depth = rng.uniform(5.0, 12.0), rng.uniform(3.0, 7.0)
        h = rng.uniform(0.08, cfg.ledge_height)
        along = np.cos(a) * (X - cx) + np.sin(a) * (Y - cy)
        across = -np.sin(a) * (X - cx) + np.cos(a) * (Y - cy)
        edge = across >= 0
        taper = smoothstep((length / 2 - np.abs(along)) / 1.5) * smoothstep((depth - across) / 2.0)
        out += h * edge * taper * free
    return out


def patch_masks(
    rng: np.random.Generator, grid: Grid, centres: np.ndarray, radius: float
) -> list[tuple[tuple[slice, slice], np.ndarray]]:
    """Irregular round patches: (bounding slices, mask) per centre (K, 2) [m]."""
    out = []
    wobble = lattice_noise(rng, grid.shape, grid.resolution, 3.0)
    for c in centres:
        r = radius * rng.uniform(0.6, 1.4)
        ax = rng.uniform(0.6, 1.0)
        i0, j0 = nearest_cell(grid, (c - r * 1.6)[None])
        i1, j1 = nearest_cell(grid, (c + r * 1.6)[None])
        sl = (slice(int(i0[0]), int(i1[0]) + 1), slice(int(j0[0]), int(j1[0]) + 1))
        X, Y = cell_centres(grid)
        dx, dy = X[sl] - c[0], Y[sl] - c[1]
        rho = np.hypot(dx, dy / ax) / r + 0.2 * wobble[sl]
        out.append((sl, rho < 1.0))
    return out


def build_terrain(seed: int, grid: Grid, cfg: TerrainConfig) -> Terrain:
    """Heightfield, trails, surfaces, patches, roughness and grass of a world (deterministic)."""
    rng = rng_for(seed, "terrain")
    size = grid.nx * grid.resolution
    trails = make_trails(rng_for(seed, "trails"), size, cfg)
    tr = rasterize_trails(grid, trails)
    height = flatten_trails(grid, hills(rng, grid, cfg), trails, cfg.trail_smoothing)
    dist, hw = tr["trail_dist"], tr["trail_half_width"]
    on_trail = dist <= hw

    # Surfaces: grass / dirt off the trails, the trail's own class on the bands.
    cover = lattice_noise(rng, grid.shape, grid.resolution, 14.0)
    grass = cover < np.quantile(cover, cfg.grass_cover)
    surface = np.where(grass, GRASS, DIRT).astype(np.uint8)
    shoulder = (
        (dist <= hw + 0.4) & (surface == GRASS) & (np.asarray([t.surface for t in trails])[tr["trail_id"]] == DIRT)
    )
    surface[shoulder] = DIRT  # worn dirt edges along dirt trails
    surface[on_trail] = np.asarray([t.surface for t in trails], dtype=np.uint8)[tr["trail_id"][on_trail]]

    # Ledges off the trails (hill preset).
    far = smoothstep((dist - hw - 2.0) / 2.0)
    if cfg.ledges:
        height = add_ledges(rng, grid, height, far > 0.99, cfg)

    # Relief: uneven trail sections and rough patches off the trails.
    rng_p = rng_for(seed, "patches")
    seg = [noise_1d(rng_p, len(t.points), POINT_STEP, 25.0) for t in trails]
    seg_all = np.concatenate(seg)
    rough_seg = (
        seg_all > np.quantile(seg_all, 1.0 - cfg.trail_rough_share)
        if cfg.trail_rough_share > 0
        else (np.zeros(len(seg_all), bool))
    )
    near = smoothstep((hw + 0.5 - dist) / 1.0)
    patchy = lattice_noise(rng_p, grid.shape, grid.resolution, 16.0)
    q = np.quantile(patchy[far > 0.5], 1.0 - cfg.rough_share) if cfg.rough_share > 0 else np.inf
    rough = (
        cfg.trail_rough_amplitude * rough_seg[tr["global_index"]] * near
        + cfg.rough_amplitude * smoothstep((patchy - q) / 0.3) * far
    )
    relief = lattice_noise(rng_p, grid.shape, grid.resolution, 1.2) + 0.5 * lattice_noise(
        rng_p, grid.shape, grid.resolution, 0.6
    )
    relief /= relief.std()

    # Mud and puddles: flat patches on (puddles) or on and beside (mud) the trails.
    grass_h = np.zeros(grid.shape, dtype=np.float32)
    flat = np.zeros(grid.shape, dtype=bool)
    loop = trails[0]
    for kind, count in ((PUDDLE, cfg.puddle_patches), (MUD, cfg.mud_patches)):
        if count == 0:
            continue
        t_pick = [trails[i] for i in rng_p.integers(0, len(trails), count)]
        t_pick = [loop if t.kind == "road" else t for t in t_pick]
        centres = []
        for t in t_pick:
            k = rng_p.integers(0, len(t.points))
            nrm = np.array([-1.0, 1.0]) * np.gradient(t.points, axis=0)[k][::-1]
            nrm /= max(np.linalg.norm(nrm), 1e-9)
            lat = (
                rng_p.uniform(-0.5, 0.5) * t.half_width[k]
                if kind == PUDDLE
                else rng_p.uniform(-1.0, 1.5) * t.half_width[k]
            )
            centres.append(t.points[k] + lat * nrm)
        for sl, m in patch_masks(rng_p, grid, np.asarray(centres), cfg.patch_radius):
            h = height[sl]
            level = np.quantile(h[m], 0.2) if kind == PUDDLE else h[m].mean() - 0.03
            soft = ndimage.gaussian_filter(m.astype(float), 1.5)
            h[:] = h + np.maximum(soft, m) * (level - h)
            surface[sl][m] = kind
            flat[sl] |= m
    flat_soft = ndimage.gaussian_filter(flat.astype(float), 1.0)
    rough = rough * (1.0 - np.minimum(1.0, 2.0 * flat_soft))
    height = height + rough * relief

    # Grass layer height where the surface is grass.
    u = 0.5 * (1.0 + np.tanh(lattice_noise(rng, grid.shape, grid.resolution, 8.0)))
    gh = cfg.grass_height_min + (cfg.grass_height_max - cfg.grass_height_min) * u
    grass_h[surface == GRASS] = gh[surface == GRASS]
    return Terrain(
        grid=grid,
        height=height,
        surface=surface,
        grass_height=grass_h,
        trails=trails,
        trail_id=tr["trail_id"],
        trail_index=tr["trail_index"],
        trail_dist=dist,
        trail_lat=tr["trail_lat"],
        trail_half_width=hw,
        rough=rough.astype(np.float32),
    )
