"""Side-by-side scoring of GSAT, DEM-Trav and LeSTA on exactly the same cells (`evaluate --method`, `compare`).

Every method predicts `LocalMap` layers on the evaluation grid (12 m x 12 m at 0.15 m by default) from the
same cached, levelled scans. The scored cells are the labelled cells of the evaluation grid that hold points
(semantic labels, or the simulator's platform raster), whatever a method predicts there: a cell a method leaves
unknown counts as "not traversable" for it, so no method can improve its score by abstaining. GSAT through
`gsat.evaluate` scores the occupied labelled cells, which are the same cells.

`compare` (`gsat compare`) runs the three methods over one pass of the same cached scans of one or more
datasets (a wheeled and a legged one, say) and adds the paper's mapping experiment (Sec. VI-A): per
terrain class of the simulator's world (`terrain_classes`), the share of the scored cells that each method
calls traversable next to the share the platform's ground truth calls traversable, and the fused maps of
every method side by side, each scored against the platform's ground truth (`score_fused`).
"""

from __future__ import annotations

import json as jsonlib
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gsat.bev import Grid, crop_points, point_counts, project_labels
from gsat.config import Config, ConfigError
from gsat.data.frame import DataError
from gsat.data.ontology import ANOMALOUS, NORMAL, UNKNOWN
from gsat.metrics import BinaryAccumulator

log = logging.getLogger(__name__)

METHODS = ("gsat", "dem-trav", "lesta")


def make_baseline_predictor(method: str, grid: Grid, cfg: Config, checkpoint: Path | None = None,
                            preset: str = "wheeled"):
    """A DEM-Trav (platform preset) or LeSTA (checkpoint) predictor on `grid`."""
    from gsat.predict import DemTravPredictor, LestaPredictor

    z_range = (cfg.grid.z_min, cfg.grid.z_max)
    if method == "dem-trav":
        from gsat.baselines.dem_trav import dem_trav_preset

        return DemTravPredictor(grid, dem_trav_preset(preset), z_range)
    if method == "lesta":
        if checkpoint is None:
            raise DataError("--method lesta needs --checkpoint LESTA.pt (from `gsat baseline lesta train`)")
        pred = LestaPredictor.from_checkpoint(Path(checkpoint), grid)
        pred.z_range = z_range
        return pred
    raise ValueError(f"unknown method {method!r} (known: {', '.join(METHODS)})")


def semantic_truth(points: np.ndarray, semantic: np.ndarray, grid: Grid, lut: np.ndarray,
                   z_range: tuple[float, float]) -> np.ndarray:
    """BEV labels (nx, ny) of a levelled scan from its per-point semantic ids (0 unknown, 1 normal, 2 anomalous)."""
    inside = crop_points(points, grid, *z_range)
    return project_labels(points[inside], lut[semantic[inside]], grid)


def platform_truth(points: np.ndarray, truth, pose: np.ndarray, grid: Grid, z_range: tuple[float, float],
                   threshold: float = 0.5) -> np.ndarray:
    """Platform labels (nx, ny) of the window cells that hold points of the scan; unknown elsewhere."""
    from gsat.evaluate import platform_labels

    out = platform_labels(truth.raster, truth.origin, truth.resolution, pose, grid, threshold)
    inside = crop_points(points, grid, *z_range)
    out[point_counts(points[inside], grid) == 0] = UNKNOWN  # cells without points are not scored
    return out


def add_layers(acc: BinaryAccumulator, layers, truth: np.ndarray, gt: str, threshold: float = 0.5) -> None:
    """Score one scan's LocalMap: `normal` vs semantic labels, or traversability >= threshold vs the platform."""
    if gt == "semantic":
        pred = np.nan_to_num(layers.normal, nan=0.0) >= 0.5
        score = np.nan_to_num(layers.anomaly, nan=np.inf)
    else:
        pred = np.nan_to_num(layers.traversability, nan=0.0) >= threshold
        score = 1.0 - np.nan_to_num(layers.traversability, nan=0.0)
    acc.add(pred, truth, score)


def evaluate_predictor(predictor, data: Path, seqs: Sequence[str], cfg: Config, gt: str = "semantic",
                       cache: Path | None = None, platform: str | None = None, progress: bool = True) -> dict:
    """Precision/recall/F1/AUROC of a predictor's `normal` layer (semantic) or traversability >= 0.5 (platform)."""
    from tqdm import tqdm

    from gsat.data.dataset import ensure_cache
    from gsat.data.ontology import load_ontology
    from gsat.data.samples import list_cached, load_sample, read_index
    from gsat.evaluate import load_platform_truth, result_with_rates

    ev = cfg.evaluation
    grid = Grid.centered(ev.length_x, ev.length_y, ev.resolution)
    z_range = (cfg.grid.z_min, cfg.grid.z_max)
    predictor.grid = grid
    cache_dir = ensure_cache(Path(data), list(seqs), Path(cache) if cache else Path(data) / ".gsat-cache", cfg,
                             progress)
    lut = load_ontology(cfg.data.ontology).lut()
    truths = {}
    if gt == "platform":
        for s in seqs:
            index = read_index(cache_dir, s) or {}
            truths[s] = load_platform_truth(Path(index.get("source", Path(data) / s)), platform)
    acc = BinaryAccumulator()
    files = list_cached(cache_dir, list(seqs))
    for path in tqdm(files, desc=f"evaluate {predictor.name}", unit="scan", disable=None if progress else True):
        sample = load_sample(path)
        pts = sample.points
        if gt == "semantic":
            if sample.semantic is None:
                raise DataError(f"{path}: no semantic labels; use --gt platform for simulated data")
            truth = semantic_truth(pts, sample.semantic, grid, lut, z_range)
        else:
            t = truths[path.parent.name]
            truth = platform_truth(pts, t, t.poses[sample.index], grid, z_range, ev.tau_threshold)
        add_layers(acc, predictor.predict(pts), truth, gt, ev.tau_threshold)
    out = {**result_with_rates(acc), "method": predictor.name, "gt": gt, "sequences": ",".join(seqs),
           "samples": len(files)}
    log.info("%s on %s (%s): precision %.4f recall %.4f F1 %.4f over %d cells", predictor.name, ",".join(seqs), gt,
             out["precision"], out["recall"], out["f1"], out["cells"])
    return out


def evaluate_method(method: str, data: Path, seqs: Sequence[str], cfg: Config, gt: str = "semantic",
                    checkpoint: Path | None = None, cache: Path | None = None, platform: str | None = None,
                    preset: str | None = None, json: Path | None = None, progress: bool = True,
                    overrides: list[str] | None = None) -> dict:
    """Score one method; GSAT goes through `gsat.evaluate.evaluate` (its own checkpoint and config)."""
    from gsat.data.kitti import atomic_write_text

    if method == "gsat":
        from gsat.evaluate import evaluate

        if checkpoint is None:
            raise DataError("--method gsat needs --checkpoint RUN/best.pt")
        result = evaluate(checkpoint, data, seqs, overrides=overrides, gt=gt, cache=cache, platform=platform,
                          progress=progress)
        result["method"] = "gsat"
    else:
        grid = Grid.centered(cfg.evaluation.length_x, cfg.evaluation.length_y, cfg.evaluation.resolution)
        pred = make_baseline_predictor(method, grid, cfg, checkpoint, preset or platform or "wheeled")
        result = evaluate_predictor(pred, Path(data), seqs, cfg, gt, cache, platform, progress)
    if json:
        atomic_write_text(Path(json), jsonlib.dumps(result, indent=2, default=float) + "\n")
    return result


# ----------------------------------------------------------------------------- terrain classes (world truth)

TERRAIN_CLASSES = ("road", "grass", "low bush", "high bush", "rock", "tree", "slope")  # codes 1..7; 0 = other
OTHER = 0
SLOPE_DEG = 10.0  # [deg] terrain steeper than this is "slope" (the wheeled platform slows down from 6 deg)
WORLD_CLASS_KEYS = ("height", "resolution", "veg_kind", "on_trail", "classes", "obstacle_height")


def terrain_classes(world: Mapping[str, np.ndarray], slope_deg: float = SLOPE_DEG) -> np.ndarray:
    """Terrain class (nx, ny) uint8 of every world cell: 1 + index in TERRAIN_CLASSES, 0 = other.

    From the simulator's world rasters (gsat.sim.world), later rules winning: grass = grass vegetation,
    road = on a trail, slope = ground (smoothed over half the platform's contact patch, as the platform
    model does) steeper than `slope_deg`, low bush / high bush = the vegetation kind, other = any other
    solid object's footprint (vehicles, logs, fences, ...), rock = the ground class of rocks and rubble
    (RELLIS-3D 'rubble'), tree = a tree trunk's footprint. Everything else (bare ground off the trails,
    mud, puddles) is other too.
    """
    from scipy import ndimage

    from gsat.sim.objects import RUBBLE, TREE
    from gsat.sim.platform import CONTACT, GRASS_VEG, HIGH_BUSH_VEG, LOW_BUSH_VEG

    missing = [k for k in WORLD_CLASS_KEYS if k not in world]
    if missing:
        raise DataError(f"world rasters lack {', '.join(missing)} (expected a world.npz of `gsat simulate`)")
    res = float(world["resolution"])
    smooth = ndimage.gaussian_filter(np.asarray(world["height"], np.float64), 0.5 * CONTACT / res)
    gx, gy = np.gradient(smooth, res)
    steep = np.hypot(gx, gy) > np.tan(np.radians(slope_deg))
    veg, cls = np.asarray(world["veg_kind"]), np.asarray(world["classes"])
    out = np.full(veg.shape, OTHER, np.uint8)
    rules = {"grass": veg == GRASS_VEG, "road": np.asarray(world["on_trail"], bool), "slope": steep,
             "low bush": veg == LOW_BUSH_VEG, "high bush": veg == HIGH_BUSH_VEG,
             "other": np.asarray(world["obstacle_height"]) > 0, "rock": cls == RUBBLE,
             "tree": cls == TREE}  # in priority order: later rules win
    for name, mask in rules.items():  # one whole-raster step per class
        out[mask] = 1 + TERRAIN_CLASSES.index(name) if name != "other" else OTHER
    return out


def load_terrain_classes(world_path: Path, slope_deg: float = SLOPE_DEG) -> np.ndarray:
    """`terrain_classes` of a world.npz file; errors name the file."""
    try:
        with np.load(world_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in WORLD_CLASS_KEYS if k in z.files}
    except (OSError, ValueError) as exc:
        raise DataError(f"{world_path}: cannot read the world file ({exc})") from exc
    try:
        return terrain_classes(arrays, slope_deg)
    except DataError as exc:
        raise DataError(f"{world_path}: {exc}") from None


def class_counts(classes: np.ndarray, scored: np.ndarray, positive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scored cells per terrain class (K,) and how many of them are positive (K,), K = 1 + len(TERRAIN_CLASSES)."""
    n = 1 + len(TERRAIN_CLASSES)
    c = np.asarray(classes, np.int64)[scored]
    return (np.bincount(c, minlength=n)[:n],
            np.bincount(c, weights=np.asarray(positive, np.float64)[scored], minlength=n)[:n].astype(np.int64))


# ----------------------------------------------------------------------------- gsat compare

DISPLAY = {"gsat": "GSAT", "dem-trav": "DEM-Trav", "lesta": "LeSTA"}


@dataclass
class DatasetSpec:
    """One dataset of a comparison: its name (= the platform), data, sequences and the methods' models."""

    name: str
    data: Path
    seqs: list[str] = field(default_factory=list)  # empty: every sequence of `data`
    gsat: Path | None = None
    lesta: Path | None = None
    cache: Path | None = None  # where a folder dataset is prepared (default DATA/.gsat-cache)
    preset: str | None = None  # DEM-Trav thresholds (default: the name)


@dataclass
class MethodScores:
    """One method on one dataset: semantic and platform accumulators, traversable cells per terrain class."""

    semantic: BinaryAccumulator = field(default_factory=BinaryAccumulator)
    platform: BinaryAccumulator = field(default_factory=BinaryAccumulator)
    traversable: np.ndarray = field(default_factory=lambda: np.zeros(1 + len(TERRAIN_CLASSES), np.int64))
    fused: BinaryAccumulator = field(default_factory=BinaryAccumulator)  # fused map vs platform GT (`score_fused`)


@dataclass
class DatasetScores:
    """Everything `gsat compare` found on one dataset (tables and figures are built from this)."""

    name: str
    sequences: list[str]
    samples: int = 0
    class_cells: np.ndarray = field(default_factory=lambda: np.zeros(1 + len(TERRAIN_CLASSES), np.int64))
    gt_traversable: np.ndarray = field(default_factory=lambda: np.zeros(1 + len(TERRAIN_CLASSES), np.int64))
    methods: dict[str, MethodScores] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)  # method -> why it was not run
    maps: dict = field(default_factory=dict)  # method -> fused LocalMap of the first sequence (+ "ground truth")
    trajectory: np.ndarray | None = None  # (K, 2) world positions [m] of the mapped scans
    class_map: np.ndarray | None = None  # terrain class per cell of the maps' grid (NaN where unobserved)


class WindowPredictor:
    """A predictor on a grid that contains the evaluation window; predictions cropped to the window."""

    def __init__(self, predictor, window: Grid, sx: slice, sy: slice):
        self.inner, self.grid, self.sx, self.sy = predictor, window, sx, sy
        self.name = predictor.name

    def predict(self, points: np.ndarray):
        """The inner predictor's LocalMap, cut to the window."""
        from gsat.mapping import LAYERS, LocalMap

        full = self.inner.predict(points)
        return LocalMap(self.grid, *(getattr(full, k)[self.sx, self.sy] for k in LAYERS))


def gsat_window_predictor(checkpoint: Path, window: Grid):
    """GSAT on its trained grid cropped to the window (as `gsat evaluate`), else directly on the window grid.

    Several checkpoints (paths joined by ','): their `EnsemblePredictor` (on the first one's grid)."""
    from gsat.predict import gsat_predictor

    try:
        pred = gsat_predictor(checkpoint, fused=False)
        if abs(pred.grid.resolution - window.resolution) > 1e-9:
            raise ValueError(f"trained at {pred.grid.resolution} m cells, the evaluation window has "
                             f"{window.resolution} m (set --set evaluation.resolution={pred.grid.resolution})")
        try:
            sub, sx, sy = pred.grid.crop(window.x_max - window.x_min, window.y_max - window.y_min)
        except ValueError:  # trained on a smaller grid: fully convolutional, run it on the window
            return gsat_predictor(checkpoint, window, fused=False)
        return WindowPredictor(pred, sub, sx, sy)
    except ValueError as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"{checkpoint}: {exc}") from exc


def method_predictors(spec: DatasetSpec, grid: Grid, cfg: Config) -> tuple[dict, dict[str, str]]:
    """The predictors of a dataset's methods on the window grid, and the methods skipped (with the reason)."""
    preds, skipped = {}, {}
    if spec.gsat is not None:
        preds["gsat"] = gsat_window_predictor(spec.gsat, grid)
    else:
        skipped["gsat"] = f"no GSAT checkpoint (--gsat {spec.name}=RUN/best.pt)"
    preset = spec.preset or spec.name
    try:
        preds["dem-trav"] = make_baseline_predictor("dem-trav", grid, cfg, preset=preset)
    except ValueError as exc:
        raise ConfigError(f"dataset {spec.name}: {exc}; choose one with --dem-trav-preset {spec.name}=PRESET") from None
    if spec.lesta is not None:
        preds["lesta"] = make_baseline_predictor("lesta", grid, cfg, Path(spec.lesta))
    else:
        skipped["lesta"] = f"no LeSTA checkpoint (--lesta {spec.name}=LESTA.pt)"
    for method, why in skipped.items():
        log.warning("%s: %s skipped: %s", spec.name, DISPLAY[method], why)
    return preds, skipped


def dataset_sequences(data: Path) -> list[str]:
    """Every sequence of a folder dataset or a sample cache; error naming the folder when there is none."""
    from gsat.data.kitti import list_sequences
    from gsat.data.samples import INDEX_FILE

    data = Path(data)
    if not data.is_dir():
        raise DataError(f"{data}: no such dataset or cache folder")
    seqs = sorted(p.name for p in data.iterdir() if (p / INDEX_FILE).is_file()) or list_sequences(data)
    if not seqs:
        raise DataError(f"{data}: no sequences found (neither a folder dataset nor a cache of `gsat prepare`)")
    return seqs


def raster_on_grid(raster: np.ndarray, truth, world: Grid, observed: np.ndarray) -> np.ndarray:
    """A world raster (of the truth's origin and resolution) at a grid's cell centres, NaN where not observed."""
    from gsat.evaluate import sample_raster

    cx, cy = world.cell_centers()
    xy = np.stack(np.meshgrid(cx, cy, indexing="ij"), axis=-1)  # (nx, ny, 2)
    return np.where(observed, sample_raster(raster, truth.origin, truth.resolution, xy), np.nan).astype(np.float32)


def ground_truth_map(truth, world: Grid, observed: np.ndarray, threshold: float = 0.5):
    """The platform's GT raster as a LocalMap on a world grid, known where `observed` (nx, ny)."""
    from gsat.mapping import LocalMap

    trav = raster_on_grid(truth.raster, truth, world, observed)
    known = np.isfinite(trav)
    normal = np.where(known, (trav >= threshold).astype(np.float32), np.nan).astype(np.float32)
    return LocalMap(world, trav, (1.0 - trav).astype(np.float32), normal,
                    np.full(world.shape, np.nan, np.float32), known)


def score_fused(maps: Mapping[str, object], gt, threshold: float = 0.5) -> dict[str, BinaryAccumulator]:
    """Each method's fused map (traversability >= threshold) against the GT map, on the cells every map observed.

    maps: method -> fused LocalMap on one world grid; gt: the platform GT LocalMap on that grid. A cell counts
    once, however many scans saw it, so this is the score of the map a robot is left with.
    """
    common = np.isfinite(gt.traversability)
    for m in maps.values():
        common &= m.observed
    truth = np.where(gt.traversability >= threshold, NORMAL, ANOMALOUS).astype(np.uint8)
    out = {}
    for method, m in maps.items():
        acc = BinaryAccumulator()
        acc.add(np.nan_to_num(m.traversability, nan=0.0) >= threshold, truth, valid=common)
        out[method] = acc
    return out


def compare_dataset(spec: DatasetSpec, cfg: Config, slope_deg: float = SLOPE_DEG, maps: bool = True,
                    progress: bool = True) -> DatasetScores:
    """Every method over one pass of a dataset's cached scans: metrics, terrain-class shares, fused maps.

    `maps`: fuse every method's maps along the first sequence (log-odds, `gsat.mapping.FusedMap`) and score
    them against the platform GT (`score_fused`).
    """
    from tqdm import tqdm

    from gsat.data.dataset import ensure_cache
    from gsat.data.ontology import load_ontology
    from gsat.data.samples import list_cached, load_sample, read_index
    from gsat.evaluate import find_world, load_platform_truth, sample_raster, window_world_xy
    from gsat.mapping import FusedMap, world_grid_for

    ev = cfg.evaluation
    grid = Grid.centered(ev.length_x, ev.length_y, ev.resolution)
    z_range = (cfg.grid.z_min, cfg.grid.z_max)
    seqs = list(spec.seqs) or dataset_sequences(spec.data)
    predictors, skipped = method_predictors(spec, grid, cfg)  # bad models fail before any preparation
    cache = ensure_cache(Path(spec.data), seqs, spec.cache or Path(spec.data) / ".gsat-cache", cfg, progress)
    lut = load_ontology(cfg.data.ontology).lut()
    truths, classes = {}, {}
    for s in seqs:
        seq_dir = Path((read_index(cache, s) or {}).get("source", Path(spec.data) / s))
        truths[s] = load_platform_truth(seq_dir, spec.name)
        classes[s] = load_terrain_classes(find_world(seq_dir), slope_deg)
    out = DatasetScores(spec.name, seqs, skipped=skipped, methods={m: MethodScores() for m in predictors})
    files = list_cached(cache, seqs)
    first = [p for p in files if p.parent.name == seqs[0]]
    fused = {}
    if maps and first:
        t = truths[seqs[0]]
        world = world_grid_for(t.poses[[int(p.stem) for p in first]], grid)
        fused = {m: FusedMap(world) for m in predictors}
    traj = []
    for path in tqdm(files, desc=f"compare {spec.name}", unit="scan", disable=None if progress else True):
        sample = load_sample(path)
        pts, seq = sample.points, path.parent.name
        t = truths[seq]
        pose = t.poses[sample.index]  # (4, 4) world <- sensor
        plat = platform_truth(pts, t, pose, grid, z_range, ev.tau_threshold)
        sem = semantic_truth(pts, sample.semantic, grid, lut, z_range) if sample.semantic is not None else None
        cls = np.nan_to_num(sample_raster(classes[seq], t.origin, t.resolution, window_world_xy(grid, pose)),
                            nan=OTHER).astype(np.int64)  # (nx, ny) terrain class under each window cell
        scored = plat != UNKNOWN
        n, k = class_counts(cls, scored, plat == NORMAL)
        out.class_cells += n
        out.gt_traversable += k
        for method, pred in predictors.items():
            layers = pred.predict(pts)
            scores = out.methods[method]
            if sem is not None:
                add_layers(scores.semantic, layers, sem, "semantic")
            add_layers(scores.platform, layers, plat, "platform", ev.tau_threshold)
            trav = np.nan_to_num(layers.traversability, nan=0.0) >= ev.tau_threshold
            scores.traversable += class_counts(cls, scored, trav)[1]
            if method in fused and seq == seqs[0]:
                fused[method].add(layers, pose)
        if fused and seq == seqs[0]:
            traj.append(pose[:2, 3])
        out.samples += 1
    if fused:
        out.maps = {m: f.local_map() for m, f in fused.items()}
        seen = np.any([m.observed for m in out.maps.values()], axis=0)
        world = next(iter(fused.values())).grid
        out.maps["ground truth"] = ground_truth_map(truths[seqs[0]], world, seen, ev.tau_threshold)
        fused_maps = {m: lm for m, lm in out.maps.items() if m in out.methods}
        for method, acc in score_fused(fused_maps, out.maps["ground truth"], ev.tau_threshold).items():
            out.methods[method].fused = acc
        out.class_map = raster_on_grid(classes[seqs[0]], truths[seqs[0]], world, seen)
        out.trajectory = np.asarray(traj)
    return out


def _fmt(value: float | None, cells: int) -> str:
    return "–" if not cells or value is None else f"{value:.3f}"


def _share(k: int, n: int) -> str:
    return "–" if not n else f"{100.0 * k / n:.0f}%"


def _metric_cells(acc: BinaryAccumulator) -> list[str]:
    r = acc.result()
    return [_fmt(r[m], r["cells"]) for m in ("precision", "recall", "f1")]


def comparison_rows(datasets: Sequence[DatasetScores]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the comparison table: per dataset one row per method, the ground truth, cell counts."""
    header = ["dataset", "method", "P sem", "R sem", "F1 sem", "P GT", "R GT", "F1 GT", "F1 map", *TERRAIN_CLASSES]
    rows = []
    for d in datasets:
        n = d.class_cells[1:]
        for method in METHODS:
            if method in d.methods:
                s = d.methods[method]
                shares = [_share(k, c) for k, c in zip(s.traversable[1:], n, strict=True)]
                rows.append([d.name, DISPLAY[method], *_metric_cells(s.semantic), *_metric_cells(s.platform),
                             _metric_cells(s.fused)[2], *shares])
            else:
                rows.append([d.name, DISPLAY[method], *["skipped"] + ["–"] * (6 + len(TERRAIN_CLASSES))])
        gt = [_share(k, c) for k, c in zip(d.gt_traversable[1:], n, strict=True)]
        rows.append([d.name, "platform GT", *["–"] * 7, *gt])
        rows.append([d.name, "cells", *["–"] * 7, *(str(int(c)) for c in n)])
    return header, rows


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table with padded columns (readable as plain text too)."""
    cols = list(zip(header, *rows, strict=True))
    width = [max(len(str(v)) for v in col) for col in cols]

    def line(values):
        return "| " + " | ".join(str(v).ljust(w) for v, w in zip(values, width, strict=True)) + " |"

    return "\n".join([line(header), "| " + " | ".join("-" * w for w in width) + " |", *map(line, rows)])


def comparison_table(datasets: Sequence[DatasetScores], slope_deg: float = SLOPE_DEG) -> str:
    """The one comparison table (Markdown) with a legend and the skipped methods."""
    header, rows = comparison_rows(datasets)
    notes = [
        "P/R/F1 sem: traversable (normal) class vs semantic labels; P/R/F1 GT: traversability >= 0.5 vs the "
        "simulator's platform ground truth (the dataset's name). Class columns: share of the scored cells of "
        f"that terrain class predicted traversable (platform GT row: share the platform can traverse; slope: "
        f"> {slope_deg:g} deg). All methods scored on the same cells.",
        "F1 map: each method's map fused along the first sequence (log-odds, as `gsat map`) against the platform "
        "ground truth, every cell that all maps observed counted once.",
    ]
    for d in datasets:
        notes += [f"{d.name}: {DISPLAY[m]} skipped: {why}" for m, why in d.skipped.items()]
        notes.append(f"{d.name}: {d.samples} scans of sequences {', '.join(d.sequences)}")
    return markdown_table(header, rows) + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"


def comparison_flat(datasets: Sequence[DatasetScores]) -> dict:
    """Flat JSON object: <dataset>_<method>_<semantic|platform|map>_<metric>, class shares and cell counts."""
    from gsat.evaluate import json_ready, result_with_rates

    out: dict = {}
    for d in datasets:
        key = d.name
        out[f"{key}_samples"] = d.samples
        out[f"{key}_sequences"] = ",".join(d.sequences)
        names = [c.replace(" ", "_") for c in TERRAIN_CLASSES]
        for i, c in enumerate(names, start=1):
            n = int(d.class_cells[i])
            out[f"{key}_{c}_cells"] = n
            out[f"{key}_gt_{c}_traversable"] = d.gt_traversable[i] / n if n else None
        for method, s in d.methods.items():
            for gt, acc in (("semantic", s.semantic), ("platform", s.platform), ("map", s.fused)):
                r = result_with_rates(acc)
                for metric in ("precision", "recall", "f1", "auroc", "cells"):
                    out[f"{key}_{method}_{gt}_{metric}"] = r[metric] if r["cells"] else None
            for i, c in enumerate(names, start=1):
                n = int(d.class_cells[i])
                out[f"{key}_{method}_{c}_traversable"] = s.traversable[i] / n if n else None
        for method, why in d.skipped.items():
            out[f"{key}_{method}_skipped"] = why
    return json_ready(out)


def compare(specs: Sequence[DatasetSpec], cfg: Config, slope_deg: float = SLOPE_DEG, json: Path | None = None,
            md: Path | None = None, png: Path | None = None, progress: bool = True) -> dict:
    """`gsat compare`: the table (Markdown), its flat values, and the files written (JSON, Markdown, PNG)."""
    from gsat.data.kitti import atomic_write_text

    names = [s.name for s in specs]
    if not specs or len(set(names)) != len(names):
        raise ConfigError(f"give each dataset once, by a distinct name (got {', '.join(names) or 'none'})")
    datasets = [compare_dataset(s, cfg, slope_deg, progress=progress) for s in specs]
    table = comparison_table(datasets, slope_deg)
    flat = comparison_flat(datasets)
    files = {}
    if json:
        atomic_write_text(Path(json), jsonlib.dumps(flat, indent=2) + "\n")
        files["json"] = str(json)
    if md:
        atomic_write_text(Path(md), "# gsat compare\n\n" + table)
        files["md"] = str(md)
    if png:
        from gsat.viz.maps import save_methods_grid_png

        rows = {d.name: {DISPLAY.get(m, m): lm for m, lm in d.maps.items()} for d in datasets if d.maps}
        trajectories = {d.name: d.trajectory for d in datasets if d.maps}
        class_maps = {d.name: d.class_map for d in datasets if d.maps}
        save_methods_grid_png(Path(png), rows, trajectories=trajectories, classes=class_maps,
                              class_names=TERRAIN_CLASSES,
                              title="fused traversability along the first evaluation sequence (same scans)")
        files["png"] = str(png)
    return {"table": table, "flat": flat, "datasets": datasets, "files": files}


def parse_named(values: Sequence[str] | None, option: str) -> dict[str, str]:
    """NAME=VALUE strings of a repeatable option as a dict; error naming the option for a bad one."""
    out = {}
    for v in values or ():
        name, sep, rest = v.partition("=")
        if not sep or not name.strip() or not rest.strip():
            raise ConfigError(f"{option} {v!r}: expected NAME=VALUE (e.g. {option} wheeled=...)")
        if name.strip() in out:
            raise ConfigError(f"{option}: {name.strip()} given twice")
        out[name.strip()] = rest.strip()
    return out


def dataset_specs(data: Sequence[str], gsat: Sequence[str] | None = None, lesta: Sequence[str] | None = None,
                  cache: Sequence[str] | None = None, preset: Sequence[str] | None = None) -> list[DatasetSpec]:
    """DatasetSpecs from `--data NAME=DIR[:SEQS]`, `--gsat/--lesta/--cache/--dem-trav-preset NAME=VALUE` options."""
    datasets = parse_named(data, "--data")
    if not datasets:
        raise ConfigError("give at least one --data NAME=DIR[:SEQS] (NAME = the platform, e.g. wheeled)")
    extra = {opt: parse_named(v, opt) for opt, v in (("--gsat", gsat), ("--lesta", lesta), ("--cache", cache),
                                                      ("--dem-trav-preset", preset))}
    for opt, named in extra.items():
        unknown = sorted(set(named) - set(datasets))
        if unknown:
            raise ConfigError(f"{opt} {', '.join(unknown)}: no --data with that name (datasets: "
                              f"{', '.join(datasets)})")
    specs = []
    for name, value in datasets.items():
        folder, seqs = value, []
        head, sep, tail = value.rpartition(":")
        if sep and head and "/" not in tail:  # DIR:SEQS
            folder, seqs = head, [s.strip() for s in tail.split(",") if s.strip()]
        opt = {k: v.get(name) for k, v in extra.items()}
        specs.append(DatasetSpec(name, Path(folder), seqs, Path(opt["--gsat"]) if opt["--gsat"] else None,
                                 Path(opt["--lesta"]) if opt["--lesta"] else None,
                                 Path(opt["--cache"]) if opt["--cache"] else None, opt["--dem-trav-preset"]))
    return specs
