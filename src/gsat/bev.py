"""BEV grid geometry, vectorized pillarization (paper eq. 4) and BEV projection of point labels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsat.data.ontology import ANOMALOUS, NORMAL, UNKNOWN

N_FEATURES = 7  # x_l, y_l, z, x_c, y_c, z_c, sigma_z
_BLAS_ROWS = 12288  # rows per sgemm call: 7 * 12288 * 3 <= 65536 * 4, OpenBLAS's threading threshold
# (3, 7) copies a point's [x_l, y_l, z] into feature columns 0-2 and 3-5.
_SPREAD = np.array([[1, 0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 1, 0, 0], [0, 0, 1, 0, 0, 1, 0]], dtype=np.float32)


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


def point_ranks(xyz_bits: np.ndarray, salt: int) -> np.ndarray:
    """Pseudo-random ranks (n,) uint32 of points from their float32 bits (3, n) uint32 and a salt.

    A function of each point's coordinates (and the salt), not of its position in the cloud, so the
    random subset of a capped pillar is the same however the sensor driver orders its points: a scan
    read from a bag maps exactly like its folder copy. Hash: odd-constant multiplies, then lowbias32.
    """
    u32 = np.uint32
    h = np.multiply(xyz_bits[0], u32(0x9E3779B1))  # (n,) wrapping uint32 arithmetic
    h ^= np.multiply(xyz_bits[1], u32(0x85EBCA77))
    h ^= np.multiply(xyz_bits[2], u32(0xC2B2AE3D))
    h ^= u32(salt & 0xFFFFFFFF)
    h ^= h >> u32(16)
    h *= u32(0x7FEB352D)
    h ^= h >> u32(15)
    h *= u32(0x846CA68B)
    h ^= h >> u32(16)
    return h


def _sort_by_cell(
    key: np.ndarray, idx: np.ndarray, n_cells: int, n_points: int, rng: np.random.Generator | None,
    rank: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Order (n,) of the points idx (n,) by cell key (n,), random within a cell, and the sorted keys (n,) uint64.

    One value sort of packed uint64 words [cell | 32 random bits | point index] (AVX-512 accelerated in
    numpy >= 2) replaces an argsort plus a per-pillar shuffle: the first M points of every cell are then
    a uniform random subset (a tie of the >= 16, usually 32, random bits falls back to input order).
    The random bits are `rank` (n,) uint32 when given (`point_ranks`), else drawn from rng.
    """
    cell_bits = max(1, (n_cells - 1).bit_length())
    idx_bits = max(1, (n_points - 1).bit_length())
    rand_bits = 64 - cell_bits - idx_bits
    if rank is None:  # 32 random bits per point from half as many raw 64-bit draws
        rank = rng.bit_generator.random_raw(len(idx) // 2 + 1).view(np.uint32)[: len(idx)]
    if rand_bits < 16:  # huge grids or clouds: lexsort fallback (slower, same semantics)
        o = np.lexsort((idx, rank, key))
        return idx[o], key[o].astype(np.uint64)
    u64 = np.uint64
    word = np.left_shift(key, u64(64 - cell_bits), dtype=u64)
    rand = np.left_shift(rank, u64(idx_bits), dtype=u64)  # shifted above the index field
    if rand_bits < 32:
        rand &= u64((1 << (64 - cell_bits)) - 1)
    rand |= idx.view(u64)
    word |= rand
    word.sort()
    keys = word >> u64(64 - cell_bits)
    word &= u64((1 << idx_bits) - 1)
    return word.view(np.intp), keys


def _pillar_sums(pts: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Float64 sums (4, P) of x_l, y_l, z, z^2 over pillars (starts, counts (P,)), from float32 rows (3, n).

    float32 z squared is exact in float64, so E[z^2] - E[z]^2 only loses ~1e-15 m^2.
    """
    n_pil = len(starts)
    if pts.shape[1] < 8 * n_pil:  # many tiny pillars: bincount (cost per point) beats reduceat (per segment)
        pid = np.repeat(np.arange(n_pil), counts)  # (n,) pillar of each sorted point
        rows = [*pts, np.square(pts[2], dtype=np.float64)]
        return np.stack([np.bincount(pid, row, n_pil) for row in rows])
    p64 = np.empty((4, pts.shape[1]))  # reduceat is fastest on float64 input
    p64[:3] = pts
    np.square(p64[2], out=p64[3])
    return np.add.reduceat(p64, starts, axis=1)


def pillarize(
    points: np.ndarray,
    grid: Grid,
    z_min: float = -2.0,
    z_max: float = 2.0,
    max_points: int = 32,
    seed: int | np.random.Generator | None = 0,
) -> Pillars:
    """Crop points (N, >=3) and build the pillar tensor of eq. 4; a seeded random subset above M.

    Pillar means and sigma_z are taken over all points of the pillar, before the cap to M. The subset
    (and the order of the points in a pillar) depends on the seed and on the points, not on their order
    in the input: a permuted cloud gives the same pillars bit for bit (`point_ranks`).
    """
    from scipy.linalg.blas import sgemm  # local: keeps `import gsat.bev` light

    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    m = int(max_points)
    nx, ny, res = grid.nx, grid.ny, grid.resolution
    n_cells = nx * ny
    pts = np.array(np.asarray(points)[:, :3].T, dtype=np.float32, order="C")  # (3, N) own copy: x, y, z [m]
    x, y, z = pts
    idx = np.flatnonzero(crop_points(pts.T, grid, z_min, z_max))  # (n,) points kept
    n = len(idx)
    if n == 0:
        return Pillars(np.zeros((0, m, N_FEATURES), np.float32), np.zeros((0, 2), np.int32),
                       np.zeros(0, np.int32), grid)

    # Cell index as in Grid.cell_index (float32), capped against rounding just below x_max. Only the
    # cropped points' keys are used, so garbage (and silenced warnings) from NaN or far points do not matter.
    kdt = np.uint16 if n_cells <= 1 << 16 else np.uint32 if n_cells <= 1 << 32 else np.uint64
    with np.errstate(invalid="ignore"):
        fx = x - grid.x_min
        fx /= res
        np.floor(fx, out=fx)
        np.minimum(fx, nx - 1, out=fx)
        fy = y - grid.y_min
        fy /= res
        np.floor(fy, out=fy)
        np.minimum(fy, ny - 1, out=fy)
        key = fx.astype(kdt)  # (N,) linear cell index ix * ny + iy
        key *= kdt(ny)
        key += fy.astype(kdt)
        # In place: x, y become the offsets x_l, y_l from the cell centre x_min + (ix + 0.5) res [m].
        fx *= np.float32(res)
        fx += np.float32(grid.x_min + 0.5 * res)
        x -= fx
        fy *= np.float32(res)
        fy += np.float32(grid.y_min + 0.5 * res)
        y -= fy

    # Random order within a cell from the points' own bits (x_l, y_l, z): independent of the input order.
    rank = point_ranks(np.take(pts.view(np.uint32), idx, axis=1), int(rng.bit_generator.random_raw()))
    order, keys = _sort_by_cell(key[idx], idx, n_cells, len(x), None, rank)  # (n,), (n,)
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(keys[1:], keys[:-1], out=first[1:])
    starts = np.flatnonzero(first)  # (P,) first sorted point of each pillar
    n_pil = len(starts)
    counts = np.diff(starts, append=n)  # (P,) points per pillar before the cap

    pts = np.take(pts, order, axis=1)  # (3, n) x_l, y_l, z sorted by pillar
    mean = _pillar_sums(pts, starts, counts) / counts  # (4, P) means of x_l, y_l, z [m] and z^2 [m^2]
    var_z = np.maximum(mean[3] - mean[2] ** 2, 0.0)  # (P,) population variance of z [m^2]
    table = np.zeros((n_pil, N_FEATURES), dtype=np.float32)  # per pillar, added to [xl yl z xl yl z 0]
    table[:, 3:6] = -mean[:3].T  # minus the mean offsets from the cell centre and the mean z [m]
    table[:, 6] = np.sqrt(var_z)

    # The first min(count, M) sorted points of each pillar are kept (a random subset: random order in a
    # cell); kept point j of pillar p goes to row p * M + j of the (P * M, 7) feature matrix.
    kept_counts = np.minimum(counts, m)  # (P,)
    row0 = np.arange(0, n_pil * m, m)  # (P,) first feature row of each pillar
    if counts.max() <= m:
        kpid = np.repeat(np.arange(n_pil), counts)  # (n,) pillar of each (kept) point
        slot = (row0 - starts)[kpid]
        slot += np.arange(n)
    else:
        kept_start = np.cumsum(kept_counts) - kept_counts  # (P,) first kept point of each pillar
        kpid = np.repeat(np.arange(n_pil), kept_counts)  # (n_kept,) pillar of each kept point
        rank = np.arange(len(kpid))
        slot = (row0 - kept_start)[kpid] + rank
        pts = np.take(pts, (starts - kept_start)[kpid] + rank, axis=1)  # (3, n_kept)

    # Rows (n_kept, 7) = table[kpid] + [xl yl z] @ _SPREAD by BLAS (exact: products with 1 and 0), in
    # blocks small enough that OpenBLAS stays on this thread (its spinning helpers stall a loaded machine).
    feat = np.take(table, kpid, axis=0)
    for i in range(0, len(kpid), _BLAS_ROWS):
        blk = slice(i, i + _BLAS_ROWS)
        sgemm(1.0, _SPREAD.T, pts[:, blk].T, beta=1.0, c=feat[blk].T, trans_b=1, overwrite_c=1)
    features = np.zeros((n_pil, m, N_FEATURES), dtype=np.float32)
    row = np.dtype((np.void, 4 * N_FEATURES))  # one 28-byte feature row, scattered as a unit
    np.put(features.view(row).reshape(-1), slot, feat.view(row).reshape(-1))

    cells = keys[starts].astype(np.int64)  # (P,) linear cell index
    coords = np.empty((n_pil, 2), dtype=np.int32)  # [ix, iy] by // and - (np.divmod is not vectorized)
    coords[:, 0] = cells // ny
    coords[:, 1] = cells - coords[:, 0] * ny
    return Pillars(
        features=features,
        coords=coords,
        counts=kept_counts.astype(np.int32),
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
