"""Map writers read back through each format's own conventions: npz, nav2 PNG/YAML, OccupancyGrid, GridMap, clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader

from gsat.bev import Grid
from gsat.data.maps import (
    MapBagWriter,
    grid_map_layer_data,
    load_map_npz,
    nav2_image,
    occupancy_grid_data,
    save_map_npz,
    save_nav2_map,
    write_map_bag,
)
from gsat.data.rosbag import decode_pointcloud2, get_typestore
from gsat.fixtures import fixture
from gsat.mapping import LAYERS, LocalMap

NS = 1_000_000_000
STAMP = 1_700_000_123 * NS + 456_789  # [ns]
# Asymmetric grid (nx != ny, not centred) so that a transposed or flipped index cannot pass.
GRID = Grid(x_min=-1.2, y_min=0.45, resolution=0.15, nx=7, ny=5)
CELL = (5, 1)  # [ix, iy] of the unique cell
UNKNOWN_CELL = (0, 4)


def _map(grid: Grid = GRID) -> LocalMap:
    """0.5 everywhere, traversability 1 (cost 0) and elevation 7.25 m only in CELL, NaN in UNKNOWN_CELL."""
    shape = grid.shape
    trav = np.full(shape, 0.5, np.float32)
    trav[CELL] = 1.0
    trav[UNKNOWN_CELL] = np.nan
    elev = np.zeros(shape, np.float32)
    elev[CELL] = 7.25
    elev[UNKNOWN_CELL] = np.nan
    observed = np.isfinite(trav)
    anomaly = np.where(observed, 1.0 - trav, np.nan).astype(np.float32)
    normal = np.where(observed, trav >= 0.5, np.nan).astype(np.float32)
    return LocalMap(grid, trav, anomaly, normal, elev, observed)


def _centre(grid: Grid, cell) -> np.ndarray:
    """Metric centre (2,) [m] of cell [ix, iy] by DESIGN.md."""
    return np.array([grid.x_min + (cell[0] + 0.5) * grid.resolution, grid.y_min + (cell[1] + 0.5) * grid.resolution])


def _messages(path: Path) -> dict[str, list]:
    """topic -> [(bag time [ns], message)] of a bag read back with rosbags' AnyReader."""
    out: dict[str, list] = {}
    store = get_typestore(1 if path.suffix == ".bag" else 2)
    with AnyReader([path], default_typestore=store) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out


def _stamp_ns(header) -> int:
    return header.stamp.sec * NS + header.stamp.nanosec


def _occupancy_position(msg, k: int) -> np.ndarray:
    """Metric centre of OccupancyGrid data index k by its own rules (row-major from info.origin, +x first)."""
    info = msg.info
    col, row = k % info.width, k // info.width
    return np.array([info.origin.position.x + (col + 0.5) * info.resolution,
                     info.origin.position.y + (row + 0.5) * info.resolution])


def _grid_map_position(msg, k: int) -> np.ndarray:
    """Metric centre of GridMap data index k by grid_map's rules (column-major, (0, 0) at +x, +y, pose = centre)."""
    layout = msg.data[0].layout
    assert [d.label for d in layout.dim] == ["column_index", "row_index"]
    rows = layout.dim[1].size  # Eigen rows = cells along x
    i, j = k % rows, k // rows  # column-major: data[j * rows + i]
    info = msg.info
    res = info.resolution
    return np.array([info.pose.position.x + 0.5 * info.length_x - (i + 0.5) * res,
                     info.pose.position.y + 0.5 * info.length_y - (j + 0.5) * res])


def _check_occupancy(msg, grid: Grid, frame: str) -> None:
    assert msg.header.frame_id == frame and _stamp_ns(msg.header) == STAMP
    assert (msg.info.width, msg.info.height) == (grid.nx, grid.ny)
    assert msg.info.resolution == pytest.approx(grid.resolution)
    data = np.asarray(msg.data, dtype=np.int8)
    assert data.dtype == np.int8 and len(data) == grid.nx * grid.ny
    (free,) = np.flatnonzero(data == 0)
    np.testing.assert_allclose(_occupancy_position(msg, free), _centre(grid, CELL), atol=1e-9)
    (unknown,) = np.flatnonzero(data == -1)
    np.testing.assert_allclose(_occupancy_position(msg, unknown), _centre(grid, UNKNOWN_CELL), atol=1e-9)
    assert set(np.unique(data)) == {-1, 0, 50}  # cost = round(100 * (1 - 0.5))


def _check_grid_map(msg, grid: Grid, frame: str, ros1: bool) -> None:
    header = msg.info.header if ros1 else msg.header
    assert header.frame_id == frame and _stamp_ns(header) == STAMP
    assert list(msg.layers) == list(LAYERS) and list(msg.basic_layers) == []
    assert msg.outer_start_index == 0 and msg.inner_start_index == 0
    assert msg.info.length_x == pytest.approx(grid.nx * grid.resolution)
    assert msg.info.length_y == pytest.approx(grid.ny * grid.resolution)
    dims = msg.data[0].layout.dim
    assert [(d.size, d.stride) for d in dims] == [(grid.ny, grid.nx * grid.ny), (grid.nx, grid.nx)]
    elev = np.asarray(msg.data[LAYERS.index("elevation")].data)
    (k,) = np.flatnonzero(elev == np.float32(7.25))
    np.testing.assert_allclose(_grid_map_position(msg, k), _centre(grid, CELL), atol=1e-9)
    trav = np.asarray(msg.data[LAYERS.index("traversability")].data)
    (u,) = np.flatnonzero(np.isnan(trav))
    np.testing.assert_allclose(_grid_map_position(msg, u), _centre(grid, UNKNOWN_CELL), atol=1e-9)
    observed = np.asarray(msg.data[LAYERS.index("observed")].data)
    assert set(np.unique(observed)) == {0.0, 1.0}


# ----------------------------------------------------------------------------- npz and nav2


def test_npz_round_trip_keeps_layers_grid_and_extras(tmp_path):
    m = _map()
    traj = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.1]])
    save_map_npz(tmp_path / "m.npz", m, {"trajectory": traj, "stamp": np.int64(STAMP)})
    back, extra = load_map_npz(tmp_path / "m.npz")
    assert back.grid == m.grid
    for name in LAYERS:
        np.testing.assert_array_equal(getattr(back, name), getattr(m, name))
    assert back.observed.dtype == bool
    np.testing.assert_array_equal(extra["trajectory"], traj)
    assert int(extra["stamp"]) == STAMP
    with pytest.raises(ValueError, match="clashes"):
        save_map_npz(tmp_path / "bad.npz", m, {"nx": 3})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]  # no temporary files left


def test_nav2_png_and_yaml_values_and_orientation(tmp_path):
    from PIL import Image

    m = _map()
    png, yml = save_nav2_map(tmp_path / "maps" / "trav.png", tmp_path / "maps" / "trav.yaml", m)
    doc = yaml.safe_load(yml.read_text())
    assert doc["mode"] == "raw" and doc["negate"] == 0 and doc["image"] == "trav.png"
    assert doc["resolution"] == pytest.approx(0.15) and doc["origin"] == pytest.approx([-1.2, 0.45, 0.0])
    assert 0 < doc["free_thresh"] < doc["occupied_thresh"] < 1
    assert "trinary_costmap: false" in yml.read_text()
    img = np.asarray(Image.open(png))
    assert Image.open(png).mode == "L" and img.shape == (GRID.ny, GRID.nx)
    np.testing.assert_array_equal(img, nav2_image(m))
    ix, iy = CELL
    assert img[GRID.ny - 1 - iy, ix] == 0  # row 0 = top = max y
    assert img[GRID.ny - 1 - UNKNOWN_CELL[1], UNKNOWN_CELL[0]] == 255
    assert (img == 50).sum() == GRID.nx * GRID.ny - 2
    # map_server (raw): cell = pixel if <= 100 else -1, data[width * (height - row - 1) + col]; the lower-left
    # corner of pixel (height - 1, 0) is `origin`.
    loaded = np.empty(GRID.nx * GRID.ny, np.int8)
    for row in range(img.shape[0]):
        for col in range(img.shape[1]):
            v = int(img[row, col])
            loaded[GRID.nx * (GRID.ny - row - 1) + col] = v if v <= 100 else -1
    np.testing.assert_array_equal(loaded, occupancy_grid_data(m))
    k = int(np.flatnonzero(loaded == 0)[0])
    centre = np.array(doc["origin"][:2]) + (np.array([k % GRID.nx, k // GRID.nx]) + 0.5) * doc["resolution"]
    np.testing.assert_allclose(centre, _centre(GRID, CELL), atol=1e-9)


# ----------------------------------------------------------------------------- bags


@pytest.mark.parametrize(("version", "storage", "name"), [(1, "mcap", "maps.bag"), (2, "mcap", "maps"),
                                                         (2, "sqlite3", "maps_sqlite")])
def test_bag_round_trip_cells_land_where_design_says(tmp_path, version, storage, name):
    m = _map()
    yaw = 0.7
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    pose[:3, 3] = [10.0, -3.0, 1.5]
    inside = np.r_[_centre(GRID, CELL), 0.2, 0.01]  # a point in CELL, with intensity
    pts = np.array([inside, [50.0, 50.0, 0.0, 0.02], [*_centre(GRID, (2, 2)), -0.3, 0.03]], np.float32)
    path = tmp_path / name
    with MapBagWriter(path, version, storage) as writer:
        writer.add(m, STAMP, pose=pose, points=pts)
        world = _map(Grid(100.0, -40.0, 0.15, 7, 5))
        writer.add_world(world, STAMP, trajectory=np.array([[100.2, -39.9, 0.0], [100.5, -39.5, 0.1]]))
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # the temporary folder is gone
    msgs = _messages(path)
    for topic in ("/gsat/occupancy_grid", "/gsat/grid_map", "/gsat/points", "/tf", "/gsat/world/grid_map"):
        ((t, _),) = msgs[topic]
        assert t == STAMP  # bag receive time = the scan stamp
    ros1 = version == 1
    _check_occupancy(msgs["/gsat/occupancy_grid"][0][1], GRID, "gsat_local")
    _check_grid_map(msgs["/gsat/grid_map"][0][1], GRID, "gsat_local", ros1)
    _check_occupancy(msgs["/gsat/world/occupancy_grid"][0][1], world.grid, "map")
    _check_grid_map(msgs["/gsat/world/grid_map"][0][1], world.grid, "map", ros1)
    assert len(msgs["/gsat/world/path"][0][1].poses) == 2

    cloud = msgs["/gsat/points"][0][1]
    assert cloud.header.frame_id == "gsat_local" and _stamp_ns(cloud.header) == STAMP
    cols = decode_pointcloud2(cloud)
    assert cols["traversability"].dtype == np.float32
    trav = cols["traversability"].ravel()
    assert trav[0] == 1.0 and np.isnan(trav[1]) and trav[2] == np.float32(0.5)
    np.testing.assert_allclose(cols["intensity"].ravel(), pts[:, 3])

    (tf,) = msgs["/tf"][0][1].transforms
    assert tf.header.frame_id == "map" and tf.child_frame_id == "gsat_local" and _stamp_ns(tf.header) == STAMP
    q = tf.transform.rotation
    assert 2 * np.arctan2(q.z, q.w) == pytest.approx(yaw) and q.x == q.y == 0
    assert [tf.transform.translation.x, tf.transform.translation.y] == pytest.approx([10.0, -3.0])


def test_bag_writer_streams_many_scans_and_is_atomic(tmp_path):
    m = _map()
    path = tmp_path / "seq"
    with MapBagWriter(path, 2) as writer:
        for k in range(20):
            writer.add(m, STAMP + k * NS // 10)
    msgs = _messages(path)
    assert [t for t, _ in msgs["/gsat/grid_map"]] == [STAMP + k * NS // 10 for k in range(20)]
    assert "/tf" not in msgs and "/gsat/points" not in msgs  # no pose, no points: neither is written
    with pytest.raises(FileExistsError):
        MapBagWriter(path, 2)
    broken = tmp_path / "broken.bag"
    with pytest.raises(RuntimeError, match="boom"), MapBagWriter(broken, 1) as writer:
        writer.add(m, STAMP)
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]
    only_world = write_map_bag(tmp_path / "world.bag", m, STAMP, version=1)
    assert set(_messages(only_world)) == {"/gsat/world/occupancy_grid", "/gsat/world/grid_map"}


def test_grid_map_order_matches_the_eth_fixture_layout():
    path = fixture("dem_trav/elevation_map.bag")
    if path is None:
        pytest.skip("../shared/fixtures/dem_trav is absent (a user's fresh clone has no fixtures)")
    ((_, ref),) = _messages(path)["grid_map"]
    layer = np.asarray(ref.data[ref.layers.index("elevation")].data, dtype=np.float32)
    nx, ny = round(ref.info.length_x / ref.info.resolution), round(ref.info.length_y / ref.info.resolution)
    # Invert our storage rule and apply it again: the same bytes, with the fixture's layout dims and strides.
    ours = layer.reshape(ny, nx).T[::-1, ::-1]  # (nx, ny) [ix, iy]
    np.testing.assert_array_equal(grid_map_layer_data(ours), layer)
    from gsat.data.maps import grid_map_msg

    grid = Grid(-0.5 * nx * ref.info.resolution, -0.5 * ny * ref.info.resolution, ref.info.resolution, nx, ny)
    zeros = np.zeros(grid.shape, np.float32)
    msg = grid_map_msg(get_typestore(1), LocalMap(grid, zeros, zeros, zeros, ours, zeros > 0), STAMP, "map")
    want = [(d.label, d.size, d.stride) for d in ref.data[0].layout.dim]
    assert [(d.label, d.size, d.stride) for d in msg.data[0].layout.dim] == want
    assert msg.outer_start_index == ref.outer_start_index and msg.inner_start_index == ref.inner_start_index
    assert list(msg.basic_layers) == list(ref.basic_layers)
    assert (msg.info.length_x, msg.info.length_y) == pytest.approx((ref.info.length_x, ref.info.length_y))
    np.testing.assert_array_equal(np.asarray(msg.data[LAYERS.index("elevation")].data), layer)


def test_map_figures_are_written(tmp_path):
    from PIL import Image

    from gsat.viz.maps import save_map_png, save_methods_png

    m = _map()
    traj = np.array([[-1.0, 0.6, 0.0], [-0.2, 0.9, 0.0], [0.0, 1.1, 0.0]])
    one = save_map_png(tmp_path / "one.png", m, layers=("traversability", "normal"), trajectory=traj, title="t",
                       sensor=True)
    both = save_methods_png(tmp_path / "cmp.png", {"GSAT": m, "DEM-Trav": _map()}, trajectory=traj)
    for path in (one, both):
        with Image.open(path) as img:
            assert img.format == "PNG" and img.width > img.height > 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp.png", "one.png"]
