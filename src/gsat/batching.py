"""Collate per-sample pillars, supervision grids and BEV labels into one batch of tensors."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from gsat.bev import Grid, PillarPoints, Pillars


@dataclass
class BatchItem:
    """One sample ready for collation: its pillars, supervision grid G and optional BEV labels."""

    pillars: Pillars | PillarPoints  # padded, or compact (training: no (P, M, 7) tensor to build and ship)
    supervision: np.ndarray  # (nx, ny) float32, -1 = unvisited, else mean tau
    labels: np.ndarray | None = None  # (nx, ny) uint8 BEV classes 0 unknown / 1 normal / 2 anomalous


@dataclass
class Batch:
    """A collated batch; pillars of all samples concatenated, cell grids stacked."""

    features: torch.Tensor  # (P_total, M, 7) float32 zero-padded beyond counts, or (K_total, 7) real points
    coords: torch.Tensor  # (P_total, 3) int64 [b, ix, iy]
    counts: torch.Tensor  # (P_total,) int64 points per pillar (>= 1, <= M)
    supervision: torch.Tensor  # (B, nx, ny) float32, -1 = unvisited
    occupancy: torch.Tensor  # (B, nx, ny) bool, True where the cell holds a pillar
    labels: torch.Tensor | None  # (B, nx, ny) uint8 BEV classes, or None
    grid: Grid

    @property
    def batch_size(self) -> int:
        """Number of samples B."""
        return int(self.supervision.shape[0])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        """Copy of the batch with every tensor on `device`."""
        move = lambda t: None if t is None else t.to(device, non_blocking=non_blocking)  # noqa: E731
        return Batch(
            move(self.features),
            move(self.coords),
            move(self.counts),
            move(self.supervision),
            move(self.occupancy),
            move(self.labels),
            self.grid,
        )

    def pin_memory(self) -> Batch:
        """Page-locked copy (DataLoader `pin_memory=True` calls this on custom batch types)."""
        pin = lambda t: None if t is None else t.pin_memory()  # noqa: E731
        return Batch(
            pin(self.features),
            pin(self.coords),
            pin(self.counts),
            pin(self.supervision),
            pin(self.occupancy),
            pin(self.labels),
            self.grid,
        )


def collate(
    pillars: Sequence[Pillars | PillarPoints],
    supervision: Sequence[np.ndarray],
    labels: Sequence[np.ndarray] | None = None,
) -> Batch:
    """Concatenate B samples' pillars (batch index prepended to coords) and stack their grids.

    `PillarPoints` give features (K_total, 7): the real points of all pillars, pillar-major; `Pillars` give
    the padded (P_total, M, 7). All samples of a batch must be of one kind.
    """
    if len(pillars) == 0:
        raise ValueError("collate: empty list of samples")
    if len(supervision) != len(pillars) or (labels is not None and len(labels) != len(pillars)):
        raise ValueError("collate: pillars, supervision and labels must have one entry per sample")
    grid = pillars[0].grid
    for i, p in enumerate(pillars):
        if p.grid != grid:
            raise ValueError(f"collate: sample {i} uses grid {p.grid}, sample 0 uses {grid}")
        if supervision[i].shape != grid.shape:
            raise ValueError(f"collate: supervision {i} has shape {supervision[i].shape}, grid is {grid.shape}")
    if len({type(p) for p in pillars}) > 1:
        raise ValueError("collate: mix of padded Pillars and compact PillarPoints in one batch")
    sizes = np.array([len(p.counts) for p in pillars])  # (B,) pillars per sample
    b = np.repeat(np.arange(len(pillars)), sizes)  # (P_total,)
    xy = np.concatenate([p.coords for p in pillars], axis=0).astype(np.int64)  # (P_total, 2)
    coords = torch.from_numpy(np.concatenate([b[:, None], xy], axis=1))  # (P_total, 3)
    if isinstance(pillars[0], PillarPoints):  # the rows written in place: no per-sample arrays to concatenate
        sizes_k = np.array([p.points.shape[1] for p in pillars])  # (B,) kept points per sample
        n_feat = {p.n_features for p in pillars}
        if len(n_feat) > 1:
            raise ValueError("collate: samples with and without the local ground feature in one batch")
        rows = np.empty((int(sizes_k.sum()), n_feat.pop()), dtype=np.float32)  # (K_total, 7 or 8)
        for p, lo, n in zip(pillars, np.cumsum(sizes_k) - sizes_k, sizes_k, strict=True):
            p.point_features(out=rows[lo:lo + n])
        features = torch.from_numpy(rows)
    else:
        features = torch.from_numpy(np.concatenate([p.features for p in pillars], axis=0))  # (P_total, M, 7)
    counts = torch.from_numpy(np.concatenate([p.counts for p in pillars]).astype(np.int64))
    sup = torch.from_numpy(np.stack([np.asarray(g, dtype=np.float32) for g in supervision]))  # (B, nx, ny)
    occ = torch.zeros(sup.shape, dtype=torch.bool)
    occ[coords[:, 0], coords[:, 1], coords[:, 2]] = True
    lab = None if labels is None else torch.from_numpy(np.stack([np.asarray(x, np.uint8) for x in labels]))
    return Batch(features.float(), coords, counts, sup, occ, lab, grid)


def collate_items(items: Sequence[BatchItem]) -> Batch:
    """DataLoader `collate_fn`: collate `BatchItem`s (labels kept only if every item has them)."""
    labels = [it.labels for it in items]
    has_labels = all(x is not None for x in labels)
    return collate([it.pillars for it in items], [it.supervision for it in items], labels if has_labels else None)


def cell_values(grids: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Values (N, ...) of stacked grids (B, nx, ny, ...) at cells (N, 3) [b, ix, iy]."""
    return grids[cells[:, 0], cells[:, 1], cells[:, 2]]
