"""Deterministic worlds from preset + seed + overrides: terrain, objects, triangle mesh, rasters, GT.

`build_world(preset, seed, cfg)` returns a `World`; `World.npz_arrays()` is the content of `world.npz`:

    origin (2,) float64 [x_min, y_min] of the rasters [m]; resolution () float64 [m]; rasters are
    indexed [ix, iy], ix = floor((x - x_min) / resolution) (DESIGN.md grid convention):
    height (nx, ny) float32 ground [m]; surface (nx, ny) uint8 ground class; classes (nx, ny) uint8
    class at ground level (surface, bushes, solid object footprints); instances (nx, ny) uint32;
    grass_height, veg_height (nx, ny) float32 [m]; veg_kind (nx, ny) uint8 (0 none, 1 grass, 2 low
    bush, 3 high bush); obstacle_height (nx, ny) float32 [m]; on_trail (nx, ny) bool;
    gt_wheeled, gt_legged (nx, ny) float32: expected tau of driving the cell (0 = cannot enter);
    trail_points (P, 2), trail_half_width (P,), trail_of_point (P,), trail_surface (T,), trail_loop (T,);
    obj_* columns (one row per object instance: kind, instance, cls, x, y, z, yaw, size_x, size_y,
    height; kind indexes `objects.KINDS`); meta_preset, meta_seed, meta_config (JSON).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass

import numpy as np

from gsat.bev import Grid
from gsat.sim.config import SimConfig, sim_config, world_key
from gsat.sim.objects import HIGH_BUSH, LOW_BUSH, SOLID, Objects, build_objects
from gsat.sim.platform import PlatformModel, TerrainFactors, terrain_factors
from gsat.sim.terrain import Terrain, build_terrain, cell_centres, world_grid

GRASS_DENSITY = 2.5  # [1/m] extinction of the porous grass layer
MIN_BUSH_HEIGHT = 0.05  # [m] bush footprints lower than this do not count (blob fringe)
MIN_OBSTACLE_HEIGHT = 0.03  # [m]


@dataclass
class WorldMesh:
    """Triangle mesh of a world with a class, an instance and a porosity per face."""

    vertices: np.ndarray  # (V, 3) float32 [m]
    faces: np.ndarray  # (F, 3) int32
    cls: np.ndarray  # (F,) uint8 RELLIS-3D class
    instance: np.ndarray  # (F,) uint32 (0 = terrain)
    density: np.ndarray  # (F,) float32 foliage extinction [1/m]; 0 = solid surface
    layer: np.ndarray  # (F,) float32 [m] porous grass layer on top of a ground face (0 = none)
    layer_density: float = 2.5  # [1/m] extinction of the grass layer


@dataclass
class World:
    """A built world: configuration, terrain, objects, mesh, rasters and per-platform models."""

    preset: str
    seed: int
    cfg: SimConfig
    grid: Grid
    terrain: Terrain
    objects: dict[str, np.ndarray]  # object table columns
    rasters: dict[str, np.ndarray]
    mesh: WorldMesh
    factors: TerrainFactors
    models: dict[str, PlatformModel]
    build_s: float

    def npz_arrays(self) -> dict[str, np.ndarray]:
        """Arrays of world.npz (see the module docstring)."""
        t = self.terrain
        out = {
            "origin": np.array([self.grid.x_min, self.grid.y_min]),
            "resolution": np.array(self.grid.resolution),
            **self.rasters,
            "trail_points": np.concatenate([tr.points for tr in t.trails]).astype(np.float32),
            "trail_half_width": np.concatenate([tr.half_width for tr in t.trails]).astype(np.float32),
            "trail_of_point": np.concatenate([np.full(len(tr.points), i, np.int16) for i, tr in enumerate(t.trails)]),
            "trail_surface": np.array([tr.surface for tr in t.trails], np.uint8),
            "trail_loop": np.array([tr.loop for tr in t.trails]),
            "meta_preset": np.array(self.preset),
            "meta_seed": np.array(self.seed),
            "meta_config": np.array(json.dumps(world_key(self.cfg), sort_keys=True)),
        }
        out.update({f"obj_{k}": v for k, v in self.objects.items()})
        return out

    def digest(self) -> str:
        """SHA-256 over the rasters and the mesh (equal for equal worlds)."""
        h = hashlib.sha256()
        for name, arr in sorted(self.rasters.items()):
            h.update(name.encode())
            h.update(np.ascontiguousarray(arr).tobytes())
        m = self.mesh
        for arr in (m.vertices, m.faces, m.cls, m.instance, m.density, m.layer):
            h.update(np.ascontiguousarray(arr).tobytes())
        return h.hexdigest()


# ----------------------------------------------------------------------------- rasterization


def rasterize_footprints(grid: Grid, fp: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells (M,) int64 flat index, height (M,) [m] and footprint index (M,) of all footprint cells.

    Ellipses (rect False) get the dome profile h * sqrt(1 - r^profile) (flat when profile is 0);
    half extents are widened to 0.72 cells so that thin objects always mark their cells.
    """
    res = grid.resolution
    if len(fp.get("x", ())) == 0:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
    hx = np.maximum(fp["hx"], 0.72 * res)
    hy = np.maximum(fp["hy"], 0.72 * res)
    reach = np.ceil(np.hypot(hx, hy) / res).astype(np.int64) + 1
    bucket = 2 ** np.ceil(np.log2(reach)).astype(np.int64)
    cx = np.floor((fp["x"] - grid.x_min) / res).astype(np.int64)
    cy = np.floor((fp["y"] - grid.y_min) / res).astype(np.int64)
    cells, heights, owners = [], [], []
    for b in np.unique(bucket):
        sel = np.flatnonzero(bucket == b)
        off = np.arange(-b, b + 1)
        oi, oj = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))  # (S,)
        ci = cx[sel, None] + oi[None]  # (K, S)
        cj = cy[sel, None] + oj[None]
        dx = grid.x_min + (ci + 0.5) * res - fp["x"][sel, None]
        dy = grid.y_min + (cj + 0.5) * res - fp["y"][sel, None]
        c, s = np.cos(fp["yaw"][sel])[:, None], np.sin(fp["yaw"][sel])[:, None]
        u = (c * dx + s * dy) / hx[sel, None]
        w = (-s * dx + c * dy) / hy[sel, None]
        r2 = u * u + w * w
        rect = fp["rect"][sel, None].astype(bool)
        inside = np.where(rect, (np.abs(u) <= 1) & (np.abs(w) <= 1), r2 <= 1)
        inside &= (ci >= 0) & (ci < grid.nx) & (cj >= 0) & (cj < grid.ny)
        prof = fp["profile"][sel, None]
        shape = np.where(rect | (prof == 0), 1.0, np.sqrt(np.maximum(0.0, 1.0 - np.minimum(r2, 1.0) ** (prof / 2))))
        h = fp["height"][sel, None] * shape
        k = np.broadcast_to(sel[:, None], inside.shape)
        cells.append((ci * grid.ny + cj)[inside])
        heights.append(h[inside])
        owners.append(k[inside])
    return np.concatenate(cells), np.concatenate(heights), np.concatenate(owners)


def top_per_cell(n: int, cells: np.ndarray, heights: np.ndarray, owners: np.ndarray):
    """Highest height (n,) per cell and its owner (n,) (-1 where none), deterministic."""
    best_h = np.zeros(n)
    best_o = np.full(n, -1, dtype=np.int64)
    if len(cells):
        order = np.lexsort((owners, heights, cells))  # by cell, then height, then owner
        c = cells[order]
        last = np.flatnonzero(np.r_[c[1:] != c[:-1], True])
        best_h[c[last]] = heights[order][last]
        best_o[c[last]] = owners[order][last]
    return best_h, best_o


def world_rasters(terrain: Terrain, objects: Objects) -> dict[str, np.ndarray]:
    """Ground-level class / instance, vegetation and obstacle rasters (nx, ny)."""
    grid = terrain.grid
    n = grid.nx * grid.ny
    fp = objects.footprint_arrays()
    cells, heights, owners = rasterize_footprints(grid, fp)
    veg = fp["veg"][owners] if len(owners) else np.zeros(0, np.uint8)
    solid = veg == SOLID
    obs_h, obs_o = top_per_cell(n, cells[solid], heights[solid], owners[solid])
    bush_h, bush_o = top_per_cell(n, cells[~solid], heights[~solid], owners[~solid])
    classes = terrain.surface.ravel().copy()
    instances = np.zeros(n, dtype=np.uint32)
    is_bush = bush_h >= MIN_BUSH_HEIGHT
    is_obs = obs_h >= MIN_OBSTACLE_HEIGHT
    for mask, own in ((is_bush, bush_o), (is_obs, obs_o)):
        classes[mask] = fp["cls"][own[mask]]
        instances[mask] = fp["instance"][own[mask]]
    grass = terrain.grass_height.ravel()
    veg_kind = np.where(grass > 0, 1, 0).astype(np.uint8)
    veg_kind[is_bush] = np.where(fp["veg"][bush_o[is_bush]] == HIGH_BUSH, HIGH_BUSH, LOW_BUSH)
    veg_height = np.where(is_bush, np.maximum(bush_h, grass), grass)
    shape = grid.shape
    return {
        "height": terrain.height.astype(np.float32),
        "surface": terrain.surface.astype(np.uint8),
        "classes": classes.reshape(shape).astype(np.uint8),
        "instances": instances.reshape(shape),
        "grass_height": terrain.grass_height.astype(np.float32),
        "veg_height": veg_height.reshape(shape).astype(np.float32),
        "veg_kind": veg_kind.reshape(shape),
        "obstacle_height": np.where(is_obs, obs_h, 0.0).reshape(shape).astype(np.float32),
        "on_trail": terrain.on_trail,
    }


# ----------------------------------------------------------------------------- mesh


def heightfield_faces(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Faces (2 (nx-1)(ny-1), 3) of a vertex grid (vertex ix * ny + iy), normals up, and the owner cell."""
    ix, iy = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    i = (ix * ny + iy).ravel()
    a = np.stack([i, i + ny, i + 1], axis=1)  # owner (ix, iy)
    b = np.stack([i + ny, i + ny + 1, i + 1], axis=1)  # owner (ix + 1, iy + 1)
    return np.concatenate([a, b]), np.concatenate([i, i + ny + 1])


def world_mesh(terrain: Terrain, objects: Objects) -> WorldMesh:
    """Terrain surface (with its grass layer thickness per face) and all objects as one mesh.

    The grass layer is not meshed: the LiDAR model treats it as a porous slab of the face's layer
    thickness on top of the ground (see gsat.sim.lidar.trace).
    """
    g = terrain.grid
    X, Y = cell_centres(g)
    faces, owner = heightfield_faces(g.nx, g.ny)
    verts = [np.stack([X.ravel(), Y.ravel(), terrain.height.ravel()], axis=1)]
    face_list = [faces]
    cls = [terrain.surface.ravel()[owner]]
    inst = [np.zeros(len(faces), np.uint32)]
    dens = [np.zeros(len(faces), np.float32)]
    layer = [terrain.grass_height.ravel()[owner]]
    base = len(verts[0])
    for ch in objects.chunks:
        verts.append(ch.vertices)
        face_list.append(ch.faces + base)
        cls.append(ch.cls)
        inst.append(ch.instance)
        dens.append(ch.density)
        layer.append(np.zeros(len(ch.faces), np.float32))
        base += len(ch.vertices)
    return WorldMesh(
        vertices=np.concatenate(verts).astype(np.float32),
        faces=np.concatenate(face_list).astype(np.int32),
        cls=np.concatenate(cls).astype(np.uint8),
        instance=np.concatenate(inst).astype(np.uint32),
        density=np.concatenate(dens).astype(np.float32),
        layer=np.concatenate(layer).astype(np.float32),
        layer_density=GRASS_DENSITY,
    )


# ----------------------------------------------------------------------------- build


def build_world(preset: str = "trail", seed: int = 0, cfg: SimConfig | None = None, overrides=None) -> World:
    """Build the world of a preset and seed (cfg, or the preset's config with `overrides`)."""
    t0 = time.perf_counter()
    cfg = cfg if cfg is not None else sim_config(preset, overrides)
    grid = world_grid(cfg.world.size, cfg.world.resolution)
    terrain = build_terrain(seed, grid, cfg.terrain)
    objects = build_objects(seed, terrain, cfg.objects)
    rasters = world_rasters(terrain, objects)
    mesh = world_mesh(terrain, objects)
    factors = terrain_factors(
        grid,
        terrain.height,
        rasters["surface"],
        rasters["veg_height"],
        rasters["veg_kind"],
        rasters["obstacle_height"],
    )
    models = {name: PlatformModel(name, getattr(cfg, name), factors) for name in ("wheeled", "legged")}
    for name, model in models.items():
        rasters[f"gt_{name}"] = model.gt_raster()
    return World(
        preset=preset,
        seed=int(seed),
        cfg=cfg,
        grid=grid,
        terrain=terrain,
        objects=objects.table_arrays(),
        rasters=rasters,
        mesh=mesh,
        factors=factors,
        models=models,
        build_s=time.perf_counter() - t0,
    )
