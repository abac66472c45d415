"""Vectorized disk windows over [ix, iy] grids: offsets, shifted windows, PCA moments, batched 3x3 eigen.

Every window operation is a short Python loop over the K offsets of the disk (never over cells);
each step of it is one array operation on the whole grid. Shifts are contiguous slices of a flat
padded copy of the grid (`FlatPadding`), and the work arrays of one computation come from a
per-thread pool (`scratch`) that is reused from call to call: on a 160 x 160 grid fresh temporaries
cost more in page faults than the arithmetic done in them (DEM-Trav's pool holds about 15 MiB there;
at most SCRATCH_KEEP_BYTES is kept between calls).
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

# Relative slack of the inclusive disk test: a cell centre exactly on the circle counts as inside,
# as grid_map's CircleIterator intends (`squareNorm <= radius^2`), independent of float rounding.
DISK_TOLERANCE = 1e-9
SCRATCH_KEEP_BYTES = 64 << 20  # a thread's pool keeps at most this much between calls
MAX_CACHED_POSITIONS = 1 << 20  # grids up to this many cells keep their layout position table


def disk_offsets(radius: float, resolution: float) -> np.ndarray:
    """Cell offsets (K, 2) int64 [di, dj] whose centres lie within `radius` [m] of a cell centre (inclusive).

    Replicates grid_map's CircleIterator: a cell belongs to the circle when the squared distance of its
    centre to the query centre is <= radius^2. The centre cell (0, 0) is always included.
    """
    return _disk_offsets(float(radius), float(resolution)).copy()


@functools.lru_cache(maxsize=64)
def _disk_offsets(radius: float, resolution: float) -> np.ndarray:
    """`disk_offsets`, cached (read-only)."""
    if resolution <= 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    r_cells = max(float(radius), 0.0) / resolution
    reach = int(np.floor(r_cells * (1 + DISK_TOLERANCE)))
    off = np.arange(-reach, reach + 1)
    di, dj = np.meshgrid(off, off, indexing="ij")
    inside = (di * di + dj * dj) <= r_cells * r_cells * (1 + DISK_TOLERANCE)
    out = np.stack([di[inside], dj[inside]], axis=1).astype(np.int64)
    out.flags.writeable = False
    return out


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


class Scratch:
    """Work buffers handed out in request order during one computation; a kept pool reuses them.

    Calling it returns an uninitialised array of the given shape and dtype. A kept pool hands the i-th
    request of a computation the bytes of its i-th request last time (grown when too small), so a
    computation that asks for the same buffers in the same order touches no fresh memory. Its arrays
    are valid only until the computation ends: nothing that leaves a public function may be one.
    """

    def __init__(self, keep: bool = True) -> None:
        self.keep = keep
        self.busy = False
        self._raw: list[np.ndarray] = []  # uint8 buffers
        self._last: list[tuple] = []  # (shape, dtype, view) of the latest request of each buffer
        self._next = 0

    def __call__(self, shape, dtype=np.float64) -> np.ndarray:
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        if not self.keep:
            return np.empty(shape, dtype)
        i = self._next
        self._next += 1
        if i < len(self._last):
            last_shape, last_dtype, view = self._last[i]
            if last_shape == shape and last_dtype is dtype:  # the common case: as last time
                return view
        else:
            self._raw.append(np.empty(0, np.uint8))
            self._last.append(((), None, None))
        dt = np.dtype(dtype)
        nbytes = math.prod(shape) * dt.itemsize
        raw = self._raw[i]
        if raw.size < nbytes:
            raw = self._raw[i] = np.empty(nbytes + (nbytes >> 3), np.uint8)  # slack for a larger M
        view = raw[:nbytes].view(dt).reshape(shape)
        self._last[i] = (shape, dtype, view)
        return view

    def close(self) -> None:
        """End the computation: later requests start again at the first buffer; an oversized pool is dropped."""
        self.busy = False
        self._next = 0
        if sum(raw.size for raw in self._raw) > SCRATCH_KEEP_BYTES:
            self._raw.clear()
            self._last.clear()


_LOCAL = threading.local()


@contextlib.contextmanager
def scratch() -> Iterator[Scratch]:
    """This thread's reusable work-buffer pool for one computation (a plainly allocating one when nested)."""
    pool = getattr(_LOCAL, "pool", None)
    if pool is None:
        pool = _LOCAL.pool = Scratch()
    if pool.busy:
        yield Scratch(keep=False)
        return
    pool.busy = True
    try:
        yield pool
    finally:
        pool.close()


class FlatPadding:
    """Row-padded flat layout of an (nx, ny) grid in which every window shift is one contiguous slice.

    A grid padded by `reach` cells on every side is stored row-major (rows of `width` = ny + 2 reach
    cells) with `reach` spare entries before and after, so for every offset |di|, |dj| <= reach the
    shifted grid is the 1-D slice `flat[start + di * width + dj :][:length]`. Results live on the
    (nx, width) rows of the grid; the 2 reach padding columns of each row hold garbage.
    """

    def __init__(self, shape: tuple[int, int], reach: int) -> None:
        self.nx, self.ny = (int(n) for n in shape)
        self.reach = int(reach)
        self.width = self.ny + 2 * self.reach
        self.start = self.reach + self.reach * self.width
        self.length = self.nx * self.width
        self.size = (self.nx + 2 * self.reach) * self.width + 2 * self.reach

    @classmethod
    def of(cls, shape: tuple[int, int], offsets: np.ndarray) -> FlatPadding:
        """The layout for the given window offsets (K, 2)."""
        return cls(shape, int(np.abs(offsets).max()) if len(offsets) else 0)

    def pad(self, values: np.ndarray, fill, dtype=None, buf: Scratch | None = None) -> np.ndarray:
        """Flat padded copy (size,) of values (nx, ny) cast to dtype, `fill` outside the grid."""
        dtype = np.dtype(dtype or values.dtype)
        out = (buf or Scratch(keep=False))((self.size,), dtype)
        out.fill(fill)
        np.copyto(self.grid(self.shifted(out, 0, 0)), values, casting="unsafe")
        return out

    def shifted(self, flat: np.ndarray, di: int, dj: int) -> np.ndarray:
        """View (length,) of a padded array at offset (di, dj): element t is the neighbour of cell t."""
        lo = self.start + int(di) * self.width + int(dj)
        return flat[lo : lo + self.length]

    def grid(self, values: np.ndarray) -> np.ndarray:
        """View (nx, ny) of a result (length,) on the layout."""
        return values.reshape(self.nx, self.width)[:, self.reach : self.reach + self.ny]

    def index(self, cells: np.ndarray) -> np.ndarray:
        """Positions on the layout (M,) intp of flat cell indices (M,) into (nx, ny)."""
        if self.nx * self.ny <= MAX_CACHED_POSITIONS:
            return np.take(_layout_positions(self.nx, self.ny, self.reach), cells)
        i, j = np.divmod(np.asarray(cells, dtype=np.intp), self.ny)
        return i * self.width + j + self.reach


@functools.lru_cache(maxsize=8)
def _layout_positions(nx: int, ny: int, reach: int) -> np.ndarray:
    """Position on the `FlatPadding` layout (nx * ny,) intp of every flat cell index (read-only)."""
    width = ny + 2 * reach
    out = (np.arange(nx, dtype=np.intp)[:, None] * width + np.arange(reach, reach + ny, dtype=np.intp)).ravel()
    out.flags.writeable = False
    return out


def window_reduce_padded(
    lay: FlatPadding, flat: np.ndarray, offsets: np.ndarray, ufunc: np.ufunc, buf: Scratch | None = None
) -> np.ndarray:
    """ufunc.reduce over the window of every cell of an array padded on the layout (`FlatPadding.pad`): (length,).

    The padding's fill stands for the cells outside the grid (e.g. NaN with np.fmax / np.fmin, which skip NaN).
    """
    out = (buf or Scratch(keep=False))((lay.length,), flat.dtype)
    np.copyto(out, lay.shifted(flat, *offsets[0]))
    for di, dj in offsets[1:].tolist():
        ufunc(out, lay.shifted(flat, di, dj), out=out)
    return out


@dataclass
class WindowMoments:
    """PCA moments of the valid cells (x, y, elevation) in a disk window around each selected cell.

    Sums are taken relative to the window's centre cell (x, y [m] of cell centres, z = elevation minus the
    centre's elevation; the xy sums in whole cells, exact), so constant-elevation windows give exact zeros.
    """

    count: np.ndarray  # (M,) float64 number of valid cells in the window
    scatter: np.ndarray  # (6, M) float64 un-normalised scatter sum (p - mean)(p - mean)^T: xx, yy, zz, xy, xz, yz
    collinear: np.ndarray | None  # (M,) bool: the window's cell centres are collinear in xy (incl. < 3 cells)
    flat: np.ndarray | None  # (M,) bool: every valid elevation in the window is exactly equal


MAX_PATTERN_OFFSETS = 16  # disks up to this many cells use a table of their 2^K known-cell patterns


@functools.lru_cache(maxsize=16)
def _pattern_table(offsets: tuple[tuple[int, int], ...], resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Per known-cell pattern (bit k: offset k known): float64 rows (7, 2^K) and collinear (2^K,) bool.

    Rows: n, 1 / max(n, 1), si, sj (sums of the offsets in cells) and the scatter xx, yy, xy [m^2],
    computed exactly as `_xy_moments` computes them per cell.
    """
    off = np.asarray(offsets, dtype=np.float64)  # (K, 2)
    bits = (np.arange(2 ** len(off))[:, None] >> np.arange(len(off))[None, :]) & 1  # (2^K, K)
    oi, oj = off[:, 0], off[:, 1]
    geo = np.stack([np.ones_like(oi), oi, oj, oi * oi, oj * oj, oi * oj], axis=1)  # (K, 6)
    n, si, sj, sii, sjj, sij = (bits.astype(np.float64) @ geo).T  # exact small integers
    inv_n, sxx, syy, sxy, collinear = _xy_moments(n, si, sj, sii, sjj, sij, resolution)
    rows = np.ascontiguousarray(np.stack([n, inv_n, si, sj, sxx, syy, sxy]))
    rows.flags.writeable = False
    collinear.flags.writeable = False
    return rows, collinear


def _xy_moments(n, si, sj, sii, sjj, sij, resolution: float):
    """1 / max(n, 1), scatter xx, yy, xy [m^2] and the collinear test from the window's xy sums in cells."""
    inv_n = 1.0 / np.maximum(n, 1.0)  # every window holds its known centre, n >= 1
    cxx_n = n * sii - si * si  # n * scatter_xx in cells^2: exact integers
    cyy_n = n * sjj - sj * sj
    cxy_n = n * sij - si * sj
    res = float(resolution)
    res2_n = res * res * inv_n
    collinear = (cxx_n * cyy_n - cxy_n * cxy_n) == 0  # exact integer test (also true for n <= 2)
    return inv_n, cxx_n * res2_n, cyy_n * res2_n, cxy_n * res2_n, collinear


def _add_scaled(acc: np.ndarray, d: np.ndarray, w: int, tmp: np.ndarray) -> None:
    """acc += w * d for an integer weight w (no product for w in {-1, 0, 1})."""
    if w == 1:
        acc += d
    elif w == -1:
        acc -= d
    elif w:
        np.multiply(d, float(w), out=tmp)
        acc += tmp


def window_moments(
    elevation: np.ndarray, offsets: np.ndarray, resolution: float, cells: np.ndarray | None = None
) -> WindowMoments:
    """Moments of every disk window centred on the selected cells (flat indices (M,) into (nx, ny)); NaN skipped.

    One pass over the K offsets accumulates, in float64 on a flat padded layout (`FlatPadding`), the
    centre-relative elevation sums (z_k - z_c, exactly 0 where cell k is unknown) of all cells at once.
    The xy sums depend only on which window cells are known, so for disks of up to 16 cells they come
    from a table indexed by that K-bit pattern.
    """
    z = np.asarray(elevation, dtype=np.float64)
    cells = np.flatnonzero(np.isfinite(z)) if cells is None else np.asarray(cells, dtype=np.int64)
    with scratch() as buf:
        mom = window_moments_into(z, offsets, resolution, cells, buf)
        return WindowMoments(*(np.array(a) for a in (mom.count, mom.scatter, mom.collinear, mom.flat)))


def window_moments_into(
    z: np.ndarray,
    offsets: np.ndarray,
    resolution: float,
    cells: np.ndarray | None,
    buf: Scratch,
    exact_tests: bool = True,
) -> WindowMoments:
    """`window_moments` of float64 elevations z (nx, ny), arrays from `buf`; cells None: every cell in order.

    Without `exact_tests` the collinear and flat fields are None.
    """
    offsets = np.asarray(offsets, dtype=np.int64).reshape(-1, 2)
    lay = FlatPadding.of(z.shape, offsets)
    kp = lay.pad(np.isfinite(z), 0.0, dtype=np.float64, buf=buf)  # 1.0 where known
    zp = lay.pad(z, 0.0, buf=buf)
    big = np.finfo(np.float64).max
    np.fmax(zp, -big, out=zp)  # NaN -> -big (branch-free, unlike a masked assignment)
    np.fmin(zp, big, out=zp)
    zp *= kp  # unknown and outside: 0
    zc = lay.shifted(zp, 0, 0)
    length = lay.length
    sums = buf((4, length))  # sz, siz, sjz, szz: sums of d, di d, dj d, d^2 over the window
    sums.fill(0.0)
    sz, siz, sjz, szz = sums
    d, tmp = buf((length,)), buf((length,))
    table = len(offsets) <= MAX_PATTERN_OFFSETS
    if table:
        kb = buf((lay.size,), np.uint16)
        np.copyto(kb, kp, casting="unsafe")
        code, bit = buf((length,), np.uint16), buf((length,), np.uint16)
        code.fill(0)
    else:
        geo = buf((6, length))  # n, si, sj, sii, sjj, sij in cells
        geo.fill(0.0)
    for k, (di, dj) in enumerate(offsets.tolist()):
        if table:
            np.left_shift(lay.shifted(kb, di, dj), k, out=bit)
            code |= bit  # bit k: window cell k is known
        else:
            kk = lay.shifted(kp, di, dj)
            for row, w in zip(geo, (1, di, dj, di * di, dj * dj, di * dj), strict=True):
                _add_scaled(row, kk, w, tmp)
        if di == 0 and dj == 0:
            continue  # the centre adds exact zeros
        np.subtract(lay.shifted(zp, di, dj), zc, out=d)
        d *= lay.shifted(kp, di, dj)  # centre-relative elevation [m], exactly 0 where unknown
        sz += d
        _add_scaled(siz, d, di, tmp)
        _add_scaled(sjz, d, dj, tmp)
        np.multiply(d, d, out=tmp)
        szz += tmp
    m = z.size if cells is None else len(cells)
    pos = None if cells is None else lay.index(cells)

    def at_cells(a: np.ndarray, dtype=np.float64, out: np.ndarray | None = None) -> np.ndarray:
        out = buf((m,), dtype) if out is None else out
        if pos is None:
            np.copyto(out.reshape(z.shape), lay.grid(a), casting="unsafe")
        elif a.dtype == out.dtype:
            np.take(a, pos, out=out)
        else:
            np.copyto(out, np.take(a, pos, out=buf((m,), a.dtype)), casting="unsafe")
        return out

    scatter = buf((6, m))
    szz = at_cells(szz)
    sz, siz, sjz = (at_cells(a, out=scatter[k]) for a, k in ((sz, 2), (siz, 4), (sjz, 5)))  # overwritten below
    if table:
        rows, collinear_of = _pattern_table(tuple(map(tuple, offsets.tolist())), float(resolution))
        code = at_cells(code, np.intp)  # take() is several times faster with intp indices
        n, inv_n, si, sj = (np.take(row, code, out=buf((m,))) for row in rows[:4])
        for k, row in zip((0, 1, 3), rows[4:], strict=True):
            np.take(row, code, out=scatter[k])
        collinear = np.take(collinear_of, code, out=buf((m,), bool)) if exact_tests else None
    else:
        n, si, sj, sii, sjj, sij = (at_cells(row) for row in geo)
        inv_n, scatter[0], scatter[1], scatter[3], collinear = _xy_moments(n, si, sj, sii, sjj, sij, resolution)
    res = float(resolution)
    sz_n = np.multiply(sz, inv_n, out=buf((m,)))  # mean centre-relative elevation [m]
    t = np.multiply(sz, sz_n, out=inv_n)  # inv_n is not needed any more
    np.subtract(szz, t, out=scatter[2])  # sz (in scatter[2]) is not needed any more
    np.multiply(si, sz_n, out=t)
    np.subtract(siz, t, out=scatter[4])
    scatter[4] *= res
    np.multiply(sj, sz_n, out=t)
    np.subtract(sjz, t, out=scatter[5])
    scatter[5] *= res
    flat = np.equal(szz, 0.0, out=buf((m,), bool)) if exact_tests else None  # all known elevations equal
    return WindowMoments(count=n, scatter=scatter, collinear=collinear, flat=flat)


SQRT3 = float(np.sqrt(3.0))


def sym3_smallest_eig(s: np.ndarray, refine: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (3, M) ascending and the unit eigenvector (3, M) of the smallest, of symmetric 3x3 matrices.

    `s` (6, M) holds xx, yy, zz, xy, xz, yz. Closed form (trigonometric eigenvalues, cross product of two
    rows of A - lambda_0 I), then (`refine`) the Rayleigh quotient makes lambda_0 accurate to rounding.
    Where lambda_0 is repeated the eigenvector is the unit vector of its eigenspace closest to +z.
    """
    s = np.asarray(s, dtype=np.float64)
    lam, vec = np.empty((3, *s.shape[1:])), np.empty((3, *s.shape[1:]))
    with scratch() as buf:
        sym3_smallest_eig_into(s, refine, lam, vec, buf)
    return lam, vec


def sym3_smallest_eig_into(
    s: np.ndarray, refine: bool, lam: np.ndarray, vec: np.ndarray, buf: Scratch, skip: np.ndarray | None = None
) -> None:
    """`sym3_smallest_eig` of s (6, M) written into lam (3, M) and vec (3, M), temporaries from `buf`.

    `skip` (M,) bool marks matrices whose eigenvector the caller discards: where the cross product of
    rows 0 and 1 is too weak, they get (0, 0, 1) instead of the search for a better one (lam0 refined
    from that); every other result is as without `skip`.
    """
    a, b, c, d, e, f = s
    lam0, lam1, lam2 = lam
    x, y, z = vec
    q, aq, bq, cq, dd, ee, ff, p, inv_p, cos_phi, nn, t1, t2 = (buf(a.shape) for _ in range(13))
    # every step below is one ufunc in the order of the plain expressions in the comments (same rounding)
    np.add(a, b, out=q)
    q += c
    q /= 3.0  # q = (a + b + c) / 3
    np.subtract(a, q, out=aq)
    np.subtract(b, q, out=bq)
    np.subtract(c, q, out=cq)
    np.multiply(d, d, out=dd)
    np.multiply(e, e, out=ee)
    np.multiply(f, f, out=ff)
    np.multiply(aq, aq, out=p)
    np.multiply(bq, bq, out=t1)
    p += t1
    np.multiply(cq, cq, out=t1)
    p += t1
    np.add(dd, ee, out=t1)
    t1 += ff
    t1 *= 2.0
    p += t1  # p2 = aq aq + bq bq + cq cq + 2 (d d + e e + f f)
    p /= 6.0
    np.sqrt(p, out=p)  # p = sqrt(p2 / 6)
    with np.errstate(divide="ignore"):
        np.divide(1.0, p, out=inv_p)
    inv_p.reshape(-1)[np.flatnonzero(np.equal(p, 0.0, out=buf(a.shape, bool)))] = 0.0  # A = qI: r = 0
    # det((A - qI) / p) / 2 = det(A - qI) / (2 p^3) = cos(3 phi)
    det = cos_phi
    np.multiply(bq, cq, out=t1)
    t1 -= ff
    np.multiply(aq, t1, out=det)  # aq (bq cq - f f)
    np.multiply(d, cq, out=t1)
    np.multiply(f, e, out=t2)
    t1 -= t2
    t1 *= d
    det -= t1  # - d (d cq - f e)
    np.multiply(d, f, out=t1)
    np.multiply(bq, e, out=t2)
    t1 -= t2
    t1 *= e
    det += t1  # + e (d f - bq e)
    np.multiply(inv_p, 0.5, out=t1)
    t1 *= inv_p
    t1 *= inv_p
    det *= t1
    np.maximum(det, -1.0, out=det)
    np.minimum(det, 1.0, out=det)  # r = clip(det / (2 p^3), -1, 1)
    np.arccos(det, out=det)
    det /= 3.0
    np.cos(det, out=cos_phi)  # phi in [0, pi/3]
    sin_phi = t1
    np.multiply(cos_phi, cos_phi, out=sin_phi)
    np.subtract(1.0, sin_phi, out=sin_phi)
    np.maximum(sin_phi, 0.0, out=sin_phi)
    np.sqrt(sin_phi, out=sin_phi)
    np.multiply(p, 2.0, out=lam2)
    lam2 *= cos_phi
    lam2 += q  # q + 2 p cos(phi)
    sin_phi *= SQRT3
    sin_phi += cos_phi
    sin_phi *= p
    np.subtract(q, sin_phi, out=lam0)  # q - p (cos(phi) + sqrt(3) sin(phi)) = q + 2p cos(phi + 2 pi / 3)
    # eigenvector: cross product of rows 0 and 1 of A - lambda_0 I (rows 0, 2 or 1, 2 where those are parallel)
    a0, b0 = aq, bq
    np.subtract(a, lam0, out=a0)
    np.subtract(b, lam0, out=b0)
    np.multiply(d, f, out=x)
    np.multiply(e, b0, out=t2)
    x -= t2  # d f - e b0
    np.multiply(e, d, out=y)
    np.multiply(a0, f, out=t2)
    y -= t2  # e d - a0 f
    np.multiply(a0, b0, out=z)
    z -= dd  # a0 b0 - d d
    np.multiply(x, x, out=nn)
    np.multiply(y, y, out=t2)
    nn += t2
    np.multiply(z, z, out=t2)
    nn += t2
    row0, row1 = cq, t1
    np.multiply(a0, a0, out=row0)
    row0 += dd
    row0 += ee  # a0 a0 + d d + e e
    np.multiply(b0, b0, out=t2)
    np.add(dd, t2, out=row1)
    row1 += ff  # d d + b0 b0 + f f
    row0 *= 1e-2
    row0 *= row1
    weak = np.greater(nn, row0, out=buf(a.shape, bool))
    np.logical_not(weak, out=weak)  # ~(nn > 1e-2 row0 row1), NaN included
    if skip is not None and weak.any():
        drop = np.flatnonzero(weak & skip)
        x[drop], y[drop], z[drop], nn[drop] = 0.0, 0.0, 1.0, 1.0
        weak &= ~skip
    if weak.any():
        idx = np.flatnonzero(weak)
        wx, wy, wz, wn = _other_crosses(s[:, idx], lam0[idx], x[idx], y[idx], z[idx], nn[idx])
        x[idx], y[idx], z[idx], nn[idx] = wx, wy, wz, wn
    np.sqrt(nn, out=nn)
    np.divide(1.0, nn, out=nn)
    x *= nn
    y *= nn
    z *= nn
    # Rayleigh quotient: accurate lambda_0 even where the trigonometric form loses digits
    if refine:
        u = row0
        np.multiply(a, x, out=t1)
        t1 *= x
        np.multiply(b, y, out=t2)
        t2 *= y
        t1 += t2
        np.multiply(c, z, out=t2)
        t2 *= z
        t1 += t2  # a x x + b y y + c z z
        np.multiply(d, x, out=u)
        u *= y
        np.multiply(e, x, out=t2)
        t2 *= z
        u += t2
        np.multiply(f, y, out=t2)
        t2 *= z
        u += t2
        u *= 2.0  # 2 (d x y + e x z + f y z)
        np.add(t1, u, out=lam0)
    np.multiply(q, 3.0, out=lam1)
    lam1 -= lam0
    lam1 -= lam2  # 3 q - lam0 - lam2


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
