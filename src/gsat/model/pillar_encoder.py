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


def update_running_stats(bn: nn.BatchNorm1d, mean: torch.Tensor, var: torch.Tensor, n: int) -> None:
    """BatchNorm1d's update of running mean / unbiased variance from batch moments (momentum, or cumulative)."""
    with torch.no_grad():
        bn.num_batches_tracked += 1
        f = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
        unbiased = var * (n / max(n - 1, 1))
        bn.running_mean.mul_(1.0 - f).add_(mean.to(bn.running_mean.dtype), alpha=f)
        bn.running_var.mul_(1.0 - f).add_(unbiased.to(bn.running_var.dtype), alpha=f)


def linear_bn_affine(x: torch.Tensor, weight: torch.Tensor, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel scale and shift (C,) with BN(x W^T) = (x W^T) * scale + shift, for data rows x (N, F), W (C, F).

    In training mode the batch statistics come from the F x F moments of x (mean W m, variance diag(W S W^T)),
    with BatchNorm1d's running-statistics update: the same values and gradients (to W, the BN affine and, when
    x requires grad, to x through the statistics too) as BN on the N x C products, without a pass over them.
    Eval mode: running statistics.
    """
    if bn.training or not bn.track_running_stats or bn.running_mean is None:
        xd = x.float()  # the gradient flows through the statistics when x carries one
        m = xd.mean(dim=0)  # (F,)
        xc = xd - m
        cov = xc.T @ xc / max(len(xd), 1)  # (F, F) population covariance
        mean = weight @ m  # (C,)
        var = ((weight @ cov) * weight).sum(dim=1).clamp(min=0.0)  # (C,) = diag(W cov W^T)
        if bn.training and bn.track_running_stats:
            update_running_stats(bn, mean.detach(), var.detach(), len(xd))
    else:
        mean, var = bn.running_mean, bn.running_var
    scale = bn.weight.float() / torch.sqrt(var + bn.eps)  # (C,)
    return scale, bn.bias.float() - mean * scale


class RowProduct(torch.autograd.Function):
    """x W^T for many narrow rows x (K, F) and a small W (C, F), with the weight gradient taken as (x^T g)^T.

    Autograd's weight gradient of a matmul is g^T x, a (C, K) x (K, F) product; with F = 7 point features
    MKL runs it at a third of the speed of x^T g (K = 540k points: 22 ms against 8 ms on two cores, ~8 % of a
    CPU training step). Same values up to float summation order.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, w)
        return x @ w.T  # (K, C)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, w = ctx.saved_tensors
        gx = grad @ w if ctx.needs_input_grad[0] else None  # (K, F)
        gw = (x.T @ grad).T if ctx.needs_input_grad[1] else None  # (C, F)
        return gx, gw


def row_product(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """x W^T (K, C) of rows x (K, F) and W (C, F); on CPU under autograd by `RowProduct` (cheaper weight gradient)."""
    if not torch.is_grad_enabled() or x.device.type != "cpu" or torch.is_autocast_enabled(x.device.type):
        return x @ w.T
    return RowProduct.apply(x, w)


class SegmentMax(torch.autograd.Function):
    """Max over contiguous row segments (K, C) -> (P, C), lengths (P,) >= 1, with a cheaper backward than torch's.

    The gradient of a segment's max goes to the rows equal to it, split evenly among tied rows (as `amax`
    does; `torch.segment_reduce`'s own backward does not always split it). A mask of those rows is kept from
    the forward pass, so the backward is one gather and one product (torch's backward of the max was ~10 %
    of a CPU training step); tie counts are computed only when some segment has a tie (exactly equal rows:
    duplicate points). The mask is kept in the rows' dtype: comparing into it, counting its non-zero words
    and multiplying by it cost half of what a bool mask does (its conversion and int64 sum, ~15 ms a step).
    """

    @staticmethod
    def forward(ctx, rows: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        best = torch.segment_reduce(rows, "max", lengths=lengths, unsafe=True)  # (P, C)
        if ctx.needs_input_grad[0]:
            owner = torch.repeat_interleave(torch.arange(len(lengths), device=lengths.device), lengths,
                                            output_size=len(rows))  # (K,) segment of each row
            hit = torch.empty_like(rows)  # (K, C) 1 where a row attains its segment's max, else 0
            torch.eq(rows, best.index_select(0, owner), out=hit)
            share = None
            words = hit.view(torch.int32) if hit.dtype == torch.float32 else hit  # 1.0f is a non-zero word
            if int(torch.count_nonzero(words)) != best.numel():  # a tie: split the gradient among the tied rows
                ties = torch.segment_reduce(hit, "sum", lengths=lengths, unsafe=True)  # (P, C)
                share = ties.reciprocal()
            ctx.save_for_backward(hit, owner, share)
        return best

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        hit, owner, share = ctx.saved_tensors
        if share is not None:
            grad = grad * share
        return grad.index_select(0, owner).mul_(hit), None


class PillarSkip(nn.Module):
    """ReLU(BN(W v)) per pillar of its input rows v (P, F) (`model.cell_skip`), BN by `linear_bn_affine`."""

    def __init__(self, in_features: int, channels: int):
        super().__init__()
        self.linear = nn.Linear(in_features, channels, bias=False)
        self.bn = nn.BatchNorm1d(channels)

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        """(P, F) -> (P, C); one (P, F) x (F, C) product, the BN statistics from the F x F moments.

        Rows that carry a gradient (the `pillar` skip's pillar features) get it through the moments as
        well, so the result and its gradients are those of Linear + BN + ReLU (about 30 % cheaper on CPU
        than BN over the (P, C) products, which was ~10 % of a training step).
        """
        w = self.linear.weight.float()  # (C, F)
        scale, shift = linear_bn_affine(rows, w, self.bn)
        return torch.relu(torch.addmm(shift, rows.float(), (w * scale[:, None]).T))  # (P, C)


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

    def forward(self, features: torch.Tensor, counts: torch.Tensor, with_eval: bool = False):
        """Pillar features (P, C) from counts (P,) >= 1 and points: padded (P, M, 7), real points first, or the
        real points alone (K, 7), pillar-major (a training batch from `PillarPoints`, no padding to strip).

        with_eval: also return the eval-mode features (P, C), detached (see `encode_points`).
        """
        if exporting():
            return self.forward_dense(features, counts)
        if features.dim() == 2:
            real = features  # (K, 7)
        else:
            real = features[point_mask(counts, features.shape[1])]  # (K, 7), pillar-major, contiguous
        return self.encode_points(real, counts, with_eval)

    def encode_points(self, real: torch.Tensor, counts: torch.Tensor, with_eval: bool = False):
        """max over each pillar's points of ReLU(BN(W x)), from real points (K, 7) and counts (P,): (P, C).

        BN + ReLU is a monotone map per channel (increasing where the BN scale gamma / sigma >= 0,
        decreasing elsewhere), so the max over a pillar's points is taken of W x first (its min where
        the scale is negative) and BN + ReLU run on the P pillars instead of the K points. The BN
        statistics over the points come from the 7 x 7 moments of x (mean W m, variance diag(W S W^T)),
        with BatchNorm1d's running-statistics update. Same values and gradients as BN on every point,
        cheaper forward + backward (BN on ~700k points x 16 was a fifth of a training step).

        with_eval: also return, detached, what eval mode (running statistics, as updated by this call)
        gives the same points. The sign of the BN scale is the sign of gamma in either mode, so both
        share the max over the points and eval mode costs one affine map + ReLU on the P pillars.
        """
        bn = self.bn
        w = self.linear.weight.float()  # (C, 7)
        scale, shift = linear_bn_affine(real, w, bn)  # (C,) each
        # Segments = pillars (counts >= 1 each): ~3x faster fwd+bwd on CPU than scatter_reduce amax.
        sign = torch.where(scale >= 0, 1.0, -1.0).detach()  # (C,): max of W x, or of -W x where scale < 0
        t = row_product(real.float(), w * sign[:, None])  # (K, C) sign * W x; float32 for the reduction under autocast
        best = SegmentMax.apply(t, counts)  # (P, C)
        out = torch.relu(best * (scale * sign) + shift)  # (P, C); scale * sign = |scale|
        if not with_eval:
            return out
        if bn.running_mean is None:  # no running statistics: eval mode normalises by the batch too
            return out, out.detach()
        with torch.no_grad():
            scale_e = bn.weight.float() / torch.sqrt(bn.running_var.float() + bn.eps)  # (C,), same sign as scale
            shift_e = bn.bias.float() - bn.running_mean.float() * scale_e
            out_eval = torch.relu(best.detach() * (scale_e * sign) + shift_e)  # (P, C)
        return out, out_eval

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
    return flat.reshape(batch_size, nx, ny, c).permute(0, 3, 1, 2)  # (B, C, nx, ny), strides of NHWC (channels_last)
