"""Vectorized disk windows over [ix, iy] grids: offsets, shifted stacks, PCA moments, batched 3x3 eigen.

Every window operation is a short Python loop over the K offsets of the disk (never over cells);
each step of it is one array operation on the whole grid.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

# Relative slack of the inclusive disk test: a cell centre exactly on the circle counts as inside,
# as grid_map's CircleIterator intends (`squareNorm <= radius^2`), independent of float rounding.
DISK_TOLERANCE = 1e-9


def disk_offsets(radius: float, resolution: float) -> np.ndarray:
    """Cell offsets (K, 2) int64 [di, dj] whose centres lie within `radius` [m] of a cell centre (inclusive).

    Replicates grid_map's CircleIterator: a cell belongs to the circle when the squared distance of its
    centre to the query centre is <= radius^2. The centre cell (0, 0) is always included.
    """
    if resolution <= 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    r_cells = max(float(radius), 0.0) / resolution
    reach = int(np.floor(r_cells * (1 + DISK_TOLERANCE)))
    off = np.arange(-reach, reach + 1)
    di, dj = np.meshgrid(off, off, indexing="ij")
    inside = (di * di + dj * dj) <= r_cells * r_cells * (1 + DISK_TOLERANCE)
    return np.stack([di[inside], dj[inside]], axis=1).astype(np.int64)


def window_stack(values: np.ndarray, offsets: np.ndarray, fill: float = np.nan) -> np.ndarray:
    """Shifted copies (K, nx, ny): out[k, i, j] = values[i + di_k, j + dj_k], `fill` outside the grid."""
    nx, ny = values.shape
    reach = int(np.abs(offsets).max()) if len(offsets) else 0
    padded = np.full((nx + 2 * reach, ny + 2 * reach), fill, dtype=values.dtype)
    padded[reach : reach + nx, reach : reach + ny] = values
    out = np.empty((len(offsets), nx, ny), dtype=values.dtype)
    for k, (di, dj) in enumerate(offsets):
        out[k] = padded[reach + di : reach + di + nx, reach + dj : reach + dj + ny]
    return out


@dataclass
class WindowMoments:
    """PCA moments of the valid cells (x, y, elevation) in a disk window around each selected cell.

    Sums are taken relative to the window's centre cell (x, y [m] of cell centres, z = elevation minus the
    centre's elevation; the xy sums in whole cells, exact), so constant-elevation windows give exact zeros.
    """

    count: np.ndarray  # (M,) float64 number of valid cells in the window
    scatter: np.ndarray  # (6, M) float64 un-normalised scatter sum (p - mean)(p - mean)^T: xx, yy, zz, xy, xz, yz
    collinear: np.ndarray  # (M,) bool: the window's cell centres are collinear in xy (incl. fewer than 3 cells)
    flat: np.ndarray  # (M,) bool: every valid elevation in the window is exactly equal


MAX_PATTERN_OFFSETS = 16  # disks up to this many cells use a table of their 2^K known-cell patterns


@functools.lru_cache(maxsize=16)
def _pattern_sums(offsets: tuple[tuple[int, int], ...]) -> np.ndarray:
    """Window sums (6, 2^K) [n, si, sj, sii, sjj, sij] of the cell offsets (in cells) for every known-cell pattern."""
    off = np.asarray(offsets, dtype=np.float64)  # (K, 2)
    bits = (np.arange(2 ** len(off))[:, None] >> np.arange(len(off))[None, :]) & 1  # (2^K, K)
    oi, oj = off[:, 0], off[:, 1]
    geo = np.stack([np.ones_like(oi), oi, oj, oi * oi, oj * oj, oi * oj], axis=1)  # (K, 6)
    return np.ascontiguousarray((bits.astype(np.float64) @ geo).T)


def window_moments(
    elevation: np.ndarray, offsets: np.ndarray, resolution: float, cells: np.ndarray | None = None
) -> WindowMoments:
    """Moments of every disk window centred on the selected cells (flat indices (M,) into (nx, ny)); NaN skipped.

    Shifted-array stacks (K, nx, ny) of the known mask and of the centre-relative elevation give every
    window sum as a reduction over K. The xy sums depend only on which window cells are known, so for
    disks of up to 16 cells they come from a table indexed by that K-bit pattern.
    """
    z = np.asarray(elevation, dtype=np.float64)
    known = np.isfinite(z)
    if cells is None:
        cells = np.flatnonzero(known)
    cells = np.asarray(cells, dtype=np.int64)
    n_off = len(offsets)
    z0 = np.where(known, z, 0.0)
    v = window_stack(known, offsets, fill=False).reshape(n_off, -1)  # (K, N) bool: the window cell is known
    dz = window_stack(z0, offsets, fill=0.0).reshape(n_off, -1)
    dz -= z0.reshape(1, -1)
    dz *= v  # (K, N) centre-relative elevation [m], exactly 0 where unknown
    oi = offsets[:, 0].astype(np.float64)  # (K,) offsets in cells
    oj = offsets[:, 1].astype(np.float64)
    every = len(cells) == z.size and np.array_equal(cells, np.arange(z.size))

    def at_cells(a: np.ndarray) -> np.ndarray:
        return a if every else a[cells]

    sz = at_cells(dz.sum(axis=0))
    siz = at_cells(np.einsum("k,km->m", oi, dz))
    sjz = at_cells(np.einsum("k,km->m", oj, dz))
    szz = at_cells(np.einsum("km,km->m", dz, dz))
    # xy sums in whole cells (exact) depend only on which window cells are known: look them up by pattern
    if n_off <= MAX_PATTERN_OFFSETS:
        shifts = np.arange(n_off, dtype=np.uint16)[:, None]
        code = at_cells((v.astype(np.uint16) << shifts).sum(axis=0, dtype=np.uint16))  # (M,) bit k: cell k known
        n, si, sj, sii, sjj, sij = _pattern_sums(tuple(map(tuple, offsets.tolist())))[:, code]
    else:
        geo = np.stack([np.ones_like(oi), oi, oj, oi * oi, oj * oj, oi * oj])
        n, si, sj, sii, sjj, sij = np.einsum("ak,km->am", geo, v[:, cells].astype(np.float64))
    inv_n = 1.0 / np.maximum(n, 1.0)  # every window holds its known centre, n >= 1
    cxx_n = n * sii - si * si  # n * scatter_xx in cells^2: exact integers
    cyy_n = n * sjj - sj * sj
    cxy_n = n * sij - si * sj
    res = float(resolution)
    scatter = np.empty((6, len(n)))
    res2_n = res * res * inv_n
    np.multiply(cxx_n, res2_n, out=scatter[0])
    np.multiply(cyy_n, res2_n, out=scatter[1])
    np.multiply(cxy_n, res2_n, out=scatter[3])
    sz_n = sz * inv_n  # mean centre-relative elevation [m]
    np.subtract(szz, sz * sz_n, out=scatter[2])
    np.multiply(siz - si * sz_n, res, out=scatter[4])
    np.multiply(sjz - sj * sz_n, res, out=scatter[5])
    collinear = (cxx_n * cyy_n - cxy_n * cxy_n) == 0  # exact integer test (also true for n <= 2)
    flat = szz == 0.0  # every known elevation equals the centre's
    return WindowMoments(count=n, scatter=scatter, collinear=collinear, flat=flat)


def sym3_smallest_eig(s: np.ndarray, refine: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (3, M) ascending and the unit eigenvector (3, M) of the smallest, of symmetric 3x3 matrices.

    `s` (6, M) holds xx, yy, zz, xy, xz, yz. Closed form (trigonometric eigenvalues, cross product of two
    rows of A - lambda_0 I), then (`refine`) the Rayleigh quotient makes lambda_0 accurate to rounding.
    Where lambda_0 is repeated the eigenvector is the unit vector of its eigenspace closest to +z.
    """
    s = np.asarray(s, dtype=np.float64)
    a, b, c, d, e, f = s
    q = (a + b + c) / 3.0
    aq, bq, cq = a - q, b - q, c - q
    p2 = aq * aq + bq * bq + cq * cq + 2.0 * (d * d + e * e + f * f)
    p = np.sqrt(p2 / 6.0)
    inv_p = np.divide(1.0, p, out=np.zeros_like(p), where=p > 0)
    # det((A - qI) / p) / 2 = det(A - qI) / (2 p^3) = cos(3 phi)
    det = aq * (bq * cq - f * f) - d * (d * cq - f * e) + e * (d * f - bq * e)
    r = np.clip(det * (0.5 * inv_p * inv_p * inv_p), -1.0, 1.0)
    cos_phi = np.cos(np.arccos(r) / 3.0)  # phi in [0, pi/3]
    sin_phi = np.sqrt(np.maximum(1.0 - cos_phi * cos_phi, 0.0))
    lam2 = q + 2.0 * p * cos_phi
    lam0 = q - p * (cos_phi + np.sqrt(3.0) * sin_phi)  # q + 2p cos(phi + 2 pi / 3)
    # eigenvector: cross product of rows 0 and 1 of A - lambda_0 I (rows 0, 2 or 1, 2 where those are parallel)
    a0, b0 = a - lam0, b - lam0
    x, y, z = d * f - e * b0, e * d - a0 * f, a0 * b0 - d * d
    nn = x * x + y * y + z * z
    row0 = a0 * a0 + d * d + e * e
    row1 = d * d + b0 * b0 + f * f
    weak = ~(nn > 1e-2 * row0 * row1)
    if np.any(weak):
        idx = np.flatnonzero(weak)
        wx, wy, wz, wn = _other_crosses(s[:, idx], lam0[idx], x[idx], y[idx], z[idx], nn[idx])
        x[idx], y[idx], z[idx], nn[idx] = wx, wy, wz, wn
    inv = 1.0 / np.sqrt(nn)
    x *= inv
    y *= inv
    z *= inv
    # Rayleigh quotient: accurate lambda_0 even where the trigonometric form loses digits
    if refine:
        lam0 = a * x * x + b * y * y + c * z * z + 2.0 * (d * x * y + e * x * z + f * y * z)
    lam1 = 3.0 * q - lam0 - lam2
    return np.stack([lam0, lam1, lam2]), np.stack([x, y, z])


def _other_crosses(s, lam0, x, y, z, nn):
    """Largest of the three row cross products of A - lambda_0 I; +z-closest eigenvector when all vanish."""
    a, b, c, d, e, f = s
    a0, b0, c0 = a - lam0, b - lam0, c - lam0
    cands = [
        (x, y, z, nn),
        (d * c0 - e * f, e * e - a0 * c0, a0 * f - d * e),
        (b0 * c0 - f * f, f * e - d * c0, d * f - b0 * e),
    ]
    best = [x, y, z, nn]
    for cx, cy, cz in (cand[:3] for cand in cands[1:]):
        cn = cx * cx + cy * cy + cz * cz
        use = cn > best[3]
        best = [np.where(use, new, old) for new, old in zip((cx, cy, cz, cn), best, strict=True)]
    x, y, z, nn = best
    scale = np.maximum(np.abs(s).max(axis=0), np.finfo(np.float64).tiny)
    bad = ~(nn > 1e-24 * scale**4)
    if np.any(bad):
        # repeated lambda_0: its eigenspace is orthogonal to the largest row (everything when A = lambda_0 I)
        rows = np.stack([np.stack([a0, d, e]), np.stack([d, b0, f]), np.stack([e, f, c0])])[:, :, bad]  # (3, 3, B)
        rn = np.einsum("kib,kib->kb", rows, rows)
        big = np.take_along_axis(rows, np.argmax(rn, axis=0)[None, None, :], axis=0)[0]  # (3, B)
        bign = np.sqrt(rn.max(axis=0))
        u = big / np.where(bign > 0, bign, 1.0)
        cand = np.array([0.0, 0.0, 1.0])[:, None] - u[2] * u  # +z with the largest row projected out
        cand_n = np.sqrt((cand * cand).sum(axis=0))
        use_cand = (bign > 1e-12 * scale[bad]) & (cand_n > 1e-6)
        vec = np.where(use_cand, cand, np.array([0.0, 0.0, 1.0])[:, None])
        x, y, z, nn = x.copy(), y.copy(), z.copy(), nn.copy()
        x[bad], y[bad], z[bad] = vec
        nn[bad] = (vec * vec).sum(axis=0)
    return x, y, z, nn
