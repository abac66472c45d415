"""2D backbone (one stride-2 conv, three convs) and neck (1x1 conv, bilinear x2 back to the grid)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn_relu(c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """Conv (no bias) + BN + ReLU with 'same' padding."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def upsample_aligned(x: torch.Tensor, nx: int, ny: int) -> torch.Tensor:
    """Bilinear x2 of a stride-2 map (B, C, h, w) back to (B, C, nx, ny), cell i sampled at coarse i/2.

    A stride-2, pad-1, 3x3 conv centres its output j on input cell 2j, so output cell i reads the coarse
    map at i/2 exactly: align_corners on size (2h-1, 2w-1), then the last row/column replicated when
    nx (ny) is even (h = ceil(nx / 2)). Works for odd and even grids alike.
    """
    h, w = x.shape[-2:]
    y = F.interpolate(x, size=(2 * h - 1, 2 * w - 1), mode="bilinear", align_corners=True)  # (B, C, 2h-1, 2w-1)
    pad_x, pad_y = nx - (2 * h - 1), ny - (2 * w - 1)  # 0 (odd) or 1 (even)
    if pad_x or pad_y:
        y = F.pad(y, (0, pad_y, 0, pad_x), mode="replicate")  # (B, C, nx, ny)
    return y


class Backbone(nn.Module):
    """Stride-2 3x3 conv C -> C then `n_convs` 3x3 convs C -> C, each with BN + ReLU."""

    def __init__(self, in_channels: int = 16, channels: int = 16, n_convs: int = 3):
        super().__init__()
        layers = [conv_bn_relu(in_channels, channels, stride=2)]
        layers += [conv_bn_relu(channels, channels) for _ in range(n_convs)]
        self.layers = nn.Sequential(*layers)

    def forward(self, canvas: torch.Tensor) -> torch.Tensor:
        """(B, C_in, nx, ny) -> (B, C, ceil(nx/2), ceil(ny/2))."""
        return self.layers(canvas)


class Neck(nn.Module):
    """1x1 conv C -> D + BN + ReLU, then bilinear x2 back to the grid: q in R^D per cell."""

    def __init__(self, in_channels: int = 16, feature_dim: int = 32):
        super().__init__()
        self.proj = conv_bn_relu(in_channels, feature_dim, kernel=1)

    def forward(self, x: torch.Tensor, nx: int, ny: int) -> torch.Tensor:
        """(B, C, h, w) -> q (B, D, nx, ny)."""
        return upsample_aligned(self.proj(x), nx, ny)
