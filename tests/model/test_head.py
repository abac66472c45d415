"""The head's building blocks: the cell batch norm's layout trick and the integer-draw dropout."""

import pytest
import torch

from gsat.model.head import CellBatchNorm1d, CellDropout


@pytest.mark.parametrize("channels", [8, 12, 16])
def test_cell_batch_norm_matches_batchnorm1d_in_values_gradients_and_statistics(channels):
    torch.manual_seed(0)
    ref, cell = torch.nn.BatchNorm1d(channels), CellBatchNorm1d(channels)
    cell.load_state_dict(ref.state_dict())
    with torch.no_grad():
        for bn in (ref, cell):
            bn.weight.copy_(torch.linspace(-1.0, 2.0, channels))
            bn.bias.copy_(torch.linspace(0.5, -0.5, channels))
    x = (3.0 * torch.randn(500, channels) + 1.0).requires_grad_()
    g = torch.randn(500, channels)
    y_ref = ref(x)
    (y_ref * g).sum().backward()
    gx_ref, x.grad = x.grad.clone(), None
    y = cell(x)
    (y * g).sum().backward()
    assert y.shape == (500, channels)
    torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(x.grad, gx_ref, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cell.weight.grad, ref.weight.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(cell.running_mean, ref.running_mean)
    torch.testing.assert_close(cell.running_var, ref.running_var)
    assert int(cell.num_batches_tracked) == int(ref.num_batches_tracked) == 1
    ref.eval(), cell.eval()
    torch.testing.assert_close(cell(x), ref(x))


def test_cell_dropout_drops_at_rate_p_scales_the_rest_and_is_off_in_eval():
    torch.manual_seed(0)
    d = CellDropout(0.2)
    x = torch.ones(20000, 16)
    y = d.train()(x)
    dropped = (y == 0).float().mean().item()
    assert dropped == pytest.approx(0.2, abs=0.005)  # 320k draws: 4 sigma ~ 0.003
    assert torch.all((y == 0) | torch.isclose(y, torch.tensor(1.25)))
    assert (y == 0).float().mean(dim=0).sub(0.2).abs().max() < 0.02  # every column, not a stripe
    assert torch.equal(d.eval()(x), x)
    torch.manual_seed(1)
    a = d.train()(x)
    torch.manual_seed(1)
    assert torch.equal(d(x), a)  # seeded like torch's own dropout
    with pytest.raises(ValueError):
        CellDropout(1.0)
    odd = d(torch.ones(7, 3))  # numel not a multiple of 4
    assert odd.shape == (7, 3)
