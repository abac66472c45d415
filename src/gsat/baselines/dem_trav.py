"""DEM-Trav: port of ETH's rule-based traversability filter chain (leggedrobotics/traversability_estimation).

On an elevation grid (nx, ny) [m] (NaN = unknown), with every window a disk of cells whose centres lie
within a radius [m] of the cell's centre (grid_map's CircleIterator, inclusive) and NaN cells skipped:

1. surface normals: PCA of the cell centres' (x, y, elevation) in the window (population covariance),
   eigenvector of the smallest eigenvalue, oriented +z. Degenerate windows fall back to (0, 0, 1):
   - modern rule (grid_map's NormalVectorsFilter today): fewer than 3 cells, or the middle eigenvalue
     <= 1e-8 m^2 (cells on a line);
   - legacy rule (`legacy_normals=True`, the grid_map of the published golden layers): the covariance
     has rank < 3, so also any exactly planar window (flat or tilted).
2. slope s = acos(n_z); t_slope = 1 - s / crit if s < crit else 0.
3. step, two passes: h = max - min elevation in the first window (valid cells only); then over the
   second window (every cell, also unknown ones next to known ones, as ETH does): h_max = max h,
   n = number of h > crit, step = min(h_max, n / critical_cells * h_max); t_step as for the slope.
4. roughness rho = sqrt(sum((n . p_i - n . mu)^2) / (N - 1)) over its window (N = 1 gives NaN -> 0).
5. traversability = (t_slope + t_step + t_rough) / 3 (NaN where any is NaN).

Layers are float32 (nx, ny) indexed [ix, iy], as grid_map stores float layers. Every window is a loop
over the K offsets of a disk (never over cells) of contiguous shifted slices of a flat padded grid
(`windows.FlatPadding`); the PCA sums are float64 and relative to the window's centre elevation, so
flat windows give exact zeros; the window moments are computed once for normals and roughness (same
radius), and every covariance is decomposed at once by a closed-form batched 3x3 eigensolver. Work
arrays come from a reused per-thread pool (`windows.scratch`): no returned array is one of them.

Parameters: `DemTravParams()` is ETH's published chain (the golden fixture's, 0.03 m cells);
`PLATFORM_PRESETS` holds the GSAT paper's thresholds (step, roughness, slope) for the legged, wheeled
and husky platforms with radii for the 0.15 m BEV grid: ETH's window shapes scaled by 0.15 / 0.03 = 5
(normals and roughness 0.25 m -> 3 x 3 cells, step windows 0.2 m -> the centre and its 4 neighbours).
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gsat.baselines.elevation import elevation_grid
from gsat.baselines.windows import (
    FlatPadding,
    Scratch,
    WindowMoments,
    disk_offsets,
    scratch,
    sym3_smallest_eig_into,
    window_moments_into,
    window_reduce_padded,
)
from gsat.bev import Grid

log = logging.getLogger(__name__)

SLOPE, STEP, ROUGHNESS, TRAVERSABILITY = (
    "traversability_slope",
    "traversability_step",
    "traversability_roughness",
    "traversability",
)
LAYERS = (SLOPE, STEP, ROUGHNESS, TRAVERSABILITY)
MODERN_MIN_EIGENVALUE = 1e-8  # [m^2] grid_map NormalVectorsFilter: middle eigenvalue below -> normal (0, 0, 1)
LEGACY_RANK_TOLERANCE = 3 * np.finfo(np.float64).eps  # Eigen FullPivHouseholderQR: eps * size, relative


@dataclass
class DemTravParams:
    """Filter-chain parameters (defaults: ETH's published chain, 0.03 m cells); radii in metres."""

    normal_radius: float = 0.05  # [m] surface normals estimation radius
    slope_critical: float = 1.0  # [rad]
    step_critical: float = 0.12  # [m]
    step_first_radius: float = 0.04  # [m] window of max - min
    step_second_radius: float = 0.04  # [m] window counting critical cells
    step_critical_cells: int = 4
    roughness_critical: float = 0.05  # [m]
    roughness_radius: float = 0.05  # [m]
    legacy_normals: bool = False  # rank < 3 -> (0, 0, 1), as the grid_map that made the golden layers

    def __post_init__(self) -> None:
        for name in ("normal_radius", "step_first_radius", "step_second_radius", "roughness_radius"):
            if getattr(self, name) < 0:
                raise ValueError(f"dem_trav.{name}: must be >= 0 [m], got {getattr(self, name)}")
        for name in ("slope_critical", "step_critical", "roughness_critical"):
            if getattr(self, name) <= 0:
                raise ValueError(f"dem_trav.{name}: must be positive, got {getattr(self, name)}")
        if self.slope_critical > np.pi / 2:
            raise ValueError(f"dem_trav.slope_critical: must lie in (0, pi/2] rad, got {self.slope_critical}")
        if self.step_critical_cells < 1:
            raise ValueError(f"dem_trav.step_critical_cells: must be >= 1, got {self.step_critical_cells}")


# ETH's published chain, bit-compatible with the golden layers (legacy normals).
ETH_PARAMS = DemTravParams(legacy_normals=True)

_GRID_015 = dict(normal_radius=0.25, step_first_radius=0.2, step_second_radius=0.2, roughness_radius=0.25)
PLATFORM_PRESETS: dict[str, DemTravParams] = {
    "legged": DemTravParams(step_critical=1.4, roughness_critical=0.2, slope_critical=1.0, **_GRID_015),
    "wheeled": DemTravParams(step_critical=0.6, roughness_critical=0.05, slope_critical=1.0, **_GRID_015),
    "husky": DemTravParams(step_critical=0.3, roughness_critical=0.1, slope_critical=1.0, **_GRID_015),
}


def dem_trav_preset(name: str) -> DemTravParams:
    """A copy of a preset: 'eth' (golden chain) or a platform ('legged', 'wheeled', 'husky')."""
    if name == "eth":
        return dataclasses.replace(ETH_PARAMS)
    if name not in PLATFORM_PRESETS:
        raise ValueError(f"unknown DEM-Trav preset '{name}' (known: eth, {', '.join(PLATFORM_PRESETS)})")
    return dataclasses.replace(PLATFORM_PRESETS[name])


def params_with_overrides(params: DemTravParams, overrides: list[str] | None) -> DemTravParams:
    """A copy of params with `key=value` (or `dem_trav.key=value`) strings applied (values as YAML scalars)."""
    import yaml

    from gsat.config import ConfigError, merge_section

    out = dataclasses.replace(params)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value (e.g. step_critical=0.3)")
        key, raw = item.split("=", 1)
        key = key.strip().removeprefix("dem_trav.")
        merge_section(out, {key: yaml.safe_load(raw) if raw.strip() else ""}, "--set dem_trav")
    try:
        return dataclasses.replace(out)  # re-runs the validation
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


# ----------------------------------------------------------------------------- filters


def surface_normals(elevation: np.ndarray, resolution: float, radius: float, legacy: bool = False) -> np.ndarray:
    """Unit surface normals (nx, ny, 3) float32 oriented +z by PCA over disk windows; NaN where elevation is."""
    z = np.asarray(elevation, dtype=np.float64)
    cells = np.flatnonzero(np.isfinite(z))
    out = np.full((z.size, 3), np.nan, dtype=np.float32)
    if len(cells):
        with scratch() as buf:
            mom = window_moments_into(z, disk_offsets(radius, resolution), resolution, cells, buf)
            out[cells] = _normals_into(mom, legacy, buf).T
    return out.reshape(*z.shape, 3)


def _normals_into(mom: WindowMoments, legacy: bool, buf: Scratch) -> np.ndarray:
    """Normals (3, M) float32 (in `buf`) of the cells of the window moments: PCA, fallback rule, oriented +z."""
    n = mom.count
    m = len(n)
    cov = np.divide(mom.scatter, np.maximum(n, 1.0, out=buf((m,))), out=buf((6, m)))  # population covariance
    lam, vec = buf((3, m)), buf((3, m))
    # windows that fall back whatever their eigenvector: exactly flat or collinear (legacy), < 3 cells (modern)
    fallback = buf((m,), bool)
    if legacy:
        np.logical_or(mom.flat, mom.collinear, out=fallback)
    else:
        np.less(n, 3.0, out=fallback)
    sym3_smallest_eig_into(cov, legacy, lam, vec, buf, skip=fallback)
    if legacy:
        # rank(C) < 3: exact tests for flat / collinear windows, a relative threshold otherwise
        absc = np.abs(cov, out=cov)
        scale = np.maximum(absc[:3].max(axis=0), absc[3:].max(axis=0))
        fallback |= lam[0] <= LEGACY_RANK_TOLERANCE * scale
    else:
        fallback |= np.less_equal(lam[1], MODERN_MIN_EIGENVALUE, out=buf((m,), bool))
    idx = np.flatnonzero(fallback)
    if len(idx):
        vec[:2, idx] = 0.0
        vec[2, idx] = 1.0
    # orient +z: the sign (1 or -1, from z < 0) times the vector is exactly np.where(z < 0, -vec, vec)
    sign = np.multiply(np.less(vec[2], 0.0, out=buf((m,), bool)), -2.0, out=lam[0])
    sign += 1.0
    vec *= sign
    out = buf((3, m), np.float32)
    np.copyto(out, vec, casting="same_kind")
    return out


def slope_traversability(normal_z: np.ndarray, critical: float) -> np.ndarray:
    """t_slope (same shape) float32 from normal z components: 1 - acos(n_z) / crit below crit, else 0; NaN kept."""
    nz = np.asarray(normal_z, dtype=np.float64)
    slope = np.arccos(np.clip(nz, -1.0, 1.0))  # [rad]
    out = np.where(slope < critical, 1.0 - slope / critical, 0.0)
    return np.where(np.isfinite(nz), out, np.nan).astype(np.float32)


def _slope_traversability_into(normal_z: np.ndarray, critical: float, out: np.ndarray, buf: Scratch) -> None:
    """`slope_traversability` of finite normal z components (M,) written into out (M,) float32."""
    slope = buf(normal_z.shape)
    np.copyto(slope, normal_z)
    np.clip(slope, -1.0, 1.0, out=slope)
    np.arccos(slope, out=slope)  # [rad]
    _traversability_into(slope, critical, out, buf, keep_nan=False)


def step_heights(elevation: np.ndarray, resolution: float, radius: float) -> np.ndarray:
    """First step pass: max - min elevation [m] (nx, ny) float32 over the disk of each valid cell; NaN elsewhere."""
    z = np.asarray(elevation, dtype=np.float32)
    with scratch() as buf:
        return np.array(_step_heights_into(z, disk_offsets(radius, resolution), buf))


def _step_heights_into(z: np.ndarray, offsets: np.ndarray, buf: Scratch) -> np.ndarray:
    """`step_heights` of float32 elevations z: a (nx, ny) view into `buf`."""
    lay = FlatPadding.of(z.shape, offsets)
    zp = lay.pad(z, np.nan, buf=buf)  # NaN outside the grid: skipped like unknown cells
    hi = window_reduce_padded(lay, zp, offsets, np.fmax, buf)
    lo = window_reduce_padded(lay, zp, offsets, np.fmin, buf)
    h = buf((lay.length,))
    np.subtract(hi, lo, out=h, dtype=np.float64)  # max - min in float64, rounded to float32 below
    centre = lay.grid(lo)
    np.multiply(z, np.float32(0.0), out=centre)  # 0, or NaN where the centre is unknown (NaN or inf)
    lay.grid(h)[...] += centre
    out = buf((lay.length,), np.float32)
    np.copyto(out, h, casting="same_kind")
    return lay.grid(out)


def step_layer(
    elevation: np.ndarray,
    resolution: float,
    critical: float,
    first_radius: float,
    second_radius: float,
    critical_cells: int,
) -> np.ndarray:
    """Second step pass: step [m] (nx, ny) = min(h_max, n_crit / critical_cells * h_max); NaN out of reach."""
    z = np.asarray(elevation, dtype=np.float32)
    with scratch() as buf:
        return np.array(_step_layer_into(z, resolution, critical, first_radius, second_radius, critical_cells, buf))


def _step_layer_into(
    z: np.ndarray,
    resolution: float,
    critical: float,
    first_radius: float,
    second_radius: float,
    critical_cells: int,
    buf: Scratch,
) -> np.ndarray:
    """`step_layer` of float32 elevations z: a (nx, ny) float64 view into `buf`."""
    h = _step_heights_into(z, disk_offsets(first_radius, resolution), buf)
    offsets = disk_offsets(second_radius, resolution)
    lay = FlatPadding.of(h.shape, offsets)
    hp = lay.pad(h, np.nan, buf=buf)
    h_max = window_reduce_padded(lay, hp, offsets, np.fmax, buf)  # NaN where no step height is in reach
    h_min = window_reduce_padded(lay, hp, offsets, np.fmin, buf)  # finite iff a finite height is in reach
    crit = np.greater(hp, np.float64(critical), out=buf((lay.size,), bool))  # compared in float64
    count_dtype = np.uint8 if len(offsets) < 256 else np.int64
    n_crit = buf((lay.length,), count_dtype)
    n_crit.fill(0)
    for di, dj in offsets.tolist():
        np.add(n_crit, lay.shifted(crit, di, dj), out=n_crit, dtype=count_dtype)
    step = buf((lay.length,))
    np.copyto(step, h_max)
    np.maximum(step, 0.0, out=step)  # stepMax starts at 0 in ETH's loop
    t = np.divide(n_crit, float(critical_cells), out=buf((lay.length,)))
    t *= step
    np.minimum(step, t, out=step)  # [m]
    np.multiply(h_min, np.float32(0.0), out=h_min)  # 0 where known, else NaN (the min of nothing / inf only)
    step += h_min
    return lay.grid(step)


def step_traversability(
    elevation: np.ndarray,
    resolution: float,
    critical: float,
    first_radius: float,
    second_radius: float,
    critical_cells: int,
) -> np.ndarray:
    """t_step (nx, ny) float32 by ETH's two-pass step filter; defined wherever a step height lies in reach."""
    z = np.asarray(elevation, dtype=np.float32)
    out = np.empty(z.shape, dtype=np.float32)
    with scratch() as buf:
        step = _step_layer_into(z, resolution, critical, first_radius, second_radius, critical_cells, buf)
        _traversability_into(step, critical, out, buf, keep_nan=True)
    return out


def _traversability_into(x: np.ndarray, critical: float, out: np.ndarray, buf: Scratch, keep_nan: bool) -> None:
    """out (float32) = np.where(x < crit, 1 - x / crit, 0) of x >= 0 (float64); keep_nan: NaN where x is not finite.

    Without keep_nan a NaN x gives 0. Computed as max(1 - x / crit, 0), which is the same number.
    """
    t = buf(x.shape)
    np.divide(x, critical, out=t)
    np.subtract(1.0, t, out=t)
    if keep_nan:
        np.maximum(t, 0.0, out=t)  # NaN stays NaN
        t += np.multiply(x, 0.0, out=buf(x.shape))  # +0, or NaN where x is inf or NaN
    else:
        np.fmax(t, 0.0, out=t)  # NaN -> 0
    np.copyto(out, t, casting="same_kind")


def roughness(elevation: np.ndarray, normals: np.ndarray, resolution: float, radius: float) -> np.ndarray:
    """Roughness rho [m] (nx, ny) float64: RMS distance of the window's cells to the plane (normal, mean).

    NaN where the elevation or the normal is unknown, and where the window holds a single cell (N - 1 = 0).
    """
    z = np.asarray(elevation, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    cells = np.flatnonzero(np.isfinite(z).ravel() & np.isfinite(nrm).all(axis=1))
    out = np.full(z.size, np.nan)
    if len(cells):
        with scratch() as buf:
            mom = window_moments_into(z, disk_offsets(radius, resolution), resolution, cells, buf)
            out[cells] = _roughness_into(np.ascontiguousarray(nrm[cells].T), mom, buf)
    return out.reshape(z.shape)


def _roughness_into(normal: np.ndarray, mom: WindowMoments, buf: Scratch) -> np.ndarray:
    """rho (M,) [m] (in `buf`) from normals (3, M) and window moments: sqrt(n^T S n / (N - 1)), NaN for N = 1."""
    nrm = buf(normal.shape)
    np.copyto(nrm, normal)
    nx, ny, nz = nrm
    sxx, syy, szz, sxy, sxz, syz = mom.scatter
    # sum((n . (p_i - mu))^2) = n^T S n, S the un-normalised scatter matrix:
    # nx nx sxx + ny ny syy + nz nz szz + 2 (nx ny sxy + nx nz sxz + ny nz syz), one ufunc a step
    ss, t, u = buf(nx.shape), buf(nx.shape), buf(nx.shape)
    for out, (p, q, s) in ((ss, (nx, nx, sxx)), (u, (nx, ny, sxy))):
        np.multiply(p, q, out=out)
        out *= s
    for acc, (p, q, s) in ((ss, (ny, ny, syy)), (ss, (nz, nz, szz)), (u, (nx, nz, sxz)), (u, (ny, nz, syz))):
        np.multiply(p, q, out=t)
        t *= s
        acc += t
    u *= 2.0
    ss += u
    np.maximum(ss, 0.0, out=ss)
    np.subtract(mom.count, 1.0, out=t)
    with np.errstate(invalid="ignore", divide="ignore"):
        np.divide(ss, t, out=ss)
        np.sqrt(ss, out=ss)
    lone = np.flatnonzero(np.less_equal(mom.count, 1.0, out=buf(nx.shape, bool)))
    ss[lone] = np.nan
    return ss


def roughness_traversability(rho: np.ndarray, critical: float, known: np.ndarray) -> np.ndarray:
    """t_rough (nx, ny) float32: 1 - rho / crit below crit, else 0 (NaN rho -> 0); NaN outside `known`."""
    with np.errstate(invalid="ignore"):
        out = np.where(rho < critical, 1.0 - rho / critical, 0.0)
    return np.where(known, out, np.nan).astype(np.float32)


def dem_trav_layers(
    elevation: np.ndarray, resolution: float, params: DemTravParams | None = None, with_normals: bool = False
) -> dict[str, np.ndarray]:
    """The four DEM-Trav layers (nx, ny) float32 of an elevation grid [m] (NaN unknown); optional normals."""
    p = params or DemTravParams()
    z32 = np.asarray(elevation, dtype=np.float32)
    z = z32.astype(np.float64)
    shape = z.shape
    cells = np.flatnonzero(np.isfinite(z))
    every = len(cells) == z.size  # a fully observed grid: per-cell results are the layers, in order
    layers = {
        SLOPE: np.full(shape, np.nan, dtype=np.float32),
        ROUGHNESS: np.full(shape, np.nan, dtype=np.float32),
    }
    normals = np.full((3, z.size), np.nan, dtype=np.float32) if with_normals else None
    with scratch() as buf:
        if len(cells):
            sel = None if every else cells
            off_n = disk_offsets(p.normal_radius, resolution)
            mom = window_moments_into(z, off_n, resolution, sel, buf, exact_tests=p.legacy_normals)
            vec = _normals_into(mom, p.legacy_normals, buf)  # (3, M) float32
            if normals is not None:
                normals[:, cells] = vec
            off_r = disk_offsets(p.roughness_radius, resolution)
            if not np.array_equal(off_r, off_n):
                mom = window_moments_into(z, off_r, resolution, sel, buf, exact_tests=False)
            rho = _roughness_into(vec, mom, buf)
            t_slope, t_rough = (
                (layers[name].reshape(-1) if every else buf(cells.shape, np.float32)) for name in (SLOPE, ROUGHNESS)
            )
            _slope_traversability_into(vec[2], p.slope_critical, t_slope, buf)
            _traversability_into(rho, p.roughness_critical, t_rough, buf, keep_nan=False)  # NaN rho -> 0
            if not every:
                layers[SLOPE].reshape(-1)[cells] = t_slope
                layers[ROUGHNESS].reshape(-1)[cells] = t_rough
        step = _step_layer_into(
            z32, resolution, p.step_critical, p.step_first_radius, p.step_second_radius, p.step_critical_cells, buf
        )
        layers[STEP] = np.empty(shape, dtype=np.float32)
        _traversability_into(step, p.step_critical, layers[STEP], buf, keep_nan=True)
    # float32 (slope + step + roughness) * float32(1/3): bit-identical to the golden layer
    trav = np.add(layers[SLOPE], layers[STEP])
    trav += layers[ROUGHNESS]
    trav *= np.float32(1.0 / 3.0)
    layers = {SLOPE: layers[SLOPE], STEP: layers[STEP], ROUGHNESS: layers[ROUGHNESS], TRAVERSABILITY: trav}
    if normals is not None:
        for k, axis in enumerate("xyz"):
            layers[f"surface_normal_{axis}"] = normals[k].reshape(shape)
    return layers


def dem_trav_predict(
    points: np.ndarray | None,
    grid: Grid,
    params: DemTravParams | None = None,
    elevation: np.ndarray | None = None,
    z_min: float = -np.inf,
    z_max: float = np.inf,
) -> np.ndarray:
    """Per-scan traversability (nx, ny) float32 in [0, 1], NaN unknown, from a levelled scan (N, >=3) or elevation."""
    if elevation is None:
        if points is None:
            raise ValueError("dem_trav_predict needs points or an elevation grid")
        elevation = elevation_grid(points, grid, z_min, z_max)
    if elevation.shape != grid.shape:
        raise ValueError(f"elevation grid has shape {elevation.shape}, the grid {grid.shape}")
    return dem_trav_layers(elevation, grid.resolution, params)[TRAVERSABILITY]


# ----------------------------------------------------------------------------- grid_map I/O


def grid_map_to_array(data: np.ndarray, rows: int, cols: int, layout_labels=(), start=(0, 0)) -> np.ndarray:
    """A grid_map layer (flat Float32MultiArray data) as our (nx, ny) = (rows, cols) array indexed [ix, iy].

    grid_map stores Eigen matrices column-major (dims `column_index`, `row_index`), in a circular buffer
    starting at (outer_start_index, inner_start_index), with index (0, 0) at the map's (+x, +y) corner:
    row index i grows towards -x, column index j towards -y. So ix = rows - 1 - i, iy = cols - 1 - j.
    """
    flat = np.asarray(data, dtype=np.float32)
    if flat.size != rows * cols:
        raise ValueError(f"grid_map layer holds {flat.size} values, expected {rows} x {cols}")
    labels = tuple(layout_labels)
    if labels and labels[0] == "row_index":
        buffer = flat.reshape(rows, cols)  # row-major storage
    else:
        buffer = flat.reshape(cols, rows).T  # column-major (grid_map's default)
    buffer = np.roll(buffer, (-int(start[0]), -int(start[1])), axis=(0, 1))
    return np.ascontiguousarray(buffer[::-1, ::-1])


def array_to_grid_map(array: np.ndarray) -> np.ndarray:
    """Inverse of `grid_map_to_array` (start index 0): flat float32 data, column-major, (0, 0) at (+x, +y)."""
    return np.asarray(array, dtype=np.float32)[::-1, ::-1].ravel(order="F")


def grid_of_grid_map(info) -> Grid:
    """Our Grid of a grid_map_msgs/GridMapInfo (map centred on info.pose; orientation ignored as grid_map does)."""
    res = float(info.resolution)
    rows = int(round(info.length_x / res))
    cols = int(round(info.length_y / res))
    pos = info.pose.position
    return Grid(float(pos.x) - rows * res / 2.0, float(pos.y) - cols * res / 2.0, res, rows, cols)


def read_grid_map_layers(
    path: str | Path, topic: str | None = None, index: int = 0
) -> tuple[dict[str, np.ndarray], Grid, dict[str, Any]]:
    """All layers (name -> (nx, ny) float32 [ix, iy]) of the `index`-th GridMap message of a ROS1/ROS2 bag."""
    from rosbags.highlevel import AnyReader, AnyReaderError

    from gsat.data.frame import DataError
    from gsat.data.rosbag import get_typestore

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: GridMap bag not found")
    try:
        with AnyReader([path], default_typestore=get_typestore(2)) as reader:
            conns = [c for c in reader.connections if c.msgtype.endswith("GridMap") and topic in (None, c.topic)]
            if not conns:
                found = ", ".join(sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})) or "none"
                want = f"topic '{topic}'" if topic else "any topic"
                raise DataError(f"{path}: no grid_map_msgs/GridMap on {want} (topics: {found})")
            count = 0
            for conn, stamp, raw in reader.messages(connections=conns):
                if count == index:
                    msg, stamp_ns, topic_read = reader.deserialize(raw, conn.msgtype), stamp, conn.topic
                    break
                count += 1
            else:
                raise DataError(f"{path}: GridMap message #{index} requested, the bag holds {count}")
    except AnyReaderError as exc:
        raise DataError(f"{path}: cannot read bag: {exc}") from exc
    grid = grid_of_grid_map(msg.info)
    start = (int(msg.outer_start_index), int(msg.inner_start_index))
    layers = {}
    if len(msg.layers) != len(msg.data):
        raise DataError(f"{path}: GridMap lists {len(msg.layers)} layers but holds {len(msg.data)} arrays")
    for name, arr in zip(msg.layers, msg.data, strict=True):
        labels = [d.label for d in arr.layout.dim]
        offset = int(arr.layout.data_offset)
        layers[name] = grid_map_to_array(arr.data[offset:], grid.nx, grid.ny, labels, start)
    header = getattr(msg.info, "header", None) or getattr(msg, "header", None)
    pose = msg.info.pose
    meta = {
        "bag": str(path),
        "topic": topic_read,
        "stamp_ns": int(stamp_ns),
        "frame_id": getattr(header, "frame_id", ""),
        "resolution": float(msg.info.resolution),
        "length_x": float(msg.info.length_x),
        "length_y": float(msg.info.length_y),
        "position": [float(pose.position.x), float(pose.position.y), float(pose.position.z)],
        "orientation_xyzw": [
            float(pose.orientation.x),
            float(pose.orientation.y),
            float(pose.orientation.z),
            float(pose.orientation.w),
        ],
        "layers": list(msg.layers),
        "basic_layers": list(msg.basic_layers),
        "start_index": list(start),
    }
    if abs(abs(meta["orientation_xyzw"][3]) - 1.0) > 1e-9:
        log.warning("%s: GridMap pose has a rotation; grid_map ignores it and so does this reader", path)
    return layers, grid, meta


def read_grid_map_bag(
    path: str | Path, layer: str = "elevation", topic: str | None = None, index: int = 0
) -> tuple[np.ndarray, Grid, dict[str, Any]]:
    """One layer (nx, ny) float32 [ix, iy] of a GridMap bag, its Grid and metadata (all layers in meta['arrays'])."""
    from gsat.data.frame import DataError

    layers, grid, meta = read_grid_map_layers(path, topic, index)
    if layer not in layers:
        raise DataError(f"{path}: GridMap has no layer '{layer}' (layers: {', '.join(layers)})")
    meta["arrays"] = layers
    return layers[layer], grid, meta


def write_dem_trav_npz(
    out: str | Path, layers: dict[str, np.ndarray], grid: Grid, meta: dict[str, Any] | None = None
) -> Path:
    """Write layers (nx, ny) [ix, iy] with the grid and JSON metadata to a compressed npz, atomically."""
    from gsat.data.kitti import atomic_write_bytes

    arrays: dict[str, np.ndarray] = {name: np.asarray(a, np.float32) for name, a in layers.items()}
    arrays["grid"] = np.array([grid.x_min, grid.y_min, grid.resolution, grid.nx, grid.ny], dtype=np.float64)
    info = {k: v for k, v in (meta or {}).items() if k != "arrays"}
    info["layout"] = "[ix, iy], ix = floor((x - x_min) / resolution); grid = x_min, y_min, resolution, nx, ny"
    arrays["meta_json"] = np.array(json.dumps(info, default=str))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(Path(out), buf.getvalue())
    return Path(out)


def read_dem_trav_npz(path: str | Path) -> tuple[dict[str, np.ndarray], Grid, dict[str, Any]]:
    """Layers, Grid and metadata of a file written by `write_dem_trav_npz`."""
    with np.load(Path(path)) as data:
        g = data["grid"]
        grid = Grid(float(g[0]), float(g[1]), float(g[2]), int(g[3]), int(g[4]))
        meta = json.loads(str(data["meta_json"])) if "meta_json" in data.files else {}
        layers = {k: data[k] for k in data.files if k not in ("grid", "meta_json")}
    return layers, grid, meta


def dem_trav_from_bag(
    bag: str | Path,
    layer: str = "elevation",
    params: DemTravParams | None = None,
    out: str | Path | None = None,
    topic: str | None = None,
) -> dict[str, np.ndarray]:
    """DEM-Trav layers of a GridMap bag's elevation layer, in the bag's grid; written to `out` (npz) if given.

    Default params: ETH's published chain with legacy normals (`ETH_PARAMS`), which reproduces the
    fixture's reference layers.
    """
    elevation, grid, meta = read_grid_map_bag(bag, layer, topic)
    p = params or dem_trav_preset("eth")
    layers = dem_trav_layers(elevation, grid.resolution, p)
    if out is not None:
        meta = {k: v for k, v in meta.items() if k != "arrays"}
        meta.update(input_layer=layer, params=dataclasses.asdict(p))
        write_dem_trav_npz(out, {"elevation": elevation, **layers}, grid, meta)
    return layers
