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
