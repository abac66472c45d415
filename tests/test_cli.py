"""The command line: version, help, config dump, inspect on the real scan, clear errors."""

import json

import numpy as np
import pytest
import yaml

from gsat.cli import main


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and "gsat" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "examples:" in capsys.readouterr().out


def test_config_dump_applies_set(capsys):
    assert main(["config", "dump", "--set", "train.epochs=3"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["train"]["epochs"] == 3 and cfg["loss"]["lambda_reg"] == 20.0


def test_unknown_config_key_is_a_clear_error(capsys, tmp_path):
    assert main(["config", "dump", "--set", "train.epoch=3"]) == 2
    assert "unknown key 'epoch'" in capsys.readouterr().err
    bad = tmp_path / "c.yaml"
    bad.write_text("grid: {size: 3}\n")
    assert main(["config", "dump", "--config", str(bad)]) == 2
    assert "c.yaml" in capsys.readouterr().err


def test_inspect_bad_bin(tmp_path, capsys):
    path = tmp_path / "odd.bin"
    path.write_bytes(b"\0" * 20)
    assert main(["inspect", str(path)]) == 2
    assert "odd.bin" in capsys.readouterr().err


def test_inspect_real_scan(rellis_scan, tmp_path, capsys):
    bin_path, label_path = rellis_scan
    out = tmp_path / "o"
    code = main(["inspect", str(bin_path), "--labels", str(label_path), "--npz", str(out / "bev.npz"),
                 "--png", str(out / "bev.png"), "--json", str(out / "s.json")])
    assert code == 0
    stats = json.loads((out / "s.json").read_text())
    assert stats["points"] == 77708 and stats["returns"] == 77708  # 131072 minus no-returns
    assert set(stats["points_per_class"]) == {"void", "grass", "tree", "person", "fence", "bush", "concrete",
                                              "puddle", "mud"}
    with np.load(out / "bev.npz") as z:
        label, count = z["label"], z["count"]
    assert label.shape == (80, 80) and label.dtype == np.uint8 and count.dtype == np.int32
    assert count.sum() == stats["points_in_grid"]
    assert stats["cells_per_label"]["anomalous"] == int((label == 2).sum()) > 100
    assert stats["cells_per_label"]["normal"] > 1000
    assert (out / "bev.png").stat().st_size > 10_000
    # every cell holding a tree point is anomalous; a 24 m grid is 160 x 160
    assert main(["inspect", str(bin_path), "--labels", str(label_path), "--range", "24",
                 "--npz", str(out / "b24.npz")]) == 0
    with np.load(out / "b24.npz") as z:
        assert z["label"].shape == (160, 160)


def test_demo_inspects_scan(rellis_scan, tmp_path):
    assert main(["demo", "--out", str(tmp_path / "demo"), "--inspect-only"]) == 0
    assert (tmp_path / "demo" / "scan_bev.png").is_file()
