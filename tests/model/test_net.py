"""GSATNet: sizes, cell selection, head BN isolation from empty cells, dense maps, export, overfitting."""

import copy
import warnings

import numpy as np
import pytest
import torch

from gsat.batching import cell_values, collate
from gsat.bev import Grid, pillarize
from gsat.config import ModelConfig
from gsat.hypersphere import Hypersphere, SphereStats
from gsat.losses import LossParams, gsat_loss
from gsat.model import GSATInference, GSATNet, build_model, count_parameters


def _batch(nx=12, ny=11, b=2, seed=0):
    grid = Grid(-nx * 0.15 / 2, -ny * 0.15 / 2, 0.15, nx, ny)
    rng = np.random.default_rng(seed)
    pillars, sups = [], []
    for i in range(b):
        n = 300
        xy = rng.uniform([grid.x_min, grid.y_min], [grid.x_max * 0.2, grid.y_max], (n, 2))  # right part empty
        z = np.where(xy[:, 1] > 0, rng.normal(0, 0.02, n), rng.uniform(0, 1.5, n))  # flat vs clutter
        pillars.append(pillarize(np.c_[xy, z].astype(np.float32), grid, seed=i))
        g = np.full(grid.shape, -1.0, np.float32)
        g[: nx // 3, ny // 2 + 1 :] = 0.9  # visited flat cells
        sups.append(g)
    return collate(pillars, sups)


def test_parameter_count_matches_the_authors_size():
    net = build_model(ModelConfig(cell_skip="none"), 160, 160)  # the authors' layout
    n = count_parameters(net)
    print(f"GSATNet parameters: {n}")
    assert 11_000 <= n <= 12_000  # paper/authors: about 11.5k
    skip = count_parameters(build_model(ModelConfig(), 160, 160)) - n  # the default per-pillar skip
    assert skip == 16 * 32 + 2 * 32  # Linear(16 -> 32) without bias, BN affine


def test_feature_layout_follows_the_config_and_rejects_a_width_it_cannot_read():
    both = build_model(ModelConfig(ground_radius=0.6, permeability=True), 8, 8)
    assert both.pillar_encoder.linear.in_features == 9 and both.ground_feature and both.permeability_feature
    perm = build_model(ModelConfig(permeability=True), 8, 8)
    assert perm.pillar_encoder.linear.in_features == 8 and not perm.ground_feature
    assert build_model(ModelConfig(ground_radius=0.6), 8, 8).ground_feature
    slope = build_model(ModelConfig(permeability=True, slope_radius=0.45), 8, 8)
    assert slope.pillar_encoder.linear.in_features == 9 and slope.slope_feature and not slope.ground_feature
    every = build_model(ModelConfig(ground_radius=0.6, permeability=True, slope_radius=0.45), 8, 8)
    assert every.pillar_encoder.linear.in_features == 10 and every.ground_feature and every.slope_feature
    with pytest.raises(ValueError, match="in_features 10"):
        GSATNet(8, 8, in_features=10)


def test_latent_activation_switch_makes_the_branches_read_z_itself():
    authors = build_model(ModelConfig(), 8, 8).head
    plain = build_model(ModelConfig(latent_activation=False), 8, 8).head
    assert authors.latent_bn is not None and plain.latent_bn is None
    torch.manual_seed(0)
    z = torch.randn(5, 8)
    assert torch.equal(plain.eval().latent_act(z), z)


def test_forward_selects_occupied_cells_or_all_cells():
    batch = _batch()
    net = GSATNet(batch.grid.nx, batch.grid.ny)
    out = net(batch.features, batch.coords, batch.counts, batch.batch_size)
    p = len(batch.counts)
    assert out.q.shape == (p, 32) and out.latent.shape == (p, 8) and out.recon.shape == (p, 32)
    assert out.tau.shape == (p,) and ((out.tau > 0) & (out.tau < 1)).all()
    assert torch.equal(out.cells, batch.coords) and out.occupied.all()
    full = net(batch.features, batch.coords, batch.counts, batch.batch_size, include_empty=True)
    assert full.cells.shape == (batch.batch_size * batch.grid.nx * batch.grid.ny, 3)
    assert torch.equal(full.occupied, cell_values(batch.occupancy, full.cells))
    # Reconstruct only where asked (training: the positives); the first two rows always (batch norm).
    where = batch.supervision >= 0
    part = net(batch.features, batch.coords, batch.counts, batch.batch_size, recon_where=where)
    rows = cell_values(where, batch.coords)
    rows[:2] = True
    assert torch.equal(part.recon_rows, rows) and part.recon.shape == (int(rows.sum()), 32)
    assert out.recon_rows is None


@pytest.mark.parametrize(("nx", "ny"), [(12, 11), (11, 12), (12, 12), (11, 11)])
def test_unpadded_neck_map_gives_the_padded_maps_cells(nx, ny):
    """The training forward reads q from the neck's map before its replicated last row / column."""
    batch = _batch(nx, ny)
    net = GSATNet(nx, ny).eval()
    cells = torch.cat([batch.coords, torch.tensor([[0, nx - 1, ny - 1], [1, nx - 1, 0], [1, 0, ny - 1]])])
    with torch.no_grad():
        pillar = net.pillar_encoder(batch.features, batch.counts)
        padded = net.backbone_map(pillar, batch.coords, batch.batch_size)  # (B, D, nx, ny)
        short = net.backbone_map(pillar, batch.coords, batch.batch_size, pad=False)  # (B, D, 2h-1, 2w-1)
    assert padded.shape[-2:] == (nx, ny) and short.shape[-2:] == (nx - 1 + nx % 2, ny - 1 + ny % 2)
    assert torch.equal(net.gather_cells(short, cells), net.gather_cells(padded, cells))
    with pytest.raises(ValueError, match="does not fit"):
        net.gather_cells(short[:, :, :-2], cells)


def test_empty_cells_do_not_reach_the_head_bn_statistics():
    batch = _batch()
    torch.manual_seed(0)
    net = GSATNet(batch.grid.nx, batch.grid.ny).train()
    out = net(batch.features, batch.coords, batch.counts, batch.batch_size)
    bn = net.head.encoder[0][1]
    h = net.head.encoder[0][0](out.q).detach()  # (P, 16) pre-BN activations of the occupied cells
    torch.testing.assert_close(bn.running_mean, bn.momentum * h.mean(0))
    # Running on all cells (the include_empty mode) would give different statistics.
    torch.manual_seed(0)
    net2 = GSATNet(batch.grid.nx, batch.grid.ny).train()
    net2(batch.features, batch.coords, batch.counts, batch.batch_size, include_empty=True)
    assert not torch.allclose(net2.head.encoder[0][1].running_mean, bn.running_mean)


def test_dense_maps_agree_with_the_cell_forward_and_mark_empty_unknown():
    batch = _batch()
    net = GSATNet(batch.grid.nx, batch.grid.ny).eval()
    center = torch.randn(8)
    with torch.no_grad():
        out = net(batch.features, batch.coords, batch.counts, batch.batch_size)
        maps = net.dense_maps(batch.features, batch.coords, batch.counts, batch.batch_size, center)
        full = net.dense_maps(batch.features, batch.coords, batch.counts, batch.batch_size, center, False)
    assert maps.tau.shape == (2, batch.grid.nx, batch.grid.ny) and maps.latent.shape[-1] == 8
    assert torch.equal(maps.occupied, batch.occupancy)
    assert torch.isnan(maps.tau[~batch.occupancy]).all() and not torch.isnan(maps.tau[batch.occupancy]).any()
    torch.testing.assert_close(cell_values(maps.tau, out.cells), out.tau)
    torch.testing.assert_close(cell_values(maps.distance, out.cells), (out.latent - center).norm(dim=1))
    torch.testing.assert_close(full.tau[batch.occupancy], maps.tau[batch.occupancy])
    assert not torch.isnan(full.tau).any()


@pytest.mark.parametrize("nx,ny,include_empty,cell_skip", [(12, 11, False, "none"), (11, 12, True, "none"),
                                                           (12, 11, False, "pillar"), (11, 12, True, "pillar"),
                                                           (12, 11, False, "stats"), (11, 12, True, "stats")])
def test_eval_features_give_the_eval_mode_latents_of_the_training_forward(nx, ny, include_empty, cell_skip):
    batch = _batch(nx, ny)
    torch.manual_seed(0)
    net = GSATNet(nx, ny, cell_skip=cell_skip)
    for m in net.modules():  # non-trivial running statistics and affine parameters in every BN
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(-1.5, 1.5)  # negative scales too
            m.bias.data.uniform_(-0.5, 0.5)
    net.train()
    out = net(batch.features, batch.coords, batch.counts, batch.batch_size, include_empty, eval_features=True)
    assert out.latent_eval is not None and not out.latent_eval.requires_grad
    assert all(m.training for m in net.modules())
    reference = copy.deepcopy(net).eval()  # the BN statistics after this forward's update, as it maps
    with torch.no_grad():
        maps = reference.dense_maps(batch.features, batch.coords, batch.counts, batch.batch_size, torch.zeros(8),
                                    empty_unknown=False)
    want = maps.latent[out.cells[:, 0], out.cells[:, 1], out.cells[:, 2]]  # (N, 8)
    torch.testing.assert_close(out.latent_eval, want, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out.latent, want, atol=1e-3)  # training mode (batch statistics, dropout) differs


def test_single_scan_inference_wrapper_matches_and_exports_to_onnx(tmp_path):
    batch = _batch(b=1)
    net = GSATNet(batch.grid.nx, batch.grid.ny)
    inf = GSATInference(net, torch.randn(8))
    inf.train()  # stays in eval mode
    assert not net.training
    args = (batch.features, batch.coords[:, 1:], batch.counts)
    with torch.no_grad():
        tau, dist, latent = inf(*args)
        ref = net.dense_maps(batch.features, batch.coords, batch.counts, 1, inf.center)
    torch.testing.assert_close(tau, ref.tau[0], equal_nan=True)
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    path = tmp_path / "gsat.onnx"
    names = ["features", "coords", "counts"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            inf,
            args,
            str(path),
            opset_version=17,
            input_names=names,
            output_names=["tau", "distance", "latent"],
            dynamic_axes={n: {0: "P"} for n in names},
            dynamo=False,
        )
    sess = ort.InferenceSession(str(path))
    half = len(batch.counts) // 2  # a different number of pillars than at export time
    small = [a[:half].numpy() for a in args]
    got = sess.run(None, dict(zip(names, small, strict=True)))
    with torch.no_grad():
        want = inf(*[torch.from_numpy(a) for a in small])
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-5)


def test_tiny_model_overfits_a_tiny_batch():
    torch.manual_seed(0)
    batch = _batch(nx=16, ny=16)
    net = GSATNet(16, 16)
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    sphere = Hypersphere(8)
    params = LossParams()
    target = cell_values(batch.supervision, batch.coords)

    def refresh():
        net.eval()
        with torch.no_grad():
            z = net(batch.features, batch.coords, batch.counts, 2).latent[target >= 0]
        stats = SphereStats(8)
        stats.add(z)
        sphere.update_center(stats.mean_latent(), 0)
        stats = SphereStats(8)
        stats.add(z, sphere.center)
        sphere.update_radius(stats.mean_distance())
        net.train()

    losses = []
    for step in range(30):
        if step % 10 == 0:
            refresh()
        out = net(batch.features, batch.coords, batch.counts, 2)
        loss = gsat_loss(
            out.latent, out.tau, out.recon, out.q, target, out.occupied, sphere.center, sphere.radius, params
        )
        opt.zero_grad()
        loss.total.backward()
        opt.step()
        losses.append(loss.total.item())
    print("losses", np.round(losses, 3))
    assert np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3])


def test_runs_under_autocast():
    """Mixed precision (CPU bf16 here; CUDA fp16 in training): forward, loss, backward and dense maps."""
    batch = _batch()
    net = GSATNet(batch.grid.nx, batch.grid.ny)
    target = cell_values(batch.supervision, batch.coords)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(batch.features, batch.coords, batch.counts, 2)
        loss = gsat_loss(out.latent, out.tau, out.recon, out.q, target, out.occupied, torch.zeros(8), 1.0, LossParams())
    assert loss.total.dtype == torch.float32 and torch.isfinite(loss.total)
    loss.total.backward()
    net.eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        maps = net.dense_maps(batch.features, batch.coords, batch.counts, 2, torch.zeros(8))
    assert torch.isfinite(maps.tau[batch.occupancy]).all()


def test_cell_dropout_matches_inverted_dropout_statistics():
    from gsat.model.head import CellDropout

    torch.manual_seed(0)
    drop = CellDropout(0.2)
    x = torch.ones(200_000, 4)
    y = drop.train()(x)
    zeroed = (y == 0).float().mean().item()
    assert abs(zeroed - 0.2) < 0.005
    assert torch.allclose(y[y != 0], torch.full_like(y[y != 0], 1.25))
    assert abs(y.mean().item() - 1.0) < 0.01  # expectation preserved
    assert torch.equal(drop.eval()(x), x)
    with pytest.raises(ValueError):
        CellDropout(1.0)


def test_pillar_stats_are_the_means_and_sigma_of_all_points_from_either_layout():
    from gsat.bev import pillar_points
    from gsat.model.net import pillar_stats

    rng = np.random.default_rng(5)
    grid = Grid(0.0, 0.0, 0.15, 4, 4)
    pts = np.c_[rng.uniform(0, 0.6, (400, 2)), rng.normal(-0.5, 0.2, 400)].astype(np.float32)
    pp = pillar_points(pts, grid, max_points=8, seed=0)
    assert pp.counts.max() == 8  # capped pillars: the statistics still cover all their points
    counts = torch.from_numpy(pp.counts.astype(np.int64))
    want = np.c_[-pp.offsets[:, :3], pp.offsets[:, 3]]  # mean x_l, y_l, z and sigma_z [m]
    cell = pp.cell_index()
    for p, c in enumerate(cell[:3]):  # against the points themselves
        ix, iy = divmod(int(c), grid.ny)
        inside = (np.floor(pts[:, 0] / 0.15) == ix) & (np.floor(pts[:, 1] / 0.15) == iy)
        np.testing.assert_allclose(want[p, 2:], [pts[inside, 2].mean(), pts[inside, 2].std()], atol=1e-5)
    padded = pillar_stats(torch.from_numpy(pp.padded().features), counts)
    compact = pillar_stats(torch.from_numpy(pp.point_features()), counts)
    np.testing.assert_allclose(padded.numpy(), want, atol=1e-6)
    np.testing.assert_allclose(compact.numpy(), want, atol=1e-6)
