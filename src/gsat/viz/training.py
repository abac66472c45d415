"""Training figures (matplotlib Agg): curves from RUN/metrics.jsonl and ablation bar charts."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from gsat.viz.figure import save_png


def read_jsonl(path: Path) -> list[dict]:
    """Records of a JSON-lines file."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def plot_training_curves(metrics: Path | list[dict], path: Path, title: str = "") -> Path:
    """PNG of the loss terms, the radius, the unlabeled split and the validation metrics per epoch."""
    rows = read_jsonl(metrics) if isinstance(metrics, (str, Path)) else list(metrics)
    if not rows:
        raise ValueError(f"{metrics}: no epoch records to plot")
    epoch = np.array([r["epoch"] + 1 for r in rows])
    col = lambda k: np.array([np.nan if r.get(k) is None else r[k] for r in rows], dtype=float)  # noqa: E731
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    ax = axes[0, 0]
    for k in ("loss", "anom", "recon", "reg"):
        ax.plot(epoch, col(f"train_{k}"), label=f"train {k}")
    if "val_loss" in rows[-1]:
        ax.plot(epoch, col("val_loss"), "k--", label="val loss")
    ax.set_yscale("log")
    ax.set_title("losses")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    ax.plot(epoch, col("radius"), label="radius r")
    ax.plot(epoch, col("center_norm"), label="|o|")
    ax.set_title("hypersphere")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    ax.plot(epoch, col("train_frac_normal"), label="normal")
    ax.plot(epoch, col("train_frac_anomalous"), label="anomalous")
    ax.set_ylim(0, 1)
    ax.set_title("unlabeled cells (training)")
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    for k in ("precision", "recall", "f1", "auroc"):
        if f"val_{k}" in rows[-1]:
            ax.plot(epoch, col(f"val_{k}"), label=k)
    ax.set_ylim(0, 1)
    ax.set_title("validation")
    ax.legend(fontsize=8)
    for ax in axes.ravel():
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path, dpi=110)


def plot_ablation(rows: list[dict], path: Path, title: str = "") -> Path:
    """PNG bar chart of mean precision / recall / F1 (%) per configuration with std error bars."""
    names = [r.get("label", r["config"]) for r in rows]
    metrics = ("precision", "recall", "f1")
    x = np.arange(len(rows))
    width = 0.26
    fig, ax = plt.subplots(figsize=(max(6.0, 1.9 * len(rows)), 4.5))
    for j, m in enumerate(metrics):
        mean = np.array([100 * r[f"{m}_mean"] for r in rows])
        std = np.array([100 * r[f"{m}_std"] for r in rows])
        ax.bar(x + (j - 1) * width, mean, width, yerr=std, capsize=3, label=m)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=15, ha="right", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("%")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_png(fig, path, dpi=110)
