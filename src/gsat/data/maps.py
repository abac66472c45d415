"""Map file writers: npz, nav2 map_server (PNG + YAML) and ROS 1 / ROS 2 bags (OccupancyGrid, GridMap, PointCloud2).

Inside gsat a map layer is an (nx, ny) array indexed [ix, iy], ix = floor((x - x_min) / res) (DESIGN.md).
This module is the output boundary where that order becomes each format's own:

  nav2 PNG       pixel (row, col) = (ny - 1 - iy, ix): row 0 is the TOP of the image (max y); map_server
                 flips rows, so `origin` = [x_min, y_min, 0] is the lower-left corner of the lower-left pixel.
                 `mode: raw` keeps pixel values: 0..100 = cost round(100 * (1 - traversability)),
                 255 = unknown (-1 as int8). In nav2's static layer set `trinary_costmap: false` (and keep
                 `negate: 0`), or the graded costs collapse to free / lethal / unknown.
  OccupancyGrid  data[iy * nx + ix], row-major from cell (0, 0) whose corner is `info.origin`
                 (= (x_min, y_min)), +x fastest; width = nx, height = ny; cost as above, -1 unknown.
  GridMap        grid_map (Eigen, column-major, 'rows' along x, 'columns' along y, index (0, 0) at the
                 (+x, +y) corner): cell [ix, iy] is grid_map index (i, j) = (nx - 1 - ix, ny - 1 - iy) and
                 data[j * nx + i]; `info.pose` is the map centre, length_x = nx * res, length_y = ny * res;
                 layout.dim = [column_index (size ny, stride nx*ny), row_index (size nx, stride nx)],
                 outer/inner_start_index 0 (as the ETH fixture `dem_trav/elevation_map.bag`); NaN = unknown.
  PointCloud2    the levelled scan with a per-point float32 `traversability` field (the traversability
                 of the cell the point falls in; NaN outside the grid or in unknown cells).

Frames in the bags (`MapBagWriter`): every per-scan message is in the robot-centric levelled frame
`local_frame` (default `gsat_local`: origin at the sensor, x = sensor heading, z up, roll/pitch removed;
the frame the local map is computed in), and each scan carries a /tf transform `map_frame` <- `local_frame`
(the scan pose's translation and yaw), so RViz or a planner shows the local maps in place in the map frame.
grid_map and nav2 ignore a rotated map pose, which is why local maps are not written yaw-rotated into the
map frame. The fused world map (`add_world`) is axis-aligned in `map_frame` and written once, at the end.
All headers and bag receive times carry the input scan's stamp.

Every file is written atomically (temporary file or folder, then a rename), so a reader never sees half
a map, and `MapBagWriter` streams: it holds one scan's messages at a time, never the sequence.
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import yaml

from gsat.bev import Grid
from gsat.data.kitti import atomic_write_bytes, atomic_write_text
from gsat.data.rosbag import (
    GRID_MAP,
    GRID_MAP_INFO,
    BagWriter,
    _header,
    is_ros1_typestore,
    make_pointcloud2,
    make_tf_message,
    make_transform_stamped,
)
from gsat.mapping import LAYERS, LocalMap, costmap_from_traversability

OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
PATH = "nav_msgs/msg/Path"
UNKNOWN_PIXEL = 255  # nav2 raw mode: any value above 100 reads as -1 (unknown)
GRID_KEYS = ("x_min", "y_min", "resolution", "nx", "ny")

DEFAULT_TOPICS = {
    "occupancy_grid": "/gsat/occupancy_grid",
    "grid_map": "/gsat/grid_map",
    "points": "/gsat/points",
    "tf": "/tf",
    "world_occupancy_grid": "/gsat/world/occupancy_grid",
    "world_grid_map": "/gsat/world/grid_map",
    "world_path": "/gsat/world/path",
}


# ----------------------------------------------------------------------------- npz


def save_map_npz(path: str | Path, local_map: LocalMap, extra: Mapping[str, np.ndarray] | None = None) -> Path:
    """Write every layer (nx, ny), the grid (x_min, y_min, resolution, nx, ny) and `extra` arrays to one npz."""
    arrays: dict[str, np.ndarray] = {name: np.asarray(layer) for name, layer in local_map.layers().items()}
    g = local_map.grid
    arrays.update(x_min=np.float64(g.x_min), y_min=np.float64(g.y_min), resolution=np.float64(g.resolution),
                  nx=np.int64(g.nx), ny=np.int64(g.ny))
    for key, value in (extra or {}).items():
        if key in arrays:
            raise ValueError(f"extra key {key!r} clashes with a layer or grid key of the map npz")
        arrays[key] = np.asarray(value)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_map_npz(path: str | Path) -> tuple[LocalMap, dict[str, np.ndarray]]:
    """The LocalMap of a `save_map_npz` file and its extra arrays."""
    with np.load(Path(path), allow_pickle=False) as npz:
        data = {k: npz[k] for k in npz.files}
    missing = [k for k in (*GRID_KEYS, *LAYERS) if k not in data]
    if missing:
        raise ValueError(f"{path}: not a gsat map npz (lacks {', '.join(missing)})")
    grid = Grid(float(data.pop("x_min")), float(data.pop("y_min")), float(data.pop("resolution")),
                int(data.pop("nx")), int(data.pop("ny")))
    layers = {name: data.pop(name) for name in LAYERS}
    return LocalMap(grid, **layers), data


# ----------------------------------------------------------------------------- nav2 map_server


def nav2_image(local_map: LocalMap) -> np.ndarray:
    """Grayscale image (ny, nx) uint8 for map_server `mode: raw`: cost 0..100, 255 unknown; row 0 = max y."""
    cost = costmap_from_traversability(local_map.traversability)  # (nx, ny) int8, -1 unknown
    image = np.where(cost < 0, UNKNOWN_PIXEL, cost).astype(np.uint8)  # (nx, ny)
    return np.ascontiguousarray(image.T[::-1])  # (ny, nx): row 0 = iy = ny - 1, column = ix


def save_nav2_map(png_path: str | Path, yaml_path: str | Path, local_map: LocalMap,
                  occupied_thresh: float = 0.65, free_thresh: float = 0.25) -> tuple[Path, Path]:
    """Write a nav2 map_server map: 8-bit grayscale PNG (raw costs) and its YAML (origin = lower-left corner).

    The thresholds are required by map_server's YAML parser but unused in raw mode. For graded costs in a
    nav2 costmap, load it in the static layer with `trinary_costmap: false`. The origin is in the map's own
    frame: world coordinates for a fused world map (what map_server serves), the robot-centric levelled
    frame for a local map.
    """
    from PIL import Image  # matplotlib's dependency; local so that the bag writers do not need it

    png_path, yaml_path = Path(png_path), Path(yaml_path)
    buf = io.BytesIO()
    Image.fromarray(nav2_image(local_map)).save(buf, format="PNG")
    atomic_write_bytes(png_path, buf.getvalue())
    g = local_map.grid
    image = os.path.relpath(png_path.resolve(), yaml_path.resolve().parent)  # map_server: relative to the YAML
    doc = {
        "image": image,
        "mode": "raw",
        "resolution": float(g.resolution),
        "origin": [float(g.x_min), float(g.y_min), 0.0],
        "negate": 0,
        "occupied_thresh": float(occupied_thresh),
        "free_thresh": float(free_thresh),
    }
    head = (
        "# gsat traversability costmap for nav2 map_server (or ROS 1 map_server).\n"
        "# mode raw: cell = pixel value; 0..100 = round(100 * (1 - traversability)), 255 = unknown (-1).\n"
        "# Image row 0 is the top (max y); origin is the lower-left corner of the lower-left pixel [m, m, rad].\n"
        "# nav2 static_layer: set `trinary_costmap: false` to keep the graded costs.\n"
    )
    atomic_write_text(yaml_path, head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    return png_path, yaml_path


# ----------------------------------------------------------------------------- ROS messages


def _pose_msg(typestore, position: Sequence[float], quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0)):
    types = typestore.types
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]), z=float(position[2])),
        orientation=types["geometry_msgs/msg/Quaternion"](
            x=float(quat_xyzw[0]), y=float(quat_xyzw[1]), z=float(quat_xyzw[2]), w=float(quat_xyzw[3])
        ),
    )


def _time(typestore, stamp_ns: int):
    return typestore.types["builtin_interfaces/msg/Time"](sec=int(stamp_ns) // 1_000_000_000,
                                                          nanosec=int(stamp_ns) % 1_000_000_000)


def occupancy_grid_data(local_map: LocalMap) -> np.ndarray:
    """OccupancyGrid data (ny * nx,) int8: data[iy * nx + ix] = cost of cell [ix, iy], -1 unknown."""
    return np.ascontiguousarray(costmap_from_traversability(local_map.traversability).T).reshape(-1)


def occupancy_grid_msg(typestore, local_map: LocalMap, stamp_ns: int, frame_id: str, z: float = 0.0):
    """nav_msgs/OccupancyGrid of the costs; info.origin = the (x_min, y_min) corner at height z [m]."""
    g = local_map.grid
    types = typestore.types
    info = types["nav_msgs/msg/MapMetaData"](
        map_load_time=_time(typestore, stamp_ns),
        resolution=float(g.resolution),
        width=int(g.nx),
        height=int(g.ny),
        origin=_pose_msg(typestore, (g.x_min, g.y_min, z)),
    )
    return types[OCCUPANCY_GRID](header=_header(typestore, stamp_ns, frame_id), info=info,
                                 data=occupancy_grid_data(local_map))


def grid_map_layer_data(layer: np.ndarray) -> np.ndarray:
    """grid_map storage (nx * ny,) float32 of a layer (nx, ny): index (i, j) = (nx-1-ix, ny-1-iy) at j * nx + i."""
    return np.ascontiguousarray(np.asarray(layer, dtype=np.float32)[::-1, ::-1].T).reshape(-1)


def grid_map_msg(typestore, local_map: LocalMap, stamp_ns: int, frame_id: str,
                 layers: Sequence[str] = LAYERS, basic_layers: Sequence[str] = (), z: float = 0.0):
    """grid_map_msgs/GridMap of the layers (float32, NaN unknown; `observed` as 0/1); pose = the map centre.

    basic_layers: grid_map's validity layers; the ETH fixture leaves them empty (pass ("traversability",)
    for grid_map's isValid() to follow the known cells).
    """
    g = local_map.grid
    types = typestore.types
    nx, ny = g.nx, g.ny
    dim = types["std_msgs/msg/MultiArrayDimension"]
    layout = types["std_msgs/msg/MultiArrayLayout"](
        dim=[dim(label="column_index", size=ny, stride=nx * ny), dim(label="row_index", size=nx, stride=nx)],
        data_offset=0,
    )
    arrays = local_map.layers()
    data = [types["std_msgs/msg/Float32MultiArray"](layout=layout, data=grid_map_layer_data(arrays[name]))
            for name in layers]
    centre = (g.x_min + 0.5 * nx * g.resolution, g.y_min + 0.5 * ny * g.resolution, z)
    header = _header(typestore, stamp_ns, frame_id)
    info_fields = {"resolution": float(g.resolution), "length_x": float(nx * g.resolution),
                   "length_y": float(ny * g.resolution), "pose": _pose_msg(typestore, centre)}
    common = {"layers": list(layers), "basic_layers": list(basic_layers), "data": data,
              "outer_start_index": 0, "inner_start_index": 0}
    if is_ros1_typestore(typestore):  # ROS 1: the header lives in GridMapInfo
        return types[GRID_MAP](info=types[GRID_MAP_INFO](header=header, **info_fields), **common)
    return types[GRID_MAP](header=header, info=types[GRID_MAP_INFO](**info_fields), **common)


def point_traversability(points: np.ndarray, local_map: LocalMap) -> np.ndarray:
    """Traversability (N,) float32 of the cell each point (N, >=2) falls in; NaN outside the grid or unknown."""
    ix, iy, inside = local_map.grid.cell_index(points)
    out = np.full(len(points), np.nan, dtype=np.float32)
    out[inside] = local_map.traversability[ix[inside], iy[inside]]
    return out


def map_cloud_msg(typestore, points: np.ndarray, local_map: LocalMap, stamp_ns: int, frame_id: str):
    """sensor_msgs/PointCloud2 of points (N, 3|4) in the map's frame with a float32 `traversability` field."""
    pts = np.asarray(points, dtype=np.float32)[:, :4]
    return make_pointcloud2(pts, typestore, frame_id=frame_id, stamp_ns=stamp_ns,
                            fields={"traversability": point_traversability(pts, local_map)}, ouster_padding=False)


def path_msg(typestore, positions: Iterable[Sequence[float]], stamp_ns: int, frame_id: str):
    """nav_msgs/Path through positions (K, 3) [m] (identity orientations), all stamped `stamp_ns`."""
    types = typestore.types
    poses = [types["geometry_msgs/msg/PoseStamped"](header=_header(typestore, stamp_ns, frame_id),
                                                    pose=_pose_msg(typestore, p)) for p in positions]
    return types[PATH](header=_header(typestore, stamp_ns, frame_id), poses=poses)


def local_frame_transform(pose: np.ndarray) -> np.ndarray:
    """map <- levelled robot-centric frame (4, 4): the pose's (4, 4) translation and yaw (roll/pitch removed)."""
    pose = np.asarray(pose, dtype=np.float64)
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    out = np.eye(4)
    out[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    out[:3, 3] = pose[:3, 3]
    return out


# ----------------------------------------------------------------------------- bag writer


class MapBagWriter:
    """Streams maps into a ROS 1 .bag (version=1) or ROS 2 bag folder (version=2, mcap or sqlite3).

    Per scan (`add`): OccupancyGrid, GridMap, the scan as PointCloud2 with `traversability`, and a /tf
    map_frame <- local_frame when a pose is given; `add_world` writes the fused map (and the trajectory as
    nav_msgs/Path) in map_frame once. Topics: `DEFAULT_TOPICS` (override any via `topics`). The bag is
    built in a hidden temporary folder beside `path` and renamed into place by `close()`; an exception
    inside the `with` block leaves nothing at `path`.
    """

    def __init__(self, path: str | Path, version: int = 2, storage: str = "mcap", *, map_frame: str = "map",
                 local_frame: str = "gsat_local", topics: Mapping[str, str] | None = None,
                 layers: Sequence[str] = LAYERS, basic_layers: Sequence[str] = ()):
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path}: exists already; MapBagWriter never overwrites a bag")
        unknown = set(topics or {}) - set(DEFAULT_TOPICS)
        if unknown:
            raise ValueError(f"unknown topic keys {sorted(unknown)}; known: {sorted(DEFAULT_TOPICS)}")
        bad = [name for name in layers if name not in LAYERS]
        if bad:
            raise ValueError(f"unknown layers {bad}; a LocalMap has {LAYERS}")
        self.version, self.storage = version, storage
        self.map_frame, self.local_frame = map_frame, local_frame
        self.topics = {**DEFAULT_TOPICS, **(topics or {})}
        self.layers, self.basic_layers = tuple(layers), tuple(basic_layers)
        self._tmp: Path | None = None
        self._bag: BagWriter | None = None
        self.scans = 0

    @property
    def typestore(self):
        """The rosbags typestore messages are built with (ROS 1 Noetic or latest ROS 2)."""
        if self._bag is None:
            raise RuntimeError(f"{self.path}: MapBagWriter is not open (use it as a context manager)")
        return self._bag.typestore

    def open(self) -> MapBagWriter:
        """Start the bag in a temporary folder beside `path`."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp"))
        self._bag = BagWriter(self._tmp / self.path.name, self.version, self.storage).open()
        return self

    def add(self, local_map: LocalMap, stamp_ns: int, pose: np.ndarray | None = None,
            points: np.ndarray | None = None) -> None:
        """Write one scan's maps; pose (4, 4) map <- sensor (TF), points (N, 3|4) levelled scan (PointCloud2)."""
        ts, stamp = self.typestore, int(stamp_ns)
        bag = self._bag
        if pose is not None:
            tf = make_transform_stamped(ts, stamp, self.map_frame, self.local_frame, local_frame_transform(pose))
            bag.write(self.topics["tf"], make_tf_message(ts, [tf]), stamp)
        bag.write(self.topics["occupancy_grid"], occupancy_grid_msg(ts, local_map, stamp, self.local_frame), stamp)
        bag.write(self.topics["grid_map"], grid_map_msg(ts, local_map, stamp, self.local_frame, self.layers,
                                                        self.basic_layers), stamp)
        if points is not None:
            bag.write(self.topics["points"], map_cloud_msg(ts, points, local_map, stamp, self.local_frame), stamp)
        self.scans += 1

    def add_world(self, world_map: LocalMap, stamp_ns: int, trajectory: np.ndarray | None = None) -> None:
        """Write the fused world map (grid in map_frame coordinates) and optionally the trajectory (K, 3) [m]."""
        ts, stamp = self.typestore, int(stamp_ns)
        self._bag.write(self.topics["world_occupancy_grid"],
                        occupancy_grid_msg(ts, world_map, stamp, self.map_frame), stamp)
        self._bag.write(self.topics["world_grid_map"], grid_map_msg(ts, world_map, stamp, self.map_frame,
                                                                    self.layers, self.basic_layers), stamp)
        if trajectory is not None and len(trajectory):
            self._bag.write(self.topics["world_path"],
                            path_msg(ts, np.asarray(trajectory)[:, :3], stamp, self.map_frame), stamp)

    def close(self) -> Path:
        """Finish the bag and move it to `path`."""
        bag, self._bag = self._bag, None
        if bag is not None:
            built = bag.close()
            os.replace(built, self.path)
        self._cleanup()
        return self.path

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> MapBagWriter:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        bag, self._bag = self._bag, None
        try:
            if bag is not None:
                bag.__exit__(exc_type, exc, tb)
        finally:
            self._cleanup()


def write_map_bag(path: str | Path, world_map: LocalMap, stamp_ns: int, version: int = 2,
                  trajectory: np.ndarray | None = None, **kwargs) -> Path:
    """A bag holding only the world map (OccupancyGrid, GridMap, optional Path) in the map frame."""
    with MapBagWriter(path, version, **kwargs) as writer:
        writer.add_world(world_map, stamp_ns, trajectory)
    return Path(path)
