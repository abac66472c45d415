"""Side-by-side scoring of GSAT, DEM-Trav and LeSTA on exactly the same cells (`evaluate --method`, `compare`).

Every method predicts `LocalMap` layers on the evaluation grid (12 m x 12 m at 0.15 m by default) from the
same cached, levelled scans. The scored cells are the labelled cells of the evaluation grid that hold points
(semantic labels, or the simulator's platform raster), whatever a method predicts there: a cell a method leaves
unknown counts as "not traversable" for it, so no method can improve its score by abstaining. GSAT through
`gsat.evaluate` scores the occupied labelled cells, which are the same cells.
"""

from __future__ import annotations

import json as jsonlib
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gsat.bev import Grid, crop_points, point_counts, project_labels
from gsat.config import Config
from gsat.data.frame import DataError
from gsat.data.ontology import UNKNOWN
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


def evaluate_predictor(predictor, data: Path, seqs: Sequence[str], cfg: Config, gt: str = "semantic",
                       cache: Path | None = None, platform: str | None = None, progress: bool = True) -> dict:
    """Precision/recall/F1/AUROC of a predictor's `normal` layer (semantic) or traversability >= 0.5 (platform)."""
    from tqdm import tqdm

    from gsat.data.dataset import ensure_cache
    from gsat.data.ontology import load_ontology
    from gsat.data.samples import list_cached, load_sample, read_index
    from gsat.evaluate import load_platform_truth, platform_labels, result_with_rates

    ev = cfg.evaluation
    grid = Grid.centered(ev.length_x, ev.length_y, ev.resolution)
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
            inside = crop_points(pts, grid, cfg.grid.z_min, cfg.grid.z_max)
            truth = project_labels(pts[inside], lut[sample.semantic[inside]], grid)
        else:
            t = truths[path.parent.name]
            truth = platform_labels(t.raster, t.origin, t.resolution, t.poses[sample.index], grid, ev.tau_threshold)
            inside = crop_points(pts, grid, cfg.grid.z_min, cfg.grid.z_max)
            truth[point_counts(pts[inside], grid) == 0] = UNKNOWN  # cells without points are not scored
        layers = predictor.predict(pts)
        if gt == "semantic":
            pred = np.nan_to_num(layers.normal, nan=0.0) >= 0.5
            score = np.nan_to_num(layers.anomaly, nan=np.inf)
        else:
            pred = np.nan_to_num(layers.traversability, nan=0.0) >= ev.tau_threshold
            score = 1.0 - np.nan_to_num(layers.traversability, nan=0.0)
        acc.add(pred, truth, score)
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
