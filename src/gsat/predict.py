"""Per-scan predictors: a levelled scan -> `LocalMap` layers, for GSAT (torch or ONNX) and the baselines."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from gsat.baselines.elevation import elevation_grid
from gsat.bev import Grid, PillarPoints, crop_points, pillar_points
from gsat.mapping import LocalMap, elevation_layer


def _layers(grid: Grid, tau: np.ndarray, distance: np.ndarray, radius: float, elevation: np.ndarray,
            observed: np.ndarray) -> LocalMap:
    """LocalMap from dense tau / distance (nx, ny), NaN where unknown, and the elevation / observed layers."""
    known = np.isfinite(tau)
    anomaly = (distance / max(radius, 1e-12)).astype(np.float32)
    normal = np.where(known, (distance <= radius).astype(np.float32), np.nan).astype(np.float32)
    return LocalMap(grid, tau.astype(np.float32), np.where(known, anomaly, np.nan).astype(np.float32), normal,
                    elevation, observed)


def _cell_layer(grid: Grid, cells: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(nx, ny) float32 with per-pillar values (P,) at the pillars' cells (P,) (linear index), NaN elsewhere."""
    out = np.full(grid.nx * grid.ny, np.nan, dtype=np.float32)
    out[cells] = values
    return out.reshape(grid.shape)


def layers_from_pillars(pp: PillarPoints, tau: np.ndarray, distance: np.ndarray, radius: float) -> LocalMap:
    """Map layers of one scan from its pillars and tau / distance, per pillar (P,) or dense (nx, ny).

    elevation = the highest point of each pillar and observed = the pillars' cells (the cells where the
    network ran), so nothing is cropped or binned a second time.
    """
    cells = pp.cell_index()
    observed = np.zeros(pp.grid.nx * pp.grid.ny, dtype=bool)
    observed[cells] = True
    observed = observed.reshape(pp.grid.shape)
    g = pp.grid
    if tau.ndim == 2:  # dense maps (a head that ran on every cell)
        return _layers(g, tau, distance, radius, _cell_layer(g, cells, pp.z_max), observed)
    anomaly = (distance / max(radius, 1e-12)).astype(np.float32)  # (P,) the same values as `_layers`
    normal = (distance <= radius).astype(np.float32)
    return LocalMap(g, _cell_layer(g, cells, tau), _cell_layer(g, cells, anomaly), _cell_layer(g, cells, normal),
                    _cell_layer(g, cells, pp.z_max), observed)


SLOT_MAJOR_POINTS = 8192  # kept points from which the encoder's max runs slot-major (`PillarPoints.slot_order`)


def encoder_inputs(pp: PillarPoints, device: torch.device) -> tuple:
    """points (K, 3), offsets (P, 4..6), counts (P,) and slots (or None) for `encode_pillar_points` of compact pillars.

    Many points (>= SLOT_MAJOR_POINTS): the points in slot-major order with their slots, whose max beats
    segment_reduce; otherwise pillar-major (a view of `pp.points`).
    """
    counts = torch.from_numpy(pp.counts.astype(np.int64)).to(device)
    offsets = torch.from_numpy(pp.pillar_terms()).to(device)
    if pp.points.shape[1] < SLOT_MAJOR_POINTS:
        return torch.from_numpy(pp.points.T).to(device), offsets, counts, None
    rows, by_count, widths = pp.slot_order()
    points_t = torch.from_numpy(np.take(pp.points, rows, axis=1).T).to(device)
    return points_t, offsets, counts, (torch.from_numpy(by_count).to(device), widths.tolist())


def predictor_pillars(pred, points: np.ndarray) -> PillarPoints:
    """Compact pillars (seed 0) of a levelled scan for a predictor's grid, z range, M and extra point features."""
    return pillar_points(points, pred.grid, pred.z_range[0], pred.z_range[1], pred.max_points, seed=0,
                         ground_radius=pred.ground_radius, permeability=pred.permeability,
                         slope_radius=pred.slope_radius, overhang_height=pred.overhang_height,
                         overhang_radius=pred.overhang_radius)


class GSATPredictor:
    """GSAT inference on one levelled scan (torch backend): tau head, d / r, d <= r, elevation."""

    name = "gsat"

    def __init__(self, net, center: torch.Tensor, radius: float, grid: Grid, z_range: tuple[float, float] = (-2, 2),
                 max_points: int = 32, device: str | torch.device = "cpu", empty_unknown: bool = True,
                 ground_radius: float = 0.0, permeability: bool = False, slope_radius: float = 0.0,
                 overhang: tuple[float, float] = (0.0, 0.45)):
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.net.nx, self.net.ny = grid.nx, grid.ny  # fully convolutional: any grid of the trained resolution
        self.center = torch.as_tensor(center, dtype=torch.float32, device=self.device).reshape(-1)
        self.radius = float(radius)
        self.grid, self.z_range, self.max_points = grid, z_range, max_points
        self.empty_unknown = empty_unknown
        self.ground_radius = float(ground_radius)  # [m] > 0: the 8th point feature (`gsat.bev.local_ground`)
        self.permeability = bool(permeability)  # the ray permeability feature (`gsat.permeability`)
        self.slope_radius = float(slope_radius)  # [m] > 0: the local slope feature (`gsat.bev.local_slope`)
        # [m] points higher than overhang_height above the lowest point within overhang_radius are dropped (> 0)
        self.overhang_height, self.overhang_radius = (float(v) for v in overhang)

    @classmethod
    def from_checkpoint(cls, path: Path, grid: Grid | None = None, device: str | torch.device = "cpu",
                        z_range: tuple[float, float] | None = None) -> GSATPredictor:
        """Predictor from a training checkpoint; `grid` defaults to the one it was trained on."""
        from gsat.config import config_from_dict
        from gsat.data.dataset import grid_from_dict
        from gsat.train import load_checkpoint, model_from_checkpoint

        ckpt = load_checkpoint(Path(path))
        net, sphere = model_from_checkpoint(ckpt, device)
        cfg = config_from_dict(ckpt["config"], f"{path} config")
        trained = grid_from_dict(ckpt["grid"])
        grid = grid or trained
        if abs(grid.resolution - trained.resolution) > 1e-9:
            raise ValueError(f"{path}: trained at {trained.resolution} m cells, asked for {grid.resolution} m")
        return cls(net, sphere.center, float(sphere.radius), grid, z_range or (cfg.grid.z_min, cfg.grid.z_max),
                   cfg.pillars.max_points, device, cfg.model.empty_cells_unknown, cfg.model.ground_radius,
                   cfg.model.permeability, cfg.model.slope_radius,
                   (cfg.pillars.overhang_height, cfg.pillars.overhang_radius))

    def pillar_points(self, points: np.ndarray) -> PillarPoints:
        """Compact pillars of a levelled scan on the predictor's grid (seed 0)."""
        return predictor_pillars(self, points)

    def pillars(self, points: np.ndarray):
        """Padded pillars (eq. 4) of a levelled scan on the predictor's grid."""
        return self.pillar_points(points).padded()

    @torch.inference_mode()
    def predict(self, points: np.ndarray) -> LocalMap:
        """Layers of one levelled scan (N, >=3).

        With the BN-folded network (`gsat.export.fuse_for_inference`) and empty cells unknown, the pillars
        are encoded without the padded tensor and the head runs on the occupied cells only; otherwise the
        network's `dense_maps` runs on the padded pillars. Both give the same layers (within ~1e-6).
        """
        return self.predict_pillars(self.pillar_points(points))

    def pillar_settings(self) -> tuple:
        """What decides a scan's pillars (grid, z range, points per pillar, extra features); equal: same pillars."""
        return (self.grid, tuple(self.z_range), self.max_points, self.ground_radius, self.permeability,
                self.slope_radius, self.overhang_height, self.overhang_radius)

    @torch.inference_mode()
    def predict_pillars(self, pp: PillarPoints) -> LocalMap:
        """Layers of one scan's compact pillars (`pillar_points`); see `predict`."""
        if len(pp.counts) == 0:
            return layers_from_pillars(pp, np.zeros(0, np.float32), np.zeros(0, np.float32), self.radius)
        if self.empty_unknown and hasattr(self.net, "encode_pillar_points"):
            points_t, offsets, counts, slots = encoder_inputs(pp, self.device)
            pillar = self.net.encode_pillar_points(points_t, offsets, counts, slots)
            cells = torch.from_numpy(pp.cell_index()).to(self.device)  # (P,)
            _, tau, dist = self.net.cell_outputs(pillar, cells, self.center, offsets)  # (P,) each
            return layers_from_pillars(pp, tau.float().cpu().numpy(), dist.float().cpu().numpy(), self.radius)
        counts = torch.from_numpy(pp.counts.astype(np.int64)).to(self.device)
        coords = torch.from_numpy(pp.coords.astype(np.int64)).to(self.device)
        coords = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)  # (P, 3) [0, ix, iy]
        feats = torch.from_numpy(pp.padded().features).to(self.device)
        maps = self.net.dense_maps(feats, coords, counts, 1, self.center, self.empty_unknown)
        return layers_from_pillars(pp, maps.tau[0].float().cpu().numpy(), maps.distance[0].float().cpu().numpy(),
                                   self.radius)


class EnsemblePredictor:
    """Several GSAT predictors on one grid as one map: the members' layers averaged cell by cell.

    traversability and anomaly (d / r) are the members' means, normal is mean d / r <= 1 (so the layers agree
    as a single model's do), elevation and observed are the first member's. Models trained with different
    seeds make different mistakes on terrain none of them drove over; averaging their tau narrows that spread
    (a deep ensemble, Lakshminarayanan et al. 2017). When the members pillarize alike
    (`GSATPredictor.pillar_settings`), a scan is pillarized once for all of them; when they are also BN-folded
    networks of one architecture (`gsat.predict.gsat_predictor`'s default), they run as one grouped forward
    (`gsat.ensemble_net.GroupedEnsembleNet`: the same layers within float rounding, ~1.5x faster for three).
    """

    name = "gsat"

    def __init__(self, members: list[GSATPredictor]):
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
        grid = members[0].grid
        for m in members[1:]:
            if m.grid != grid:
                raise ValueError(f"ensemble members map different grids: {grid} and {m.grid}")
        self.members, self.grid = list(members), grid
        self.shared = all(m.pillar_settings() == members[0].pillar_settings() for m in members[1:])
        self.grouped = None  # GroupedEnsembleNet of the members, where they can run as one
        from gsat.ensemble_net import GroupedEnsembleNet, can_group

        first = members[0]
        if (self.shared and all(m.empty_unknown and m.device == first.device for m in members)
                and can_group([m.net for m in members])):
            self.grouped = GroupedEnsembleNet([m.net for m in members], [m.center for m in members]).to(first.device)
            self.radii = np.array([max(m.radius, 1e-12) for m in members], dtype=np.float32)  # (K,)

    def predict(self, points: np.ndarray) -> LocalMap:
        """Averaged layers of one levelled scan (N, >=3)."""
        if self.grouped is not None:
            return self.predict_grouped(self.members[0].pillar_points(points))
        if self.shared:
            pp = self.members[0].pillar_points(points)
            maps = [m.predict_pillars(pp) for m in self.members]
        else:
            maps = [m.predict(points) for m in self.members]
        return average_maps(maps)

    @torch.inference_mode()
    def predict_grouped(self, pp: PillarPoints) -> LocalMap:
        """Averaged layers of one scan's pillars from the grouped forward (= `average_maps` of the members' maps)."""
        if len(pp.counts) == 0:
            return layers_from_pillars(pp, np.zeros(0, np.float32), np.zeros(0, np.float32), 1.0)
        net, dev = self.grouped, self.members[0].device
        points_t, offsets, counts, slots = encoder_inputs(pp, dev)
        pillar = net.encode_pillar_points(points_t, offsets, counts, slots)  # (P, K C)
        cells = torch.from_numpy(pp.cell_index()).to(dev)
        tau, dist = net.cell_outputs(pillar, cells, offsets)  # (P, K) each
        tau = tau.float().cpu().numpy().T  # (K, P)
        anomaly = (dist.float().cpu().numpy() / self.radii).T  # (K, P) d / r of each member
        k = np.float32(len(self.members))
        # the means in `average_maps`' order (member by member, float32), d / r against 1 as in its normal layer
        return layers_from_pillars(pp, tau.sum(axis=0) / k, anomaly.sum(axis=0) / k, 1.0)


def average_maps(maps: list[LocalMap]) -> LocalMap:
    """One LocalMap of several on the same grid: mean traversability and anomaly (d / r), normal where that is <= 1."""
    first = maps[0]
    tau = np.stack([m.traversability for m in maps])  # (K, nx, ny), NaN unknown
    known = np.isfinite(tau)
    count = known.sum(axis=0)
    seen = count > 0

    def mean(a: np.ndarray) -> np.ndarray:
        total = np.where(np.isfinite(a), a, 0.0).sum(axis=0)
        return np.where(seen, total / np.maximum(count, 1), np.nan).astype(np.float32)

    anomaly = mean(np.stack([m.anomaly for m in maps]))
    normal = np.where(seen, (anomaly <= 1.0).astype(np.float32), np.nan).astype(np.float32)
    return LocalMap(first.grid, mean(tau), anomaly, normal, first.elevation, first.observed | seen)


def gsat_predictor(checkpoints: str | Path | list, grid: Grid | None = None, device: str | torch.device = "cpu",
                   fused: bool = True):
    """The GSAT predictor of one checkpoint, or an `EnsemblePredictor` of several (a list, or paths joined by ',').

    fused: each network with batch norm folded into its layers (`gsat.export.fused_predictor`; same layers,
    less time). Members load on `grid` (default: the first checkpoint's training grid).
    """
    from gsat.export import fused_predictor

    members = []
    for path in checkpoint_paths(checkpoints):
        pred = GSATPredictor.from_checkpoint(path, grid, device)
        grid = grid or pred.grid
        members.append(fused_predictor(pred) if fused else pred)
    return members[0] if len(members) == 1 else EnsemblePredictor(members)


def checkpoint_paths(checkpoints: str | Path | list) -> list[Path]:
    """Checkpoint paths of one path, a list, or paths joined by ','; ValueError when none is given."""
    items = checkpoints if isinstance(checkpoints, (list, tuple)) else str(checkpoints).split(",")
    paths = [Path(str(c).strip()) for c in items if str(c).strip()]
    if not paths:
        raise ValueError(f"no checkpoint in {checkpoints!r}")
    return paths


def _baseline_layers(grid: Grid, trav: np.ndarray, points: np.ndarray, threshold: float = 0.5) -> LocalMap:
    elevation, observed = elevation_layer(points, grid)
    known = np.isfinite(trav) & observed
    trav = np.where(known, trav, np.nan).astype(np.float32)
    normal = np.where(known, (trav >= threshold).astype(np.float32), np.nan).astype(np.float32)
    return LocalMap(grid, trav, (1.0 - trav).astype(np.float32), normal, elevation, observed)


class DemTravPredictor:
    """DEM-Trav on the scan's own elevation grid (highest point per cell); unknown where no point fell."""

    name = "dem-trav"

    def __init__(self, grid: Grid, params=None, z_range: tuple[float, float] = (-2, 2), threshold: float = 0.5):
        from gsat.baselines.dem_trav import dem_trav_preset

        self.grid, self.z_range, self.threshold = grid, z_range, threshold
        self.params = params or dem_trav_preset("wheeled")

    def predict(self, points: np.ndarray) -> LocalMap:
        """Layers of one levelled scan (N, >=3)."""
        inside = points[crop_points(points, self.grid, *self.z_range)]
        return self.predict_elevation(elevation_grid(inside, self.grid), inside)

    def predict_elevation(self, elevation: np.ndarray, inside: np.ndarray) -> LocalMap:
        """Layers from an elevation grid (nx, ny) [m] on self.grid; the cells of the points inside (N, >=3) known."""
        from gsat.baselines.dem_trav import dem_trav_predict

        trav = dem_trav_predict(None, self.grid, self.params, elevation=elevation)
        return _baseline_layers(self.grid, trav, inside, self.threshold)


class LestaPredictor:
    """LeSTA's MLP on the scan's elevation features; probability of traversable."""

    name = "lesta"

    def __init__(self, model, params, grid: Grid, z_range: tuple[float, float] = (-2, 2), threshold: float = 0.5):
        self.model, self.params, self.grid = model, params, grid
        self.z_range, self.threshold = z_range, threshold

    @classmethod
    def from_checkpoint(cls, path: Path, grid: Grid, device: str = "cpu") -> LestaPredictor:
        """Predictor from a `gsat baseline lesta train` checkpoint."""
        from gsat.baselines.lesta import load_lesta

        model, params, _ = load_lesta(Path(path), device)
        return cls(model, params, grid)

    def predict(self, points: np.ndarray) -> LocalMap:
        """Layers of one levelled scan (N, >=3)."""
        inside = points[crop_points(points, self.grid, *self.z_range)]
        return self.predict_elevation(elevation_grid(inside, self.grid, self.params.z_min, self.params.z_max), inside)

    def predict_elevation(self, elevation: np.ndarray, inside: np.ndarray) -> LocalMap:
        """Layers from an elevation grid (nx, ny) [m] on self.grid; the cells of the points inside (N, >=3) known."""
        from gsat.baselines.lesta import lesta_predict

        trav = lesta_predict(self.model, None, self.grid, self.params, elevation=elevation)
        return _baseline_layers(self.grid, trav, inside, self.threshold)


class FusedElevationPredictor:
    """A geometric baseline (DEM-Trav or LeSTA) on a pose-fused elevation map, as their ROS pipelines run.

    ETH's traversability_estimation and LeSTA compute their features on elevation_mapping's map, fused
    over the scans, not on one scan. Each scan's highest point per cell goes into a world-fixed running
    mean (`FusedElevationMap`, at the local grid's resolution over `extent`); the baseline then runs on
    that map resampled on the scan's robot-centric grid. The local map knows only the cells this scan's
    points fall in (the others stay unknown, as for every per-scan method). `reset()` forgets the fused
    map (a new mission).
    """

    def __init__(self, inner, extent: Grid, z_range: tuple[float, float] | None = None):
        if not hasattr(inner, "predict_elevation"):
            raise TypeError(f"{type(inner).__name__} cannot run on a fused elevation map (no predict_elevation)")
        self.inner, self.grid, self.name = inner, inner.grid, inner.name
        r = self.grid.resolution
        self.z_range = z_range or getattr(inner, "z_range", (-2.0, 2.0))
        self.map_grid = Grid(extent.x_min, extent.y_min, r, int(np.ceil(extent.nx * extent.resolution / r - 1e-9)),
                             int(np.ceil(extent.ny * extent.resolution / r - 1e-9)))
        self.reset()

    def reset(self) -> None:
        """Forget every fused scan."""
        from gsat.baselines.elevation import FusedElevationMap

        self.fused = FusedElevationMap(self.map_grid)

    def predict_at(self, points: np.ndarray, pose: np.ndarray) -> LocalMap:
        """Fuse a levelled scan (N, >=3) at pose (4, 4) world <- sensor; the local map of the fused elevation."""
        from gsat.baselines.elevation import yaw_pose

        level = yaw_pose(pose[0, 3], pose[1, 3], pose[2, 3], float(np.arctan2(pose[1, 0], pose[0, 0])))
        inside = points[crop_points(points, self.grid, *self.z_range)]
        self.fused.add_scan(inside, level)
        return self.inner.predict_elevation(self.fused.local_elevation(self.grid, level), inside)


class SlopeGatedPredictor:
    """A mapping method whose local maps call the cells steeper than a limit obstacles (traversability 0).

    A geometric safety layer beyond the paper, as elevation-map pipelines put a slope filter beside a learnt
    layer: `gsat.mapping.steep_cells` on each scan, at r_min..r_max [m] from the sensor. The other cells and
    layers are the inner method's. `reset()` is passed on (a new mission).
    """

    def __init__(self, inner, limit_deg: float, radius: float = 0.45, r_min: float = 2.0, r_max: float = np.inf):
        if not 0.0 < limit_deg < 90.0:
            raise ValueError(f"slope gate: limit {limit_deg} deg must lie in (0, 90)")
        if radius <= 0.0 or r_min < 0.0 or r_max <= r_min:
            raise ValueError(f"slope gate: radius {radius} m must be > 0 and 0 <= r_min {r_min} < r_max {r_max} m")
        self.inner, self.grid, self.name = inner, inner.grid, inner.name
        self.limit_deg, self.radius = float(limit_deg), float(radius)  # [deg], [m]
        self.r_min, self.r_max = float(r_min), float(r_max)  # [m]
        self.gated = 0  # cells set to 0 over every map made

    def reset(self) -> None:
        """A new mission: the inner method forgets what it fused."""
        if hasattr(self.inner, "reset"):
            self.inner.reset()

    def _gate(self, lm: LocalMap, points: np.ndarray) -> LocalMap:
        from gsat.mapping import steep_cells

        steep = steep_cells(points, lm.grid, self.limit_deg, self.radius, self.r_min, self.r_max)
        steep &= np.isfinite(lm.traversability)
        self.gated += int(steep.sum())
        return dataclasses.replace(lm, traversability=np.where(steep, np.float32(0.0), lm.traversability))

    def predict(self, points: np.ndarray) -> LocalMap:
        """Local map of a levelled scan (N, >=3), the steep cells obstacles."""
        return self._gate(self.inner.predict(points), points)

    def predict_at(self, points: np.ndarray, pose: np.ndarray) -> LocalMap:
        """Local map of a levelled scan at pose (4, 4) world <- sensor (the inner method's `predict_at` if any)."""
        inner = self.inner.predict_at(points, pose) if hasattr(self.inner, "predict_at") else self.inner.predict(points)
        return self._gate(inner, points)


class OnnxPredictor:
    """GSAT inference through onnxruntime on a `gsat export` model; the same LocalMap as GSATPredictor.

    Grid, hypersphere radius, z range and M come from the model's metadata_props (the centre is inside
    the graph). `threads`: onnxruntime intra-op threads (default 1: on a 2-core robot computer the second
    core stays free for the driver/ROS, and spinning thread pools stall when it is busy).
    """

    name = "gsat-onnx"

    def __init__(self, onnx_path: str | Path, threads: int = 1):
        from gsat.export import decode_metadata, onnx_session

        self.path = Path(onnx_path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no ONNX model (write one with `gsat export`)")
        self.session = onnx_session(self.path, threads)
        meta = decode_metadata(self.session.get_modelmeta().custom_metadata_map)
        self.metadata = meta
        self.grid = Grid(float(meta["x_min"]), float(meta["y_min"]), float(meta["resolution"]), int(meta["nx"]),
                         int(meta["ny"]))
        self.center = np.asarray(meta["center"], dtype=np.float32)  # (L,)
        self.radius = float(meta["radius"])
        self.z_range = (float(meta["z_min"]), float(meta["z_max"]))
        self.max_points = int(meta["max_points"])
        self.ground_radius = float(meta.get("ground_radius", 0.0))
        self.permeability = bool(meta.get("permeability", False))
        self.slope_radius = float(meta.get("slope_radius", 0.0))
        self.overhang_height = float(meta.get("overhang_height", 0.0))
        self.overhang_radius = float(meta.get("overhang_radius", 0.45))
        self.empty_unknown = bool(meta.get("empty_unknown", True))

    def pillar_points(self, points: np.ndarray) -> PillarPoints:
        """Compact pillars of a levelled scan on the model's grid (same seed as GSATPredictor)."""
        return predictor_pillars(self, points)

    def pillars(self, points: np.ndarray):
        """Padded pillars (the model's input) of a levelled scan."""
        return self.pillar_points(points).padded()

    def run(self, pillars) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw outputs tau (nx, ny), distance (nx, ny), latent (nx, ny, L) of one scan's pillars."""
        if len(pillars.counts) == 0:  # nothing to run: every cell unknown
            shape = self.grid.shape
            return (np.full(shape, np.nan, np.float32), np.full(shape, np.nan, np.float32),
                    np.full((*shape, len(self.center)), np.nan, np.float32))
        feeds = {"features": pillars.features, "coords": pillars.coords.astype(np.int64),
                 "counts": pillars.counts.astype(np.int64)}
        tau, dist, latent = self.session.run(["tau", "distance", "latent"], feeds)
        return tau, dist, latent

    def predict(self, points: np.ndarray) -> LocalMap:
        """Layers of one levelled scan (N, >=3)."""
        pp = self.pillar_points(points)
        tau, dist, _ = self.run(pp.padded())
        return layers_from_pillars(pp, tau, dist, self.radius)


def collect_latents(checkpoint: Path, cache: Path, seqs: list[str], max_samples: int = 40):
    """Latents (N, L) of labelled occupied cells, their BEV labels (N,), the centre (L,) and the radius."""
    from gsat.data.frame import DataError
    from gsat.data.samples import list_cached, load_sample_arrays

    pred = GSATPredictor.from_checkpoint(checkpoint)
    files = list_cached(cache, seqs)
    step = max(1, len(files) // max_samples)
    lat, lab = [], []
    for path in files[::step]:
        arr = load_sample_arrays(path)
        if "bev_labels" not in arr:
            raise DataError(f"{path}: no BEV labels to colour the latent space by")
        p = pred.pillars(arr["points"])
        coords = torch.from_numpy(p.coords.astype(np.int64))
        coords = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
        with torch.inference_mode():
            counts = torch.from_numpy(p.counts.astype(np.int64))
            maps = pred.net.dense_maps(torch.from_numpy(p.features), coords, counts, 1, pred.center, True)
        z = maps.latent[0].numpy()  # (nx, ny, L)
        labels = arr["bev_labels"]
        keep = (labels > 0) & np.isfinite(z).all(axis=-1)
        lat.append(z[keep])
        lab.append(labels[keep])
    if not lat:
        raise DataError(f"{cache}: no samples in {seqs}")
    return np.concatenate(lat), np.concatenate(lab), pred.center.numpy(), pred.radius
