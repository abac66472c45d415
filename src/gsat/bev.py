"""BEV grid geometry, vectorized pillarization (paper eq. 4) and BEV projection of point labels."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from gsat.data.ontology import ANOMALOUS, NORMAL, UNKNOWN

N_FEATURES = 7  # x_l, y_l, z, x_c, y_c, z_c, sigma_z (eq. 4); + z - ground (`local_ground`), + permeability
_BLAS_ROWS = 12288  # rows per sgemm call: 7 * 12288 * 3 <= 65536 * 4, OpenBLAS's threading threshold
# (3, 7) copies a point's [x_l, y_l, z] into feature columns 0-2 and 3-5.
_SPREAD = np.array([[1, 0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 1, 0, 0], [0, 0, 1, 0, 0, 1, 0]], dtype=np.float32)


@lru_cache(maxsize=4)
def feature_spread(ground: bool = False, permeability: bool = False, slope: bool = False) -> np.ndarray:
    """(3, F) float32 spreading a point's [x_l, y_l, z] to its feature columns (the rest are per-pillar terms).

    Columns: eq. 4's 7; then z - ground (z spread, the ground subtracted per pillar) with `ground`; then the
    pillar's ray permeability with `permeability` and its local ground slope with `slope` (per-pillar
    constants, nothing spread). Read-only, cached.
    """
    constants = int(bool(permeability)) + int(bool(slope))
    cols = [_SPREAD] + ([np.float32([[0], [0], [1]])] if ground else []) + ([np.zeros((3, constants), np.float32)]
                                                                          if constants else [])
    spread = np.ascontiguousarray(np.concatenate(cols, axis=1))
    spread.setflags(write=False)
    return spread


def n_point_features(ground_radius: float, permeability: bool = False, slope_radius: float = 0.0) -> int:
    """Point features per point: 7 (eq. 4), + 1 when ground_radius > 0 (height above the local ground), + 1
    with the ray permeability (`gsat.permeability`), + 1 when slope_radius > 0 (the local ground slope)."""
    return N_FEATURES + (ground_radius > 0) + bool(permeability) + (slope_radius > 0)


class GridAlignmentError(ValueError):
    """A window whose cells would not coincide with its grid's (see `Grid.crop`)."""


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
        """Centred sub-grid of the given size and the slices that cut it out of this grid's arrays.

        Raises ValueError when it does not fit, and GridAlignmentError (a ValueError) when its cells do not
        coincide with this grid's (an odd difference in cell count: the slices would be half a cell off).
        """
        sub = Grid.centered(length_x, length_y, self.resolution)
        fx = (sub.x_min - self.x_min) / self.resolution
        fy = (sub.y_min - self.y_min) / self.resolution
        ox, oy = int(round(fx)), int(round(fy))
        if ox < 0 or oy < 0 or ox + sub.nx > self.nx or oy + sub.ny > self.ny:
            raise ValueError(f"crop {length_x} x {length_y} m does not fit in grid {self}")
        if abs(fx - ox) > 1e-6 or abs(fy - oy) > 1e-6:
            raise GridAlignmentError(
                f"crop {length_x} x {length_y} m ({sub.nx} x {sub.ny} cells) is not aligned with the cells of grid "
                f"{self}: centred in it, its cells are offset by half a cell; choose a size whose cell count "
                f"differs from {self.nx} x {self.ny} by an even number")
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


@lru_cache(maxsize=64)
def _seed_salt(seed: int) -> int:
    return int(np.random.default_rng(seed).bit_generator.random_raw())


def _salt(seed: int | np.random.Generator | None) -> int:
    """The 64-bit salt of `point_ranks`: the first raw draw of the seed's generator (cached for int seeds)."""
    if isinstance(seed, np.random.Generator):
        return int(seed.bit_generator.random_raw())
    if seed is None:
        return int(np.random.default_rng().bit_generator.random_raw())
    return _seed_salt(int(seed))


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


def _pillar_sums(pts: np.ndarray, starts: np.ndarray, counts: np.ndarray, keys: np.ndarray | None = None,
                 n_cells: int = 0) -> np.ndarray:
    """Float64 sums (4, P) of x_l, y_l, z, z^2 over pillars (starts, counts (P,)), from float32 rows (3, n).

    float32 z squared is exact in float64, so E[z^2] - E[z]^2 only loses ~1e-15 m^2. With the sorted cell
    keys (n,) of a small grid (n_cells cells) the bincounts go straight to cells (no pillar-id array).
    """
    n_pil = len(starts)
    if pts.shape[1] < 8 * n_pil:  # many tiny pillars: bincount (cost per point) beats reduceat (per segment)
        rows = [*pts, np.square(pts[2], dtype=np.float64)]
        if keys is not None and n_cells <= 4 * pts.shape[1]:  # same order of additions: the same sums
            keys = keys.astype(np.intp)
            cells = keys[starts]
            return np.stack([np.bincount(keys, row, n_cells)[cells] for row in rows])
        pid = np.repeat(np.arange(n_pil), counts)  # (n,) pillar of each sorted point
        return np.stack([np.bincount(pid, row, n_pil) for row in rows])
    p64 = np.empty((4, pts.shape[1]))  # reduceat is fastest on float64 input
    p64[:3] = pts
    np.square(p64[2], out=p64[3])
    return np.add.reduceat(p64, starts, axis=1)


@dataclass
class PillarPoints:
    """A pillarized scan without padding: the kept points of every pillar and the per-pillar statistics.

    `padded()` gives the `Pillars` tensor of eq. 4; inference can skip it (`FusedGSATNet` encodes these
    directly), and the map layers take the highest point per cell from `z_max`.
    """

    points: np.ndarray  # (3, K) float32 x_l, y_l, z [m] of the kept points, pillar-major, K = counts.sum()
    counts: np.ndarray  # (P,) int32 kept points per pillar (1..M)
    coords: np.ndarray  # (P, 2) int32 [ix, iy], ordered by linear index ix * ny + iy
    offsets: np.ndarray  # (P, 4) float32 [-mean x_l, -mean y_l, -mean z, sigma_z] [m] over all points of the pillar
    z_max: np.ndarray  # (P,) float32 highest z [m] of all points of the pillar (before the cap to M)
    grid: Grid
    max_points: int
    _cells: np.ndarray | None = field(default=None, repr=False)  # (P,) int64 linear index, see `cell_index`
    ground: np.ndarray | None = None  # (P,) float32 local ground height [m] (`local_ground`): feature z - ground
    permeability: np.ndarray | None = None  # (P,) float32 ray permeability in [0, 1] (`gsat.permeability`)
    slope: np.ndarray | None = None  # (P,) float32 tan of the local ground slope (`local_slope`)

    @property
    def n_features(self) -> int:
        """Point features per point: 7 (eq. 4), + the height above the local ground, + the permeability, + the
        local slope."""
        return N_FEATURES + (self.ground is not None) + (self.permeability is not None) + (self.slope is not None)

    def pillar_terms(self) -> np.ndarray:
        """Per-pillar constants (P, 4..7) float32 [-mean x_l, -mean y_l, -mean z, sigma_z(, -ground)(, perm)(, slope)].

        A point's features are [x_l, y_l, z] spread to their columns plus these (`point_features`), which
        lets the BN-folded encoder split its linear layer into a per-point and a per-pillar term.
        """
        extra = [v[:, None] for v in (None if self.ground is None else -self.ground, self.permeability, self.slope)
                 if v is not None]
        return np.concatenate([self.offsets, *extra], axis=1) if extra else self.offsets

    def point_features(self, out: np.ndarray | None = None) -> np.ndarray:
        """Features (K, F) float32 of the kept points, pillar-major, in the columns of `padded()` (F = n_features).

        out: a C-contiguous (K, F) float32 array to write them into (a batch's rows), returned.
        """
        from scipy.linalg.blas import sgemm  # local: keeps `import gsat.bev` light

        n_pil = len(self.counts)
        k, nf = int(self.points.shape[1]), self.n_features
        if out is not None and (out.shape != (k, nf) or out.dtype != np.float32 or not out.flags.c_contiguous):
            raise ValueError(f"point_features: out must be C-contiguous float32 ({k}, {nf}), "
                             f"got {out.dtype} {out.shape}")
        if n_pil == 0:
            return np.zeros((0, nf), np.float32) if out is None else out
        table = np.zeros((n_pil, nf), dtype=np.float32)  # per pillar, added to [xl yl z xl yl z 0 (z) (0) (0)]
        table[:, 3:] = self.pillar_terms()
        spread = feature_spread(self.ground is not None, self.permeability is not None, self.slope is not None)
        kpid = np.repeat(np.arange(n_pil), self.counts.astype(np.int64))  # (K,) pillar of each kept point
        # Rows (K, F) = table[kpid] + [xl yl z] @ spread by BLAS (exact: products with 1 and 0), in blocks
        # small enough that OpenBLAS stays on this thread (its spinning helpers stall a loaded machine).
        pts = self.points
        feat = np.take(table, kpid, axis=0, out=out)  # (K, F)
        for i in range(0, len(kpid), _BLAS_ROWS):
            blk = slice(i, i + _BLAS_ROWS)
            sgemm(1.0, spread.T, pts[:, blk].T, beta=1.0, c=feat[blk].T, trans_b=1, overwrite_c=1)
        return feat

    @property
    def features(self) -> np.ndarray:
        """= `point_features()` (K, 7): what a training batch carries instead of the padded (P, M, 7) tensor."""
        return self.point_features()

    def padded(self) -> Pillars:
        """The zero-padded pillar tensor (P, M, F) of eq. 4: [x_l, y_l, z, x_l - mean, y_l - mean, z - mean, sigma]
        (and z - ground with `ground`, the permeability with `permeability`, the slope with `slope`)."""
        m, n_pil, nf = self.max_points, len(self.counts), self.n_features
        if n_pil == 0:
            return Pillars(np.zeros((0, m, nf), np.float32), self.coords, self.counts, self.grid)
        counts = self.counts.astype(np.int64)
        kept_start = np.cumsum(counts) - counts  # (P,) first kept point of each pillar
        kpid = np.repeat(np.arange(n_pil), counts)  # (K,) pillar of each kept point
        slot = (np.arange(0, n_pil * m, m) - kept_start)[kpid]  # kept point j of pillar p -> row p * M + j
        slot += np.arange(len(kpid))
        feat = self.point_features()
        features = np.zeros((n_pil, m, nf), dtype=np.float32)
        row = np.dtype((np.void, 4 * nf))  # one 28- (32-) byte feature row, scattered as a unit
        np.put(features.view(row).reshape(-1), slot, feat.view(row).reshape(-1))
        return Pillars(features=features, coords=self.coords, counts=self.counts, grid=self.grid)

    def slot_order(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Slot-major layout of the kept points: rows (K,) of `points`, pillars by count (P,), widths (S,).

        Slot j lists point j of every pillar holding more than j points, the pillars in `by_count` order
        (descending count), so slot j holds the first widths[j] pillars of `by_count`: a max over each
        pillar's points becomes S <= M maxima over contiguous prefixes (no per-segment loop).
        """
        c = self.counts
        key = (self.max_points - c).astype(np.uint8 if self.max_points < 256 else np.int64)
        by_count = np.argsort(key, kind="stable")  # (P,) radix sort of a uint8 key
        widths = np.cumsum(np.bincount(c, minlength=self.max_points + 1)[::-1])[::-1][1:]  # (M,) count > j
        widths = widths[widths > 0]  # (S,)
        first = (np.cumsum(c) - c)[by_count]  # (P,) row of each pillar's first point, by count
        rows = np.concatenate([first[:w] + j for j, w in enumerate(widths)])  # (K,) one block per slot
        return rows, by_count, widths

    def cell_index(self) -> np.ndarray:
        """Linear cell index (P,) int64 ix * ny + iy of the pillars."""
        if self._cells is None:
            self._cells = self.coords[:, 0].astype(np.int64) * self.grid.ny + self.coords[:, 1]
        return self._cells


def pillar_points(
    points: np.ndarray,
    grid: Grid,
    z_min: float = -2.0,
    z_max: float = 2.0,
    max_points: int = 32,
    seed: int | np.random.Generator | None = 0,
    ground_radius: float = 0.0,
    permeability: bool = False,
    slope_radius: float = 0.0,
    overhang_height: float = 0.0,
    overhang_radius: float = 0.45,
) -> PillarPoints:
    """Crop points (N, >=3) to the grid and z range, group them into pillars, keep a seeded random subset of M.

    Pillar means, sigma_z and z_max are taken over all points of the pillar, before the cap to M. The subset
    (and the order of the points in a pillar) depends on the seed and on the points, not on their order
    in the input: a permuted cloud gives the same pillars bit for bit (`point_ranks`). ground_radius > 0 [m]
    also gives each pillar its local ground height (`local_ground`, the feature z - ground); `permeability`
    its ray permeability (`gsat.permeability`: every finite point of `points` is a ray from the sensor at the
    origin, so the points must be in the levelled sensor frame); slope_radius > 0 [m] its local ground slope
    (`local_slope`; levelled points, z up). overhang_height > 0 [m] also drops the points higher than that
    above their local ground (`below_overhang`, the lowest point within overhang_radius [m]): crowns and
    branches the platform passes under; the permeability still counts their rays.
    """
    m = int(max_points)
    nx, ny, res = grid.nx, grid.ny, grid.resolution
    n_cells = nx * ny
    pts = np.array(np.asarray(points)[:, :3].T, dtype=np.float32, order="C")  # (3, N) own copy: x, y, z [m]
    x, y, z = pts
    keep = crop_points(pts.T, grid, z_min, z_max)  # (N,)
    idx = np.flatnonzero(keep)  # (n,) points kept
    n = len(idx)
    if n == 0:
        return PillarPoints(np.zeros((3, 0), np.float32), np.zeros(0, np.int32), np.zeros((0, 2), np.int32),
                            np.zeros((0, 4), np.float32), np.zeros(0, np.float32), grid, m,
                            ground=np.zeros(0, np.float32) if ground_radius > 0 else None,
                            permeability=np.zeros(0, np.float32) if permeability else None,
                            slope=np.zeros(0, np.float32) if slope_radius > 0 else None)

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
    if overhang_height > 0:  # before everything else: the dropped points are in no pillar's statistics
        keep[idx] = below_overhang(key[idx], z[idx], grid, overhang_height, overhang_radius)
        idx = np.flatnonzero(keep)  # (n,) never empty: the lowest point of the scan stays
        n = len(idx)

    # Random order within a cell from the points' own bits (x_l, y_l, z): independent of the input order.
    everything = n == len(x)  # already cropped (the mapping path): no gathers
    bits = pts.view(np.uint32) if everything else np.take(pts.view(np.uint32), idx, axis=1)  # (3, n)
    rank = point_ranks(bits, _salt(seed))
    order, keys = _sort_by_cell(key if everything else key[idx], idx, n_cells, len(x), None, rank)  # (n,), (n,)
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(keys[1:], keys[:-1], out=first[1:])
    starts = np.flatnonzero(first)  # (P,) first sorted point of each pillar
    n_pil = len(starts)
    counts = np.diff(starts, append=n)  # (P,) points per pillar before the cap

    pts = np.take(pts, order, axis=1)  # (3, n) x_l, y_l, z sorted by pillar
    small = n_cells <= 4 * n  # dense per-cell arrays are cheaper than per-pillar bookkeeping
    mean = _pillar_sums(pts, starts, counts, keys if small else None, n_cells) / counts  # (4, P) x_l, y_l, z, z^2
    var_z = np.maximum(mean[3] - mean[2] ** 2, 0.0)  # (P,) population variance of z [m^2]
    offsets = np.empty((n_pil, 4), dtype=np.float32)
    offsets[:, :3] = -mean[:3].T  # minus the mean offsets from the cell centre and the mean z [m]
    offsets[:, 3] = np.sqrt(var_z)
    cells = keys[starts].astype(np.int64)  # (P,) linear cell index
    if small:  # ufunc.at on a dense cell array: ~3x faster than reduceat over many tiny segments
        top = np.full(n_cells, -np.inf, dtype=np.float32)
        np.maximum.at(top, keys.astype(np.intp), pts[2])
        top = top[cells]  # (P,) highest z [m]
    else:
        top = np.maximum.reduceat(pts[2], starts)
    ground = perm = slope = None
    if ground_radius > 0 or permeability or slope_radius > 0:
        low = np.minimum.reduceat(pts[2], starts)  # (P,) lowest z [m] of each pillar, before the cap
    if ground_radius > 0:
        ground = local_ground(cells, low, grid, ground_radius)
    if slope_radius > 0:
        slope = local_slope(cells, low, grid, slope_radius)
    if permeability:
        from gsat.permeability import PERMEABILITY_FLOOR, ray_permeability

        pid = np.repeat(np.arange(n_pil), counts)  # (n,) pillar of each sorted point
        high = pts[2] > np.take(low, pid) + np.float32(PERMEABILITY_FLOOR)  # (n,) above its pillar's floor
        ends = np.bincount(pid[high], minlength=n_pil)  # (P,) rays that end in the pillar's band
        perm = ray_permeability(points, cells, low, top, ends, grid)

    # The first min(count, M) sorted points of each pillar are kept (a random subset: random order in a cell).
    kept_counts = np.minimum(counts, m)  # (P,)
    capped = np.flatnonzero(counts > m)  # (Q,) pillars holding more than M points
    if len(capped):  # drop the sorted points [start + M, start + count) of those pillars
        lo, extra = starts[capped] + m, counts[capped] - m  # (Q,) first dropped point, how many
        drop = np.repeat(lo - (np.cumsum(extra) - extra), extra) + np.arange(int(extra.sum()))  # (n - K,)
        keep = np.ones(n, dtype=bool)
        keep[drop] = False
        pts = np.compress(keep, pts, axis=1)  # (3, K)

    coords = np.empty((n_pil, 2), dtype=np.int32)  # [ix, iy] by // and - (np.divmod is not vectorized)
    coords[:, 0] = cells // ny
    coords[:, 1] = cells - coords[:, 0] * ny
    return PillarPoints(pts, kept_counts.astype(np.int32), coords, offsets, top, grid, m, cells, ground, perm, slope)


def below_overhang(cells: np.ndarray, z: np.ndarray, grid: Grid, height: float, radius: float) -> np.ndarray:
    """Mask (n,) of the points at most `height` [m] above their local ground: the lowest z of the points in a
    square of half-width radius [m] around their cell (cells (n,) linear indices ix * ny + iy, z (n,) [m]).

    What a platform passes under (tree crowns, branches) is not an obstacle to it, and nothing below lets a
    pillar's statistics tell such a cell from a solid one; costmaps drop such points alike (nav2's
    max_obstacle_height, above the ground rather than the sensor here, so that uphill ground is kept). A cell
    whose every point floats that high above its neighbours' ground loses its pillar (unknown).
    """
    every = np.arange(grid.nx * grid.ny)
    low = np.full(len(every), np.inf, dtype=np.float32)  # (nx*ny,) lowest z of each cell, inf where empty
    np.minimum.at(low, cells.astype(np.intp), z)
    return z <= local_ground(every, low, grid, radius)[cells] + np.float32(height)


def local_ground(cells: np.ndarray, z_low: np.ndarray, grid: Grid, radius: float) -> np.ndarray:
    """Local ground height (P,) float32 [m] of pillars: the lowest z_low (P,) in a square of half-width radius.

    cells (P,) are the pillars' linear indices ix * ny + iy. Each pillar's window holds the pillar itself, so
    z - ground >= 0 for its lowest point. A step's top lies above the ground at its foot, a slope's cells
    only tan(slope) * radius above theirs: the height a DEM filter's step and roughness see, as one feature.
    """
    from scipy.ndimage import minimum_filter  # local: keeps `import gsat.bev` light

    half = max(1, int(round(radius / grid.resolution)))  # [cells]
    dense = np.full(grid.nx * grid.ny, np.inf, dtype=np.float32)
    dense[cells] = z_low
    low = minimum_filter(dense.reshape(grid.nx, grid.ny), size=2 * half + 1, mode="constant", cval=np.inf)
    return low.reshape(-1)[cells]


SLOPE_MIN_CELLS = 6  # occupied cells a slope window needs; fewer: slope 0 (no estimate)


def local_slope(cells: np.ndarray, z_low: np.ndarray, grid: Grid, radius: float) -> np.ndarray:
    """Local ground slope (P,) float32 (tan, >= 0) of pillars: a least-squares plane z = a + b u + c v through the
    lowest z z_low (P,) of the occupied cells in a square of half-width radius [m] around each pillar; |(b, c)|.

    cells (P,) are the pillars' linear indices ix * ny + iy. The nine window sums of the normal equations come
    from separable correlations of the dense occupancy and z rasters (five passes along x shared by nine along
    y), so the cost does not grow with P. A window with fewer than SLOPE_MIN_CELLS occupied cells, or all of
    them on one line, gives 0.
    """
    from scipy.ndimage import correlate1d  # local: keeps `import gsat.bev` light

    half = max(1, int(round(radius / grid.resolution)))  # [cells]
    u = np.arange(-half, half + 1, dtype=np.float64) * grid.resolution  # (2h+1,) [m] neighbour offsets
    one = np.ones_like(u)
    occ = np.zeros(grid.nx * grid.ny)
    occ[cells] = 1.0
    z = np.zeros(grid.nx * grid.ny)
    z[cells] = z_low
    occ, z = occ.reshape(grid.nx, grid.ny), z.reshape(grid.nx, grid.ny)

    def along_x(a: np.ndarray, kx: np.ndarray) -> np.ndarray:
        """a correlated with kx(du) along x (nx, ny): the first pass of the separable window sums."""
        return correlate1d(a, kx, axis=0, mode="constant")

    def along_y(a: np.ndarray, ky: np.ndarray) -> np.ndarray:
        """The second pass, with ky(dv) along y, at the pillars (P,)."""
        return correlate1d(a, ky, axis=1, mode="constant").reshape(-1)[cells]

    occ_1, occ_u, occ_uu = (along_x(occ, k) for k in (one, u, u * u))  # five x-passes shared by the nine sums
    z_1, z_u = along_x(z, one), along_x(z, u)
    n, su, sv = along_y(occ_1, one), along_y(occ_u, one), along_y(occ_1, u)
    suu, svv, suv = along_y(occ_uu, one), along_y(occ_1, u * u), along_y(occ_u, u)
    sz, suz, svz = along_y(z_1, one), along_y(z_u, one), along_y(z_1, u)
    # centred normal equations for (b, c): [[Cuu Cuv] [Cuv Cvv]] (b, c) = (Cuz, Cvz)
    nn = np.maximum(n, 1.0)
    cuu, cvv, cuv = suu - su * su / nn, svv - sv * sv / nn, suv - su * sv / nn
    cuz, cvz = suz - su * sz / nn, svz - sv * sz / nn
    det = cuu * cvv - cuv * cuv  # [m^4]
    ok = (n >= SLOPE_MIN_CELLS) & (det > 1e-3 * grid.resolution**4 * nn**2)
    safe = np.where(ok, det, 1.0)
    b = (cuz * cvv - cvz * cuv) / safe
    c = (cvz * cuu - cuz * cuv) / safe
    return np.where(ok, np.hypot(b, c), 0.0).astype(np.float32)


def pillarize(
    points: np.ndarray,
    grid: Grid,
    z_min: float = -2.0,
    z_max: float = 2.0,
    max_points: int = 32,
    seed: int | np.random.Generator | None = 0,
) -> Pillars:
    """Crop points (N, >=3) and build the pillar tensor of eq. 4; a seeded random subset above M.

    = `pillar_points(...).padded()`: pillar means and sigma_z over all points of the pillar, before the cap
    to M; the subset depends on the seed and the points, not on their order in the input.
    """
    return pillar_points(points, grid, z_min, z_max, max_points, seed).padded()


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
