"""CLI: train a tiny model, then map a sequence (torch and ONNX) and export it."""

import json

import numpy as np

from gsat.cli import main
from gsat.data.dataset import synthetic_drive
from gsat.data.maps import load_map_npz


def test_map_and_export_cli(tmp_path):
    data = tmp_path / "data"
    synthetic_drive(data, "00", frames=10, points=2500, seed=1)
    run = tmp_path / "run"
    common = ["--set", "grid.length_x=6", "--set", "grid.length_y=6", "--set", "train.batch_size=4",
              "--set", "train.workers=0", "--set", "evaluation.length_x=6", "--set", "evaluation.length_y=6"]
    assert main(["train", "--data", str(data), "--train-seqs", "00", "--val-seqs", "00", "--out", str(run),
                 "--epochs", "1", *common]) == 0
    out = tmp_path / "maps"
    assert main(["map", "--checkpoint", str(run / "best.pt"), "--data", str(data), "--seq", "00", "--out", str(out),
                 "--range", "4", "--json", str(tmp_path / "m.json")]) == 0
    summary = json.loads((tmp_path / "m.json").read_text())
    assert summary["scans"] == 10 and summary["observed_cells"] > 100
    world, _ = load_map_npz(out / "world.npz")
    assert np.isfinite(world.traversability[world.observed]).all()
    assert (out / "world_nav2.yaml").read_text().count("mode: raw") == 1 and (out / "maps" / "metadata.yaml").is_file()
    # an ensemble of a model with itself is the model
    out_ens = tmp_path / "maps_ens"
    ens = f"{run / 'best.pt'},{run / 'best.pt'}"
    assert main(["map", "--checkpoint", ens, "--data", str(data), "--seq", "00", "--out", str(out_ens),
                 "--range", "4"]) == 0
    world_ens, _ = load_map_npz(out_ens / "world.npz")
    np.testing.assert_allclose(world_ens.traversability, world.traversability, atol=1e-6, equal_nan=True)
    assert main(["map", "--backend", "onnx", "--checkpoint", ens, "--data", str(data), "--seq", "00",
                 "--out", str(tmp_path / "no"), "--range", "4"]) != 0  # ONNX takes one model
    onnx = tmp_path / "g.onnx"
    assert main(["export", "--checkpoint", str(run / "best.pt"), "--out", str(onnx), "--range", "4"]) == 0
    out2 = tmp_path / "maps_onnx"
    assert main(["map", "--backend", "onnx", "--onnx", str(onnx), "--data", str(data), "--seq", "00",
                 "--out", str(out2), "--range", "4"]) == 0
    world2, _ = load_map_npz(out2 / "world.npz")
    np.testing.assert_allclose(world2.traversability, world.traversability, atol=1e-3, equal_nan=True)
