"""Time the training augmentations (flip, yaw, RANSAC pitch) per sample on synthetic ~60k-point scans; JSON out."""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import numpy as np

from gsat.augment import AugmentParams, augment, ground_check


def synthetic_scan(rng: np.random.Generator, n: int = 60_000, slope_deg: float = 4.0) -> np.ndarray:
    """LiDAR-like scan (n, 4): sloped ground (range density ~ 1/r), 15 % obstacle points, intensity."""
    n_obj = int(0.15 * n)
    r = 2.0 + 38.0 * rng.random(n - n_obj) ** 2  # [m] denser near the sensor
    a = rng.uniform(-math.pi, math.pi, n - n_obj)
    x, y = r * np.cos(a), r * np.sin(a)
    z = -1.7 + math.tan(math.radians(slope_deg)) * x + rng.normal(0.0, 0.02, len(x))
    centers = rng.uniform(-15, 15, (30, 2))
    k = rng.integers(0, 30, n_obj)
    ox, oy = centers[k, 0] + rng.normal(0, 0.3, n_obj), centers[k, 1] + rng.normal(0, 0.3, n_obj)
    oz = -1.7 + math.tan(math.radians(slope_deg)) * ox + rng.uniform(0.0, 2.0, n_obj)
    xyz = np.concatenate([np.stack([x, y, z], 1), np.stack([ox, oy, oz], 1)])
    return np.concatenate([xyz, rng.random((n, 1))], axis=1).astype(np.float32)


def time_ms(fn, reps: int) -> dict:
    """Median / mean / p95 wall time [ms] of `reps` calls, and the median process CPU time [ms].

    On a shared host the wall time includes waiting for the CPU; the CPU time does not.
    """
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.process_time() - c0))
    t = np.array(wall)
    return {
        "median_ms": float(np.median(t)),
        "mean_ms": float(t.mean()),
        "p95_ms": float(np.percentile(t, 95)),
        "cpu_median_ms": float(np.median(cpu)),
    }


def main() -> None:
    """Run the benchmark and print one JSON object."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=60_000)
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    scans = [synthetic_scan(rng, args.points) for _ in range(8)]
    traj = np.zeros((40, 4), np.float32)
    traj[:, 0] = np.linspace(1.5, 10, 40)
    full, none = AugmentParams(), AugmentParams(flip=False, yaw=False, pitch=False)
    flip_yaw = AugmentParams(pitch=False)
    it = iter(range(10**9))
    pick = lambda: scans[next(it) % len(scans)]  # noqa: E731
    for _ in range(10):  # warm-up
        augment(pick(), traj, rng, full)
    result = {
        "benchmark": "augment",
        "points_per_scan": args.points,
        "reps": args.reps,
        "machine": platform.processor() or platform.machine(),
        "all_augmentations": time_ms(lambda: augment(pick(), traj, rng, full), args.reps),
        "flip_yaw_only": time_ms(lambda: augment(pick(), traj, rng, flip_yaw), args.reps),
        "ground_check_only": time_ms(lambda: ground_check(pick(), rng, full), args.reps),
        "copy_only": time_ms(lambda: augment(pick(), traj, rng, none), args.reps),
        "pitch_eligible_fraction": float(np.mean([ground_check(s, rng, full).eligible for s in scans])),
        "target_ms": 5.0,
    }
    result["meets_target"] = result["all_augmentations"]["median_ms"] <= result["target_ms"]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
