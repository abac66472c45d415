"""Scan sources for mapping: folder sequences and bags give the same posed frames; topic detection."""

from __future__ import annotations

import numpy as np
import pytest

from gsat.data.frame import DataError
from gsat.data.rosbag import BagWriter, detect_topics, make_odometry, make_pointcloud2
from gsat.data.sources import open_scans
from gsat.sim import simulate
from gsat.sim.bag import CLOUD_TOPIC, ODOM_TOPIC


def test_bag_source_streams_the_frames_of_its_folder_copy(tmp_path):
    simulate("park", "wheeled", 0, 4, "00", tmp_path / "sim", lidar="os1-32", bag=tmp_path / "b.bag",
             overrides=["world.size=40"], progress=False)
    folder, bag = open_scans(tmp_path / "sim", "00", every=3), open_scans(bag=tmp_path / "b.bag", every=3)
    assert len(folder) == len(bag) == 2 and bag.info["cloud_topic"] == CLOUD_TOPIC
    np.testing.assert_allclose(bag.poses, folder.poses, atol=1e-6)
    np.testing.assert_array_equal(bag.stamps_ns, folder.stamps_ns)
    for a, b in zip(folder, bag, strict=True):
        assert a.index == b.index and folder.stamp_ns(a) == bag.stamp_ns(b)
        np.testing.assert_array_equal(np.sort(a.points, axis=0), np.sort(b.points, axis=0))


def test_detect_topics_needs_one_cloud_topic_and_poses(tmp_path):
    path = tmp_path / "two.bag"
    with BagWriter(path, version=1) as w:
        for topic in ("/a/points", "/b/points"):
            w.write(topic, make_pointcloud2(np.ones((3, 4), np.float32), w.typestore, stamp_ns=1), 1)
        w.write(ODOM_TOPIC, make_odometry(w.typestore, 1, "odom", "os_sensor", np.eye(4)), 1)
    with pytest.raises(DataError, match=r"two.bag: several sensor_msgs/msg/PointCloud2 topics .*--cloud-topic"):
        detect_topics(path)
    assert detect_topics(path, cloud_topic="/a/points") == {"cloud_topic": "/a/points", "odom_topic": ODOM_TOPIC,
                                                            "tf_parent": None}
    assert detect_topics(path, "/a/points", tf_parent="map")["odom_topic"] is None


def test_open_scans_wants_exactly_one_source(tmp_path):
    with pytest.raises(ValueError, match="not both"):
        open_scans(tmp_path, "00", bag=tmp_path / "x.bag")
    with pytest.raises(ValueError, match="or a bag"):
        open_scans(tmp_path)
    with pytest.raises(ValueError, match="need a bag"):
        open_scans(tmp_path, "00", cloud_topic="/points")
