"""Map figures: traversability (and other layers) in metric axes with colour bar, scale bar, unknown grey,
trajectory overlay; several layers side by side; several methods' maps side by side (demo, `gsat compare`).

Arrays are [ix, iy] (DESIGN.md); they are drawn transposed with origin="lower", so x points right and y up
in the map's own frame (the levelled sensor frame for a local map, the world frame for a fused map).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.colors import BoundaryNorm, ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

from gsat.mapping import LocalMap
from gsat.viz.figure import save_png

UNKNOWN_GREY = (0.62, 0.62, 0.62)
LAYER_LABELS = {
    "traversability": "traversability (1 = traversable)",
    "anomaly": "anomaly score d / r (> 1: outside the hypersphere)",
    "normal": "classification",
    "elevation": "elevation [m]",
    "observed": "observed",
}


def _style(layer: str, values: np.ndarray) -> tuple:
    """(colormap, norm, ticks, tick labels) of a layer; unknown (NaN) cells are drawn grey."""
    if layer == "traversability":
        cmap, norm, ticks, labels = colormaps["RdYlGn"], Normalize(0.0, 1.0), None, None
    elif layer == "anomaly":
        finite = values[np.isfinite(values)]
        top = max(2.0, float(np.percentile(finite, 99))) if finite.size else 2.0
        cmap, norm, ticks, labels = colormaps["magma_r"], Normalize(0.0, top), None, None
    elif layer in ("normal", "observed"):
        colours = ["#c0392b", "#27ae60"] if layer == "normal" else ["#ffffff", "#2c3e50"]
        cmap = ListedColormap(colours)
        norm = BoundaryNorm([-0.5, 0.5, 1.5], 2)
        ticks = [0, 1]
        labels = ["anomalous", "normal"] if layer == "normal" else ["no points", "points"]
    else:  # elevation and anything else: robust range
        finite = values[np.isfinite(values)]
        lo, hi = (np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0))
        hi = hi if hi > lo else lo + 1e-3
        cmap, norm, ticks, labels = colormaps["terrain"], Normalize(float(lo), float(hi)), None, None
    return cmap.with_extremes(bad=UNKNOWN_GREY), norm, ticks, labels


def _scale_bar_length(span: float) -> float:
    """A round scale bar length [m] of about a fifth of the span [m]."""
    target = max(span / 5.0, 1e-3)
    base = 10 ** np.floor(np.log10(target))
    for step in (5, 2, 1):
        if step * base <= target:
            return float(step * base)
    return float(base)


def draw_map(ax, local_map: LocalMap, layer: str = "traversability", trajectory: np.ndarray | None = None,
             title: str = "", norm=None, sensor: bool = False, legend: bool = True):
    """Draw one layer on `ax` in metres (x right, y up) with a scale bar; returns the image for a colour bar.

    trajectory: (K, >=2) positions [m] in the map's frame (line, start circle, end triangle).
    sensor: mark the origin (the sensor of a robot-centric local map).
    """
    g = local_map.grid
    values = np.asarray(getattr(local_map, layer), dtype=np.float32)
    if layer == "observed":
        values = values.astype(np.float32)
    cmap, auto_norm, _, _ = _style(layer, values)
    extent = (g.x_min, g.x_max, g.y_min, g.y_max)
    image = ax.imshow(np.ma.masked_invalid(values.T), origin="lower", extent=extent, cmap=cmap,
                      norm=norm or auto_norm, interpolation="nearest")
    handles = [Patch(facecolor=UNKNOWN_GREY, edgecolor="0.3", label="unknown")] if layer != "observed" else []
    if trajectory is not None and len(trajectory):
        xy = np.asarray(trajectory, dtype=np.float64)[:, :2]
        ax.plot(xy[:, 0], xy[:, 1], "-", color="#1f4e9c", lw=1.6)
        ax.plot(*xy[0], "o", color="#1f4e9c", ms=6)
        ax.plot(*xy[-1], "^", color="#1f4e9c", ms=8)
        handles.append(Line2D([], [], color="#1f4e9c", lw=1.6, marker="^", label="trajectory (start o, end ^)"))
    if sensor:
        ax.plot(0.0, 0.0, marker="^", color="k", ms=8, ls="none")
        handles.append(Line2D([], [], color="k", marker="^", ls="none", label="sensor (x forward)"))
    bar = _scale_bar_length(g.x_max - g.x_min)
    ax.add_artist(AnchoredSizeBar(ax.transData, bar, f"{bar:g} m", "lower left", pad=0.4, sep=4, frameon=True,
                                  size_vertical=(g.y_max - g.y_min) / 150))
    if legend and handles:
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    ax.set_xlim(g.x_min, g.x_max)
    ax.set_ylim(g.y_min, g.y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{layer} ({g.nx} x {g.ny} cells at {g.resolution:g} m)", fontsize=9)
    return image


def _colorbar(fig, image, ax, layer: str) -> None:
    _, _, ticks, labels = _style(layer, np.zeros(1, np.float32))
    bar = fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02, ticks=ticks, shrink=0.9)
    bar.set_label(LAYER_LABELS.get(layer, layer), fontsize=8)
    if labels:
        bar.ax.set_yticklabels(labels)


def save_map_png(path: str | Path, local_map: LocalMap, layers: Sequence[str] = ("traversability",),
                 trajectory: np.ndarray | None = None, title: str = "", sensor: bool = False,
                 dpi: int = 110) -> Path:
    """PNG of one map: the given layers side by side, each with its colour bar, scale bar and legend."""
    n = len(layers)
    g = local_map.grid
    aspect = (g.y_max - g.y_min) / max(g.x_max - g.x_min, 1e-9)
    fig = Figure(figsize=(5.2 * n, 4.4 * min(max(aspect, 0.5), 2.0) + 0.6), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, layer in zip(axes, layers, strict=True):
        image = draw_map(ax, local_map, layer, trajectory, sensor=sensor)
        _colorbar(fig, image, ax, layer)
    if title:
        fig.suptitle(title, fontsize=11)
    return save_png(fig, path, dpi)


def _panel_title(name: str, local_map: LocalMap, layer: str) -> str:
    """Panel title: the name, and for traversability the share of known cells that are traversable."""
    vals = np.asarray(getattr(local_map, layer), np.float32)
    known = np.isfinite(vals)
    if layer != "traversability" or not known.any():
        return name
    return f"{name}: {100 * np.mean(vals[known] >= 0.5):.0f} % of {int(known.sum())} known cells traversable"


def save_methods_png(path: str | Path, maps: Mapping[str, LocalMap], layer: str = "traversability",
                     trajectory: np.ndarray | None = None, title: str = "", sensor: bool = False,
                     dpi: int = 110) -> Path:
    """PNG of several methods' maps side by side (one shared colour scale and bar) for comparisons."""
    if not maps:
        raise ValueError("save_methods_png needs at least one map")
    names = list(maps)
    values = np.concatenate([np.asarray(getattr(m, layer), np.float32).ravel() for m in maps.values()])
    _, norm, _, _ = _style(layer, values)
    g = next(iter(maps.values())).grid
    aspect = (g.y_max - g.y_min) / max(g.x_max - g.x_min, 1e-9)
    fig = Figure(figsize=(4.6 * len(names) + 0.8, 4.0 * min(max(aspect, 0.5), 2.0) + 0.9), layout="constrained")
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    image = None
    for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
        m = maps[name]
        image = draw_map(ax, m, layer, trajectory, title=_panel_title(name, m, layer), norm=norm, sensor=sensor,
                         legend=i == 0)
        if i:
            ax.set_ylabel("")
    _colorbar(fig, image, list(axes), layer)
    if title:
        fig.suptitle(title, fontsize=11)
    return save_png(fig, path, dpi)


CLASS_COLOURS = ("#ffffff", "#d7b377", "#a5d66f", "#3fa796", "#1e5631", "#4a4a8a", "#7b3f00", "#e377c2")


def draw_classes(ax, codes: np.ndarray, grid, names: Sequence[str], trajectory: np.ndarray | None = None,
                 title: str = "") -> None:
    """Draw a class raster (nx, ny) (0 = other, 1 + index in names, NaN unknown) with a legend of the classes."""
    n = len(names) + 1
    colours = [CLASS_COLOURS[i % len(CLASS_COLOURS)] for i in range(n)]
    cmap = ListedColormap(colours).with_extremes(bad=UNKNOWN_GREY)
    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    ax.imshow(np.ma.masked_invalid(np.asarray(codes, np.float32).T), origin="lower", extent=extent, cmap=cmap,
              norm=BoundaryNorm(np.arange(n + 1) - 0.5, n), interpolation="nearest")
    if trajectory is not None and len(trajectory):
        xy = np.asarray(trajectory, dtype=np.float64)[:, :2]
        ax.plot(xy[:, 0], xy[:, 1], "-", color="#1f4e9c", lw=1.6)
    present = set(np.unique(codes[np.isfinite(codes)]).astype(int))
    labels = ["other", *names]
    handles = [Patch(facecolor=colours[i], edgecolor="0.3", label=labels[i]) for i in range(n) if i in present]
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    ax.set_xlim(grid.x_min, grid.x_max)
    ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_title(title, fontsize=9)


def save_methods_grid_png(path: str | Path, rows: Mapping[str, Mapping[str, LocalMap]], layer: str = "traversability",
                          trajectories: Mapping[str, np.ndarray] | None = None, title: str = "",
                          classes: Mapping[str, np.ndarray] | None = None, class_names: Sequence[str] = (),
                          dpi: int = 100) -> Path:
    """PNG of several datasets' method maps: one row per dataset (e.g. platform), the methods side by side.

    rows: {row name: {panel name: map}}; every panel of a row shares its grid extent, all panels one colour
    scale; trajectories: {row name: (K, >=2) positions [m] in that row's map frame}; classes: {row name:
    class raster (nx, ny) on that row's grid, see `draw_classes`}, drawn as a last panel.
    """
    rows = {r: panels for r, panels in rows.items() if panels}
    if not rows:
        raise ValueError("save_methods_grid_png needs at least one map")
    classes = classes or {}
    values = np.concatenate([np.asarray(getattr(m, layer), np.float32).ravel() for p in rows.values()
                             for m in p.values()])
    _, norm, _, _ = _style(layer, values)
    ncols = max(len(p) + (r in classes) for r, p in rows.items())
    aspects = [(g.y_max - g.y_min) / max(g.x_max - g.x_min, 1e-9)
               for g in (next(iter(p.values())).grid for p in rows.values())]
    height = sum(4.0 * min(max(a, 0.5), 2.0) + 0.5 for a in aspects) + 0.6
    fig = Figure(figsize=(4.6 * ncols + 0.8, height), layout="constrained")
    axes = fig.subplots(len(rows), ncols, squeeze=False)
    image = None
    for r, (row, panels) in enumerate(rows.items()):
        traj = (trajectories or {}).get(row)
        for c, ax in enumerate(axes[r]):
            if c == len(panels) and row in classes:
                draw_classes(ax, classes[row], next(iter(panels.values())).grid, class_names, traj,
                             title=f"{row}: terrain classes (world truth)")
                continue
            if c >= len(panels):
                ax.set_axis_off()
                continue
            name = list(panels)[c]
            m = panels[name]
            image = draw_map(ax, m, layer, traj, title=_panel_title(f"{row}: {name}", m, layer), norm=norm,
                             legend=r == 0 and c == 0)
            if c:
                ax.set_ylabel("")
    methods_axes = [ax for r, p in enumerate(rows.values()) for ax in axes[r][: len(p)]]
    _colorbar(fig, image, methods_axes, layer)
    if title:
        fig.suptitle(title, fontsize=11)
    return save_png(fig, path, dpi)
