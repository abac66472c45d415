"""The `gsat` command line: one argparse app; each command body is a call into the library."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from gsat import __version__

log = logging.getLogger("gsat")

EXAMPLES = """\
examples:
  gsat demo --out demo-out                          # the whole pipeline on built-in data
  gsat config dump > my.yaml                        # every setting with the paper's defaults
  gsat inspect scan.bin --labels scan.label --png bev.png --json stats.json
  gsat simulate --preset trail --platform wheeled --seed 1 --frames 300 --sequence 00 --out sim/
  gsat convert run1.bag --out data/ --cloud-topic /ouster/points --odom-topic /odom --cmd-topic /cmd_vel
  gsat prepare data/ --seqs 00,03 --out cache/
  gsat train --data sim/ --train-seqs 00,01 --val-seqs 02 --out runs/gsat --epochs 100
  gsat evaluate --checkpoint runs/gsat/best.pt --data sim/ --seqs 03 --json eval.json
  gsat ablate --study loss --seeds 3 --data sim/ --train-seqs 00,01 --val-seqs 02 --eval-seqs 03 --out abl/
every command takes --config FILE and --set section.key=value (e.g. --set train.epochs=5).
"""


class CommandError(RuntimeError):
    """A command-line usage problem found after parsing (message shown to the user)."""


# ----------------------------------------------------------------------------- helpers


def _config(args):
    from gsat.config import load_config

    return load_config(getattr(args, "config", None), getattr(args, "set", None))


def _seqs(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def _write_json(path: str | None, payload: dict) -> None:
    if not path:
        return
    from gsat.data.kitti import atomic_write_text

    atomic_write_text(Path(path), json.dumps(payload, indent=2, default=float) + "\n")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="YAML config file (see `gsat config dump`)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   help="override one config value; repeatable")


# ----------------------------------------------------------------------------- commands


def cmd_config(args) -> int:
    """Print the full configuration (defaults, then --config, then --set) as YAML."""
    from gsat.config import dump_yaml

    sys.stdout.write(dump_yaml(_config(args)))
    return 0


def cmd_inspect(args) -> int:
    """Point and cell counts per class of one scan; optional npz / PNG / JSON outputs."""
    import numpy as np

    from gsat.bev import Grid
    from gsat.data.kitti import atomic_write_bytes, read_scan_returns
    from gsat.data.ontology import load_ontology
    from gsat.inspection import inspect_points

    cfg = _config(args)
    points, semantic, _ = read_scan_returns(Path(args.scan), Path(args.labels) if args.labels else None)
    length = args.range if args.range is not None else cfg.grid.length_x
    res = args.resolution if args.resolution is not None else cfg.grid.resolution
    grid = Grid.centered(length, length if args.range is not None else cfg.grid.length_y, res)
    report, label, count = inspect_points(points, semantic, grid, load_ontology(cfg.data.ontology),
                                          (cfg.grid.z_min, cfg.grid.z_max))
    report = {"scan": str(args.scan), "returns": len(points), **report}
    print(json.dumps(report, indent=2))
    if args.npz:
        import io

        buf = io.BytesIO()
        np.savez_compressed(buf, label=label, count=count, x_min=grid.x_min, y_min=grid.y_min,
                            resolution=grid.resolution)
        atomic_write_bytes(Path(args.npz), buf.getvalue())
    if args.png:
        from gsat.viz.bev import save_bev_labels

        save_bev_labels(label, grid, Path(args.png), title=f"{Path(args.scan).name}: BEV labels", count=count)
    _write_json(args.json, report)
    return 0


def cmd_prepare(args) -> int:
    """Turn folder sequences into cached training samples."""
    from gsat.bev import Grid
    from gsat.data.ontology import load_ontology
    from gsat.data.prepare import prepare
    from gsat.supervision import supervision_params

    cfg = _config(args)
    grid = Grid.centered(cfg.grid.length_x, cfg.grid.length_y, cfg.grid.resolution)
    out = prepare(Path(args.data), _seqs(args.seqs), Path(args.out), grid, (cfg.grid.z_min, cfg.grid.z_max),
                  supervision_params(cfg.supervision), load_ontology(cfg.data.ontology),
                  cfg.supervision.drop_near_points, force=args.force)
    for row in out:
        state = "up to date" if row["skipped"] else "written"
        print(f"{row['sequence']}: {row['samples']} samples ({state})")
    _write_json(args.json, {"sequences": out})
    return 0


def cmd_convert(args) -> int:
    """Convert ROS 1 / ROS 2 bags into the folder layout with the velocity sidecar."""
    from gsat.data.rosbag import convert_bags

    cfg = _config(args)
    summary = convert_bags(
        [Path(b) for b in args.bags], Path(args.out), cloud_topic=args.cloud_topic, odom_topic=args.odom_topic,
        cmd_topic=args.cmd_topic, tf_parent=args.tf_parent, tf_child=args.tf_child,
        max_pose_gap=cfg.data.max_pose_gap, sequence=args.sequence, layout=args.layout,
    )
    print(json.dumps(summary, indent=2, default=str))
    _write_json(args.json, summary)
    return 0


def cmd_simulate(args) -> int:
    """Record a simulated sequence (scans, labels, poses, velocities) with ground truth."""
    from gsat.sim import simulate

    summary = simulate(
        preset=args.preset, platform=args.platform, seed=args.seed, frames=args.frames,
        sequence=args.sequence, out=Path(args.out), lidar=args.lidar, columns=args.columns,
        route_seed=args.route_seed, bag=Path(args.bag) if args.bag else None,
        png=Path(args.png) if args.png else None, overrides=args.set,
    )
    print(json.dumps(summary, indent=2, default=str))
    _write_json(args.json, summary)
    return 0


def cmd_demo(args) -> int:
    """Run the demonstration pipeline on built-in data and say where its outputs are."""
    from gsat.demo import run_demo

    given = getattr(args, "config", None) or getattr(args, "set", None)
    config = _config(args) if given else None  # None: each platform with its shipped settings
    result = run_demo(Path(args.out), scan=Path(args.scan) if args.scan else None, config=config,
                      full=not args.inspect_only)
    print(f"demo outputs in {result['out']}")
    for key, value in result.get("files", {}).items():
        print(f"  {key}: {value}")
    return 0


def cmd_train(args) -> int:
    """Train GSAT into a run directory (config.yaml, metrics.jsonl, last.pt, best.pt, [average.pt,] curves.png)."""
    import os

    from gsat.evaluate import json_ready
    from gsat.train import train

    summary = train(Path(args.data), _seqs(args.train_seqs), _seqs(args.val_seqs or ""), Path(args.out),
                    _config(args), device=args.device, seed=args.seed, resume=args.resume, epochs=args.epochs)
    if os.environ.get("RANK", "0") == "0" and summary["completed"]:
        from gsat.viz.training import plot_training_curves

        plot_training_curves(Path(args.out) / "metrics.jsonl", Path(args.out) / "curves.png", title=str(args.out))
    print(json.dumps(json_ready(summary), indent=2, default=float))
    flat = {k: v for k, v in summary.items() if not isinstance(v, dict)}
    flat |= {f"best_{k}": v for k, v in summary["best"].items()} | summary["last"]
    flat |= {f"average_{k}": v for k, v in summary.get("average", {}).items()}  # train.average_epochs
    _write_json(args.json, json_ready(flat))
    return 0


def cmd_evaluate(args) -> int:
    """Precision / recall / F1 / AUROC of a method against semantic labels or the simulator's GT."""
    from gsat.evaluate import evaluate, json_ready

    if args.method == "gsat":
        result = evaluate(Path(args.checkpoint), Path(args.data), _seqs(args.seqs), overrides=args.set, gt=args.gt,
                          json=args.json, cache=args.cache, device=args.device, platform=args.platform,
                          world=args.world, config_path=args.config)
    else:
        from gsat.compare import evaluate_method

        result = evaluate_method(args.method, Path(args.data), _seqs(args.seqs), _config(args), gt=args.gt,
                                 checkpoint=Path(args.checkpoint) if args.checkpoint else None,
                                 cache=Path(args.cache) if args.cache else None, platform=args.platform,
                                 preset=args.preset, json=Path(args.json) if args.json else None)
    print(json.dumps(json_ready(result), indent=2, default=float))
    return 0


def cmd_compare(args) -> int:
    """GSAT, DEM-Trav and LeSTA side by side on the same cells of each dataset: one table, maps figure."""
    from gsat.compare import compare, dataset_specs

    specs = dataset_specs(args.data, args.gsat, args.lesta, args.cache, args.dem_trav_preset)
    result = compare(specs, _config(args), slope_deg=args.slope_deg, json=Path(args.json) if args.json else None,
                     md=Path(args.md) if args.md else None, png=Path(args.png) if args.png else None)
    print(result["table"], end="")
    for kind, path in result["files"].items():
        print(f"{kind}: {path}")
    return 0


def cmd_baseline_dem_trav(args) -> int:
    """DEM-Trav layers of an elevation layer read from a grid_map GridMap bag."""
    from gsat.baselines.dem_trav import dem_trav_from_bag, dem_trav_preset, params_with_overrides

    params = params_with_overrides(dem_trav_preset(args.preset), args.set)
    layers = dem_trav_from_bag(Path(args.grid_map_bag), layer=args.layer, params=params, out=Path(args.out),
                               topic=args.topic)
    finite = {k: int(np.isfinite(v).sum()) for k, v in layers.items() if hasattr(v, "shape")}
    print(json.dumps({"out": args.out, "preset": args.preset, "finite_cells": finite}, indent=2))
    return 0


def cmd_baseline_lesta_train(args) -> int:
    """Train LeSTA (risk-aware self-training) on the same datasets as `gsat train`."""
    from gsat.baselines.lesta import lesta_preset, samples_from_cache, save_lesta, train_lesta
    from gsat.bev import Grid
    from gsat.data.dataset import ensure_cache

    cfg = _config(args)
    seqs = _seqs(args.train_seqs)
    out = Path(args.out)
    cache = ensure_cache(Path(args.data), seqs, Path(args.cache) if args.cache else out.parent / "cache", cfg)
    grid = Grid.centered(cfg.grid.length_x, cfg.grid.length_y, cfg.grid.resolution)
    params = lesta_preset(args.preset)
    state, history = train_lesta(samples_from_cache(cache, seqs), grid, params, seed=args.seed)
    save_lesta(out, state, params, history, {"train_seqs": seqs, "data": str(args.data)})
    print(f"LeSTA checkpoint written to {out}")
    _write_json(args.json, {"out": str(out), "rounds": len(history.get("rounds", [])) if isinstance(history, dict)
                            else 0})
    return 0


def cmd_ablate(args) -> int:
    """Train and evaluate every configuration of Table I (loss) or Table II (augment) over several seeds."""
    from gsat.ablate import ablate
    from gsat.evaluate import json_ready

    summary = ablate(args.study, args.seeds, Path(args.data), _seqs(args.train_seqs), _seqs(args.val_seqs),
                     _seqs(args.eval_seqs), Path(args.out), _config(args), epochs=args.epochs, device=args.device,
                     gt=args.gt)
    print(Path(summary["files"]["md"]).read_text())
    _write_json(args.json, json_ready({f"{r['config']}_{k}": v for r in summary["configs"] for k, v in r.items()
                                       if k.endswith(("_mean", "_std"))}))
    return 0


def cmd_map(args) -> int:
    """Per-scan local maps and a fused world map of a folder sequence or a bag: PNG, npz, nav2 map, ROS bag."""
    from gsat.bev import Grid
    from gsat.data.maps import MapBagWriter, save_map_npz, save_nav2_map
    from gsat.data.sources import open_scans
    from gsat.mapping import map_frames, world_grid_for
    from gsat.viz.maps import save_map_png

    cfg = _config(args)
    topic_opts = {"cloud_topic": args.cloud_topic, "odom_topic": args.odom_topic, "tf_parent": args.tf_parent,
                  "tf_child": args.tf_child}
    if args.bag and (args.data or args.seq):
        raise CommandError("give either --data DIR --seq S or --bag BAG, not both")
    if not args.bag and not (args.data and args.seq):
        raise CommandError("needs a folder sequence (--data DIR --seq S) or a bag (--bag BAG)")
    if not args.bag and any(topic_opts.values()):
        raise CommandError("--cloud-topic/--odom-topic/--tf-parent/--tf-child need --bag")
    import torch

    torch.set_num_threads(max(1, args.threads))  # spinning OpenMP threads on a busy small CPU cost ~30x
    grid = Grid.centered(args.range, args.range, cfg.grid.resolution)
    if args.method == "gsat":
        from gsat.export import make_predictor

        if not args.checkpoint and not args.onnx:
            raise CommandError("--method gsat needs --checkpoint RUN/best.pt (or --onnx MODEL.onnx)")
        try:
            predictor = make_predictor(args.backend, checkpoint=args.checkpoint, onnx_path=args.onnx, grid=grid,
                                       threads=max(1, args.threads), cache_dir=Path(args.out))
        except ValueError as exc:  # a wrong backend / model combination or grid
            raise CommandError(str(exc)) from exc
    else:
        from gsat.compare import make_baseline_predictor

        predictor = make_baseline_predictor(args.method, grid, cfg, Path(args.checkpoint) if args.checkpoint else None,
                                            args.preset)
    if args.bag:
        seq = open_scans(bag=Path(args.bag), every=args.every, max_pose_gap=cfg.data.max_pose_gap, **topic_opts)
    else:
        seq = open_scans(Path(args.data), args.seq, every=args.every)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    world = world_grid_for(seq.poses, grid)
    bag_path = out / ("maps.bag" if args.ros1 else "maps")
    with MapBagWriter(bag_path, version=1 if args.ros1 else 2) as writer:
        def on_scan(frame, local):
            writer.add(local, seq.stamp_ns(frame), pose=frame.pose, points=None)

        fused = map_frames(iter(seq), predictor, world, on_scan, progress=True, total=len(seq))
        world_map = fused.local_map()
        writer.add_world(world_map, int(seq.stamps_ns[-1]), trajectory=np.asarray(fused.trajectory))
    traj = np.asarray(fused.trajectory)[:, :2]
    save_map_npz(out / "world.npz", world_map)
    save_nav2_map(out / "world_nav2.png", out / "world_nav2.yaml", world_map)
    save_map_png(out / "world.png", world_map, ("traversability", "anomaly", "elevation"), trajectory=traj,
                 title=f"{args.method}: {'bag' if args.bag else 'sequence'} {seq.name}")
    summary = {"scans": len(fused.trajectory), "world_grid": [world.nx, world.ny], "out": str(out),
               "bag": str(bag_path), "observed_cells": int(world_map.observed.sum()), "source": seq.info["path"]}
    if args.bag:
        summary.update({k: seq.info[k] for k in ("cloud_topic", "odom_topic", "tf_parent", "pose_source", "clouds")})
        summary.update({f"skipped_{k}": v for k, v in seq.info["skipped"].items()})
    print(json.dumps(summary, indent=2))
    _write_json(args.json, summary)
    return 0


def cmd_export(args) -> int:
    """Export a trained GSAT network to ONNX (grid, centre, radius in the metadata)."""
    from gsat.bev import Grid
    from gsat.export import export_onnx

    grid = Grid.centered(args.range, args.range, args.resolution) if args.range else None
    result = export_onnx(Path(args.checkpoint), Path(args.out), grid=grid, opset=args.opset)
    print(json.dumps(result if isinstance(result, dict) else {"out": str(result)}, indent=2, default=str))
    return 0


def cmd_bench(args) -> int:
    """Per-scan end-to-end mapping time on the real scan and simulated OS1-64 scans (JSON)."""
    from gsat.bench import bench, flat_summary

    result = bench(checkpoint=args.checkpoint, repeats=args.repeats, backends=tuple(args.backends.split(",")))
    flat = flat_summary(result)
    print(json.dumps(flat, indent=2, default=float))
    _write_json(args.json, flat)
    return 0


def cmd_navigate(args) -> int:
    """Closed-loop DWA navigation benchmark in the simulator (paper Table III); --prepare trains the models first."""
    from gsat.nav_stats import comparison_line
    from gsat.navigate import LABELS, TrialParams, navigate, prepare_nav_models, split_nav_overrides, stuck_line

    if args.prepare:
        if not args.models:
            raise CommandError("--prepare needs --models DIR (where the recordings and models are written)")
        from gsat.config import load_config

        extra = {"cfg": load_config(args.train_config, args.train_set)} if args.train_set or args.train_config else {}
        if args.ensemble != 1:
            extra["ensemble"] = args.ensemble
        manifest = prepare_nav_models(args.models, world_seed_train=args.train_world_seed, sequences=args.sequences,
                                      frames=args.frames, epochs=args.epochs, seed=args.seed, device=args.device,
                                      **extra)
        print(f"models in {args.models}: GSAT {manifest['gsat_checkpoint']}, LeSTA {manifest['lesta_checkpoint']} "
              f"(trained on {', '.join(manifest['train_seqs'])}, validated on {', '.join(manifest['val_seqs'])})")
        if args.trials == 0:
            return 0
    if args.trials < 1:
        raise CommandError(f"--trials {args.trials}: needs at least 1 trial (0 only with --prepare: prepare and stop)")
    try:
        world_set, params = split_nav_overrides(args.set)  # nav.KEY=VALUE: the closed loop's NavParams
        result = navigate(method="all" if args.all else args.method, checkpoint=args.checkpoint,
                          lesta_checkpoint=args.lesta_checkpoint, world_seed=args.world_seed, trials=args.trials,
                          json=args.json, png=args.png, seed=args.seed, models=args.models, overrides=world_set,
                          params=params,
                          audit=args.audit, trial_params=TrialParams(route=args.route), correct=args.correct,
                          correct_classes=args.correct_classes, baseline_elevation=args.baseline_elevation,
                          trial_cache=args.trial_cache, jobs=args.jobs, slope_gate=args.slope_gate)
    except ValueError as exc:  # the benchmark's own argument checks (world seed, missing checkpoints)
        raise CommandError(str(exc)) from exc
    print(result.get("table") or json.dumps({k: v for k, v in result.items() if not isinstance(v, list)},
                                            indent=2, default=str))
    if result.get("trial_cache"):
        print(f"trials {'read from' if result['trials_from_cache'] else 'drawn and cached in'} {result['trial_cache']}")
    if result.get("baseline_elevation") == "fused":
        print("DEM-Trav and LeSTA ran on the elevation map fused over each mission's scans")
    for name in result.get("methods", []):
        print(f"{name}: failures {result.get(f'{name}_reasons') or '-'}; collisions with "
              f"{result.get(f'{name}_collided_with') or '-'}")
    for key, comp in (result.get("paired") or {}).items():
        print(comparison_line(*key.split("_vs_", 1), comp))
    if "audit_table" in result:
        print("\nLocal maps against the truth (single scans; false obstacles / missed obstacles; median anomaly, "
              "GSAT's d / r, of the free / blocked cells):\n"
              + result["audit_table"])
    if "proximity_table" in result:
        print("\nFree cells called obstacles by their distance to the nearest obstructed cell (tall vegetation, "
              "steps, objects; single scans, cells counted):\n" + result["proximity_table"])
    for name, text in (result.get("proximity_class_tables") or {}).items():
        print(f"\nThe same for {LABELS.get(name, name)}, by the terrain class of that nearest obstructed cell:\n{text}")
    stuck = [n for n in result.get("methods", []) if f"{n}_stuck_corridors" in result]
    if stuck:
        print("\nAt the stuck recoveries (the fused costmap against the truth):")
    for name in stuck:
        print(stuck_line(LABELS.get(name, name), result[f"{name}_stuck_corridors"]))
    return 0


# ----------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of every gsat command."""
    parser = argparse.ArgumentParser(
        prog="gsat", description="GSAT: self-supervised geometric traversability estimation.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"gsat {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("config", help="show the configuration")
    csub = p.add_subparsers(dest="action", metavar="ACTION")
    d = csub.add_parser("dump", help="print the full default YAML (with --config/--set applied)")
    _common(d)
    d.set_defaults(func=cmd_config)

    p = sub.add_parser("inspect", help="point/cell counts per class of one scan",
                       epilog="example: gsat inspect 000104.bin --labels 000104.label --png bev.png")
    p.add_argument("scan", help="KITTI/RELLIS .bin scan (float32 x, y, z, intensity)")
    p.add_argument("--labels", help="SemanticKITTI .label file of the scan")
    p.add_argument("--npz", help="write label (nx, ny) uint8 and count (nx, ny) int32 here")
    p.add_argument("--png", help="write the BEV picture here")
    p.add_argument("--json", help="write the statistics here")
    p.add_argument("--range", type=float, help="grid side length [m] (default grid.length_x)")
    p.add_argument("--resolution", type=float, help="cell size [m] (default grid.resolution)")
    _common(p)
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("prepare", help="folder sequences -> cached training samples",
                       epilog="example: gsat prepare /data/rellis --seqs 00,03 --out cache/")
    p.add_argument("data", help="dataset root (SemanticKITTI `sequences/NN` or RELLIS-3D `000NN`)")
    p.add_argument("--seqs", required=True, help="comma-separated sequence names")
    p.add_argument("--out", required=True, help="cache folder")
    p.add_argument("--force", action="store_true", help="rebuild even when up to date")
    p.add_argument("--json", help="write a summary here")
    _common(p)
    p.set_defaults(func=cmd_prepare)

    p = sub.add_parser("convert", help="ROS 1/2 bags -> folder layout with velocity sidecar",
                       epilog="example: gsat convert run.bag --out data/ --cloud-topic /os_cloud_node/points "
                              "--odom-topic /odom --cmd-topic /cmd_vel")
    p.add_argument("bags", nargs="+", help=".bag files or ROS 2 bag folders")
    p.add_argument("--out", required=True, help="dataset root to write into")
    p.add_argument("--cloud-topic", required=True, help="sensor_msgs/PointCloud2 topic")
    p.add_argument("--odom-topic", help="nav_msgs/Odometry topic (else use --tf-parent/--tf-child)")
    p.add_argument("--cmd-topic", help="geometry_msgs/Twist or TwistStamped command topic")
    p.add_argument("--tf-parent", help="world frame of a TF chain (e.g. map)")
    p.add_argument("--tf-child", help="sensor frame of a TF chain (default: the cloud's frame_id)")
    p.add_argument("--sequence", help="sequence folder name (default: the bag's name)")
    p.add_argument("--layout", choices=["rellis", "kitti"], default="rellis")
    p.add_argument("--json", help="write a summary here")
    _common(p)
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("simulate", help="record a simulated off-road sequence with ground truth",
                       epilog="example: gsat simulate --preset trail --platform legged --seed 1 --frames 200 "
                              "--sequence 00 --out sim/ --png sim/world.png")
    p.add_argument("--preset", choices=["trail", "park", "hill"], default="trail")
    p.add_argument("--platform", choices=["wheeled", "legged"], default="wheeled")
    p.add_argument("--seed", type=int, default=0, help="world seed")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--sequence", default="00")
    p.add_argument("--out", required=True)
    p.add_argument("--lidar", choices=["os1-64", "os1-32"], default="os1-64")
    p.add_argument("--columns", type=int, choices=[1024, 2048], default=1024)
    p.add_argument("--route-seed", type=int, default=None, help="another route through the same world")
    p.add_argument("--bag", help="also write the sequence as a bag (.bag = ROS 1, else ROS 2 mcap)")
    p.add_argument("--png", help="draw the world from above with the driven path")
    p.add_argument("--json", help="write a summary here")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override a world/platform parameter, e.g. terrain.hill_amplitude=3")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("train", help="train GSAT on prepared (or folder) sequences",
                       epilog="example: gsat train --data sim/ --train-seqs 00,01 --val-seqs 02 --out runs/a "
                              "--epochs 100   (multi-GPU: torchrun --nproc_per_node 4 -m gsat.cli train ...)")
    p.add_argument("--data", required=True,
                   help="sample cache (`gsat prepare`) or folder dataset (prepared into OUT/cache)")
    p.add_argument("--train-seqs", required=True, help="comma-separated training sequences")
    p.add_argument("--val-seqs", default="", help="comma-separated validation sequences (best.pt is chosen on them)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--epochs", type=int, help="number of epochs (default train.epochs = 100)")
    p.add_argument("--device", help="auto | cpu | cuda | cuda:N (default train.device)")
    p.add_argument("--seed", type=int, help="run seed (default train.seed)")
    p.add_argument("--resume", action="store_true", help="continue OUT/last.pt (same result as an uninterrupted run)")
    p.add_argument("--json", help="write the final epoch's metrics here")
    _common(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="precision/recall/F1/AUROC of a checkpoint (paper Sec. V-A)",
                       epilog="example: gsat evaluate --checkpoint runs/a/best.pt --data sim/ --seqs 03 --json e.json")
    p.add_argument("--method", choices=["gsat", "dem-trav", "lesta"], default="gsat",
                   help="which method to score; all are scored on the same labelled cells")
    p.add_argument("--checkpoint", help="GSAT RUN/best.pt, or the LeSTA checkpoint for --method lesta")
    p.add_argument("--preset", help="DEM-Trav thresholds: wheeled | legged | husky | eth (default: --platform)")
    p.add_argument("--data", required=True, help="sample cache or folder dataset")
    p.add_argument("--seqs", required=True, help="comma-separated evaluation sequences")
    p.add_argument("--gt", choices=["semantic", "platform"], default="semantic",
                   help="semantic labels (hypersphere d <= r) or the simulator's platform raster (tau >= 0.5)")
    p.add_argument("--platform", help="gt_<platform> raster of world.npz for --gt platform (default: the recorded one)")
    p.add_argument("--world", help="world.npz for --gt platform (default: beside the sequence)")
    p.add_argument("--cache", help="where a folder dataset is prepared (default: beside the checkpoint)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--json", help="write the metrics here (flat JSON)")
    _common(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("compare", help="GSAT, DEM-Trav and LeSTA side by side: one table, per-class shares, maps",
                       epilog="example: gsat compare --data wheeled=sim/wheeled:02 --data legged=sim/legged:02 "
                              "--gsat wheeled=runs/w/best.pt --gsat legged=runs/l/best.pt --lesta wheeled=runs/w/"
                              "lesta.pt --lesta legged=runs/l/lesta.pt --md cmp.md --json cmp.json --png cmp.png")
    p.add_argument("--data", action="append", default=[], metavar="NAME=DIR[:SEQS]",
                   help="a simulated dataset (folder or cache) and its evaluation sequences (default: all); NAME is "
                        "the platform (its gt_NAME raster and DEM-Trav preset); repeatable")
    p.add_argument("--gsat", action="append", default=[], metavar="NAME=CKPT", help="GSAT checkpoint of a dataset")
    p.add_argument("--lesta", action="append", default=[], metavar="NAME=CKPT", help="LeSTA checkpoint of a dataset")
    p.add_argument("--dem-trav-preset", action="append", default=[], metavar="NAME=PRESET",
                   help="DEM-Trav thresholds (default: the dataset's NAME)")
    p.add_argument("--cache", action="append", default=[], metavar="NAME=DIR",
                   help="where a folder dataset is prepared (default: DIR/.gsat-cache)")
    p.add_argument("--slope-deg", type=float, default=10.0, help="terrain steeper than this [deg] is class 'slope'")
    p.add_argument("--json", help="write the flat results here")
    p.add_argument("--md", help="write the table here (Markdown)")
    p.add_argument("--png", help="write the methods' fused maps side by side here (one row per dataset)")
    _common(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("baseline", help="the baselines: DEM-Trav (rule-based) and LeSTA (self-training)")
    bsub = p.add_subparsers(dest="baseline", metavar="METHOD")
    b = bsub.add_parser("dem-trav", help="ETH's filter chain on a GridMap bag's elevation layer",
                        epilog="example: gsat baseline dem-trav --grid-map-bag elevation_map.bag --layer elevation "
                               "--out trav.npz --preset eth")
    b.add_argument("--grid-map-bag", required=True, help="ROS 1/2 bag with grid_map_msgs/GridMap")
    b.add_argument("--layer", default="elevation")
    b.add_argument("--topic", help="GridMap topic (default: the only one)")
    b.add_argument("--preset", default="eth", choices=["eth", "legged", "wheeled", "husky"],
                   help="thresholds: eth = the published chain; paper's platform presets")
    b.add_argument("--out", required=True, help="npz with the four traversability layers in the bag's grid")
    b.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], help="override a DEM-Trav parameter")
    b.set_defaults(func=cmd_baseline_dem_trav)
    b = bsub.add_parser("lesta", help="LeSTA")
    lsub = b.add_subparsers(dest="action", metavar="ACTION")
    t = lsub.add_parser("train", help="train LeSTA on cached/folder sequences",
                        epilog="example: gsat baseline lesta train --data sim/ --train-seqs 00,01 --out runs/lesta.pt")
    t.add_argument("--data", required=True)
    t.add_argument("--train-seqs", required=True)
    t.add_argument("--out", required=True, help="checkpoint file")
    t.add_argument("--cache", help="where a folder dataset is prepared (default: beside --out)")
    t.add_argument("--preset", default="paper", help="paper | wheeled | husky | legged")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--json")
    _common(t)
    t.set_defaults(func=cmd_baseline_lesta_train)

    p = sub.add_parser("ablate", help="the paper's ablations (Table I: loss, Table II: augment)",
                       epilog="example: gsat ablate --study augment --seeds 3 --data sim/ --train-seqs 00,01 "
                              "--val-seqs 02 --eval-seqs 03 --out abl/ --epochs 30")
    p.add_argument("--study", choices=["loss", "augment"], required=True)
    p.add_argument("--seeds", type=int, default=3, help="seeds per configuration (train.seed, +1, ...)")
    p.add_argument("--data", required=True, help="sample cache or folder dataset (prepared into OUT/cache)")
    p.add_argument("--train-seqs", required=True)
    p.add_argument("--val-seqs", required=True)
    p.add_argument("--eval-seqs", required=True)
    p.add_argument("--out", required=True, help="output folder (runs, ablation_<study>.md/.json/.png)")
    p.add_argument("--epochs", type=int, help="epochs per run (default train.epochs)")
    p.add_argument("--device", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--gt", choices=["semantic", "platform"], default="semantic")
    p.add_argument("--json", help="write mean/std per configuration here (flat JSON)")
    _common(p)
    p.set_defaults(func=cmd_ablate)

    p = sub.add_parser("map", help="local and fused traversability maps of a sequence or bag (PNG, npz, nav2, bag)",
                       epilog="examples: gsat map --checkpoint runs/a/best.pt --data sim/ --seq 02 --out maps/\n"
                              "          gsat map --checkpoint runs/a/best.pt --bag drive1.bag --out maps/",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="GSAT RUN/best.pt (several joined by ',': their ensemble, torch backend), "
                                        "or a LeSTA checkpoint with --method lesta")
    p.add_argument("--onnx", help="an exported ONNX model (with --backend onnx)")
    p.add_argument("--method", choices=["gsat", "dem-trav", "lesta"], default="gsat")
    p.add_argument("--backend", choices=["torch", "onnx"], default="torch")
    p.add_argument("--preset", default="wheeled", help="DEM-Trav thresholds for --method dem-trav")
    p.add_argument("--data", help="folder dataset (with --seq; or map a bag with --bag)")
    p.add_argument("--seq", help="sequence of --data")
    p.add_argument("--bag", help="map a ROS 1 .bag or ROS 2 bag folder (sqlite3 / mcap) directly, posed as by convert")
    p.add_argument("--cloud-topic", help="PointCloud2 topic of --bag (default: the only one)")
    p.add_argument("--odom-topic", help="Odometry topic of --bag (default: the only one, unless --tf-parent)")
    p.add_argument("--tf-parent", help="pose --bag's clouds from /tf: world frame of the chain (e.g. map)")
    p.add_argument("--tf-child", help="sensor frame of the TF chain (default: the cloud's frame_id)")
    p.add_argument("--out", required=True)
    p.add_argument("--range", type=float, default=8.0, help="local map side [m] (paper: 8 m)")
    p.add_argument("--every", type=int, default=1, help="use every N-th scan")
    p.add_argument("--threads", type=int, default=1, help="torch / onnxruntime threads (1: fastest on a busy CPU)")
    p.add_argument("--ros1", action="store_true", help="write a ROS 1 .bag instead of a ROS 2 mcap bag")
    p.add_argument("--json")
    _common(p)
    p.set_defaults(func=cmd_map)

    p = sub.add_parser("export", help="export a trained network to ONNX",
                       epilog="example: gsat export --checkpoint runs/a/best.pt --out gsat.onnx --range 8")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--range", type=float, help="grid side [m] of the exported model (default: the trained grid)")
    p.add_argument("--resolution", type=float, default=0.15)
    p.add_argument("--opset", type=int, default=17)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("bench", help="per-scan mapping speed (JSON)", epilog="example: gsat bench --json bench.json")
    p.add_argument("--checkpoint", help="a trained checkpoint (default: an untrained network of the same size)")
    p.add_argument("--backends", default="torch,onnx")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--json")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("navigate", help="closed-loop DWA navigation benchmark (paper Table III)",
                       epilog="example: gsat navigate --all --models nav/ --prepare --world-seed 1 --trials 10 "
                              "--png nav.png --jobs 0")
    p.add_argument("--method", choices=["gsat", "dem-trav", "lesta", "truth", "blind"], default="gsat",
                   help="truth: the platform's ground-truth costmap, an oracle that shows what the planner and the "
                        "platform achieve with perfect maps; blind: every observed cell free, what following the "
                        "local goals without a map achieves")
    p.add_argument("--route", choices=["straight", "planned"], default="straight",
                   help="local goals: straight legs through the low-bush patch that run into rigid obstacles "
                        "(default); planned: the truth's shortest path cut into goals 3 m apart (it leaks the truth)")
    p.add_argument("--all", action="store_true", help="the three methods on the same trials")
    p.add_argument("--checkpoint", help="GSAT checkpoint (default: from --models); several joined by ',' map "
                                        "as one ensemble (their mean traversability)")
    p.add_argument("--lesta-checkpoint", help="LeSTA checkpoint (default: from --models)")
    p.add_argument("--models", help="folder written by gsat.navigate.prepare_nav_models")
    p.add_argument("--world-seed", type=int, default=1, help="evaluation world (not the training world)")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    p.add_argument("--png")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="nav.KEY=VALUE / nav.dwa.KEY=VALUE: a closed-loop or DWA parameter (e.g. "
                        "nav.slope_contact=cell); any other SECTION.KEY=VALUE changes the simulated world")
    p.add_argument("--audit", action="store_true",
                   help="also score every local map against the truth, per terrain class and range: the share of "
                        "free cells called obstacles and of blocked cells called free; the free cells called "
                        "obstacles by the distance to (and class of) the nearest obstacle; and at every stuck "
                        "recovery the fused costmap's false obstacles in the corridor towards the waypoint")
    p.add_argument("--correct", choices=["false", "missed"],
                   help="oracle ablation: take this error of each map from the truth (false: free cells called "
                        "obstacles become free; missed: blocked cells called free become obstacles), so the "
                        "missions show what the error alone costs")
    p.add_argument("--correct-classes", metavar="CLASSES", default="all",
                   help="terrain classes --correct applies to: all, or a comma-separated list of other, road, "
                        "grass, low bush, high bush, rock, tree, slope")
    p.add_argument("--baseline-elevation", choices=["scan", "fused"], default="scan",
                   help="what DEM-Trav and LeSTA run on: each scan's own elevation grid (default), or an elevation "
                        "map fused over the mission's scans, as their ROS pipelines run on elevation_mapping")
    p.add_argument("--slope-gate", type=float, default=0.0, metavar="DEG",
                   help="beyond the paper: every method but truth and blind also calls obstacles the cells whose "
                        "local ground slope in the scan exceeds DEG (a plane through the cells' lowest points within "
                        "0.45 m; only 2 m and more from the sensor, where the scan sees the ground); 0: off")
    p.add_argument("--trial-cache", metavar="DIR",
                   help="reuse the trials an earlier run drew for the same world, seeds and parameters from DIR "
                        "(drawing them runs a truth mission per candidate, minutes); default: MODELS/trials with "
                        "--models, none without; '' for none")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="worker processes for the trial draw and the missions (0: one per core); the trials and "
                        "missions are the same for any N")
    g = p.add_argument_group("training the models first (--prepare; the protocol: hill world, 80/20 split)")
    g.add_argument("--prepare", action="store_true",
                   help="record the Husky's drives and train GSAT and LeSTA into --models (kept if already there), "
                        "then run the benchmark (none with --trials 0)")
    g.add_argument("--train-world-seed", type=int, default=100, help="world of the recordings")
    g.add_argument("--sequences", type=int, default=5, help="recorded sequences (the last 20 %% validate)")
    g.add_argument("--frames", type=int, default=1200, help="frames per recorded sequence")
    g.add_argument("--epochs", type=int, default=25, help="GSAT training epochs")
    g.add_argument("--device", default="cpu", help="training device: cpu | cuda | auto")
    g.add_argument("--train-config", metavar="FILE",
                   help="GSAT training config YAML, e.g. configs/husky-nav.yaml (default: the paper's defaults)")
    g.add_argument("--train-set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   help="GSAT training config override, e.g. loss.unlabeled_mean=unlabeled (repeatable)")
    g.add_argument("--ensemble", type=int, default=1, metavar="K",
                   help="train K GSAT runs (seeds --seed .. --seed + K - 1) and navigate with their ensemble")
    p.set_defaults(func=cmd_navigate)

    p = sub.add_parser("demo", help="run the pipeline on built-in data (what `make demo` runs)")
    p.add_argument("--out", default="demo-out", help="output folder")
    p.add_argument("--scan", help="a .bin scan to inspect instead of the bundled RELLIS-3D fixture")
    p.add_argument("--inspect-only", action="store_true", help="only the first stage: inspect the real scan")
    _common(p)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `gsat` console script."""
    from gsat.config import ConfigError
    from gsat.data.frame import DataError

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")
    if not hasattr(args, "func"):
        if args.command == "config":
            parser.parse_args(["config", "--help"])
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except (ConfigError, DataError, CommandError, FileNotFoundError) as exc:
        print(f"gsat {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
