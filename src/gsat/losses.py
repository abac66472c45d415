"""Joint objective (paper eqs. 10-13) and the four unlabeled-data configurations of Table I.

Cell sets (all masks (N,) over the cells the head ran on):
    positive   G != -1 (visited by the robot)
    unlabeled  G == -1, and occupied unless `include_empty`
    normal     unlabeled with d <= r, used only by `normal_anomalous`
    anomalous  unlabeled with d > r (`anomalous_only`, `normal_anomalous`), or every unlabeled cell
               (`all_unlabeled`); `none` uses neither (Deep-SVDD: positives only)

`unlabeled_mean` (eq. 10's normal and anomalous terms):
    per_set    the paper: each term is the mean over its own set.
    unlabeled  each term is its set's sum over N_u / 2, N_u = |unlabeled| (= |normal| + |anomalous| in
               `normal_anomalous`, where it equals the paper when the two sets are equally large). Every
               unlabeled cell then weighs the same on either side of the sphere. With per-set means, a
               cell just outside r is pushed N_n / N_a times harder than one just inside is pulled; the
               push wins while normals outnumber anomalies, and the normal share of the unlabeled cells
               drifts towards 1/2 over the epochs whatever the terrain holds (measured in docs/training.md, before the
               split used the eval-mode backbone, which removed much of that drift).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from gsat.config import LOSS_MODES, UNLABELED_MEANS
from gsat.hypersphere import split_unlabeled


@dataclass(frozen=True)
class LossParams:
    """Plain arguments of the objective (see `LossConfig`)."""

    mode: str = "normal_anomalous"
    lambda_anom: float = 1.0
    lambda_recon: float = 1.0
    lambda_reg: float = 20.0
    zeta: float = 1e-6
    include_empty: bool = False
    recon_standardize: bool = True
    unlabeled_mean: str = "per_set"
    split_scale: float = 1.0  # unlabeled cells with d <= split_scale * r are normal (eq. 9: 1)
    synthetic_weight: float = 1.0  # of the synthetic obstacles' own terms in eqs. 10 and 12

    def __post_init__(self):
        if self.split_scale <= 0:
            raise ValueError(f"split_scale must be positive, got {self.split_scale}")
        if self.mode not in LOSS_MODES:
            raise ValueError(f"loss mode '{self.mode}' is not one of {', '.join(LOSS_MODES)}")
        if self.unlabeled_mean not in UNLABELED_MEANS:
            raise ValueError(f"unlabeled_mean '{self.unlabeled_mean}' is not one of {', '.join(UNLABELED_MEANS)}")


def loss_params(cfg) -> LossParams:
    """Factory: plain loss parameters from a `LossConfig`."""
    return LossParams(
        mode=cfg.mode,
        lambda_anom=cfg.lambda_anom,
        lambda_recon=cfg.lambda_recon,
        lambda_reg=cfg.lambda_reg,
        zeta=cfg.zeta,
        include_empty=cfg.include_empty,
        recon_standardize=cfg.recon_standardize,
        unlabeled_mean=cfg.unlabeled_mean,
        split_scale=cfg.split_scale,
        synthetic_weight=cfg.synthetic_weight,
    )


@dataclass
class CellSets:
    """Masks (N,) bool of the cell sets entering the loss terms."""

    positive: torch.Tensor
    unlabeled: torch.Tensor
    normal: torch.Tensor  # pulled in with the positives
    anomalous: torch.Tensor  # pushed out, regressed to 0
    synthetic: torch.Tensor | None = None  # cells of synthetic obstacles: pushed out and regressed to 0, own mean


@dataclass
class LossBreakdown:
    """Total and per-term losses (weighted total; terms unweighted) and the set sizes used."""

    total: torch.Tensor  # scalar, differentiable
    anom: torch.Tensor  # scalar, eq. 10
    recon: torch.Tensor  # scalar, eq. 11
    reg: torch.Tensor  # scalar, eq. 12
    n_pos: int
    n_normal: int
    n_anom: int
    n_unlabeled: int

    def as_floats(self) -> dict[str, float]:
        """Flat dict of plain numbers for logging (metrics.jsonl, progress bars)."""
        return {
            "loss": float(self.total.detach()),
            "anom": float(self.anom.detach()),
            "recon": float(self.recon.detach()),
            "reg": float(self.reg.detach()),
            "n_pos": self.n_pos,
            "n_normal": self.n_normal,
            "n_anom": self.n_anom,
            "n_unlabeled": self.n_unlabeled,
        }


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of values (N,) over mask (N,); 0 (still in the graph) when the mask is empty."""
    m = mask.to(values.dtype)
    return (values * m).sum() / m.sum().clamp(min=1.0)


def cell_sets(
    target: torch.Tensor,
    occupied: torch.Tensor,
    distance: torch.Tensor,
    radius: float | None,
    mode: str = "normal_anomalous",
    include_empty: bool = False,
    split_scale: float = 1.0,
) -> CellSets:
    """Positive / unlabeled / normal / anomalous masks (N,) from G per cell (N,) and distances (N,).

    The unlabeled cells split at split_scale * radius (eq. 9: at the radius itself). Cells of synthetic
    obstacles (G = -2, `gsat.synthetic_obstacles`) form their own set in every mode, whatever their
    distance: eqs. 10 and 12 treat it as a second anomalous set with its own mean.
    """
    if mode not in LOSS_MODES:
        raise ValueError(f"loss mode '{mode}' is not one of {', '.join(LOSS_MODES)}")
    positive = target >= 0.0  # G != -1 (G is -1 or a mean tau in [0, 1])
    unlabeled = ~positive if include_empty else ~positive & occupied
    synthetic = target < -1.5  # G = -2
    if bool(synthetic.any()):
        unlabeled = unlabeled & ~synthetic
    else:
        synthetic = None  # the paper's sets (no synthetic obstacles in this batch)
    none = torch.zeros_like(positive)
    if mode == "none":
        return CellSets(positive, unlabeled, none, none, synthetic)
    if mode == "all_unlabeled":
        return CellSets(positive, unlabeled, none, unlabeled, synthetic)
    if radius is None:
        raise RuntimeError(f"loss mode '{mode}' needs the hypersphere radius: run the radius pass first")
    normal, anomalous = split_unlabeled(distance, unlabeled, split_scale * radius)
    if mode == "anomalous_only":
        normal = none
    return CellSets(positive, unlabeled, normal, anomalous, synthetic)


def anomaly_loss(sq_distance: torch.Tensor, sets: CellSets, zeta: float = 1e-6,
                 unlabeled_mean: str = "per_set", synthetic_weight: float = 1.0) -> torch.Tensor:
    """Eq. 10: mean ||z_p - o||^2 + mean ||z_n - o||^2 + mean (||z_a - o||^2 + zeta)^-1; empty set -> 0.

    Synthetic obstacle cells, when there are any, add synthetic_weight x their own mean push (beyond the paper).

    `unlabeled_mean="unlabeled"`: the normal and anomalous sums are divided by N_u / 2 instead (module doc).
    """
    pull_pos = masked_mean(sq_distance, sets.positive)
    push_each = 1.0 / (sq_distance + zeta)  # (N,)
    push_synthetic = 0.0 if sets.synthetic is None else synthetic_weight * masked_mean(push_each, sets.synthetic)
    if unlabeled_mean == "per_set":
        push = masked_mean(push_each, sets.anomalous)
        return pull_pos + masked_mean(sq_distance, sets.normal) + push + push_synthetic
    half = (0.5 * sets.unlabeled.sum().to(sq_distance.dtype)).clamp(min=0.5)  # N_u / 2 (sums are 0 when N_u = 0)
    pull_normal = (sq_distance * sets.normal.to(sq_distance.dtype)).sum() / half
    push = (push_each * sets.anomalous.to(sq_distance.dtype)).sum() / half
    return pull_pos + pull_normal + push + push_synthetic


def reconstruction_target(q: torch.Tensor, standardize: bool = True, eps: float = 1e-3,
                          rows: torch.Tensor | None = None) -> torch.Tensor:
    """The DETACHED q the head receives (N, D), z-scored per feature over the batch's cells when `standardize`.

    rows (N,) bool: return only those cells (K, D), still z-scored by the statistics of all N cells.
    """
    q = q.detach()
    picked = q if rows is None else q[rows]  # (K, D)
    if not standardize:
        return picked
    mean = q.mean(dim=0)  # (D,)
    var = ((q * q).mean(dim=0) - mean * mean).clamp(min=0.0)  # (D,) population variance; 5x faster than std
    return (picked - mean) / (var.sqrt() + eps)


def reconstruction_loss(recon: torch.Tensor, q: torch.Tensor, positive: torch.Tensor,
                        standardize: bool = True, rows: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 11 as an MSE: squared error averaged over the D feature dims, then over positive cells.

    recon (N, D) for every cell of q (N, D), or (K, D) for the cells `rows` (N,) bool only, which must
    include every positive (the training path reconstructs just the positives: ~10x less head work).

    The target is the detached q the head receives, z-scored per feature over the batch: the backbone
    can lower the loss neither by shrinking its features (the authors' defect) nor by scaling them,
    so the latent must keep the variation of q among positive cells and cannot collapse to a point.
    (Eq. 11's squared norm = D times this value; lambda_recon absorbs it.)
    """
    per_cell = (recon - reconstruction_target(q, standardize, rows=rows)).pow(2).mean(dim=1)  # (K,)
    return masked_mean(per_cell, positive if rows is None else positive[rows])


def regression_loss(tau_pred: torch.Tensor, target: torch.Tensor, sets: CellSets,
                    synthetic_weight: float = 1.0) -> torch.Tensor:
    """Eq. 12: mean (t_p - tau)^2 over positives + mean t_a^2 over anomalous cells; empty set -> 0.

    Synthetic obstacle cells, when there are any, add synthetic_weight x their own mean t^2 (beyond the paper).
    """
    pos = masked_mean((tau_pred - target.clamp(min=0.0)).pow(2), sets.positive)
    anom = masked_mean(tau_pred.pow(2), sets.anomalous)
    if sets.synthetic is not None:
        anom = anom + synthetic_weight * masked_mean(tau_pred.pow(2), sets.synthetic)
    return pos + anom


def gsat_loss(
    latent: torch.Tensor,
    tau_pred: torch.Tensor,
    recon: torch.Tensor,
    q: torch.Tensor,
    target: torch.Tensor,
    occupied: torch.Tensor,
    center: torch.Tensor,
    radius: float | None,
    params: LossParams,
    split_distance: torch.Tensor | None = None,
    recon_rows: torch.Tensor | None = None,
) -> LossBreakdown:
    """Eq. 13: lambda_anom * L_anom + lambda_recon * L_recon + lambda_reg * L_reg over the cells (N,).

    latent (N, L), tau_pred (N,), recon (N, D) or (K, D) at the cells recon_rows (N,) bool (which must
    include every positive), q (N, D), target = G at the cells (N,), occupied (N,), center (L,), radius
    (None allowed for modes `none` and `all_unlabeled`); split_distance (N,): the distances that split
    the unlabeled cells (eq. 9), default ||latent - center||.
    """
    # float32 throughout: under AMP the head emits fp16, where (d^2 + zeta)^-1 can overflow.
    latent, tau_pred, recon, q = latent.float(), tau_pred.float(), recon.float(), q.float()
    sq = (latent - center.to(device=latent.device, dtype=torch.float32)).pow(2).sum(dim=1)  # (N,)
    dist = sq.detach().sqrt() if split_distance is None else split_distance.detach().float()
    sets = cell_sets(target, occupied, dist, radius, params.mode, params.include_empty, params.split_scale)
    anom = anomaly_loss(sq, sets, params.zeta, params.unlabeled_mean, params.synthetic_weight)
    rec = reconstruction_loss(recon, q, sets.positive, params.recon_standardize, recon_rows)
    reg = regression_loss(tau_pred, target, sets, params.synthetic_weight)
    total = params.lambda_anom * anom + params.lambda_recon * rec + params.lambda_reg * reg
    missing = torch.zeros_like(sets.positive) if recon_rows is None else sets.positive & ~recon_rows
    counts = torch.stack([sets.positive.sum(), sets.normal.sum(), sets.anomalous.sum(), sets.unlabeled.sum(),
                          missing.sum()])
    n_pos, n_normal, n_anom, n_unl, n_missing = counts.tolist()  # one device sync
    if n_missing:
        raise ValueError(f"{n_missing} positive cells were not reconstructed (recon_rows must include every positive)")
    return LossBreakdown(
        total=total,
        anom=anom.detach(),
        recon=rec.detach(),
        reg=reg.detach(),
        n_pos=n_pos,
        n_normal=n_normal,
        n_anom=n_anom,
        n_unlabeled=n_unl,
    )
