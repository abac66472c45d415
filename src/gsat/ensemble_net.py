"""K BN-folded GSAT networks of one architecture run as one forward: grouped convs, block-diagonal matrices.

An ensemble of K seeds (`gsat.predict.EnsemblePredictor`) otherwise runs K small networks one after the
other, and on a CPU most of each network's time is per-call overhead, not arithmetic (four 3x3 convs of 16
channels on a 27 x 27 map). `GroupedEnsembleNet` stacks the members' channels: member k owns channels
[k C, (k + 1) C) of every layer. The backbone's convs become convs with `groups=K`, the per-point and
per-pillar linear layers of the encoder one wider matrix, and the 1x1 neck, the head and the skip
block-diagonal matrices. Each member's outputs are its own network's (float rounding: ~1e-6 apart), in one
call per layer instead of K.
"""

from __future__ import annotations

import torch
from torch import nn

from gsat.export import FusedGSATNet, encode_split
from gsat.model.net import pillar_stats_from_offsets


def _architecture(net: FusedGSATNet) -> tuple:
    """What must agree for members to be stacked: grid, layer shapes and conv geometry, skip and latent BN."""
    convs = [(b[0].weight.shape, b[0].stride, b[0].padding, b[0].dilation) for b in net.backbone]
    skip = tuple(net.skip_weight_t.shape) if net.cell_skip != "none" else ()
    return (net.nx, net.ny, tuple(net.point_weight_t.shape), tuple(net.pillar_weight_t.shape), tuple(convs),
            tuple(net.neck_weight.shape), tuple(net.cell_weight_quarter_t.shape), net.cell_skip, skip,
            tuple(net.latent_linear.weight.shape), net.latent_activation)


def can_group(nets: list) -> bool:
    """Whether networks can run as one `GroupedEnsembleNet`: all BN-folded and of one architecture."""
    if len(nets) < 2 or not all(isinstance(n, FusedGSATNet) for n in nets):
        return False
    first = _architecture(nets[0])
    return all(_architecture(n) == first for n in nets[1:])


class GroupedEnsembleNet(nn.Module):
    """K `FusedGSATNet`s of one architecture as one inference network (`encode_pillar_points`, `cell_outputs`)."""

    def __init__(self, nets: list[FusedGSATNet], centers: list[torch.Tensor]):
        super().__init__()
        if not can_group(nets):
            raise ValueError("GroupedEnsembleNet: members must be BN-folded networks of one architecture")
        if len(centers) != len(nets):
            raise ValueError(f"GroupedEnsembleNet: {len(nets)} networks but {len(centers)} centres")
        first = nets[0]
        k = self.members = len(nets)
        self.nx, self.ny, self.cell_skip = first.nx, first.ny, first.cell_skip
        self.latent_dim, self.latent_activation = first.latent_dim, first.latent_activation

        def cat(name: str, dim: int = 0) -> torch.Tensor:
            return torch.cat([getattr(n, name).detach() for n in nets], dim=dim)

        def diag(name: str) -> torch.Tensor:
            return torch.block_diag(*[getattr(n, name).detach() for n in nets])

        # encoder: the members' columns side by side (the inputs are shared): (3, K C), (F_p, K C), (K C,)
        self.register_buffer("point_weight_t", cat("point_weight_t", 1).contiguous())
        self.register_buffer("pillar_weight_t", cat("pillar_weight_t", 1).contiguous())
        self.register_buffer("point_bias", torch.cat([n.point_linear.bias.detach() for n in nets]))
        layers = []
        for i, block in enumerate(first.backbone):
            c0 = block[0]
            conv = nn.Conv2d(k * c0.in_channels, k * c0.out_channels, c0.kernel_size, stride=c0.stride,
                             padding=c0.padding, dilation=c0.dilation, groups=k)
            with torch.no_grad():
                conv.weight.copy_(torch.cat([n.backbone[i][0].weight for n in nets]))  # (K C_out, C_in, 3, 3)
                conv.bias.copy_(torch.cat([n.backbone[i][0].bias for n in nets]))
            layers += [conv, nn.ReLU(inplace=True)]
        self.backbone = nn.Sequential(*layers)
        # 1x1 neck and the head's first layer on the stride-2 rows: block-diagonal (K C, K D), (K D, K H)
        self.register_buffer("neck_weight_t", torch.block_diag(*[n.neck_weight.detach().t() for n in nets]))
        self.register_buffer("neck_bias", torch.cat([n.neck[0].bias.detach() for n in nets]))
        self.register_buffer("cell_weight_quarter_t", diag("cell_weight_quarter_t"))
        self.register_buffer("cell_bias_quarter", cat("cell_bias_quarter"))
        # the skip runs on P rows with wider matrices: batched per member (K, ., .) rather than block-diagonal
        if self.cell_skip == "stats":  # one input for all members: the columns side by side (C_skip, K D)
            self.register_buffer("skip_weight_t", cat("skip_weight_t", 1))
            self.register_buffer("skip_bias", cat("skip_bias"))  # (K D,)
        elif self.cell_skip == "pillar":  # each member's own pillar features: (K, C, D)
            self.register_buffer("skip_weight_t", torch.stack([n.skip_weight_t.detach() for n in nets]))
            self.register_buffer("skip_bias", torch.stack([n.skip_bias.detach() for n in nets])[:, None])  # (K, 1, D)
        if self.cell_skip != "none":
            self.register_buffer("skip_cell_weight_t", torch.stack([n.skip_cell_weight_t.detach() for n in nets]))
        self.register_buffer("latent_weight_t", torch.block_diag(*[n.latent_linear.weight.detach().t() for n in nets]))
        self.register_buffer("latent_bias", torch.cat([n.latent_linear.bias.detach() for n in nets]))  # (K L,)
        if self.latent_activation:
            self.register_buffer("latent_scale", cat("latent_scale"))
            self.register_buffer("latent_shift", cat("latent_shift"))
        self.register_buffer("regression_weight_t",
                             torch.block_diag(*[n.regression.weight.detach().t() for n in nets]))  # (K L, K)
        self.register_buffer("regression_bias", torch.cat([n.regression.bias.detach() for n in nets]))  # (K,)
        self.register_buffer("centers", torch.stack([torch.as_tensor(c, dtype=torch.float32).reshape(-1)
                                                     for c in centers]))  # (K, L)
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()

    upsample_taps = FusedGSATNet.upsample_taps  # the x2 bilinear taps (cached per grid) do not depend on weights

    def train(self, mode: bool = True) -> GroupedEnsembleNet:
        """Stays in eval mode (folded BN statistics)."""
        return super().train(False)

    def encode_pillar_points(self, points: torch.Tensor, offsets: torch.Tensor, counts: torch.Tensor,
                             slots: tuple[torch.Tensor, list[int]] | None = None) -> torch.Tensor:
        """Every member's pillar features (P, K C) from the shared `PillarPoints` (see `gsat.export.encode_split`)."""
        return encode_split(points, offsets, counts, self.point_weight_t, self.pillar_weight_t, self.point_bias, slots)

    def cell_outputs(self, pillar: torch.Tensor, cells: torch.Tensor, offsets: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """tau (P, K) and ||z_k - center_k|| (P, K) of each member at one scan's occupied cells (P,) (linear index)."""
        c = pillar.shape[1]
        flat = pillar.new_zeros((self.nx * self.ny, c)).index_put_((cells,), pillar)  # (nx*ny, K C)
        x = self.backbone(flat.view(1, self.nx, self.ny, c).permute(0, 3, 1, 2))  # (1, K C, h, w) channels_last
        h, w = x.shape[-2:]
        rows = x.permute(0, 2, 3, 1).reshape(h * w, x.shape[1])  # (h*w, K C)
        q = torch.relu_(torch.addmm(self.neck_bias, rows, self.neck_weight_t))  # (h*w, K D)
        hidden = torch.addmm(self.cell_bias_quarter, q, self.cell_weight_quarter_t)  # (h*w, K H) / 4
        taps = self.upsample_taps(h, w).to(cells.device).index_select(1, cells)  # (4, P)
        hid = hidden.index_select(0, taps.reshape(-1)).view(4, -1, hidden.shape[1]).sum(dim=0)  # (P, K H)
        p, k = len(cells), self.members
        if self.cell_skip == "stats":
            if offsets is None:
                raise ValueError("cell_outputs: model.cell_skip=stats needs the pillars' offsets (P, 4)")
            skip = torch.relu_(torch.addmm(self.skip_bias, pillar_stats_from_offsets(offsets), self.skip_weight_t))
            skip = skip.view(p, k, -1).transpose(0, 1)  # (K, P, D)
        elif self.cell_skip == "pillar":
            skip = torch.relu_(torch.baddbmm(self.skip_bias, pillar.view(p, k, -1).transpose(0, 1), self.skip_weight_t))
        if self.cell_skip != "none":  # (K, P, D) @ (K, D, H) -> (P, K H)
            hid = hid + torch.bmm(skip, self.skip_cell_weight_t).transpose(0, 1).reshape(p, -1)
        z = torch.addmm(self.latent_bias, torch.relu(hid), self.latent_weight_t)  # (P, K L)
        act = torch.relu(z * self.latent_scale + self.latent_shift) if self.latent_activation else z
        tau = torch.sigmoid(torch.addmm(self.regression_bias, act, self.regression_weight_t))  # (P, K)
        zk = z.view(p, k, self.latent_dim)  # (P, K, L)
        dist = (zk - self.centers).square_().sum(dim=2).sqrt_()  # (P, K)
        return tau, dist
