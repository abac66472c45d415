"""Backbone/neck shapes on odd and even grids and the alignment of the x2 upsampling."""

import pytest
import torch

from gsat.model.backbone import Backbone, Neck, upsample_aligned


@pytest.mark.parametrize("nx,ny", [(8, 8), (9, 7), (80, 81), (1, 2)])
def test_neck_returns_the_grid_shape(nx, ny):
    x = torch.randn(2, 16, nx, ny)
    coarse = Backbone()(x)
    assert coarse.shape == (2, 16, (nx + 1) // 2, (ny + 1) // 2)
    q = Neck()(coarse, nx, ny)
    assert q.shape == (2, 32, nx, ny)
    assert (q >= 0).all()  # ReLU before a convex interpolation


@pytest.mark.parametrize("nx", [6, 7])
def test_upsampled_cell_i_reads_coarse_position_i_over_2(nx):
    h = (nx + 1) // 2
    ramp = torch.arange(h, dtype=torch.float32)[None, None, :, None].expand(1, 1, h, 3)  # value = coarse j
    up = upsample_aligned(ramp, nx, 5)
    expected = torch.minimum(torch.arange(nx) / 2.0, torch.tensor(h - 1.0))  # clamped at the border
    torch.testing.assert_close(up[0, 0, :, 0], expected)


@pytest.mark.parametrize(("n_convs", "dilation"), [(3, 1), (3, 2), (1, 3)])
def test_receptive_field_is_3_plus_4_dilation_convs_cells(n_convs, dilation):
    net = Backbone(4, 4, n_convs, dilation).eval()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.abs_()  # positive weights on positive input: every ReLU passes its gradient
    n = 61
    x = (torch.rand(1, 4, n, n) + 0.1).requires_grad_()
    out = net(x)
    c = out.shape[-1] // 2
    out[0, :, c, c].sum().backward()
    rows = torch.nonzero(x.grad[0].abs().sum(0).sum(1)).squeeze(1)  # input rows that reach the output cell
    assert int(rows.max() - rows.min()) + 1 == 3 + 4 * dilation * n_convs
    assert out.shape == (1, 4, (n + 1) // 2, (n + 1) // 2)  # 'same' padding at any dilation


def test_backbone_refuses_a_dilation_below_one():
    with pytest.raises(ValueError, match="dilation"):
        Backbone(dilation=0)
