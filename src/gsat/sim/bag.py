"""Simulated sequences as ROS bags (gsat.data.rosbag): Ouster-like PointCloud2, Odometry, cmd_vel, TF.

Topics: CLOUD_TOPIC sensor_msgs/PointCloud2 in frame `os_sensor`, organized like the Ouster driver
(height = beams, top beam first; width = columns) with padded fields x, y, z, intensity, t (uint32
[ns] since the scan's stamp) and ring (uint16 beam); ODOM_TOPIC nav_msgs/Odometry `odom` <-
`base_link` with the measured body twist; CMD_TOPIC geometry_msgs/Twist; /tf odom -> base_link per
scan; /tf_static base_link -> os_sensor. A path ending in `.bag` gives a ROS 1 bag, anything else a
ROS 2 bag folder (mcap). Stamps: the scans' stamps [s] as ROS time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gsat.data.frame import Frame
from gsat.sim.lidar import SensorModel

CLOUD_TOPIC = "/os_cloud_node/points"
ODOM_TOPIC = "/odom"
CMD_TOPIC = "/cmd_vel"
WORLD_FRAME, BASE_FRAME, SENSOR_FRAME = "odom", "base_link", "os_sensor"


class SimBagWriter:
    """Streams simulated frames into a bag; use as a context manager, `add(frame)` per scan."""

    def __init__(self, path: str | Path, sensor: SensorModel, base_from_sensor: np.ndarray):
        from gsat.data import rosbag  # the ROS dependency stays optional for the rest of the simulator

        self._rb = rosbag
        self.path = Path(path)
        version = 1 if self.path.suffix == ".bag" else 2
        self.writer = rosbag.BagWriter(self.path, version=version, storage="mcap")
        self.sensor = sensor
        self.mount = np.asarray(base_from_sensor, dtype=np.float64)
        w, b = sensor.columns, sensor.beams
        col_t = np.round(sensor.column_times * 1e9).astype(np.uint32)  # (W,) [ns]
        self.t_field = np.broadcast_to(col_t[None, :], (b, w)).reshape(-1)  # (B*W,) row-major [beam, column]
        self.ring = np.broadcast_to(np.arange(b, dtype=np.uint16)[:, None], (b, w)).reshape(-1)
        self._static_done = False

    def __enter__(self) -> SimBagWriter:
        self.writer.__enter__()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.writer.__exit__(exc_type, exc, tb)

    def add(self, frame: Frame) -> None:
        """Write one organized scan ([column, beam] order as in the folder layout) with its pose and velocities."""
        rb, ts = self._rb, self.writer.typestore
        ns = int(round(frame.stamp * 1e9))
        if not self._static_done:
            tf = rb.make_transform_stamped(ts, ns, BASE_FRAME, SENSOR_FRAME, self.mount)
            self.writer.write("/tf_static", rb.make_tf_message(ts, [tf]), ns)
            self._static_done = True
        w, b = self.sensor.columns, self.sensor.beams
        pts = np.asarray(frame.points, np.float32).reshape(w, b, 4).transpose(1, 0, 2).reshape(-1, 4)
        cloud = rb.make_pointcloud2(
            pts, ts, frame_id=SENSOR_FRAME, stamp_ns=ns, fields={"t": self.t_field, "ring": self.ring}, organized=(b, w)
        )
        base = frame.pose @ np.linalg.inv(self.mount)  # world <- base
        self.writer.write(CLOUD_TOPIC, cloud, ns)
        self.writer.write(ODOM_TOPIC, rb.make_odometry(ts, ns, WORLD_FRAME, BASE_FRAME, base, frame.meas_vel), ns)
        self.writer.write(
            "/tf", rb.make_tf_message(ts, [rb.make_transform_stamped(ts, ns, WORLD_FRAME, BASE_FRAME, base)]), ns
        )
        if frame.cmd_vel is not None:
            self.writer.write(CMD_TOPIC, rb.make_twist(ts, frame.cmd_vel), ns)


def read_sim_bag(path: str | Path):
    """The bag as a gsat.data.rosbag.BagSequence (poses world <- sensor, cmd and measured velocity)."""
    from gsat.data.rosbag import read_bag

    return read_bag(Path(path), CLOUD_TOPIC, odom_topic=ODOM_TOPIC, cmd_topic=CMD_TOPIC)
