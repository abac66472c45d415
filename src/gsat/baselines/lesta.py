"""LeSTA (Cho et al., RA-L 2024): risk-aware self-training of a small traversability MLP on elevation features.

Pipeline per scan, on a `Grid` (arrays [ix, iy]):
  elevation  highest point per cell (`elevation_grid`, points cropped to [z_min, z_max]);
  features   per measured cell over the disk of cells within `feature_radius` (0.2 * sqrt(2) m, >= 4
             known cells, the centre included): step = max - min z [m], slope = acos(|n_z|) [deg],
             roughness = sqrt(lambda_0) [m], curvature = lambda_0 / trace (population covariance of the
             cell centres' x, y, elevation; normal = eigenvector of lambda_0). Windows whose covariance
             trace is below float32 epsilon or whose middle eigenvalue is below 1e-8 m^2 (cells on a
             line) get no features, as in LeSTA's FeatureExtractor;
  labels     1 = measured cell within `footprint_radius` (0.3 m) of the driven path, 0 = measured cell
             with step > `max_traversable_step` (0.2 m; this wins over 1, as in LeSTA), -1 = unknown.
Training (`train_lesta`): z-score normalisation stored in the model; MLP 4 -> 8 -> 4 -> 1 (Linear,
ReLU, BatchNorm, Dropout 0.2; Kaiming init); loss = mean(BCE with pos_weight = n_neg / n_pos, times
the risk weights) + 0.1 * mean binary entropy; Adam lr 1e-3, ExponentialLR 0.98 per epoch, batch 128.
Risk weight of a positive: r = sum_k sigmoid(z-scored feature k), c = empirical CDF rank of r among the
positives, weight = 1 + minmax(r * c) * max(r * c); negatives weigh 1. Self-training: up to 3 rounds of
4 epochs; after each, unknowns with p >= 0.95 become 1 and p <= 0.05 become 0 (risk weights and
pos_weight recomputed); stop when fewer than 10 % of the remaining unknowns were confident.
Map fusion (`log_odds_update`, `LogOddsMap`): p clamped to [0.2, 0.8], L += 0.7 * logit(p), L clamped
to [logit 0.05, logit 0.95].
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from gsat.baselines.elevation import elevation_grid, local_cell_lookup
from gsat.baselines.windows import disk_offsets, sym3_smallest_eig, window_moments, window_stack
from gsat.bev import Grid

log = logging.getLogger(__name__)

FEATURES = ("step", "slope", "roughness", "curvature")  # [m], [deg], [m], [-]
UNKNOWN, NEGATIVE, POSITIVE = -1, 0, 1
CHECKPOINT_KIND = "gsat-lesta"
CHECKPOINT_VERSION = 1


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass
class LestaParams:
    """LeSTA's published settings; lengths in metres, the crop in the scan's levelled sensor frame."""

    z_min: float = -2.0  # [m] points kept for the elevation (LeSTA: [-0.2, 1.5] in the base frame)
    z_max: float = 2.0  # [m]
    feature_radius: float = 0.2 * math.sqrt(2.0)  # [m] feature disk (a 5 x 5 window at 0.1 m cells)
    min_neighbours: int = 4  # known cells in the disk, centre included
    footprint_radius: float = 0.3  # [m] cells this close to the driven path are positives
    max_traversable_step: float = 0.2  # [m] measured cells with a larger step are negatives
    hidden1: int = 8
    hidden2: int = 4
    dropout: float = 0.2
    lr: float = 1e-3
    lr_gamma: float = 0.98  # ExponentialLR, stepped once per epoch
    batch_size: int = 128
    epochs_per_round: int = 4
    max_rounds: int = 3
    confidence: float = 0.95  # pseudo-label threshold: p >= c -> 1, p <= 1 - c -> 0
    min_pseudo_ratio: float = 0.1  # stop when fewer confident unknowns than this fraction
    entropy_weight: float = 0.1
    fusion_gain: float = 0.7  # L += gain * logit(p)
    fusion_p_min: float = 0.2
    fusion_p_max: float = 0.8
    fusion_prob_min: float = 0.05  # L clamped to [logit(min), logit(max)]
    fusion_prob_max: float = 0.95

    def __post_init__(self) -> None:
        if self.z_min >= self.z_max:
            raise ValueError("lesta.z_min must be below lesta.z_max")
        if self.feature_radius <= 0 or self.footprint_radius < 0:
            raise ValueError("lesta.feature_radius must be positive and lesta.footprint_radius >= 0 [m]")
        if not 0.5 < self.confidence < 1.0:
            raise ValueError(f"lesta.confidence must lie in (0.5, 1), got {self.confidence}")
        if min(self.batch_size, self.epochs_per_round, self.max_rounds, self.hidden1, self.hidden2) < 1:
            raise ValueError("lesta.batch_size, epochs_per_round, max_rounds, hidden1, hidden2 must be >= 1")
        if not 0.0 < self.fusion_p_min <= 0.5 <= self.fusion_p_max < 1.0:
            raise ValueError("lesta.fusion_p_min / fusion_p_max must satisfy 0 < min <= 0.5 <= max < 1")
        if not 0.0 < self.fusion_prob_min < 0.5 < self.fusion_prob_max < 1.0:
            raise ValueError("lesta.fusion_prob_min / fusion_prob_max must satisfy 0 < min < 0.5 < max < 1")


# LeSTA publishes one configuration; what is platform-specific is learnt from each platform's own driving.
# The presets differ only in the step that makes a measured cell a negative label.
LESTA_PRESETS: dict[str, LestaParams] = {
    "paper": LestaParams(),
    "wheeled": LestaParams(),
    "husky": LestaParams(),
    "legged": LestaParams(max_traversable_step=0.3),
}


def lesta_preset(name: str) -> LestaParams:
    """A copy of a LeSTA preset ('paper', 'wheeled', 'husky', 'legged')."""
    if name not in LESTA_PRESETS:
        raise ValueError(f"unknown LeSTA preset '{name}' (known: {', '.join(LESTA_PRESETS)})")
    return dataclasses.replace(LESTA_PRESETS[name])


# ----------------------------------------------------------------------------- features and labels


def lesta_features(elevation: np.ndarray, resolution: float, params: LestaParams | None = None) -> np.ndarray:
    """Features (nx, ny, 4) float32 [step m, slope deg, roughness m, curvature] per cell; NaN where undefined."""
    p = params or LestaParams()
    z = np.asarray(elevation, dtype=np.float32).astype(np.float64)
    out = np.full((z.size, 4), np.nan, dtype=np.float32)
    cells = np.flatnonzero(np.isfinite(z))
    if len(cells) == 0:
        return out.reshape(*z.shape, 4)
    offsets = disk_offsets(p.feature_radius, resolution)
    mom = window_moments(z, offsets, resolution, cells)
    cov = mom.scatter / mom.count  # (6, M) population covariance
    trace = cov[0] + cov[1] + cov[2]
    lam, normal = sym3_smallest_eig(cov)
    ok = (mom.count >= p.min_neighbours) & (trace >= np.finfo(np.float32).eps) & (lam[1] >= 1e-8)
    stack = window_stack(z, offsets).reshape(len(offsets), -1)[:, cells]  # (K, M), NaN outside / unknown
    step = np.fmax.reduce(stack, axis=0) - np.fmin.reduce(stack, axis=0)
    lam0 = np.maximum(lam[0], 0.0)
    feats = np.stack(
        [
            step,
            np.degrees(np.arccos(np.clip(np.abs(normal[2]), 0.0, 1.0))),
            np.sqrt(lam0),
            np.abs(lam0 / np.where(trace > 0, trace, 1.0)),
        ],
        axis=1,
    )
    out[cells[ok]] = feats[ok]
    return out.reshape(*z.shape, 4)


def path_distance(grid: Grid, traj: np.ndarray, max_segment: float = 1.0) -> np.ndarray:
    """Distance [m] (nx, ny) from each cell centre to the driven path traj (K, >=2); inf without poses.

    The path is the polyline through consecutive poses; segments longer than `max_segment` [m] (gaps in
    the trajectory) are not bridged, only their end poses count.
    """
    traj = np.asarray(traj, dtype=np.float64)
    xy = traj[:, :2] if traj.ndim == 2 else traj.reshape(-1, 2)  # (K, 2)
    cx, cy = grid.cell_centers()
    gx, gy = np.meshgrid(cx, cy, indexing="ij")
    cxy = np.stack([gx.ravel(), gy.ravel()], axis=1)  # (N, 2) cell centres
    best = np.full(len(cxy), np.inf)
    a, seg = xy[:-1], np.diff(xy, axis=0)  # (S, 2) segments; a single pose is a segment of length 0
    length2 = (seg * seg).sum(axis=1)
    keep = length2 <= max_segment * max_segment
    a = np.concatenate([a[keep], xy])  # end poses of skipped segments (and every pose) as points
    seg = np.concatenate([seg[keep], np.zeros_like(xy)])
    length2 = np.concatenate([length2[keep], np.zeros(len(xy))])
    for lo in range(0, len(a), 16):  # blocks of segments bound the (N, S, 2) temporaries
        aa, ss, ll = a[lo : lo + 16], seg[lo : lo + 16], length2[lo : lo + 16]
        rel = cxy[:, None, :] - aa[None]  # (N, S, 2)
        t = np.clip((rel * ss[None]).sum(axis=2) / np.where(ll > 0, ll, 1.0)[None], 0.0, 1.0)
        d = rel - t[..., None] * ss[None]
        best = np.minimum(best, np.sqrt((d * d).sum(axis=2)).min(axis=1))
    return best.reshape(grid.shape)


def lesta_labels(features: np.ndarray, traj: np.ndarray, grid: Grid, params: LestaParams | None = None) -> np.ndarray:
    """Labels (nx, ny) int8: 1 measured cells near the driven path, 0 measured cells with a high step, -1 else."""
    p = params or LestaParams()
    measured = np.isfinite(features).all(axis=-1)
    labels = np.full(grid.shape, UNKNOWN, dtype=np.int8)
    near = path_distance(grid, traj) <= p.footprint_radius
    labels[measured & near] = POSITIVE
    with np.errstate(invalid="ignore"):
        labels[measured & (features[..., 0] > p.max_traversable_step)] = NEGATIVE
    return labels


def risk_weights(features: np.ndarray, labels: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Per-sample weights (M,) float32: risk-scaled for positives (label 1), 1 for every other sample.

    r = sum_k sigmoid((f_k - mean_k) / std_k), c = empirical CDF of r among the positives
    (rank with ties counted up, / n_pos), weight = 1 + minmax(r * c) * max(r * c).
    """
    feats = np.asarray(features, dtype=np.float64)
    weights = np.ones(len(feats), dtype=np.float64)
    pos = np.asarray(labels) == POSITIVE
    if not pos.any():
        return weights.astype(np.float32)
    zs = (feats[pos] - mean) / std
    r = (1.0 / (1.0 + np.exp(-zs))).sum(axis=1)  # intrinsic risk
    c = np.searchsorted(np.sort(r), r, side="right") / len(r)  # cumulative risk
    raw = r * c
    lo, hi = raw.min(), raw.max()
    weights[pos] = 1.0 + (raw - lo) / (hi - lo) * hi if hi > lo else 1.0
    return weights.astype(np.float32)


# ----------------------------------------------------------------------------- model


class LestaMLP(nn.Module):
    """z-score normalisation (stored buffers) then MLP 4 -> h1 -> h2 -> 1, each hidden: Linear, ReLU, BN, Dropout."""

    def __init__(
        self,
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
        hidden1: int = 8,
        hidden2: int = 4,
        dropout: float = 0.2,
    ) -> None:
        super().__init__()
        mean = np.zeros(len(FEATURES)) if mean is None else mean
        std = np.ones(len(FEATURES)) if std is None else std
        self.register_buffer("feature_mean", torch.as_tensor(mean, dtype=torch.float32))  # (4,) physical units
        self.register_buffer("feature_std", torch.as_tensor(std, dtype=torch.float32))
        layers: list[nn.Module] = []
        width = len(FEATURES)
        for h in (hidden1, hidden2):
            layers += [nn.Linear(width, h), nn.ReLU(), nn.BatchNorm1d(h), nn.Dropout(dropout)]
            width = h
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits (B,) of features (B, 4) in physical units."""
        return self.net((x - self.feature_mean) / self.feature_std).squeeze(-1)


def build_lesta_model(params: LestaParams, mean=None, std=None) -> LestaMLP:
    """A fresh LeSTA MLP with the given normalisation constants (4,)."""
    return LestaMLP(mean, std, params.hidden1, params.hidden2, params.dropout)


def lesta_loss(
    logits: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor, pos_weight: torch.Tensor, entropy_weight: float
) -> torch.Tensor:
    """mean(risk weight * BCE with pos_weight) + entropy_weight * mean binary entropy of sigmoid(logits)."""
    bce = nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none", pos_weight=pos_weight)
    prob = torch.sigmoid(logits).clamp(1e-7, 1.0 - 1e-7)
    entropy = -(prob * torch.log(prob) + (1.0 - prob) * torch.log(1.0 - prob))
    return (bce * weights).mean() + entropy_weight * entropy.mean()


def _pos_weight(labels: np.ndarray) -> float:
    n_pos = int((labels == POSITIVE).sum())
    n_neg = int((labels == NEGATIVE).sum())
    return 1.0 if n_pos == 0 else n_neg / n_pos


def pseudo_labels(prob: np.ndarray, confidence: float) -> tuple[np.ndarray, np.ndarray]:
    """Confident mask (M,) (p >= c or p <= 1 - c) and the pseudo-labels (M,) int8 (1 where p >= 0.5)."""
    prob = np.asarray(prob)
    confident = (prob >= confidence) | (prob <= 1.0 - confidence)
    return confident, (prob >= 0.5).astype(np.int8)


# ----------------------------------------------------------------------------- training


@dataclass
class LestaDataset:
    """Feature vectors of the measured cells of all training scans and their labels (-1 unknown)."""

    features: np.ndarray  # (M, 4) float32 physical units
    labels: np.ndarray  # (M,) int8
    scans: int = 0


def samples_from_cache(cache: str | Path, sequences: list[str]) -> Iterator:
    """Cached samples (`gsat prepare` output, as `gsat train` reads them) one at a time, in order."""
    from gsat.data.samples import list_cached, load_sample

    for path in list_cached(Path(cache), sequences):
        yield load_sample(path)


def lesta_dataset(samples: Iterable, grid: Grid, params: LestaParams | None = None) -> LestaDataset:
    """Features and path/step labels of every measured cell of the samples (`Sample`: points, traj).

    `samples` may be a generator (e.g. `samples_from_cache`): only the (M, 4) features are kept.
    """
    p = params or LestaParams()
    feats, labels = [], []
    for s in samples:
        elev = elevation_grid(s.points, grid, p.z_min, p.z_max)
        f = lesta_features(elev, grid.resolution, p)
        lab = lesta_labels(f, s.traj, grid, p)
        measured = np.isfinite(f).all(axis=-1)
        feats.append(f[measured])
        labels.append(lab[measured])
    if not feats:
        return LestaDataset(np.zeros((0, 4), np.float32), np.zeros(0, np.int8), 0)
    return LestaDataset(np.concatenate(feats).astype(np.float32), np.concatenate(labels), len(feats))


def self_training(
    labels: np.ndarray, fit, predict, params: LestaParams | None = None
) -> tuple[np.ndarray, list[dict], str]:
    """LeSTA's self-training loop over labels (M,) int8 (-1 unknown); returns new labels, per-round log, stop reason.

    Each round calls `fit(round, labels)`, then `predict(unknown_indices) -> p (U,)`; unknowns with
    p >= confidence become 1, p <= 1 - confidence become 0. Stops after `max_rounds`, when no unknowns
    remain, or when fewer than `min_pseudo_ratio` of the remaining unknowns were confident.
    """
    p = params or LestaParams()
    labels = np.array(labels, dtype=np.int8, copy=True)
    rounds: list[dict] = []
    for rnd in range(p.max_rounds):
        fit(rnd, labels)
        unknown = np.flatnonzero(labels == UNKNOWN)
        if len(unknown) == 0:
            rounds.append({"round": rnd, "unknown": 0, "confident": 0, "ratio": 0.0})
            return labels, rounds, "no_unknowns"
        confident, pseudo = pseudo_labels(predict(unknown), p.confidence)
        ratio = float(confident.mean())
        labels[unknown[confident]] = pseudo[confident]
        rounds.append(
            {
                "round": rnd,
                "unknown": int(len(unknown)),
                "confident": int(confident.sum()),
                "ratio": ratio,
                "new_positives": int((pseudo[confident] == POSITIVE).sum()),
                "new_negatives": int((pseudo[confident] == NEGATIVE).sum()),
            }
        )
        log.info("LeSTA round %d: %.1f %% of %d unknowns pseudo-labelled", rnd, 100 * ratio, len(unknown))
        if ratio < p.min_pseudo_ratio:
            return labels, rounds, "few_confident"
    return labels, rounds, "max_rounds"


def train_lesta(
    samples: Iterable,
    grid: Grid,
    params: LestaParams | None = None,
    seed: int = 0,
    device: str = "cpu",
    dataset: LestaDataset | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Self-train LeSTA on samples (list or generator of `Sample`); returns the state dict and the history.

    The state dict holds the normalisation constants (buffers); `lesta_model(state, params)` rebuilds it.
    `dataset` skips the feature extraction (a `lesta_dataset` computed before).
    """
    p = params or LestaParams()
    data = dataset if dataset is not None else lesta_dataset(samples, grid, p)
    feats = data.features.astype(np.float64)
    labels = data.labels.astype(np.int8).copy()
    if not (labels == POSITIVE).any():
        raise ValueError(
            "LeSTA: no positive labels (no measured cell within "
            f"{p.footprint_radius} m of any driven path); check the samples' trajectories"
        )
    mean = feats.mean(axis=0)
    std = feats.std(axis=0)
    std = np.where(std > 1e-12, std, 1.0)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = build_lesta_model(p, mean, std).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=p.lr)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=p.lr_gamma)
    x_all = torch.as_tensor(feats, dtype=torch.float32, device=device)
    history: dict[str, Any] = {
        "epochs": [],
        "rounds": [],
        "stop_reason": "max_rounds",
        "cells": int(len(labels)),
        "scans": data.scans,
        "initial_positives": int((labels == POSITIVE).sum()),
        "initial_negatives": int((labels == NEGATIVE).sum()),
    }
    epochs: list[dict] = history["epochs"]

    def fit(rnd: int, labels: np.ndarray) -> None:
        """One round: `epochs_per_round` epochs over the labelled cells (risk weights, pos_weight refreshed)."""
        known = np.flatnonzero(labels != UNKNOWN)
        weights = torch.as_tensor(risk_weights(feats[known], labels[known], mean, std), device=device)
        targets = torch.as_tensor(labels[known] == POSITIVE, dtype=torch.float32, device=device)
        pos_weight = torch.tensor(_pos_weight(labels[known]), dtype=torch.float32, device=device)
        x_known = x_all[known]
        for _ in range(p.epochs_per_round):
            model.train()
            order = torch.randperm(len(known), generator=gen).to(device)
            total, batches = 0.0, 0
            for lo in range(0, len(order), p.batch_size):
                idx = order[lo : lo + p.batch_size]
                if len(idx) < 2:  # BatchNorm needs two samples in training mode
                    continue
                loss = lesta_loss(model(x_known[idx]), targets[idx], weights[idx], pos_weight, p.entropy_weight)
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += loss.item()
                batches += 1
            epochs.append(
                {"round": rnd, "epoch": len(epochs), "loss": total / max(batches, 1), "lr": sched.get_last_lr()[0]}
            )
            sched.step()

    labels, rounds, reason = self_training(labels, fit, lambda cells: predict_features(model, feats[cells]), p)
    history.update(rounds=rounds, stop_reason=reason)
    history["final_labelled"] = int((labels != UNKNOWN).sum())
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return state, history


def predict_features(model: LestaMLP, features: np.ndarray, batch: int = 65536) -> np.ndarray:
    """Traversability probabilities (M,) float32 of feature vectors (M, 4) (eval mode, no gradients)."""
    model.eval()
    device = next(model.parameters()).device
    out = []
    with torch.no_grad():
        for lo in range(0, len(features), batch):
            x = torch.as_tensor(np.asarray(features[lo : lo + batch]), dtype=torch.float32, device=device)
            out.append(torch.sigmoid(model(x)).cpu().numpy())
    return np.concatenate(out).astype(np.float32) if out else np.zeros(0, np.float32)


def lesta_model(state: dict[str, torch.Tensor], params: LestaParams | None = None) -> LestaMLP:
    """A LeSTA MLP holding a trained state dict (eval mode)."""
    p = params or LestaParams()
    model = build_lesta_model(p)
    model.load_state_dict(state)
    return model.eval()


def lesta_predict(
    model: LestaMLP | dict,
    points: np.ndarray | None,
    grid: Grid,
    params: LestaParams | None = None,
    elevation: np.ndarray | None = None,
) -> np.ndarray:
    """Per-scan traversability probability (nx, ny) float32 in [0, 1], NaN where no features, from a levelled scan."""
    p = params or LestaParams()
    net = model if isinstance(model, nn.Module) else lesta_model(model, p)
    if elevation is None:
        if points is None:
            raise ValueError("lesta_predict needs points or an elevation grid")
        elevation = elevation_grid(points, grid, p.z_min, p.z_max)
    if elevation.shape != grid.shape:
        raise ValueError(f"elevation grid has shape {elevation.shape}, the grid {grid.shape}")
    feats = lesta_features(elevation, grid.resolution, p).reshape(-1, 4)
    ok = np.isfinite(feats).all(axis=1)
    out = np.full(len(feats), np.nan, dtype=np.float32)
    out[ok] = predict_features(net, feats[ok])
    return out.reshape(grid.shape)


# ----------------------------------------------------------------------------- checkpoints


def save_lesta(
    path: str | Path,
    state: dict[str, torch.Tensor],
    params: LestaParams,
    history: dict | None = None,
    extra: dict | None = None,
) -> Path:
    """Write a LeSTA checkpoint atomically (temporary file in the same folder, then os.replace)."""
    from gsat import __version__
    from gsat.data.kitti import atomic_write_bytes

    payload = {
        "kind": CHECKPOINT_KIND,
        "format": CHECKPOINT_VERSION,
        "gsat_version": __version__,
        "model": {k: v.detach().cpu() for k, v in state.items()},
        "params": dataclasses.asdict(params),
        "history": history or {},
        "extra": extra or {},
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def load_lesta(path: str | Path, device: str = "cpu") -> tuple[LestaMLP, LestaParams, dict[str, Any]]:
    """Model (eval mode), params and the rest (history, extra) of a LeSTA checkpoint."""
    from gsat.data.frame import DataError
    from gsat.data.torchfile import read_torch_file

    path = Path(path)
    payload = read_torch_file(path, "LeSTA checkpoint", device)
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        raise DataError(f"{path}: not a LeSTA checkpoint (written by `gsat baseline lesta train`)")
    known = {f.name for f in dataclasses.fields(LestaParams)}
    params = LestaParams(**{k: v for k, v in payload["params"].items() if k in known})
    model = lesta_model(payload["model"], params).to(device)
    return model, params, {k: payload.get(k) for k in ("history", "extra", "gsat_version", "format")}


# ----------------------------------------------------------------------------- map fusion


def log_odds_update(logodds: np.ndarray, prob: np.ndarray, params: LestaParams | None = None) -> np.ndarray:
    """L + gain * logit(clamp(p)), clamped; cells where p is NaN keep their L. Shapes (nx, ny)."""
    p = params or LestaParams()
    prob = np.asarray(prob, dtype=np.float64)
    seen = np.isfinite(prob)
    pc = np.clip(np.where(seen, prob, 0.5), p.fusion_p_min, p.fusion_p_max)
    out = np.asarray(logodds, dtype=np.float64) + np.where(seen, p.fusion_gain * np.log(pc / (1.0 - pc)), 0.0)
    return np.clip(out, _logit(p.fusion_prob_min), _logit(p.fusion_prob_max))


@dataclass
class LogOddsMap:
    """World-fixed traversability map fused in log-odds (LeSTA's TraversabilityMapper)."""

    grid: Grid  # world frame
    params: LestaParams = field(default_factory=LestaParams)
    logodds: np.ndarray = field(init=False)  # (nx, ny) float64, 0 = p 0.5
    seen: np.ndarray = field(init=False)  # (nx, ny) bool

    def __post_init__(self) -> None:
        self.logodds = np.zeros(self.grid.shape)
        self.seen = np.zeros(self.grid.shape, dtype=bool)

    def add(self, prob: np.ndarray, local: Grid, pose: np.ndarray) -> None:
        """Fuse a per-scan probability layer (local grid, NaN unknown); pose (4, 4) world <- levelled sensor."""
        cell, inside = local_cell_lookup(local, pose, self.grid)
        p = np.asarray(prob, dtype=np.float64).ravel()
        use = inside & np.isfinite(p)
        n = self.grid.nx * self.grid.ny
        count = np.bincount(cell[use], minlength=n)
        total = np.bincount(cell[use], weights=p[use], minlength=n)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(count > 0, total / np.maximum(count, 1), np.nan).reshape(self.grid.shape)
        self.logodds = log_odds_update(self.logodds, mean, self.params)
        self.seen |= np.isfinite(mean)

    @property
    def probability(self) -> np.ndarray:
        """Fused traversability probability (nx, ny) float32, NaN where never observed."""
        prob = 1.0 / (1.0 + np.exp(-self.logodds))
        return np.where(self.seen, prob, np.nan).astype(np.float32)
