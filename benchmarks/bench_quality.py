"""GSAT quality on the simulator (issue target): trail world, train on two routes, evaluate on a third; JSON out.

Simulates `--frames` scans per route for each platform (world seed 7, route seeds 100-102), trains GSAT
with the platform's shipped settings (`gsat.config.platform_config`: the defaults, those of
configs/legged.yaml for the legged platform) for `--epochs` (best.pt by validation F1 on the third route,
`train.select`, as the paper selects its model on the evaluation set), then scores best.pt against the semantic
labels and the platform's ground truth (and last.pt against the platform truth, as the demo's maps use it, and
average.pt alike when `--set train.average_epochs=N` writes one; `--ensemble K`: K seeds' ensemble instead), and
DEM-Trav (platform preset) against both on the same cells; finally last.pt's and DEM-Trav's maps fused along the
third route in the 8.1 m mapping window, against the platform truth (`*_fused_map_*`). `all_traversable_*_f1`:
the F1 of calling every scored cell traversable, on the same cells (the base rate). Not a timed test: it takes
minutes (about 2 min per platform at 600 frames and 10 epochs on 2 CPU cores, simulation excluded).

    python benchmarks/bench_quality.py --out /tmp/quality --json quality.json
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

KEYS = ("precision", "recall", "f1", "auroc", "cells")
# The mapping experiment's window (paper Sec. VI-A: 8 m x 8 m at 0.15 m), 54 cells so that it is aligned with
# the 80-cell model grid (53 cells would sit half a cell off): the `platform_map` figures.
MAP_WINDOW = 8.1  # [m]


def all_traversable_f1(r: dict) -> float:
    """F1 of calling every scored cell traversable, on the cells of the result `r` (the base-rate predictor)."""
    from gsat.metrics import precision_recall_f1

    return precision_recall_f1(r["tp"] + r["fn"], r["fp"] + r["tn"], 0)[2]  # tp = traversable, fp = the rest


def run_platform(out: Path, platform: str, frames: int, epochs: int, seed: int, overrides: list[str],
                 base, config_name: str = "defaults", ensemble: int = 1) -> dict:
    """Simulate, train, evaluate one platform: GSAT and DEM-Trav against the semantic labels and the platform
    truth on the 12 m window (Sec. V-A), and against the platform truth on the 8 m mapping window (Sec. VI-A).

    base: the Config to train with before `overrides`; config_name: where it came from (for the JSON).
    ensemble: K > 1 trains seeds seed .. seed + K - 1 and scores their ensemble (`gsat.predict.EnsemblePredictor`;
    best.pt with best.pt, last.pt with last.pt) wherever one model is scored otherwise."""
    from gsat.compare import DatasetSpec, compare_dataset, evaluate_method
    from gsat.config import apply_overrides
    from gsat.evaluate import evaluate
    from gsat.sim import simulate
    from gsat.train import train

    data = out / "data" / platform
    t0 = time.perf_counter()
    for i, seq in enumerate(("00", "01", "02")):
        if not (data / seq / "poses.txt").is_file():
            simulate(preset="trail", platform=platform, seed=7, frames=frames, sequence=seq, out=data,
                     route_seed=100 + i, progress=False)
    t1 = time.perf_counter()
    run = out / "runs" / platform
    cfg = apply_overrides(copy.deepcopy(base), overrides)
    if ensemble < 1:
        raise ValueError(f"ensemble must be >= 1, got {ensemble}")
    runs = [run if k == 0 else out / "runs" / f"{platform}_seed{seed + k}" for k in range(ensemble)]
    # the ensemble's other members train from the first run's prepared samples (the same files)
    summaries = [train(data if k == 0 else run / "cache", ["00", "01"], ["02"], r, cfg=cfg, seed=seed + k,
                       epochs=epochs, progress=False) for k, r in enumerate(runs)]
    t2 = time.perf_counter()
    res = {"platform": platform, "config": config_name, "frames_per_route": frames,
           "epochs": epochs, "seed": seed, "ensemble": ensemble,
           "best_epoch": summaries[0]["best"]["epoch"], "best_epochs": [s["best"]["epoch"] for s in summaries],
           "simulate_s": t1 - t0, "train_s": t2 - t1}
    best = ",".join(str(r / "best.pt") for r in runs)  # one checkpoint, or the ensemble's
    last = ",".join(str(r / "last.pt") for r in runs)
    for gt in ("semantic", "platform"):
        r = evaluate(best, data, ["02"], gt=gt, cache=run / "cache", progress=False, overrides=overrides)
        res.update({f"gsat_{gt}_{k}": r[k] for k in KEYS})
        res[f"all_traversable_{gt}_f1"] = all_traversable_f1(r)  # the same cells, everything called traversable
    for gt in ("semantic", "platform"):
        r = evaluate_method("dem-trav", data, ["02"], cfg, gt=gt, cache=run / "cache", preset=platform,
                            progress=False)
        res.update({f"dem-trav_{gt}_{k}": r[k] for k in KEYS if k in r})
    window = [f"evaluation.length_x={MAP_WINDOW}", f"evaluation.length_y={MAP_WINDOW}"]
    r = evaluate(best, data, ["02"], gt="platform", cache=run / "cache", progress=False,
                 overrides=[*overrides, *window])
    res.update({f"gsat_platform_map_{k}": r[k] for k in KEYS})
    res["all_traversable_platform_map_f1"] = all_traversable_f1(r)
    # last.pt's tau head against the platform truth, as the demo and `gsat map` use it (it keeps learning
    # after the epoch that semantic F1 picks, which calls the legged platform's low bushes anomalous)
    for key, extra in (("platform", []), ("platform_map", window)):
        r = evaluate(last, data, ["02"], gt="platform", cache=run / "cache", progress=False,
                     overrides=[*overrides, *extra])
        res.update({f"gsat_last_{key}_{k}": r[k] for k in KEYS})
    # DEM-Trav per scan in the mapping window, and the maps fused along route 02 there (log-odds, as `gsat
    # map`; each observed cell once): one pass of `gsat compare` over the same scans
    map_cfg = apply_overrides(copy.deepcopy(cfg), window)
    scores = compare_dataset(DatasetSpec(platform, run / "cache", ["02"], gsat=last), map_cfg,
                             progress=False)
    r = scores.methods["dem-trav"].platform.result()
    res.update({f"dem-trav_platform_map_{k}": r[k] for k in KEYS})
    fused = {method: scores.methods[method].fused.result() for method in ("gsat", "dem-trav")}
    for method, name in (("gsat", "gsat_last"), ("dem-trav", "dem-trav")):
        res.update({f"{name}_fused_map_{k}": fused[method][k] for k in ("precision", "recall", "f1", "cells")})
    res["all_traversable_fused_map_f1"] = all_traversable_f1(fused["gsat"])  # the cells both maps observed
    average = ",".join(str(r / "average.pt") for r in runs)
    if all((r / "average.pt").is_file() for r in runs):  # train.average_epochs: scored as last.pt is
        for key, extra in (("platform", []), ("platform_map", window)):
            r = evaluate(average, data, ["02"], gt="platform", cache=run / "cache", progress=False,
                         overrides=[*overrides, *extra])
            res.update({f"gsat_average_{key}_{k}": r[k] for k in KEYS})
        scores = compare_dataset(DatasetSpec(platform, run / "cache", ["02"], gsat=average), map_cfg,
                                 progress=False)
        r = scores.methods["gsat"].fused.result()
        res.update({f"gsat_average_fused_map_{k}": r[k] for k in ("precision", "recall", "f1", "cells")})
    return res


def main(argv: list[str] | None = None) -> int:
    """Command line: --out DIR [--platforms wheeled,legged] [--frames 600] [--epochs 10] [--json OUT]."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/gsat-quality"))
    ap.add_argument("--platforms", default="wheeled,legged")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", action="append", default=[], metavar="PLATFORM=FILE",
                    help="a platform's config file, repeatable (PLATFORM= alone: the defaults); without it each "
                         "platform trains with its shipped settings (configs/legged.yaml's for the legged one)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--ensemble", type=int, default=1,
                    help="train K seeds (--seed, --seed + 1, ...) and score their ensemble (default 1: one model)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    from gsat.config import PLATFORM_OVERRIDES, Config, load_config, platform_config

    platforms = a.platforms.split(",")
    bases = {p: (platform_config(p), "shipped" if p in PLATFORM_OVERRIDES else "defaults") for p in platforms}
    for item in a.config:
        name, sep, file = item.partition("=")
        if not sep:
            ap.error(f"--config {item!r}: expected PLATFORM=FILE")
        bases[name] = (load_config(file), file) if file else (Config(), "defaults")
    results = {p: run_platform(a.out, p, a.frames, a.epochs, a.seed, a.set, *bases[p], ensemble=a.ensemble)
               for p in platforms}
    text = json.dumps(results, indent=2, default=float)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
