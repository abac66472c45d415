"""Pillar encoder masking, its BN statistics, and the batched scatter to the BEV canvas."""

import pytest
import torch

from gsat.model.pillar_encoder import PillarEncoder, point_mask, scatter_to_canvas


def _pillars(p=50, m=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(p, m, 7, generator=g)
    counts = torch.randint(1, m + 1, (p,), generator=g)
    features = features * point_mask(counts, m)[..., None]  # zero padding, as pillarize produces
    return features, counts


def test_padding_does_not_change_the_output():
    features, counts = _pillars()
    garbage = features + 100.0 * (~point_mask(counts, features.shape[1]))[..., None]  # huge padded slots
    for train in (True, False):
        torch.manual_seed(0)
        enc = PillarEncoder().train(train)
        a = enc(features, counts)
        torch.manual_seed(0)
        enc2 = PillarEncoder().train(train)
        b = enc2(garbage, counts)
        torch.testing.assert_close(a, b)
        if train:
            torch.testing.assert_close(enc.bn.running_mean, enc2.bn.running_mean)
            torch.testing.assert_close(enc.bn.running_var, enc2.bn.running_var)


def test_bn_statistics_come_from_real_points_only():
    features, counts = _pillars()
    enc = PillarEncoder().train()
    enc(features, counts)
    x = enc.linear(features)[point_mask(counts, features.shape[1])]  # (N_real, 16)
    mom = enc.bn.momentum
    torch.testing.assert_close(enc.bn.running_mean, mom * x.mean(0).detach())
    torch.testing.assert_close(enc.bn.running_var, (1 - mom) + mom * x.var(0, unbiased=True).detach())


def test_max_over_points_matches_a_per_pillar_reference():
    features, counts = _pillars(p=6)
    enc = PillarEncoder().eval()
    out = enc(features, counts)
    for i in range(6):  # reference loop in the test only
        y = torch.relu(enc.bn(enc.linear(features[i, : counts[i]])))
        torch.testing.assert_close(out[i], y.max(0).values)


def test_scatter_puts_pillars_at_their_cells():
    feats = torch.arange(3 * 4, dtype=torch.float32).reshape(3, 4) + 1.0  # (P=3, C=4)
    coords = torch.tensor([[0, 1, 2], [1, 0, 0], [1, 4, 3]])  # [b, ix, iy]
    canvas = scatter_to_canvas(feats, coords, batch_size=2, nx=5, ny=4)
    assert canvas.shape == (2, 4, 5, 4)
    for k, (b, ix, iy) in enumerate(coords.tolist()):
        torch.testing.assert_close(canvas[b, :, ix, iy], feats[k])
    assert int((canvas != 0).any(1).sum()) == 3  # nothing else written


def test_export_path_equals_the_sparse_path_in_eval():
    features, counts = _pillars(p=40)
    enc = PillarEncoder()
    enc(features, counts)  # one training step moves the running statistics away from 0 / 1
    enc.eval()
    torch.testing.assert_close(enc.forward_dense(features, counts), enc(features, counts))


@pytest.mark.parametrize("train", [True, False])
def test_max_before_batch_norm_equals_batch_norm_on_every_point(train):
    from gsat.model.pillar_encoder import PillarEncoder

    torch.manual_seed(0)
    enc, ref = PillarEncoder(7, 16), PillarEncoder(7, 16)
    with torch.no_grad():
        enc.bn.weight.uniform_(-1.5, 1.5)  # negative scales take the min branch
        enc.bn.bias.uniform_(-0.5, 0.5)
        enc.bn.running_mean.uniform_(-0.2, 0.2)
        enc.bn.running_var.uniform_(0.5, 2.0)
    ref.load_state_dict(enc.state_dict())
    enc.train(train), ref.train(train)
    counts = torch.randint(1, 9, (300,))
    x = torch.randn(int(counts.sum()), 7) * torch.tensor([0.05, 0.05, 1.0, 0.03, 0.03, 0.2, 0.1]) + 0.3
    a = enc.encode_points(x, counts)
    b = torch.segment_reduce(torch.relu(ref.bn(ref.linear(x))), "max", lengths=counts, unsafe=True)  # BN per point
    torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-4)
    g = torch.randn_like(a)
    (a * g).sum().backward()
    (b * g).sum().backward()
    for pa, pb in zip(enc.parameters(), ref.parameters(), strict=True):
        torch.testing.assert_close(pa.grad, pb.grad, atol=2e-4, rtol=1e-3)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(enc.bn, name), getattr(ref.bn, name), atol=1e-5, rtol=1e-4)


def test_with_eval_gives_the_training_output_and_what_eval_mode_gives_after_the_update():
    torch.manual_seed(1)
    enc = PillarEncoder(7, 16)
    with torch.no_grad():
        enc.bn.weight.uniform_(-1.5, 1.5)  # both signs of the scale
        enc.bn.running_var.uniform_(0.5, 2.0)
    features, counts = _pillars(p=60)
    twin = PillarEncoder(7, 16)
    twin.load_state_dict(enc.state_dict())
    enc.train(), twin.train()
    out, out_eval = enc(features, counts, with_eval=True)
    torch.testing.assert_close(out, twin(features, counts))  # the training output (and update) is unchanged
    assert not out_eval.requires_grad and out.requires_grad
    twin.eval()  # running statistics as this step left them
    torch.testing.assert_close(out_eval, twin(features, counts), atol=1e-6, rtol=1e-5)
    assert not torch.allclose(out_eval, out)  # batch and running statistics differ


def test_pillar_skip_equals_linear_batch_norm_relu_in_values_gradients_and_statistics():
    from gsat.model.pillar_encoder import PillarSkip

    torch.manual_seed(3)
    skip = PillarSkip(4, 8)
    skip.bn.weight.data.uniform_(-1.0, 1.5)  # negative scales too
    skip.bn.bias.data.uniform_(-0.5, 0.5)
    ref = torch.nn.Sequential(torch.nn.Linear(4, 8, bias=False), torch.nn.BatchNorm1d(8), torch.nn.ReLU())
    ref.load_state_dict({"0.weight": skip.linear.weight, **{f"1.{k}": v for k, v in skip.bn.state_dict().items()}})
    rows = torch.randn(500, 4) * torch.tensor([0.05, 0.05, 0.4, 0.2]) + torch.tensor([0.0, 0.0, -0.5, 0.1])
    out, want = skip(rows), ref(rows)
    torch.testing.assert_close(out, want, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(out)
    (out * g).sum().backward()
    (want * g).sum().backward()
    torch.testing.assert_close(skip.linear.weight.grad, ref[0].weight.grad, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(skip.bn.weight.grad, ref[1].weight.grad, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(skip.bn.running_var, ref[1].running_var, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(skip.bn.running_mean, ref[1].running_mean, atol=1e-6, rtol=1e-5)
    skip.eval(), ref.eval()
    torch.testing.assert_close(skip(rows), ref(rows), atol=1e-5, rtol=1e-5)


def test_pillar_skip_passes_batch_norm_gradients_to_rows_that_carry_one():
    from gsat.model.pillar_encoder import PillarSkip

    torch.manual_seed(4)
    skip = PillarSkip(6, 8)
    ref = torch.nn.Sequential(torch.nn.Linear(6, 8, bias=False), torch.nn.BatchNorm1d(8), torch.nn.ReLU())
    ref.load_state_dict({"0.weight": skip.linear.weight, **{f"1.{k}": v for k, v in skip.bn.state_dict().items()}})
    rows = torch.randn(300, 6, requires_grad=True)
    rows_ref = rows.detach().clone().requires_grad_(True)
    g = torch.randn(300, 8)
    (skip(rows) * g).sum().backward()
    (ref(rows_ref) * g).sum().backward()
    torch.testing.assert_close(rows.grad, rows_ref.grad, atol=1e-5, rtol=1e-4)  # through the batch statistics too
    torch.testing.assert_close(skip.linear.weight.grad, ref[0].weight.grad, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(skip.bn.bias.grad, ref[1].bias.grad, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(skip.bn.running_var, ref[1].running_var, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("ties", [False, True])
def test_segment_max_values_and_gradients(ties):
    """SegmentMax = the max of each segment padded with -inf (amax, which splits the gradient of tied rows
    evenly) in value and gradient; without ties also = torch.segment_reduce (whose tie rule is not even)."""
    from gsat.model.pillar_encoder import SegmentMax

    g = torch.Generator().manual_seed(0)
    lengths = torch.randint(1, 6, (40,), generator=g)
    rows = torch.randn(int(lengths.sum()), 5, generator=g, dtype=torch.float64)
    if ties:  # duplicate the first row of every segment with two rows or more
        first = torch.cumsum(lengths, 0) - lengths
        two = first[lengths >= 2]
        rows[two + 1] = rows[two]
    upstream = torch.randn(len(lengths), 5, generator=g, dtype=torch.float64)
    a = rows.clone().requires_grad_()
    ours = SegmentMax.apply(a, lengths)
    (ours * upstream).sum().backward()
    b = rows.clone().requires_grad_()
    mask = point_mask(lengths, int(lengths.max()))  # (P, M)
    padded = torch.full((*mask.shape, 5), -torch.inf, dtype=torch.float64).masked_scatter(mask[..., None], b)
    ref = padded.amax(dim=1)  # (P, 5)
    (ref * upstream).sum().backward()
    assert torch.equal(ours, ref)
    torch.testing.assert_close(a.grad, b.grad, rtol=0, atol=1e-12)
    if not ties:
        c = rows.clone().requires_grad_()
        (torch.segment_reduce(c, "max", lengths=lengths, unsafe=True) * upstream).sum().backward()
        torch.testing.assert_close(a.grad, c.grad, rtol=0, atol=1e-12)


def test_row_product_values_and_gradients_equal_the_matmul():
    """RowProduct = x W^T with autograd's gradients to x and W (its weight gradient is taken as (x^T g)^T)."""
    from gsat.model.pillar_encoder import RowProduct, row_product

    g = torch.Generator().manual_seed(0)
    x = torch.randn(500, 7, generator=g, dtype=torch.float64)
    w = torch.randn(16, 7, generator=g, dtype=torch.float64)
    upstream = torch.randn(500, 16, generator=g, dtype=torch.float64)
    xa, wa = x.clone().requires_grad_(), w.clone().requires_grad_()
    xb, wb = x.clone().requires_grad_(), w.clone().requires_grad_()
    ours = RowProduct.apply(xa, wa)
    ref = xb @ wb.T
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-12)
    (ours * upstream).sum().backward()
    (ref * upstream).sum().backward()
    torch.testing.assert_close(xa.grad, xb.grad, rtol=0, atol=1e-12)
    torch.testing.assert_close(wa.grad, wb.grad, rtol=0, atol=1e-10)
    wc = w.clone().requires_grad_()  # data rows without a gradient (the pillar encoder's points)
    (row_product(x, wc) * upstream).sum().backward()
    torch.testing.assert_close(wc.grad, wb.grad, rtol=0, atol=1e-10)
