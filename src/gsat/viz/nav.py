"""Navigation figure (paper Fig. 8): trajectories and collision markers of each method over the world map."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from gsat.viz.figure import save_png
from gsat.viz.sim import class_image, hillshade

COLOURS = {"dem-trav": "#ff7f0e", "lesta": "#1f77b4", "gsat": "#d62728", "truth": "#2ca02c"}
LABELS = {"dem-trav": "DEM-Trav", "lesta": "LeSTA", "gsat": "GSAT (ours)", "truth": "ground truth"}
LOW_TINT = np.array([0.3, 0.6, 1.0])  # traversable low bushes (the paper's blue boxes)
BLOCKED_TINT = np.array([1.0, 0.55, 0.0])  # what the platform cannot enter (orange)


def world_image(world, model) -> np.ndarray:
    """RGB (nx, ny, 3): classes with hillshade, low bushes tinted blue, the platform's blocked cells orange."""
    r = world.rasters
    rgb = hillshade(class_image(r["classes"]), r["height"], world.grid.resolution)
    low = (r["veg_kind"] == 2)[..., None]
    blocked = model.blocked[..., None]
    rgb = np.where(low & ~blocked, 0.5 * rgb + 0.5 * LOW_TINT, rgb)
    return np.where(blocked, 0.55 * rgb + 0.45 * BLOCKED_TINT, rgb)


def draw_navigation(world, model, trials, results: dict, path: str | Path, title: str = "", dpi: int = 110,
                    margin: float = 4.0) -> Path:
    """PNG with one panel per trial: route, local goals, start/goal and each method's path and collisions."""
    g = world.grid
    extent = (g.x_min, g.x_max, g.y_min, g.y_max)
    img = world_image(world, model).transpose(1, 0, 2)
    n = max(len(trials), 1)
    cols = min(5, n)
    rows = int(np.ceil(n / cols))
    width = max(4.2 * cols, 9.0)
    height = 4.7 * rows + 1.2  # square panels 4.2 in wide, their titles and ticks, an inch for the legend
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for k, trial in enumerate(trials):
        ax = axes.ravel()[k]
        ax.imshow(img, origin="lower", extent=extent, interpolation="nearest")
        pts = [trial.start[None, :2], trial.waypoints]
        if trial.route is not None:
            ax.plot(trial.route[:, 0], trial.route[:, 1], "--", color="white", lw=1.0, alpha=0.9)
        ax.plot(trial.waypoints[:, 0], trial.waypoints[:, 1], "o", ms=3, color="white", mec="black", mew=0.5)
        ax.plot(*trial.start[:2], "^", ms=8, color="white", mec="black")
        ax.plot(*trial.waypoints[-1], "*", ms=13, color="yellow", mec="black")
        outcome = []
        for name, res_list in results.items():
            res = res_list[k]
            colour = COLOURS.get(name, "magenta")
            tr = res.trajectory
            ax.plot(tr[:, 0], tr[:, 1], "-", color=colour, lw=1.6)
            if len(res.collision_xy):
                ax.plot(res.collision_xy[:, 0], res.collision_xy[:, 1], "x", color=colour, ms=8, mew=2.2)
            if not res.success:
                ax.plot(*tr[-1, :2], "o", ms=9, mfc="none", mec=colour, mew=2.0)
            pts.append(tr[:, :2])
            outcome.append(f"{LABELS.get(name, name)}: {'ok' if res.success else res.reason}, {res.collisions} c")
        allp = np.vstack(pts)
        lo, hi = allp.min(axis=0) - margin, allp.max(axis=0) + margin
        half = 0.5 * float(max(hi - lo))
        mid = 0.5 * (lo + hi)
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_title(f"trial {trial.index}", fontsize=10)
        ax.text(0.02, 0.02, "\n".join(outcome), transform=ax.transAxes, fontsize=7, va="bottom",
                bbox={"facecolor": "white", "alpha": 0.75, "lw": 0})
        ax.tick_params(labelsize=7)
    handles = [Line2D([], [], color=COLOURS.get(m, "magenta"), lw=2, label=LABELS.get(m, m)) for m in results]
    handles += [
        Line2D([], [], ls="none", marker="x", color="black", mew=2, label="collision"),
        Line2D([], [], ls="none", marker="o", mfc="none", mec="black", label="mission failed"),
        Line2D([], [], ls="--", color="grey", label="route (local goals: dots)"),
        Patch(color=LOW_TINT, label="low bushes (traversable)"),
        Patch(color=BLOCKED_TINT, label="not traversable (truth)"),
    ]
    top = 1.0 - 1.0 / height  # an inch for the title and the legend
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, top + 0.5 * (1 - top)),
               ncol=int(np.ceil(len(handles) / 2)), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, y=0.995, fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, top - 0.01))
    return save_png(fig, path, dpi=dpi)
