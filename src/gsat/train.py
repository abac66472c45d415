"""GSAT training (paper Sec. III-C, IV-A), readable top to bottom: `gsat train`.

    cache <- prepare(data)                        (unless --data already is a cache)
    for epoch:
        hypersphere pass (NON-augmented training set, eval mode, no grad):
            every k epochs: centre o = mean positive latent; every epoch: r = EMA of the mean positive distance
        train: augmented samples -> net -> gsat_loss(latent, tau, recon, q, G, occupied, o, r) -> Adam step
        validate (eval mode, no augmentation): losses, and when labels exist precision/recall/F1/AUROC of the
            split (d <= r) and of the tau head (tau >= 0.5)
        RUN/metrics.jsonl += one line; RUN/last.pt; RUN/best.pt when the `train.select` F1 (or loss) improved
    train.average_epochs = N > 0: the mean of the last N end-of-epoch weights, BN recalibrated, a fresh
        hypersphere (centre, radius = mean positive distance, unit-radius rescale), validated -> RUN/average.pt

Run directory: config.yaml (the exact config), metrics.jsonl (one JSON object per epoch), last.pt,
best.pt (checkpoint dict: model, optimizer, scheduler, scaler, epoch, hypersphere (centre, radius), RNG
states, config, version, grid). `resume=True` continues from last.pt and ends with the same weights as
an uninterrupted run: every sample is drawn from (seed, epoch, index), the global torch generator (dropout)
is reseeded from (seed, epoch, rank) at each epoch, and the loaders never touch the global generator.

Distributed: launched by `torchrun` (env RANK / WORLD_SIZE / LOCAL_RANK), one process per device; DDP,
a DistributedSampler (set_epoch every epoch) per rank with `batch_size` samples per step, hypersphere
statistics summed over ranks, validation and all file I/O on rank 0. AMP (autocast fp16 + GradScaler)
on CUDA only.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler

from gsat import __version__, usable_cores
from gsat.batching import Batch, cell_values, collate_items
from gsat.config import (
    Config,
    ConfigError,
    config_from_dict,
    config_to_dict,
    dump_yaml,
    with_former_defaults,
)
from gsat.data.dataset import (
    EpochSampler,
    SampleDataset,
    ensure_cache,
    grid_from_dict,
    model_grid,
    sample_params,
    set_blas_threads,
    worker_init,
)
from gsat.data.frame import DataError
from gsat.data.kitti import atomic_write_text
from gsat.data.ontology import load_ontology
from gsat.evaluate import (
    add_platform,
    add_semantic,
    dense,
    eval_window,
    json_ready,
    latent_distance_to,
    result_with_rates,
)
from gsat.hypersphere import Hypersphere, SphereStats, hypersphere_params, latent_distance, rescale_latent
from gsat.losses import LossParams, gsat_loss, loss_params
from gsat.metrics import BinaryAccumulator
from gsat.model import GSATNet, build_model
from gsat.weight_average import WeightAverage

log = logging.getLogger(__name__)

CONFIG_FILE, METRICS_FILE, LAST, BEST, AVERAGE = "config.yaml", "metrics.jsonl", "last.pt", "best.pt", "average.pt"
TERMS = ("loss", "anom", "recon", "reg")
RUNTIME_KEYS = ("workers", "device", "epochs")  # train settings that --resume takes from the caller


def _comparable(cfg: Config) -> dict:
    values = config_to_dict(cfg)
    values["train"] = {k: v for k, v in values["train"].items() if k not in RUNTIME_KEYS}
    return values


# ----------------------------------------------------------------------------- devices and processes


@dataclass(frozen=True)
class DistInfo:
    """This process's place in a (torchrun) job; world 1 when not distributed."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """True on the process that writes files."""
        return self.rank == 0


def resolve_device(name: str = "auto", local_rank: int = 0) -> torch.device:
    """torch.device of 'auto' | 'cpu' | 'cuda' | 'cuda:N' (auto: CUDA when available; cuda = cuda:LOCAL_RANK)."""
    name = (name or "auto").strip().lower()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    try:
        dev = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N") from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {name}: CUDA is not available on this machine (use --device cpu)")
        if (dev.index or 0) >= torch.cuda.device_count():
            raise ConfigError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type != "cpu":
        raise ConfigError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N")
    return dev


def init_distributed(device_name: str) -> tuple[DistInfo, torch.device]:
    """Join the torchrun process group when WORLD_SIZE > 1 (NCCL on CUDA, gloo on CPU); this rank's device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    info = DistInfo(int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0")))
    device = resolve_device(device_name, info.local_rank)
    if world > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return info, device


def data_workers(workers: int, device: torch.device | str | None = None) -> int:
    """DataLoader workers: `workers` when >= 0; else none on a CPU-only run with <= 2 cores, half the cores (1-8).

    Measured on 2 cores, 160 x 160 grid, compact batches: the data path costs ~11 ms per sample and the
    model ~24 ms per sample on 2 threads, so loading in the main process with both cores computing
    trained at 29.5 samples/s, 1 worker + 1 thread at 25.3, 1 worker + 2 threads at 25.0 (the worker
    and the OpenMP threads stall each other); re-measured with the faster step: 28.6-30.0 against 23.4-26.1
    for 1 worker + 2 threads in alternating runs. With an accelerator or more cores, workers pay off.
    """
    if workers >= 0:
        return workers
    cores = usable_cores()
    if cores <= 2 and (device is None or torch.device(device).type == "cpu"):
        return 0
    return min(8, max(1, cores // 2))


def intra_op_threads(threads: int, workers: int, device: torch.device) -> int:
    """torch threads for training: `threads` when > 0; on CPU by default the cores the data workers leave free.

    On a small CPU, intra-op threads competing with busy data workers stall each other's OpenMP
    barriers (measured on 2 cores: 2 threads + 2 workers ran 3x slower than 1 thread + 2 workers).
    Returns 0 for "leave torch's setting".
    """
    if threads > 0:
        return threads
    if device.type != "cpu":
        return 0
    return max(1, usable_cores() - data_workers(workers, device))


_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # glibc mallopt parameters (malloc.h)


def retain_freed_memory() -> bool:
    """Keep freed blocks in the process heap (glibc): a big tensor then reuses memory instead of page-faulting.

    By default glibc serves blocks over 32 MiB with fresh mmap pages and unmaps them when freed, so every
    (B*nx*ny, 32) map of a 160 x 160 batch (39 MB) is faulted in anew: 13 ms per allocation against 1.5 ms
    reused (measured here); about 8 % of a CPU training step. Process-wide; the heap then stays at its peak
    (~1 GB for bench_train). True if applied (Linux with glibc), False elsewhere.
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    limit = 2**31 - 1  # mallopt takes an int
    return bool(mallopt(_M_MMAP_THRESHOLD, limit) and mallopt(_M_TRIM_THRESHOLD, limit)
                and mallopt(_M_TOP_PAD, 64 << 20))


@contextlib.contextmanager
def compute_threads(threads: int, workers: int, device: torch.device):
    """Within the block: torch intra-op threads per `intra_op_threads` and single-threaded BLAS (restored after)."""
    before, n = torch.get_num_threads(), intra_op_threads(threads, workers, device)
    blas = set_blas_threads(1)
    if n:
        torch.set_num_threads(n)
    try:
        yield n or before
    finally:
        torch.set_num_threads(before)
        if blas is not None:
            set_blas_threads(blas)


def epoch_seed(seed: int, epoch: int, rank: int = 0) -> int:
    """Seed of the global torch generator (dropout) for one epoch of one rank."""
    return int(np.random.SeedSequence([seed, epoch, rank]).generate_state(1, np.uint64)[0] >> 1)


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op when not distributed)."""
    if info.world > 1:
        dist.barrier()


def all_sum(values: list[float], info: DistInfo, device: torch.device) -> list[float]:
    """Element-wise sum of a list of numbers over ranks."""
    if info.world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device if device.type == "cuda" else "cpu")
    dist.all_reduce(t)
    return t.cpu().tolist()


# ----------------------------------------------------------------------------- checkpoints


def atomic_torch_save(obj: dict, path: Path) -> None:
    """torch.save to a temporary file beside `path`, then os.replace (readers never see half a file)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: Path) -> dict:
    """A gsat checkpoint (CPU tensors; plain tensors and containers only, weights_only)."""
    from gsat.data.torchfile import read_torch_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint (train one with `gsat train --out RUN`)")
    ckpt = read_torch_file(path, "gsat checkpoint")
    if not isinstance(ckpt, dict):
        raise DataError(f"{path}: not a gsat checkpoint (a {type(ckpt).__name__}, not a dict)")
    missing = {"model", "hypersphere", "config", "grid", "epoch"} - set(ckpt)
    if missing:
        raise DataError(f"{path}: not a gsat checkpoint (lacks {', '.join(sorted(missing))})")
    if isinstance(ckpt["config"], dict):
        ckpt["config"] = with_former_defaults(ckpt["config"])
    return ckpt


def numpy_rng_state() -> dict:
    """numpy's legacy global generator state as plain values (loadable with weights_only)."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 (third-party code may use it)
    return {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "gauss": float(gauss)}


def set_numpy_rng_state(state: dict) -> None:
    """Restore `numpy_rng_state()` output."""
    legacy = (state["name"], state["keys"].numpy().astype(np.uint32), state["pos"], state["has_gauss"], state["gauss"])
    np.random.set_state(legacy)  # noqa: NPY002


def make_checkpoint(net: GSATNet, optimizer, scaler, sphere: Hypersphere, epoch: int, cfg: Config, grid,
                    best: dict, metrics: dict, average: dict | None = None) -> dict:
    """Everything needed to resume or to evaluate: model, optimizer, scaler, epoch, hypersphere, RNG, config."""
    return {
        "model": net.state_dict(),
        "optimizer": None if optimizer is None else optimizer.state_dict(),  # None: not a point to resume from
        "scheduler": None,  # constant learning rate (paper)
        "scaler": scaler.state_dict() if scaler is not None and scaler.is_enabled() else None,
        "epoch": int(epoch),  # 0-based index of the last completed epoch
        "hypersphere": sphere.state_dict(),
        "center": None if sphere.center is None else sphere.center.clone(),  # (L,) of these weights
        "radius": sphere.radius,
        "sphere_after_epoch": True,  # centre and radius estimated after this epoch (for the next one)
        "rng": {"torch": torch.get_rng_state(), "numpy": numpy_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
        "config": config_to_dict(cfg),
        "version": __version__,
        "grid": asdict(grid),
        "best": dict(best),
        "metrics": dict(metrics),
        "average": average,  # WeightAverage.state_dict() while train.average_epochs averages, else None
    }


def model_from_checkpoint(ckpt: dict, device: torch.device | str = "cpu") -> tuple[GSATNet, Hypersphere]:
    """The network (eval mode, on device) and hypersphere of a checkpoint."""
    cfg = config_from_dict(ckpt["config"], "checkpoint config")
    grid = grid_from_dict(ckpt["grid"])
    net = build_model(cfg.model, grid.nx, grid.ny)
    net.load_state_dict(ckpt["model"])
    sphere = Hypersphere.from_params(hypersphere_params(cfg.hypersphere), cfg.model.latent_dim)
    sphere.load_state_dict(ckpt["hypersphere"])
    if not sphere.ready:
        raise DataError("checkpoint holds no hypersphere centre/radius (was training interrupted in epoch 0?)")
    return net.to(device).eval(), sphere


def read_metrics(run: Path) -> list[dict]:
    """The epoch records of RUN/metrics.jsonl (empty when absent)."""
    path = Path(run) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ----------------------------------------------------------------------------- passes


def make_loader(dataset: SampleDataset, sampler, batch_size: int, workers: int, device: torch.device,
                collate_fn=collate_items, persistent: bool = True) -> DataLoader:
    """DataLoader of BatchItems -> Batch: persistent workers, pinned memory on CUDA, its own generator."""
    return DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, collate_fn=collate_fn,
        pin_memory=device.type == "cuda", persistent_workers=persistent and workers > 0,
        prefetch_factor=2 if workers else None,
        generator=torch.Generator(),  # worker base seeds never consume the global generator (resume-exact)
        worker_init_fn=worker_init,
    )


def eval_mode_distance(head, q: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """Distances (N,) to the centre of the latents the head gives q (N, D) in eval mode (no grad, mode restored)."""
    encoder = head.encoder  # q -> z only: the branches are not needed for the split
    was_training = encoder.training
    with torch.no_grad():
        encoder.eval()
        z = encoder(q.detach())  # (N, L) BN running statistics, no dropout
        encoder.train(was_training)
    return latent_distance(z.float(), center)


def forward_loss(net, batch: Batch, sphere: Hypersphere, lp: LossParams, eval_split: bool = False,
                 eval_backbone: bool = False):
    """One forward pass and the joint loss: collate -> net -> G at the head's cells -> gsat_loss.

    `eval_split`: split the unlabeled cells (eq. 9) by the eval-mode head's latents of the same q, the
    latents the centre and radius were estimated from, rather than by the training-mode ones;
    `eval_backbone`: and of the eval-mode backbone's q of the same batch, i.e. by the network as it maps.
    """
    inner = net.module if isinstance(net, torch.nn.parallel.DistributedDataParallel) else net
    split_eval = eval_split and net.training and sphere.ready
    out = net(batch.features, batch.coords, batch.counts, batch.batch_size, lp.include_empty,
              recon_where=batch.supervision >= 0,  # eq. 11 reads the positives only: reconstruct just those
              eval_features=split_eval and eval_backbone and inner.backbone.training)  # frozen BN: q is eval q
    target = cell_values(batch.supervision, out.cells)  # (N,) G at the cells, -1 = unlabeled
    split = None
    if out.latent_eval is not None:  # the whole network in eval mode
        split = latent_distance(out.latent_eval.float(), sphere.center)
    elif split_eval:  # the eval-mode head on this forward's q (with frozen BN: the eval-mode q itself)
        split = eval_mode_distance(inner.head, out.q, sphere.center)
    return out, gsat_loss(out.latent, out.tau, out.recon, out.q, target, out.occupied, sphere.center, sphere.radius, lp,
                          split_distance=split, recon_rows=out.recon_rows)


@torch.no_grad()
def calibrate_batch_norm(net: GSATNet, loader: DataLoader, include_empty: bool, device: torch.device,
                         info: DistInfo) -> None:
    """Set every BN layer's running statistics to the averages over one pass of `loader` (train mode, no grad).

    Before epoch 0 the running statistics are the initial (0, 1), so the eval-mode centre and radius
    passes would see latents the training-mode network never produces. Weights are not touched.
    """
    bns = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average over the pass
    net.train()
    for batch in loader:
        batch = batch.to(device, non_blocking=True)
        net(batch.features, batch.coords, batch.counts, batch.batch_size, include_empty,
            recon_where=batch.supervision >= 0)  # as training runs the reconstruction branch
    for m, momentum in zip(bns, momenta, strict=True):
        m.momentum = momentum
        if info.world > 1:
            for buf in (m.running_mean, m.running_var):
                dist.all_reduce(buf)
                buf /= info.world
    net.eval()


@torch.no_grad()
def hypersphere_pass(net: GSATNet, loader: DataLoader, sphere: Hypersphere, epoch: int, include_empty: bool,
                     device: torch.device, info: DistInfo) -> bool:
    """Update o (when due) and r from the positive latents of the NON-augmented training set; True if o changed.

    One forward pass, the head on the positive cells only: their latents (a few hundred x L floats per
    sample) are kept, so the mean distance to a new centre needs no second pass. Statistics are summed
    over ranks.
    """
    net.eval()
    latents = []
    for batch in loader:
        batch = batch.to(device, non_blocking=True)
        q_map = net.feature_map(batch.features, batch.coords, batch.counts, batch.batch_size)  # (B, D, nx, ny)
        if include_empty:  # every visited cell
            cells = torch.nonzero(batch.supervision >= 0)  # (N_pos, 3) [b, ix, iy]
        else:  # visited cells that hold points, as in training
            cells = batch.coords[cell_values(batch.supervision, batch.coords) >= 0]  # (N_pos, 3)
        z, _, _ = net.head(net.gather_cells(q_map, cells))  # eval mode: per-cell, the same as on all cells
        latents.append(z.float())
    z = torch.cat(latents) if latents else torch.zeros(0, sphere.latent_dim, device=device)  # (N_pos, L)
    new_center = sphere.center_due(epoch)
    if new_center:
        stats = SphereStats(sphere.latent_dim)
        stats.add(z)
        try:
            mean = stats.all_reduce().mean_latent()
        except ValueError as exc:  # every rank sees the same reduced count
            raise DataError("the training samples hold no positive cells (no occupied cell under the robot's "
                            "footprint in any supervision window): the drives are too short for "
                            "supervision.future_window, or their poses do not move") from exc
        sphere.update_center(mean, epoch)
    stats = SphereStats(sphere.latent_dim)
    stats.add(z, sphere.center)
    sphere.update_radius(stats.all_reduce().mean_distance())
    return new_center


def freeze_feature_bn(net) -> None:
    """Put the pillar encoder, backbone and neck in eval mode (BN running statistics, `train.frozen_bn`)."""
    inner = net.module if isinstance(net, torch.nn.parallel.DistributedDataParallel) else net
    for part in (inner.pillar_encoder, inner.backbone, inner.neck):
        part.eval()


def train_epoch(net, loader: DataLoader, optimizer, scaler, sphere: Hypersphere, lp: LossParams, device, amp: bool,
                bar_desc: str, progress: bool, eval_split: bool = False, eval_backbone: bool = False,
                frozen_bn: bool = False) -> dict:
    """One pass over the augmented training set; mean loss terms (per batch) and set sizes (summed)."""
    from tqdm import tqdm

    net.train()
    if frozen_bn:
        freeze_feature_bn(net)
    sums = dict.fromkeys(TERMS, 0.0) | {"n_pos": 0, "n_normal": 0, "n_anom": 0, "n_unlabeled": 0, "batches": 0,
                                         "samples": 0}
    bar = tqdm(loader, desc=bar_desc, unit="batch", leave=False, disable=None if progress else True)
    for batch in bar:
        batch = batch.to(device, non_blocking=True)
        with torch.autocast(device.type, dtype=torch.float16, enabled=amp):
            _, lb = forward_loss(net, batch, sphere, lp, eval_split, eval_backbone)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(lb.total).backward()
        scaler.step(optimizer)
        scaler.update()
        row = {"loss": lb.total.detach().item(), "anom": lb.anom.item(), "recon": lb.recon.item(),
               "reg": lb.reg.item(), "n_pos": lb.n_pos, "n_normal": lb.n_normal, "n_anom": lb.n_anom,
               "n_unlabeled": lb.n_unlabeled}
        if not math.isfinite(row["loss"]):
            raise FloatingPointError(f"{bar_desc}: the loss became {row['loss']}; lower train.lr or check the data")
        for k in sums:
            sums[k] += row.get(k, 0)
        sums["batches"] += 1
        sums["samples"] += batch.batch_size
        unl = max(row["n_unlabeled"], 1)
        bar.set_postfix(loss=f"{row['loss']:.4f}", anom=f"{row['anom']:.3f}", rec=f"{row['recon']:.3f}",
                        reg=f"{row['reg']:.4f}", r=f"{sphere.radius:.3f}", normal=f"{row['n_normal'] / unl:.2f}",
                        anomal=f"{row['n_anom'] / unl:.2f}", refresh=False)
    return sums


SELECTION_KEYS = {"f1": "val_f1", "tau_f1": "val_tau_f1", "min_f1": "val_min_f1"}  # train.select -> best["metric"]
BASE_RATE_MARGIN = 0.005  # min_f1: an output's precision must beat the traversable share of the cells by this


def informative_f1(res: dict, margin: float = BASE_RATE_MARGIN) -> float:
    """An output's F1 (`BinaryAccumulator.result()`), or 0 when its precision does not beat the base rate.

    Calling every cell traversable scores precision = the traversable share and recall 1, an F1 that can
    beat a working output's (0.88 at a 78 % share); such an output carries no information.
    """
    n = res["tp"] + res["fp"] + res["fn"] + res["tn"]
    base = (res["tp"] + res["fn"]) / n if n else 0.0
    return float(res["f1"]) if res["precision"] > base + margin else 0.0


def selection_score(metrics: dict, select: str) -> float | None:
    """The validation score that picks best.pt (`train.select`); None when the epoch has no labelled F1."""
    if "val_f1" not in metrics:
        return None
    return metrics[SELECTION_KEYS[select]]


@torch.no_grad()
def validate(net, loader: DataLoader, sphere: Hypersphere, lp: LossParams, device, window,
             tau_threshold: float = 0.5) -> dict:
    """Validation losses and, when every sample has BEV labels, precision/recall/F1/AUROC inside the window.

    `val_precision/recall/f1/auroc` score the hypersphere split (d <= r, the paper's protocol);
    `val_tau_precision/recall/f1/auroc` score the traversability head (tau >= `tau_threshold`, what maps
    use; AUROC of 1 - tau) against the same labels and cells.
    """
    net.eval()
    sums = dict.fromkeys(TERMS, 0.0)
    n_batches, labelled = 0, True
    acc, acc_tau = BinaryAccumulator(), BinaryAccumulator()
    center = sphere.center.to(device)
    for batch in loader:
        batch = batch.to(device, non_blocking=True)
        out, lb = forward_loss(net, batch, sphere, lp)
        for k, v in zip(TERMS, (lb.total, lb.anom, lb.recon, lb.reg), strict=True):
            sums[k] += v.item()
        n_batches += 1
        if batch.labels is None:
            labelled = False
            continue
        shape = (batch.batch_size, net.nx, net.ny)
        occupied = out.occupied  # the head's cells that hold points (empty cells are unknown)
        labels = batch.labels.cpu().numpy()
        cells = out.cells[occupied]  # (N_occ, 3)
        d = dense(latent_distance_to(out.latent[occupied], center), cells, shape)
        add_semantic(acc, d, float(sphere.radius), labels, window)
        tau = dense(out.tau[occupied].float(), cells, shape)
        add_platform(acc_tau, tau, labels[:, window.sx, window.sy], window, tau_threshold)
    out = {f"val_{k}": v / max(n_batches, 1) for k, v in sums.items()}
    if labelled and n_batches:
        res = result_with_rates(acc)
        out.update({f"val_{k}": res[k] for k in ("precision", "recall", "f1", "auroc", "cells")})
        res_tau = acc_tau.result()
        out.update({f"val_tau_{k}": res_tau[k] for k in ("precision", "recall", "f1", "auroc")})
        # the smaller F1 of the two outputs; an output no better than "everything traversable" counts 0
        out["val_min_f1"] = min(informative_f1(res), informative_f1(res_tau))
    return out


def write_average(net: GSATNet, averager: WeightAverage, plain_loader: DataLoader, val_loader: DataLoader | None,
                  cfg: Config, grid, best: dict, lp: LossParams, window, dev: torch.device, info: DistInfo,
                  run: Path) -> dict:
    """RUN/average.pt: the averaged weights, BN recalibrated, a fresh hypersphere, validated; its metrics.

    The centre is the mean positive latent of the averaged network and the radius the mean positive
    distance to it (no EMA: there is no earlier radius of these weights), then rescaled to 1 like every
    epoch's. Every rank computes it (BN and hypersphere statistics are reduced); rank 0 validates and writes.
    """
    t0 = time.perf_counter()
    avg_net = averager.averaged_copy(net)
    calibrate_batch_norm(avg_net, plain_loader, lp.include_empty, dev, info)
    sphere = Hypersphere.from_params(hypersphere_params(cfg.hypersphere), cfg.model.latent_dim)
    epoch = cfg.train.epochs - 1  # the checkpoint stands for the end of training
    hypersphere_pass(avg_net, plain_loader, sphere, epoch + 1, lp.include_empty, dev, info)
    radius_raw = float(sphere.radius)
    if cfg.hypersphere.unit_radius:
        rescale_latent(avg_net.head, sphere)
    metrics = {"epoch": epoch, "averaged_epochs": list(averager.epochs), "radius": float(sphere.radius),
               "radius_raw": radius_raw, "center_norm": float(sphere.center.norm())}
    if info.main:
        if val_loader is not None:
            metrics.update(validate(avg_net, val_loader, sphere, lp, dev, window, cfg.evaluation.tau_threshold))
        metrics["time_average_s"] = time.perf_counter() - t0
        state = make_checkpoint(avg_net, None, None, sphere, epoch, cfg, grid, best, metrics,
                                {"epochs": averager.epochs})  # the mean is the model itself
        atomic_torch_save(state, run / AVERAGE)
        log.info("average of epochs %s: r %.4f (raw)%s -> %s", ",".join(str(e + 1) for e in averager.epochs),
                 radius_raw, f"  val F1 {metrics['val_f1']:.4f} (tau head {metrics['val_tau_f1']:.4f})"
                 if "val_f1" in metrics else "", run / AVERAGE)
    return metrics


# ----------------------------------------------------------------------------- training


def train(
    data: str | Path,
    train_seqs: list[str],
    val_seqs: list[str],
    out: str | Path,
    cfg: Config | None = None,
    device: str | None = None,
    seed: int | None = None,
    resume: bool = False,
    epochs: int | None = None,
    progress: bool = True,
) -> dict:
    """Train GSAT on cached (or folder) sequences into the run directory `out`; returns a summary dict."""
    run = Path(out)
    cfg = cfg or Config()
    started_group = not dist.is_initialized()
    info, dev = init_distributed(device or cfg.train.device)
    started_group = started_group and dist.is_initialized()
    ckpt = None
    if resume and not (run / LAST).is_file():
        log.warning("--resume: %s does not exist (killed before the first epoch ended?); starting afresh", run / LAST)
    elif resume:
        ckpt = load_checkpoint(run / LAST)  # every rank reads it
        stored = config_from_dict(ckpt["config"], f"{run / LAST} config")
        for key in RUNTIME_KEYS:  # may change between the interrupted run and its resumption
            setattr(stored.train, key, getattr(cfg.train, key))
        if _comparable(stored) != _comparable(cfg):
            log.warning("--resume: using the configuration stored in %s, not the one given", run / LAST)
        cfg = stored
    if seed is not None:
        if ckpt is not None and seed != cfg.train.seed:
            raise ConfigError(f"--resume with --seed {seed}, but {run / LAST} was trained with seed {cfg.train.seed}")
        cfg.train.seed = int(seed)
    if epochs is not None:
        cfg.train.epochs = int(epochs)
    if device is not None:
        cfg.train.device = device
    tc = cfg.train
    if dev.type == "cpu":
        retain_freed_memory()
    with compute_threads(tc.threads, tc.workers, dev):
        summary = train_loop(data, train_seqs, val_seqs, run, cfg, info, dev, ckpt, progress)
    if started_group:
        dist.destroy_process_group()
    return summary


def train_loop(data, train_seqs, val_seqs, run: Path, cfg: Config, info: DistInfo, dev: torch.device,
               ckpt: dict | None, progress: bool) -> dict:
    """The body of `train` once the configuration, process group and device are settled."""
    tc = cfg.train
    amp = tc.amp and dev.type == "cuda"
    if info.main:
        run.mkdir(parents=True, exist_ok=True)

    # data: a cache (prepared by rank 0 when --data is a folder dataset), three views of it
    train_seqs, val_seqs = list(train_seqs), list(val_seqs)
    if not train_seqs:
        raise ConfigError("no training sequences given (--train-seqs A,B)")
    if info.main:
        cache = ensure_cache(Path(data), train_seqs + val_seqs, run / "cache", cfg, progress)
    barrier(info)
    if not info.main:  # prepared by rank 0 by now: only checked here
        cache = ensure_cache(Path(data), train_seqs + val_seqs, run / "cache", cfg, False)
    grid = model_grid(cfg)
    ontology = load_ontology(cfg.data.ontology)
    train_set = SampleDataset(cache, train_seqs, sample_params(cfg, grid, train=True, labels=False), ontology)
    plain_set = SampleDataset(cache, train_seqs, sample_params(cfg, grid, train=False, labels=False), ontology)
    sampler = EpochSampler(DistributedSampler(train_set, num_replicas=info.world, rank=info.rank, shuffle=True,
                                              seed=tc.seed, drop_last=False))
    workers = data_workers(tc.workers, dev)
    train_loader = make_loader(train_set, sampler, tc.batch_size, workers, dev)
    plain_loader = make_loader(plain_set, range(info.rank, len(plain_set), info.world), tc.batch_size, workers, dev)
    val_loader = None
    if val_seqs and info.main:
        val_set = SampleDataset(cache, val_seqs, sample_params(cfg, grid, train=False, labels=True), ontology)
        val_loader = make_loader(val_set, range(len(val_set)), tc.batch_size, workers, dev)
    ev = cfg.evaluation
    window = eval_window(grid, ev.length_x, ev.length_y, ev.resolution, strict=False)

    # model, optimiser, hypersphere (restored on --resume)
    torch.manual_seed(tc.seed)  # identical initial weights on every rank
    net = build_model(cfg.model, grid.nx, grid.ny).to(dev, memory_format=torch.channels_last)  # NHWC convs
    if tc.optimizer.lower() != "adam":
        raise ConfigError(f"train.optimizer {tc.optimizer!r}: only 'adam' is implemented (paper)")
    optimizer = torch.optim.Adam(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    sphere = Hypersphere.from_params(hypersphere_params(cfg.hypersphere), cfg.model.latent_dim)
    lp = loss_params(cfg.loss)
    select_key = SELECTION_KEYS[tc.select]
    start, best = 0, {"metric": select_key if val_loader is not None else "train_loss", "value": None, "epoch": -1}
    averager = WeightAverage()  # end-of-epoch weights of the last train.average_epochs epochs (snapshots)
    if ckpt is not None:
        if grid_from_dict(ckpt["grid"]) != grid:
            raise ConfigError(f"{run / LAST}: trained on grid {ckpt['grid']}, config gives {asdict(grid)}")
        net.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler") and scaler.is_enabled():
            scaler.load_state_dict(ckpt["scaler"])
        sphere.load_state_dict(ckpt["hypersphere"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        set_numpy_rng_state(ckpt["rng"]["numpy"])
        start, best = int(ckpt["epoch"]) + 1, dict(ckpt["best"])
        if ckpt.get("average"):
            averager.load_state_dict(ckpt["average"])
            averager.keep_from(tc.epochs - tc.average_epochs)  # --epochs may have moved the window
        log.info("resuming %s after epoch %d of %d", run, start - 1, tc.epochs)
    model = net
    if info.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None)

    # run directory: exact config; metrics of completed epochs only
    if ckpt is None and info.main and (run / LAST).is_file():
        log.warning("%s exists: starting a new run over it (use --resume to continue it)", run / LAST)
    if info.main:
        atomic_write_text(run / CONFIG_FILE, dump_yaml(cfg))
        kept = [m for m in read_metrics(run) if m.get("epoch", -1) < start] if ckpt is not None else []
        atomic_write_text(run / METRICS_FILE, "".join(json.dumps(m) + "\n" for m in kept))
    log.info("training on %s (%d samples, %d val) grid %dx%d, %d epochs, batch %d x %d rank(s), device %s%s, "
             "%d worker(s), %d thread(s)", ",".join(train_seqs), len(train_set),
             len(val_loader.dataset) if val_loader else 0, grid.nx, grid.ny, tc.epochs, tc.batch_size, info.world, dev,
             " (AMP)" if amp else "", workers, torch.get_num_threads())

    metrics: dict = {}
    completed = start
    def sphere_update(epoch: int) -> tuple[bool, float]:
        """Centre (when due for `epoch`) and radius from the current weights, then the unit-radius rescale."""
        if tc.frozen_bn and epoch > 0:  # running statistics of the weights the next epoch starts from
            calibrate_batch_norm(net, plain_loader, lp.include_empty, dev, info)
        center_updated = hypersphere_pass(net, plain_loader, sphere, epoch, lp.include_empty, dev, info)
        radius_raw = float(sphere.radius)  # in the latent's units before the rescale
        if cfg.hypersphere.unit_radius:
            rescale_latent(net.head, sphere, optimizer)  # identical on every rank (all-reduced statistics)
        return center_updated, radius_raw

    # The hypersphere used to train epoch e is estimated from the weights that epoch e starts from, i.e. at
    # the end of epoch e - 1: validation and the checkpoint of epoch e - 1 then use a centre and radius
    # that describe the weights they hold (estimated before the epoch, r lagged the latent by a whole
    # epoch of training and the validation F1 swung between 0.93 and 0.03 at an AUROC of ~0.9).
    initial_sphere = None  # the hypersphere estimated before the first epoch of this call
    if start == 0 or not (ckpt or {}).get("sphere_after_epoch", False):
        t0 = time.perf_counter()
        if start == 0 and cfg.hypersphere.calibrate_bn:
            calibrate_batch_norm(net, plain_loader, lp.include_empty, dev, info)
        _, radius_raw = sphere_update(start)
        initial_sphere = {"epoch": start, "center": sphere.center.tolist(), "radius": float(sphere.radius),
                          "radius_raw": radius_raw}
        log.info("hypersphere before epoch %d: r %.4f (raw), centre norm %.3f (%.1f s)", start + 1,
                 radius_raw, float(sphere.center.norm()), time.perf_counter() - t0)
    for epoch in range(start, tc.epochs):
        t1 = time.perf_counter()
        # 1. one epoch of joint training on augmented samples, with the current centre and radius
        torch.manual_seed(epoch_seed(tc.seed, epoch, info.rank))  # dropout stream of this epoch and rank
        sampler.set_epoch(epoch)
        sums = train_epoch(model, train_loader, optimizer, scaler, sphere, lp, dev, amp,
                           f"epoch {epoch + 1}/{tc.epochs}", progress and info.main, cfg.hypersphere.eval_split,
                           cfg.hypersphere.eval_split_backbone, tc.frozen_bn)
        keys = list(sums)
        sums = dict(zip(keys, all_sum([float(sums[k]) for k in keys], info, dev), strict=True))
        t2 = time.perf_counter()
        # 2. hypersphere on the non-augmented training set: centre every k epochs, radius every epoch
        center_updated, radius_raw = sphere_update(epoch + 1)
        if tc.average_epochs and epoch >= tc.epochs - tc.average_epochs:
            averager.add(net, epoch)  # the weights last.pt of this epoch holds (after the rescale)
        t3 = time.perf_counter()
        # 3. validation (rank 0) with the hypersphere of these weights, and the epoch record
        metrics = {"epoch": epoch, "radius": float(sphere.radius), "radius_raw": radius_raw,
                   "center_updated": center_updated,
                   "center_norm": float(sphere.center.norm()), "lr": optimizer.param_groups[0]["lr"]}
        metrics.update({f"train_{k}": sums[k] / max(sums["batches"], 1) for k in TERMS})
        unl = max(sums["n_unlabeled"], 1.0)
        metrics.update({"train_frac_normal": sums["n_normal"] / unl, "train_frac_anomalous": sums["n_anom"] / unl,
                        "train_positive_cells": int(sums["n_pos"]), "train_samples": int(sums["samples"])})
        if info.main:
            if val_loader is not None:
                metrics.update(validate(net, val_loader, sphere, lp, dev, window, ev.tau_threshold))
            t4 = time.perf_counter()
            metrics.update({"time_sphere_s": t3 - t2, "time_train_s": t2 - t1, "time_val_s": t4 - t3,
                            "train_samples_per_s": sums["samples"] / max(t2 - t1, 1e-9)})
            # 4. files: metrics line, last.pt every epoch, best.pt when the selection metric improved
            with open(run / METRICS_FILE, "a") as fh:
                fh.write(json.dumps(json_ready(metrics)) + "\n")
            score = selection_score(metrics, tc.select)
            if score is None:  # no labels: lower loss is better
                name = "val_loss" if "val_loss" in metrics else "train_loss"
                score = -metrics[name]
                best["metric"] = name
            improved = best["value"] is None or score > best["value"]
            if improved:
                best.update(value=float(score), epoch=epoch)
            state = make_checkpoint(net, optimizer, scaler, sphere, epoch, cfg, grid, best, metrics,
                                    averager.state_dict() if averager.snapshots else None)
            atomic_torch_save(state, run / LAST)
            if improved:
                atomic_torch_save(state, run / BEST)
            log.info("epoch %d/%d: loss %.4f (anom %.4f recon %.4f reg %.4f) r %.4f%s  %.1f samples/s",
                     epoch + 1, tc.epochs, metrics["train_loss"], metrics["train_anom"], metrics["train_recon"],
                     metrics["train_reg"], sphere.radius,
                     f"  val F1 {metrics['val_f1']:.4f} (tau head {metrics['val_tau_f1']:.4f})"
                     if "val_f1" in metrics else "",
                     metrics["train_samples_per_s"])
        barrier(info)
        completed = epoch + 1

    average = None
    if averager.snapshots and completed == tc.epochs:
        average = write_average(net, averager, plain_loader, val_loader, cfg, grid, best, lp, window, dev, info, run)
    summary = {"run": str(run), "epochs": tc.epochs, "completed": completed, "best": best, "last": metrics,
               "world_size": info.world, "device": str(dev), "initial_sphere": initial_sphere}
    if average is not None:
        summary["average"] = average
    if info.main:
        atomic_write_text(run / "summary.json", json.dumps(json_ready(summary), indent=2, default=float) + "\n")
    return summary
