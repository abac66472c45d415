"""Hypersphere update rules on hand-made latents, the unlabeled split, checkpoints, DDP reduction."""

import math

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gsat.config import HypersphereConfig
from gsat.hypersphere import Hypersphere, SphereStats, hypersphere_params, split_unlabeled


def test_centre_is_the_mean_positive_latent_over_the_whole_pass():
    stats = SphereStats(2)
    stats.add(torch.tensor([[0.0, 0.0], [2.0, 0.0]]))  # batch 1
    stats.add(torch.tensor([[4.0, 6.0]]))  # batch 2
    sphere = Hypersphere(2)
    sphere.update_center(stats.mean_latent(), epoch=0)
    torch.testing.assert_close(sphere.center, torch.tensor([2.0, 2.0]))  # (0+2+4)/3, (0+0+6)/3
    assert sphere.center_epoch == 0 and sphere.center_updates == 1


def test_radius_starts_at_the_mean_distance_then_follows_the_ema():
    sphere = Hypersphere(2, momentum=0.5)
    sphere.update_center(torch.zeros(2), 0)
    stats = SphereStats(2)
    stats.add(torch.tensor([[3.0, 4.0], [1.0, 0.0]]), sphere.center)  # distances 5, 1
    assert stats.mean_distance() == pytest.approx(3.0)
    assert sphere.update_radius(stats.mean_distance()) == pytest.approx(3.0)  # first epoch: r = mean d_p
    assert sphere.update_radius(1.0) == pytest.approx(0.5 * 3.0 + 0.5 * 1.0)  # r+ = eps r- + (1-eps) d
    sphere.momentum = 0.25
    assert sphere.update_radius(6.0) == pytest.approx(0.25 * 2.0 + 0.75 * 6.0)
    assert sphere.radius_updates == 3


def test_centre_is_due_every_k_epochs():
    sphere = Hypersphere(8, center_every=5)
    assert sphere.center_due(3)  # no centre yet
    sphere.update_center(torch.zeros(8), 0)
    assert [e for e in range(12) if sphere.center_due(e)] == [0, 5, 10]


def test_split_normal_inside_or_on_the_sphere_anomalous_outside():
    d = torch.tensor([0.5, 1.0, 1.5, 0.2, 3.0])
    unlabeled = torch.tensor([True, True, True, False, False])
    normal, anomalous = split_unlabeled(d, unlabeled, radius=1.0)
    assert normal.tolist() == [True, True, False, False, False]  # d <= r
    assert anomalous.tolist() == [False, False, True, False, False]  # d > r; positives never split
    sphere = Hypersphere(1)
    with pytest.raises(RuntimeError):
        sphere.split(torch.zeros(5, 1), unlabeled)
    sphere.update_center(torch.zeros(1), 0)
    sphere.update_radius(1.0)
    dist_, n2, a2 = sphere.split(d[:, None], unlabeled)
    torch.testing.assert_close(dist_, d)
    assert torch.equal(n2, normal) and torch.equal(a2, anomalous)


def test_state_dict_round_trip(tmp_path):
    params = hypersphere_params(HypersphereConfig())
    sphere = Hypersphere.from_params(params, 8)
    sphere.update_center(torch.arange(8.0), 10)
    sphere.update_radius(2.0)
    torch.save({"hypersphere": sphere.state_dict()}, tmp_path / "ck.pt")
    again = Hypersphere(8)
    again.load_state_dict(torch.load(tmp_path / "ck.pt")["hypersphere"])
    torch.testing.assert_close(again.center, sphere.center)
    assert again.radius == 2.0 and again.center_epoch == 10 and again.center_updates == 1
    assert (again.center_every, again.momentum) == (5, 0.5)
    with pytest.raises(ValueError):
        Hypersphere(4).load_state_dict(sphere.state_dict())


def test_invalid_statistics_raise():
    with pytest.raises(ValueError):
        SphereStats(8).mean_latent()
    with pytest.raises(ValueError):
        Hypersphere(8).update_radius(math.nan)
    with pytest.raises(ValueError):
        Hypersphere(8).update_center(torch.zeros(3), 0)


def _ddp_worker(rank, world, init_file, out):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    stats = SphereStats(2)
    z = torch.tensor([[1.0, 0.0]]) if rank == 0 else torch.tensor([[3.0, 0.0], [5.0, 0.0]])
    stats.add(z, torch.zeros(2))
    stats.all_reduce()
    out[rank] = torch.tensor([*stats.mean_latent().tolist(), stats.mean_distance(), stats.count])
    dist.destroy_process_group()


def test_statistics_are_reduced_across_ddp_ranks(tmp_path):
    out = torch.zeros(2, 4).share_memory_()
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), out), nprocs=2, join=True)
    for rank in range(2):  # every rank sees the global mean: (1 + 3 + 5) / 3
        torch.testing.assert_close(out[rank], torch.tensor([3.0, 0.0, 3.0, 3.0]))


def test_all_reduce_is_a_no_op_without_distributed():
    stats = SphereStats(2)
    stats.add(torch.ones(4, 2))
    assert stats.all_reduce() is stats and stats.count == 4


def test_rescale_latent_preserves_the_function_and_sets_unit_radius():
    from gsat.hypersphere import rescale_latent
    from gsat.model.head import TraversabilityHead

    torch.manual_seed(0)
    head = TraversabilityHead()
    head.train()
    q = torch.randn(256, 32)
    head(q)  # BN running statistics move away from (0, 1)
    head.eval()
    z0, tau0, rec0 = head(q)
    z0 = z0.detach()
    sphere = Hypersphere(8)
    sphere.update_center(z0[:64].mean(0), 0)
    sphere.update_radius(float(sphere.distance(z0[:64]).mean()))
    inside0 = sphere.distance(z0) <= sphere.radius
    opt = torch.optim.Adam(head.parameters())
    (tau0.sum() + z0.pow(2).sum()).backward()
    opt.step()
    opt.zero_grad()
    with torch.no_grad():
        z0, tau0, rec0 = head(q)
    w = head.encoder[-1].weight
    m0 = opt.state[w]["exp_avg"].clone()
    r0 = sphere.radius
    s = rescale_latent(head, sphere, opt)
    with torch.no_grad():
        z1, tau1, rec1 = head(q)
    assert s == pytest.approx(1.0 / r0)
    assert sphere.radius == 1.0
    torch.testing.assert_close(z1, z0 * s, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(tau1, tau0, rtol=1e-4, atol=1e-5)  # the branches see the same BN output
    torch.testing.assert_close(rec1, rec0, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(opt.state[w]["exp_avg"], m0 / s)
    assert torch.equal(sphere.distance(z1) <= sphere.radius, sphere.distance(z0 * s) <= 1.0)
    assert inside0.any() and (~inside0).any()


def test_rescale_latent_needs_a_ready_sphere():
    from gsat.hypersphere import rescale_latent
    from gsat.model.head import TraversabilityHead

    with pytest.raises(RuntimeError, match="not initialised"):
        rescale_latent(TraversabilityHead(), Hypersphere(8))
