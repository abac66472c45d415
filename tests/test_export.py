"""Deployment: BN-folded net = GSATNet, ONNX export = torch within 1e-4 with metadata, OnnxPredictor = GSATPredictor."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
import torch

from gsat.bev import Grid, pillarize
from gsat.config import Config, config_to_dict
from gsat.export import (
    OUTPUT_NAMES,
    FusedGSATNet,
    export_onnx,
    export_predictor_onnx,
    fuse_for_inference,
    fused_predictor,
    read_metadata,
    sample_aligned,
    synthetic_scan,
)
from gsat.hypersphere import Hypersphere, hypersphere_params
from gsat.mapping import LAYERS
from gsat.model import GSATNet, build_model, upsample_aligned
from gsat.predict import GSATPredictor

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
from gsat.predict import OnnxPredictor  # noqa: E402


def _randomize_bn(net: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial running statistics and affine parameters, so that a wrong BN fold shows."""
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            n = m.num_features
            m.running_mean.copy_(0.5 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + 1.5 * torch.rand(n, generator=g))
            if m.affine:
                m.weight.data.copy_(1 + 0.3 * torch.randn(n, generator=g))
                m.bias.data.copy_(0.3 * torch.randn(n, generator=g))


def _checkpoint(path, length: float = 6.0, seed: int = 0, cell_skip: str | None = None, ground_radius: float = 0.0,
                permeability: bool = False, slope_radius: float = 0.0, overhang_height: float = 0.0):
    """A minimal gsat checkpoint (model, hypersphere, config, grid, epoch) of an untrained network."""
    cfg = Config()
    if cell_skip is not None:
        cfg.model.cell_skip = cell_skip
    cfg.model.ground_radius = ground_radius
    cfg.model.permeability = permeability
    cfg.model.slope_radius = slope_radius
    cfg.pillars.overhang_height = overhang_height
    cfg.grid.length_x = cfg.grid.length_y = length
    grid = Grid.centered(length, length, cfg.grid.resolution)
    torch.manual_seed(seed)
    net = build_model(cfg.model, grid.nx, grid.ny)
    _randomize_bn(net, seed)
    sphere = Hypersphere.from_params(hypersphere_params(cfg.hypersphere), cfg.model.latent_dim)
    sphere.update_center(torch.randn(cfg.model.latent_dim), 0)
    sphere.update_radius(1.3)
    torch.save({"model": net.state_dict(), "hypersphere": sphere.state_dict(), "config": config_to_dict(cfg),
                "grid": asdict(grid), "epoch": 0, "version": "test"}, path)
    return path


def _assert_maps_close(a, b, atol: float) -> None:
    for name in LAYERS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype, name
        if name == "observed":
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_array_equal(np.isnan(x), np.isnan(y), err_msg=name)
            np.testing.assert_allclose(x, y, atol=atol, rtol=0, equal_nan=True, err_msg=name)


@pytest.mark.parametrize(("nx", "ny", "cell_skip", "dilation"),
                         [(24, 20, "none", 1), (23, 17, "none", 1), (23, 17, "pillar", 1), (24, 20, "stats", 1),
                          (23, 17, "pillar", 2)])
def test_fused_network_matches_gsatnet_dense_maps(nx, ny, cell_skip, dilation):
    torch.manual_seed(1)
    net = GSATNet(nx, ny, cell_skip=cell_skip, backbone_dilation=dilation).eval()
    _randomize_bn(net)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    fused = fuse_for_inference(net)
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())  # the original is untouched
    assert not any(isinstance(m, torch.nn.BatchNorm2d | torch.nn.BatchNorm1d) for m in fused.modules())
    grid = Grid(-nx * 0.075, -ny * 0.075, 0.15, nx, ny)
    pts = synthetic_scan(seed=3, n_ground=8000, max_range=5.0, height=0.5)
    pillars = [pillarize(pts, grid, seed=0), pillarize(pts[::3], grid, seed=1)]
    feats = torch.from_numpy(np.concatenate([p.features for p in pillars]))
    coords = torch.from_numpy(np.concatenate([np.c_[np.full(len(p.counts), b), p.coords]
                                              for b, p in enumerate(pillars)]).astype(np.int64))
    counts = torch.from_numpy(np.concatenate([p.counts for p in pillars]).astype(np.int64))
    center = torch.randn(8)
    with torch.inference_mode():
        for empty_unknown in (True, False):
            want = net.dense_maps(feats, coords, counts, 2, center, empty_unknown)
            got = fused.dense_maps(feats, coords, counts, 2, center, empty_unknown)
            for name in ("tau", "distance", "latent", "occupied"):
                torch.testing.assert_close(getattr(got, name), getattr(want, name), atol=1e-5, rtol=0,
                                           equal_nan=True)


@pytest.mark.parametrize(("nx", "ny"), [(8, 6), (7, 5)])
def test_sample_aligned_reads_the_upsampled_map_at_the_cells(nx, ny):
    hidden = torch.randn(2, 3, (nx + 1) // 2, (ny + 1) // 2)
    full = upsample_aligned(hidden, nx, ny)  # (2, 3, nx, ny)
    b, ix, iy = torch.meshgrid(torch.arange(2), torch.arange(nx), torch.arange(ny), indexing="ij")
    cells = torch.stack([b.reshape(-1), ix.reshape(-1), iy.reshape(-1)], 1)
    want = full.permute(0, 2, 3, 1).reshape(-1, 3)
    torch.testing.assert_close(sample_aligned(hidden, cells), want, atol=1e-6, rtol=0)


@pytest.mark.parametrize("cell_skip", ["none", "pillar", "stats"])
def test_onnx_export_of_a_checkpoint_matches_torch_and_carries_metadata(tmp_path, cell_skip):
    ckpt = _checkpoint(tmp_path / "last.pt", cell_skip=cell_skip)
    grid = Grid.centered(4.5, 3.3, 0.15)  # 30 x 22: another grid than the trained 40 x 40
    pts = synthetic_scan(seed=1, n_ground=20000, max_range=6.0, height=0.8)
    summary = export_onnx(ckpt, tmp_path / "gsat.onnx", grid=grid, points=pts)
    for name in OUTPUT_NAMES:
        assert summary[f"max_abs_diff_{name}"] <= 1e-4
    assert summary["max_abs_diff_half_pillars"] <= 1e-4 and summary["pillars"] > 100
    model = onnx.load(str(tmp_path / "gsat.onnx"))
    assert max(op.version for op in model.opset_import if op.domain in ("", "ai.onnx")) >= 17
    assert [i.name for i in model.graph.input] == ["features", "coords", "counts"]
    assert [o.name for o in model.graph.output] == list(OUTPUT_NAMES)
    meta = read_metadata(tmp_path / "gsat.onnx")
    assert (meta["x_min"], meta["y_min"], meta["resolution"], meta["nx"], meta["ny"]) == (
        grid.x_min, grid.y_min, grid.resolution, grid.nx, grid.ny)
    pred = GSATPredictor.from_checkpoint(ckpt, grid)
    np.testing.assert_allclose(meta["center"], pred.center.numpy(), rtol=0, atol=0)
    assert meta["radius"] == pytest.approx(1.3) and (meta["z_min"], meta["z_max"]) == (-2.0, 2.0)
    assert meta["max_points"] == 32 and meta["empty_unknown"] is True
    assert "gsat_version" in meta and meta["source"] == str(ckpt)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gsat.onnx", "last.pt"]  # no temporary files
    with pytest.raises(ValueError, match="opset"):
        export_onnx(ckpt, tmp_path / "old.onnx", opset=13)


@pytest.mark.parametrize(("ground_radius", "permeability", "slope_radius", "overhang_height"),
                         [(0.0, False, 0.0, 0.0), (0.6, False, 0.0, 0.0), (0.6, True, 0.0, 0.0),
                          (0.0, True, 0.45, 0.0), (0.0, True, 0.0, 0.5)])
def test_onnx_predictor_equals_gsat_predictor(tmp_path, ground_radius, permeability, slope_radius, overhang_height):
    ckpt = _checkpoint(tmp_path / "last.pt", seed=2, ground_radius=ground_radius, permeability=permeability,
                       slope_radius=slope_radius, overhang_height=overhang_height)
    torch_pred = GSATPredictor.from_checkpoint(ckpt)  # trained grid, unfused network
    n_in = 7 + (ground_radius > 0) + permeability + (slope_radius > 0)
    assert torch_pred.net.pillar_encoder.linear.in_features == n_in
    export_onnx(ckpt, tmp_path / "gsat.onnx", points=synthetic_scan(seed=0, n_ground=15000, max_range=5.0))
    onnx_pred = OnnxPredictor(tmp_path / "gsat.onnx")
    assert onnx_pred.grid == torch_pred.grid and onnx_pred.radius == pytest.approx(torch_pred.radius)
    assert onnx_pred.ground_radius == ground_radius and onnx_pred.permeability == permeability
    assert onnx_pred.slope_radius == slope_radius and torch_pred.slope_radius == slope_radius
    assert onnx_pred.overhang_height == overhang_height == torch_pred.overhang_height
    if overhang_height > 0:  # a canopy 0.8 m over the ground is dropped
        pts = synthetic_scan(seed=5, n_ground=12000, max_range=5.0, height=1.0)
        rng = np.random.default_rng(0)
        canopy = np.c_[rng.uniform(0.5, 1.5, (300, 2)), np.full(300, -0.2), np.zeros(300)].astype(np.float32)
        pts = np.vstack([pts, canopy])
        plain = GSATPredictor.from_checkpoint(_checkpoint(tmp_path / "plain.pt", seed=2, permeability=permeability))
        high, low = plain.pillar_points(pts), torch_pred.pillar_points(pts)
        assert low.z_max.max() < -0.6 and high.z_max.max() == pytest.approx(-0.2)  # the ground: -1 +- 0.15 m
    for seed in (5, 6):  # scans the export never saw (another number of pillars)
        pts = synthetic_scan(seed=seed, n_ground=12000, max_range=5.0, height=1.0)
        want = torch_pred.predict(pts)
        _assert_maps_close(onnx_pred.predict(pts), want, atol=1e-4)
        _assert_maps_close(fused_predictor(GSATPredictor.from_checkpoint(ckpt)).predict(pts), want, atol=1e-5)
    sparse = synthetic_scan(seed=7, n_ground=150, n_boxes=0, max_range=5.0, height=1.0)  # <= 8 points per pillar
    assert onnx_pred.pillars(sparse).counts.max() <= 8
    _assert_maps_close(onnx_pred.predict(sparse), torch_pred.predict(sparse), atol=1e-4)
    empty = onnx_pred.predict(np.zeros((0, 4), np.float32))
    assert np.isnan(empty.traversability).all() and not empty.observed.any()


def test_onnx_predictor_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="gsat export"):
        OnnxPredictor(tmp_path / "missing.onnx")
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    onnx.save(onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)]),
              str(tmp_path / "other.onnx"))
    with pytest.raises(ValueError, match="metadata lacks"):
        OnnxPredictor(tmp_path / "other.onnx")


def test_export_predictor_without_checkpoint(tmp_path):
    torch.manual_seed(0)
    grid = Grid.centered(3.0, 3.0, 0.15)
    net = GSATNet(grid.nx, grid.ny).eval()
    pred = GSATPredictor(net, torch.zeros(8), 1.0, grid)
    summary = export_predictor_onnx(pred, tmp_path / "m.onnx", points=synthetic_scan(n_ground=5000, max_range=3.0))
    assert summary["opset"] == 17 and summary["max_abs_diff_tau"] <= 1e-4


def test_make_predictor_backends_agree(tmp_path):
    from gsat.export import make_predictor

    (tmp_path / "run").mkdir()
    ckpt = _checkpoint(tmp_path / "run" / "last.pt")
    grid = Grid.centered(3.0, 3.0, 0.15)
    pts = synthetic_scan(seed=4, n_ground=6000, max_range=3.0, height=1.0)
    a = make_predictor("torch", ckpt, grid=grid).predict(pts)
    onnx_pred = make_predictor("onnx", ckpt, grid=grid, cache_dir=tmp_path / "cache")
    assert onnx_pred.path == tmp_path / "cache" / "gsat_20x20.onnx"
    _assert_maps_close(onnx_pred.predict(pts), a, atol=1e-4)
    _assert_maps_close(make_predictor("onnx", onnx_path=onnx_pred.path).predict(pts), a, atol=1e-4)
    with pytest.raises(ValueError, match="exported for"):
        make_predictor("onnx", onnx_path=onnx_pred.path, grid=Grid.centered(4.5, 4.5, 0.15))
    with pytest.raises(ValueError, match="backend"):
        make_predictor("tensorrt", ckpt)


def test_onnx_matches_torch_on_the_real_rellis_scan(tmp_path, rellis_scan):
    from gsat.bench import level_and_crop

    ckpt = _checkpoint(tmp_path / "last.pt", seed=3)
    grid = Grid.centered(8.0, 8.0, 0.15)
    raw = np.fromfile(rellis_scan[0], dtype="<f4").reshape(-1, 4)
    pts = level_and_crop(raw, np.eye(4), grid, (-2.0, 2.0))
    summary = export_onnx(ckpt, tmp_path / "gsat.onnx", grid=grid, points=pts)
    assert summary["pillars"] > 300 and max(summary[f"max_abs_diff_{n}"] for n in OUTPUT_NAMES) <= 1e-4
    _assert_maps_close(OnnxPredictor(tmp_path / "gsat.onnx").predict(pts),
                       GSATPredictor.from_checkpoint(ckpt, grid).predict(pts), atol=1e-4)


@pytest.mark.parametrize(("cell_skip", "ground_radius", "permeability", "slope_radius"),
                         [("none", 0.0, False, 0.0), ("pillar", 0.0, False, 0.0), ("stats", 0.0, False, 0.0),
                          ("pillar", 0.45, False, 0.0), ("stats", 0.45, False, 0.0), ("pillar", 0.0, True, 0.0),
                          ("pillar", 0.45, True, 0.0), ("pillar", 0.45, True, 0.45), ("stats", 0.0, False, 0.45)])
def test_compact_encoder_and_cell_outputs_equal_the_padded_dense_path(cell_skip, ground_radius, permeability,
                                                                       slope_radius):
    torch.manual_seed(4)
    grid = Grid.centered(4.5, 3.0, 0.15)
    n_in = 7 + (ground_radius > 0) + permeability + (slope_radius > 0)
    net = GSATNet(grid.nx, grid.ny, in_features=n_in, cell_skip=cell_skip, permeability=permeability,
                  slope=slope_radius > 0).eval()
    _randomize_bn(net, 4)
    fused = fuse_for_inference(net)
    center = torch.randn(net.latent_dim)
    from gsat.bev import pillar_points

    pp = pillar_points(synthetic_scan(seed=3, n_ground=20000, max_range=3.0, height=1.0), grid,
                       ground_radius=ground_radius, permeability=permeability, slope_radius=slope_radius)
    assert not slope_radius or (pp.slope > 0.05).sum() > 20  # the wavy ground and the boxes' sides
    assert pp.counts.max() == 32 and pp.counts.min() == 1  # capped and single-point pillars
    assert not permeability or (pp.permeability > 0).sum() > 20
    pil = pp.padded()
    assert pil.features.shape[2] == n_in
    offsets = torch.from_numpy(pp.pillar_terms())  # (P, 4 or 5)
    counts = torch.from_numpy(pil.counts.astype(np.int64))
    coords = torch.from_numpy(pil.coords.astype(np.int64))
    coords = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
    with torch.inference_mode():
        want = fused.encode_pillars(torch.from_numpy(pil.features), counts)
        got = fused.encode_pillar_points(torch.from_numpy(pp.points.T), offsets, counts)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
        rows, by_count, widths = pp.slot_order()
        assert sorted(rows.tolist()) == list(range(pp.points.shape[1])) and widths[0] == len(pp.counts)
        slot_major = torch.from_numpy(np.take(pp.points, rows, axis=1).T)
        got_slots = fused.encode_pillar_points(slot_major, offsets, counts,
                                               (torch.from_numpy(by_count), widths.tolist()))
        torch.testing.assert_close(got_slots, got, atol=1e-6, rtol=0)
        dense = net.dense_maps(torch.from_numpy(pil.features), coords, counts, 1, center, True)
        z, tau, dist = fused.cell_outputs(got, torch.from_numpy(pp.cell_index()), center, offsets)
    ix, iy = coords[:, 1], coords[:, 2]
    torch.testing.assert_close(tau, dense.tau[0, ix, iy], atol=1e-5, rtol=0)
    torch.testing.assert_close(dist, dense.distance[0, ix, iy], atol=1e-5, rtol=0)
    torch.testing.assert_close(z, dense.latent[0, ix, iy], atol=1e-5, rtol=0)


def test_predictor_layers_come_from_the_pillars(tmp_path, monkeypatch):
    import gsat.predict
    from gsat.mapping import elevation_layer

    ckpt = _checkpoint(tmp_path / "last.pt", seed=5)
    pred = fused_predictor(GSATPredictor.from_checkpoint(ckpt))
    pts = synthetic_scan(seed=8, n_ground=8000, max_range=4.0, height=1.0)
    pts = pts[np.abs(np.modf(pts[:, :2] / pred.grid.resolution)[0]).min(axis=1) > 1e-3]  # away from cell edges
    local = pred.predict(pts)
    monkeypatch.setattr(gsat.predict, "SLOT_MAJOR_POINTS", 0)  # the slot-major encoder of large scans
    _assert_maps_close(pred.predict(pts), local, atol=1e-6)
    elevation, observed = elevation_layer(pts[(pts[:, 2] >= pred.z_range[0]) & (pts[:, 2] <= pred.z_range[1])],
                                          pred.grid)
    np.testing.assert_array_equal(local.observed, observed)
    np.testing.assert_array_equal(local.elevation, elevation)
    assert np.isfinite(local.traversability[local.observed]).all() and np.isnan(local.anomaly[~local.observed]).all()
    empty = pred.predict(np.zeros((0, 4), np.float32))
    assert np.isnan(empty.traversability).all() and not empty.observed.any()
    one = pred.predict(np.array([[0.01, 0.02, -1.0, 0.5]], np.float32))
    assert one.observed.sum() == 1 and np.isfinite(one.traversability).sum() == 1


def test_the_navigation_benchmark_maps_with_the_folded_network(tmp_path):
    from gsat.navigate import make_method, map_grid

    ckpt = _checkpoint(tmp_path / "last.pt", seed=3)
    method = make_method("gsat", ckpt)
    assert isinstance(method.net, FusedGSATNet) and method.grid == map_grid()
    plain = GSATPredictor.from_checkpoint(ckpt, map_grid())
    pts = synthetic_scan(seed=4, n_ground=15000, max_range=5.0, height=0.8)
    _assert_maps_close(method.predict(pts), plain.predict(pts), atol=1e-5)
