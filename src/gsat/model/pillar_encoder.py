"""Pillar feature net (1x1 conv, BN, ReLU, max over points) and the batched scatter to the BEV canvas."""

from __future__ import annotations

import torch
from torch import nn


def point_mask(counts: torch.Tensor, max_points: int) -> torch.Tensor:
    """Mask (P, M) bool of the real (not zero-padded) points of each pillar."""
    slots = torch.arange(max_points, device=counts.device)  # (M,)
    return slots[None, :] < counts[:, None]  # (P, M)


def exporting() -> bool:
    """True while tracing for TorchScript/ONNX export (selects the export-friendly dense path)."""
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


class PillarEncoder(nn.Module):
    """Per-point 1x1 conv 7 -> C, BN, ReLU, then max over the pillar's points; padding is masked.

    The default path runs on the real points only (gather, linear, BN, ReLU, segment max), so the
    zero-padded slots enter neither the max nor the BN statistics and cost nothing. While exporting,
    a dense path (all M slots, BN with running statistics, padding zeroed before the max) computes
    the same eval-mode result with ops ONNX opset 17 has (no boolean indexing, no scatter-max).
    """

    def __init__(self, in_features: int = 7, channels: int = 16):
        super().__init__()
        self.linear = nn.Linear(in_features, channels, bias=False)  # == Conv1d(7, C, 1), BN follows
        self.bn = nn.BatchNorm1d(channels)
        self.channels = channels

    def forward(self, features: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """Pillar features (P, C) from counts (P,) >= 1 and points: padded (P, M, 7), real points first, or the
        real points alone (K, 7), pillar-major (a training batch from `PillarPoints`, no padding to strip)."""
        if exporting():
            return self.forward_dense(features, counts)
        if features.dim() == 2:
            real = features  # (K, 7)
        else:
            real = features[point_mask(counts, features.shape[1])]  # (K, 7), pillar-major, contiguous
        x = torch.relu(self.bn(self.linear(real)))  # (N_real, C)
        # Segments = pillars (counts >= 1 each): ~3x faster fwd+bwd on CPU than scatter_reduce amax.
        # float32 for the reduction (no-op on CPU; under CUDA autocast x may be fp16).
        return torch.segment_reduce(x.float(), "max", lengths=counts, unsafe=True)  # (P, C)

    def forward_dense(self, features: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """Export path, eval mode only: all (P, M) slots through BN, padding zeroed before the max."""
        if self.training:
            raise RuntimeError("PillarEncoder.forward_dense needs eval mode (BN running statistics)")
        p, m, _ = features.shape
        x = self.bn(self.linear(features).reshape(p * m, self.channels)).reshape(p, m, self.channels)
        x = torch.relu(x) * point_mask(counts, m)[..., None].to(x.dtype)  # (P, M, C)
        return x.amax(dim=1)  # (P, C); every pillar has >= 1 real point, so zeros never win


def linear_cell_index(coords: torch.Tensor, nx: int, ny: int) -> torch.Tensor:
    """Linear index (N,) = (b * nx + ix) * ny + iy of cells (N, 3) [b, ix, iy]."""
    return (coords[:, 0] * nx + coords[:, 1]) * ny + coords[:, 2]


def scatter_to_canvas(
    pillar_features: torch.Tensor, coords: torch.Tensor, batch_size: int, nx: int, ny: int
) -> torch.Tensor:
    """BEV canvas (B, C, nx, ny) with pillar features (P, C) at coords (P, 3) [b, ix, iy], zeros elsewhere."""
    c = pillar_features.shape[1]
    flat = pillar_features.new_zeros((batch_size * nx * ny, c))  # (B*nx*ny, C)
    flat = flat.index_put((linear_cell_index(coords, nx, ny),), pillar_features)  # one write per pillar
    return flat.reshape(batch_size, nx, ny, c).permute(0, 3, 1, 2).contiguous()  # (B, C, nx, ny)
