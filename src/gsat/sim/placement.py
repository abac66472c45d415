"""Object bookkeeping and placement: mesh chunks, footprints, the object table, non-overlapping discs.

`Placer` draws seeded candidate positions relative to the trail bands (beside them or anywhere off
them) and accepts them greedily when their discs overlap no accepted disc.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gsat.sim.shapes import Part
from gsat.sim.terrain import MUD, PUDDLE, Terrain, bilinear, cell_centres

SOLID, LOW_BUSH, HIGH_BUSH = 0, 2, 3  # footprint kinds (veg codes; 1 = grass in the rasters)
KINDS = (
    "tree",
    "bush_low",
    "bush_high",
    "rock",
    "rubble",
    "log",
    "fence",
    "pole",
    "building",
    "barrier",
    "vehicle",
    "person",
)  # object table `kind` codes index this tuple


@dataclass
class MeshChunk:
    """Triangles of some objects: vertices (V, 3), faces (F, 3), per-face class, instance, density."""

    vertices: np.ndarray
    faces: np.ndarray
    cls: np.ndarray  # (F,) uint8
    instance: np.ndarray  # (F,) uint32
    density: np.ndarray  # (F,) float32, 0 = solid, else porous extinction [1/m]


@dataclass
class Objects:
    """All objects of a world: mesh chunks, ground footprints and a table (one row per instance)."""

    chunks: list[MeshChunk] = field(default_factory=list)
    footprints: dict[str, list[np.ndarray]] = field(default_factory=dict)
    table: dict[str, list[np.ndarray]] = field(default_factory=dict)
    next_instance: int = 1

    def new_instances(self, k: int) -> np.ndarray:
        """k fresh instance ids."""
        ids = np.arange(self.next_instance, self.next_instance + k, dtype=np.uint32)
        self.next_instance += k
        return ids

    def add_part(
        self, part: Part, cls: int | np.ndarray, instance: np.ndarray, density: float | np.ndarray = 0.0
    ) -> None:
        """Append K instances of a part; `instance` (K,), `cls` and `density` [1/m] scalar or (K,)."""
        v, f, owner = part.flat()
        k = part.vertices.shape[0]
        cls_k = np.broadcast_to(np.asarray(cls, dtype=np.uint8), (k,))
        dens_k = np.broadcast_to(np.asarray(density, dtype=np.float32), (k,))
        self.chunks.append(MeshChunk(v, f, cls_k[owner], np.asarray(instance, np.uint32)[owner], dens_k[owner]))

    def add_footprint(self, **cols) -> None:
        """Append footprints: x, y, yaw, hx, hy [m], rect, profile, height [m], cls, instance, veg (K,)."""
        k = len(np.atleast_1d(cols["x"]))
        for key, val in cols.items():
            self.footprints.setdefault(key, []).append(np.broadcast_to(np.asarray(val), (k,)).copy())

    def add_rows(self, kind: str, instance: np.ndarray, cls: int, x, y, z, yaw, sx, sy, height) -> None:
        """Append table rows (one per instance) for the PNG and for users."""
        k = len(instance)
        cols = {
            "kind": KINDS.index(kind),
            "instance": instance,
            "cls": cls,
            "x": x,
            "y": y,
            "z": z,
            "yaw": yaw,
            "size_x": sx,
            "size_y": sy,
            "height": height,
        }
        for key, val in cols.items():
            self.table.setdefault(key, []).append(np.broadcast_to(np.asarray(val), (k,)).copy())

    def footprint_arrays(self) -> dict[str, np.ndarray]:
        """Concatenated footprint columns."""
        return {k: np.concatenate(v) for k, v in self.footprints.items()}

    def table_arrays(self) -> dict[str, np.ndarray]:
        """Concatenated object table columns."""
        out = {k: np.concatenate(v) for k, v in self.table.items()}
        out["kind"] = out["kind"].astype(np.int16)
        out["instance"] = out["instance"].astype(np.uint32)
        out["cls"] = out["cls"].astype(np.uint8)
        return out


class Placer:
    """Seeded rejection sampling of non-overlapping discs relative to the trails."""

    def __init__(self, terrain: Terrain, rng: np.random.Generator, clearance: float):
        self.t = terrain
        self.rng = rng
        self.clearance = clearance
        self.beyond = terrain.trail_dist - terrain.trail_half_width  # (nx, ny) [m] beyond the band edge
        self.xy = np.zeros((0, 2))
        self.r = np.zeros(0)
        X, Y = cell_centres(terrain.grid)
        half = terrain.grid.nx * terrain.grid.resolution / 2
        self.inner = (np.abs(X) < half - 2.0) & (np.abs(Y) < half - 2.0)
        self.wet = np.isin(terrain.surface, (PUDDLE, MUD))

    def sample(self, mask: np.ndarray, m: int) -> np.ndarray:
        """m random points (m, 2) [m] in the cells of `mask` (empty if none)."""
        flat = np.flatnonzero(mask & self.inner)
        if len(flat) == 0 or m == 0:
            return np.zeros((0, 2))
        g = self.t.grid
        cells = self.rng.choice(flat, size=m)
        ix, iy = np.divmod(cells, g.ny)
        jitter = self.rng.uniform(0.0, 1.0, (m, 2))
        return np.stack(
            [g.x_min + (ix + jitter[:, 0]) * g.resolution, g.y_min + (iy + jitter[:, 1]) * g.resolution], axis=1
        )

    def beyond_at(self, xy: np.ndarray) -> np.ndarray:
        """Distance (N,) [m] beyond the nearest trail band's edge at points (N, 2)."""
        return bilinear(self.t.grid, self.beyond, xy)

    def accept(
        self, cand: np.ndarray, radius: np.ndarray, n: int, gap: float = 0.2, reserve: bool = True
    ) -> np.ndarray:
        """Indices of up to n candidates (M, 2) whose discs overlap no accepted disc (greedy, in order)."""
        taken: list[int] = []
        xy, r = self.xy, self.r
        new_xy, new_r = [], []
        for i in range(len(cand)):
            if len(taken) >= n:
                break
            c, ri = cand[i], radius[i]
            if len(xy) and np.any(np.hypot(*(xy - c).T) < r + ri + gap):
                continue
            if new_xy and np.any(np.hypot(*(np.asarray(new_xy) - c).T) < np.asarray(new_r) + ri + gap):
                continue
            taken.append(i)
            new_xy.append(c)
            new_r.append(ri)
        if reserve and taken:
            self.reserve(np.asarray(new_xy), np.asarray(new_r))
        return np.asarray(taken, dtype=np.int64)

    def reserve(self, xy: np.ndarray, r: np.ndarray) -> None:
        """Mark discs (K, 2), (K,) as occupied."""
        self.xy = np.concatenate([self.xy, np.reshape(xy, (-1, 2))])
        self.r = np.concatenate([self.r, np.ravel(r)])

    def place(
        self,
        n: int,
        radius: np.ndarray,
        clear: np.ndarray,
        near_share: float,
        near_width: float = 4.0,
        allow_wet: bool = False,
        extra: np.ndarray | None = None,
    ) -> np.ndarray:
        """Indices into `radius` and positions (n', 2) of up to n objects, a share beside the trails.

        Object i needs `clear[i]` [m] beyond the band edge (plus the clearance); near ones lie within
        `near_width` [m] of that limit.
        """
        if n == 0:
            return np.zeros((0, 2))
        limit = self.clearance + clear  # (n,)
        base = self.inner & (True if allow_wet else ~self.wet)
        if extra is not None:
            base = base & extra
        n_near = int(round(n * near_share))
        m = 30 * n + 50
        near = self.sample(base & (self.beyond > limit.min()) & (self.beyond < limit.max() + near_width), m)
        far = self.sample(base & (self.beyond > limit.min()), m)
        out = np.zeros((n, 2))
        got = np.zeros(n, dtype=bool)
        for cand, want, band in ((near, n_near, True), (far, n, False)):
            idx = np.flatnonzero(~got)[: want - int(got.sum()) if band else None]
            if len(idx) == 0 or len(cand) == 0:
                continue
            # Pair candidate j with object idx[j % len(idx)]; keep those far enough from the bands.
            obj = idx[np.arange(len(cand)) % len(idx)]
            b = self.beyond_at(cand)
            ok = b > limit[obj]
            if band:
                ok &= b < limit[obj] + near_width
            cand, obj = cand[ok], obj[ok]
            # Greedy over candidates, one per object.
            for j in range(len(cand)):
                if got[obj[j]]:
                    continue
                sel = self.accept(cand[j : j + 1], radius[obj[j] : obj[j] + 1], 1)
                if len(sel):
                    out[obj[j]] = cand[j]
                    got[obj[j]] = True
                if got[idx].all():
                    break
        return np.where(got[:, None], out, np.nan)


def scaled_count(count: int, size: float) -> int:
    """Count for a world of side `size` [m] from a count per 100 m x 100 m (at least 1 if non-zero)."""
    return 0 if count <= 0 else max(1, int(round(count * (size / 100.0) ** 2)))


def trail_frame(terrain: Terrain, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent heading (N,) [rad] of the nearest trail at points (N, 2), and the distance beyond its band."""
    g = terrain.grid
    ix = np.clip(((xy[:, 0] - g.x_min) / g.resolution).astype(int), 0, g.nx - 1)
    iy = np.clip(((xy[:, 1] - g.y_min) / g.resolution).astype(int), 0, g.ny - 1)
    tid, k = terrain.trail_id[ix, iy], terrain.trail_index[ix, iy]
    heading = np.zeros(len(xy))
    for i, t in enumerate(terrain.trails):
        sel = tid == i
        if sel.any():
            a = t.points[np.minimum(k[sel] + 1, len(t.points) - 1)] - t.points[np.maximum(k[sel] - 1, 0)]
            heading[sel] = np.arctan2(a[:, 1], a[:, 0])
    return heading, terrain.trail_dist[ix, iy] - terrain.trail_half_width[ix, iy]


def ground(terrain: Terrain, xy: np.ndarray) -> np.ndarray:
    """Ground height (N,) [m] at points (N, 2)."""
    return bilinear(terrain.grid, terrain.height, xy)


def valid(xy: np.ndarray) -> np.ndarray:
    """Mask (N,) of placed positions (unplaced ones are NaN)."""
    return np.isfinite(xy[:, 0])
