"""Time crop + pillarization of the real RELLIS-3D scan on the 24 m and 12 m grids (and the ray permeability
feature, `model.permeability`); prints JSON."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from gsat.bev import N_FEATURES, Grid, Pillars, crop_points, pillar_points, pillarize

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SCAN = REPO.parent / "shared" / "fixtures" / "rellis3d" / "000104.bin"
GRIDS = {"grid_24m": (24.0, 160), "grid_12m": (12.0, 80)}  # name: (side [m], cells per side)
RESOLUTION = 0.15  # [m]
TARGET_MS = {"grid_24m": 4.0, "grid_12m": 2.0}


def load_scan(path: Path) -> np.ndarray:
    """Finite returns (N, 4) float32 of a KITTI-style .bin; no-returns stored as (0, 0, 0) are dropped."""
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    xyz = raw[:, :3]
    return np.ascontiguousarray(raw[np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)])


def straightforward_pillarize(points: np.ndarray, grid: Grid, z_min=-2.0, z_max=2.0, max_points=32, seed=0):
    """Plain numpy version (full permutation, np.unique, bincount, per-column scatter) for comparison."""
    rng = np.random.default_rng(seed)
    pts = np.asarray(points[:, :3], dtype=np.float32)
    pts = pts[crop_points(pts, grid, z_min, z_max)]
    ix, iy, _ = grid.cell_index(pts)
    key = np.minimum(ix, grid.nx - 1) * grid.ny + np.minimum(iy, grid.ny - 1)
    order = rng.permutation(len(pts))
    order = order[np.argsort(key[order], kind="stable")]
    key, pts = key[order], pts[order]
    cells, start, counts = np.unique(key, return_index=True, return_counts=True)
    pillar = np.repeat(np.arange(len(cells)), counts)
    rank = np.arange(len(pts)) - start[pillar]
    n = counts.astype(np.float64)
    mean = np.stack([np.bincount(pillar, pts[:, d], len(cells)) for d in range(3)], axis=1) / n[:, None]
    sigma = np.sqrt(np.bincount(pillar, (pts[:, 2] - mean[pillar, 2]) ** 2, len(cells)) / n)
    pix, piy = cells // grid.ny, cells % grid.ny
    cx = grid.x_min + (pix + 0.5) * grid.resolution
    cy = grid.y_min + (piy + 0.5) * grid.resolution
    sel = rank < max_points
    p, r, q = pillar[sel], rank[sel], pts[sel]
    features = np.zeros((len(cells), max_points, N_FEATURES), dtype=np.float32)
    features[p, r, 0] = q[:, 0] - cx[p]
    features[p, r, 1] = q[:, 1] - cy[p]
    features[p, r, 2] = q[:, 2]
    features[p, r, 3:6] = q - mean[p]
    features[p, r, 6] = sigma[p]
    coords = np.stack([pix, piy], axis=1).astype(np.int32)
    return Pillars(features, coords, np.minimum(counts, max_points).astype(np.int32), grid)


def time_ms(fn, repeats: int, warmup: int = 10) -> dict:
    """Median / min / max wall time [ms] of `repeats` calls after `warmup` calls (time.perf_counter)."""
    for _ in range(warmup):
        fn()
    t = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        t[i] = 1e3 * (time.perf_counter() - t0)
    return {"median_ms": float(np.median(t)), "min_ms": float(t.min()), "max_ms": float(t.max())}


def main() -> int:
    """Run the benchmark, print one JSON object (and write it to --json OUT)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scan", type=Path, default=DEFAULT_SCAN, help="KITTI-style .bin (float32 x, y, z, i)")
    ap.add_argument("--repeats", type=int, default=200, help="timed calls per grid (>= 50 recommended)")
    ap.add_argument("--baseline-repeats", type=int, default=30, help="timed calls of the plain numpy version")
    ap.add_argument("--permeability-repeats", type=int, default=30,
                    help="timed calls of the compact pillars with and without the ray permeability (0: skip)")
    ap.add_argument("--json", type=Path, default=None, metavar="OUT", help="also write the JSON here")
    args = ap.parse_args()
    if not args.scan.is_file():
        print(f"bench_bev: scan not found: {args.scan} (the shared fixtures are absent; pass --scan PATH)",
              file=sys.stderr)
        return 1
    points = load_scan(args.scan)
    result: dict = {
        "benchmark": "bev",
        "scan": str(args.scan),
        "points_finite": int(len(points)),
        "repeats": args.repeats,
        "resolution_m": RESOLUTION,
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
    }
    for name, (side, cells) in GRIDS.items():
        grid = Grid.centered(side, side, RESOLUTION)
        assert grid.shape == (cells, cells)
        pil = pillarize(points, grid)
        entry = time_ms(lambda grid=grid: pillarize(points, grid), args.repeats)
        entry["points_in"] = int(crop_points(points, grid, -2.0, 2.0).sum())
        entry["pillars"] = int(len(pil.counts))
        entry["target_ms"] = TARGET_MS[name]
        entry["meets_target"] = entry["median_ms"] <= TARGET_MS[name]
        if args.baseline_repeats > 0:
            base = time_ms(lambda grid=grid: straightforward_pillarize(points, grid), args.baseline_repeats, 3)
            entry["straightforward_median_ms"] = base["median_ms"]
        if args.permeability_repeats > 0:  # every finite return is a ray, whatever the grid
            plain = time_ms(lambda grid=grid: pillar_points(points, grid), args.permeability_repeats, 3)
            perm = time_ms(lambda grid=grid: pillar_points(points, grid, permeability=True),
                           args.permeability_repeats, 3)
            banded = pillar_points(points, grid, permeability=True).permeability > 0
            entry["pillar_points_median_ms"] = plain["median_ms"]
            entry["with_permeability_median_ms"] = perm["median_ms"]
            entry["pillars_with_a_band"] = int(banded.sum())
        result[name] = entry
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
