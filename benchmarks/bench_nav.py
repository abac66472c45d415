"""Closed-loop navigation speed: a 60 s mission (600 steps at 10 Hz) with DEM-Trav and with GSAT; JSON out.

DEM-Trav runs on each scan's elevation grid (`dem-trav`) and on the pose-fused elevation map
(`dem-trav-fused`, `gsat navigate --baseline-elevation fused`).

Each step is what `gsat.navigate` runs: an OS1-64 512-column scan of the hill world, levelling, the
method's 8 m x 8 m local map, the rolling costmap, one DWA cycle and the platform model with collision
checks. The mission follows a long trial route with `stop_at_goal=False` and failure limits lifted, so
that it lasts the full 600 steps. Target: at least 5x faster than real time (600 steps in <= 12 s).
Without --checkpoint GSAT runs an untrained network of the same architecture (same cost per step).
Wall times include waiting for the CPU on a shared host; the CPU times (process_time) do not, but they
add up the scan's ray-casting threads (`Raycaster`, up to 4), so they can exceed the wall times.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from gsat.navigate import TrialParams, husky_model, make_method, make_trials, map_grid, nav_world, torch_threads
from gsat.predict import FusedElevationPredictor
from gsat.sim.lidar import Raycaster
from gsat.sim.nav import Navigator, NavParams

TARGETS = {"realtime_factor": 5.0, "mission_600_steps_s": 12.0}


def gsat_method(checkpoint: str | None):
    """The GSAT predictor of a checkpoint, or an untrained one of the default architecture."""
    if checkpoint:
        return make_method("gsat", checkpoint)
    import torch

    from gsat.config import Config
    from gsat.export import fused_predictor
    from gsat.model import build_model
    from gsat.predict import GSATPredictor

    grid = map_grid()
    torch.manual_seed(0)
    cfg = Config()
    net = build_model(cfg.model, grid.nx, grid.ny)
    return fused_predictor(GSATPredictor(net, torch.zeros(cfg.model.latent_dim), 1.0, grid))  # as make_method


def bench_mission(world, model, caster, method, trial, steps: int) -> dict:
    """Wall / CPU time of one mission of `steps` control periods."""
    params = NavParams(time_limit=steps * 0.1, stop_at_goal=False, max_collisions_per_leg=10**6,
                       max_stuck_recoveries=10**6)
    nav = Navigator(world, model, method, params, caster)
    nav.run(type(trial)(trial.index, trial.start, trial.waypoints[:2], trial.seed))  # warm-up (short)
    t0, c0 = time.perf_counter(), time.process_time()
    res = nav.run(trial)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sim = res.steps * params.control_period
    return {
        "steps": int(res.steps),
        "sim_time_s": round(sim, 2),
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "realtime_factor": round(sim / wall, 2),
        "realtime_factor_cpu": round(sim / cpu, 2),
        "per_step_ms": {k: round(1e3 * v / max(res.steps, 1), 2) for k, v in res.timing.items()},
        "path_length_m": round(res.path_length, 2),
        "collisions": int(res.collisions),
        "end": res.reason,
    }


def main() -> None:
    """Run the benchmark, print one JSON object (and write it to --json)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--world-seed", type=int, default=1)
    ap.add_argument("--steps", type=int, default=600, help="control periods of the mission (10 Hz)")
    ap.add_argument("--checkpoint", help="GSAT checkpoint (default: untrained network, same cost)")
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args()
    t0 = time.perf_counter()
    world = nav_world(args.world_seed)
    model = husky_model(world)
    caster = Raycaster(world.mesh)
    # a long mission along the planned route (the speed figure's mission; the benchmark's trials are straight)
    tp = TrialParams(approach_min=16.0, approach_max=20.0, max_detour=2.0, route="planned")
    trial = make_trials(world, model, 1, 0, tp)[0]
    setup = time.perf_counter() - t0
    result: dict = {
        "benchmark": "nav",
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "world": f"hill seed {args.world_seed} (navigation overrides)",
        "setup_s": round(setup, 2),
        "route_length_m": round(trial.length, 1),
        "methods": {},
    }
    with torch_threads(1):
        result["methods"]["dem-trav"] = bench_mission(world, model, caster, make_method("dem-trav"), trial, args.steps)
        fused = FusedElevationPredictor(make_method("dem-trav"), model.f.grid)
        result["methods"]["dem-trav-fused"] = bench_mission(world, model, caster, fused, trial, args.steps)
        result["methods"]["gsat"] = bench_mission(world, model, caster, gsat_method(args.checkpoint), trial,
                                                  args.steps)
    result["gsat_checkpoint"] = args.checkpoint
    worst = min(m["realtime_factor"] for m in result["methods"].values())
    worst_cpu = min(m["realtime_factor_cpu"] for m in result["methods"].values())
    slowest = max(m["wall_s"] / max(m["steps"], 1) * 600 for m in result["methods"].values())
    result["targets"] = TARGETS
    result["measured"] = {"realtime_factor": worst, "realtime_factor_cpu": worst_cpu,
                          "mission_600_steps_s": round(float(slowest), 2)}
    result["meets_targets"] = bool(worst >= TARGETS["realtime_factor"] and slowest <= TARGETS["mission_600_steps_s"])
    text = json.dumps(result, indent=2, default=lambda v: v.item() if isinstance(v, np.generic) else str(v))
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
