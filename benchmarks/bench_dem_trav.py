"""Time DEM-Trav (ETH filter chain) on 160 x 160 grids at 0.15 m and LeSTA's features; print one JSON object.

Cases: a fully observed synthetic terrain (worst case: every cell known), the per-scan elevation of a
LiDAR-like scan (about half of the cells observed; a real RELLIS-3D scan fills a third of this grid), the
RELLIS-3D fixture scan when ../shared/fixtures is present, and the golden ETH map (legacy normals).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

from gsat.baselines.dem_trav import dem_trav_layers, dem_trav_preset, read_grid_map_bag
from gsat.baselines.elevation import elevation_grid
from gsat.baselines.lesta import lesta_features
from gsat.bev import Grid
from gsat.fixtures import fixture


def synthetic_terrain(rng: np.random.Generator, n: int = 160, res: float = 0.15) -> np.ndarray:
    """Fully observed elevation (n, n) float32 [m]: rolling hills, 2 cm noise, a few boxes."""
    x = np.arange(n) * res
    z = 0.3 * np.sin(x[:, None] / 2.0) + 0.2 * np.cos(x[None, :] / 3.0) + rng.normal(0.0, 0.02, (n, n))
    for cx, cy in rng.integers(10, n - 10, (6, 2)):
        z[cx - 3 : cx + 3, cy - 3 : cy + 3] += rng.uniform(0.2, 1.0)
    return z.astype(np.float32)


def synthetic_scan(rng: np.random.Generator, n: int = 60_000) -> np.ndarray:
    """LiDAR-like scan (n, 4): ground with density ~ 1/r, 15 % obstacle points, sensor at 1.7 m."""
    n_obj = int(0.15 * n)
    r = 1.5 + 38.0 * rng.random(n - n_obj) ** 2  # [m]
    a = rng.uniform(-math.pi, math.pi, n - n_obj)
    x, y = r * np.cos(a), r * np.sin(a)
    z = -1.7 + 0.05 * np.sin(x / 3.0) + rng.normal(0.0, 0.02, len(x))
    centers = rng.uniform(-12, 12, (25, 2))
    k = rng.integers(0, 25, n_obj)
    ox, oy = centers[k, 0] + rng.normal(0, 0.3, n_obj), centers[k, 1] + rng.normal(0, 0.3, n_obj)
    oz = -1.7 + rng.uniform(0.0, 2.0, n_obj)
    xyz = np.concatenate([np.stack([x, y, z], 1), np.stack([ox, oy, oz], 1)])
    return np.concatenate([xyz, rng.random((n, 1))], axis=1).astype(np.float32)


def time_ms(fn, reps: int) -> dict:
    """Median / mean / p95 / min wall time [ms] of `reps` calls after 5 warm-up calls."""
    for _ in range(5):
        fn()
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        t.append(1e3 * (time.perf_counter() - t0))
    t = np.array(t)
    return {
        "median_ms": float(np.median(t)),
        "mean_ms": float(t.mean()),
        "p95_ms": float(np.percentile(t, 95)),
        "min_ms": float(t.min()),
    }


def main() -> None:
    """Run the benchmark, print one JSON object (and write it to --json)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--points", type=int, default=60_000, help="points of the synthetic scan")
    ap.add_argument("--preset", default="wheeled", help="DEM-Trav platform preset (legged, wheeled, husky)")
    ap.add_argument("--json", metavar="PATH", help="also write the result here")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    grid = Grid.centered(24.0, 24.0, 0.15)  # 160 x 160
    params = dem_trav_preset(args.preset)
    full = synthetic_terrain(rng, grid.nx, grid.resolution)
    scan = synthetic_scan(rng, args.points)
    scan_elev = elevation_grid(scan, grid, -2.0, 2.0)
    result: dict = {
        "benchmark": "dem_trav",
        "grid": [grid.nx, grid.ny, grid.resolution],
        "preset": args.preset,
        "reps": args.reps,
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_avg_1min_before": os.getloadavg()[0],
        "full_grid": time_ms(lambda: dem_trav_layers(full, grid.resolution, params), args.reps),
        "scan_grid": time_ms(lambda: dem_trav_layers(scan_elev, grid.resolution, params), args.reps),
        "scan_observed_fraction": float(np.isfinite(scan_elev).mean()),
        "scan_elevation_grid": time_ms(lambda: elevation_grid(scan, grid, -2.0, 2.0), args.reps),
        "lesta_features_full_grid": time_ms(lambda: lesta_features(full, grid.resolution), args.reps),
    }
    rellis = fixture("rellis3d/000104.bin")
    if rellis is not None:
        pts = np.fromfile(rellis, dtype=np.float32).reshape(-1, 4)
        elev = elevation_grid(pts, grid, -2.0, 2.0)
        result["rellis_scan_grid"] = time_ms(lambda: dem_trav_layers(elev, grid.resolution, params), args.reps)
        result["rellis_observed_fraction"] = float(np.isfinite(elev).mean())
    golden = fixture("dem_trav/elevation_map.bag")
    if golden is not None:
        g_elev, g_grid, _ = read_grid_map_bag(Path(golden), "elevation")
        eth = dem_trav_preset("eth")
        result["eth_golden_100x133_legacy"] = time_ms(
            lambda: dem_trav_layers(g_elev, g_grid.resolution, eth), args.reps
        )
    result["load_avg_1min_after"] = os.getloadavg()[0]
    result["target_ms"] = 5.0
    result["meets_target"] = result["full_grid"]["median_ms"] <= result["target_ms"]
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
