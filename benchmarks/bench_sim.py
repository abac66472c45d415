"""Time the simulator: world build, OS1 scans along a driven route, a recorded 100-frame sequence; JSON out.

Wall times include waiting for the CPU on a shared host; the CPU times (process_time) do not.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from gsat.sim.config import sim_config
from gsat.sim.drive import drive, simulate
from gsat.sim.lidar import Raycaster, sensor_model, simulate_scan
from gsat.sim.noise import rng_for
from gsat.sim.world import build_world

TARGETS = {"scans_per_s": 20.0, "world_build_s": 10.0, "sequence_100_s": 30.0}


def timed(fn):
    """(result, wall [s], process CPU [s]) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def bench_scans(world, caster, lidar: str, columns: int, scans: int, seed: int) -> dict:
    """Scan timing along a 10 Hz wheeled drive (median / p95 per scan, scans per second)."""
    run = drive(world, "wheeled", world.cfg, scans + 1, seed)
    sensor = sensor_model(lidar, columns)
    for k in range(3):  # warm-up
        simulate_scan(
            caster, sensor, run.true_poses[k], run.true_poses[k + 1], world.cfg.lidar, rng_for(seed, "lidar", k)
        )
    wall, cpu, valid = [], [], []
    for k in range(scans):
        scan, t, c = timed(
            lambda k=k: simulate_scan(
                caster, sensor, run.true_poses[k], run.true_poses[k + 1], world.cfg.lidar, rng_for(seed, "lidar", k)
            )
        )
        wall.append(t)
        cpu.append(c)
        valid.append(scan.valid.mean())
    w = np.asarray(wall)
    return {
        "lidar": lidar,
        "columns": columns,
        "scans": scans,
        "median_ms": round(1e3 * float(np.median(w)), 2),
        "p95_ms": round(1e3 * float(np.percentile(w, 95)), 2),
        "cpu_median_ms": round(1e3 * float(np.median(cpu)), 2),
        "scans_per_s": round(scans / float(w.sum()), 2),
        "scans_per_cpu_s": round(scans / float(np.sum(cpu)), 2),
        "return_fraction": round(float(np.mean(valid)), 3),
    }


def main() -> None:
    """Run the benchmark, print one JSON object (and write it to --json)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scans", type=int, default=60, help="timed scans per preset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args()
    result: dict = {"benchmark": "sim", "machine": platform.processor() or platform.machine(), "presets": {}}
    for preset in ("trail", "park", "hill"):
        cfg = sim_config(preset)
        world, t_world, c_world = timed(lambda cfg=cfg, preset=preset: build_world(preset, args.seed, cfg))
        caster, t_cast, _ = timed(lambda world=world: Raycaster(world.mesh))
        entry = {
            "world_build_s": round(t_world, 3),
            "world_build_cpu_s": round(c_world, 3),
            "embree_build_s": round(t_cast, 3),
            "triangles": int(len(world.mesh.faces)),
            "os1_64_1024": bench_scans(world, caster, "os1-64", 1024, args.scans, args.seed),
        }
        if preset == "trail":
            entry["os1_64_2048"] = bench_scans(world, caster, "os1-64", 2048, args.scans // 2, args.seed)
            entry["os1_32_1024"] = bench_scans(world, caster, "os1-32", 1024, args.scans // 2, args.seed)
        result["presets"][preset] = entry
    with tempfile.TemporaryDirectory() as tmp:
        summary, t_seq, c_seq = timed(
            lambda: simulate("trail", "wheeled", args.seed, 100, "00", Path(tmp), progress=False)
        )
    result["sequence_100"] = {
        "total_s": round(t_seq, 3),
        "cpu_s": round(c_seq, 3),
        **{k: summary[k] for k in ("world_build_s", "drive_s", "scan_s", "write_s")},
    }
    scan_rate = min(p["os1_64_1024"]["scans_per_s"] for p in result["presets"].values())
    build = max(p["world_build_s"] + p["embree_build_s"] for p in result["presets"].values())
    result["targets"] = TARGETS
    result["measured"] = {"scans_per_s": scan_rate, "world_build_s": round(build, 3), "sequence_100_s": round(t_seq, 3)}
    result["meets_targets"] = bool(
        scan_rate >= TARGETS["scans_per_s"] and build <= TARGETS["world_build_s"] and t_seq <= TARGETS["sequence_100_s"]
    )
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
