"""Ray permeability of BEV cells: the share of LiDAR rays that pass through a cell's occupied height band.

An option beyond the paper (`model.permeability`). Point statistics alone hardly tell a rock from a low bush
of the same height; the rays tell: a solid rock stops every ray that enters its height band, foliage lets
most of them through to the ground or to what stands behind. Per cell with an occupied band (its highest
point more than `floor` above its lowest one), a ray from the sensor at the origin of the levelled frame
*passes* when its azimuth lies within the cell's angular extent, its return lies beyond the cell, and its
height where it crosses the cell lies in the band (lowest point + floor, highest point); a point of the cell
above the floor is a ray that *ends* in it. permeability = passes / (passes + ends), 0 where the cell has no
band (flat ground: nothing to pass through). Every finite point of the scan is a ray, whatever the grid.

Vectorized: the rays sorted by azimuth once, each banded cell takes the contiguous run of rays in its angular
extent (`np.searchsorted`), and the (cell, ray) pairs are tested as flat arrays, in chunks.
"""

from __future__ import annotations

import numpy as np

PERMEABILITY_FLOOR = 0.05  # [m] a cell's band starts this far above its lowest point
_PAIRS_PER_CHUNK = 1 << 20  # (cell, ray) pairs tested at once (~30 MB of temporaries)


def ray_permeability(rays: np.ndarray, cells: np.ndarray, low: np.ndarray, top: np.ndarray, ends: np.ndarray,
                     grid, floor: float = PERMEABILITY_FLOOR) -> np.ndarray:
    """Permeability (P,) float32 in [0, 1] of pillars, from the rays of a levelled scan (sensor at the origin).

    rays (N, >=3) [m] the scan's points (non-finite ones skipped); cells (P,) linear cell indices ix * ny + iy
    of the pillars on `grid`; low, top (P,) [m] their lowest and highest point; ends (P,) their points higher
    than low + floor.
    """
    perm = np.zeros(len(cells), np.float32)
    low, top = np.asarray(low, np.float32), np.asarray(top, np.float32)
    band = np.flatnonzero(top > low + np.float32(floor))  # (Q,) pillars with an occupied band
    rays = np.asarray(rays)
    x, y, z = (rays[:, i].astype(np.float64) for i in range(3))  # (N,) each, contiguous [m]
    rho = np.hypot(x, y)  # (N,) horizontal range of each return [m]
    good = np.isfinite(z) & np.isfinite(rho) & (rho > 0)  # finite points off the sensor's axis
    if len(band) == 0 or not good.any():
        return perm
    z, rho = z[good], rho[good]
    res = grid.resolution
    ix, iy = np.divmod(cells[band].astype(np.int64), grid.ny)
    cx, cy = grid.cell_centers()
    xc, yc = cx[ix].astype(np.float64), cy[iy].astype(np.float64)  # (Q,) cell centres [m]
    rho_c = np.hypot(xc, yc)
    away = rho_c > res  # the sensor's own cell and its neighbours see every ray: left at 0
    band, xc, yc, rho_c = band[away], xc[away], yc[away], rho_c[away]
    if len(band) == 0:
        return perm

    # A ray passes when it ends beyond the cell and its height at the cell's range, slope * rho_c, is in the band.
    h = 0.5 * res
    beyond = (rho_c + h).astype(np.float32)  # (Q,) [m]
    s_lo = ((low[band] + np.float32(floor)) / rho_c).astype(np.float32)  # (Q,) the band as slopes
    s_hi = (top[band] / rho_c).astype(np.float32)
    rho32 = rho.astype(np.float32)
    slope32 = (z / rho).astype(np.float32)  # (N,) height per metre of range of each ray
    # Rays that pass no cell whatever their azimuth (short ones, ground returns below every band) are dropped.
    useful = np.flatnonzero((rho32 > beyond.min()) & (slope32 > s_lo.min()) & (slope32 < s_hi.max()))
    if len(useful) == 0:
        return perm
    rows = np.flatnonzero(good)[useful]  # (U,) rows of the useful rays in `rays`
    az = np.arctan2(y[rows], x[rows])  # (U,) azimuth of each ray [rad]
    by_az = np.argsort(az)  # ties in any order: each pair is tested on its own
    order, az_sorted = useful[by_az], az[by_az]  # rays by azimuth
    az_ext = np.concatenate([az_sorted - 2 * np.pi, az_sorted, az_sorted + 2 * np.pi])  # (3U,) wraps around
    rho_ext = np.tile(rho32[order], 3)  # (3U,) range of each entry's ray [m]
    slope_ext = np.tile(slope32[order], 3)
    # Angular extent of each cell: its corners' azimuths about the centre's (a cell off the sensor spans < pi).
    a_c = np.arctan2(yc, xc)  # (Q,)
    corners = np.stack([np.arctan2(yc + dy, xc + dx) for dx in (-h, h) for dy in (-h, h)], axis=1)  # (Q, 4)
    rel = np.angle(np.exp(1j * (corners - a_c[:, None])))  # (Q, 4) wrapped to (-pi, pi]
    start = np.searchsorted(az_ext, a_c + rel.min(axis=1), side="left")  # (Q,) first ray of the run
    count = np.searchsorted(az_ext, a_c + rel.max(axis=1), side="right") - start  # (Q,) rays in the run

    passes = np.zeros(len(band), np.int64)
    bounds = np.cumsum(count)
    first = 0
    while first < len(band):  # chunks of whole cells, ~_PAIRS_PER_CHUNK pairs each
        last = max(first + 1, int(np.searchsorted(bounds, bounds[first] - count[first] + _PAIRS_PER_CHUNK)))
        n = count[first:last]
        ends_at = np.cumsum(n)  # (C,) end of each cell's pairs
        j = np.repeat(start[first:last] - (ends_at - n), n) + np.arange(int(ends_at[-1]))  # (S,) run entry
        slope = slope_ext[j]
        through = rho_ext[j] > np.repeat(beyond[first:last], n)  # (S,) the pair's cell thresholds, repeated
        through &= slope > np.repeat(s_lo[first:last], n)
        through &= slope < np.repeat(s_hi[first:last], n)
        total = np.concatenate([[0], np.cumsum(through)])  # (S + 1,) passes before each pair
        passes[first:last] = total[ends_at] - total[ends_at - n]
        first = last
    perm[band] = passes / np.maximum(passes + ends[band], 1)
    return perm
