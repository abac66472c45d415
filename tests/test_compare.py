"""gsat compare: terrain classes of a hand-made world, the table on hand-made counts, one tiny end-to-end run."""

import json
import math

import numpy as np
import pytest

from gsat.cli import main
from gsat.compare import (
    TERRAIN_CLASSES,
    DatasetScores,
    MethodScores,
    class_counts,
    comparison_flat,
    comparison_rows,
    comparison_table,
    dataset_specs,
    load_terrain_classes,
    score_fused,
    terrain_classes,
)
from gsat.config import ConfigError
from gsat.data.frame import DataError
from gsat.metrics import BinaryAccumulator

CODE = {name: 1 + i for i, name in enumerate(TERRAIN_CLASSES)}
TINY = ["--set", "grid.length_x=6", "--set", "grid.length_y=6", "--set", "evaluation.length_x=6", "--set",
        "evaluation.length_y=6", "--set", "supervision.sample_period=0.6"]


def hand_made_world(nx: int = 40, ny: int = 12, res: float = 0.2) -> dict:
    """Flat grass; a 20 deg ramp for ix 10..29; a trail band iy 0..2; bushes, objects; bare ground iy 11."""
    x = np.arange(nx) * res
    h = math.tan(math.radians(20.0)) * np.clip(x - 10 * res, 0.0, 20 * res)  # (nx,) ramp between ix 10 and 30
    veg = np.ones((nx, ny), np.uint8)  # grass
    veg[:, 11] = 0  # bare ground: "other"
    veg[2:4, 5:7] = 2  # low bush
    veg[35:37, 5:7] = 3  # high bush
    veg[2, 1] = 2  # a low bush on the trail
    cls = np.full((nx, ny), 3, np.uint8)  # RELLIS grass
    cls[5, 8] = 34  # a rock (RELLIS rubble)
    cls[36, 6] = 4  # a tree trunk inside the high bush
    cls[20, 8] = 4  # a tree trunk on the ramp
    cls[8, 9] = 8  # a vehicle on the grass
    cls[8, 2] = 15  # a log on the trail
    obstacle = np.where(np.isin(cls, (4, 8, 15, 34)), 0.5, 0.0).astype(np.float32)  # solid objects [m]
    trail = np.zeros((nx, ny), bool)
    trail[:, :3] = True
    return {"height": np.repeat(h[:, None], ny, axis=1).astype(np.float32), "resolution": np.array(res),
            "veg_kind": veg, "on_trail": trail, "classes": cls, "obstacle_height": obstacle,
            "origin": np.array([0.0, 0.0])}


def test_terrain_classes_known_answers(tmp_path):
    world = hand_made_world()
    got = terrain_classes(world, slope_deg=10.0)
    assert got.shape == (40, 12) and got.dtype == np.uint8
    assert got[0, 5] == CODE["grass"] and got[39, 9] == CODE["grass"]  # flat grass at both ends
    assert got[0, 0] == got[39, 2] == CODE["road"]
    assert got[20, 1] == CODE["slope"] and got[20, 5] == CODE["slope"]  # the ramp beats road and grass
    assert (got[14:26, 4] == CODE["slope"]).all()
    assert got[2, 5] == got[3, 6] == CODE["low bush"] and got[2, 1] == CODE["low bush"]  # bush beats road
    assert got[35, 5] == CODE["high bush"]
    assert got[5, 8] == CODE["rock"]
    assert got[36, 6] == got[20, 8] == CODE["tree"]  # a trunk beats the bush around it and the slope
    assert got[0, 11] == 0 and got[39, 11] == 0  # bare flat ground: other
    assert got[8, 9] == 0 and got[8, 2] == 0  # other solid objects: other, on grass or on a trail
    # counted by class: 5 low-bush cells, one of them positive
    pos = np.zeros_like(got, bool)
    pos[2, 1] = True
    n, k = class_counts(got, np.ones_like(pos), pos)
    assert n.shape == (8,) and n.sum() == got.size and n[CODE["low bush"]] == 5 and k[CODE["low bush"]] == 1
    n, k = class_counts(got, got != CODE["low bush"], pos)
    assert n[CODE["low bush"]] == 0 and k.sum() == 0
    # from a file; problems name the file
    np.savez(tmp_path / "world.npz", **world)
    np.testing.assert_array_equal(load_terrain_classes(tmp_path / "world.npz", 10.0), got)
    assert (load_terrain_classes(tmp_path / "world.npz", 30.0) != CODE["slope"]).all()  # 20 deg < 30 deg
    np.savez(tmp_path / "bad.npz", **{k: v for k, v in world.items() if k != "veg_kind"})
    with pytest.raises(DataError, match=r"bad\.npz.*veg_kind"):
        load_terrain_classes(tmp_path / "bad.npz")


def _acc(tp, fp, fn, tn) -> BinaryAccumulator:
    return BinaryAccumulator(tp=tp, fp=fp, fn=fn, tn=tn)


def test_table_on_hand_made_counts():
    cells = np.array([5, 10, 4, 0, 2, 1, 1, 3])  # other, road, grass, low bush, high bush, rock, tree, slope
    gsat = MethodScores(_acc(8, 2, 2, 8), _acc(6, 0, 4, 10), np.array([0, 10, 2, 0, 0, 0, 1, 3]), _acc(3, 1, 1, 5))
    dem = MethodScores(_acc(0, 0, 0, 0), _acc(10, 10, 0, 0), cells.copy())
    d = DatasetScores("legged", ["02"], samples=3, class_cells=cells, gt_traversable=np.array([0, 9, 4, 0, 2, 0, 0, 1]),
                      methods={"gsat": gsat, "dem-trav": dem}, skipped={"lesta": "no LeSTA checkpoint"})
    header, rows = comparison_rows([d])
    assert header[:8] == ["dataset", "method", "P sem", "R sem", "F1 sem", "P GT", "R GT", "F1 GT"]
    assert header[8] == "F1 map" and header[9:] == list(TERRAIN_CLASSES)
    by = {r[1]: r for r in rows}
    assert list(by) == ["GSAT", "DEM-Trav", "LeSTA", "platform GT", "cells"]
    assert by["GSAT"][2:8] == ["0.800", "0.800", "0.800", "1.000", "0.600", "0.750"]
    assert by["GSAT"][8] == "0.750" and by["DEM-Trav"][8] == "–"  # fused map: P 3/4, R 3/4; DEM-Trav none
    assert by["GSAT"][9:] == ["100%", "50%", "–", "0%", "0%", "100%", "100%"]  # no low-bush cells: "–"
    assert by["DEM-Trav"][2:5] == ["–", "–", "–"] and by["DEM-Trav"][5:8] == ["0.500", "1.000", "0.667"]
    assert by["LeSTA"][2] == "skipped"
    assert by["platform GT"][9:] == ["90%", "100%", "–", "100%", "0%", "0%", "33%"]
    assert by["cells"][9:] == ["10", "4", "0", "2", "1", "1", "3"]
    text = comparison_table([d])
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    assert len(lines) == 2 + len(rows) and len({len(ln) for ln in lines}) == 1  # aligned columns
    assert "legged: LeSTA skipped: no LeSTA checkpoint" in text
    flat = comparison_flat([d])
    assert flat["legged_gsat_platform_recall"] == pytest.approx(0.6)
    assert flat["legged_gsat_map_f1"] == pytest.approx(0.75) and flat["legged_gsat_map_cells"] == 10
    assert flat["legged_dem-trav_semantic_f1"] is None  # no semantic cells
    assert flat["legged_gsat_slope_traversable"] == 1.0 and flat["legged_gt_slope_traversable"] == pytest.approx(1 / 3)
    assert flat["legged_low_bush_cells"] == 0 and flat["legged_gt_low_bush_traversable"] is None
    assert flat["legged_lesta_skipped"] == "no LeSTA checkpoint"
    json.dumps(flat, allow_nan=False)  # strict JSON


def test_score_fused_counts_common_cells_once():
    from gsat.bev import Grid
    from gsat.mapping import LocalMap

    g = Grid(0.0, 0.0, 1.0, 2, 3)
    nan = np.nan

    def lmap(trav, observed):
        t = np.array(trav, np.float32)
        return LocalMap(g, t, 1 - t, (t >= 0.5).astype(np.float32), np.zeros_like(t), np.array(observed, bool))

    gt = lmap([[1.0, 1.0, 0.0], [1.0, 0.0, nan]], [[1, 1, 1], [1, 1, 0]])
    a = lmap([[0.9, 0.2, 0.1], [0.8, 0.7, 0.9]], [[1, 1, 1], [1, 1, 1]])
    b = lmap([[0.6, 0.6, 0.6], [nan, 0.6, 0.6]], [[1, 1, 1], [0, 1, 1]])  # (1, 0) unseen: not scored for anyone
    acc = score_fused({"a": a, "b": b}, gt)
    # common cells: (0,0) T, (0,1) T, (0,2) F, (1,1) F; (1,0) unseen by b, (1,2) no truth
    ra, rb = acc["a"].result(), acc["b"].result()
    assert (ra["tp"], ra["fn"], ra["fp"], ra["tn"]) == (1, 1, 1, 1)
    assert (rb["tp"], rb["fn"], rb["fp"], rb["tn"]) == (2, 0, 2, 0)


def test_dataset_specs_from_named_options(tmp_path):
    specs = dataset_specs([f"wheeled={tmp_path}/w:02,03", f"legged={tmp_path}/l"], gsat=["wheeled=w.pt"],
                          lesta=["legged=l.pt"], preset=["legged=husky"])
    w, leg = specs
    assert (w.name, w.data, w.seqs, str(w.gsat), w.lesta) == ("wheeled", tmp_path / "w", ["02", "03"], "w.pt", None)
    assert (leg.seqs, str(leg.lesta), leg.preset, leg.gsat) == ([], "l.pt", "husky", None)
    with pytest.raises(ConfigError, match="--gsat tracked"):
        dataset_specs(["wheeled=w"], gsat=["tracked=x.pt"])
    with pytest.raises(ConfigError, match="NAME=VALUE"):
        dataset_specs(["wheeled"])
    with pytest.raises(ConfigError, match="at least one --data"):
        dataset_specs([])


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """A small simulated wheeled dataset (train 00, eval 01) with tiny GSAT and LeSTA models; a legged one (00)."""
    from gsat.baselines.lesta import LestaParams, samples_from_cache, save_lesta, train_lesta
    from gsat.bev import Grid
    from gsat.config import Config, apply_overrides
    from gsat.sim.drive import simulate
    from gsat.train import train

    root = tmp_path_factory.mktemp("compare")
    small = ["world.size=40"]
    simulate("trail", "wheeled", 1, 50, "00", root / "wheeled", route_seed=3, overrides=small, columns=512,
             progress=False)
    simulate("trail", "wheeled", 1, 24, "01", root / "wheeled", route_seed=4, overrides=small, columns=512,
             progress=False)
    simulate("trail", "legged", 1, 12, "00", root / "legged", route_seed=5, overrides=small, columns=512,
             progress=False)
    cfg = apply_overrides(Config(), [v for v in TINY if v != "--set"] + ["train.batch_size=4", "train.workers=0",
                                                                          "train.threads=1"])
    run = root / "run"
    train(root / "wheeled", ["00"], [], run, cfg, device="cpu", seed=0, epochs=1, progress=False)
    params = LestaParams(max_rounds=1, epochs_per_round=2)
    state, hist = train_lesta(samples_from_cache(run / "cache", ["00"]), Grid.centered(6.0, 6.0, 0.15), params,
                              seed=0)
    save_lesta(run / "lesta.pt", state, params, hist)
    return root, run


def test_cli_compare_end_to_end(tiny_runs, tmp_path, capsys):
    root, run = tiny_runs
    out = {k: tmp_path / f"cmp.{k}" for k in ("json", "md", "png")}
    code = main(["compare", "--data", f"wheeled={root / 'wheeled'}:01", "--data", f"legged={root / 'legged'}",
                 "--gsat", f"wheeled={run / 'best.pt'}", "--lesta", f"wheeled={run / 'lesta.pt'}",
                 "--cache", f"wheeled={tmp_path / 'cache_w'}", "--cache", f"legged={tmp_path / 'cache_l'}",
                 *[a for k, p in out.items() for a in (f"--{k}", str(p))], *TINY])
    printed = capsys.readouterr().out
    assert code == 0
    res = json.loads(out["json"].read_text())
    for gt in ("semantic", "platform"):  # the same cells for every method
        cells = {res[f"wheeled_{m}_{gt}_cells"] for m in ("gsat", "dem-trav", "lesta")}
        assert len(cells) == 1 and cells.pop() > 500
        assert all(0.0 <= res[f"wheeled_{m}_{gt}_f1"] <= 1.0 for m in ("gsat", "dem-trav", "lesta"))
    assert res["wheeled_samples"] > 0 and res["wheeled_sequences"] == "01" and res["legged_sequences"] == "00"
    names = [c.replace(" ", "_") for c in TERRAIN_CLASSES]
    assert sum(res[f"wheeled_{c}_cells"] for c in names) <= res["wheeled_dem-trav_platform_cells"]
    assert res["wheeled_road_cells"] > 0 and res["wheeled_gt_road_traversable"] > 0.5  # trails are drivable
    for c in names:  # shares are fractions wherever a class was seen
        if res[f"legged_{c}_cells"]:
            assert 0.0 <= res[f"legged_dem-trav_{c}_traversable"] <= 1.0
    if res["wheeled_tree_cells"]:
        assert res["wheeled_gt_tree_traversable"] == 0.0
    assert "GSAT skipped" in printed and "--gsat legged=" in printed and "--lesta legged=" in printed
    assert "legged_gsat_skipped" in res and "legged_gsat_platform_f1" not in res
    for method in ("GSAT", "DEM-Trav", "LeSTA", "platform GT"):
        assert f"| wheeled | {method}" in printed
    assert out["md"].read_text().count("| legged") == 5
    assert out["png"].stat().st_size > 20_000


def test_cli_compare_errors_name_the_problem(tiny_runs, tmp_path, capsys):
    root, run = tiny_runs
    assert main(["compare", "--data", f"wheeled={root / 'wheeled'}:01", "--gsat", f"wheeled={tmp_path / 'no.pt'}",
                 "--cache", f"wheeled={tmp_path / 'c'}", *TINY]) == 2
    assert "no.pt" in capsys.readouterr().err
    assert main(["compare", "--data", f"wheeled={tmp_path / 'nowhere'}"]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert main(["compare", "--data", f"tracked={root / 'wheeled'}:01", "--cache", f"tracked={tmp_path / 'c'}",
                 *TINY]) == 2
    assert "DEM-Trav preset" in capsys.readouterr().err
