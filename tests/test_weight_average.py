"""Weight averaging: the mean of the snapshots, a copy that holds it, the window, checkpoint round trip."""

import pytest
import torch

from gsat.weight_average import WeightAverage


def _net(w: float) -> torch.nn.Module:
    net = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.BatchNorm1d(3))
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(w)
        net[1].running_mean.fill_(w)  # a buffer: never averaged
    return net


def test_the_mean_of_the_snapshots_and_a_copy_that_holds_it():
    avg = WeightAverage()
    for epoch, w in enumerate((1.0, 2.0, 6.0)):
        avg.add(_net(w), epoch)
    last = _net(6.0)
    out = avg.averaged_copy(last)
    assert avg.epochs == [0, 1, 2]
    assert all(torch.allclose(p, torch.full_like(p, 3.0)) for p in out.parameters())
    assert torch.equal(out[1].running_mean, last[1].running_mean)  # buffers copied, not averaged
    assert all(torch.equal(p, torch.full_like(p, 6.0)) for p in last.parameters())  # the source untouched


def test_snapshots_are_copies_and_the_window_drops_early_epochs():
    avg, net = WeightAverage(), _net(1.0)
    avg.add(net, 4)
    with torch.no_grad():
        net[0].weight.fill_(5.0)  # training goes on after the snapshot
    avg.add(net, 5)
    avg.add(_net(9.0), 6)
    avg.keep_from(5)
    assert avg.epochs == [5, 6]
    assert torch.allclose(avg.mean()["0.weight"], torch.full((3, 2), 7.0))
    assert torch.allclose(avg.mean()["0.bias"], torch.full((3,), 5.0))


def test_state_round_trip_and_clear_errors(tmp_path):
    avg = WeightAverage()
    avg.add(_net(1.0), 3)
    avg.add(_net(2.0), 7)
    torch.save(avg.state_dict(), tmp_path / "avg.pt")
    back = WeightAverage()
    back.load_state_dict(torch.load(tmp_path / "avg.pt", weights_only=True))
    assert back.epochs == [3, 7]
    assert all(torch.equal(a, b) for a, b in zip(back.mean().values(), avg.mean().values(), strict=True))
    with pytest.raises(ValueError, match="parameters differ"):
        back.add(torch.nn.Linear(2, 2), 8)
    with pytest.raises(RuntimeError, match="no weights"):
        WeightAverage().mean()
