"""Ablations: the configurations of Tables I and II, the summary table, and one tiny end-to-end study."""

import json

import pytest
import yaml

from gsat.ablate import ablate, markdown_table, study_configs, summarize
from gsat.config import Config, ConfigError
from gsat.data.dataset import synthetic_drive
from gsat.viz.training import plot_training_curves


def test_study_configurations_follow_tables_one_and_two():
    cfg = Config()
    loss = study_configs("loss", cfg)
    assert [c.loss.mode for _, _, c in loss] == ["none", "all_unlabeled", "anomalous_only", "normal_anomalous"]
    aug = {name: c.augment for name, _, c in study_configs("augment", cfg)}
    assert set(aug) == {"all", "no_flip", "no_pitch", "no_yaw", "none"}
    assert not aug["no_flip"].flip and aug["no_flip"].yaw and aug["no_flip"].pitch
    assert not aug["no_yaw"].yaw and not aug["no_pitch"].pitch
    assert not (aug["none"].flip or aug["none"].yaw or aug["none"].pitch)
    assert aug["all"].flip and aug["all"].yaw and aug["all"].pitch
    assert cfg.loss.mode == "normal_anomalous" and cfg.augment.flip  # the input is not modified
    with pytest.raises(ConfigError, match="study"):
        study_configs("dropout", cfg)


def test_summary_is_mean_and_std_over_seeds():
    runs = [{"seed": 0, "precision": 0.9, "recall": 0.5, "f1": 0.6, "auroc": 0.8},
            {"seed": 1, "precision": 1.0, "recall": 0.7, "f1": 0.8, "auroc": 0.9}]
    s = summarize(runs)
    assert s["precision_mean"] == pytest.approx(0.95) and s["precision_std"] == pytest.approx(0.05)
    assert s["f1_mean"] == pytest.approx(0.7) and s["seeds"] == [0, 1]
    rows = [{"label": "a", **s}, {"label": "b", **summarize([{**r, "f1": 0.1} for r in runs])}]
    table = markdown_table("loss", rows)
    assert "| a | 95.00 ± 5.00 | 60.00 ± 10.00 | **70.00 ± 10.00** |" in table
    assert "| b |" in table and table.count("**") == 2


def test_tiny_loss_study_end_to_end(tmp_path):
    data = tmp_path / "data"
    for i, seq in enumerate(["00", "01", "02"]):
        synthetic_drive(data, seq, frames=6, points=1500, extent=5.0, seed=i, heading=0.3 * i)
    cfg = Config()
    cfg.grid.length_x = cfg.grid.length_y = cfg.evaluation.length_x = cfg.evaluation.length_y = 6.0
    cfg.train.batch_size, cfg.train.workers, cfg.train.threads = 3, 0, 1
    out = tmp_path / "abl"
    summary = ablate("loss", 1, data, ["00"], ["01"], ["02"], out, cfg, epochs=1, device="cpu", progress=False)
    assert [r["config"] for r in summary["configs"]] == ["none", "all_unlabeled", "anomalous_only",
                                                         "normal_anomalous"]
    md = (out / "ablation_loss.md").read_text()
    assert md.count("\n| ") == 5  # header + 4 configurations
    saved = json.loads((out / "ablation_loss.json").read_text())
    assert len(saved["runs"]) == 4 and all(r["cells"] > 0 for r in saved["runs"])
    assert (out / "ablation_loss.png").stat().st_size > 5_000
    assert (out / "loss" / "none" / "seed0" / "evaluation.json").is_file()
    # best.pt is picked by the split's F1, the metric the semantic tables report (not the default min_f1)
    stored = yaml.safe_load((out / "loss" / "none" / "seed0" / "config.yaml").read_text())
    assert stored["train"]["select"] == "f1" and cfg.train.select == "min_f1"  # the caller's config untouched
    # a second call reuses the finished runs
    again = ablate("loss", 1, data, ["00"], ["01"], ["02"], out, cfg, epochs=1, device="cpu", progress=False)
    assert again["configs"] == summary["configs"]
    png = plot_training_curves(out / "loss" / "none" / "seed0" / "metrics.jsonl", tmp_path / "c.png")
    assert png.stat().st_size > 10_000
