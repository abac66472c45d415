"""End-to-end: the demo pipeline on a reduced configuration writes a complete report."""

import json

from gsat.config import Config, apply_overrides
from gsat.demo import DemoParams, run_demo


def test_demo_end_to_end_reduced(rellis_scan, tmp_path):
    cfg = apply_overrides(Config(), ["train.batch_size=4", "train.workers=0"])
    out = tmp_path / "demo"
    result = run_demo(out, config=cfg, params=DemoParams(frames=30, epochs=1, lesta=False))
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "Metrics" in html
    metrics = json.loads((out / "metrics.json").read_text())
    for platform in ("wheeled", "legged"):
        for method in ("gsat", "dem-trav"):
            for gt in ("semantic", "platform"):
                assert 0.0 <= metrics[f"{platform}_{method}_{gt}_f1"] <= 1.0
        assert (out / f"maps_{platform}.png").is_file() and (out / f"world_{platform}.png").is_file()
    assert set(result["files"]) >= {"report_html", "report_md", "scan_bev", "metrics"}


def test_demo_runs_without_the_fixtures(tmp_path, monkeypatch, caplog):
    import logging

    import pytest

    from gsat.data.frame import DataError

    monkeypatch.setattr("gsat.demo.fixture", lambda name: None)  # a fresh machine without ../shared
    cfg = apply_overrides(Config(), ["train.batch_size=4", "train.workers=0"])
    out = tmp_path / "demo"
    with caplog.at_level(logging.WARNING):
        result = run_demo(out, config=cfg, params=DemoParams(frames=30, epochs=1, lesta=False))
    assert "--resume" not in caplog.text  # a fresh demo trains afresh without a resume warning
    md = (out / "report.md").read_text()
    assert "Not included" in md and "Metrics" in md and "scan_bev" not in result["files"]
    with pytest.raises(DataError, match="fixture"):
        run_demo(tmp_path / "inspect", config=cfg, full=False)


def test_demo_trains_each_platform_with_its_shipped_settings_unless_given_a_config(tmp_path, monkeypatch):
    import gsat.demo as demo
    from gsat.config import platform_config

    seen = {}

    def fake_stage(out, platform, cfg, p):  # records the config each platform would train with
        seen[platform] = cfg
        return {"platform": platform, "results": {}}

    monkeypatch.setattr(demo, "platform_stage", fake_stage)
    monkeypatch.setattr(demo, "inspect_stage", lambda *a, **k: {})
    monkeypatch.setattr(demo, "write_report", lambda *a, **k: {})
    run_demo(tmp_path / "a")
    assert seen["wheeled"] == Config() and seen["legged"] == platform_config("legged")
    assert seen["legged"].model.cell_skip == "none" and seen["legged"].supervision.past_window == 50
    given = apply_overrides(Config(), ["train.epochs=2"])
    run_demo(tmp_path / "b", config=given)
    assert seen["wheeled"] == given and seen["legged"] == given  # a given config applies to both as it is
