"""Deployment: a BN-folded inference copy of GSATNet, ONNX export with metadata, and how to run it in ROS 2.

`fuse_for_inference(net)` returns a `FusedGSATNet`: the same eval-mode function as `GSATNet.dense_maps`
(within ~1e-6) with every BatchNorm folded into the conv/linear before it, dropout and the reconstruction
branch (unused at inference) removed, and the head's first linear layer applied on the stride-2 map before
the x2 bilinear upsampling (the two commute: interpolation weights sum to one), so only the occupied cells
are interpolated instead of the whole 32-channel full-resolution map. `GSATPredictor(fuse_for_inference(net),
...)` and `GSATInference` accept it in place of a `GSATNet`. On the torch CPU path `GSATPredictor.predict`
uses its per-scan shortcuts: `encode_pillar_points` runs the pillar encoder on the kept points of
`gsat.bev.PillarPoints` (no padded (P, M, 7) tensor: the linear layer splits into a per-point term and a
per-pillar term added after the max), and `cell_outputs` runs the 1x1 convs as matrix products and the head
on the occupied cells only (its x2 bilinear taps cached per grid); outputs equal `dense_maps` within ~1e-6.

`export_onnx(checkpoint, out)` writes an ONNX model (opset 17, `torch.onnx.export(dynamo=False)`) of
`GSATInference` on the fused copy:

  inputs   features (P, M, 7) float32   pillar tensor of eq. 4 (`gsat.bev.pillarize`), zero-padded beyond counts
           coords   (P, 2)    int64     [ix, iy] of each pillar on the exported grid
           counts   (P,)      int64     points per pillar, 1..M
  outputs  tau      (nx, ny)  float32   traversability in (0, 1), NaN on empty cells (empty_unknown)
           distance (nx, ny)  float32   ||z - o|| to the hypersphere centre o (latent units), NaN on empty cells
           latent   (nx, ny, L) float32 z per cell
P is the only dynamic axis; the grid size is fixed at export time. `metadata_props` hold everything needed
to rebuild the map layers without the checkpoint: x_min, y_min, resolution, nx, ny [m, cells], center (JSON
list), radius, z_min, z_max [m], max_points, empty_unknown, gsat_version, source. `OnnxPredictor(path)` in
`gsat.predict` reads them and returns the same `LocalMap` as `GSATPredictor`.

Plugging the model into a ROS 2 node (no ROS here, so this is the recipe, not code under test):

  1. Subscribe `sensor_msgs/PointCloud2` (the LiDAR) with a `tf2_ros.Buffer`/`TransformListener`.
     Decode x, y, z, intensity into an (N, 4) float32 array by the message's own `fields`/`point_step`
     (`gsat.data.rosbag.pointcloud2_to_xyzi` does this for rosbags messages; the byte layout of an rclpy
     message is the same, so `np.frombuffer(msg.data, dtype=pointcloud2_dtype(msg.fields, msg.point_step))`).
  2. Level the scan: look up map <- sensor at the cloud's header stamp (`buffer.lookup_transform`), build
     the 4x4 pose and call `gsat.supervision.level_and_crop(points, pose, predictor.grid, predictor.z_range)`
     (drops no-returns, removes roll/pitch keeping the heading, crops to the grid: ~1-2 ms for 131k points;
     it equals `gsat.data.frame.finite_returns` + `gsat.supervision.level_points` + `gsat.bev.crop_points`,
     which take 10-40 ms together on a real scan).
  3. Predict: `predictor = OnnxPredictor("gsat.onnx")` once at start-up (inference in onnxruntime; the
     package still imports torch, so a CPU-only torch wheel must be installed), then
     `local = predictor.predict(levelled_points)` per scan -> `gsat.mapping.LocalMap` (pillarize, run,
     classify, layers). `GSATPredictor.from_checkpoint(...)` is the torch alternative.
  4. Publish in a levelled robot-centric frame (e.g. `gsat_local`, broadcast map <- gsat_local = the pose's
     translation and yaw with a `TransformBroadcaster`, stamp = the cloud's stamp):
     `nav_msgs/OccupancyGrid` with data = `gsat.data.maps.occupancy_grid_data(local)` (int8, row-major from
     the (x_min, y_min) corner, -1 unknown) and `grid_map_msgs/GridMap` with one Float32MultiArray per layer
     from `gsat.data.maps.grid_map_layer_data(layer)` and the layout dims of `gsat.data.maps.grid_map_msg`.
     The `gsat.data.maps` message builders document every field; they build rosbags messages, whose field
     names and types are those of the rclpy messages.
  5. Optionally fuse a world map: `gsat.mapping.FusedMap(world_grid).add(local, pose)` per scan and publish
     `fused.local_map()` in the map frame at a low rate (a latched / transient-local QoS topic for nav2's
     static layer with `trinary_costmap: false`, or a rolling costmap layer subscribing the local grid).
  Timing (`gsat.bench`, 2-core Xeon VM shared with training jobs, one thread, real 131k-point RELLIS-3D
  scan, read to layers, median): 8 m x 8 m ~3.0 ms torch / ~2.7 ms onnxruntime, 24 m x 24 m (160 x 160)
  ~8.2 ms / ~12 ms, so 10 Hz leaves the second core free. Run the predictor in its own callback group /
  thread so the LiDAR callback never blocks TF, keep torch at one intra-op thread (two spinning OpenMP
  threads on a busy 2-core box cost 20-30x) and export OPENBLAS_NUM_THREADS=1 for numpy.
"""

from __future__ import annotations

import copy
import json
import logging
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from gsat.bev import Grid, Pillars, feature_spread, n_point_features
from gsat.model.backbone import folded_bn, sample_aligned, upsample_aligned
from gsat.model.net import DenseMaps, GSATInference, GSATNet, pillar_stats, pillar_stats_from_offsets
from gsat.model.pillar_encoder import exporting, linear_cell_index

log = logging.getLogger(__name__)

INPUT_NAMES = ("features", "coords", "counts")
OUTPUT_NAMES = ("tau", "distance", "latent")
OPSET = 17


# ----------------------------------------------------------------------------- BN folding


def _fuse_conv_block(block: nn.Sequential) -> nn.Sequential:
    """Conv (no bias) + BN + ReLU -> Conv (with bias) + ReLU, eval-mode equivalent."""
    conv, bn = block[0], block[1]
    return nn.Sequential(fuse_conv_bn_eval(conv.eval(), bn.eval()), nn.ReLU())


def real_point_index(counts: torch.Tensor, max_points: int) -> torch.Tensor:
    """Rows (N_real,) of the real points in the (P * M) flattened pillar tensor, pillar-major."""
    starts = torch.cumsum(counts, 0) - counts  # (P,) first real point of each pillar among the real ones
    offset = torch.arange(len(counts), device=counts.device) * max_points - starts  # (P,)
    n_real = int(counts.sum())
    return torch.repeat_interleave(offset, counts, output_size=n_real) + torch.arange(n_real, device=counts.device)


def scatter_channels_last(pillar_features: torch.Tensor, coords: torch.Tensor, batch_size: int, nx: int,
                          ny: int) -> torch.Tensor:
    """`scatter_to_canvas` as a channels_last view (B, C, nx, ny): no transposing copy, faster convs on CPU."""
    c = pillar_features.shape[1]
    flat = pillar_features.new_zeros((batch_size * nx * ny, c))  # (B*nx*ny, C)
    flat = flat.index_put((linear_cell_index(coords, nx, ny),), pillar_features)
    return flat.reshape(batch_size, nx, ny, c).permute(0, 3, 1, 2)  # (B, C, nx, ny), strides of NHWC


def encode_split(points: torch.Tensor, offsets: torch.Tensor, counts: torch.Tensor, point_weight_t: torch.Tensor,
                 pillar_weight_t: torch.Tensor, bias: torch.Tensor,
                 slots: tuple[torch.Tensor, list[int]] | None = None) -> torch.Tensor:
    """ReLU(max over a pillar's points of points (K, 3) @ point_weight_t + offsets (P, F) @ pillar_weight_t + bias).

    The pillar encoder split into its per-point and per-pillar terms (`FusedGSATNet.encode_pillar_points`):
    (P, C) for weights (3, C), (F, C) and a bias (C,).
    """
    x = torch.matmul(points, point_weight_t)  # (K, C)
    if slots is None:
        x = torch.segment_reduce(x, "max", lengths=counts, unsafe=True)  # (P, C)
    else:
        by_count, widths = slots
        top = x[: widths[0]].clone()  # (P, C) slot 0: every pillar, by count
        start = widths[0]
        for w in widths[1:]:  # slots 1..S-1 (S <= M): their pillars are a prefix of by_count
            torch.maximum(top[:w], x[start:start + w], out=top[:w])
            start += w
        x = torch.empty_like(top).index_copy_(0, by_count, top)  # (P, C) back in pillar order
    x += torch.addmm(bias, offsets, pillar_weight_t)  # (P, C) per-pillar term + bias
    return torch.relu_(x)


class FusedGSATNet(nn.Module):
    """Eval-only copy of a GSATNet for inference: BN folded, no dropout/reconstruction; `dense_maps` only."""

    split_slots = 8  # ONNX pillar encoder: slots gathered for every pillar (the rest only for fuller pillars)

    def __init__(self, net: GSATNet):
        super().__init__()
        net = copy.deepcopy(net).cpu().eval()
        self.nx, self.ny, self.latent_dim = net.nx, net.ny, net.latent_dim
        pe = net.pillar_encoder
        self.point_linear = fuse_linear_bn_eval(pe.linear, pe.bn)  # Linear(7, C) with bias
        self.backbone = nn.Sequential(*[_fuse_conv_block(block) for block in net.backbone.layers])
        self.neck = _fuse_conv_block(net.neck.proj)  # 1x1 C -> D, ReLU, on the stride-2 map
        head = net.head
        first = head.encoder[0]  # Linear(D, H) + BN + ReLU + Dropout
        lin = fuse_linear_bn_eval(first[0], first[1])
        self.cell_linear = nn.Conv2d(lin.in_features, lin.out_features, 1)  # the head's first layer as a 1x1 conv
        with torch.no_grad():
            self.cell_linear.weight.copy_(lin.weight[:, :, None, None])
            self.cell_linear.bias.copy_(lin.bias)
        self.latent_linear = copy.deepcopy(head.encoder[1])  # Linear(H, L): z
        self.regression = head.regression  # Linear(L, 1)
        act = head.latent_act
        self.latent_activation = isinstance(act, nn.Sequential)
        if self.latent_activation:  # BN(z) as scale and shift (z itself must stay raw for the distances)
            bn = act[0]
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            self.register_buffer("latent_scale", scale.detach().clone())
            self.register_buffer("latent_shift", (bn.bias - bn.running_mean * scale).detach().clone())
        # Compact encoder (`encode_pillar_points`): W f = (W_p + W_c) [x_l y_l z] + W_c (-mean) + w_s sigma_z for
        # f = [p, p - mean, sigma_z], and the per-pillar part is constant over the pillar's points.
        # With the feature z - ground: + w_g z per point and w_g (-ground) per pillar; the permeability and the
        # slope are per-pillar constants (`gsat.bev.feature_spread`).
        w = self.point_linear.weight.detach()  # (C, F)
        spread = torch.tensor(feature_spread(net.ground_feature, net.permeability_feature,
                                             net.slope_feature)).to(w)  # (3, F)
        per_point = w @ spread.t()  # (C, 3): W_p + W_c (+ w_g on z)
        self.register_buffer("point_weight_t", per_point.t().contiguous())  # (3, C) per point
        self.register_buffer("pillar_weight_t", w[:, 3:].t().contiguous())  # (4..7, C) on `pillar_terms`
        # The two 1x1 convs as linear layers on the (h*w, C) rows of the channels_last stride-2 map.
        self.register_buffer("neck_weight", self.neck[0].weight.detach()[:, :, 0, 0].clone())  # (D, C)
        quarter = 0.25 * self.cell_linear.weight.detach()[:, :, 0, 0]  # (H, D): / 4 of the 4-tap mean folded in
        self.register_buffer("cell_weight_quarter_t", quarter.t().contiguous())  # (D, H)
        self.register_buffer("cell_bias_quarter", 0.25 * self.cell_linear.bias.detach())  # (H,)
        # Per-pillar skip (model.cell_skip): q += ReLU(W_s v + b_s) of the pillar's own features or statistics v
        # (0 on empty cells); its share of the head's first layer (H, D) is added per cell after the x2 sampling.
        self.cell_skip = net.cell_skip
        if net.skip is not None:
            w_s, b_s = folded_bn(net.skip.linear.weight.detach(), None, net.skip.bn)  # (D, C_skip), (D,)
            self.register_buffer("skip_weight_t", w_s.t().contiguous())  # (C_skip, D)
            self.register_buffer("skip_bias", b_s.detach().clone())  # (D,)
            self.register_buffer("skip_cell_weight_t", self.cell_linear.weight.detach()[:, :, 0, 0].t().contiguous())
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()

    def skip_hidden(self, pillar: torch.Tensor) -> torch.Tensor:
        """The skip's pre-activation share (N, H) of the head's first layer, from its input rows (N, C_skip)."""
        return torch.relu_(torch.addmm(self.skip_bias, pillar, self.skip_weight_t)) @ self.skip_cell_weight_t

    def train(self, mode: bool = True) -> FusedGSATNet:
        """Stays in eval mode (the folded BN statistics are frozen)."""
        return super().train(False)

    def encode_pillars(self, features: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """Pillar features (P, C) from points (P, M, 7) and counts (P,) (= PillarEncoder in eval mode)."""
        p, m, f = features.shape
        if exporting():
            return self._encode_pillars_onnx(features, counts)
        real = features.reshape(p * m, f).index_select(0, real_point_index(counts, m))  # (N_real, 7)
        x = torch.matmul(real, self.point_linear.weight.t())  # (N_real, C); bias and ReLU after the max (monotone)
        x = torch.segment_reduce(x, "max", lengths=counts, unsafe=True)  # (P, C)
        return torch.relu(x + self.point_linear.bias)

    def encode_pillar_points(self, points: torch.Tensor, offsets: torch.Tensor, counts: torch.Tensor,
                             slots: tuple[torch.Tensor, list[int]] | None = None) -> torch.Tensor:
        """Pillar features (P, C) straight from `gsat.bev.PillarPoints` (no padded tensor); = encode_pillars.

        points (K, 3) [x_l, y_l, z] of the kept points, pillar-major, offsets (P, 4 or 5) [-mean x_l, -mean
        y_l, -mean z, sigma_z(, -ground)] (`PillarPoints.pillar_terms`), counts (P,): the linear layer splits
        into a per-point and a per-pillar term, and the max over a pillar's points commutes with adding its
        constant (float rounding: ~1e-7 apart).
        With slots = (by_count (P,), widths) of `PillarPoints.slot_order`, points are in that slot-major
        order and the max runs over contiguous slot blocks (the same values; ~2x faster on a full scan).
        """
        return encode_split(points, offsets, counts, self.point_weight_t, self.pillar_weight_t, self.point_linear.bias,
                            slots)

    def cell_outputs(self, pillar: torch.Tensor, cells: torch.Tensor, center: torch.Tensor,
                     offsets: torch.Tensor | None = None):
        """Latent z (P, L), tau (P,) and ||z - center|| (P,) of one scan's occupied cells, from pillar features (P, C).

        cells (P,) int64 linear index ix * ny + iy. Only the backbone runs densely (convs on the canvas and
        the stride-2 map); the 1x1 neck and the head's first layer run as matrix products on the stride-2
        rows, then the head on the P cells (their x2 bilinear samples of the stride-2 map).
        """
        c = pillar.shape[1]
        flat = pillar.new_zeros((self.nx * self.ny, c)).index_put_((cells,), pillar)  # (nx*ny, C)
        canvas = flat.view(1, self.nx, self.ny, c).permute(0, 3, 1, 2)  # (1, C, nx, ny) channels_last
        x = self.backbone(canvas)  # (1, C, h, w) channels_last
        h, w = x.shape[-2:]
        rows = x.permute(0, 2, 3, 1).reshape(h * w, x.shape[1])  # (h*w, C) a view
        q = torch.relu_(torch.addmm(self.neck[0].bias, rows, self.neck_weight.t()))  # (h*w, D)
        hidden = torch.addmm(self.cell_bias_quarter, q, self.cell_weight_quarter_t)  # (h*w, H) / 4 (exact)
        taps = self.upsample_taps(h, w).to(cells.device).index_select(1, cells)  # (4, P) stride-2 rows
        v = hidden.index_select(0, taps.reshape(-1)).view(4, -1, hidden.shape[1])  # (4, P, H)
        h = v.sum(dim=0)  # (P, H) the x2 bilinear sample of `sample_aligned`
        if self.cell_skip == "stats":
            if offsets is None:
                raise ValueError("cell_outputs: model.cell_skip=stats needs the pillars' offsets (P, 4)")
            h = h + self.skip_hidden(pillar_stats_from_offsets(offsets))
        elif self.cell_skip == "pillar":
            h = h + self.skip_hidden(pillar)
        z, tau = self.head(h)  # (P, L), (P,)
        dist = (z - center.to(z.dtype)).square_().sum(dim=1).sqrt_()  # (P,) ||z - o||
        return z, tau, dist

    def upsample_taps(self, h: int, w: int) -> torch.Tensor:
        """Rows (4, nx*ny) int64 of the (h, w) stride-2 map that `sample_aligned` averages for every cell (cached)."""
        key = (self.nx, self.ny, h, w)
        if getattr(self, "_taps_key", None) != key:
            cell = torch.arange(self.nx * self.ny)
            ix, iy = torch.div(cell, self.ny, rounding_mode="floor"), torch.remainder(cell, self.ny)
            i0, j0 = ix // 2, iy // 2  # coarse cell of i / 2; the next one for odd i (replicated at the edge)
            i1, j1 = torch.clamp(ix - i0, max=h - 1), torch.clamp(iy - j0, max=w - 1)
            r0, r1 = i0 * w, i1 * w
            self._taps, self._taps_key = torch.stack((r0 + j0, r0 + j1, r1 + j0, r1 + j1)), key
        return self._taps

    def _encode_pillars_onnx(self, features: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """Export path of `encode_pillars` with opset-17 ops (no segment max): (P, C).

        Slots 0..K-1 of every pillar go through the linear layer and ReLU, padding slots are zeroed (ReLU
        >= 0, so zeros never win the max) and the slots reduced; then slots K..M-1 of only the pillars
        holding more than K points. On a real scan that is ~3x fewer rows than all P x M slots, and it
        avoids compacting the real points (NonZero + row Gather are slow in onnxruntime).
        """
        p, m, f = features.shape
        k = min(self.split_slots, m)

        def slot_max(x: torch.Tensor, count: torch.Tensor, lo: int) -> torch.Tensor:
            q, s, _ = x.shape  # (Q, S, 7): slots lo..lo+S-1 of Q pillars
            c = self.point_linear.out_features  # explicit: Q may be 0 (no pillar above K points)
            y = torch.relu(self.point_linear(x.reshape(q * s, f))).reshape(q, s, c)  # (Q, S, C)
            real = torch.arange(lo, lo + s, device=count.device)[None, :] < count[:, None]  # (Q, S)
            return (y * real[..., None].to(y.dtype)).amax(dim=1)  # (Q, C)

        out = slot_max(features[:, :k], counts, 0)  # (P, C)
        if m > k:
            big = torch.nonzero(counts > k).squeeze(1)  # (P2,) pillars with points in slots K..M-1
            tail = slot_max(features.index_select(0, big)[:, k:], counts.index_select(0, big), k)  # (P2, C)
            out = out.index_put((big,), torch.maximum(out.index_select(0, big), tail))
        return out

    def head(self, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent z (N, L) and tau (N,) from the head's first-layer pre-activations (N, H)."""
        z = self.latent_linear(torch.relu(hidden))  # (N, L)
        h = torch.relu(z * self.latent_scale + self.latent_shift) if self.latent_activation else z
        return z, torch.sigmoid(self.regression(h)).squeeze(-1)

    def dense_maps(self, features: torch.Tensor, coords: torch.Tensor, counts: torch.Tensor, batch_size: int,
                   center: torch.Tensor, empty_unknown: bool = True) -> DenseMaps:
        """Same contract as `GSATNet.dense_maps` (coords (P, 3) [b, ix, iy]); eval-mode outputs."""
        nx, ny = self.nx, self.ny
        pillar = self.encode_pillars(features, counts)  # (P, C)
        canvas = scatter_channels_last(pillar, coords, batch_size, nx, ny)  # (B, C, nx, ny)
        skip_rows = pillar_stats(features, counts) if self.cell_skip == "stats" else pillar  # (P, C_skip)
        hidden = self.cell_linear(self.neck(self.backbone(canvas)))  # (B, H, h, w) at stride 2
        n = batch_size * nx * ny
        lin = linear_cell_index(coords, nx, ny)  # (P,)
        occupied = torch.zeros(n, dtype=torch.bool, device=features.device).index_put(
            (lin,), torch.ones_like(lin, dtype=torch.bool)
        )
        center = center.to(hidden.dtype)
        if empty_unknown:
            h = sample_aligned(hidden, coords)  # (P, H)
            z, tau_cells = self.head(h if self.cell_skip == "none" else h + self.skip_hidden(skip_rows))
            nan = float("nan")
            latent = torch.full((n, self.latent_dim), nan, dtype=z.dtype, device=z.device).index_put((lin,), z)
            tau = torch.full((n,), nan, dtype=z.dtype, device=z.device).index_put((lin,), tau_cells)
            dist_cells = torch.linalg.vector_norm(z - center, dim=1)  # (P,)
            distance = torch.full((n,), nan, dtype=z.dtype, device=z.device).index_put((lin,), dist_cells)
        else:
            up = upsample_aligned(hidden, nx, ny)  # (B, H, nx, ny)
            h = up.permute(0, 2, 3, 1).reshape(n, up.shape[1])  # (n, H)
            if self.cell_skip != "none":  # at the pillars' cells (0 on empty cells)
                h = h.index_add(0, lin, self.skip_hidden(skip_rows))
            latent, tau = self.head(h)
            distance = torch.linalg.vector_norm(latent - center, dim=1)
        shape = (batch_size, nx, ny)
        return DenseMaps(tau=tau.reshape(shape), distance=distance.reshape(shape),
                         latent=latent.reshape(*shape, self.latent_dim), occupied=occupied.reshape(shape))


def fuse_for_inference(net: GSATNet) -> FusedGSATNet:
    """Eval-only copy of net with BN folded into the preceding conv/linear (same dense maps within ~1e-6)."""
    if isinstance(net, FusedGSATNet):
        return net
    return FusedGSATNet(net)


def fused_predictor(predictor):
    """The same GSATPredictor with its network swapped for `fuse_for_inference(net)` (in place; returned)."""
    fused = fuse_for_inference(predictor.net).to(predictor.device)
    fused.nx, fused.ny = predictor.grid.nx, predictor.grid.ny
    predictor.net = fused
    return predictor


# ----------------------------------------------------------------------------- test scans


def synthetic_scan(seed: int = 0, n_ground: int = 60_000, n_boxes: int = 12, max_range: float = 30.0,
                   height: float = 1.8) -> np.ndarray:
    """A cheap levelled scan (N, 4) float32 [x, y, z m, intensity]: wavy ground denser near the sensor, boxes.

    Not the simulator (`gsat.sim`): no ray casting, only enough structure to give pillars of every fill
    level (1..M points) and flat, sloped and vertical cells for comparing backends.
    """
    rng = np.random.default_rng(seed)

    def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return -height + 0.15 * np.sin(0.4 * x) * np.cos(0.3 * y)  # [m]

    r = 1.0 + (max_range - 1.0) * rng.random(n_ground) ** 2  # [m], density falling with range like a LiDAR
    az = rng.uniform(-np.pi, np.pi, n_ground)
    x, y = r * np.cos(az), r * np.sin(az)
    parts = [np.stack([x, y, ground(x, y) + rng.normal(0, 0.02, n_ground)], 1)]
    for cx, cy, hx, hy, hz in rng.uniform([-15, -15, 0.2, 0.2, 0.3], [15, 15, 1.0, 1.0, 2.0], (n_boxes, 5)):
        k = 1500
        t = rng.uniform(-1, 1, k)
        side = rng.integers(0, 4, k)  # the four vertical faces
        bx = np.where(side < 2, cx + t * hx, cx + np.where(side == 2, hx, -hx))
        by = np.where(side < 2, cy + np.where(side == 0, hy, -hy), cy + t * hy)
        parts.append(np.stack([bx, by, ground(bx, by) + rng.uniform(0, hz, k)], 1))
    xyz = np.concatenate(parts)
    return np.concatenate([xyz, rng.uniform(0, 0.01, (len(xyz), 1))], 1).astype(np.float32)


def check_points() -> np.ndarray:
    """The real RELLIS-3D scan (N, 4) when the fixtures are present, else `synthetic_scan()`."""
    from gsat.fixtures import fixture

    path = fixture("rellis3d/000104.bin")
    if path is None:
        return synthetic_scan()
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    return pts[~(pts[:, :3] == 0).all(axis=1)]


# ----------------------------------------------------------------------------- ONNX


def pillar_inputs(pillars: Pillars) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GSATInference / ONNX inputs of one scan's pillars: features (P, M, 7), coords (P, 2), counts (P,) int64."""
    return (torch.from_numpy(pillars.features), torch.from_numpy(pillars.coords.astype(np.int64)),
            torch.from_numpy(pillars.counts.astype(np.int64)))


def predictor_metadata(predictor, source: str = "") -> dict[str, str]:
    """ONNX metadata_props (str -> str) of a GSATPredictor: grid, centre, radius, z range, max points, version."""
    from gsat import __version__

    g = predictor.grid
    n_in = n_point_features(predictor.ground_radius, predictor.permeability, predictor.slope_radius)
    values = {
        "x_min": float(g.x_min), "y_min": float(g.y_min), "resolution": float(g.resolution),
        "nx": int(g.nx), "ny": int(g.ny),
        "center": [float(v) for v in predictor.center.detach().cpu().reshape(-1)],
        "radius": float(predictor.radius),
        "z_min": float(predictor.z_range[0]), "z_max": float(predictor.z_range[1]),
        "max_points": int(predictor.max_points),
        "ground_radius": float(predictor.ground_radius),
        "permeability": bool(predictor.permeability),
        "slope_radius": float(predictor.slope_radius),
        "overhang_height": float(predictor.overhang_height),
        "overhang_radius": float(predictor.overhang_radius),
        "empty_unknown": bool(predictor.empty_unknown),
        "gsat_version": __version__,
        "source": str(source),
        "inputs": f"features (P,M,{n_in}) float32; coords (P,2) int64 [ix,iy]; counts (P,) int64",
        "outputs": "tau (nx,ny); distance (nx,ny); latent (nx,ny,L); NaN on empty cells",
    }
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}


def read_metadata(onnx_path: str | Path) -> dict:
    """The decoded metadata_props of a gsat ONNX model (numbers, lists and bools decoded from JSON)."""
    import onnx

    model = onnx.load(str(onnx_path), load_external_data=False)
    return decode_metadata({p.key: p.value for p in model.metadata_props})


def decode_metadata(props: dict[str, str]) -> dict:
    """metadata_props (str -> str) -> values; raises ValueError naming missing keys."""
    need = ("x_min", "y_min", "resolution", "nx", "ny", "center", "radius", "z_min", "z_max", "max_points")
    missing = [k for k in need if k not in props]
    if missing:
        raise ValueError(f"not a gsat ONNX model: metadata lacks {', '.join(missing)} (export with `gsat export`)")
    out: dict = {}
    for key, value in props.items():
        try:
            out[key] = json.loads(value)
        except (json.JSONDecodeError, TypeError):
            out[key] = value
    return out


def onnx_session(onnx_path: str | Path, threads: int = 1):
    """onnxruntime CPU session: all graph optimisations, `threads` intra-op threads, no spin-waiting."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # a busy 2-core box stalls on spinners
    opts.log_severity_level = 3
    return ort.InferenceSession(str(onnx_path), sess_options=opts, providers=["CPUExecutionProvider"])


def max_output_difference(session, module: nn.Module, pillars: Pillars) -> dict[str, float]:
    """Largest |onnxruntime - torch| / max(1, |torch|) per output on one scan's pillars (NaN positions must agree).

    Absolute below 1 (tau, distances inside a few radii), relative above: latents and distances are in
    units of the radius, and float32 cannot hold d = 50 r to 1e-4 absolute.
    """
    args = pillar_inputs(pillars)
    got = session.run(list(OUTPUT_NAMES), {n: a.numpy() for n, a in zip(INPUT_NAMES, args, strict=True)})
    with torch.inference_mode():
        want = [w.numpy() for w in module(*args)]
    diffs = {}
    for name, g, w in zip(OUTPUT_NAMES, got, want, strict=True):
        if g.shape != w.shape or not np.array_equal(np.isnan(g), np.isnan(w)):
            diffs[name] = float("inf")
            continue
        known = ~np.isnan(w)
        err = np.abs(g[known] - w[known]) / np.maximum(1.0, np.abs(w[known]))
        diffs[name] = float(err.max()) if known.any() else 0.0
    return diffs


def export_predictor_onnx(predictor, out: str | Path, opset: int = OPSET, points: np.ndarray | None = None,
                          atol: float = 1e-4, source: str = "") -> dict:
    """Export a GSATPredictor's network as ONNX at `out` and check onnxruntime against torch; summary dict.

    The graph is `GSATInference(fuse_for_inference(net))`; the check compares onnxruntime with the
    UNFUSED torch network on `points` (levelled scan (N, >=3); default: `check_points()`), and on a
    scan with half the pillars (P is dynamic). Raises RuntimeError above `atol` (absolute below 1, relative above).
    """
    from gsat.data.kitti import atomic_write_bytes

    if opset < 17:
        raise ValueError(f"opset {opset} < 17: the exported graph needs opset 17 or newer")
    out = Path(out)
    pred = predictor
    grid = pred.grid
    base = pred.net
    base.nx, base.ny = grid.nx, grid.ny
    reference = GSATInference(base, pred.center.cpu(), pred.empty_unknown)  # unfused torch, for the check
    module = GSATInference(fuse_for_inference(base).cpu(), pred.center.cpu(), pred.empty_unknown)
    module.net.nx, module.net.ny = grid.nx, grid.ny
    pts = check_points() if points is None else np.asarray(points, dtype=np.float32)
    pillars = pred.pillars(pts)
    if len(pillars.counts) < 2:
        pillars = pred.pillars(synthetic_scan())
    if len(pillars.counts) < 2:
        raise ValueError(f"the check scan gives {len(pillars.counts)} pillars on {grid}; pass other points")
    import onnx

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.export.tmp")
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # tracer warnings about shape-dependent Python values
            torch.onnx.export(module, pillar_inputs(pillars), str(tmp), opset_version=int(opset),
                              input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                              dynamic_axes={n: {0: "P"} for n in INPUT_NAMES}, dynamo=False)
        model = onnx.load(str(tmp))
    finally:
        tmp.unlink(missing_ok=True)
    model.doc_string = "GSAT traversability network (gsat): pillars -> tau, distance, latent"
    del model.metadata_props[:]
    for key, value in predictor_metadata(pred, source).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    data = model.SerializeToString()
    atomic_write_bytes(out, data)

    session = onnx_session(out)
    half = Pillars(pillars.features[::2], pillars.coords[::2], pillars.counts[::2], grid)
    diffs = max_output_difference(session, reference, pillars)
    diffs_half = max_output_difference(session, reference, half)
    worst = max([*diffs.values(), *diffs_half.values()])
    summary = {"path": str(out), "opset": int(opset), "bytes": len(data), "pillars": int(len(pillars.counts)),
               **{f"max_abs_diff_{k}": v for k, v in diffs.items()},
               "max_abs_diff_half_pillars": max(diffs_half.values()), "atol": atol}
    if not worst <= atol:
        out.unlink(missing_ok=True)
        raise RuntimeError(f"onnxruntime and torch differ by {worst:.3g} > {atol} on the check scan: {summary}")
    log.info("exported %s (%d bytes, max |ort - torch| %.2g)", out, len(data), worst)
    return summary


def export_onnx(checkpoint: str | Path, out: str | Path, grid: Grid | None = None, opset: int = OPSET,
                points: np.ndarray | None = None, atol: float = 1e-4) -> dict:
    """Export a training checkpoint's network (on `grid`, default the trained one) to ONNX; checked summary."""
    from gsat.predict import GSATPredictor

    pred = GSATPredictor.from_checkpoint(Path(checkpoint), grid)
    return export_predictor_onnx(pred, out, opset, points, atol, source=str(checkpoint))


def make_predictor(backend: str = "torch", checkpoint: str | Path | None = None, onnx_path: str | Path | None = None,
                   grid: Grid | None = None, threads: int = 1, cache_dir: str | Path | None = None):
    """The GSAT predictor of `gsat map --backend torch|onnx` (both return the same LocalMap layers).

    torch: GSATPredictor of `checkpoint` with the BN-folded network (set torch's threads yourself); several
    checkpoints (a list, or paths joined by ','): their `EnsemblePredictor`.
    onnx: OnnxPredictor of `onnx_path`; without one, the checkpoint is exported (and checked) first to
    `cache_dir` (default: beside the checkpoint) as gsat_<nx>x<ny>.onnx, reused when newer than it.
    """
    from gsat.predict import GSATPredictor, OnnxPredictor, checkpoint_paths, gsat_predictor

    if backend not in ("torch", "onnx"):
        raise ValueError(f"backend must be 'torch' or 'onnx', got {backend!r}")
    if backend == "onnx" and onnx_path is not None:
        pred = OnnxPredictor(onnx_path, threads)
        if grid is not None and pred.grid != grid:
            raise ValueError(f"{onnx_path} was exported for {pred.grid}, not {grid}; export it again with that grid")
        return pred
    if checkpoint is None:
        raise ValueError(f"backend {backend!r} needs a checkpoint" + (" or an ONNX model" if backend == "onnx" else ""))
    paths = checkpoint_paths(checkpoint)
    if backend == "torch":
        return gsat_predictor(paths, grid)  # several checkpoints: their ensemble
    if len(paths) > 1:
        raise ValueError(f"backend onnx takes one checkpoint, got {len(paths)} (an ensemble runs with --backend torch)")
    checkpoint = paths[0]
    torch_pred = GSATPredictor.from_checkpoint(checkpoint, grid)
    g = torch_pred.grid
    out = Path(cache_dir or checkpoint.parent) / f"gsat_{g.nx}x{g.ny}.onnx"
    if not out.is_file() or out.stat().st_mtime < checkpoint.stat().st_mtime:
        export_predictor_onnx(torch_pred, out, source=str(checkpoint))
    pred = OnnxPredictor(out, threads)
    if pred.grid != g:
        raise ValueError(f"{out} holds another grid ({pred.grid}) than asked ({g}); delete it to re-export")
    return pred
