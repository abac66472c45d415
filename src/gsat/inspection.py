"""Per-class point and cell statistics of one scan on a BEV grid (`gsat inspect`)."""

from __future__ import annotations

import numpy as np

from gsat.bev import Grid, crop_points, point_counts, project_labels
from gsat.data.ontology import BEV_CLASS_NAMES, Ontology, class_name


def inspect_points(
    points: np.ndarray, semantic: np.ndarray | None, grid: Grid, ontology: Ontology,
    z_range: tuple[float, float] = (-2.0, 2.0),
) -> tuple[dict, np.ndarray, np.ndarray]:
    """Statistics of a scan (N, >=3) and its BEV `label` (nx, ny) uint8 and `count` (nx, ny) int32 arrays.

    Without semantic labels every occupied cell is reported as unknown in `label`.
    """
    inside = crop_points(points, grid, *z_range)
    pts = points[inside]
    count = point_counts(pts, grid)
    report: dict = {
        "points": int(len(points)),
        "points_in_grid": int(inside.sum()),
        "grid": {"nx": grid.nx, "ny": grid.ny, "resolution": grid.resolution,
                 "x_min": grid.x_min, "y_min": grid.y_min},
        "cells_occupied": int((count > 0).sum()),
        "cells_total": grid.nx * grid.ny,
    }
    if semantic is None:
        label = np.zeros(grid.shape, np.uint8)
        return report, label, count
    ids, n = np.unique(semantic, return_counts=True)
    report["points_per_class"] = {class_name(i): int(c) for i, c in zip(ids, n, strict=True)}
    ids_in, n_in = np.unique(semantic[inside], return_counts=True)
    report["points_per_class_in_grid"] = {class_name(i): int(c) for i, c in zip(ids_in, n_in, strict=True)}
    label = project_labels(pts, ontology.category(semantic[inside]), grid)
    report["cells_per_label"] = {BEV_CLASS_NAMES[k]: int((label == k).sum()) for k in BEV_CLASS_NAMES}
    # Which classes the occupied cells hold (a cell counts once per class present in it).
    ix, iy, ok = grid.cell_index(pts)
    cell = (ix * grid.ny + iy)[ok]
    pairs = np.unique(cell.astype(np.int64) * 65536 + semantic[inside][ok].astype(np.int64))
    cls, ncell = np.unique(pairs % 65536, return_counts=True)
    report["cells_per_class"] = {class_name(i): int(c) for i, c in zip(cls, ncell, strict=True)}
    return report, label, count
