"""`gsat prepare`: samples from a synthetic drive, caching and skipping what is up to date."""

import numpy as np

from gsat.bev import Grid
from gsat.data.frame import Frame
from gsat.data.kitti import write_sequence
from gsat.data.ontology import Ontology
from gsat.data.prepare import prepare
from gsat.data.samples import list_cached, load_sample, load_sample_arrays
from gsat.supervision import SupervisionParams


def _drive(tmp_path, n=30, pitch=0.0):
    """A robot driving +x at 1 m/s over flat ground (class dirt) with a tree (class 4) at x=+4, y=3."""
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        x0 = 0.1 * i
        ground = np.c_[rng.uniform(-8, 8, (3000, 2)), np.full(3000, -0.5)]
        tree = np.c_[rng.normal([4.0 - x0, 3.0], 0.1, (200, 2)), rng.uniform(-0.5, 2.0, 200)]
        pts = np.r_[ground, tree]
        c, s = np.cos(pitch), np.sin(pitch)
        rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        pts_sensor = pts @ rot  # sensor pitched by `pitch`: p_sensor = R^T p_level
        labels = np.r_[np.full(3000, 1), np.full(200, 4)].astype(np.uint32)
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[0, 3] = x0
        frames.append(Frame(points=np.c_[pts_sensor, np.zeros(len(pts))].astype(np.float32), pose=pose,
                            stamp=0.1 * i, labels=labels, cmd_vel=np.array([1.0, 0, 0]),
                            meas_vel=np.array([0.9, 0, 0])))
    write_sequence(tmp_path / "data" / "00", frames)
    return tmp_path / "data"


def test_prepare_writes_aligned_samples(tmp_path):
    data = _drive(tmp_path, pitch=0.1)
    grid = Grid.centered(12, 12, 0.15)
    cache = tmp_path / "cache"
    (row,) = prepare(data, ["00"], cache, grid, (-2, 2), SupervisionParams(), Ontology(), progress=False)
    assert not row["skipped"] and row["samples"] == 10  # 3 s of driving, one sample per 0.3 s
    files = list_cached(cache, ["00"])
    sample = load_sample(files[0])
    arr = load_sample_arrays(files[0])
    # levelled: the ground is flat at z = -0.5 despite the pitched sensor
    ground = sample.semantic == 1
    np.testing.assert_allclose(sample.points[ground, 2], -0.5, atol=1e-4)
    g = arr["supervision"]
    tau = 1 / (1 + np.exp(20 * (0.5 * 0.01 - 0.2)))
    assert np.allclose(g[g >= 0], tau, atol=1e-6)
    ix, iy = np.nonzero(g >= 0)
    cx, cy = grid.cell_centers()
    assert cx[ix].min() >= 1.5 - 0.6 and np.abs(cy[iy]).max() <= 0.5  # ahead, beyond the near range
    labels = arr["bev_labels"]
    tx, ty, _ = grid.cell_index(np.array([[4.0, 3.0]]))
    assert labels[tx[0], ty[0]] == 2 and (labels == 1).sum() > 1000


def test_prepare_skips_up_to_date_and_rebuilds_on_change(tmp_path):
    data = _drive(tmp_path)
    grid = Grid.centered(12, 12, 0.15)
    cache = tmp_path / "cache"
    args = (data, ["00"], cache, grid, (-2, 2))
    prepare(*args, SupervisionParams(), Ontology(), progress=False)
    (row,) = prepare(*args, SupervisionParams(), Ontology(), progress=False)
    assert row["skipped"]
    (row,) = prepare(*args, SupervisionParams(window=10), Ontology(), progress=False)
    assert not row["skipped"]
    (row,) = prepare(*args, SupervisionParams(window=10), Ontology(), force=True, progress=False)
    assert not row["skipped"]
    (row,) = prepare(*args, SupervisionParams(window=10, past_window=10), Ontology(), progress=False)
    assert not row["skipped"]  # a past window changes the supervision: rebuilt


def test_past_window_puts_positives_behind_the_sensor(tmp_path):
    data = _drive(tmp_path)
    grid = Grid.centered(12, 12, 0.15)
    cx, _ = grid.cell_centers()
    xs = {}
    for past in (0, 10):
        cache = tmp_path / f"cache{past}"
        prepare(data, ["00"], cache, grid, (-2, 2), SupervisionParams(past_window=past), Ontology(), progress=False)
        g = load_sample_arrays(list_cached(cache, ["00"])[-1])["supervision"]  # the last scan, 2.7 s along
        xs[past] = cx[np.nonzero(g >= 0)[0]]
    assert xs[0].size == 0 or xs[0].min() > 0  # the paper's window: ahead only (none left at the end)
    assert xs[10].min() < -1.5 and xs[10].min() >= -2.7 - 0.6  # 3 s back along the path, beyond the near range


def test_a_cache_given_as_data_warns_when_its_supervision_differs_from_the_config(tmp_path, caplog):
    from gsat.config import Config
    from gsat.data.dataset import ensure_cache

    data = _drive(tmp_path)
    cache = tmp_path / "cache"
    prepare(data, ["00"], cache, Grid.centered(12, 12, 0.15), (-2, 2), SupervisionParams(), Ontology(),
            progress=False)
    cfg = Config()
    with caplog.at_level("WARNING"):
        assert ensure_cache(cache, ["00"], tmp_path / "unused", cfg, progress=False) == cache
    assert not caplog.records  # prepared with the config's settings
    cfg.supervision.window_unit = "frames"
    with caplog.at_level("WARNING"):
        ensure_cache(cache, ["00"], tmp_path / "unused", cfg, progress=False)
    (rec,) = caplog.records
    assert "00/index.json" in rec.message
    assert "window_unit 'samples' in the cache, 'frames' in the config" in rec.message
    index = cache / "00" / "index.json"  # a cache of an older gsat: no record at all
    index.write_text(index.read_text().replace('"supervision"', '"unrecorded"'))
    caplog.clear()
    with caplog.at_level("WARNING"):
        ensure_cache(cache, ["00"], tmp_path / "unused", Config(), progress=False)
    assert "did not record its supervision" in caplog.records[0].message


def test_a_cache_recorded_before_a_setting_existed_has_its_default(tmp_path, caplog):
    import json

    from gsat.config import Config
    from gsat.data.dataset import ensure_cache

    data = _drive(tmp_path)
    cache = tmp_path / "cache"
    prepare(data, ["00"], cache, Grid.centered(12, 12, 0.15), (-2, 2), SupervisionParams(), Ontology(),
            progress=False)
    index = cache / "00" / "index.json"
    record = json.loads(index.read_text())
    del record["supervision"]["past_window"]  # as written before `past_window` existed
    index.write_text(json.dumps(record))
    cfg = Config()
    with caplog.at_level("WARNING"):
        ensure_cache(cache, ["00"], tmp_path / "unused", cfg, progress=False)
    assert not caplog.records  # the default (0) is what that cache was made with
    cfg.supervision.past_window = 5
    with caplog.at_level("WARNING"):
        ensure_cache(cache, ["00"], tmp_path / "unused", cfg, progress=False)
    (rec,) = caplog.records
    assert "past_window 0 in the cache, 5 in the config" in rec.message
