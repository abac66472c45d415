"""`gsat prepare`: folder sequences -> cached training samples (levelled points, trajectory, G, BEV labels)."""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gsat import __version__
from gsat.bev import Grid, crop_points, project_labels
from gsat.data.frame import Sample
from gsat.data.kitti import KittiSequence
from gsat.data.ontology import Ontology
from gsat.data.samples import CACHE_VERSION, read_index, sample_path, save_sample, write_index
from gsat.supervision import (
    SupervisionParams,
    level_points,
    scan_trajectory,
    select_sample_scans,
    sequence_tau,
    supervision_grid,
)

log = logging.getLogger(__name__)

KEEP_MARGIN = 0.5  # [m] kept beyond the grid's circumscribed circle, so yaw augmentation has data
Z_MARGIN = 1.0  # [m] kept beyond the z crop, so pitch augmentation has data


def _fingerprint(seq: KittiSequence, grid: Grid, z_range: tuple[float, float], params: SupervisionParams,
                 ontology: Ontology, drop_near_points: bool) -> str:
    stat = [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in (seq.path / "poses.txt",)]
    sup = asdict(params)
    if not sup.get("past_window"):  # the default: caches made before the option existed stay valid
        sup.pop("past_window", None)
    payload = {
        "version": CACHE_VERSION, "source": str(seq.path.resolve()), "n": len(seq), "files": stat,
        "grid": asdict(grid), "z": z_range, "params": sup, "drop_near": drop_near_points,
        "normal": sorted(ontology.normal), "ignored": sorted(ontology.ignored),
        "labels": sum(p is not None for p in seq.label_paths), "velocity": seq.cmd_vel is not None,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def build_sample(
    seq: KittiSequence, t: int, tau: np.ndarray, params: SupervisionParams, keep_radius: float,
    z_keep: tuple[float, float], drop_near_points: bool = False,
) -> Sample:
    """Sample of scan t: points levelled and cropped to keep_radius [m] / z_keep, its supervising trajectory."""
    frame = seq[t]
    pts = level_points(frame.points, frame.pose)
    r2 = pts[:, 0] ** 2 + pts[:, 1] ** 2
    keep = (r2 <= keep_radius**2) & (pts[:, 2] >= z_keep[0]) & (pts[:, 2] <= z_keep[1])
    if drop_near_points:
        keep &= r2 >= params.near_range**2
    traj, traj_tau = scan_trajectory(seq.poses, tau, t, params, seq.times)
    semantic = frame.semantic[keep] if frame.labels is not None else None
    return Sample(points=pts[keep], traj=traj, tau=traj_tau, semantic=semantic, sequence=seq.name,
                  index=t, stamp=frame.stamp)


def prepare_sequence(
    root: Path, seq_name: str, cache: Path, grid: Grid, z_range: tuple[float, float],
    params: SupervisionParams, ontology: Ontology, drop_near_points: bool = False, force: bool = False,
    progress: bool = True,
) -> dict:
    """Prepare one sequence into cache/<sequence>/, skipping it when the cache is up to date."""
    seq = KittiSequence(root, seq_name)
    fp = _fingerprint(seq, grid, z_range, params, ontology, drop_near_points)
    index = read_index(cache, seq.name)
    if not force and index is not None and index.get("fingerprint") == fp:
        if all(sample_path(cache, seq.name, i).is_file() for i in index["samples"]):
            return {"sequence": seq.name, "samples": len(index["samples"]), "skipped": True}
    tau = sequence_tau(seq.cmd_vel, seq.meas_vel, len(seq), params.eta, params.v_th)
    chosen = select_sample_scans(seq.times, seq.cmd_vel, params.sample_period, params.require_motion)
    keep_radius = 0.5 * float(np.hypot(grid.x_max - grid.x_min, grid.y_max - grid.y_min)) + KEEP_MARGIN
    z_keep = (z_range[0] - Z_MARGIN, z_range[1] + Z_MARGIN)
    lut = ontology.lut()
    written, positives = [], 0
    for t in tqdm(chosen, desc=f"prepare {seq.name}", unit="scan", disable=None if progress else True):
        sample = build_sample(seq, int(t), tau, params, keep_radius, z_keep, drop_near_points)
        g = supervision_grid(sample.traj, sample.tau, grid, params.footprint_length, params.footprint_width)
        labels = None
        if sample.semantic is not None:
            inside = crop_points(sample.points, grid, *z_range)
            labels = project_labels(sample.points[inside], lut[sample.semantic[inside]], grid)
        save_sample(sample_path(cache, seq.name, int(t)), sample, g, labels)
        written.append(int(t))
        positives += int((g >= 0).sum())
    write_index(cache, seq.name, {
        "version": CACHE_VERSION, "gsat": __version__, "fingerprint": fp, "source": str(seq.path),
        "supervision": asdict(params),
        "grid": asdict(grid), "z_range": list(z_range), "samples": written,
        "labels": any(p is not None for p in seq.label_paths), "velocity": seq.cmd_vel is not None,
    })
    log.info("%s: %d samples, %d positive cells", seq.name, len(written), positives)
    return {"sequence": seq.name, "samples": len(written), "positive_cells": positives, "skipped": False}


def prepare(
    root: Path, sequences: list[str], cache: Path, grid: Grid, z_range: tuple[float, float],
    params: SupervisionParams, ontology: Ontology, drop_near_points: bool = False, force: bool = False,
    progress: bool = True,
) -> list[dict]:
    """Prepare several sequences of a folder dataset into one cache; a summary per sequence."""
    return [
        prepare_sequence(Path(root), s, Path(cache), grid, z_range, params, ontology, drop_near_points,
                         force, progress)
        for s in sequences
    ]
