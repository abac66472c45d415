"""The latent space of evaluation cells: a 2-D PCA projection around the hypersphere centre, and d / r."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from gsat.predict import collect_latents
from gsat.viz.figure import save_png

MAX_CELLS = 6000  # per class in the scatter


def save_latent_png(path: Path, checkpoint: Path, cache: Path, seqs: list[str], title: str = "") -> Path:
    """PNG: PCA projection of latents centred on o (circle of radius r) and histograms of d / r by label."""
    z, labels, center, radius = collect_latents(checkpoint, cache, seqs)
    rel = z - center
    _, _, vt = np.linalg.svd(rel[:: max(1, len(rel) // 20000)], full_matrices=False)
    proj = rel @ vt[:2].T  # (N, 2): principal plane through the centre
    dist = np.linalg.norm(rel, axis=1) / max(radius, 1e-12)
    rng = np.random.default_rng(0)
    fig = Figure(figsize=(11, 4.6), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    for value, name, colour in ((1, "normal (semantic)", "#2e7d32"), (2, "anomalous (semantic)", "#c62828")):
        idx = np.flatnonzero(labels == value)
        idx = rng.choice(idx, min(len(idx), MAX_CELLS), replace=False) if len(idx) else idx
        ax1.scatter(proj[idx, 0], proj[idx, 1], s=3, alpha=0.35, color=colour, label=name)
        ax2.hist(np.clip(dist[labels == value], 0, 5), bins=60, alpha=0.55, color=colour, label=name, density=True)
    ax1.add_patch(Circle((0, 0), radius, fill=False, lw=2, color="k", label="hypersphere (radius r)"))
    ax1.plot(0, 0, "k+", ms=12)
    ax1.set_aspect("equal")
    ax1.set_xlabel("PC 1 of z - o")
    ax1.set_ylabel("PC 2 of z - o")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.set_title("latent space (projection; the circle is the sphere's radius)")
    ax2.axvline(1.0, color="k", lw=2, label="d = r")
    ax2.set_xlabel("d / r (clipped at 5)")
    ax2.set_ylabel("density")
    ax2.legend(fontsize=8)
    ax2.set_title("distance to the centre by label")
    if title:
        fig.suptitle(title)
    return save_png(fig, path, dpi=100)
