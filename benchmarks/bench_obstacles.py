"""Obstacle probe: does a method map a wall standing on the ground? Walls ray-cast into held-out scans; JSON out.

For every `--every`-th cached scan of `--seqs`, a vertical wall (`gsat.sim.probe`) 1.5 m wide is cast into
the scan at each `--distances` [m] from the sensor, at a random heading, from the ground to each
`--heights` [m]. Each method runs on the scan with and without the wall; reported per distance and
height: the share of the wall's cells it calls traversable (traversability >= 0.5; for GSAT also the
share inside the hypersphere, d <= r) against the same cells without the wall. A method that sees the
wall drops from the second figure to near 0. It is a fast proxy for the navigation benchmark's
collisions (a Husky cannot climb 0.15 m), not a timed test: about 1 s per scan and method.

    python benchmarks/bench_obstacles.py --checkpoint RUN/last.pt --data RUN/cache --seqs 02 --json obstacles.json

Without --checkpoint it probes bench_quality's wheeled run in `--quality-out` (training it first when absent:
the trail world, routes 00/01, 10 epochs; about 4 min) on its held-out route 02, with DEM-Trav's wheeled preset.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    """Command line: --checkpoint RUN/last.pt --data CACHE --seqs S [--every 10] [--dem-trav-preset husky]."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, help="GSAT checkpoint (its tau head and sphere)")
    ap.add_argument("--data", type=Path, help="sample cache (e.g. RUN/cache) or folder dataset")
    ap.add_argument("--seqs", default="02")
    ap.add_argument("--quality-out", type=Path, default=Path("/tmp/gsat-quality"),
                    help="bench_quality's --out, used (and filled) without --checkpoint")
    ap.add_argument("--every", type=int, default=10, help="probe every N-th scan")
    ap.add_argument("--distances", default="2,3,4.5")
    ap.add_argument("--heights", default="0.5,1.0")
    ap.add_argument("--dem-trav-preset", default=None, help="also probe DEM-Trav with this preset (e.g. husky)")
    ap.add_argument("--lesta", type=Path, default=None, help="also probe this LeSTA checkpoint")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.checkpoint is None:
        a.checkpoint, a.data = default_run(a.quality_out)
        a.dem_trav_preset = a.dem_trav_preset or "wheeled"
    elif a.data is None:
        ap.error("--data is needed with --checkpoint")

    from gsat.bev import Grid
    from gsat.compare import gsat_window_predictor, make_baseline_predictor
    from gsat.config import Config
    from gsat.data.dataset import ensure_cache
    from gsat.data.samples import list_cached, load_sample
    from gsat.sim.probe import wall_probe
    from gsat.train import load_checkpoint

    cfg = Config()
    ev = cfg.evaluation
    window = Grid.centered(ev.length_x, ev.length_y, ev.resolution)  # the evaluation window (12 m at 0.15 m)
    seqs = a.seqs.split(",")
    ckpt_cfg = load_checkpoint(a.checkpoint)["config"]
    cache = ensure_cache(a.data, seqs, a.data / ".gsat-cache", cfg, progress=False)
    files = list_cached(cache, seqs)[:: a.every]
    predictors = {"gsat": gsat_window_predictor(a.checkpoint, window)}
    if a.dem_trav_preset:
        predictors["dem-trav"] = make_baseline_predictor("dem-trav", window, cfg, preset=a.dem_trav_preset)
    if a.lesta:
        predictors["lesta"] = make_baseline_predictor("lesta", window, cfg, checkpoint=a.lesta)
    scans = (load_sample(f).points for f in files)
    res = {"checkpoint": str(a.checkpoint), "config": {k: ckpt_cfg.get(k) for k in ("model", "loss")},
           "scans": len(files), "window_m": window.x_max - window.x_min,
           "methods": wall_probe(predictors, scans, [float(d) for d in a.distances.split(",")],
                                 [float(h) for h in a.heights.split(",")], seed=a.seed)}
    text = json.dumps(res, indent=2, default=float)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0


def default_run(out: Path) -> tuple[Path, Path]:
    """bench_quality's wheeled run (last.pt, its cache) in `out`, trained first when absent."""
    run = out / "runs" / "wheeled"
    if not (run / "last.pt").is_file():
        import sys

        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_quality import run_platform

        run_platform(out, "wheeled", 600, 10, 0, [])
    return run / "last.pt", run / "cache"


if __name__ == "__main__":
    raise SystemExit(main())
