"""ROS1 (.bag) and ROS2 (sqlite3 / mcap) bags through `rosbags`: PointCloud2 codec, streaming reader, writers.

Reading (`read_bag`) makes two passes over the bag:
  1. poses (nav_msgs/Odometry or the TF tree on /tf + /tf_static), commands (geometry_msgs/Twist or
     TwistStamped) and the header stamp of every cloud (peeked from the raw bytes, the point data is
     not decoded); every scan's pose is interpolated at its header stamp (slerp + linear translation),
  2. `iter(BagSequence)` decodes the usable clouds one at a time and yields `Frame`s.
Only stamps, poses and commands are held in memory, never the clouds.

Conventions: stamps are integer nanoseconds inside this module and float seconds in `Frame.stamp`;
poses are 4x4 world <- sensor; velocities are [vx m/s, vy m/s, wz rad/s] in the body (base) frame.
"""

from __future__ import annotations

import logging
import struct
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg
from rosbags.typesys import get_typestore as _rosbags_typestore
from scipy.spatial.transform import Rotation, Slerp

from gsat.data.frame import DataError, Frame, finite_returns

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
GRID_MAP = "grid_map_msgs/msg/GridMap"
GRID_MAP_INFO = "grid_map_msgs/msg/GridMapInfo"

# sensor_msgs/PointField datatype codes <-> numpy type codes (byte order added separately)
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_NUMPY_TO_POINTFIELD = {np.dtype(v).str[1:]: k for k, v in POINTFIELD_DTYPES.items()}

SKIP_REASONS = ("outside_pose_span", "pose_gap", "non_increasing_stamp")
_OK, _GAP, _OUTSIDE = 0, 1, 2  # interpolation status codes (the larger one wins when composing)
_NS = 1_000_000_000

# ----------------------------------------------------------------------------- type registration

_ROS1_DEFS = {
    TF_MESSAGE: "geometry_msgs/TransformStamped[] transforms\n",
    GRID_MAP_INFO: "Header header\nfloat64 resolution\nfloat64 length_x\nfloat64 length_y\ngeometry_msgs/Pose pose\n",
    GRID_MAP: (
        "grid_map_msgs/GridMapInfo info\nstring[] layers\nstring[] basic_layers\n"
        "std_msgs/Float32MultiArray[] data\nuint16 outer_start_index\nuint16 inner_start_index\n"
    ),
}
_ROS2_DEFS = {
    TF_MESSAGE: "geometry_msgs/TransformStamped[] transforms\n",
    GRID_MAP_INFO: "float64 resolution\nfloat64 length_x\nfloat64 length_y\ngeometry_msgs/Pose pose\n",
    GRID_MAP: (
        "std_msgs/Header header\ngrid_map_msgs/GridMapInfo info\nstring[] layers\nstring[] basic_layers\n"
        "std_msgs/Float32MultiArray[] data\nuint16 outer_start_index\nuint16 inner_start_index\n"
    ),
}


def is_ros1_typestore(typestore) -> bool:
    """True for a ROS1 typestore (its std_msgs/Header has `seq`)."""
    fields = typestore.fielddefs["std_msgs/msg/Header"][1]
    return any(name == "seq" for name, _ in fields)


def register_types(typestore) -> None:
    """Ensure tf2_msgs/TFMessage and grid_map_msgs/GridMap(+Info) exist in a ROS1 or ROS2 typestore."""
    defs = _ROS1_DEFS if is_ros1_typestore(typestore) else _ROS2_DEFS
    typs: dict = {}
    for name, text in defs.items():
        if name not in typestore.fielddefs:
            typs.update(get_types_from_msg(text, name))
    if typs:
        typestore.register(typs)


def get_typestore(ros_version: int = 2):
    """A rosbags typestore (ROS1 Noetic or the latest ROS2) with `register_types` applied."""
    typestore = _rosbags_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.LATEST)
    register_types(typestore)
    return typestore


# ----------------------------------------------------------------------------- PointCloud2 codec


def pointcloud2_dtype(fields: Sequence, point_step: int, big_endian: bool = False) -> np.dtype:
    """Structured dtype (itemsize point_step) from PointField-like objects (name, offset, datatype, count)."""
    order = ">" if big_endian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        if f.datatype not in POINTFIELD_DTYPES:
            raise DataError(f"PointCloud2 field {f.name!r}: unknown datatype {f.datatype}")
        if f.name in names:
            log.warning("PointCloud2 field %r appears twice; keeping the first", f.name)
            continue
        base = np.dtype(order + POINTFIELD_DTYPES[f.datatype])
        count = int(f.count)
        fmt = base if count <= 1 else np.dtype((base, (count,)))
        if f.offset + fmt.itemsize > point_step:
            raise DataError(
                f"PointCloud2 field {f.name!r} (offset {f.offset}, {fmt.itemsize} bytes) "
                f"runs past point_step {point_step}"
            )
        names.append(f.name)
        formats.append(fmt)
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(point_step)})


def _cloud_view(msg) -> np.ndarray:
    """Zero-copy structured view (H, W) of a PointCloud2's data, honouring point_step and row_step."""
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    dtype = pointcloud2_dtype(msg.fields, step, bool(msg.is_bigendian))
    data = msg.data
    buf = np.ascontiguousarray(data if isinstance(data, np.ndarray) else np.frombuffer(bytes(data), np.uint8))
    if h * w == 0:
        return np.zeros((h, w), dtype=dtype)
    if row < w * step:
        raise DataError(f"PointCloud2 row_step {row} < width {w} * point_step {step}")
    need = (h - 1) * row + w * step
    if buf.nbytes < need:
        raise DataError(f"PointCloud2 data has {buf.nbytes} bytes, {h}x{w} points need {need}")
    return np.ndarray(shape=(h, w), dtype=dtype, buffer=buf, offset=0, strides=(row, step))


def decode_pointcloud2(msg, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Fields of a PointCloud2 as native-endian arrays (H, W) (or (H, W, count)), all or only `names`."""
    view = _cloud_view(msg)
    wanted = view.dtype.names if names is None else [n for n in names if n in view.dtype.names]
    out = {}
    for name in wanted:
        col = view[name]  # (H, W[, count]) strided, possibly big-endian
        out[name] = col.astype(col.dtype.newbyteorder("="), copy=True)
    return out


def pointcloud2_to_xyzi(msg) -> tuple[np.ndarray, np.ndarray]:
    """Real returns (N, 4) float32 [x, y, z, intensity] and the keep mask (H, W) over the organized cloud.

    NaN/inf and exactly (0, 0, 0) points are dropped; intensity is 0 when the cloud has no such field.
    `points == organized[keep]` in row-major order, so per-point results can be scattered back.
    """
    cols = decode_pointcloud2(msg, ("x", "y", "z", "intensity"))
    missing = [n for n in ("x", "y", "z") if n not in cols]
    if missing:
        have = ", ".join(f.name for f in msg.fields)
        raise DataError(f"PointCloud2 has no {'/'.join(missing)} field (fields: {have})")
    h, w = int(msg.height), int(msg.width)
    pts = np.zeros((h * w, 4), dtype=np.float32)  # (H*W, 4)
    for j, name in enumerate(("x", "y", "z", "intensity")):
        if name in cols:
            pts[:, j] = cols[name].reshape(h * w, -1)[:, 0]
    keep = finite_returns(pts)
    return pts[keep], keep.reshape(h, w)


def _pointfield_code(dtype: np.dtype) -> int:
    code = _NUMPY_TO_POINTFIELD.get(np.dtype(dtype).str[1:])
    if code is None:
        raise ValueError(f"dtype {dtype} has no PointField datatype (int8..uint32, float32, float64)")
    return code


def _as_column(name: str, values, n: int) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8)
    elif arr.dtype == np.float16:
        arr = arr.astype(np.float32)
    elif arr.dtype.kind in "iu" and arr.dtype.itemsize == 8:
        target = np.int32 if arr.dtype.kind == "i" else np.uint32
        if arr.size and (arr.min() < np.iinfo(target).min or arr.max() > np.iinfo(target).max):
            raise ValueError(f"field {name!r}: 64-bit integers out of the {np.dtype(target)} range")
        arr = arr.astype(target)
    if arr.shape[:1] != (n,) or arr.ndim > 2:
        raise ValueError(f"field {name!r}: expected shape ({n},) or ({n}, count), got {arr.shape}")
    _pointfield_code(arr.dtype)
    return arr


def _header(typestore, stamp_ns: int, frame_id: str):
    types = typestore.types
    stamp = types["builtin_interfaces/msg/Time"](sec=int(stamp_ns) // _NS, nanosec=int(stamp_ns) % _NS)
    if is_ros1_typestore(typestore):
        return types["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def make_pointcloud2(
    points: np.ndarray,
    typestore,
    *,
    frame_id: str = "os_sensor",
    stamp_ns: int = 0,
    fields: Mapping[str, np.ndarray] | None = None,
    organized: tuple[int, int] | None = None,
    big_endian: bool = False,
    ouster_padding: bool = True,
    row_padding: int = 0,
):
    """A sensor_msgs/PointCloud2 from points (N, 3|4) [x, y, z(, intensity)] and extra named columns.

    fields: extra per-point columns name -> (N,) or (N, count) array of any int8..uint32/float32/float64
      dtype (e.g. Ouster `t` uint32, `ring` uint16, or a `traversability` float32).
    organized: (height, width) with height * width == N, else an unorganized 1 x N cloud.
    ouster_padding: Ouster-driver layout: x, y, z at 0, 4, 8, padding, intensity at 16, extras naturally
      aligned from 20, point_step rounded up to 16 bytes (48 for t, reflectivity, ring, ambient, range);
      otherwise x, y, z, intensity at 0, 4, 8, 12 and extras naturally aligned after them.
    row_padding: bytes of padding after each row (row_step = width * point_step + row_padding).
    """
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got {pts.shape}")
    n = len(pts)
    intensity = pts[:, 3] if pts.shape[1] == 4 else np.zeros(n, np.float32)
    columns: list[tuple[str, np.ndarray]] = [("x", pts[:, 0]), ("y", pts[:, 1]), ("z", pts[:, 2])]
    columns.append(("intensity", intensity))
    for name, values in (fields or {}).items():
        if name in ("x", "y", "z", "intensity"):
            raise ValueError(f"field {name!r} is built from `points`; pass only extra fields")
        columns.append((name, _as_column(name, values, n)))

    offsets, offset, align = [], 0, 4  # [bytes]
    for name, col in columns:
        size = col.dtype.itemsize
        if ouster_padding and name == "intensity":
            offset = 16
        offset = -(-offset // size) * size  # natural alignment
        offsets.append(offset)
        offset += size * (col.shape[1] if col.ndim == 2 else 1)
        align = max(align, size)
    round_to = 16 if ouster_padding else align
    point_step = -(-offset // round_to) * round_to

    order = ">" if big_endian else "<"
    formats = [
        np.dtype(order + col.dtype.str[1:]) if col.ndim == 1 else np.dtype((order + col.dtype.str[1:], col.shape[1:]))
        for _, col in columns
    ]
    dtype = np.dtype({"names": [c[0] for c in columns], "formats": formats, "offsets": offsets, "itemsize": point_step})
    rec = np.zeros(n, dtype=dtype)  # (N,) structured, padding bytes zero
    for name, col in columns:
        rec[name] = col

    height, width = (1, n) if organized is None else (int(organized[0]), int(organized[1]))
    if height * width != n:
        raise ValueError(f"organized={organized} does not match {n} points")
    row_step = width * point_step + int(row_padding)
    data = np.zeros((height, row_step), dtype=np.uint8)
    data[:, : width * point_step] = rec.view(np.uint8).reshape(height, width * point_step)

    pf = typestore.types["sensor_msgs/msg/PointField"]
    pfields = [
        pf(name=name, offset=off, datatype=_pointfield_code(col.dtype), count=col.shape[1] if col.ndim == 2 else 1)
        for (name, col), off in zip(columns, offsets, strict=True)
    ]
    return typestore.types[POINTCLOUD2](
        header=_header(typestore, stamp_ns, frame_id),
        height=height,
        width=width,
        fields=pfields,
        is_bigendian=bool(big_endian),
        point_step=point_step,
        row_step=row_step,
        data=data.reshape(-1),
        is_dense=bool(np.isfinite(pts[:, :3]).all()),
    )


# ----------------------------------------------------------------------------- other messages


def _vec3(typestore, v) -> Any:
    return typestore.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _twist(typestore, vel) -> Any:
    """Twist from (3,) [vx, vy, wz] or (6,) [vx, vy, vz, wx, wy, wz]."""
    vel = np.asarray(vel, dtype=np.float64).ravel()
    if vel.shape == (3,):
        vel = np.array([vel[0], vel[1], 0.0, 0.0, 0.0, vel[2]])
    if vel.shape != (6,):
        raise ValueError(f"velocity must be (3,) [vx, vy, wz] or (6,), got {vel.shape}")
    return typestore.types[TWIST](linear=_vec3(typestore, vel[:3]), angular=_vec3(typestore, vel[3:]))


def make_twist(typestore, vel) -> Any:
    """geometry_msgs/Twist from (3,) [vx m/s, vy m/s, wz rad/s] or (6,) [vx, vy, vz, wx, wy, wz]."""
    return _twist(typestore, vel)


def make_twist_stamped(typestore, stamp_ns: int, frame_id: str, vel) -> Any:
    """geometry_msgs/TwistStamped (see `make_twist` for `vel`)."""
    return typestore.types[TWIST_STAMPED](header=_header(typestore, stamp_ns, frame_id), twist=_twist(typestore, vel))


def _quat_xyzw(matrix: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(matrix, dtype=np.float64)[:3, :3]).as_quat()


def make_odometry(typestore, stamp_ns: int, frame_id: str, child_frame_id: str, pose: np.ndarray, twist=None):
    """nav_msgs/Odometry of pose (4, 4) frame_id <- child_frame_id; twist in the child frame (zeros if None)."""
    types = typestore.types
    pose = np.asarray(pose, dtype=np.float64)
    q = _quat_xyzw(pose)
    p = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        orientation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    return types[ODOMETRY](
        header=_header(typestore, stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=_twist(typestore, np.zeros(6) if twist is None else twist), covariance=np.zeros(36)
        ),
    )


def make_transform_stamped(typestore, stamp_ns: int, parent: str, child: str, transform: np.ndarray):
    """geometry_msgs/TransformStamped of transform (4, 4) parent <- child."""
    types = typestore.types
    transform = np.asarray(transform, dtype=np.float64)
    q = _quat_xyzw(transform)
    return types["geometry_msgs/msg/TransformStamped"](
        header=_header(typestore, stamp_ns, parent),
        child_frame_id=child,
        transform=types["geometry_msgs/msg/Transform"](
            translation=_vec3(typestore, transform[:3, 3]),
            rotation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def make_tf_message(typestore, transforms: Iterable) -> Any:
    """tf2_msgs/TFMessage holding TransformStamped messages (see `make_transform_stamped`)."""
    register_types(typestore)
    return typestore.types[TF_MESSAGE](transforms=list(transforms))


# ----------------------------------------------------------------------------- writer


class BagWriter:
    """Writes a ROS1 .bag (version=1) or a ROS2 bag folder (version=2, storage 'mcap' or 'sqlite3').

    Use as a context manager; `write(topic, msg, stamp_ns)` adds the topic's connection on first use.
    `typestore` (default: ROS1 Noetic / latest ROS2, with `register_types`) is the one to build messages with.
    """

    def __init__(self, path: str | Path, version: int = 2, storage: str = "mcap", typestore=None):
        if version not in (1, 2):
            raise ValueError(f"version must be 1 (ROS1 .bag) or 2 (ROS2), got {version}")
        if storage not in ("mcap", "sqlite3"):
            raise ValueError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
        self.path = Path(path)
        self.version = version
        self.storage = storage
        self.typestore = get_typestore(version) if typestore is None else typestore
        register_types(self.typestore)
        if is_ros1_typestore(self.typestore) != (version == 1):
            raise ValueError(f"a ROS{version} bag needs a ROS{version} typestore")
        if self.path.exists():
            raise DataError(f"{self.path}: exists already; BagWriter never overwrites a bag")
        self._connections: dict[str, Any] = {}
        self._writer = None

    def open(self) -> BagWriter:
        """Create the bag on disk."""
        if self.version == 1:
            self._writer = Writer1(self.path)
        else:
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(self.path, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        """Serialize `msg` and write it on `topic` with receive time `stamp_ns` [ns]."""
        if self._writer is None:
            raise RuntimeError(f"{self.path}: BagWriter is not open (use it as a context manager)")
        msgtype = msg.__msgtype__
        conn = self._connections.get(topic)
        if conn is None:
            extra = {"latching": 1} if self.version == 1 and topic == "/tf_static" else {}
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore, **extra)
            self._connections[topic] = conn
        elif conn.msgtype != msgtype:
            raise ValueError(f"topic {topic} carries {conn.msgtype}, cannot write a {msgtype}")
        if self.version == 1:
            data = self.typestore.serialize_ros1(msg, msgtype)
        else:
            data = self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(conn, int(stamp_ns), data)

    def close(self) -> Path:
        """Finish the bag (index, metadata); returns its path."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        return self.path

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.__exit__(exc_type, exc, tb)  # closes, or aborts on an exception


# ----------------------------------------------------------------------------- SE(3) interpolation


def _se3(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(M, 4, 4) from rotations (M, 3, 3) and translations (M, 3)."""
    out = np.zeros((len(rot), 4, 4))
    out[:, :3, :3] = rot
    out[:, :3, 3] = trans
    out[:, 3, 3] = 1.0
    return out


def _se3_inv(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (M, 4, 4)."""
    rt = np.swapaxes(t[:, :3, :3], 1, 2)
    return _se3(rt, -np.einsum("mij,mj->mi", rt, t[:, :3, 3]))


@dataclass
class PoseTrack:
    """Timestamped rigid transforms parent <- child, interpolated by quaternion slerp + linear translation."""

    stamps_ns: np.ndarray  # (K,) int64, strictly increasing [ns]
    trans: np.ndarray  # (K, 3) float64 [m]
    quat: np.ndarray  # (K, 4) float64, x y z w (scipy order)

    @classmethod
    def from_samples(cls, stamps_ns, trans, quat) -> PoseTrack:
        """Sort samples by stamp; of several with the same stamp the last one wins."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        order = np.argsort(stamps, kind="stable")
        stamps = stamps[order]
        last = np.append(stamps[1:] != stamps[:-1], True)  # keep the last of equal stamps
        idx = order[last]
        return cls(stamps[last], np.asarray(trans, np.float64)[idx], np.asarray(quat, np.float64)[idx])

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def interpolate(self, t_ns: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Transforms (M, 4, 4) at stamps t_ns (M,) and status (M,) int8: 0 ok, 1 gap, 2 outside the span.

        A stamp strictly between two samples more than `max_gap_s` apart is a gap; stamps equal to a sample
        are always fine. Rows that are not ok hold the identity.
        """
        t_ns = np.asarray(t_ns, dtype=np.int64)
        s = self.stamps_ns
        k, m = len(s), len(t_ns)
        out = np.tile(np.eye(4), (m, 1, 1))
        status = np.full(m, _OUTSIDE, dtype=np.int8)
        if k == 0 or m == 0:
            return out, status
        inside = (t_ns >= s[0]) & (t_ns <= s[-1])
        if k == 1:
            status[inside] = _OK
            out[inside] = _se3(Rotation.from_quat(self.quat).as_matrix(), self.trans)[0]
            return out, status
        i1 = np.clip(np.searchsorted(s, t_ns, side="left"), 1, k - 1)  # (M,) first sample >= t (>= 1)
        i0 = i1 - 1
        exact = (s[i0] == t_ns) | (s[i1] == t_ns)
        gap = (s[i1] - s[i0]) > round(max_gap_s * _NS)
        status[inside] = np.where(gap[inside] & ~exact[inside], _GAP, _OK)
        ok = status == _OK
        if ok.any():
            i0, i1, t = i0[ok], i1[ok], t_ns[ok]
            frac = ((t - s[i0]) / (s[i1] - s[i0]))[:, None]  # (M', 1) in [0, 1]
            trans = self.trans[i0] + frac * (self.trans[i1] - self.trans[i0])
            keys = (s - s[0]) * 1e-9  # (K,) [s] relative, to keep float precision
            rot = Slerp(keys, Rotation.from_quat(self.quat))((t - s[0]) * 1e-9).as_matrix()
            out[ok] = _se3(rot, trans)
        return out, status


def _strip(frame: str) -> str:
    return frame.lstrip("/")


class TfTree:
    """The TF tree of a bag: static edges (/tf_static) and time-varying ones (/tf), looked up at stamps."""

    def __init__(self) -> None:
        self.static: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, (4, 4) parent <- child)
        self.dynamic: dict[str, tuple[str, PoseTrack]] = {}
        self._samples: dict[str, list[tuple[str, int, tuple, tuple]]] = defaultdict(list)

    def add(self, tf_msg, static: bool) -> None:
        """Add the transforms of one tf2_msgs/TFMessage."""
        for tr in tf_msg.transforms:
            parent, child = _strip(tr.header.frame_id), _strip(tr.child_frame_id)
            t, q = tr.transform.translation, tr.transform.rotation
            if static:
                mat = _se3(Rotation.from_quat([[q.x, q.y, q.z, q.w]]).as_matrix(), np.array([[t.x, t.y, t.z]]))
                self.static[child] = (parent, mat[0])
            else:
                stamp = tr.header.stamp.sec * _NS + tr.header.stamp.nanosec
                self._samples[child].append((parent, stamp, (t.x, t.y, t.z), (q.x, q.y, q.z, q.w)))

    def finalize(self) -> TfTree:
        """Turn the collected /tf samples into interpolable tracks (call once, after `add`)."""
        for child, samples in self._samples.items():
            parents = Counter(p for p, *_ in samples)
            parent = parents.most_common(1)[0][0]
            if len(parents) > 1:
                log.warning("TF frame %s has several parents %s; using %s", child, sorted(parents), parent)
            rows = [s for s in samples if s[0] == parent]
            track = PoseTrack.from_samples([r[1] for r in rows], [r[2] for r in rows], [r[3] for r in rows])
            if child in self.static:
                log.warning("TF frame %s is both static and dynamic; using /tf", child)
            self.dynamic[child] = (parent, track)
        self._samples.clear()
        return self

    @property
    def frames(self) -> set[str]:
        """All frame ids in the tree."""
        edges = [(c, p) for c, (p, _) in self.static.items()] + [(c, p) for c, (p, _) in self.dynamic.items()]
        return {f for edge in edges for f in edge}

    def parent(self, frame: str) -> str | None:
        """Parent frame id of `frame`, or None at a root."""
        if frame in self.dynamic:
            return self.dynamic[frame][0]
        if frame in self.static:
            return self.static[frame][0]
        return None

    def _ancestry(self, frame: str) -> list[str]:
        chain = [frame]
        while (p := self.parent(chain[-1])) is not None and p not in chain:
            chain.append(p)
        return chain

    def _to_ancestor(self, frame: str, ancestor: str, t_ns: np.ndarray, max_gap_s: float):
        """ancestor <- frame at stamps t_ns: (M, 4, 4) and status (M,)."""
        out = np.tile(np.eye(4), (len(t_ns), 1, 1))
        status = np.zeros(len(t_ns), dtype=np.int8)
        node = frame
        while node != ancestor:
            if node in self.dynamic:
                parent, track = self.dynamic[node]
                edge, st = track.interpolate(t_ns, max_gap_s)
                status = np.maximum(status, st)
            else:
                parent, mat = self.static[node]
                edge = mat[None]
            out = edge @ out
            node = parent
        return out, status

    def lookup(self, target: str, source: str, t_ns: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Transforms target <- source (M, 4, 4) at stamps t_ns (M,), status (M,) as in `PoseTrack.interpolate`."""
        target, source = _strip(target), _strip(source)
        up_source, up_target = self._ancestry(source), self._ancestry(target)
        common = next((f for f in up_source if f in up_target), None)
        if common is None:
            raise LookupError(
                f"no TF path between {target!r} and {source!r} (chain {' -> '.join(up_source)} and "
                f"{' -> '.join(up_target)}; frames: {', '.join(sorted(self.frames)) or 'none'})"
            )
        t_ns = np.asarray(t_ns, dtype=np.int64)
        a, sa = self._to_ancestor(source, common, t_ns, max_gap_s)
        b, sb = self._to_ancestor(target, common, t_ns, max_gap_s)
        return _se3_inv(b) @ a, np.maximum(sa, sb)


# ----------------------------------------------------------------------------- reading


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def _seconds(stamp_ns):
    """Float seconds of integer nanoseconds (scalar or array), rounded once."""
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    return stamp_ns // _NS + (stamp_ns % _NS) * 1e-9


def _peek_header(raw: bytes | memoryview, cdr: bool) -> tuple[int, str]:
    """(stamp [ns], frame_id) of a serialized message whose first field is std_msgs/Header.

    ROS1: uint32 seq, uint32 sec, uint32 nsec, uint32 len + chars; CDR: 4-byte encapsulation header
    (byte 1: 1 little-, 0 big-endian), int32 sec, uint32 nanosec, uint32 len (with NUL) + chars.
    """
    buf = memoryview(raw)
    if cdr:
        order = "<" if buf[1] == 1 else ">"
        sec, nsec, n = struct.unpack_from(order + "iII", buf, 4)
        frame = bytes(buf[16 : 16 + max(n - 1, 0)])
    else:
        _seq, sec, nsec, n = struct.unpack_from("<IIII", buf, 0)
        frame = bytes(buf[16 : 16 + n])
    return sec * _NS + nsec, frame.decode("utf-8", errors="replace")


def _cloud_header(reader, conn, raw) -> tuple[int, str]:
    """(stamp [ns], frame_id) of a serialized cloud: peeked, or deserialized when the bytes look odd."""
    try:
        return _peek_header(raw, reader.is2)
    except (struct.error, IndexError, ValueError):
        msg = reader.deserialize(raw, conn.msgtype)
        return _stamp_ns(msg.header.stamp), msg.header.frame_id


def _resolve_bag_path(path: str | Path) -> Path:
    """A ROS2 storage file (.db3/.mcap) inside a bag folder stands for its folder."""
    path = Path(path)
    if path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def _names(paths: Sequence[Path]) -> str:
    return ", ".join(str(p) for p in paths)


class _Reader:
    """AnyReader opened on the bag(s), with errors turned into DataError naming the files."""

    def __init__(self, paths: Sequence[Path]):
        self.paths = list(paths)

    def __enter__(self):
        for p in self.paths:
            if not p.exists():
                raise DataError(f"{p}: bag not found")
        default = _rosbags_typestore(Stores.LATEST)
        register_types(default)
        try:
            self.reader = AnyReader(self.paths, default_typestore=default)
            self.reader.open()
        except (AnyReaderError, OSError) as exc:
            raise DataError(f"{_names(self.paths)}: cannot open bag: {exc}") from exc
        return self.reader

    def __exit__(self, exc_type, exc, tb) -> None:
        self.reader.close()


def _topics_listing(reader) -> str:
    return ", ".join(f"{name} [{info.msgtype}]" for name, info in sorted(reader.topics.items())) or "none"


def _require_topic(reader, paths, topic: str, role: str, types: Iterable[str]) -> list:
    """Connections of `topic`, checked to exist and carry one of `types`; DataError otherwise."""
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        raise DataError(f"{_names(paths)}: no topic {topic!r} ({role}); topics present: {_topics_listing(reader)}")
    bad = sorted({c.msgtype for c in conns} - set(types))
    if bad:
        raise DataError(
            f"{_names(paths)}: topic {topic!r} ({role}) carries {', '.join(bad)}, expected "
            f"{' or '.join(types)}; topics present: {_topics_listing(reader)}"
        )
    return conns


def _only_topic(reader, paths, msgtype: str, option: str) -> str | None:
    """The one topic carrying msgtype (None when there is none); DataError when several do."""
    topics = sorted({c.topic for c in reader.connections if c.msgtype == msgtype})
    if len(topics) > 1:
        raise DataError(f"{_names(paths)}: several {msgtype} topics ({', '.join(topics)}); choose one with {option}")
    return topics[0] if topics else None


def detect_topics(paths: Path | str | Sequence[Path | str], cloud_topic: str | None = None,
                  odom_topic: str | None = None, tf_parent: str | None = None) -> dict[str, str | None]:
    """Fill in the topics `read_bag` needs from the bag's connections: {cloud_topic, odom_topic, tf_parent}.

    cloud_topic: given, else the only sensor_msgs/PointCloud2 topic. Poses: odom_topic or tf_parent as
    given, else the only nav_msgs/Odometry topic. DataError (naming the bag and the topics present) when
    a topic cannot be chosen: none or several of a kind, or no odometry and no --tf-parent.
    """
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    paths = [_resolve_bag_path(p) for p in paths]
    with _Reader(paths) as reader:
        if cloud_topic is None:
            cloud_topic = _only_topic(reader, paths, POINTCLOUD2, "--cloud-topic")
            if cloud_topic is None:
                raise DataError(f"{_names(paths)}: no {POINTCLOUD2} topic; topics present: {_topics_listing(reader)}")
        if odom_topic is None and tf_parent is None:
            odom_topic = _only_topic(reader, paths, ODOMETRY, "--odom-topic")
            if odom_topic is None:
                raise DataError(
                    f"{_names(paths)}: no poses: no {ODOMETRY} topic; pass --tf-parent FRAME to pose the clouds "
                    f"from /tf (topics present: {_topics_listing(reader)})"
                )
    return {"cloud_topic": cloud_topic, "odom_topic": odom_topic, "tf_parent": tf_parent}


@dataclass
class _Collected:
    """What the first pass gathers (small arrays only)."""

    cloud_stamps: list[int] = field(default_factory=list)  # header stamps [ns]
    cloud_frames: list[str] = field(default_factory=list)
    odom_stamps: list[int] = field(default_factory=list)
    odom_trans: list[tuple] = field(default_factory=list)
    odom_quat: list[tuple] = field(default_factory=list)
    odom_twist: list[tuple] = field(default_factory=list)  # [vx, vy, wz] child frame
    odom_frames: Counter = field(default_factory=Counter)  # (frame_id, child_frame_id) counts
    cmd_stamps: list[int] = field(default_factory=list)
    cmd_vals: list[tuple] = field(default_factory=list)  # [vx, vy, wz]
    tf: TfTree = field(default_factory=TfTree)


def _collect(reader, conns, cloud_topic, odom_topic, cmd_topic, tf_topics) -> _Collected:
    """First pass: poses, commands, TF and cloud header stamps (clouds are not decoded)."""
    col = _Collected()
    for conn, t_rx, raw in reader.messages(connections=conns):
        topic = conn.topic
        if topic == cloud_topic:
            stamp, frame = _cloud_header(reader, conn, raw)
            col.cloud_stamps.append(stamp)
            col.cloud_frames.append(_strip(frame))
            continue
        msg = reader.deserialize(raw, conn.msgtype)
        if topic == odom_topic:
            p, q, tw = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
            col.odom_stamps.append(_stamp_ns(msg.header.stamp))
            col.odom_trans.append((p.x, p.y, p.z))
            col.odom_quat.append((q.x, q.y, q.z, q.w))
            col.odom_twist.append((tw.linear.x, tw.linear.y, tw.angular.z))
            col.odom_frames[(_strip(msg.header.frame_id), _strip(msg.child_frame_id))] += 1
        elif topic == cmd_topic:
            if conn.msgtype == TWIST_STAMPED:
                stamp, tw = _stamp_ns(msg.header.stamp), msg.twist
                stamp = stamp or t_rx  # unset header stamp: fall back to the receive time
            else:
                stamp, tw = t_rx, msg  # Twist has no header: the bag's receive time
            col.cmd_stamps.append(stamp)
            col.cmd_vals.append((tw.linear.x, tw.linear.y, tw.angular.z))
        elif topic in tf_topics:
            col.tf.add(msg, static=topic == tf_topics[1])
    col.tf.finalize()
    return col


class BagSequence:
    """Usable scans of a bag with their poses and commands; iterate to stream `Frame`s.

    Built by `read_bag` (first pass done); `len()` is the number of usable scans, `skipped` counts the
    others by reason (see `SKIP_REASONS`), `stamps` (U,) [s], `poses` (U, 4, 4) world <- sensor,
    `cmd_vel` / `meas_vel` (U, 3) or None are available without reading any cloud.
    """

    def __init__(self, paths, cloud_topic, stamps_ns, poses, cmd_vel, meas_vel, skipped, n_clouds, info):
        self.paths = list(paths)
        self.cloud_topic = cloud_topic
        self.stamps_ns = stamps_ns  # (U,) int64 [ns], strictly increasing
        self.poses = poses  # (U, 4, 4) world <- sensor
        self.cmd_vel = cmd_vel  # (U, 3) [vx, vy, wz] or None
        self.meas_vel = meas_vel  # (U, 3) [vx, vy, wz] or None
        self.skipped = skipped  # reason -> count
        self.n_clouds = n_clouds  # clouds in the bag
        self.info = info  # frames and sources used, for logs / summaries

    @property
    def stamps(self) -> np.ndarray:
        """Stamps (U,) float64 [s] of the usable scans."""
        return _seconds(self.stamps_ns)

    @property
    def name(self) -> str:
        """Name of the (first) bag: file stem for a ROS1 bag, folder name for a ROS2 bag."""
        p = self.paths[0]
        return p.stem if p.is_file() else p.name

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def frames(self, indices: Iterable[int] | None = None) -> Iterator[Frame]:
        """Stream the usable scans (or only those at `indices`) in bag order; clouds of others are not decoded."""
        chosen = range(len(self.stamps_ns)) if indices is None else indices
        pending = {int(self.stamps_ns[i]): int(i) for i in chosen}  # stamp [ns] -> scan index
        with _Reader(self.paths) as reader:
            conns = [c for c in reader.connections if c.topic == self.cloud_topic]
            for conn, _, raw in reader.messages(connections=conns):
                stamp, _frame = _cloud_header(reader, conn, raw)
                i = pending.pop(stamp, None)
                if i is None:
                    continue
                msg = reader.deserialize(raw, conn.msgtype)
                if _stamp_ns(msg.header.stamp) != stamp:
                    raise DataError(f"{_names(self.paths)}: cloud header stamp could not be peeked reliably")
                points, _ = pointcloud2_to_xyzi(msg)
                yield Frame(
                    points=points,
                    pose=self.poses[i],
                    stamp=float(_seconds(stamp)),
                    cmd_vel=None if self.cmd_vel is None else self.cmd_vel[i],
                    meas_vel=None if self.meas_vel is None else self.meas_vel[i],
                    index=i,
                )
                if not pending:  # every wanted scan delivered: the rest of the bag need not be read
                    break
        if pending:
            log.warning(
                "%s: %d usable scans were not found again on %s", _names(self.paths), len(pending), self.cloud_topic
            )


def _extrinsics(tf: TfTree, base: str, frames: np.ndarray, t_ns: np.ndarray, max_gap_s: float, paths):
    """base <- sensor (M, 4, 4) per scan (frames (M,) str) and status (M,); identity where base is "" or the frame."""
    out = np.tile(np.eye(4), (len(t_ns), 1, 1))
    status = np.zeros(len(t_ns), dtype=np.int8)
    for frame in np.unique(frames):
        sel = frames == frame
        if not base or frame == base or not frame:
            continue
        try:
            out[sel], status[sel] = tf.lookup(base, frame, t_ns[sel], max_gap_s)
        except LookupError as exc:
            raise DataError(
                f"{_names(paths)}: clouds are in frame {frame!r} but poses are of {base!r}, and {exc}; "
                "pass sensor_in_base (4x4 base <- sensor) or record /tf_static"
            ) from None
    return out, status


def read_bag(
    paths: Path | str | Sequence[Path | str],
    cloud_topic: str,
    odom_topic: str | None = None,
    cmd_topic: str | None = None,
    tf_parent: str | None = None,
    tf_child: str | None = None,
    sensor_in_base: np.ndarray | None = None,
    max_pose_gap: float = 0.5,
    max_cmd_age: float = 0.5,
    tf_topic: str = "/tf",
    tf_static_topic: str = "/tf_static",
) -> BagSequence:
    """Index one ROS2 bag or several ROS1 bags: poses and commands per scan (first pass); iterate for Frames.

    Poses: nav_msgs/Odometry on `odom_topic` (world = its frame_id), or else the TF chain `tf_parent` <-
    `tf_child` (default: the cloud's frame) from /tf and /tf_static. If the posed frame (odometry
    child_frame_id, or tf_child) is not the cloud's frame, `sensor_in_base` (4, 4) base <- sensor is
    applied, or else the TF path base <- cloud frame (from /tf_static only with odometry poses).
    Poses are interpolated at each cloud's header stamp; scans outside the pose span, inside a gap longer
    than `max_pose_gap` [s], or not later than the previous usable scan are skipped (`skipped`).
    `cmd_vel`: the latest Twist/TwistStamped at or before the stamp (Twist: bag receive time), zero when
    none is at most `max_cmd_age` [s] old; None without `cmd_topic`. `meas_vel`: the odometry twist
    interpolated at the stamp (None with TF poses or when the odometry twist is all zero).
    """
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    paths = [_resolve_bag_path(p) for p in paths]
    if not paths:
        raise ValueError("read_bag needs at least one bag path")
    if odom_topic is None and tf_parent is None:
        raise ValueError("read_bag needs odom_topic (nav_msgs/Odometry) or tf_parent (pose from /tf)")
    with _Reader(paths) as reader:
        conns = _require_topic(reader, paths, cloud_topic, "cloud_topic", [POINTCLOUD2])
        if odom_topic is not None:
            conns += _require_topic(reader, paths, odom_topic, "odom_topic", [ODOMETRY])
        elif not any(c.topic in (tf_topic, tf_static_topic) for c in reader.connections):
            raise DataError(
                f"{_names(paths)}: no topic {tf_topic!r} or {tf_static_topic!r} (TF poses {tf_parent} <- "
                f"{tf_child or 'cloud frame'}); topics present: {_topics_listing(reader)}"
            )
        if cmd_topic is not None:
            conns += _require_topic(reader, paths, cmd_topic, "cmd_topic", [TWIST, TWIST_STAMPED])
        # With odometry poses only /tf_static is read (for the base <- sensor extrinsic): /tf can be large.
        tf_wanted = [tf_static_topic] + ([tf_topic] if odom_topic is None else [])
        conns += [c for c in reader.connections if c.topic in tf_wanted and c.msgtype == TF_MESSAGE and c not in conns]
        col = _collect(reader, conns, cloud_topic, odom_topic, cmd_topic, (tf_topic, tf_static_topic))

    t_ns = np.asarray(col.cloud_stamps, dtype=np.int64)  # (S,) header stamps [ns]
    frames = np.asarray(col.cloud_frames, dtype=object)  # (S,) frame ids
    info: dict[str, Any] = {"cloud_frame": Counter(col.cloud_frames).most_common(1)[0][0] if len(t_ns) else ""}
    meas = None
    if odom_topic is not None:
        world_base, status, meas, base = _odometry_poses(col, t_ns, max_pose_gap, paths, odom_topic)
        info.update(pose_source="odometry", base_frame=base)
    else:
        base = _strip(tf_child) if tf_child else ""
        world_base, status = _tf_poses(col.tf, _strip(tf_parent), base, frames, t_ns, max_pose_gap, paths)
        info.update(pose_source="tf", base_frame=base or info["cloud_frame"])

    if sensor_in_base is not None:
        extr = np.broadcast_to(np.asarray(sensor_in_base, dtype=np.float64), (len(t_ns), 4, 4))
        ext_status = np.zeros(len(t_ns), dtype=np.int8)
    else:
        extr, ext_status = _extrinsics(col.tf, base, frames, t_ns, max_pose_gap, paths)
    poses = world_base @ extr  # (S, 4, 4) world <- sensor
    status = np.maximum(status, ext_status)

    ok = status == _OK
    increasing = _later_than_previous(t_ns, ok)
    usable = ok & increasing
    skipped = {
        "outside_pose_span": int(np.sum(status == _OUTSIDE)),
        "pose_gap": int(np.sum(status == _GAP)),
        "non_increasing_stamp": int(np.sum(ok & ~increasing)),
    }
    cmd = None if cmd_topic is None else _active_commands(col, t_ns, max_cmd_age)[usable]
    if not usable.all():
        log.info("%s: %d of %d scans usable, skipped %s", _names(paths), int(usable.sum()), len(t_ns), skipped)
    return BagSequence(
        paths,
        cloud_topic,
        t_ns[usable],
        np.ascontiguousarray(poses[usable]),
        cmd,
        None if meas is None else meas[usable],
        skipped,
        len(t_ns),
        info,
    )


def _odometry_poses(col: _Collected, t_ns: np.ndarray, max_gap_s: float, paths, odom_topic: str):
    """world <- base (S, 4, 4), status (S,), measured twist (S, 3) or None, and the base frame id."""
    if not col.odom_stamps:
        raise DataError(f"{_names(paths)}: topic {odom_topic!r} has no messages")
    (world, base), count = col.odom_frames.most_common(1)[0]
    if count < sum(col.odom_frames.values()):
        mixed = sorted(col.odom_frames)
        log.warning("%s: %s mixes frames %s; using %s <- %s", _names(paths), odom_topic, mixed, world, base)
    track = PoseTrack.from_samples(col.odom_stamps, col.odom_trans, col.odom_quat)
    world_base, status = track.interpolate(t_ns, max_gap_s)
    stamps = np.asarray(col.odom_stamps, dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    twist = np.asarray(col.odom_twist, dtype=np.float64)[order]  # (K, 3) [vx, vy, wz] base frame
    meas = None
    if np.any(twist != 0):  # an all-zero twist means the odometry source does not fill it
        keys = (stamps[order] - stamps[order[0]]) * 1e-9  # (K,) [s]
        query = (t_ns - stamps[order[0]]) * 1e-9  # (S,) [s]
        meas = np.stack([np.interp(query, keys, twist[:, j]) for j in range(3)], axis=1)  # (S, 3)
    return world_base, status, meas, base


def _tf_poses(tf: TfTree, world: str, base: str, frames: np.ndarray, t_ns: np.ndarray, max_gap_s: float, paths):
    """world <- base (S, 4, 4) from the TF tree (base '' = each scan's own frame) and status (S,)."""
    world_base = np.tile(np.eye(4), (len(t_ns), 1, 1))
    status = np.zeros(len(t_ns), dtype=np.int8)
    for frame in np.unique(frames) if len(t_ns) else []:
        sel = frames == frame
        try:
            world_base[sel], status[sel] = tf.lookup(world, base or frame, t_ns[sel], max_gap_s)
        except LookupError as exc:
            raise DataError(f"{_names(paths)}: cannot pose the clouds from TF: {exc}") from None
    return world_base, status


def _later_than_previous(t_ns: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Mask (S,): stamp later than every earlier ok scan's (the folder layout needs increasing stamps)."""
    lowest = np.iinfo(np.int64).min
    running = np.maximum.accumulate(np.where(ok, t_ns, lowest)) if len(t_ns) else t_ns
    previous = np.concatenate([[lowest], running[:-1]]) if len(t_ns) else t_ns
    return t_ns > previous


def _active_commands(col: _Collected, t_ns: np.ndarray, max_age_s: float) -> np.ndarray:
    """Command (S, 3) [vx, vy, wz] at each stamp: the latest at or before it, zero if older than max_age_s."""
    cmd = np.zeros((len(t_ns), 3))
    if not col.cmd_stamps:
        return cmd
    order = np.argsort(col.cmd_stamps, kind="stable")
    c_t = np.asarray(col.cmd_stamps, dtype=np.int64)[order]  # (C,) [ns]
    c_v = np.asarray(col.cmd_vals, dtype=np.float64)[order]  # (C, 3)
    j = np.searchsorted(c_t, t_ns, side="right") - 1  # latest command at or before the stamp
    fresh = (j >= 0) & (t_ns - c_t[np.maximum(j, 0)] <= round(max_age_s * _NS))
    cmd[fresh] = c_v[j[fresh]]
    return cmd


# ----------------------------------------------------------------------------- conversion


def convert_bags(
    paths: Path | str | Sequence[Path | str],
    out_dir: Path | str,
    cloud_topic: str,
    odom_topic: str | None = None,
    cmd_topic: str | None = None,
    *,
    tf_parent: str | None = None,
    tf_child: str | None = None,
    sensor_in_base: np.ndarray | None = None,
    max_pose_gap: float = 0.5,
    max_cmd_age: float = 0.5,
    sequence: str | None = None,
    layout: str = "rellis",
    overwrite: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Convert bag(s) to one folder sequence `out_dir/<sequence or bag name>`; returns a flat summary.

    See `read_bag` for the topic and pose arguments. The summary holds `sequence`, `path`, `scans_in_bag`,
    `scans_written`, `scans_skipped` and `skipped_<reason>` for every reason in `SKIP_REASONS`.
    An existing non-empty sequence folder is an error unless `overwrite`.
    """
    from tqdm import tqdm

    from gsat.data.kitti import LAYOUTS, SequenceWriter

    seq = read_bag(
        paths,
        cloud_topic,
        odom_topic=odom_topic,
        cmd_topic=cmd_topic,
        tf_parent=tf_parent,
        tf_child=tf_child,
        sensor_in_base=sensor_in_base,
        max_pose_gap=max_pose_gap,
        max_cmd_age=max_cmd_age,
    )
    name = sequence or seq.name
    seq_dir = Path(out_dir) / name
    if seq_dir.exists() and any(seq_dir.iterdir()) and not overwrite:
        raise DataError(f"{seq_dir}: exists and is not empty (pass overwrite to replace its sequence)")
    if len(seq) == 0:
        raise DataError(
            f"{_names(seq.paths)}: no usable scans on {cloud_topic} ({seq.n_clouds} clouds, skipped {seq.skipped})"
        )
    written = 0
    with (
        SequenceWriter(seq_dir, layout=layout) as writer,
        tqdm(total=len(seq), desc=f"convert {name}", unit="scan", disable=None if progress else True) as bar,
    ):
        for frame in seq:
            writer.add(frame)
            written += 1
            bar.update()
    if overwrite:  # remove scans and labels left over from a longer earlier conversion
        for sub in LAYOUTS[layout]:
            for stale in (seq_dir / sub).glob("*.*"):
                if stale.stem.isdigit() and int(stale.stem) >= written and stale.suffix in (".bin", ".label"):
                    stale.unlink()
    summary: dict[str, Any] = {
        "sequence": name,
        "path": str(seq_dir),
        "pose_source": seq.info.get("pose_source", ""),
        "scans_in_bag": seq.n_clouds,
        "scans_written": written,
        "scans_skipped": seq.n_clouds - written,
    }
    summary.update({f"skipped_{reason}": int(seq.skipped.get(reason, 0)) for reason in SKIP_REASONS})
    log.info("converted %s -> %s: %s", _names(seq.paths), seq_dir, summary)
    return summary
