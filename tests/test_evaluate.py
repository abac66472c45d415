"""Evaluation: hand-made predictions and grids, the platform raster in world coordinates, CLI train + evaluate."""

import json
import math

import numpy as np
import pytest
import torch

from gsat.bev import Grid
from gsat.cli import main
from gsat.config import ConfigError
from gsat.data.dataset import synthetic_drive
from gsat.data.frame import DataError
from gsat.data.kitti import KittiSequence
from gsat.evaluate import (
    Window,
    add_platform,
    add_semantic,
    checkpoint_config,
    dense,
    eval_window,
    load_platform_truth,
    platform_labels,
    result_with_rates,
    sample_raster,
    window_world_xy,
)
from gsat.metrics import BinaryAccumulator

TINY = ["--set", "grid.length_x=6", "--set", "grid.length_y=6", "--set", "train.batch_size=4", "--set",
        "train.workers=0", "--set", "train.threads=1", "--set", "evaluation.length_x=6", "--set",
        "evaluation.length_y=6"]


def test_eval_window_is_the_papers_crop_of_a_larger_grid():
    w = eval_window(Grid.centered(24, 24, 0.15), 12, 12, 0.15)
    assert (w.grid.nx, w.grid.ny) == (80, 80) and (w.sx, w.sy) == (slice(40, 120), slice(40, 120))
    assert w.grid.x_min == pytest.approx(-6.0)
    with pytest.raises(ConfigError, match="resolution"):
        eval_window(Grid.centered(24, 24, 0.15), 12, 12, 0.2)
    with pytest.raises(ConfigError, match="does not fit"):
        eval_window(Grid.centered(6, 6, 0.15), 12, 12, 0.15)
    whole = eval_window(Grid.centered(6, 6, 0.15), 12, 12, 0.15, strict=False)
    assert (whole.sx, whole.sy) == (slice(0, 40), slice(0, 40))


def test_semantic_scoring_on_hand_made_grids():
    # one scan, 4 x 4 grid, 2 x 2 window in the middle; d <= r = 1 predicts normal
    window = Window(Grid.centered(2, 2, 1.0), slice(1, 3), slice(1, 3))
    d = np.full((1, 4, 4), np.nan, np.float32)
    d[0, 1:3, 1:3] = [[0.5, 2.0], [0.9, np.nan]]  # (2, 2) NaN: no points there
    d[0, 0, 0] = 0.1  # outside the window: ignored
    labels = np.zeros((1, 4, 4), np.uint8)
    labels[0, 1:3, 1:3] = [[1, 1], [2, 1]]  # normal, normal / anomalous, normal
    labels[0, 0, 0] = 1
    acc = BinaryAccumulator()
    add_semantic(acc, d, 1.0, labels, window)
    res = result_with_rates(acc)
    # cell (1,1): normal predicted normal (tp); (1,2): normal predicted anomalous (fn); (2,1): anomalous
    # predicted normal (fp); (2,2): no prediction, excluded
    assert (res["tp"], res["fn"], res["fp"], res["tn"], res["cells"]) == (1, 1, 1, 0, 3)
    assert res["precision"] == 0.5 and res["recall"] == 0.5 and res["f1"] == 0.5
    assert res["auroc"] == 0.5  # anomaly score d/r: the anomalous 0.9 ranks above the normal 0.5, below 2.0
    assert res["normal_cells"] == 2 and res["anomalous_cells"] == 1 and res["anomalous_recall"] == 0.0


def test_dense_places_cell_values():
    cells = torch.tensor([[0, 1, 2], [1, 0, 0]])
    out = dense(torch.tensor([3.0, 4.0]), cells, (2, 3, 3))
    assert out[0, 1, 2] == 3.0 and out[1, 0, 0] == 4.0 and np.isnan(out).sum() == 16


def test_platform_raster_sampled_at_world_cell_centres():
    origin, res = np.array([10.0, 20.0]), 0.5
    raster = np.zeros((40, 40), np.float32)
    raster[:, 20:] = 1.0  # traversable where world y >= 30 m
    pose = np.eye(4)
    c, s = math.cos(math.pi / 2), math.sin(math.pi / 2)  # sensor at (20, 30) facing +y
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:2, 3] = [20.0, 30.0]
    grid = Grid.centered(4, 4, 1.0)
    xy = window_world_xy(grid, pose)
    # cell centre (x, y) = (1.5, -0.5) levelled -> world (20 + 0.5, 30 + 1.5)
    np.testing.assert_allclose(xy[3, 1], [20.5, 31.5], atol=1e-12)
    lab = platform_labels(raster, origin, res, pose, grid)
    # levelled +x is world +y: cells ahead (x > 0) are traversable, behind are not
    assert (lab[2:] == 1).all() and (lab[:2] == 2).all()
    far = pose.copy()
    far[:2, 3] = [-100.0, 0.0]
    assert (platform_labels(raster, origin, res, far, grid) == 0).all()  # outside the raster: unknown
    assert np.isnan(sample_raster(raster, origin, res, np.array([[0.0, 0.0]])))[0]


def test_platform_scoring_thresholds_tau():
    window = Window(Grid.centered(2, 1, 1.0), slice(0, 2), slice(0, 1))
    tau = np.array([[[0.9], [0.2]]], np.float32)  # (1, 2, 1)
    truth = np.array([[[1], [1]]], np.uint8)
    acc = BinaryAccumulator()
    add_platform(acc, tau, truth, window, 0.5)
    assert (acc.tp, acc.fn, acc.fp) == (1, 1, 0)


def test_checkpoint_config_applies_overrides():
    cfg = checkpoint_config({"grid": {"length_x": 6.0}, "train": {"epochs": 3}}, None, ["evaluation.length_x=4"])
    assert cfg.grid.length_x == 6.0 and cfg.train.epochs == 3 and cfg.evaluation.length_x == 4.0


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A folder dataset (two sequences), trained for two epochs through the CLI."""
    root = tmp_path_factory.mktemp("cli")
    data = root / "data"
    synthetic_drive(data, "00", frames=12, points=2000, extent=5.0, seed=0)
    synthetic_drive(data, "01", frames=6, points=2000, extent=5.0, seed=1, heading=-0.4)
    run = root / "run"
    code = main(["train", "--data", str(data), "--train-seqs", "00", "--val-seqs", "01", "--out", str(run),
                 "--epochs", "2", "--device", "cpu", "--seed", "3", "--set", "train.average_epochs=2",
                 "--json", str(root / "train.json"), *TINY])
    assert code == 0
    assert json.loads((root / "train.json").read_text())["average_averaged_epochs"] == [0, 1]
    return data, run


def test_cli_train_then_evaluate(trained, tmp_path, capsys):
    data, run = trained
    assert (run / "cache" / "00" / "index.json").is_file() and (run / "curves.png").stat().st_size > 10_000
    out = tmp_path / "eval.json"
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(run / "best.pt"), "--data", str(data), "--seqs", "01",
                 "--json", str(out), *TINY[-4:]]) == 0
    res = json.loads(out.read_text())
    for key in ("precision", "recall", "f1", "auroc", "cells"):
        assert key in res
    assert res["cells"] > 1000 and res["samples"] == 6 and res["gt"] == "semantic"
    assert res["tp"] + res["fp"] + res["fn"] + res["tn"] == res["cells"]
    assert res["class_object_cells"] > 0 and res["class_dirt_cells"] > 0  # per-class breakdown
    assert json.loads(capsys.readouterr().out)["f1"] == res["f1"]
    assert main(["evaluate", "--checkpoint", str(run / "average.pt"), "--data", str(data), "--seqs", "01",
                 "--json", str(out), *TINY[-4:]]) == 0  # the averaged weights evaluate like any checkpoint
    assert json.loads(out.read_text())["cells"] == res["cells"]


def test_evaluate_an_ensemble_of_checkpoints(trained, tmp_path):
    import torch

    from gsat.evaluate import evaluate

    data, run = trained
    one = evaluate(run / "best.pt", data, ["01"], overrides=TINY[-4:][1::2], progress=False)
    twice = evaluate(f"{run / 'best.pt'},{run / 'best.pt'}", data, ["01"], overrides=TINY[-4:][1::2], progress=False)
    assert twice["members"] == 2 and one["members"] == 1 and twice["radius"] == 1.0
    for key in ("precision", "recall", "f1", "auroc", "cells"):  # a model with itself is the model
        assert twice[key] == pytest.approx(one[key], abs=1e-9), key
    pair = evaluate(f"{run / 'best.pt'},{run / 'average.pt'}", data, ["01"], gt="semantic",
                    overrides=TINY[-4:][1::2], progress=False)
    assert pair["cells"] == one["cells"] and 0.0 <= pair["f1"] <= 1.0
    ckpt = torch.load(run / "best.pt", weights_only=False)
    ckpt["config"]["model"]["permeability"] = True  # another input column: not the same pillars
    torch.save(ckpt, tmp_path / "other.pt")
    with pytest.raises(DataError, match="pillarizes differently"):
        evaluate(f"{run / 'best.pt'},{tmp_path / 'other.pt'}", data, ["01"], progress=False)


def test_cli_evaluate_platform_ground_truth(trained, tmp_path):
    data, run = trained
    with pytest.raises(DataError, match="world.npz"):
        load_platform_truth(data / "01")
    # a hand-made world: traversable everywhere except a 2 m band left of the drive (world y in [1, 3])
    raster = np.ones((200, 200), np.float32)
    raster[:, 110:130] = 0.0
    np.savez(data / "01" / "world.npz", origin=np.array([-10.0, -10.0]), resolution=np.array(0.1),
             gt_wheeled=raster, gt_legged=raster)
    with pytest.raises(DataError, match="--platform"):
        load_platform_truth(data / "01")
    out = tmp_path / "p.json"
    assert main(["evaluate", "--checkpoint", str(run / "last.pt"), "--data", str(run / "cache"), "--seqs", "01",
                 "--gt", "platform", "--platform", "legged", "--json", str(out), *TINY[-4:]]) == 0
    res = json.loads(out.read_text())
    assert res["gt"] == "platform" and res["platform"] == "legged" and res["cells"] > 1000
    assert 0 < res["anomalous_cells"] < res["normal_cells"]
    # as `gsat simulate` writes it: the recorded platform and the true poses (here shifted 50 m off the raster)
    true = KittiSequence(data / "01").poses.copy()
    true[:, 0, 3] += 50.0
    np.savez(data / "01" / "world.npz", origin=np.array([-10.0, -10.0]), resolution=np.array(0.1),
             gt_wheeled=raster, gt_legged=raster, meta_platform=np.array("wheeled"), traj_true_poses=true)
    truth = load_platform_truth(data / "01")
    assert truth.platform == "wheeled" and np.array_equal(truth.poses, true)
    assert main(["evaluate", "--checkpoint", str(run / "last.pt"), "--data", str(run / "cache"), "--seqs", "01",
                 "--gt", "platform", "--json", str(out), *TINY[-4:]]) == 0
    assert json.loads(out.read_text())["cells"] == 0  # every cell off the raster: unknown


def test_cli_errors_name_the_problem(tmp_path, capsys):
    assert main(["evaluate", "--checkpoint", str(tmp_path / "none.pt"), "--data", str(tmp_path), "--seqs", "0"]) == 2
    assert "none.pt" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "nowhere"), "--train-seqs", "00", "--out", str(tmp_path / "r"),
                 "--device", "cpu"]) == 2
    assert "nowhere" in capsys.readouterr().err
