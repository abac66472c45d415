"""Positive hypersphere (paper Sec. III-C): centre every k epochs, radius EMA every epoch, unlabeled split.

Protocol for epoch e (the training loop drives it; both passes run on the NON-augmented training set,
model in eval mode, no grad). It runs on the weights epoch e starts from, i.e. at the end of epoch e - 1
(once before epoch 0), so that the validation and checkpoint of epoch e - 1 carry the centre and radius
of the weights they hold:
    if sphere.center_due(e):
        stats = SphereStats(L); for each batch: stats.add(z[positive]); stats.all_reduce()
        sphere.update_center(stats.mean_latent(), e)
    stats = SphereStats(L); for each batch: stats.add(z[positive], sphere.center); stats.all_reduce()
    sphere.update_radius(stats.mean_distance())          # first call: r = mean d_p
    rescale_latent(net.head, sphere, optimizer)          # unit_radius (default): latent unit := r
    ... train epoch e with sphere.center / sphere.radius (split with d <= r: normal, d > r: anomalous)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class HypersphereParams:
    """Plain arguments of the hypersphere (see `HypersphereConfig`)."""

    center_every: int = 5  # k [epochs]
    momentum: float = 0.5  # epsilon of the radius EMA


def hypersphere_params(cfg) -> HypersphereParams:
    """Factory: plain hypersphere parameters from a `HypersphereConfig`."""
    return HypersphereParams(center_every=cfg.center_every, momentum=cfg.radius_momentum)


def latent_distance(z: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """Euclidean distance (N,) of latents (N, L) to the centre (L,) (latent units)."""
    return torch.linalg.vector_norm(z - center.to(device=z.device, dtype=z.dtype), dim=1)


def split_unlabeled(
    distance: torch.Tensor, unlabeled: torch.Tensor, radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks (N,) of normal (unlabeled, d <= r) and anomalous (unlabeled, d > r) cells (eq. 9)."""
    inside = distance.detach() <= radius
    return unlabeled & inside, unlabeled & ~inside


class Hypersphere:
    """Centre o (L,) and radius r of the positive hypersphere, with the paper's update rules."""

    def __init__(self, latent_dim: int = 8, center_every: int = 5, momentum: float = 0.5):
        if center_every < 1:
            raise ValueError(f"center_every must be >= 1 epoch, got {center_every}")
        if not 0.0 <= momentum <= 1.0:
            raise ValueError(f"momentum must lie in [0, 1], got {momentum}")
        self.latent_dim = latent_dim
        self.center_every = center_every
        self.momentum = momentum
        self.center: torch.Tensor | None = None  # (L,) float32, CPU
        self.radius: float | None = None
        self.center_epoch = -1  # epoch of the last centre update
        self.center_updates = 0
        self.radius_updates = 0

    @classmethod
    def from_params(cls, params: HypersphereParams, latent_dim: int = 8) -> Hypersphere:
        """Hypersphere from plain parameters."""
        return cls(latent_dim, params.center_every, params.momentum)

    @property
    def ready(self) -> bool:
        """True once both centre and radius are set."""
        return self.center is not None and self.radius is not None

    def center_due(self, epoch: int) -> bool:
        """Whether the centre must be recomputed before (0-based) `epoch`: no centre yet, or every k epochs."""
        return self.center is None or epoch % self.center_every == 0

    def update_center(self, mean_latent: torch.Tensor, epoch: int) -> None:
        """o <- mean positive latent over the full training set (eq. 7)."""
        center = torch.as_tensor(mean_latent).detach().float().cpu().reshape(-1)
        if center.numel() != self.latent_dim or not torch.isfinite(center).all():
            raise ValueError(f"centre must be {self.latent_dim} finite values, got {center.tolist()}")
        self.center = center
        self.center_epoch = int(epoch)
        self.center_updates += 1

    def update_radius(self, mean_distance: float) -> float:
        """r+ = eps * r- + (1 - eps) * mean d_p (eq. 8); the first update sets r = mean d_p."""
        d = float(mean_distance)
        if not d >= 0.0:  # also rejects NaN
            raise ValueError(f"mean positive distance must be a non-negative number, got {d}")
        self.radius = d if self.radius is None else self.momentum * self.radius + (1.0 - self.momentum) * d
        self.radius_updates += 1
        return self.radius

    def distance(self, z: torch.Tensor) -> torch.Tensor:
        """Distance (N,) of latents (N, L) to the centre."""
        if self.center is None:
            raise RuntimeError("hypersphere centre is not set: run the centre pass first")
        return latent_distance(z, self.center)

    def split(self, z: torch.Tensor, unlabeled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Distances (N,) and normal / anomalous masks (N,) of latents (N, L) among `unlabeled` cells."""
        if not self.ready:
            raise RuntimeError("hypersphere is not initialised: run the centre and radius passes first")
        d = self.distance(z)
        normal, anomalous = split_unlabeled(d, unlabeled, self.radius)
        return d, normal, anomalous

    def state_dict(self) -> dict:
        """Checkpoint state (plain values and one CPU tensor)."""
        return {
            "latent_dim": self.latent_dim,
            "center_every": self.center_every,
            "momentum": self.momentum,
            "center": None if self.center is None else self.center.clone(),
            "radius": self.radius,
            "center_epoch": self.center_epoch,
            "center_updates": self.center_updates,
            "radius_updates": self.radius_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore from `state_dict()` output."""
        if int(state["latent_dim"]) != self.latent_dim:
            raise ValueError(f"checkpoint latent_dim {state['latent_dim']} != model latent_dim {self.latent_dim}")
        self.center_every = int(state["center_every"])
        self.momentum = float(state["momentum"])
        c = state["center"]
        self.center = None if c is None else torch.as_tensor(c).detach().float().cpu().reshape(-1)
        self.radius = None if state["radius"] is None else float(state["radius"])
        self.center_epoch = int(state["center_epoch"])
        self.center_updates = int(state["center_updates"])
        self.radius_updates = int(state["radius_updates"])


def rescale_latent(head, sphere: Hypersphere, optimizer=None) -> float:
    """Change the latent's unit to the radius: z, o and r divided by r, so that r = 1; returns the factor 1/r.

    Function-preserving: the normal/anomalous split (d <= r) is scale-free, and the branches read z
    through a batch norm whose running statistics are rescaled with it. Why: eq. 10 is not
    scale-invariant. Its pull and push gradients (2d and 2/d^3) balance at d = 1; the pull contracts
    the latent every epoch, and once r << 1 the inverse-distance push dominates the split's border,
    every unlabeled cell ends up anomalous and validation F1 falls to ~0.05 within 10 epochs (measured
    on the simulated trail world). With r = 1 at the start of every epoch, eq. 10 acts at its balance
    point. Adam's moments of the rescaled parameters are rescaled to the new gradient units.
    """
    if not sphere.ready or sphere.radius <= 0.0:
        raise RuntimeError("hypersphere is not initialised: run the centre and radius passes first")
    s = 1.0 / sphere.radius
    last = head.encoder[-1]  # Linear(hidden, L): z = W h + b
    bn = head.latent_bn  # BatchNorm1d(L) reading z, or None
    with torch.no_grad():
        for p in (last.weight, last.bias):
            p.mul_(s)
            state = optimizer.state.get(p, {}) if optimizer is not None else {}
            if "exp_avg" in state:  # d loss / d p scales with 1/s
                state["exp_avg"].mul_(1.0 / s)
                state["exp_avg_sq"].mul_(1.0 / s**2)
        if bn is not None and bn.running_mean is not None:
            bn.running_mean.mul_(s)
            bn.running_var.mul_(s * s)
    sphere.center = sphere.center * s
    sphere.radius = 1.0
    return s


class SphereStats:
    """Running sums over a full pass: positive latents (for o) and distances to a centre (for r)."""

    def __init__(self, latent_dim: int = 8):
        self.sum_latent = torch.zeros(latent_dim, dtype=torch.float64)  # (L,)
        self.count = 0.0  # number of positive latents added
        self.sum_distance = 0.0  # sum of ||z - o|| over the latents added with a centre
        self.count_distance = 0.0

    def add(self, z: torch.Tensor, center: torch.Tensor | None = None) -> None:
        """Accumulate positive latents (N, L); with `center` (L,) also their distances to it."""
        z = z.detach()
        self.sum_latent += z.sum(dim=0).double().cpu()
        self.count += float(z.shape[0])
        if center is not None:
            self.sum_distance += float(latent_distance(z, center).double().sum())
            self.count_distance += float(z.shape[0])

    def all_reduce(self, device: torch.device | str | None = None) -> SphereStats:
        """Sum the statistics over DDP ranks (no-op when torch.distributed is not initialised)."""
        if not (dist.is_available() and dist.is_initialized()):
            return self
        if device is None:
            device = "cuda" if dist.get_backend() == "nccl" else "cpu"
        packed = torch.cat(
            [
                self.sum_latent,
                torch.tensor([self.count, self.sum_distance, self.count_distance], dtype=torch.float64),
            ]
        ).to(device)
        dist.all_reduce(packed, op=dist.ReduceOp.SUM)
        packed = packed.cpu()
        n = self.sum_latent.numel()
        self.sum_latent = packed[:n].clone()
        self.count, self.sum_distance, self.count_distance = (float(v) for v in packed[n:])
        return self

    def mean_latent(self) -> torch.Tensor:
        """Mean positive latent (L,) float32."""
        if self.count == 0:
            raise ValueError("no positive cells in the pass: cannot compute the hypersphere centre")
        return (self.sum_latent / self.count).float()

    def mean_distance(self) -> float:
        """Mean distance of the positive latents to the centre they were added with."""
        if self.count_distance == 0:
            raise ValueError("no positive distances in the pass: add latents with a centre first")
        return self.sum_distance / self.count_distance
