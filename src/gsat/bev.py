"""BEV grid geometry, vectorized pillarization (paper eq. 4) and BEV projection of point labels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsat.data.ontology import ANOMALOUS, NORMAL, UNKNOWN

N_FEATURES = 7  # x_l, y_l, z, x_c, y_c, z_c, sigma_z


@dataclass(frozen=True)
class Grid:
    """Axis-aligned BEV grid; arrays are indexed [ix, iy], ix = floor((x - x_min) / resolution)."""

    x_min: float  # [m]
    y_min: float  # [m]
    resolution: float  # [m]
    nx: int
    ny: int

    @classmethod
    def centered(cls, length_x: float, length_y: float, resolution: float) -> Grid:
        """Grid of length_x x length_y metres centred on the origin."""
        nx = int(round(length_x / resolution))
        ny = int(round(length_y / resolution))
        return cls(-nx * resolution / 2.0, -ny * resolution / 2.0, float(resolution), nx, ny)

    @property
    def x_max(self) -> float:
        """Upper x bound [m] (exclusive)."""
        return self.x_min + self.nx * self.resolution

    @property
    def y_max(self) -> float:
        """Upper y bound [m] (exclusive)."""
        return self.y_min + self.ny * self.resolution

    @property
    def shape(self) -> tuple[int, int]:
        """(nx, ny)."""
        return (self.nx, self.ny)

    def cell_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices (ix, iy) int64 of points (N, >=2) and the mask (N,) of points inside the grid."""
        ix = np.floor((xy[:, 0] - self.x_min) / self.resolution).astype(np.int64)
        iy = np.floor((xy[:, 1] - self.y_min) / self.resolution).astype(np.int64)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return ix, iy, inside

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre coordinates [m] of the cells along x (nx,) and along y (ny,)."""
        cx = self.x_min + (np.arange(self.nx) + 0.5) * self.resolution
        cy = self.y_min + (np.arange(self.ny) + 0.5) * self.resolution
        return cx, cy

    def crop(self, length_x: float, length_y: float) -> tuple[Grid, slice, slice]:
        """Centred sub-grid of the given size and the slices that cut it out of this grid's arrays."""
        sub = Grid.centered(length_x, length_y, self.resolution)
        ox = int(round((sub.x_min - self.x_min) / self.resolution))
        oy = int(round((sub.y_min - self.y_min) / self.resolution))
        if ox < 0 or oy < 0 or ox + sub.nx > self.nx or oy + sub.ny > self.ny:
            raise ValueError(f"crop {length_x} x {length_y} m does not fit in grid {self}")
        return sub, slice(ox, ox + sub.nx), slice(oy, oy + sub.ny)


@dataclass
class Pillars:
    """Non-empty pillars of one scan, ordered by linear cell index ix * ny + iy."""

    features: np.ndarray  # (P, M, 7) float32, zero-padded beyond counts
    coords: np.ndarray  # (P, 2) int32 [ix, iy]
    counts: np.ndarray  # (P,) int32 points stored per pillar (<= M)
    grid: Grid

    @property
    def occupied(self) -> np.ndarray:
        """Mask (nx, ny) bool of cells holding at least one point."""
        mask = np.zeros(self.grid.shape, dtype=bool)
        mask[self.coords[:, 0], self.coords[:, 1]] = True
        return mask


def crop_points(points: np.ndarray, grid: Grid, z_min: float, z_max: float) -> np.ndarray:
    """Mask (N,) of points inside the grid's x/y extent and z in [z_min, z_max]."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return (
        (x >= grid.x_min) & (x < grid.x_max) & (y >= grid.y_min) & (y < grid.y_max)
        & (z >= z_min) & (z <= z_max)
    )


def pillarize(
    points: np.ndarray,
    grid: Grid,
    z_min: float = -2.0,
    z_max: float = 2.0,
    max_points: int = 32,
    seed: int | np.random.Generator | None = 0,
) -> Pillars:
    """Crop points (N, >=3) and build the pillar tensor of eq. 4; a seeded random subset above M.

    Pillar means and sigma_z are taken over all points of the pillar, before the cap to M.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    pts = np.asarray(points[:, :3], dtype=np.float32)
    keep = crop_points(pts, grid, z_min, z_max)
    pts = pts[keep]
    ix, iy, _ = grid.cell_index(pts)
    key = ix * grid.ny + iy  # (N,) linear cell index
    # Random order first, then a stable sort by cell: the first M points of each cell are a random subset.
    order = rng.permutation(len(pts))
    order = order[np.argsort(key[order], kind="stable")]
    key = key[order]
    pts = pts[order]
    cells, start, counts_all = np.unique(key, return_index=True, return_counts=True)
    pillar = np.repeat(np.arange(len(cells)), counts_all)  # (N,) pillar of each sorted point
    rank = np.arange(len(pts)) - start[pillar]  # position of the point inside its pillar
    n = counts_all.astype(np.float64)
    mean = np.stack([np.bincount(pillar, pts[:, d], len(cells)) for d in range(3)], axis=1) / n[:, None]
    var_z = np.bincount(pillar, (pts[:, 2] - mean[pillar, 2]) ** 2, len(cells)) / n
    pix = (cells // grid.ny).astype(np.int32)
    piy = (cells % grid.ny).astype(np.int32)
    cx = grid.x_min + (pix + 0.5) * grid.resolution
    cy = grid.y_min + (piy + 0.5) * grid.resolution
    sel = rank < max_points
    p, r, q = pillar[sel], rank[sel], pts[sel]
    features = np.zeros((len(cells), max_points, N_FEATURES), dtype=np.float32)
    features[p, r, 0] = q[:, 0] - cx[p]
    features[p, r, 1] = q[:, 1] - cy[p]
    features[p, r, 2] = q[:, 2]
    features[p, r, 3:6] = q - mean[p]
    features[p, r, 6] = np.sqrt(var_z)[p]
    return Pillars(
        features=features,
        coords=np.stack([pix, piy], axis=1),
        counts=np.minimum(counts_all, max_points).astype(np.int32),
        grid=grid,
    )


def project_labels(points: np.ndarray, category: np.ndarray, grid: Grid) -> np.ndarray:
    """BEV labels (nx, ny) uint8: 0 unknown, 1 normal, 2 anomalous, from per-point categories (N,).

    A cell is anomalous if any point in it is anomalous, normal if it has normal points and no
    anomalous ones; ignored points (category 0) do not count. Callers crop z beforehand if wanted.
    """
    ix, iy, inside = grid.cell_index(points)
    cat = np.asarray(category)[inside]
    flat = np.zeros(grid.nx * grid.ny, dtype=np.uint8)
    # Max over categories gives anomalous (2) > normal (1) > unknown (0).
    np.maximum.at(flat, ix[inside] * grid.ny + iy[inside], cat.astype(np.uint8))
    out = flat.reshape(grid.nx, grid.ny)
    assert UNKNOWN < NORMAL < ANOMALOUS
    return out


def point_counts(points: np.ndarray, grid: Grid) -> np.ndarray:
    """Number of points per cell (nx, ny) int32."""
    ix, iy, inside = grid.cell_index(points)
    flat = np.bincount(ix[inside] * grid.ny + iy[inside], minlength=grid.nx * grid.ny)
    return flat.reshape(grid.nx, grid.ny).astype(np.int32)
