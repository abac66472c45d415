"""Folder layouts: round trips, layout detection, KITTI calibration, sidecar, bad inputs."""

import numpy as np
import pytest

from gsat.data.frame import DataError, Frame
from gsat.data.kitti import (
    KittiSequence,
    SequenceWriter,
    list_sequences,
    open_sequence,
    read_labels,
    read_scan,
    velocities_from_poses,
    write_sequence,
)


def _frames(n=4, seed=0, with_vel=True):
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        pts = rng.normal(size=(64, 4)).astype(np.float32)
        pts[::7, :3] = 0.0  # organized no-returns
        pts[3, 0] = np.nan
        pose = np.eye(4)
        pose[:3, 3] = [0.5 * i, 0.1 * i, 0.0]
        labels = rng.integers(0, 40, size=64).astype(np.uint32) | (np.uint32(5) << 16)
        cmd = np.array([0.5, 0.0, 0.1]) if with_vel else None
        meas = np.array([0.45, 0.01, 0.1]) if with_vel else None
        frames.append(Frame(points=pts, pose=pose, stamp=10.0 + 0.1 * i, labels=labels, cmd_vel=cmd, meas_vel=meas))
    return frames


@pytest.mark.parametrize("layout", ["rellis", "kitti"])
def test_round_trip(tmp_path, layout):
    frames = _frames()
    root = tmp_path / ("sequences" if layout == "kitti" else "")
    write_sequence(root / "03", frames, layout=layout)
    seq = open_sequence(tmp_path, "3")
    assert seq.layout == layout and len(seq) == 4 and seq.name == "03"
    assert list_sequences(tmp_path) == ["03"]
    for i, frame in enumerate(frames):
        got = seq[i]
        keep = np.isfinite(frame.points[:, :3]).all(1) & ~(frame.points[:, :3] == 0).all(1)
        np.testing.assert_array_equal(got.points, frame.points[keep])
        np.testing.assert_array_equal(got.labels, frame.labels[keep])
        np.testing.assert_allclose(got.pose, frame.pose, atol=1e-9)
        assert got.stamp == pytest.approx(frame.stamp)
        np.testing.assert_allclose(got.cmd_vel, frame.cmd_vel)
        np.testing.assert_allclose(got.meas_vel, frame.meas_vel)
        assert got.semantic.dtype == np.uint16 and (got.semantic < 40).all()
    assert seq[-1].index == 3
    with pytest.raises(IndexError):
        seq[4]


def test_scan_is_memory_mapped(tmp_path):
    write_sequence(tmp_path / "00", _frames(1))
    seq = KittiSequence(tmp_path, "00")
    assert isinstance(seq.raw_points(0), np.memmap)


def test_measured_velocity_derived_from_poses(tmp_path):
    frames = _frames(6, with_vel=True)
    for f in frames:
        f.meas_vel = None  # sidecar holds NaN: derived from poses and times
    write_sequence(tmp_path / "00", frames)
    seq = open_sequence(tmp_path, "00")
    np.testing.assert_allclose(seq.meas_vel[:, 0], 5.0, atol=1e-6)  # 0.5 m per 0.1 s
    np.testing.assert_allclose(seq.meas_vel[:, 1], 1.0, atol=1e-6)


def test_velocities_from_poses_body_frame():
    t = np.arange(5) * 0.1
    poses = np.tile(np.eye(4), (5, 1, 1))
    yaw = np.pi / 2
    poses[:, :2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    poses[:, 1, 3] = t * 2.0  # moving +y in the world = forward for a robot facing +y
    vel = velocities_from_poses(poses, t)
    np.testing.assert_allclose(vel, np.tile([2.0, 0.0, 0.0], (5, 1)), atol=1e-9)


def test_kitti_calibration_applied(tmp_path):
    write_sequence(tmp_path / "sequences" / "00", _frames(2), layout="kitti")
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]  # LiDAR -> camera axes
    tr[:3, 3] = [0.1, -0.2, 0.3]
    cam_pose = np.eye(4)
    cam_pose[:3, 3] = [1.0, 2.0, 3.0]
    seq_dir = tmp_path / "sequences" / "00"
    (seq_dir / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: " + " ".join(map(str, tr[:3].ravel())) + "\n")
    (seq_dir / "poses.txt").write_text(("".join(f"{v} " for v in cam_pose[:3].ravel()) + "\n") * 2)
    seq = open_sequence(tmp_path, "00")
    np.testing.assert_allclose(seq.poses[0], np.linalg.inv(tr) @ cam_pose @ tr)


def test_missing_times_assumes_10hz(tmp_path):
    write_sequence(tmp_path / "00", _frames(3, with_vel=False))
    (tmp_path / "00" / "times.txt").unlink()
    seq = open_sequence(tmp_path, "00")
    np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2])
    assert seq.cmd_vel is None and seq[0].cmd_vel is None


def test_bad_bin_size_names_file(tmp_path):
    path = tmp_path / "bad.bin"
    path.write_bytes(b"\0" * 18)
    with pytest.raises(DataError, match=r"bad.bin.*not a multiple of 16"):
        read_scan(path)


def test_label_count_mismatch_names_file(tmp_path):
    path = tmp_path / "x.label"
    np.zeros(5, np.uint32).tofile(path)
    with pytest.raises(DataError, match=r"x.label: 5 labels but the scan has 6 points"):
        read_labels(path, 6)
    write_sequence(tmp_path / "00", _frames(2))
    np.zeros(3, np.uint32).tofile(tmp_path / "00" / "os1_cloud_node_semantickitti_label_id" / "000001.label")
    with pytest.raises(DataError, match="000001.label: 3 labels"):
        open_sequence(tmp_path, "00")[1]


def test_fewer_poses_than_scans(tmp_path):
    write_sequence(tmp_path / "00", _frames(3))
    poses = tmp_path / "00" / "poses.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(DataError, match=r"poses.txt: 2 poses for 3 scans"):
        open_sequence(tmp_path, "00")


def test_malformed_pose_row(tmp_path):
    write_sequence(tmp_path / "00", _frames(2))
    (tmp_path / "00" / "poses.txt").write_text("1 0 0\n")
    with pytest.raises(DataError, match=r"poses.txt:1: expected 12 numbers"):
        open_sequence(tmp_path, "00")


def test_missing_sequence(tmp_path):
    with pytest.raises(DataError, match="no sequence '07'"):
        open_sequence(tmp_path, "07")


def test_writer_is_atomic_and_leaves_no_temporaries(tmp_path):
    with SequenceWriter(tmp_path / "00") as w:
        for f in _frames(2):
            w.add(f)
    leftovers = [p for p in (tmp_path / "00").rglob("*") if p.name.startswith(".")]
    assert leftovers == []


def test_real_rellis_scan(rellis_scan):
    bin_path, label_path = rellis_scan
    raw = read_scan(bin_path)
    assert raw.shape == (131072, 4)
    labels = read_labels(label_path, len(raw))
    zero = (raw[:, :3] == 0).all(1)
    assert (labels[zero] & 0xFFFF == 0).all()  # no-returns carry void
