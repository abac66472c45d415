"""`gsat demo`: the end-to-end demonstration on built-in data (grows with the pipeline)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from gsat.bev import Grid
from gsat.config import Config
from gsat.data.frame import DataError, finite_returns
from gsat.data.kitti import atomic_write_text, read_labels, read_scan
from gsat.data.ontology import load_ontology
from gsat.fixtures import fixture
from gsat.inspection import inspect_points

log = logging.getLogger(__name__)

DEFAULT_SCAN = "rellis3d/000104.bin"


def inspect_stage(out: Path, scan: Path | None, cfg: Config) -> dict:
    """Inspect a real scan (the RELLIS-3D fixture by default): BEV label picture and statistics."""
    from gsat.viz.bev import save_bev_labels

    scan = scan or fixture(DEFAULT_SCAN)
    if scan is None:
        raise DataError(f"no scan given and the fixture {DEFAULT_SCAN} is not available; pass --scan FILE.bin")
    raw = read_scan(scan)
    keep = finite_returns(raw)
    label_path = scan.with_suffix(".label")
    semantic = None
    if label_path.is_file():
        semantic = (read_labels(label_path, len(raw))[keep] & 0xFFFF).astype(np.uint16)
    grid = Grid.centered(cfg.grid.length_x, cfg.grid.length_y, cfg.grid.resolution)
    report, label, count = inspect_points(np.asarray(raw[keep]), semantic, grid, load_ontology(cfg.data.ontology),
                                          (cfg.grid.z_min, cfg.grid.z_max))
    report = {"scan": str(scan), "returns": int(keep.sum()), **report}
    png = save_bev_labels(label, grid, out / "scan_bev.png", title=f"{scan.name}: BEV labels", count=count)
    atomic_write_text(out / "scan_stats.json", json.dumps(report, indent=2) + "\n")
    return {"scan_bev": str(png), "scan_stats": str(out / "scan_stats.json")}


def run_demo(out: Path, scan: Path | None = None, config: Config | None = None) -> dict:
    """Run every available demo stage into `out`; returns the files written."""
    cfg = config or Config()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = inspect_stage(out, scan, cfg)
    return {"out": str(out), "files": files}
