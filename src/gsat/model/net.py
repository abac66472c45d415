"""GSATNet: pillar encoder -> BEV canvas -> backbone/neck (q) -> per-cell head; dense maps for inference."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from gsat.bev import N_FEATURES, n_point_features
from gsat.model.backbone import Backbone, Neck, folded_bn, upsample_aligned
from gsat.model.head import TraversabilityHead
from gsat.model.pillar_encoder import PillarEncoder, PillarSkip, linear_cell_index, scatter_to_canvas

CELL_SKIPS = ("none", "pillar", "stats")  # model.cell_skip
N_PILLAR_STATS = 4  # mean x_l, mean y_l, mean z, sigma_z


def pillar_stats(features: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Per-pillar statistics (P, 4) [mean x_l, mean y_l, mean z, sigma_z] [m] from the point features.

    features: padded (P, M, 7) or the real points (K, 7), pillar-major; every point of a pillar carries its
    pillar's means (columns 0-2 minus 3-5) and sigma_z (column 6), so the first point of each gives them.
    """
    first = features[:, 0] if features.dim() == 3 else features.index_select(0, torch.cumsum(counts, 0) - counts)
    return torch.cat([first[:, 0:3] - first[:, 3:6], first[:, 6:7]], dim=1)


def pillar_stats_from_offsets(offsets: torch.Tensor) -> torch.Tensor:
    """`pillar_stats` (P, 4) from `PillarPoints.offsets` (P, 4) [-mean x_l, -mean y_l, -mean z, sigma_z]."""
    return torch.cat([-offsets[:, :3], offsets[:, 3:4]], dim=1)


class CellOutput(NamedTuple):
    """Head outputs on the selected cells (training path)."""

    q: torch.Tensor  # (N, D) neck features the head receives (not detached)
    latent: torch.Tensor  # (N, L) z, before any BN/ReLU
    tau: torch.Tensor  # (N,) predicted traversability in (0, 1)
    recon: torch.Tensor  # (K, D) reconstruction of q at the rows recon_rows (all N rows when it is None)
    cells: torch.Tensor  # (N, 3) int64 [b, ix, iy]
    occupied: torch.Tensor  # (N,) bool, the cell holds at least one point
    recon_rows: torch.Tensor | None = None  # (N,) bool, the cells reconstructed; None = every cell
    latent_eval: torch.Tensor | None = None  # (N, L) z of the network in eval mode, no grad (eval_features=True)


class DenseMaps(NamedTuple):
    """Dense per-cell maps (inference path); cells without points are NaN when empty cells are unknown."""

    tau: torch.Tensor  # (B, nx, ny) predicted traversability
    distance: torch.Tensor  # (B, nx, ny) ||z - o|| to the given centre (latent units)
    latent: torch.Tensor  # (B, nx, ny, L)
    occupied: torch.Tensor  # (B, nx, ny) bool


def all_cells(batch_size: int, nx: int, ny: int, device: torch.device) -> torch.Tensor:
    """Every cell (B*nx*ny, 3) [b, ix, iy] in linear-index order."""
    b, ix, iy = torch.meshgrid(
        torch.arange(batch_size, device=device),
        torch.arange(nx, device=device),
        torch.arange(ny, device=device),
        indexing="ij",
    )
    return torch.stack([b.reshape(-1), ix.reshape(-1), iy.reshape(-1)], dim=1)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


class GSATNet(nn.Module):
    """PointPillars-style feature extractor g (q in R^D per cell) and the traversability head."""

    def __init__(
        self,
        nx: int,
        ny: int,
        in_features: int = 7,
        pillar_channels: int = 16,
        backbone_channels: int = 16,
        feature_dim: int = 32,
        encoder_hidden: int = 16,
        latent_dim: int = 8,
        recon_hidden: int = 16,
        dropout: float = 0.2,
        latent_activation: bool = True,
        cell_skip: str = "none",
        backbone_convs: int = 3,
        backbone_dilation: int = 1,
        permeability: bool = False,
        slope: bool = False,
    ):
        super().__init__()
        # The feature layout (`gsat.bev.feature_spread`): eq. 4's 7, then z - ground, then the permeability,
        # then the local slope.
        self.permeability_feature = bool(permeability)
        self.slope_feature = bool(slope)
        ground = in_features - N_FEATURES - self.permeability_feature - self.slope_feature  # 1 with z - ground
        self.ground_feature = ground == 1
        if ground not in (0, 1):
            raise ValueError(f"in_features {in_features}: 7 (eq. 4), + 1 with the ground height, + 1 with "
                             f"the permeability (permeability={permeability}), + 1 with the slope (slope={slope})")
        if cell_skip not in CELL_SKIPS:
            raise ValueError(f"cell_skip must be one of {', '.join(CELL_SKIPS)}, got {cell_skip!r}")
        self.cell_skip = cell_skip
        self.nx, self.ny = int(nx), int(ny)
        self.latent_dim = latent_dim
        self.pillar_encoder = PillarEncoder(in_features, pillar_channels)
        self.backbone = Backbone(pillar_channels, backbone_channels, backbone_convs, backbone_dilation)
        self.neck = Neck(backbone_channels, feature_dim)
        skip_in = {"pillar": pillar_channels, "stats": N_PILLAR_STATS}.get(cell_skip)
        self.skip = None if skip_in is None else PillarSkip(skip_in, feature_dim)  # Linear, BN over pillars, ReLU
        self.head = TraversabilityHead(
            feature_dim, encoder_hidden, latent_dim, recon_hidden, dropout, latent_activation
        )

    def feature_map(
        self, features: torch.Tensor, coords: torch.Tensor, counts: torch.Tensor, batch_size: int
    ) -> torch.Tensor:
        """q (B, D, nx, ny) from pillars: features (P, M, 7), coords (P, 3) [b, ix, iy], counts (P,)."""
        pillar = self.pillar_encoder(features, counts)  # (P, C)
        return self.pillar_feature_map(pillar, coords, batch_size, self.skip_rows(pillar, features, counts))

    def skip_rows(self, pillar: torch.Tensor, features: torch.Tensor, counts: torch.Tensor) -> torch.Tensor | None:
        """The skip's per-pillar input: pillar features (P, C), `pillar_stats` (P, 4), or None without a skip."""
        if self.cell_skip == "stats":
            return pillar_stats(features, counts)
        return pillar if self.cell_skip == "pillar" else None

    def pillar_feature_map(self, pillar: torch.Tensor, coords: torch.Tensor, batch_size: int,
                           skip_rows: torch.Tensor | None = None) -> torch.Tensor:
        """q (B, D, nx, ny) from pillar features (P, C) at coords (P, 3): canvas -> backbone -> neck (+ skip).

        skip_rows: the skip's input (`skip_rows`); its output is added at the pillars' cells (0 on empty cells).
        """
        q = self.backbone_map(pillar, coords, batch_size)
        if self.skip is None:
            return q
        return q + scatter_to_canvas(self.skip(skip_rows), coords, batch_size, self.nx, self.ny)

    def backbone_map(self, pillar: torch.Tensor, coords: torch.Tensor, batch_size: int,
                     pad: bool = True) -> torch.Tensor:
        """The backbone and neck's q (B, D, nx, ny) of pillar features (P, C) at coords (P, 3), without the skip.

        pad=False: the neck's map before its replicated last row / column (`upsample_aligned`), for
        `gather_cells` alone (the training forward: the pad's copy and its backward were ~5 % of a step).
        """
        canvas = scatter_to_canvas(pillar, coords, batch_size, self.nx, self.ny)  # (B, C, nx, ny)
        return self.neck(self.backbone(canvas), self.nx, self.ny, pad)  # (B, D, nx, ny) or (B, D, 2h-1, 2w-1)

    def gather_cells(self, q: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Per-cell features (N, D) of q (B, D, nx, ny) at cells (N, 3) [b, ix, iy].

        A map short of the grid by its replicated last row / column (`backbone_map(pad=False)`) is read
        with the indices clamped to it: the values of the padded map.
        """
        b, d, h, w = q.shape
        if not (0 <= self.nx - h <= 1 and 0 <= self.ny - w <= 1):
            raise ValueError(f"gather_cells: a ({h}, {w}) map does not fit the {self.nx} x {self.ny} grid")
        bi, ix, iy = cells.unbind(1)
        if (h, w) != (self.nx, self.ny):  # the replicated last row / column: read the one before it
            ix, iy = ix.clamp(max=h - 1), iy.clamp(max=w - 1)
        flat = q.permute(0, 2, 3, 1).reshape(b * h * w, d)  # (B*h*w, D)
        return flat.index_select(0, (bi * h + ix) * w + iy)  # (N, D), `linear_cell_index` on the (h, w) map

    def forward(
        self,
        features: torch.Tensor,
        coords: torch.Tensor,
        counts: torch.Tensor,
        batch_size: int,
        include_empty: bool = False,
        recon_where: torch.Tensor | None = None,
        eval_features: bool = False,
    ) -> CellOutput:
        """Training forward: the head runs on occupied cells (pillar order), or on all cells if include_empty.

        recon_where (B, nx, ny) bool: the cells whose reconstruction is wanted (training: the positives,
        the only cells eq. 11 reads); None reconstructs every cell. eval_features: also `latent_eval`, the z
        of the same cells from the network in eval mode (BN running statistics), without grad; the
        pillar encoder's max over the points is shared, the rest runs once more (`eval_cell_latents`).
        """
        pillar_eval = None
        if eval_features:
            pillar, pillar_eval = self.pillar_encoder(features, counts, with_eval=True)  # (P, C) each
        else:
            pillar = self.pillar_encoder(features, counts)  # (P, C)
        q_map = self.backbone_map(pillar, coords, batch_size, pad=False)  # (B, D, <=nx, <=ny) without the skip
        if include_empty:
            cells = all_cells(batch_size, self.nx, self.ny, features.device)  # (B*nx*ny, 3)
            occupied = torch.zeros(len(cells), dtype=torch.bool, device=features.device)
            occupied[linear_cell_index(coords, self.nx, self.ny)] = True
        else:
            cells = coords  # (P, 3): pillars are unique per cell
            occupied = torch.ones(len(cells), dtype=torch.bool, device=features.device)
        q = self.gather_cells(q_map, cells)  # (N, D)
        skip_rows = self.skip_rows(pillar, features, counts)  # (P, C_skip) or None
        if self.skip is not None:  # added per pillar: its BN normalises over the pillars only
            skip = self.skip(skip_rows)  # (P, D)
            q = q.index_add(0, linear_cell_index(coords, self.nx, self.ny), skip) if include_empty else q + skip
        rows = None
        if recon_where is not None:
            rows = recon_where[cells[:, 0], cells[:, 1], cells[:, 2]]  # (N,)
            rows[:2] = True  # the branch's batch norm needs >= 2 rows in training (and NaNs on none); no sync
        z, tau, recon = self.head(q, rows)
        z_eval = None
        if pillar_eval is not None:
            eval_rows = skip_rows if self.cell_skip == "stats" else self.skip_rows(pillar_eval, features, counts)
            z_eval = self.eval_cell_latents(pillar_eval, coords, batch_size, cells, include_empty, eval_rows)
        return CellOutput(q=q, latent=z, tau=tau, recon=recon, cells=cells, occupied=occupied, recon_rows=rows,
                          latent_eval=z_eval)

    @torch.inference_mode()
    def eval_cell_latents(self, pillar: torch.Tensor, coords: torch.Tensor, batch_size: int, cells: torch.Tensor,
                          include_empty: bool = False, skip_rows: torch.Tensor | None = None) -> torch.Tensor:
        """Latents z (N, L) at cells (N, 3) of the network in eval mode, from eval-mode pillar features (P, C).

        cells: the pillars' own coords, or with include_empty every cell in linear-index order (`all_cells`);
        skip_rows: the skip's input from the eval-mode pillar features (`skip_rows`).

        = `dense_maps(...).latent` at the cells (within float rounding) in any module mode: every BN is
        folded into the conv or linear before it (running statistics), dropout is off, and the neck's 1x1
        conv and the head's first linear run on the stride-2 map, so the x2 upsample interpolates the
        head's 16 hidden channels instead of q's 32 (they commute: the bilinear weights sum to one), read
        at the cells (one upsample and one gather: 3x faster than four gathers per cell at 160 x 160,
        batch 12); the per-pillar skip (`cell_skip`) adds its
        share of that layer at the pillars' cells. No module state is read but weights and running statistics; nothing
        is written.
        """
        x = scatter_to_canvas(pillar, coords, batch_size, self.nx, self.ny)  # (B, C, nx, ny) channels_last
        for block in self.backbone.layers:
            conv = block[0]
            w, b = folded_bn(conv.weight, None, block[1])
            x = torch.relu_(F.conv2d(x, w, b, conv.stride, conv.padding, conv.dilation))  # (B, C, h, w)
        bsz, c, h, w_ = x.shape
        rows = x.permute(0, 2, 3, 1).reshape(bsz * h * w_, c)  # (B*h*w, C), a view when channels_last
        w, b = folded_bn(self.neck.proj[0].weight, None, self.neck.proj[1])  # (D, C, 1, 1), (D,)
        q = torch.relu_(torch.addmm(b, rows, w[:, :, 0, 0].t()))  # (B*h*w, D) q on the stride-2 map
        first = self.head.encoder[0]  # Linear(D, H) + BN + ReLU + Dropout
        w, b = folded_bn(first[0].weight, first[0].bias, first[1])  # (H, D), (H,)
        hidden = torch.addmm(b, q, w.t()).view(bsz, h, w_, -1).permute(0, 3, 1, 2)  # (B, H, h, w) channels_last
        hidden = self.gather_cells(upsample_aligned(hidden, self.nx, self.ny, pad=False), cells)  # (N, H) x2 bilinear
        if self.skip is not None:  # + the head's first layer of the skip at the pillars (no bias: it is in hidden)
            w_s, b_s = folded_bn(self.skip.linear.weight, None, self.skip.bn)  # (D, C_skip), (D,)
            skip = torch.relu_(torch.addmm(b_s, skip_rows, w_s.t())) @ w.t()  # (P, H)
            if include_empty:
                hidden = hidden.index_add_(0, linear_cell_index(coords, self.nx, self.ny), skip)
            else:
                hidden = hidden + skip
        return self.head.encoder[1](torch.relu_(hidden))  # (N, L)

    def dense_maps(
        self,
        features: torch.Tensor,
        coords: torch.Tensor,
        counts: torch.Tensor,
        batch_size: int,
        center: torch.Tensor,
        empty_unknown: bool = True,
    ) -> DenseMaps:
        """Dense tau, distance to `center` (L,) and latent maps; call in eval mode for inference.

        With `empty_unknown` the head runs on the occupied cells only and empty cells are NaN;
        otherwise it runs on every cell (in training mode those would then enter the BN statistics).
        """
        q_map = self.feature_map(features, coords, counts, batch_size)  # (B, D, nx, ny)
        n = batch_size * self.nx * self.ny
        lin = linear_cell_index(coords, self.nx, self.ny)  # (P,)
        occupied = torch.zeros(n, dtype=torch.bool, device=features.device).index_put(
            (lin,), torch.ones_like(lin, dtype=torch.bool)
        )
        if empty_unknown:
            z_cells, tau_cells, _ = self.head(self.gather_cells(q_map, coords))  # (P, L), (P,)
            latent = torch.full((n, self.latent_dim), float("nan"), dtype=z_cells.dtype, device=q_map.device)
            latent = latent.index_put((lin,), z_cells)  # (B*nx*ny, L)
            tau = torch.full((n,), float("nan"), dtype=tau_cells.dtype, device=q_map.device)
            tau = tau.index_put((lin,), tau_cells)  # (B*nx*ny,)
        else:
            flat = q_map.permute(0, 2, 3, 1).reshape(n, q_map.shape[1])  # (B*nx*ny, D)
            latent, tau, _ = self.head(flat)
        distance = torch.linalg.vector_norm(latent - center.to(latent.dtype), dim=1)  # (B*nx*ny,)
        shape = (batch_size, self.nx, self.ny)
        return DenseMaps(
            tau=tau.reshape(shape),
            distance=distance.reshape(shape),
            latent=latent.reshape(*shape, self.latent_dim),
            occupied=occupied.reshape(shape),
        )


class GSATInference(nn.Module):
    """Single-scan inference wrapper for export (ONNX opset 17, TorchScript): dense layers out.

    forward(features (P, M, 7) float32, coords (P, 2) int64 [ix, iy], counts (P,) int64)
      -> tau (nx, ny), distance (nx, ny) to the stored centre, latent (nx, ny, L); NaN on empty cells
         when `empty_unknown`. P is the only dynamic axis. Wraps a trained net in eval mode.
    """

    def __init__(self, net: GSATNet, center: torch.Tensor, empty_unknown: bool = True):
        super().__init__()
        self.net = net
        self.register_buffer("center", center.detach().clone().float().reshape(-1))  # (L,)
        self.empty_unknown = empty_unknown
        self.eval()

    def train(self, mode: bool = True) -> GSATInference:
        """Stays in eval mode whatever `mode` is (BN running statistics, no dropout)."""
        return super().train(False)

    def forward(
        self, features: torch.Tensor, coords: torch.Tensor, counts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Dense (tau, distance, latent) of one scan's pillars."""
        coords3 = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)  # (P, 3) [0, ix, iy]
        maps = self.net.dense_maps(features, coords3, counts, 1, self.center, self.empty_unknown)
        return maps.tau[0], maps.distance[0], maps.latent[0]


def build_model(cfg, nx: int, ny: int) -> GSATNet:
    """Factory: a GSATNet for an nx x ny grid with the widths of a `ModelConfig`."""
    return GSATNet(
        nx,
        ny,
        in_features=n_point_features(cfg.ground_radius, cfg.permeability, cfg.slope_radius),
        permeability=cfg.permeability,
        slope=cfg.slope_radius > 0,
        pillar_channels=cfg.pillar_channels,
        backbone_channels=cfg.backbone_channels,
        feature_dim=cfg.feature_dim,
        encoder_hidden=cfg.encoder_hidden,
        latent_dim=cfg.latent_dim,
        recon_hidden=cfg.recon_hidden,
        dropout=cfg.dropout,
        latent_activation=cfg.latent_activation,
        cell_skip=cfg.cell_skip,
        backbone_convs=cfg.backbone_convs,
        backbone_dilation=cfg.backbone_dilation,
    )
