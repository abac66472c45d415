"""The paper's ablations (Tables I and II): train every configuration for several seeds, evaluate, tabulate.

    loss    (Table I):  loss.mode = none | all_unlabeled | anomalous_only | normal_anomalous (GSAT)
    augment (Table II): all | no flip | no pitch | no yaw | none

Each (configuration, seed) trains into OUT/<study>/<name>/seed<k> (skipped when its evaluation.json
exists, so an interrupted ablation continues) and is evaluated on the evaluation sequences with the
checkpoint selected on validation (best.pt) by the output the tables score: the hypersphere split's F1 for
semantic labels (`train.select=f1`), the tau head's for `--gt platform` (`tau_f1`). Outputs:
OUT/ablation_<study>.md (mean ± std over seeds of precision, recall, F1 in %), OUT/ablation_<study>.json and
OUT/ablation_<study>.png (bar chart).
"""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

import numpy as np

from gsat.config import Config, ConfigError
from gsat.data.dataset import ensure_cache
from gsat.data.kitti import atomic_write_text

log = logging.getLogger(__name__)

STUDIES = {
    "loss": [  # (name, table label, overrides of the loss section)
        ("none", "-/- (no anomaly loss, Deep-SVDD)", {"mode": "none"}),
        ("all_unlabeled", "-/all unlabeled", {"mode": "all_unlabeled"}),
        ("anomalous_only", "-/anomalous", {"mode": "anomalous_only"}),
        ("normal_anomalous", "normal/anomalous (GSAT)", {"mode": "normal_anomalous"}),
    ],
    "augment": [  # overrides of the augment section
        ("no_flip", "w/o flipping", {"flip": False}),
        ("no_pitch", "w/o pitch rotation", {"pitch": False}),
        ("no_yaw", "w/o yaw rotation", {"yaw": False}),
        ("none", "w/o augmentation", {"flip": False, "pitch": False, "yaw": False}),
        ("all", "all (GSAT)", {}),
    ],
}
METRICS = ("precision", "recall", "f1", "auroc")


def study_configs(study: str, cfg: Config) -> list[tuple[str, str, Config]]:
    """(name, label, config) of every configuration of a study, each a modified copy of `cfg`."""
    if study not in STUDIES:
        raise ConfigError(f"study {study!r}: expected one of {', '.join(STUDIES)}")
    section = "loss" if study == "loss" else "augment"
    out = []
    for name, label, values in STUDIES[study]:
        c = copy.deepcopy(cfg)
        for key, value in values.items():
            setattr(getattr(c, section), key, value)
        out.append((name, label, c))
    return out


def summarize(runs: list[dict]) -> dict:
    """Mean and (population) std over seeds of each metric of one configuration's runs."""
    out = {"seeds": [r["seed"] for r in runs]}
    for m in METRICS:
        v = np.array([r[m] for r in runs], dtype=np.float64)
        out[f"{m}_mean"] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        out[f"{m}_std"] = float(np.nanstd(v)) if np.isfinite(v).any() else float("nan")
    return out


def markdown_table(study: str, rows: list[dict]) -> str:
    """Markdown table of mean ± std (in %) of precision, recall, F1 per configuration; best F1 in bold."""
    title = {"loss": "Table I: unlabeled data in the anomaly loss", "augment": "Table II: augmentations"}[study]
    best = max(range(len(rows)), key=lambda i: np.nan_to_num(rows[i]["f1_mean"], nan=-1.0))
    lines = [f"### {title}", "", f"{len(rows[0]['seeds'])} seed(s) each; mean ± std over seeds, in %.", "",
             "| configuration | precision | recall | F1 | AUROC |", "|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        cells = [f"{100 * r[f'{m}_mean']:.2f} ± {100 * r[f'{m}_std']:.2f}" for m in METRICS]
        if i == best:
            cells[2] = f"**{cells[2]}**"
        lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def ablate(
    study: str,
    seeds: int,
    data: str | Path,
    train_seqs: list[str],
    val_seqs: list[str],
    eval_seqs: list[str],
    out: str | Path,
    cfg: Config | None = None,
    epochs: int | None = None,
    device: str | None = None,
    gt: str = "semantic",
    progress: bool = True,
) -> dict:
    """Train and evaluate every configuration of a study for `seeds` seeds; write the md/json/png summary."""
    from gsat.evaluate import evaluate, json_ready
    from gsat.train import train

    if seeds < 1:
        raise ConfigError(f"--seeds {seeds}: need at least one seed")
    out = Path(out)
    cfg = copy.deepcopy(cfg or Config())
    cfg.train.select = "f1" if gt == "semantic" else "tau_f1"  # best.pt by the output the table scores
    configs = study_configs(study, cfg)  # validates the study name before any work
    cache = ensure_cache(Path(data), list(train_seqs) + list(val_seqs) + list(eval_seqs), out / "cache", cfg,
                         progress)
    rows, runs_all = [], []
    for name, label, c in configs:
        runs = []
        for k in range(seeds):
            seed = cfg.train.seed + k
            run = out / study / name / f"seed{seed}"
            done = run / "evaluation.json"
            if done.is_file():
                res = {k: float("nan") if v is None else v for k, v in json.loads(done.read_text()).items()}
                log.info("%s/%s seed %d: done before (F1 %.4f)", study, name, seed, res["f1"])
            else:
                resume = (run / "last.pt").is_file()
                train(cache, train_seqs, val_seqs, run, copy.deepcopy(c), device=device, seed=seed, resume=resume,
                      epochs=epochs, progress=progress)
                res = evaluate(run / "best.pt", cache, eval_seqs, gt=gt, json=done, device=device or "auto",
                               progress=progress)
            row = {"config": name, "seed": seed, **{m: res[m] for m in METRICS}, "cells": res["cells"]}
            runs.append(row)
            runs_all.append(row)
        rows.append({"config": name, "label": label, **summarize(runs)})
    summary = {"study": study, "seeds": seeds, "epochs": epochs if epochs is not None else cfg.train.epochs,
               "train_seqs": list(train_seqs), "val_seqs": list(val_seqs), "eval_seqs": list(eval_seqs), "gt": gt,
               "configs": rows, "runs": runs_all}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"ablation_{study}.md", markdown_table(study, rows))
    atomic_write_text(out / f"ablation_{study}.json", json.dumps(json_ready(summary), indent=2, default=float) + "\n")
    from gsat.viz.training import plot_ablation

    plot_ablation(rows, out / f"ablation_{study}.png", title=f"gsat ablation: {study} ({seeds} seed(s))")
    summary["files"] = {k: str(out / f"ablation_{study}.{k}") for k in ("md", "json", "png")}
    return summary
