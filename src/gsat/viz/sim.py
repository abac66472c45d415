"""Simulator figures: a world from above (classes, hillshade, legend, driven path) and its GT raster."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LightSource
from matplotlib.patches import Circle, Patch

from gsat.data.ontology import class_colour, class_name

TREE_KIND = 0  # gsat.sim.objects.KINDS.index("tree")


def class_image(classes: np.ndarray) -> np.ndarray:
    """RGB image (nx, ny, 3) float in [0, 1] of a class raster (nx, ny)."""
    lut = np.array([class_colour(c) for c in range(256)], dtype=np.float64) / 255.0
    return lut[classes]


def hillshade(rgb: np.ndarray, height: np.ndarray, resolution: float) -> np.ndarray:
    """RGB (nx, ny, 3) shaded by the relief of a heightfield (nx, ny) [m]."""
    ls = LightSource(azdeg=315, altdeg=40)
    # Image rows are y (imshow of the transposed raster): shade in that orientation.
    shaded = ls.shade_rgb(
        rgb.transpose(1, 0, 2), height.T, blend_mode="soft", vert_exag=2.0, dx=resolution, dy=resolution
    )
    return shaded.transpose(1, 0, 2)


def draw_world(
    world: Mapping[str, np.ndarray], path: str | Path, platform: str = "wheeled", title: str = "", dpi: int = 110
) -> Path:
    """PNG of a world from above (class raster + hillshade, tree crowns, legend, driven path) and its GT.

    `world` holds the arrays of world.npz (gsat.sim.world), optionally traj_base (K, 3) / traj_route.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    classes, height = np.asarray(world["classes"]), np.asarray(world["height"])
    res = float(world["resolution"])
    x0, y0 = (float(v) for v in world["origin"])
    extent = (x0, x0 + classes.shape[0] * res, y0, y0 + classes.shape[1] * res)
    fig, axes = plt.subplots(1, 2, figsize=(15, 7.2), gridspec_kw={"width_ratios": [1.15, 1]})
    ax = axes[0]
    rgb = hillshade(class_image(classes), height, res)
    ax.imshow(rgb.transpose(1, 0, 2), origin="lower", extent=extent, interpolation="nearest")
    if "obj_kind" in world:
        kind = np.asarray(world["obj_kind"])
        for x, y, d in zip(
            world["obj_x"][kind == TREE_KIND],
            world["obj_y"][kind == TREE_KIND],
            world["obj_size_x"][kind == TREE_KIND],
            strict=True,
        ):
            ax.add_patch(Circle((x, y), d / 2, facecolor=(0, 0.55, 0, 0.25), edgecolor=(0, 0.4, 0, 0.6), lw=0.5))
    _draw_path(ax, world)
    ax.set_xlim(extent[:2])
    ax.set_ylim(extent[2:])
    present = [int(c) for c in np.unique(classes)]
    handles = [Patch(color=np.asarray(class_colour(c)) / 255, label=f"{c} {class_name(c)}") for c in present]
    handles.append(Patch(facecolor=(0, 0.55, 0, 0.25), edgecolor=(0, 0.4, 0), label="tree crown"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    ax.set_title(title or "world")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax = axes[1]
    key = f"gt_{platform}"
    if key in world:
        im = ax.imshow(
            np.asarray(world[key]).T,
            origin="lower",
            extent=extent,
            cmap="RdYlGn",
            vmin=0,
            vmax=1,
            interpolation="nearest",
        )
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, label="expected tau (0 = cannot enter)")
        _draw_path(ax, world)
        ax.set_title(f"ground-truth traversability ({platform})")
        ax.set_xlabel("x [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    return path


def _draw_path(ax, world: Mapping[str, np.ndarray]) -> None:
    """Driven path (base x, y) with start and end markers, if the arrays hold one."""
    if "traj_base" not in world or len(world["traj_base"]) == 0:
        return
    xy = np.asarray(world["traj_base"])[:, :2]
    ax.plot(xy[:, 0], xy[:, 1], color="white", lw=3.0, alpha=0.8)
    ax.plot(xy[:, 0], xy[:, 1], color="black", lw=1.2)
    ax.plot(*xy[0], marker="o", color="white", mec="black", ms=7)
    ax.plot(*xy[-1], marker=">", color="black", ms=7)
