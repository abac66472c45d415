"""Traversability head per cell: encoder to the latent z, regression (tau) and reconstruction branches."""

from __future__ import annotations

import torch
from torch import nn


class CellDropout(nn.Module):
    """Inverted dropout like `nn.Dropout`, with the mask drawn from random 16-bit integers.

    The head runs on ~200k cells per batch at 160 x 160: `nn.Dropout`'s bernoulli_ was 10 % of a training
    step. 64-bit random words viewed as four 16-bit draws each cost a third of `torch.rand`'s floats; an
    element is kept when its draw is >= T, so the drop probability is round(65536 p) / 65536 (within
    8e-6 of p).
    """

    def __init__(self, p: float = 0.5):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must lie in [0, 1), got {p}")
        self.p = float(p)
        self.threshold = int(round(self.p * 65536)) - 32768  # P(int16 draw < T) = round(65536 p) / 65536

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x with each element zeroed with probability p and the rest scaled by 1 / (1 - p) (training only)."""
        if not self.training or self.p == 0.0:
            return x
        n = x.numel()
        words = torch.randint(-(2**63), 2**63 - 1, ((n + 3) // 4,), dtype=torch.int64, device=x.device)
        draws = words.view(torch.int16)[:n].view(x.shape)  # uniform over int16 (bar one word value in 2^64)
        mask = (draws >= self.threshold).to(x.dtype).mul_(1.0 / (1.0 - self.p))
        return x * mask  # one multiply forward and one backward

    def extra_repr(self) -> str:
        """p, as nn.Dropout prints it."""
        return f"p={self.p}"


class CellBatchNorm1d(nn.BatchNorm1d):
    """`nn.BatchNorm1d` over cells (N, C) that trains through the (1, C, N) layout: same values and statistics.

    Torch's CPU kernels for (N, C) input are vectorised over channels and fall to a slow path when C is
    not a multiple of 16 (the 8-d latent: backward 5x slower than at C = 16); over (1, C, N) each
    channel is one contiguous row. Returns a transposed view. Eval mode and export use the plain path.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, C) -> BN(x) (N, C)."""
        if not self.training or x.dim() != 2 or self.num_features % 16 == 0 or torch.jit.is_tracing():
            return super().forward(x)
        return super().forward(x.t().unsqueeze(0)).squeeze(0).t()


def linear_bn_relu_drop(d_in: int, d_out: int, dropout: float) -> nn.Sequential:
    """Hidden MLP layer: Linear + BN + ReLU + Dropout (paper: every hidden layer)."""
    return nn.Sequential(nn.Linear(d_in, d_out), nn.BatchNorm1d(d_out), nn.ReLU(), CellDropout(dropout))


class TraversabilityHead(nn.Module):
    """alpha: q -> z (two layers); beta: z -> tau (one layer, sigmoid); h: z -> u (two layers).

    z is the raw output of the encoder's last Linear (distances use it). The two branches read
    BN + ReLU + Dropout of z (the authors' layout; z is a hidden layer of the whole head) when
    `latent_activation` is True, z itself otherwise.
    """

    def __init__(
        self,
        feature_dim: int = 32,
        encoder_hidden: int = 16,
        latent_dim: int = 8,
        recon_hidden: int = 16,
        dropout: float = 0.2,
        latent_activation: bool = True,
    ):
        super().__init__()
        self.encoder = nn.Sequential(
            linear_bn_relu_drop(feature_dim, encoder_hidden, dropout), nn.Linear(encoder_hidden, latent_dim)
        )
        self.latent_act = (
            nn.Sequential(CellBatchNorm1d(latent_dim), nn.ReLU(), CellDropout(dropout))
            if latent_activation
            else nn.Identity()
        )
        self.regression = nn.Linear(latent_dim, 1)
        self.reconstruction = nn.Sequential(
            linear_bn_relu_drop(latent_dim, recon_hidden, dropout), nn.Linear(recon_hidden, feature_dim)
        )

    @property
    def latent_bn(self) -> nn.BatchNorm1d | None:
        """The batch norm that reads z (branch input), or None without the latent activation."""
        return self.latent_act[0] if isinstance(self.latent_act, nn.Sequential) else None

    def forward(self, q: torch.Tensor, recon_rows: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Cells q (N, D) -> latent z (N, 8), tau (N,) in (0, 1), reconstruction u (K, D) of the rows asked.

        recon_rows (N,) bool: reconstruct only these cells (K = its count; the branch's batch norm then
        normalises over them); None: every cell (K = N).
        """
        z = self.encoder(q)  # (N, 8)
        h = self.latent_act(z)  # (N, 8)
        tau = torch.sigmoid(self.regression(h)).squeeze(-1)  # (N,)
        recon = self.reconstruction(h if recon_rows is None else h[recon_rows])  # (K, D)
        return z, tau, recon
