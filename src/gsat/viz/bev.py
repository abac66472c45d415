"""BEV figures: label grids with a legend (matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch

from gsat.bev import Grid
from gsat.data.ontology import BEV_CLASS_COLOURS, BEV_CLASS_NAMES
from gsat.viz.figure import save_png


def bev_label_image(label: np.ndarray) -> np.ndarray:
    """RGB image (nx, ny, 3) float of BEV labels (nx, ny): unknown grey, normal green, anomalous red."""
    lut = np.zeros((256, 3))
    for k, rgb in BEV_CLASS_COLOURS.items():
        lut[k] = np.asarray(rgb) / 255.0
    return lut[label]


def save_bev_labels(label: np.ndarray, grid: Grid, path: Path, title: str = "", count: np.ndarray | None = None,
                    points: np.ndarray | None = None) -> Path:
    """Write a PNG of BEV labels in metric axes (x right, y up, sensor at the origin) with a legend."""
    ncols = 2 if count is not None else 1
    fig, axes = plt.subplots(1, ncols, figsize=(6 * ncols, 5.6), squeeze=False)
    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    ax = axes[0, 0]
    ax.imshow(np.transpose(bev_label_image(label), (1, 0, 2)), origin="lower", extent=extent,
              interpolation="nearest")
    handles = [Patch(color=np.asarray(BEV_CLASS_COLOURS[k]) / 255, label=f"{BEV_CLASS_NAMES[k]} "
                     f"({int((label == k).sum())} cells)") for k in BEV_CLASS_NAMES]
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    ax.plot(0, 0, marker="^", color="k", markersize=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"BEV labels, {grid.nx} x {grid.ny} cells at {grid.resolution} m")
    if count is not None:
        ax2 = axes[0, 1]
        shown = np.ma.masked_equal(count.T, 0)
        im = ax2.imshow(np.ma.log10(shown), origin="lower", extent=extent, cmap="viridis", interpolation="nearest")
        fig.colorbar(im, ax=ax2, label="log10 points per cell")
        ax2.set_xlabel("x [m]")
        ax2.set_title("points per cell")
    fig.tight_layout()
    return save_png(fig, path, dpi=110)
