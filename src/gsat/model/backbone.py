"""2D backbone (one stride-2 conv, three convs by default) and neck (1x1 conv, bilinear x2 back to the grid)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from gsat.model.pillar_encoder import exporting


def conv_bn_relu(c_in: int, c_out: int, kernel: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """Conv (no bias) + BN + ReLU with 'same' padding."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=dilation * (kernel // 2), dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def upsample_aligned(x: torch.Tensor, nx: int, ny: int, pad: bool = True) -> torch.Tensor:
    """Bilinear x2 of a stride-2 map (B, C, h, w) back to (B, C, nx, ny), cell i sampled at coarse i/2.

    A stride-2, pad-1, 3x3 conv centres its output j on input cell 2j, so output cell i reads the coarse
    map at i/2 exactly: align_corners on size (2h-1, 2w-1), then the last row/column replicated when
    nx (ny) is even (h = ceil(nx / 2)). Works for odd and even grids alike.

    pad=False: stop before the replication, (B, C, 2h-1, 2w-1); a reader of cells then clamps their
    indices to it (`GSATNet.gather_cells`), which reads the same values without the pad's copy.
    """
    h, w = x.shape[-2:]
    y = F.interpolate(x, size=(2 * h - 1, 2 * w - 1), mode="bilinear", align_corners=True)  # (B, C, 2h-1, 2w-1)
    pad_x, pad_y = nx - (2 * h - 1), ny - (2 * w - 1)  # 0 (odd) or 1 (even)
    if pad and (pad_x or pad_y):
        y = F.pad(y, (0, pad_y, 0, pad_x), mode="replicate")  # (B, C, nx, ny)
    return y


def sample_aligned(hidden: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """`upsample_aligned(hidden)` read only at cells (P, 3) [b, ix, iy]: features (P, C) of hidden (B, C, h, w).

    Cell i of the full grid reads the coarse map at i / 2: coarse cell i / 2 for even i, the mean of
    (i - 1) / 2 and (i + 1) / 2 for odd i, the last coarse cell where i + 1 runs past it (replicate pad).
    """
    b, c, h, w = hidden.shape
    flat = hidden.permute(0, 2, 3, 1).reshape(b * h * w, c)  # (B*h*w, C); a view for channels_last input
    ix, iy = coords[:, 1], coords[:, 2]
    i0, j0 = torch.div(ix, 2, rounding_mode="trunc"), torch.div(iy, 2, rounding_mode="trunc")  # coords >= 0
    i1 = torch.clamp(ix - i0, max=h - 1)  # ix - ix // 2 = i0 + (ix odd)
    j1 = torch.clamp(iy - j0, max=w - 1)
    base = coords[:, 0] * (h * w)
    rows0, rows1 = base + i0 * w, base + i1 * w
    idx = (rows0 + j0, rows0 + j1, rows1 + j0, rows1 + j1)  # the 4 neighbours (P,) each
    if exporting():  # onnxruntime: four Gathers beat Concat + one Gather + Split
        v = [flat.index_select(0, i) for i in idx]
    else:  # eager: one gather of (4P,) rows
        v = flat.contiguous().index_select(0, torch.cat(idx)).reshape(4, -1, c).unbind(0)
    return 0.25 * ((v[0] + v[1]) + (v[2] + v[3]))  # (P, C); exactly v00 where i1 == i0 and j1 == j0


def folded_bn(weight: torch.Tensor, bias: torch.Tensor | None, bn: nn.BatchNorm1d | nn.BatchNorm2d
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of a conv / linear layer (out channels first) with the eval-mode BN after it folded in."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)  # (C_out,)
    shift = bn.bias - bn.running_mean * scale
    if bias is not None:
        shift = shift + bias * scale
    return weight * scale.view(-1, *([1] * (weight.dim() - 1))), shift


class Backbone(nn.Module):
    """Stride-2 3x3 conv C -> C then `n_convs` 3x3 convs C -> C (dilated by `dilation`), each with BN + ReLU.

    Receptive field of a stride-2 output cell: 3 + 4 * dilation * n_convs grid cells (15 by default, 2.25 m
    at 0.15 m).
    """

    def __init__(self, in_channels: int = 16, channels: int = 16, n_convs: int = 3, dilation: int = 1):
        super().__init__()
        if n_convs < 0 or dilation < 1:
            raise ValueError(f"backbone: n_convs must be >= 0 and dilation >= 1, got {n_convs}, {dilation}")
        layers = [conv_bn_relu(in_channels, channels, stride=2)]
        layers += [conv_bn_relu(channels, channels, dilation=dilation) for _ in range(n_convs)]
        self.layers = nn.Sequential(*layers)

    def forward(self, canvas: torch.Tensor) -> torch.Tensor:
        """(B, C_in, nx, ny) -> (B, C, ceil(nx/2), ceil(ny/2))."""
        return self.layers(canvas)


class Neck(nn.Module):
    """1x1 conv C -> D + BN + ReLU, then bilinear x2 back to the grid: q in R^D per cell."""

    def __init__(self, in_channels: int = 16, feature_dim: int = 32):
        super().__init__()
        self.proj = conv_bn_relu(in_channels, feature_dim, kernel=1)

    def forward(self, x: torch.Tensor, nx: int, ny: int, pad: bool = True) -> torch.Tensor:
        """(B, C, h, w) -> q (B, D, nx, ny); without `pad` the last row / column of an even grid is left out."""
        return upsample_aligned(self.proj(x), nx, ny, pad)
