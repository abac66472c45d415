"""Per-scan end-to-end mapping speed (torch and onnxruntime) and the memory of a long streamed mapping run.

One timed scan is what `gsat map` does per scan:
  read the .bin (np.fromfile) -> drop no-returns, level with the pose's roll/pitch and crop to the grid and
  z range (`gsat.supervision.level_and_crop`) -> `predictor.predict`: pillarize (`gsat.bev.pillar_points`:
  kept points + per-pillar means, sigma_z, highest z; no padded tensor for torch) -> network (encoder on the
  kept points, dense convs, head on the occupied cells only) -> classification (d <= r, d / r) -> map layers
  (traversability, anomaly, normal, elevation, observed: scattered from the pillars, nothing binned twice)
Predictors are built once, outside the timing: torch = `GSATPredictor` with the BN-folded network of
`gsat.export.fuse_for_inference` (under `torch.inference_mode`, 1 thread), onnx = `OnnxPredictor` on an
export of the same network (it takes the padded pillar tensor). Wall times on a shared machine include
waiting for the CPU; `cpu_median_ms` (process CPU time) does not. Scans: the real RELLIS-3D scan of the
fixtures (`rellis3d/000104.bin`, 131k points, no pose: levelled with the identity) and simulated OS1-64
scans (`gsat.sim.simulate`, 'trail' world, wheeled).
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import platform
import resource
import tempfile
import time
import tracemalloc
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsat.bev import Grid
from gsat.data.frame import finite_returns
from gsat.supervision import level_and_crop, level_points

log = logging.getLogger(__name__)

TARGETS_MS = {"160x160": 8.0, "53x53": 3.0}  # torch, median per scan, real scan (issue 5)
AUTHORS_MS = {"160x160": 44.5, "160x160_pillar_encoder": 28.0}  # authors' code, same scan and machine


@dataclass
class BenchScan:
    """One scan to time: a KITTI .bin file and its pose (4, 4) world <- sensor."""

    name: str
    path: Path
    pose: np.ndarray
    kind: str = "real"  # real | sim | synthetic


def load_levelled(scan: BenchScan, grid: Grid | None = None, z_range: tuple[float, float] = (-2.0, 2.0)) -> np.ndarray:
    """Read one scan, drop no-returns, level it, and crop it to `grid` / z_range when given: (n, 4) float32."""
    raw = np.fromfile(scan.path, dtype="<f4").reshape(-1, 4)  # (N, 4) x, y, z [m], intensity
    if grid is not None:
        return level_and_crop(raw, scan.pose, grid, z_range)
    return level_points(raw[finite_returns(raw)], scan.pose)


# ----------------------------------------------------------------------------- predictors


def fresh_predictor(grid: Grid, seed: int = 0):
    """GSATPredictor of an untrained GSATNet (default widths, eval mode), centre 0, radius 1."""
    from gsat.config import ModelConfig
    from gsat.model import build_model
    from gsat.predict import GSATPredictor

    torch.manual_seed(seed)
    net = build_model(ModelConfig(), grid.nx, grid.ny).eval()
    return GSATPredictor(net, torch.zeros(net.latent_dim), 1.0, grid)


def torch_predictor(checkpoint: Path | None, grid: Grid, seed: int = 0):
    """GSATPredictor (checkpoint, or untrained) with the BN-folded inference network."""
    from gsat.export import fused_predictor
    from gsat.predict import GSATPredictor

    pred = fresh_predictor(grid, seed) if checkpoint is None else GSATPredictor.from_checkpoint(checkpoint, grid)
    return fused_predictor(pred)


def onnx_predictor(checkpoint: Path | None, grid: Grid, workdir: Path, threads: int = 1, seed: int = 0):
    """OnnxPredictor on a fresh export (to workdir) of the checkpoint's (or an untrained) network."""
    from gsat.export import export_predictor_onnx
    from gsat.predict import GSATPredictor, OnnxPredictor

    pred = fresh_predictor(grid, seed) if checkpoint is None else GSATPredictor.from_checkpoint(checkpoint, grid)
    path = Path(workdir) / f"gsat_{grid.nx}x{grid.ny}.onnx"
    if not path.exists():
        export_predictor_onnx(pred, path)
    return OnnxPredictor(path, threads=threads)


def trained_resolution(checkpoint: Path | None) -> float:
    """Cell size [m] a checkpoint was trained at (0.15 m for the untrained model)."""
    if checkpoint is None:
        return 0.15
    from gsat.train import load_checkpoint

    return float(load_checkpoint(Path(checkpoint))["grid"]["resolution"])


# ----------------------------------------------------------------------------- scans


def real_scan() -> BenchScan | None:
    """The RELLIS-3D example scan of the fixtures (no pose: identity), or None when absent."""
    from gsat.fixtures import fixture

    path = fixture("rellis3d/000104.bin")
    return None if path is None else BenchScan("rellis3d_000104", path, np.eye(4), "real")


def simulated_scans(out: Path, frames: int = 3, seed: int = 0, columns: int = 2048) -> list[BenchScan]:
    """OS1-64 scans (`columns` per revolution) simulated on a 'trail' world by a wheeled platform."""
    from gsat.data.kitti import open_sequence
    from gsat.sim import simulate

    summary = simulate("trail", "wheeled", seed, frames, "bench", out, lidar="os1-64", columns=columns,
                       progress=False)
    seq = open_sequence(Path(summary["path"]).parent, "bench")
    return [BenchScan(f"sim_os1-64_{k:02d}", seq.scan_paths[k], seq.poses[k], "sim") for k in range(len(seq))]


def synthetic_bin(out: Path, seed: int = 0, **kwargs) -> BenchScan:
    """`gsat.export.synthetic_scan` written as a .bin (levelled already: identity pose)."""
    from gsat.export import synthetic_scan

    path = Path(out) / f"synthetic_{seed}.bin"
    path.parent.mkdir(parents=True, exist_ok=True)
    synthetic_scan(seed, **kwargs).astype("<f4").tofile(path)
    return BenchScan(f"synthetic_{seed}", path, np.eye(4), "synthetic")


# ----------------------------------------------------------------------------- timing


def _stats(values: Sequence[float]) -> dict[str, float]:
    ms = 1e3 * np.asarray(values, dtype=np.float64)
    return {"median_ms": round(float(np.median(ms)), 3), "min_ms": round(float(ms.min()), 3),
            "max_ms": round(float(ms.max()), 3)}


def _stage_times(scan: BenchScan, pred, backend: str) -> dict[str, float]:
    """One instrumented pass through the same steps [s]: read+level, pillarize, network, layers."""
    from gsat.predict import layers_from_pillars

    t0 = time.perf_counter()
    pts = load_levelled(scan, pred.grid, pred.z_range)
    t1 = time.perf_counter()
    pp = pred.pillar_points(pts)
    pillars = pp.padded() if backend == "onnx" else None  # the ONNX graph's input; torch encodes pp directly
    t2 = time.perf_counter()
    if backend == "onnx":
        tau, dist, _ = pred.run(pillars)
    else:
        counts = torch.from_numpy(pp.counts.astype(np.int64))
        with torch.inference_mode():
            offsets = torch.from_numpy(pp.pillar_terms())
            pillar = pred.net.encode_pillar_points(torch.from_numpy(pp.points.T), offsets, counts)
            _, tau, dist = pred.net.cell_outputs(pillar, torch.from_numpy(pp.cell_index()), pred.center, offsets)
        tau, dist = tau.numpy(), dist.numpy()
    t3 = time.perf_counter()
    layers_from_pillars(pp, tau, dist, pred.radius)
    t4 = time.perf_counter()
    return {"read_level": t1 - t0, "pillarize": t2 - t1, "network": t3 - t2, "layers": t4 - t3}


def time_scan(scan: BenchScan, pred, backend: str, repeats: int = 30, warmup: int = 3) -> dict:
    """End-to-end per-scan times of one (scan, predictor): median/min/max [ms], CPU median, stage medians."""

    def once():
        return pred.predict(load_levelled(scan, pred.grid, pred.z_range))

    for _ in range(warmup):
        once()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        once()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    stages = [_stage_times(scan, pred, backend) for _ in range(max(3, repeats // 3))]
    pts = load_levelled(scan, pred.grid, pred.z_range)
    pillars = pred.pillar_points(pts)
    out = {"scan": scan.name, "kind": scan.kind, "grid": f"{pred.grid.nx}x{pred.grid.ny}",
           "length_m": round(pred.grid.nx * pred.grid.resolution, 3), "backend": backend, "repeats": repeats,
           **_stats(wall), "cpu_median_ms": round(1e3 * float(np.median(cpu)), 3),
           "points": int(scan.path.stat().st_size // 16), "points_in_grid": int(len(pts)),
           "points_in_pillars": int(pillars.counts.sum()), "pillars": int(len(pillars.counts))}
    for key in stages[0]:
        out[f"{key}_median_ms"] = round(1e3 * float(np.median([s[key] for s in stages])), 3)
    return out


def bench(checkpoint: str | Path | None = None, scans: Sequence[BenchScan] | None = None,
          grids: Sequence[float] = (24.0, 8.0), backends: Sequence[str] = ("torch", "onnx"), repeats: int = 30,
          warmup: int = 3, threads: int = 1, sim_frames: int = 2, seed: int = 0,
          workdir: str | Path | None = None) -> dict:
    """Time end-to-end mapping per (scan, grid, backend); returns {"results": [...], meta, targets}.

    checkpoint: a training checkpoint, or None for an untrained model of the default widths (same cost).
    scans: default = the real RELLIS-3D scan (when the fixtures exist) + `sim_frames` simulated OS1-64 scans.
    grids: square grid lengths [m] at the checkpoint's resolution (24 m = 160 x 160, 8 m = 53 x 53 at 0.15 m).
    threads: torch intra-op and onnxruntime intra-op threads (1 keeps the second core for the rest of the robot).
    """
    unknown = set(backends) - {"torch", "onnx"}
    if unknown:
        raise ValueError(f"unknown backends {sorted(unknown)}; choose from torch, onnx")
    checkpoint = None if checkpoint is None else Path(checkpoint)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, int(threads)))
    res = trained_resolution(checkpoint)
    with tempfile.TemporaryDirectory(prefix="gsat-bench-") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if scans is None:
            real = real_scan()
            scans = ([real] if real is not None else []) + (
                simulated_scans(work / "sim", sim_frames, seed) if sim_frames > 0 else [])
            if not scans:
                scans = [synthetic_bin(work, seed)]
        results = []
        try:
            for length in grids:
                grid = Grid.centered(float(length), float(length), res)
                for backend in backends:
                    if backend == "torch":
                        pred = torch_predictor(checkpoint, grid, seed)
                    else:
                        pred = onnx_predictor(checkpoint, grid, work, threads, seed)
                    for scan in scans:
                        with torch.inference_mode():
                            entry = time_scan(scan, pred, backend, repeats, warmup)
                        log.info("%s", entry)
                        results.append(entry)
        finally:
            torch.set_num_threads(previous_threads)
    return {
        "benchmark": "map",
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "threads": int(threads),
        "torch": torch.__version__,
        "onnxruntime": _version("onnxruntime"),
        "checkpoint": str(checkpoint) if checkpoint else "untrained (default widths)",
        "results": results,
        "targets_ms": dict(TARGETS_MS),
        "authors_ms": dict(AUTHORS_MS),
        "target_check": _target_check(results),
    }


def _version(module: str) -> str:
    try:
        return __import__(module).__version__
    except ImportError:
        return "absent"


def _target_check(results: list[dict]) -> dict:
    """Torch medians on the real scan against the targets: {grid: {median_ms, target_ms, met}}."""
    out = {}
    for r in results:
        if r["backend"] == "torch" and r["kind"] == "real" and r["grid"] in TARGETS_MS:
            out[r["grid"]] = {"median_ms": r["median_ms"], "target_ms": TARGETS_MS[r["grid"]],
                              "met": r["median_ms"] <= TARGETS_MS[r["grid"]]}
    return out


def flat_summary(result: dict) -> dict:
    """A flat JSON object of a `bench` result: `<scan>.<grid>.<backend>.<metric>` keys plus the meta values."""
    flat = {k: v for k, v in result.items() if not isinstance(v, (list, dict))}
    for r in result.get("results", []):
        prefix = f"{r['scan']}.{r['grid']}.{r['backend']}"
        for key, value in r.items():
            if key not in ("scan", "grid", "backend", "kind"):
                flat[f"{prefix}.{key}"] = value
    for grid, check in result.get("target_check", {}).items():
        flat[f"target.{grid}.met"] = check["met"]
    return flat


# ----------------------------------------------------------------------------- memory


def _circle_pose(k: int, radius: float = 4.0, step: float = 0.25) -> np.ndarray:
    """Pose k (4, 4) on a circle (so the world map's extent does not grow with the sequence length)."""
    a = step * k / radius
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(a + np.pi / 2), -np.sin(a + np.pi / 2)], [np.sin(a + np.pi / 2), np.cos(a + np.pi / 2)]]
    pose[:3, 3] = [radius * np.cos(a), radius * np.sin(a), 0.0]
    return pose


def _map_sequence(frames: int, out: str, length: float, bag_version: int) -> dict:
    """Stream `frames` synthetic scans through predict -> FusedMap -> MapBagWriter; peak memory figures."""
    torch.set_num_threads(1)
    from gsat.data.maps import MapBagWriter, save_map_npz, save_nav2_map
    from gsat.export import synthetic_scan
    from gsat.mapping import FusedMap, world_grid_for

    grid = Grid.centered(length, length, 0.15)
    pred = torch_predictor(None, grid)
    poses = np.stack([_circle_pose(k) for k in range(frames)])
    fused = FusedMap(world_grid_for(poses, grid))
    out_dir = Path(out)
    tracemalloc.start()
    rss0 = _rss_kib()
    bag = out_dir / ("maps.bag" if bag_version == 1 else "maps")
    with MapBagWriter(bag, bag_version) as writer, torch.inference_mode():
        for k in range(frames):
            points = synthetic_scan(seed=k % 7, n_ground=30_000)  # already levelled, sensor frame
            local = pred.predict(points)
            fused.add(local, poses[k])
            writer.add(local, 1_000_000_000 + k * 100_000_000, poses[k], points)
        world = fused.local_map()
        writer.add_world(world, 1_000_000_000 + frames * 100_000_000, np.asarray(fused.trajectory))
    save_map_npz(out_dir / "world.npz", world, {"trajectory": np.asarray(fused.trajectory)})
    save_nav2_map(out_dir / "world.png", out_dir / "world.yaml", world)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"frames": frames, "tracemalloc_peak_mib": round(peak / 2**20, 2),
            "rss_peak_mib": round(_peak_rss_kib() / 1024, 1), "rss_growth_mib": round((_rss_kib() - rss0) / 1024, 1),
            "bag_mib": round(sum(f.stat().st_size for f in bag.rglob("*") if f.is_file()) / 2**20
                             if bag.is_dir() else bag.stat().st_size / 2**20, 2)}


def _rss_kib() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def _peak_rss_kib() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def mapping_memory(frames: Sequence[int] = (25, 100), length: float = 8.0, bag_version: int = 2) -> dict:
    """Peak memory of streamed mapping for several sequence lengths, each in a fresh process: flat = streaming."""
    ctx = multiprocessing.get_context("spawn")
    runs = []
    with tempfile.TemporaryDirectory(prefix="gsat-mem-") as tmp:
        for n in frames:
            out = Path(tmp) / f"run_{n}"
            out.mkdir()
            with ctx.Pool(1) as pool:
                runs.append(pool.apply(_map_sequence, (int(n), str(out), float(length), int(bag_version))))
    first, last = runs[0], runs[-1]
    return {"runs": runs, "length_m": length,
            "rss_peak_ratio_last_first": round(last["rss_peak_mib"] / max(first["rss_peak_mib"], 1e-9), 3),
            "tracemalloc_peak_ratio_last_first": round(
                last["tracemalloc_peak_mib"] / max(first["tracemalloc_peak_mib"], 1e-9), 3)}


def main(argv: Sequence[str] | None = None) -> dict:
    """Command-line entry (benchmarks/bench_map.py): print the JSON, optionally write it (flat) to --json."""
    import argparse

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, help="training checkpoint (default: an untrained model)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sim-frames", type=int, default=2)
    ap.add_argument("--grids", type=float, nargs="+", default=[24.0, 8.0], help="grid lengths [m]")
    ap.add_argument("--backends", nargs="+", default=["torch", "onnx"])
    ap.add_argument("--memory", action="store_true", help="also measure peak memory over sequence lengths")
    ap.add_argument("--json", type=Path, help="write the flat JSON object here")
    args = ap.parse_args(argv)
    result = bench(args.checkpoint, grids=args.grids, backends=args.backends, repeats=args.repeats,
                   threads=args.threads, sim_frames=args.sim_frames)
    if args.memory:
        result["memory"] = mapping_memory()
    print(json.dumps(result, indent=1))
    if args.json:
        from gsat.data.kitti import atomic_write_text

        flat = flat_summary(result)
        if args.memory:
            for run in result["memory"]["runs"]:
                for key, value in run.items():
                    flat[f"memory.{run['frames']}.{key}"] = value
        atomic_write_text(args.json, json.dumps(flat, indent=1) + "\n")
    return result
