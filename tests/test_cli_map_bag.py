"""CLI: `gsat map --bag` maps a simulated ROS 1 / ROS 2 bag like `gsat map --data` maps its folder copy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gsat.cli import main
from gsat.data.dataset import synthetic_drive
from gsat.data.maps import load_map_npz
from gsat.data.rosbag import BagWriter, _Reader, make_pointcloud2
from gsat.sim import simulate
from gsat.sim.bag import CLOUD_TOPIC

SMALL = ["world.size=40"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A tiny trained checkpoint and a 5-scan simulated sequence written as a folder, a ROS 1 and a ROS 2 bag."""
    root = tmp_path_factory.mktemp("mapbag")
    synthetic_drive(root / "syn", "00", frames=10, points=2500, seed=1)
    common = ["--set", "grid.length_x=6", "--set", "grid.length_y=6", "--set", "train.batch_size=4",
              "--set", "train.workers=0", "--set", "evaluation.length_x=6", "--set", "evaluation.length_y=6"]
    assert main(["train", "--data", str(root / "syn"), "--train-seqs", "00", "--val-seqs", "00", "--out",
                 str(root / "run"), "--epochs", "1", *common]) == 0
    bags = {"ros1": root / "drive.bag", "ros2": root / "drive_mcap"}
    for name, bag in bags.items():
        simulate("park", "wheeled", 0, 5, "00", root / f"sim_{name}", lidar="os1-32", bag=bag, overrides=SMALL,
                 progress=False)
    return root, root / "run" / "best.pt", bags


def _map(ckpt, out, *source) -> dict:
    assert main(["map", "--checkpoint", str(ckpt), *source, "--out", str(out), "--range", "4",
                 "--json", str(out) + ".json"]) == 0
    return json.loads(open(str(out) + ".json").read())


def _grid_stamps(bag) -> list[int]:
    with _Reader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/gsat/occupancy_grid"]
        stamps = [reader.deserialize(raw, c.msgtype).header.stamp for c, _, raw in reader.messages(connections=conns)]
    return [int(t.sec) * 10**9 + int(t.nanosec) for t in stamps]


@pytest.mark.parametrize("kind", ["ros1", "ros2"])
def test_map_bag_equals_map_of_the_folder(recorded, kind):
    root, ckpt, bags = recorded
    folder = _map(ckpt, root / f"m_folder_{kind}", "--data", str(root / f"sim_{kind}"), "--seq", "00")
    from_bag = _map(ckpt, root / f"m_bag_{kind}", "--bag", str(bags[kind]))
    assert from_bag["scans"] == folder["scans"] == 5 and from_bag["world_grid"] == folder["world_grid"]
    assert from_bag["cloud_topic"] == CLOUD_TOPIC and from_bag["pose_source"] == "odometry"
    a, _ = load_map_npz(root / f"m_folder_{kind}" / "world.npz")
    b, _ = load_map_npz(root / f"m_bag_{kind}" / "world.npz")
    assert a.grid == b.grid and a.observed.sum() > 100
    np.testing.assert_array_equal(a.observed, b.observed)  # identical cells
    np.testing.assert_array_equal(a.normal, b.normal)
    # The bag's poses go through odometry (base) + /tf_static (sensor): ~1e-9 off the folder's, which flips
    # the last float32 bit of a few levelled points; point order differs too (pillarize ignores it).
    np.testing.assert_allclose(b.elevation, a.elevation, atol=1e-5, equal_nan=True)
    np.testing.assert_allclose(b.traversability, a.traversability, atol=1e-2, equal_nan=True)
    # d / r reaches 10-15 far outside the sphere, where those float32 bits move it by up to ~0.5 %.
    np.testing.assert_allclose(b.anomaly, a.anomaly, rtol=1e-2, atol=5e-2, equal_nan=True)
    # Output bag stamped like the input scans (exact header stamps [ns]).
    out_bag = root / f"m_bag_{kind}" / "maps"
    in_stamps = [int(round(t * 1e9)) for t in np.loadtxt(root / f"sim_{kind}" / "00" / "times.txt", ndmin=1)]
    assert _grid_stamps(out_bag) == in_stamps  # one local map per scan


def test_map_bag_every_and_explicit_topics(recorded):
    root, ckpt, bags = recorded
    out = _map(ckpt, root / "m_every", "--bag", str(bags["ros2"]), "--every", "2", "--cloud-topic", CLOUD_TOPIC,
               "--tf-parent", "odom")
    assert out["scans"] == 3 and out["pose_source"] == "tf" and out["odom_topic"] is None


def test_map_source_errors_name_the_bag_and_the_problem(recorded, tmp_path, capsys):
    root, ckpt, bags = recorded
    base = ["map", "--checkpoint", str(ckpt), "--range", "4"]
    assert main([*base, "--bag", str(bags["ros1"]), "--cloud-topic", "/nope", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert str(bags["ros1"]) in err and "'/nope'" in err and CLOUD_TOPIC in err  # lists the topics present
    assert main([*base, "--bag", str(bags["ros1"]), "--data", str(root), "--seq", "00", "--out", str(tmp_path)]) == 2
    assert "not both" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "b")]) == 2
    assert "--bag BAG" in capsys.readouterr().err
    assert main([*base, "--bag", str(tmp_path / "missing.bag"), "--out", str(tmp_path / "c")]) == 2
    assert "missing.bag: bag not found" in capsys.readouterr().err
    clouds_only = tmp_path / "clouds_only.bag"  # no odometry, no TF: nothing to pose the scans with
    with BagWriter(clouds_only, version=1) as writer:
        for k in range(2):
            pts = np.random.default_rng(k).uniform(-3, 3, (50, 4)).astype(np.float32)
            writer.write("/points", make_pointcloud2(pts, writer.typestore, stamp_ns=10**9 * (k + 1)), 10**9 * (k + 1))
    assert main([*base, "--bag", str(clouds_only), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert str(clouds_only) in err and "no poses" in err and "--tf-parent" in err
