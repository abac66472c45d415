"""Training throughput (samples/s) on a 160 x 160 grid (24 m at 0.15 m), batch 12, ~60k-point scans; JSON out.

Measures the training pass exactly as `gsat train` runs it: data loading (in the main process on <= 2
cores) reading the sample cache, augmentation (flip, yaw, RANSAC pitch), pillarization, rasterising G,
collation, forward, joint loss, backward and the Adam step. Also reported: the hypersphere pass and
validation per sample, the per-stage cost of one sample's data path, and one model step without data
loading.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def build_cache(root: Path, frames: int, points: int, cfg) -> Path:
    """A synthetic drive (flat ground, boxes) of `frames` scans with `points` points each, prepared into a cache."""
    from gsat.bev import Grid
    from gsat.data.dataset import synthetic_drive
    from gsat.data.ontology import Ontology
    from gsat.data.prepare import prepare
    from gsat.supervision import supervision_params

    synthetic_drive(root / "data", "00", frames=frames, points=points, extent=17.0, boxes=40, seed=0)
    grid = Grid.centered(cfg.grid.length_x, cfg.grid.length_y, cfg.grid.resolution)
    prepare(root / "data", ["00"], root / "cache", grid, (cfg.grid.z_min, cfg.grid.z_max),
            supervision_params(cfg.supervision), Ontology(), progress=False)
    return root / "cache"


def stage_times(cache: Path, cfg, reps: int) -> dict:
    """Median milliseconds per sample of each data stage (load, augment, pillarize, rasterise G)."""
    from gsat.augment import augment, augment_params
    from gsat.bev import pillarize
    from gsat.data.dataset import model_grid
    from gsat.data.samples import list_cached
    from gsat.supervision import supervision_grid

    files = list_cached(cache, ["00"])
    grid = model_grid(cfg)
    ap = augment_params(cfg.augment)
    rng = np.random.default_rng(0)
    out = {"load": [], "augment": [], "pillarize": [], "supervision": []}
    for k in range(reps):
        t0 = time.perf_counter()
        with np.load(files[k % len(files)]) as z:
            pts, traj, tau = z["points"], z["traj"], z["tau"]
        t1 = time.perf_counter()
        pts, traj, _ = augment(pts, traj, rng, ap)
        t2 = time.perf_counter()
        pil = pillarize(pts, grid, cfg.grid.z_min, cfg.grid.z_max, cfg.pillars.max_points, rng)
        t3 = time.perf_counter()
        supervision_grid(traj, tau, grid)
        t4 = time.perf_counter()
        for key, dt in zip(out, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            dt_ms = 1e3 * dt
            out[key].append(dt_ms)
    res = {f"{k}_ms": float(np.median(v)) for k, v in out.items()}
    res["points_per_scan"] = int(len(pts))
    res["pillars_per_scan"] = int(len(pil.counts))
    return res


def model_step_time(cache: Path, cfg, steps: int) -> dict:
    """Seconds per training step of the model alone (one pre-collated batch, no data loading)."""
    from gsat.batching import collate_items
    from gsat.data.dataset import SampleDataset, model_grid, sample_params
    from gsat.hypersphere import Hypersphere
    from gsat.losses import loss_params
    from gsat.model import build_model
    from gsat.train import forward_loss, freeze_feature_bn

    grid = model_grid(cfg)
    ds = SampleDataset(cache, ["00"], sample_params(cfg, grid, train=True, labels=False))
    batch = collate_items([ds[(0, i % len(ds))] for i in range(cfg.train.batch_size)])
    net = build_model(cfg.model, grid.nx, grid.ny).to(memory_format=torch.channels_last)  # as train() does
    opt = torch.optim.Adam(net.parameters(), lr=cfg.train.lr)
    sphere = Hypersphere(cfg.model.latent_dim)
    sphere.update_center(torch.zeros(cfg.model.latent_dim), 0)
    sphere.update_radius(0.5)
    lp = loss_params(cfg.loss)
    net.train()
    if cfg.train.frozen_bn:  # as train_epoch runs it
        freeze_feature_bn(net)
    times = []
    for _ in range(steps + 2):
        t0 = time.perf_counter()
        _, lb = forward_loss(net, batch, sphere, lp, cfg.hypersphere.eval_split, cfg.hypersphere.eval_split_backbone)
        opt.zero_grad(set_to_none=True)
        lb.total.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    t = float(np.median(times[2:]))
    return {"step_s": t, "samples_per_s": cfg.train.batch_size / t, "pillars_per_batch": int(len(batch.counts))}


def main() -> None:
    """Run the benchmark and print (and optionally write) one JSON object."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=72, help="scans in the synthetic training sequence")
    ap.add_argument("--points", type=int, default=60_000, help="points per scan")
    ap.add_argument("--epochs", type=int, default=4, help="timed epochs (after a warm-up epoch)")
    ap.add_argument("--workers", type=int, default=None, help="DataLoader workers (default: train.workers)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: train.threads)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override")
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args()

    from gsat.config import Config, apply_overrides
    from gsat.data.dataset import set_blas_threads
    from gsat.train import data_workers, intra_op_threads, read_metrics, retain_freed_memory, train

    cfg = Config()
    cfg.grid.length_x = cfg.grid.length_y = 24.0  # 160 x 160 cells at 0.15 m
    apply_overrides(cfg, args.set)
    if args.workers is not None:
        cfg.train.workers = args.workers
    if args.threads is not None:
        cfg.train.threads = args.threads
    threads = intra_op_threads(cfg.train.threads, cfg.train.workers, torch.device("cpu"))
    with tempfile.TemporaryDirectory(prefix="gsat-bench-") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        cache = build_cache(root, args.frames, args.points, cfg)
        prep_s = time.perf_counter() - t0
        retain_freed_memory()  # as train() does on CPU, so that the stage and model timings match it
        default_threads, blas = torch.get_num_threads(), set_blas_threads(1)  # as train() runs them
        torch.set_num_threads(threads)
        stages = stage_times(cache, cfg, 24)
        model = model_step_time(cache, cfg, 5)
        torch.set_num_threads(default_threads)
        if blas is not None:
            set_blas_threads(blas)
        t0 = time.perf_counter()
        train(cache, ["00"], ["00"], root / "run", cfg, device="cpu", epochs=1 + args.epochs, progress=False)
        wall = time.perf_counter() - t0
        rows = read_metrics(root / "run")[1:]  # drop the warm-up epoch (worker start, allocator warm-up)
    train_sps = [r["train_samples_per_s"] for r in rows]
    n = args.frames
    result = {
        "benchmark": "train",
        "grid": [160, 160],
        "batch_size": cfg.train.batch_size,
        "samples_per_epoch": n,
        "workers": data_workers(cfg.train.workers, "cpu"),
        "threads": threads,
        "cpus": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "prepare_s": prep_s,
        "data_stages_ms_per_sample": stages,
        "model_only": model,
        "train_samples_per_s": float(np.median(train_sps)),
        "train_samples_per_s_epochs": train_sps,
        "sphere_pass_ms_per_sample": float(np.median([1e3 * r["time_sphere_s"] / n for r in rows])),
        "validation_ms_per_sample": float(np.median([1e3 * r["time_val_s"] / n for r in rows])),
        "epoch_samples_per_s_incl_sphere_and_val": float(np.median(
            [n / (r["time_sphere_s"] + r["time_train_s"] + r["time_val_s"]) for r in rows])),
        "total_wall_s": wall,
        "target_samples_per_s": 30.0,
        "authors_samples_per_s": 5.4,
    }
    result["meets_target"] = result["train_samples_per_s"] >= result["target_samples_per_s"]
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
