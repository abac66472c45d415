"""`gsat demo`: the end-to-end demonstration on built-in data, written up as `OUT/report.html`.

Stages: inspect the real RELLIS-3D scan; simulate a `trail` world with two training routes and one
evaluation route for each platform; train GSAT per platform; evaluate GSAT and DEM-Trav (and LeSTA)
against semantic labels and against the platform's ground truth on the same cells; map the evaluation
route with every method; write a self-contained HTML report (and Markdown) with the figures.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

from gsat.bev import Grid
from gsat.config import Config, apply_overrides, platform_config
from gsat.data.frame import DataError
from gsat.data.kitti import atomic_write_text, read_scan_returns
from gsat.data.ontology import load_ontology
from gsat.fixtures import fixture
from gsat.inspection import inspect_points

log = logging.getLogger(__name__)

DEFAULT_SCAN = "rellis3d/000104.bin"
PLATFORMS = ("wheeled", "legged")


@dataclass
class DemoParams:
    """Sizes of the demo (chosen so that the whole run fits in about 10 minutes on 2 CPU cores)."""

    world_seed: int = 7
    frames: int = 400  # per route, 10 Hz (long enough for the operators' excursions off the trail)
    epochs: int = 6
    map_length: float = 8.0  # [m] local maps, as the paper's mapping experiment
    lesta: bool = True
    lesta_batch: int = 1024  # LeSTA's paper batch is 128; larger batches keep the demo within its time


def inspect_stage(out: Path, scan: Path | None, cfg: Config) -> dict:
    """Inspect a real scan (the RELLIS-3D fixture by default): BEV label picture and statistics; {} without one."""
    from gsat.viz.bev import save_bev_labels

    scan = scan or fixture(DEFAULT_SCAN)
    if scan is None:  # a fresh machine without ../shared/fixtures: the rest of the demo needs no real data
        log.warning("no scan given and the fixture %s is not available: skipping the real-scan stage "
                    "(pass --scan FILE.bin to include one)", DEFAULT_SCAN)
        return {}
    label_path = scan.with_suffix(".label")
    points, semantic, _ = read_scan_returns(scan, label_path if label_path.is_file() else None)
    grid = Grid.centered(cfg.grid.length_x, cfg.grid.length_y, cfg.grid.resolution)
    report, label, count = inspect_points(points, semantic, grid, load_ontology(cfg.data.ontology),
                                          (cfg.grid.z_min, cfg.grid.z_max))
    report = {"scan": str(scan), "returns": len(points), **report}
    png = save_bev_labels(label, grid, out / "scan_bev.png", title=f"{scan.name}: BEV labels", count=count)
    atomic_write_text(out / "scan_stats.json", json.dumps(report, indent=2) + "\n")
    return {"scan_bev": png, "scan_stats": out / "scan_stats.json", "report": report}


def simulate_stage(out: Path, platform: str, p: DemoParams) -> dict:
    """Three routes through the same trail world: two for training, one for evaluation."""
    from gsat.sim import simulate

    data = out / "data" / platform
    seqs = {"train": ["00", "01"], "eval": ["02"]}
    for i, seq in enumerate(seqs["train"] + seqs["eval"]):
        if (data / seq / "poses.txt").is_file():
            continue
        png = out / f"world_{platform}.png" if seq == "02" else None
        simulate(preset="trail", platform=platform, seed=p.world_seed, frames=p.frames, sequence=seq, out=data,
                 route_seed=100 + i, png=png, progress=False)
    return {"data": data, **seqs, "world_png": out / f"world_{platform}.png"}


def _map_route(out: Path, platform: str, data: Path, seq: str, predictors: dict, grid: Grid) -> dict:
    """Fused world maps of the evaluation route for every method, and their side-by-side figure."""
    from gsat.data.kitti import open_sequence
    from gsat.mapping import map_frames, world_grid_for
    from gsat.viz.maps import save_methods_png

    sequence = open_sequence(data, seq)
    world = world_grid_for(sequence.poses, grid)
    maps = {}
    for name, pred in predictors.items():
        pred.grid = grid
        frames = (sequence[i] for i in range(0, len(sequence), 3))
        maps[name] = map_frames(frames, pred, world).local_map()
    traj = sequence.poses[:, :2, 3]
    png = save_methods_png(out / f"maps_{platform}.png", maps, trajectory=traj,
                           title=f"{platform}: fused traversability along the evaluation route")
    return {"maps_png": png}


def platform_stage(out: Path, platform: str, cfg: Config, p: DemoParams) -> dict:
    """Simulate, train GSAT, evaluate every method, map the evaluation route, for one platform."""
    from gsat.baselines.lesta import lesta_preset, samples_from_cache, save_lesta, train_lesta
    from gsat.compare import evaluate_predictor
    from gsat.data.dataset import ensure_cache
    from gsat.evaluate import evaluate
    from gsat.predict import DemTravPredictor, GSATPredictor, LestaPredictor
    from gsat.train import LAST, train

    t0 = time.perf_counter()
    sim = simulate_stage(out, platform, p)
    data, train_seqs, eval_seqs = sim["data"], sim["train"], sim["eval"]
    run = out / "runs" / platform
    resume = (run / LAST).is_file()  # a demo killed in training goes on from its last epoch; a fresh one starts
    summary = train(data, train_seqs, eval_seqs, run, cfg, device="auto", seed=0, resume=resume, epochs=p.epochs,
                    progress=False)
    cache = ensure_cache(data, train_seqs + eval_seqs, run / "cache", cfg, progress=False)
    results: dict = {}
    # best.pt is chosen by the sphere's F1 (d <= r, semantic); the tau head keeps learning after that epoch
    # (platform F1 of tau 0.13 at best.pt, epoch 0, vs 0.80 at last.pt, epoch 5, in one run), so tau-based
    # outputs (platform scores, maps) use last.pt, as the navigation benchmark does.
    tau_ckpt = {"semantic": run / "best.pt", "platform": run / "last.pt"}
    for gt in ("semantic", "platform"):
        results[("gsat", gt)] = evaluate(tau_ckpt[gt], cache, eval_seqs, gt=gt, progress=False)
    eval_grid = Grid.centered(cfg.evaluation.length_x, cfg.evaluation.length_y, cfg.evaluation.resolution)
    z = (cfg.grid.z_min, cfg.grid.z_max)
    from gsat.baselines.dem_trav import dem_trav_preset

    baselines = {"dem-trav": DemTravPredictor(eval_grid, dem_trav_preset(platform), z)}
    if p.lesta:
        grid = Grid.centered(cfg.grid.length_x, cfg.grid.length_y, cfg.grid.resolution)
        params = dataclasses.replace(lesta_preset(platform), batch_size=p.lesta_batch)
        state, history = train_lesta(samples_from_cache(cache, train_seqs), grid, params, seed=0)
        save_lesta(run / "lesta.pt", state, params, history, {"train_seqs": train_seqs})
        baselines["lesta"] = LestaPredictor.from_checkpoint(run / "lesta.pt", eval_grid)
    for name, pred in baselines.items():
        for gt in ("semantic", "platform"):
            results[(name, gt)] = evaluate_predictor(pred, cache, eval_seqs, cfg, gt, cache, platform, progress=False)
    map_grid = Grid.centered(p.map_length, p.map_length, cfg.grid.resolution)
    predictors = {"GSAT": GSATPredictor.from_checkpoint(tau_ckpt["platform"], map_grid), **{
        {"dem-trav": "DEM-Trav", "lesta": "LeSTA"}[k]: v for k, v in baselines.items()}}
    maps = _map_route(out, platform, data, eval_seqs[0], predictors, map_grid)
    return {"platform": platform, "summary": summary, "results": results, "run": run, **sim, **maps,
            "seconds": time.perf_counter() - t0}


def _latent_figure(out: Path, platform: str, run: Path, cache: Path, seqs: list[str]) -> Path | None:
    """2-D projection of evaluation latents with the hypersphere (see gsat.viz.latent)."""
    from gsat.viz.latent import save_latent_png

    try:
        return save_latent_png(out / f"latent_{platform}.png", run / "best.pt", cache, seqs, title=platform)
    except (DataError, ValueError) as exc:
        log.warning("latent figure for %s skipped: %s", platform, exc)
        return None


def write_report(out: Path, inspected: dict, stages: list[dict], seconds: float) -> dict:
    """report.html (self-contained) and report.md from the stages' results and figures."""
    from gsat.report import Section, render_html, render_markdown
    from gsat.viz.training import plot_training_curves

    sections = []
    if "report" in inspected:
        rep = inspected["report"]
        sec = Section("Real RELLIS-3D scan").text(
            f"{Path(rep['scan']).name}: {rep['returns']} returns, {rep['cells_occupied']} occupied cells of "
            f"{rep['cells_total']} on the {rep['grid']['nx']} x {rep['grid']['ny']} grid.")
        if "cells_per_label" in rep:
            sec.table(["BEV label", "cells"], [[k, v] for k, v in rep["cells_per_label"].items()])
        sections.append(sec.figure(inspected["scan_bev"], "BEV labels of the real scan and points per cell"))
    else:
        sections.append(Section("Real RELLIS-3D scan").text(
            f"Not included: the fixture {DEFAULT_SCAN} is not on this machine; `gsat demo --scan FILE.bin` adds one."))
    rows = []
    for st in stages:
        for (method, gt), r in st["results"].items():
            rows.append([st["platform"], method, gt, r["precision"], r["recall"], r["f1"], r.get("auroc", float("nan")),
                         r["cells"]])
    sections.append(Section("Metrics").text(
        "Evaluation route of each platform (a route not used for training), 12 m x 12 m at 0.15 m. "
        "'semantic': RELLIS-3D-style labels (normal = dirt, grass, asphalt, concrete, puddle, mud); "
        "'platform': the simulator's expected tau of the platform (traversable when >= 0.5). "
        "All methods are scored on exactly the same cells. GSAT: 'semantic' scores the hypersphere split "
        "(d <= r) of best.pt, chosen by the smaller of the split's and the tau head's validation F1 "
        "(train.select); 'platform' and the maps use the tau head of last.pt, which keeps learning after "
        "the best epoch.").table(
        ["platform", "method", "ground truth", "precision", "recall", "F1", "AUROC", "cells"], rows))
    for st in stages:
        sec = Section(f"{st['platform'].capitalize()} platform")
        sec.text(f"Trained GSAT for {st['summary'].get('epochs', '?')} epochs on routes "
                 f"{', '.join(st['train'])}; evaluated on route {st['eval'][0]} ({st['seconds']:.0f} s for this "
                 f"platform).")
        sec.figure(st["world_png"], "the world from above with the evaluation route, and the platform's ground truth")
        curves = plot_training_curves(st["run"] / "metrics.jsonl", out / f"curves_{st['platform']}.png",
                                      title=f"{st['platform']} training")
        sec.figure(curves, "training curves: loss terms, radius, unlabeled split, validation metrics")
        latent = _latent_figure(out, st["platform"], st["run"], st["run"] / "cache", st["eval"])
        if latent is not None:
            sec.figure(latent, "latent space of the evaluation cells (2-D projection) with the positive hypersphere")
        sec.figure(st["maps_png"], "per-method fused maps along the evaluation route")
        sections.append(sec)
    title = "gsat demo report"
    intro = (f"GSAT (self-supervised traversability with a positive hypersphere) on simulated trail worlds for a "
             f"wheeled and a legged robot, against DEM-Trav and LeSTA. Total time {seconds / 60:.1f} min.")
    html_path, md_path = out / "report.html", out / "report.md"
    atomic_write_text(html_path, render_html(title, sections, intro))
    atomic_write_text(md_path, render_markdown(title, sections, intro, base=out))
    return {"report_html": html_path, "report_md": md_path}


def run_demo(out: Path, scan: Path | None = None, config: Config | None = None, params: DemoParams | None = None,
             full: bool = True) -> dict:
    """Run the demo into `out`; returns the files written (and the metrics).

    Without `config` each platform trains with its shipped settings (`PLATFORM_OVERRIDES`: configs/legged.yaml
    for the legged one); with one, both train with it.
    """
    t0 = time.perf_counter()
    cfg = config or Config()
    p = params or DemoParams()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    inspected = inspect_stage(out, scan, cfg)
    files = {k: v for k, v in inspected.items() if k != "report"}
    if not full and not inspected:
        raise DataError(f"--inspect-only: no scan given and the fixture {DEFAULT_SCAN} is not available; "
                        "pass --scan FILE.bin")
    if not full:
        return {"out": str(out), "files": {k: str(v) for k, v in files.items()}}
    train_cfg = apply_overrides(cfg, [])
    stages = []
    for platform in PLATFORMS:
        log.info("demo: %s platform", platform)
        stages.append(platform_stage(out, platform, platform_config(platform, train_cfg) if config is None
                                     else train_cfg, p))
    files.update(write_report(out, inspected, stages, time.perf_counter() - t0))
    metrics = {f"{st['platform']}_{m}_{gt}_f1": r["f1"] for st in stages for (m, gt), r in st["results"].items()}
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2, default=float) + "\n")
    files["metrics"] = out / "metrics.json"
    return {"out": str(out), "files": {k: str(v) for k, v in files.items()}, "metrics": metrics}
