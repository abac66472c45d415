"""Bags written with rosbags (ROS1, ROS2 mcap and sqlite3) read back: points, interpolated poses, commands."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gsat.data.frame import DataError
from gsat.data.kitti import open_sequence
from gsat.data.rosbag import (
    GRID_MAP,
    GRID_MAP_INFO,
    TF_MESSAGE,
    BagWriter,
    PoseTrack,
    convert_bags,
    decode_pointcloud2,
    get_typestore,
    make_odometry,
    make_pointcloud2,
    make_tf_message,
    make_transform_stamped,
    make_twist,
    make_twist_stamped,
    pointcloud2_to_xyzi,
    read_bag,
    register_types,
)

NS = 1_000_000_000
T0 = 1_700_000_000 * NS  # bag epoch [ns], realistic so that float-seconds precision matters
CLOUD, ODOM, CMD = "/os_cloud_node/points", "/odom", "/cmd_vel"
V_WORLD = np.array([1.0, 0.3, 0.05])  # [m/s] constant world-frame velocity of base_link
YAW0, YAW_RATE = 0.2, 0.4  # [rad], [rad/s]
ODOM_GAP = (0.40, 0.62)  # [s] no odometry strictly inside this interval
CLOUD_T = np.round(-0.07 + 0.1 * np.arange(12), 9)  # [s] cloud header stamps; first and last outside odom
CMD_T = np.round(0.05 * np.arange(7), 9)  # [s] commands 0.0 .. 0.3
MAX_CMD_AGE = 0.2  # [s]
H, W = 2, 8


def se3(yaw: float, xyz) -> np.ndarray:
    """4x4 rotation about z by yaw [rad] plus translation xyz [m]."""
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    t[:3, 3] = xyz
    return t


SENSOR_IN_BASE = se3(0.05, [0.2, -0.1, 0.5])  # base_link <- os_sensor
MAP_ODOM = se3(0.3, [5.0, -2.0, 0.1])  # map <- odom


def true_base_pose(t: float) -> np.ndarray:
    """Analytic map <- base_link at t [s]: constant world velocity and constant yaw rate."""
    return se3(YAW0 + YAW_RATE * t, np.array([1.0, 2.0, 0.0]) + V_WORLD * t)


def body_velocity(t: float) -> np.ndarray:
    """[vx, vy, wz] of base_link in its own frame at t [s]."""
    yaw = YAW0 + YAW_RATE * t
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * V_WORLD[0] + s * V_WORLD[1], -s * V_WORLD[0] + c * V_WORLD[1], YAW_RATE])


def ouster_cloud(i: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Organized 2x8 scan (16, 4) with two NaN and two (0, 0, 0) no-returns, plus Ouster extra fields."""
    rng = np.random.default_rng(i)
    pts = rng.uniform(-10, 10, size=(H * W, 4)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, 1000, H * W)
    pts[[1, 9], :3] = np.nan
    pts[[4, 14], :3] = 0.0
    extras = {
        "t": (np.arange(H * W) * 1000).astype(np.uint32),
        "reflectivity": rng.integers(0, 65535, H * W).astype(np.uint16),
        "ring": np.repeat(np.arange(H), W).astype(np.uint16),
        "ambient": rng.integers(0, 65535, H * W).astype(np.uint16),
        "range": rng.integers(0, 2**31, H * W).astype(np.uint32),
    }
    return pts, extras


def real_returns(pts: np.ndarray) -> np.ndarray:
    """The points that a reader must deliver: finite and not (0, 0, 0)."""
    keep = np.isfinite(pts[:, :3]).all(axis=1) & ~(pts[:, :3] == 0).all(axis=1)
    return pts[keep]


def ns(t: float) -> int:
    """Bag time [ns] of a relative time t [s]."""
    return T0 + round(t * NS)


def write_bag(
    path: Path,
    version: int,
    storage: str = "mcap",
    *,
    tf: bool = True,
    tf_static: bool = True,
    duplicate_cloud: bool = False,
) -> Path:
    """A bag with clouds (10 Hz), odometry (50 Hz, with a gap), commands and optionally /tf + /tf_static."""
    with BagWriter(path, version=version, storage=storage) as bag:
        ts = bag.typestore
        if tf_static:
            st = make_transform_stamped(ts, ns(-0.2), "base_link", "os_sensor", SENSOR_IN_BASE)
            bag.write("/tf_static", make_tf_message(ts, [st]), ns(-0.2))
        for t in np.round(np.arange(0.0, 1.0 + 1e-9, 0.02), 9):
            if ODOM_GAP[0] < t < ODOM_GAP[1]:
                continue
            pose = true_base_pose(t)
            bag.write(ODOM, make_odometry(ts, ns(t), "map", "base_link", pose, body_velocity(t)), ns(t))
            if tf:
                odom_base = np.linalg.inv(MAP_ODOM) @ pose
                tr = make_transform_stamped(ts, ns(t), "odom", "base_link", odom_base)
                bag.write("/tf", make_tf_message(ts, [tr]), ns(t))
        if tf:
            for t in np.round(np.arange(-0.2, 1.2 + 1e-9, 0.1), 9):
                tr = make_transform_stamped(ts, ns(t), "map", "odom", MAP_ODOM)
                bag.write("/tf", make_tf_message(ts, [tr]), ns(t))
        for k, t in enumerate(CMD_T):
            vel = [0.1 * (k + 1), 0.0, 0.01 * (k + 1)]
            if version == 1:  # plain Twist: stamped by the bag's receive time
                bag.write(CMD, make_twist(ts, vel), ns(t))
            else:  # header stamp used; received 40 ms later (would pick older commands if used)
                bag.write(CMD, make_twist_stamped(ts, ns(t), "base_link", vel), ns(t) + 40_000_000)
        cloud_t = list(CLOUD_T) + ([CLOUD_T[3]] if duplicate_cloud else [])
        for i, t in enumerate(cloud_t):
            pts, extras = ouster_cloud(i)
            msg = make_pointcloud2(pts, ts, frame_id="os_sensor", stamp_ns=ns(t), fields=extras, organized=(H, W))
            bag.write(CLOUD, msg, ns(t) + 20_000_000)  # received 20 ms after the scan stamp
    return path


def expected_cmd(t: float) -> np.ndarray:
    """Command active at t [s]: latest at or before t, zero when older than MAX_CMD_AGE or none yet."""
    k = np.searchsorted(np.round(CMD_T * NS), round(t * NS), side="right") - 1
    if k < 0 or t - CMD_T[k] > MAX_CMD_AGE + 1e-12:
        return np.zeros(3)
    return np.array([0.1 * (k + 1), 0.0, 0.01 * (k + 1)])


BAG_KINDS = [(1, "mcap", "ros1.bag"), (2, "mcap", "ros2_mcap"), (2, "sqlite3", "ros2_sqlite")]


@pytest.fixture(scope="module", params=BAG_KINDS, ids=[k[2] for k in BAG_KINDS])
def bag(request, tmp_path_factory) -> Path:
    version, storage, name = request.param
    return write_bag(tmp_path_factory.mktemp("bags") / name, version, storage)


# ----------------------------------------------------------------------------- reading


def test_read_bag_points_poses_commands(bag):
    seq = read_bag([bag], CLOUD, odom_topic=ODOM, cmd_topic=CMD, max_cmd_age=MAX_CMD_AGE)
    assert len(seq) == 10
    assert seq.skipped == {"outside_pose_span": 2, "pose_gap": 0, "non_increasing_stamp": 0}
    frames = list(seq)
    assert [f.index for f in frames] == list(range(10))
    for f, i in zip(frames, range(1, 11), strict=True):  # clouds 0 and 11 are outside the odometry span
        t = CLOUD_T[i]
        pts, _ = ouster_cloud(i)
        np.testing.assert_array_equal(f.points, real_returns(pts))
        assert f.points.dtype == np.float32 and f.points.shape == (12, 4)
        assert f.stamp == pytest.approx(T0 / NS + t, abs=1e-6)  # float64 ulp at 1.7e9 s
        # interpolated across the 0.4..0.62 s odometry gap too: the motion is exactly interpolable
        np.testing.assert_allclose(f.pose, true_base_pose(t) @ SENSOR_IN_BASE, atol=1e-6)
        np.testing.assert_allclose(f.cmd_vel, expected_cmd(t), atol=1e-12)
        np.testing.assert_allclose(f.meas_vel, body_velocity(t), atol=1e-3)  # linear in the 0.22 s gap


def test_commands_switch_to_zero_when_stale(bag):
    seq = read_bag([bag], CLOUD, odom_topic=ODOM, cmd_topic=CMD, max_cmd_age=MAX_CMD_AGE)
    t = seq.stamps - T0 / NS  # (U,) [s]
    stale = t > CMD_T[-1] + MAX_CMD_AGE
    assert stale.sum() == 5 and (~stale).sum() == 5
    assert np.all(seq.cmd_vel[stale] == 0) and np.all(seq.cmd_vel[~stale, 0] > 0)
    assert read_bag([bag], CLOUD, odom_topic=ODOM).cmd_vel is None


def test_tf_chain_gives_the_odometry_poses(bag):
    odom = read_bag([bag], CLOUD, odom_topic=ODOM)
    via_tf = read_bag([bag], CLOUD, tf_parent="map")  # map -> odom -> base_link -> os_sensor
    via_base = read_bag([bag], CLOUD, tf_parent="map", tf_child="base_link")  # + static extrinsic
    assert via_tf.info["pose_source"] == "tf"
    np.testing.assert_array_equal(via_tf.stamps_ns, odom.stamps_ns)
    np.testing.assert_allclose(via_tf.poses, odom.poses, atol=1e-6)
    np.testing.assert_allclose(via_base.poses, odom.poses, atol=1e-6)
    assert via_tf.skipped == odom.skipped
    assert via_tf.meas_vel is None


def test_pose_gap_and_span_are_skipped_and_counted(bag):
    seq = read_bag([bag], CLOUD, odom_topic=ODOM, max_pose_gap=0.1)
    assert seq.skipped == {"outside_pose_span": 2, "pose_gap": 2, "non_increasing_stamp": 0}
    kept = np.round(seq.stamps_ns - T0) / NS
    np.testing.assert_allclose(kept, [0.03, 0.13, 0.23, 0.33, 0.63, 0.73, 0.83, 0.93], atol=1e-9)
    assert len(list(seq)) == len(seq) == 8


def test_missing_topic_names_file_topic_and_present_topics(bag):
    with pytest.raises(DataError) as err:
        read_bag([bag], "/velodyne_points", odom_topic=ODOM)
    msg = str(err.value)
    assert str(bag) in msg and "/velodyne_points" in msg
    assert f"{CLOUD} [sensor_msgs/msg/PointCloud2]" in msg and f"{ODOM} [nav_msgs/msg/Odometry]" in msg
    with pytest.raises(DataError, match="/odometry/filtered"):
        read_bag([bag], CLOUD, odom_topic="/odometry/filtered")
    with pytest.raises(DataError, match="expected sensor_msgs/msg/PointCloud2"):
        read_bag([bag], ODOM, odom_topic=ODOM)


def test_several_ros1_bags_are_read_as_one(tmp_path):
    main = write_bag(tmp_path / "main.bag", 1, tf=False)
    with BagWriter(tmp_path / "cmds.bag", version=1) as extra:  # a split recording: commands in another file
        extra.write("/joy_cmd", make_twist(extra.typestore, [0.7, 0.0, -0.2]), ns(0.0))
    seq = read_bag([main, tmp_path / "cmds.bag"], CLOUD, odom_topic=ODOM, cmd_topic="/joy_cmd", max_cmd_age=10)
    assert len(seq) == 10
    np.testing.assert_allclose(seq.cmd_vel, np.tile([0.7, 0.0, -0.2], (10, 1)))
    with pytest.raises(DataError) as err:
        read_bag([main, tmp_path / "cmds.bag"], CLOUD, odom_topic="/missing")
    assert "main.bag" in str(err.value) and "cmds.bag" in str(err.value) and "/joy_cmd [" in str(err.value)


def test_ros2_storage_file_stands_for_its_folder(tmp_path):
    folder = write_bag(tmp_path / "run_2024", 2, "sqlite3", tf=False)
    (storage_file,) = folder.glob("*.db3")
    seq = read_bag(storage_file, CLOUD, odom_topic=ODOM)
    assert len(seq) == 10 and seq.name == "run_2024"


def test_missing_bag_file(tmp_path):
    missing = tmp_path / "nope.bag"
    with pytest.raises(DataError, match="nope.bag"):
        read_bag([missing], CLOUD, odom_topic=ODOM)


def test_extrinsic_needed_when_odometry_is_not_of_the_sensor(tmp_path):
    path = write_bag(tmp_path / "no_static.bag", 1, tf=False, tf_static=False)
    with pytest.raises(DataError, match="sensor_in_base"):
        read_bag([path], CLOUD, odom_topic=ODOM)
    seq = read_bag([path], CLOUD, odom_topic=ODOM, sensor_in_base=SENSOR_IN_BASE)
    for t, pose in zip(seq.stamps - T0 / NS, seq.poses, strict=True):
        np.testing.assert_allclose(pose, true_base_pose(t) @ SENSOR_IN_BASE, atol=1e-6)


def test_repeated_cloud_stamp_is_skipped(tmp_path):
    path = write_bag(tmp_path / "dup", 2, "mcap", tf=False, duplicate_cloud=True)
    seq = read_bag(path, CLOUD, odom_topic=ODOM)
    assert seq.skipped["non_increasing_stamp"] == 1 and len(seq) == 10
    assert np.all(np.diff(seq.stamps_ns) > 0)
    frames = list(seq)
    np.testing.assert_array_equal(frames[2].points, real_returns(ouster_cloud(3)[0]))  # the first of the two


# ----------------------------------------------------------------------------- PointCloud2 codec


@pytest.mark.parametrize("ros_version", [1, 2])
@pytest.mark.parametrize("big_endian", [False, True])
def test_pointcloud2_roundtrip_big_endian_and_row_padding(ros_version, big_endian):
    ts = get_typestore(ros_version)
    pts, extras = ouster_cloud(0)
    msg = make_pointcloud2(pts, ts, stamp_ns=T0, fields=extras, organized=(H, W), big_endian=big_endian, row_padding=12)
    assert msg.point_step == 48 and msg.row_step == W * 48 + 12 and msg.is_bigendian == big_endian
    offsets = {f.name: f.offset for f in msg.fields}
    assert offsets == {"x": 0, "y": 4, "z": 8, "intensity": 16, "t": 20, "reflectivity": 24, "ring": 26,
                       "ambient": 28, "range": 32}  # fmt: skip
    if ros_version == 1:
        msg = ts.deserialize_ros1(ts.serialize_ros1(msg, msg.__msgtype__), msg.__msgtype__)
    else:
        msg = ts.deserialize_cdr(ts.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)
    points, keep = pointcloud2_to_xyzi(msg)
    np.testing.assert_array_equal(points, real_returns(pts))
    assert keep.shape == (H, W) and keep.sum() == 12 and not keep[0, 1] and not keep[1, 6]
    cols = decode_pointcloud2(msg)
    assert cols["x"].shape == (H, W) and cols["ring"].dtype == np.uint16
    for name, values in extras.items():
        np.testing.assert_array_equal(cols[name].ravel(), values)
        assert cols[name].dtype.isnative


def test_decode_uses_the_declared_offsets():
    """A hand-packed cloud: odd field order, float64 x, no intensity, 3-count field, row padding."""
    ts = get_typestore(2)
    n_h, n_w, step, row = 3, 4, 40, 4 * 40 + 8
    dtype = np.dtype(
        {
            "names": ["ring", "z", "x", "y", "normal"],
            "formats": [">u1", ">f4", ">f8", ">f4", (">f4", (3,))],
            "offsets": [0, 4, 8, 16, 20],
            "itemsize": step,
        }
    )
    rng = np.random.default_rng(5)
    rec = np.zeros((n_h, n_w), dtype)
    rec["x"], rec["y"], rec["z"] = (rng.normal(size=(n_h, n_w)) for _ in range(3))
    rec["ring"] = np.arange(n_h)[:, None]
    rec["normal"] = rng.normal(size=(n_h, n_w, 3))
    rec["x"][0, 0] = np.nan
    data = np.zeros((n_h, row), np.uint8)
    data[:, : n_w * step] = rec.view(np.uint8).reshape(n_h, n_w * step)
    pf = ts.types["sensor_msgs/msg/PointField"]
    fields = [
        pf(name="ring", offset=0, datatype=2, count=1),
        pf(name="z", offset=4, datatype=7, count=1),
        pf(name="x", offset=8, datatype=8, count=1),
        pf(name="y", offset=16, datatype=7, count=1),
        pf(name="normal", offset=20, datatype=7, count=3),
    ]
    header = ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=1, nanosec=0),
                                             frame_id="lidar")  # fmt: skip
    msg = ts.types["sensor_msgs/msg/PointCloud2"](
        header=header, height=n_h, width=n_w, fields=fields, is_bigendian=True, point_step=step, row_step=row,
        data=data.ravel(), is_dense=False,
    )  # fmt: skip
    cols = decode_pointcloud2(msg)
    np.testing.assert_array_equal(cols["normal"], rec["normal"].astype("<f4"))
    np.testing.assert_array_equal(cols["ring"], rec["ring"])
    points, keep = pointcloud2_to_xyzi(msg)
    assert keep.sum() == n_h * n_w - 1 and not keep[0, 0]
    expect = np.stack([rec["x"], rec["y"], rec["z"]], axis=-1).reshape(-1, 3)[keep.ravel()].astype(np.float32)
    np.testing.assert_array_equal(points[:, :3], expect)
    np.testing.assert_array_equal(points[:, 3], 0.0)  # no intensity field


def test_extra_float_field_and_packed_layout():
    ts = get_typestore(2)
    pts = np.random.default_rng(1).normal(size=(7, 3))
    trav = np.linspace(0, 1, 7, dtype=np.float32)
    msg = make_pointcloud2(pts, ts, fields={"traversability": trav}, ouster_padding=False)
    assert (msg.height, msg.width, msg.point_step) == (1, 7, 20)
    np.testing.assert_array_equal(decode_pointcloud2(msg)["traversability"][0], trav)
    with pytest.raises(ValueError, match="intensity"):
        make_pointcloud2(pts, ts, fields={"intensity": trav})


def test_pose_track_interpolation_status():
    track = PoseTrack.from_samples([0, 2 * NS, NS], np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)))
    np.testing.assert_array_equal(track.stamps_ns, [0, NS, 2 * NS])
    _, status = track.interpolate(np.array([-1, 0, NS // 2, NS, 2 * NS, 2 * NS + 1]), max_gap_s=0.5)
    np.testing.assert_array_equal(status, [2, 0, 1, 0, 0, 2])  # outside, exact, gap, exact, exact, outside


# ----------------------------------------------------------------------------- writing, types, conversion


@pytest.mark.parametrize("ros_version", [1, 2])
def test_register_types_tf_and_grid_map(ros_version):
    ts = get_typestore(ros_version)
    register_types(ts)  # idempotent
    assert {TF_MESSAGE, GRID_MAP, GRID_MAP_INFO} <= set(ts.fielddefs)
    info_fields = [name for name, _ in ts.fielddefs[GRID_MAP_INFO][1]]
    map_fields = [name for name, _ in ts.fielddefs[GRID_MAP][1]]
    assert ("header" in info_fields) == (ros_version == 1) and ("header" in map_fields) == (ros_version == 2)
    assert map_fields[-4:] == ["basic_layers", "data", "outer_start_index", "inner_start_index"]


def test_bag_writer_refuses_to_overwrite(tmp_path):
    path = write_bag(tmp_path / "a.bag", 1, tf=False)
    with pytest.raises(DataError, match="exists"):
        BagWriter(path, version=1)


def test_convert_bags_writes_a_readable_sequence(bag, tmp_path):
    summary = convert_bags(
        [bag], tmp_path / "out", CLOUD, ODOM, CMD, max_cmd_age=MAX_CMD_AGE, sequence="run1", progress=False
    )
    assert summary["scans_written"] == 10 and summary["scans_in_bag"] == 12
    assert summary["scans_skipped"] == 2 and summary["skipped_outside_pose_span"] == 2
    assert summary["skipped_pose_gap"] == 0 and summary["path"] == str(tmp_path / "out" / "run1")
    folder = open_sequence(tmp_path / "out", "run1")
    frames = list(read_bag([bag], CLOUD, odom_topic=ODOM, cmd_topic=CMD, max_cmd_age=MAX_CMD_AGE))
    assert len(folder) == len(frames)
    for want, got in zip(frames, folder, strict=True):
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_allclose(got.pose, want.pose, atol=1e-7)
        assert got.stamp == pytest.approx(want.stamp, abs=1e-6)
        np.testing.assert_allclose(got.cmd_vel, want.cmd_vel, atol=1e-9)
        np.testing.assert_allclose(got.meas_vel, want.meas_vel, atol=1e-9)
    with pytest.raises(DataError, match="not empty"):
        convert_bags([bag], tmp_path / "out", CLOUD, ODOM, sequence="run1", progress=False)
    again = convert_bags([bag], tmp_path / "out", CLOUD, ODOM, sequence="run1", overwrite=True, progress=False)
    assert again["scans_written"] == 10


def test_convert_names_the_sequence_after_the_bag(tmp_path):
    path = write_bag(tmp_path / "drive_03.bag", 1, tf=False)
    summary = convert_bags(path, tmp_path / "out", CLOUD, ODOM, progress=False)
    assert summary["sequence"] == "drive_03"
    seq = open_sequence(tmp_path / "out", "drive_03")
    assert len(seq) == 10 and seq.cmd_vel is None
