"""Evaluation (paper Sec. V-A): hypersphere classification of BEV cells against labels; `gsat evaluate`.

Protocol: the model's grid is cropped to the evaluation window (default 12 m x 12 m at 0.15 m); a cell
is predicted normal (traversable) when its latent lies inside the positive hypersphere, d <= r; cells
without points and cells whose label is unknown are excluded; precision, recall and F1 are those of the
normal class, AUROC is that of the anomaly score d / r (higher = more anomalous) for anomalous cells.

`--gt platform` scores the regression head instead: predicted traversable where tau >= 0.5, truth from
the simulator's per-platform raster (`gt_wheeled` / `gt_legged` of `world.npz`, expected tau of driving
a cell; traversable where >= 0.5), sampled at the world positions of the evaluation cells' centres.
Expected `world.npz` layout (gsat.sim.world): `origin` (2,) [x_min, y_min] m, `resolution` () m,
`gt_<platform>` (nx, ny) float32 indexed [ix, iy] with ix = floor((x - x_min) / resolution); optional
`meta_platform` () str (the recorded platform, the default) and `traj_true_poses` (K, 4, 4) world <- sensor
per scan (else the sequence's poses.txt, in the same world frame). The file lies in the recorded
sequence's folder (`gsat simulate` writes it there) or in its parent.
"""

from __future__ import annotations

import json as jsonlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsat.bev import Grid, GridAlignmentError
from gsat.config import ConfigError
from gsat.data.frame import DataError
from gsat.data.ontology import ANOMALOUS, NORMAL, UNKNOWN, class_name
from gsat.metrics import BinaryAccumulator

log = logging.getLogger(__name__)

GT_KINDS = ("semantic", "platform")


def json_ready(value):
    """A copy of nested dicts/lists with NaN and infinities as None (strict JSON; e.g. AUROC of one class)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# ----------------------------------------------------------------------------- cell predictions


@dataclass(frozen=True)
class Window:
    """The evaluation window: a centred sub-grid of the model grid and the slices that cut it out."""

    grid: Grid
    sx: slice
    sy: slice


def eval_window(model_grid: Grid, length_x: float, length_y: float, resolution: float, strict: bool = True) -> Window:
    """Centred length_x x length_y [m] window of the model grid; the whole grid when it is smaller and not strict."""
    if abs(resolution - model_grid.resolution) > 1e-9:
        raise ConfigError(f"evaluation.resolution {resolution} m differs from the model's grid resolution "
                         f"{model_grid.resolution} m; set --set evaluation.resolution={model_grid.resolution}")
    try:
        sub, sx, sy = model_grid.crop(length_x, length_y)
    except GridAlignmentError as err:
        raise ConfigError(f"evaluation.length_x/length_y: {err}") from None
    except ValueError:
        if strict:
            raise ConfigError(f"the evaluation window {length_x} x {length_y} m does not fit in the model's grid "
                             f"({model_grid.x_max - model_grid.x_min:g} x {model_grid.y_max - model_grid.y_min:g} m); "
                             "lower evaluation.length_x/length_y") from None
        return Window(model_grid, slice(0, model_grid.nx), slice(0, model_grid.ny))
    return Window(sub, sx, sy)


def dense(values: torch.Tensor, cells: torch.Tensor, shape: tuple[int, int, int]) -> np.ndarray:
    """Dense (B, nx, ny) float32 array holding values (N,) at cells (N, 3) [b, ix, iy], NaN elsewhere."""
    out = torch.full(shape, float("nan"), dtype=torch.float32)
    out[cells[:, 0].cpu(), cells[:, 1].cpu(), cells[:, 2].cpu()] = values.detach().float().cpu()
    return out.numpy()


def latent_distance_to(latent: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """||z - o|| (N,) of latents (N, L) to the centre (L,), float32."""
    return torch.linalg.vector_norm(latent.float() - center.to(latent.device, torch.float32), dim=1)


def add_semantic(acc: BinaryAccumulator, distance: np.ndarray, radius: float, labels: np.ndarray,
                 window: Window) -> None:
    """Score distance maps (B, nx, ny) (NaN = no prediction) against BEV labels (B, nx, ny) inside the window."""
    d = distance[:, window.sx, window.sy]
    truth = np.asarray(labels)[:, window.sx, window.sy]
    valid = np.isfinite(d)
    with np.errstate(invalid="ignore"):
        acc.add(d <= radius, truth, d / max(radius, 1e-12), valid)


def add_platform(acc: BinaryAccumulator, tau: np.ndarray, truth: np.ndarray, window: Window,
                 threshold: float = 0.5) -> None:
    """Score tau maps (B, nx, ny) (NaN = no prediction) against platform labels (B, ex, ey) of the window."""
    t = tau[:, window.sx, window.sy]
    valid = np.isfinite(t)
    with np.errstate(invalid="ignore"):
        acc.add(t >= threshold, truth, 1.0 - t, valid)


def result_with_rates(acc: BinaryAccumulator) -> dict:
    """Accumulator result plus the anomalous-cell rejection rate and the label counts."""
    out = acc.result()
    out["anomalous_recall"] = out["tn"] / (out["tn"] + out["fp"]) if out["tn"] + out["fp"] else 0.0
    out["normal_cells"] = out["tp"] + out["fn"]
    out["anomalous_cells"] = out["tn"] + out["fp"]
    return out


# ----------------------------------------------------------------------------- platform ground truth


def sample_raster(raster: np.ndarray, origin: np.ndarray, resolution: float, xy: np.ndarray) -> np.ndarray:
    """Values (...) of a raster (nx, ny) at world points xy (..., 2) [m]; NaN outside the raster."""
    ix = np.floor((xy[..., 0] - origin[0]) / resolution).astype(np.int64)
    iy = np.floor((xy[..., 1] - origin[1]) / resolution).astype(np.int64)
    inside = (ix >= 0) & (ix < raster.shape[0]) & (iy >= 0) & (iy < raster.shape[1])
    out = np.full(ix.shape, np.nan, dtype=np.float32)
    out[inside] = raster[ix[inside], iy[inside]]
    return out


def window_world_xy(grid: Grid, pose: np.ndarray) -> np.ndarray:
    """World positions (nx, ny, 2) [m] of a grid's cell centres in the levelled frame of pose (4, 4) world<-sensor.

    The levelled frame keeps the sensor's position and heading (yaw) and drops roll and pitch, so
    world = R_z(yaw) xy + t_xy.
    """
    cx, cy = grid.cell_centers()
    x, y = np.meshgrid(cx, cy, indexing="ij")  # (nx, ny)
    yaw = math.atan2(pose[1, 0], pose[0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * x - s * y + pose[0, 3], s * x + c * y + pose[1, 3]], axis=-1)


def platform_labels(gt: np.ndarray, origin: np.ndarray, resolution: float, pose: np.ndarray, grid: Grid,
                    threshold: float = 0.5) -> np.ndarray:
    """Labels (nx, ny) uint8 of the window cells from a platform raster: 1 traversable, 2 not, 0 outside."""
    value = sample_raster(gt, origin, resolution, window_world_xy(grid, pose))
    out = np.full(value.shape, UNKNOWN, dtype=np.uint8)
    known = np.isfinite(value)
    out[known] = np.where(value[known] >= threshold, NORMAL, ANOMALOUS)
    return out


@dataclass
class PlatformTruth:
    """One sequence's world raster of a platform and the scan poses (world <- sensor)."""

    raster: np.ndarray  # (nx, ny) float32 expected tau
    origin: np.ndarray  # (2,) [m]
    resolution: float  # [m]
    poses: np.ndarray  # (S, 4, 4)
    platform: str


def find_world(seq_dir: Path) -> Path:
    """world.npz of a recorded sequence: in its folder or its parent; error naming both places."""
    for cand in (seq_dir / "world.npz", seq_dir.parent / "world.npz"):
        if cand.is_file():
            return cand
    raise DataError(f"{seq_dir / 'world.npz'} (or {seq_dir.parent / 'world.npz'}): no simulator world found; "
                    "`--gt platform` needs a sequence recorded by `gsat simulate` (else use --gt semantic)")


def load_platform_truth(seq_dir: Path, platform: str | None = None, world: Path | None = None) -> PlatformTruth:
    """The per-platform GT raster of the world a sequence was recorded in, and the sequence's poses."""
    from gsat.data.kitti import KittiSequence

    path = Path(world) if world else find_world(seq_dir)
    try:
        with np.load(path, allow_pickle=False) as z:
            keep = ("origin", "resolution", "meta_platform", "traj_true_poses")
            arrays = {k: z[k] for k in z.files if k.startswith("gt_") or k in keep}
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read the world file ({exc})") from exc
    kinds = sorted(k[3:] for k in arrays if k.startswith("gt_"))
    if not kinds or "origin" not in arrays or "resolution" not in arrays:
        raise DataError(f"{path}: expected origin, resolution and gt_<platform> rasters (found {sorted(arrays)})")
    if platform is None:
        if "meta_platform" in arrays:
            platform = str(arrays["meta_platform"])
        elif len(kinds) == 1:
            platform = kinds[0]
        else:
            raise DataError(f"{path}: rasters for {', '.join(kinds)}; choose one with --platform")
    if f"gt_{platform}" not in arrays:
        raise DataError(f"{path}: no gt_{platform} raster (platforms: {', '.join(kinds)})")
    if "traj_true_poses" in arrays:  # the simulator's true sensor poses (poses.txt may carry SLAM drift)
        poses = np.asarray(arrays["traj_true_poses"], np.float64)
    else:
        poses = KittiSequence(seq_dir).poses
    return PlatformTruth(arrays[f"gt_{platform}"].astype(np.float32), np.asarray(arrays["origin"], np.float64),
                         float(arrays["resolution"]), poses, platform)


# ----------------------------------------------------------------------------- per-class breakdown


def add_class_cells(counts: dict, pairs: Sequence[np.ndarray], pred_normal: np.ndarray, valid: np.ndarray,
                    window: Window, model_grid: Grid) -> None:
    """Per semantic class: window cells holding it with a prediction, and how many were predicted normal.

    pairs[b] (C, 2) int64 [linear model-grid cell ix * ny + iy, class id] (unique); pred_normal and valid
    (B, ex, ey) over the window.
    """
    for b, pc in enumerate(pairs):  # one vectorized step per sample of the batch
        if pc is None:
            continue
        ix, iy = pc[:, 0] // model_grid.ny - window.sx.start, pc[:, 0] % model_grid.ny - window.sy.start
        inside = (ix >= 0) & (ix < window.grid.nx) & (iy >= 0) & (iy < window.grid.ny)
        ix, iy, cls = ix[inside], iy[inside], pc[inside, 1]
        ok = valid[b, ix, iy]
        n = np.bincount(cls[ok], minlength=1)
        k = np.bincount(cls[ok], weights=pred_normal[b, ix[ok], iy[ok]].astype(np.float64), minlength=1)
        for c in np.flatnonzero(n):
            row = counts.setdefault(int(c), [0, 0])
            row[0] += int(n[c])
            row[1] += int(k[c])


def class_rows(counts: dict) -> dict:
    """Flat per-class keys: class_<name>_cells and class_<name>_pred_normal (fraction predicted normal)."""
    out = {}
    for c in sorted(counts):
        n, k = counts[c]
        name = class_name(c)
        out[f"class_{name}_cells"] = n
        out[f"class_{name}_pred_normal"] = k / n if n else 0.0
    return out


# ----------------------------------------------------------------------------- gsat evaluate


def pillar_inputs(cfg) -> tuple:
    """The config values that decide a sample's pillars and input features (equal for an ensemble's members)."""
    m = cfg.model
    return (cfg.grid, cfg.pillars, m.permeability, m.ground_radius, m.slope_radius, m.empty_cells_unknown)


def checkpoint_config(ckpt_config: dict, config_path: str | Path | None = None, overrides: list[str] | None = None):
    """The checkpoint's config, then a --config YAML merged over it, then --set overrides."""
    import yaml

    from gsat.config import apply_overrides, config_from_dict

    values = {k: dict(v) for k, v in ckpt_config.items()}
    if config_path:
        try:
            extra = yaml.safe_load(Path(config_path).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{config_path}: cannot read config ({exc})") from exc
        if not isinstance(extra, dict):
            raise ConfigError(f"{config_path}: the top level must be a mapping of sections")
        for name, sub in extra.items():
            values.setdefault(name, {}).update(sub or {})
    return apply_overrides(config_from_dict(values, "checkpoint config"), overrides)


def evaluate(
    checkpoint: str | Path,
    data: str | Path,
    seqs: Sequence[str],
    overrides: list[str] | None = None,
    gt: str = "semantic",
    json: str | Path | None = None,
    cache: str | Path | None = None,
    device: str = "auto",
    platform: str | None = None,
    world: str | Path | None = None,
    config_path: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Precision, recall, F1 (normal class), AUROC and cell counts of a checkpoint on some sequences.

    Several checkpoints (a list, or paths joined by ',') are scored as one ensemble, as
    `gsat.predict.EnsemblePredictor` maps: mean tau, and mean d / r against 1. The first one's config, grid and
    samples are used; the others must pillarize alike (same grid, pillar and input-feature settings).
    """
    from tqdm import tqdm

    from gsat.data.dataset import SampleDataset, ensure_cache, grid_from_dict, sample_params
    from gsat.data.kitti import atomic_write_text
    from gsat.data.ontology import load_ontology
    from gsat.data.samples import read_index
    from gsat.train import (
        compute_threads,
        data_workers,
        load_checkpoint,
        make_loader,
        model_from_checkpoint,
        resolve_device,
    )

    if gt not in GT_KINDS:
        raise ConfigError(f"gt must be one of {', '.join(GT_KINDS)}, got {gt!r}")
    from gsat.predict import checkpoint_paths

    paths = checkpoint_paths(checkpoint)
    checkpoint = paths[0]
    ckpt = load_checkpoint(checkpoint)
    cfg = checkpoint_config(ckpt["config"], config_path, overrides)
    dev = resolve_device(device if device != "auto" else cfg.train.device)
    net, sphere = model_from_checkpoint(ckpt, dev)
    grid = grid_from_dict(ckpt["grid"])
    members = [(net, sphere.center.to(dev), float(sphere.radius))]  # (net, centre, radius) of each checkpoint
    for path in paths[1:]:
        other = load_checkpoint(path)
        ocfg = checkpoint_config(other["config"], config_path, overrides)
        if grid_from_dict(other["grid"]) != grid or pillar_inputs(ocfg) != pillar_inputs(cfg):
            raise DataError(f"{path}: pillarizes differently from {checkpoint} (grid, pillars or input features); "
                            "an ensemble's members must be trained alike")
        onet, osphere = model_from_checkpoint(other, dev)
        members.append((onet, osphere.center.to(dev), float(osphere.radius)))
    ev = cfg.evaluation
    window = eval_window(grid, ev.length_x, ev.length_y, ev.resolution)
    seqs = list(seqs)
    cache_dir = ensure_cache(Path(data), seqs, Path(cache) if cache else checkpoint.parent / "cache", cfg, progress)
    ontology = load_ontology(cfg.data.ontology)
    params = sample_params(cfg, grid, train=False, labels=gt == "semantic")
    dataset = SampleDataset(cache_dir, seqs, params, ontology, class_cells=gt == "semantic")
    truths = {}
    if gt == "platform":
        for s in seqs:
            index = read_index(cache_dir, s) or {}
            seq_dir = Path(index.get("source", Path(data) / s))
            truths[s] = load_platform_truth(seq_dir, platform, Path(world) if world else None)
    batch_size = cfg.train.batch_size
    loader = make_loader(dataset, range(len(dataset)), batch_size, data_workers(cfg.train.workers, dev), dev,
                         collate_with_classes, persistent=False)
    acc = BinaryAccumulator()
    per_class: dict = {}
    radius = float(sphere.radius) if len(members) == 1 else 1.0  # an ensemble scores mean d / r against 1
    include_empty = not cfg.model.empty_cells_unknown  # default: cells without points are unknown, not scored
    first = 0
    bar = tqdm(loader, desc="evaluate", unit="batch", disable=None if progress else True)
    with torch.no_grad(), compute_threads(cfg.train.threads, cfg.train.workers, dev):
        for batch, pairs in bar:
            b = batch.batch_size
            shape = (b, grid.nx, grid.ny)
            batch = batch.to(dev, non_blocking=True)
            outs = [m(batch.features, batch.coords, batch.counts, b, include_empty) for m, _, _ in members]
            if gt == "semantic":
                if batch.labels is None:
                    raise DataError(f"{cache_dir}: sequences {', '.join(seqs)} have no semantic labels; "
                                    "use --gt platform for simulated data, or label the scans")
                ds = [dense(latent_distance_to(o.latent, c), o.cells, shape)  # (B, nx, ny) d of each member
                      for o, (_, c, _) in zip(outs, members, strict=True)]
                radii = [r for _, _, r in members]
                # d of one model as it is, or the members' mean d / r (scored against 1)
                d = ds[0] if len(ds) == 1 else np.mean([dk / rk for dk, rk in zip(ds, radii, strict=True)], axis=0)
                labels = batch.labels.cpu().numpy()
                add_semantic(acc, d, radius, labels, window)
                dw = d[:, window.sx, window.sy]
                add_class_cells(per_class, pairs, dw <= radius, np.isfinite(dw), window, grid)
            else:
                taus = [dense(o.tau, o.cells, shape) for o in outs]  # (B, nx, ny) each
                tau = taus[0] if len(taus) == 1 else np.mean(taus, axis=0)
                truth = []
                for i in range(first, first + b):  # one raster lookup per scan of the batch
                    t = truths[dataset.sequence_of(i)]
                    pose = t.poses[dataset.scan_index(i)]  # (4, 4) world <- sensor of this scan
                    truth.append(platform_labels(t.raster, t.origin, t.resolution, pose, window.grid,
                                                 ev.tau_threshold))
                add_platform(acc, tau, np.stack(truth), window, ev.tau_threshold)
            first += b
    result = {
        **result_with_rates(acc),
        "gt": gt, "checkpoint": ",".join(map(str, paths)), "members": len(paths), "epoch": int(ckpt["epoch"]),
        "sequences": ",".join(seqs),
        "samples": len(dataset), "radius": radius, "window_m": [window.grid.nx * grid.resolution,
                                                                window.grid.ny * grid.resolution],
    }
    if gt == "platform":
        result["platform"] = next(iter(truths.values())).platform
        result["tau_threshold"] = ev.tau_threshold
    result.update(class_rows(per_class))
    if result["cells"] == 0:
        log.warning("no labelled cells with predictions in the evaluation window: metrics are undefined")
    log.info("evaluate %s on %s: precision %.4f recall %.4f F1 %.4f AUROC %.4f over %d cells", checkpoint.name,
             ",".join(seqs), result["precision"], result["recall"], result["f1"], result["auroc"], result["cells"])
    if json:
        atomic_write_text(Path(json), jsonlib.dumps(json_ready(result), indent=2, default=float) + "\n")
    return result


def collate_with_classes(items):
    """DataLoader collate_fn: (Batch, per-sample [cell, class] pairs) from dataset items."""
    from gsat.batching import collate_items

    return collate_items(items), [getattr(it, "cell_classes", None) for it in items]
