"""Posed scans to map, from a folder sequence or straight from a ROS 1 / ROS 2 bag, streamed one at a time.

Both kinds give the same thing: `poses` (K, 4, 4) world <- sensor and `stamps_ns` (K,) of every usable
scan, known before any cloud is read (for the world grid), and `iter(source)` yielding the `Frame`s of
every `every`-th scan (points in the sensor frame, `frame.index` = its row in poses / stamps_ns). A bag is
posed exactly as `gsat convert` poses it (`gsat.data.rosbag.read_bag`: header stamps, slerp + lerp of the
odometry or TF, base <- sensor from /tf_static), so mapping a bag equals mapping its conversion.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gsat.data.frame import DataError, Frame


@dataclass
class ScanSource:
    """Scans of a folder sequence or a bag: poses and stamps up front, frames streamed (`iter`)."""

    name: str  # sequence folder name, or the bag's name
    kind: str  # "folder" | "bag"
    poses: np.ndarray  # (K, 4, 4) float64 world <- sensor of every usable scan
    stamps_ns: np.ndarray  # (K,) int64 [ns] scan stamps (bags: the clouds' header stamps, exact)
    every: int = 1  # stream every N-th scan
    info: dict[str, Any] = field(default_factory=dict)  # topics, pose source, skipped scans (bags)
    _reader: Any = None  # KittiSequence or rosbag.BagSequence

    @property
    def indices(self) -> range:
        """Rows of the scans that are streamed."""
        return range(0, len(self.stamps_ns), self.every)

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[Frame]:
        if self.kind == "bag":
            return self._reader.frames(self.indices)
        return (self._reader[i] for i in self.indices)

    def stamp_ns(self, frame: Frame) -> int:
        """Stamp [ns] of a streamed frame (exact for bags, where float seconds lose nanoseconds)."""
        return int(self.stamps_ns[frame.index])


def open_folder_scans(root: str | Path, seq: str, every: int = 1) -> ScanSource:
    """Sequence `seq` of a folder dataset (KITTI / RELLIS-3D layout)."""
    from gsat.data.kitti import open_sequence

    s = open_sequence(Path(root), seq)
    stamps = np.rint(np.asarray(s.times, dtype=np.float64) * 1e9).astype(np.int64)  # (K,) [ns]
    return ScanSource(s.name, "folder", s.poses, stamps, _every(every), {"path": str(s.path)}, s)


def open_bag_scans(bag: str | Path, cloud_topic: str | None = None, odom_topic: str | None = None,
                   tf_parent: str | None = None, tf_child: str | None = None, max_pose_gap: float = 0.5,
                   every: int = 1) -> ScanSource:
    """The PointCloud2 scans of a ROS 1 .bag or ROS 2 bag folder (sqlite3 / mcap), posed like `gsat convert`.

    Topics not given are detected (`gsat.data.rosbag.detect_topics`: the only PointCloud2 topic, the only
    Odometry topic unless `tf_parent` poses the clouds from /tf). DataError names the bag and what is
    wrong: a missing topic (with the topics present), no poses, or no scan inside the pose span.
    """
    from gsat.data.rosbag import detect_topics, read_bag

    topics = detect_topics(bag, cloud_topic, odom_topic, tf_parent)
    seq = read_bag(bag, topics["cloud_topic"], odom_topic=topics["odom_topic"], tf_parent=topics["tf_parent"],
                   tf_child=tf_child, max_pose_gap=max_pose_gap)
    if len(seq) == 0:
        raise DataError(f"{bag}: no scan on {topics['cloud_topic']} could be posed ({seq.n_clouds} clouds, skipped "
                        f"{seq.skipped}; poses from {topics['odom_topic'] or 'TF ' + str(topics['tf_parent'])})")
    info = {"path": str(bag), **topics, **seq.info, "clouds": seq.n_clouds, "skipped": dict(seq.skipped)}
    return ScanSource(seq.name, "bag", seq.poses, np.asarray(seq.stamps_ns, np.int64), _every(every), info, seq)


def open_scans(data: str | Path | None = None, seq: str | None = None, bag: str | Path | None = None,
               every: int = 1, **bag_options) -> ScanSource:
    """A folder sequence (`data` + `seq`) or a bag (`bag`, with `open_bag_scans` options): exactly one."""
    if bag is not None and (data is not None or seq is not None):
        raise ValueError(f"map either a folder sequence (data, seq) or a bag, not both (bag {bag}, data {data})")
    if bag is not None:
        return open_bag_scans(bag, every=every, **bag_options)
    if data is None or seq is None:
        raise ValueError("need a folder dataset and a sequence name (data, seq), or a bag")
    given = sorted(k for k, v in bag_options.items() if v is not None and k != "max_pose_gap")
    if given:
        raise ValueError(f"bag options {given} need a bag")
    return open_folder_scans(data, seq, every)


def _every(every: int) -> int:
    if int(every) < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    return int(every)
