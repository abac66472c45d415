"""Loss terms against hand computations, cell-set masks of the Table I modes, empty-cell handling."""

import math

import pytest
import torch

from gsat.config import LossConfig
from gsat.losses import (
    CellSets,
    LossParams,
    anomaly_loss,
    cell_sets,
    gsat_loss,
    loss_params,
    reconstruction_loss,
    regression_loss,
)

ZETA = 1e-6
# Seven cells, centre 0, radius 1: two positives, three occupied unlabeled, two empty unlabeled.
LATENT = torch.tensor([[1.0, 0.0], [0.0, 2.0], [0.5, 0.0], [3.0, 0.0], [0.0, 2.0], [0.1, 0.0], [10.0, 0.0]])
SQ = torch.tensor([1.0, 4.0, 0.25, 9.0, 4.0, 0.01, 100.0])
TARGET = torch.tensor([1.0, 0.5, -1.0, -1.0, -1.0, -1.0, -1.0])
OCCUPIED = torch.tensor([True, True, True, True, True, False, False])
TAU = torch.tensor([0.8, 0.5, 0.3, 0.2, 0.4, 0.1, 0.6])
Q = torch.zeros(7, 2)
RECON = torch.tensor([[1.0, 1.0], [2.0, 0.0], [9.0, 9.0], [9.0, 9.0], [9.0, 9.0], [9.0, 9.0], [9.0, 9.0]])
CENTER = torch.zeros(2)


def _loss(mode="normal_anomalous", include_empty=False, **kw):
    params = LossParams(mode=mode, include_empty=include_empty, zeta=ZETA, **kw)
    return gsat_loss(LATENT, TAU, RECON, Q, TARGET, OCCUPIED, CENTER, 1.0, params)


def test_masks_of_positive_normal_anomalous_and_empty_cells():
    d = SQ.sqrt()
    s = cell_sets(TARGET, OCCUPIED, d, 1.0, "normal_anomalous")
    assert s.positive.tolist() == [1, 1, 0, 0, 0, 0, 0]
    assert s.unlabeled.tolist() == [0, 0, 1, 1, 1, 0, 0]  # empty cells excluded by default
    assert s.normal.tolist() == [0, 0, 1, 0, 0, 0, 0]
    assert s.anomalous.tolist() == [0, 0, 0, 1, 1, 0, 0]
    s = cell_sets(TARGET, OCCUPIED, d, 1.0, "normal_anomalous", include_empty=True)
    assert s.normal.tolist() == [0, 0, 1, 0, 0, 1, 0]
    assert s.anomalous.tolist() == [0, 0, 0, 1, 1, 0, 1]
    s = cell_sets(TARGET, OCCUPIED, d, 1.0, "all_unlabeled")
    assert s.normal.sum() == 0 and s.anomalous.tolist() == [0, 0, 1, 1, 1, 0, 0]
    s = cell_sets(TARGET, OCCUPIED, d, 1.0, "anomalous_only")
    assert s.normal.sum() == 0 and s.anomalous.tolist() == [0, 0, 0, 1, 1, 0, 0]
    s = cell_sets(TARGET, OCCUPIED, d, None, "none")  # Deep-SVDD needs no radius
    assert s.normal.sum() == 0 and s.anomalous.sum() == 0
    with pytest.raises(RuntimeError):
        cell_sets(TARGET, OCCUPIED, d, None, "anomalous_only")
    with pytest.raises(ValueError):
        cell_sets(TARGET, OCCUPIED, d, 1.0, "bogus")
    wide = cell_sets(TARGET, OCCUPIED, d, 1.0, "normal_anomalous", split_scale=2.5)  # d = 0.5, 3, 2 unlabeled
    assert wide.normal.tolist() == [0, 0, 1, 0, 1, 0, 0]  # the split moves out to split_scale * r
    assert wide.anomalous.tolist() == [0, 0, 0, 1, 0, 0, 0]
    with pytest.raises(ValueError, match="split_scale"):
        LossParams(split_scale=0.0)


def test_each_term_matches_a_hand_computation():
    s = cell_sets(TARGET, OCCUPIED, SQ.sqrt(), 1.0, "normal_anomalous")
    expected_anom = (1 + 4) / 2 + 0.25 + (1 / (9 + ZETA) + 1 / (4 + ZETA)) / 2
    assert anomaly_loss(SQ, s, ZETA).item() == pytest.approx(expected_anom)
    # MSE over the 2 dims, then over the positive cells: ((1+1)/2 + (4+0)/2) / 2
    assert reconstruction_loss(RECON, Q, s.positive, standardize=False).item() == pytest.approx(1.5)
    expected_reg = (0.2**2 + 0.0**2) / 2 + (0.2**2 + 0.4**2) / 2
    assert regression_loss(TAU, TARGET, s).item() == pytest.approx(expected_reg)
    out = _loss()
    assert out.total.item() == pytest.approx(expected_anom + 1.5 + 20 * expected_reg, rel=1e-6)
    assert (out.n_pos, out.n_normal, out.n_anom, out.n_unlabeled) == (2, 1, 2, 3)
    assert out.as_floats()["n_anom"] == 2


def test_table_one_modes():
    pos_pull, pos_reg = 2.5, 0.02
    none = _loss("none")
    assert none.anom.item() == pytest.approx(pos_pull) and none.reg.item() == pytest.approx(pos_reg)
    allu = _loss("all_unlabeled")
    assert allu.anom.item() == pytest.approx(pos_pull + (1 / 0.25 + 1 / 9 + 1 / 4) / 3, rel=1e-5)
    assert allu.reg.item() == pytest.approx(pos_reg + (0.09 + 0.04 + 0.16) / 3)
    only = _loss("anomalous_only")
    assert only.anom.item() == pytest.approx(pos_pull + (1 / 9 + 1 / 4) / 2, rel=1e-5)
    assert only.n_normal == 0 and only.n_anom == 2
    full = _loss("normal_anomalous", include_empty=True)
    assert full.anom.item() == pytest.approx(pos_pull + (0.25 + 0.01) / 2 + (1 / 9 + 1 / 4 + 1 / 100) / 3, rel=1e-5)


def test_lambdas_weight_the_terms():
    out = _loss(lambda_anom=2.0, lambda_recon=0.0, lambda_reg=1.0)
    assert out.total.item() == pytest.approx(2 * out.anom.item() + out.reg.item(), rel=1e-6)
    assert loss_params(LossConfig()) == LossParams()


def test_empty_sets_give_zero_terms_and_finite_gradients():
    z = torch.randn(4, 8, requires_grad=True)
    tau = torch.rand(4, requires_grad=True)
    target = torch.tensor([0.7, 0.7, 0.7, 0.7])  # positives only: no normal, no anomalous cells
    out = gsat_loss(
        z,
        tau,
        torch.zeros(4, 32),
        torch.zeros(4, 32),
        target,
        torch.ones(4, dtype=torch.bool),
        torch.zeros(8),
        1.0,
        LossParams(),
    )
    out.total.backward()
    assert out.n_normal == 0 and out.n_anom == 0
    assert torch.isfinite(z.grad).all() and torch.isfinite(tau.grad).all()
    none = gsat_loss(
        z,
        tau,
        torch.zeros(4, 32),
        torch.zeros(4, 32),
        -torch.ones(4),
        torch.ones(4, dtype=torch.bool),
        torch.zeros(8),
        1.0,
        LossParams(mode="none"),
    )
    assert none.total.item() == 0.0  # no positives either


def test_standardized_reconstruction_target_ignores_the_feature_scale():
    from gsat.losses import reconstruction_target

    q = torch.tensor([[1.0, 10.0], [3.0, 10.0], [5.0, 40.0]])
    t = reconstruction_target(q, eps=0.0)
    sd0 = math.sqrt(8.0 / 3.0)  # population std of (1, 3, 5)
    torch.testing.assert_close(t[:, 0], torch.tensor([-2.0, 0.0, 2.0]) / sd0)
    torch.testing.assert_close(t.mean(0), torch.zeros(2), atol=1e-6, rtol=0)
    recon = torch.randn(3, 2)
    pos = torch.tensor([True, True, False])
    a = reconstruction_loss(recon, q, pos)
    b = reconstruction_loss(recon, 100.0 * q + 7.0, pos)  # the backbone cannot shrink or shift its way out
    assert a.item() == pytest.approx(b.item(), rel=2e-3)  # up to eps


def test_reconstruction_target_is_detached():
    q = torch.randn(3, 32, requires_grad=True)
    recon = torch.randn(3, 32, requires_grad=True)
    loss = reconstruction_loss(recon, q, torch.tensor([True, True, False]))
    loss.backward()
    assert q.grad is None and recon.grad is not None
    assert recon.grad[2].abs().sum() == 0  # the unlabeled cell does not enter


def test_unlabeled_mean_weighs_every_unlabeled_cell_alike():
    s = cell_sets(TARGET, OCCUPIED, SQ.sqrt(), 1.0, "normal_anomalous")  # 1 normal, 2 anomalous cells
    expected = (1 + 4) / 2 + (0.25 + 1 / (9 + ZETA) + 1 / (4 + ZETA)) / 1.5  # sums over N_u / 2 = 1.5
    assert anomaly_loss(SQ, s, ZETA, "unlabeled").item() == pytest.approx(expected)
    # equally large sets: the same as the paper's per-set means
    far = s.anomalous & (SQ > 5)
    even = CellSets(s.positive, s.normal | far, s.normal, far)
    assert anomaly_loss(SQ, even, ZETA, "unlabeled").item() == pytest.approx(
        anomaly_loss(SQ, even, ZETA, "per_set").item())
    # a cell's gradient does not depend on how many cells share its side of the sphere
    z = SQ.clone().requires_grad_(True)
    anomaly_loss(z, s, ZETA, "unlabeled").backward()
    assert z.grad[2].item() == pytest.approx(1 / 1.5)  # the normal cell: d(sq)/1.5
    with pytest.raises(ValueError):
        LossParams(unlabeled_mean="bogus")
    no_unlabeled = CellSets(s.positive, s.unlabeled & False, s.normal & False, s.anomalous & False)
    assert anomaly_loss(SQ, no_unlabeled, ZETA, "unlabeled").item() == pytest.approx(2.5)


def test_reconstruction_of_the_positive_rows_only_gives_the_same_loss():
    torch.manual_seed(0)
    q = torch.randn(7, 2)
    rows = torch.tensor([True, True, False, False, True, False, False])  # the positives and one extra cell
    full = reconstruction_loss(RECON, q, TARGET >= 0)
    part = reconstruction_loss(RECON[rows], q, TARGET >= 0, rows=rows)  # target still z-scored over all 7 cells
    assert part.item() == pytest.approx(full.item(), rel=1e-6)
    params = LossParams(zeta=ZETA)
    a = gsat_loss(LATENT, TAU, RECON, q, TARGET, OCCUPIED, CENTER, 1.0, params)
    b = gsat_loss(LATENT, TAU, RECON[rows], q, TARGET, OCCUPIED, CENTER, 1.0, params, recon_rows=rows)
    assert b.total.item() == pytest.approx(a.total.item(), rel=1e-6)
    missing = torch.tensor([True, False, False, False, True, False, False])  # positive cell 1 not reconstructed
    with pytest.raises(ValueError, match="not reconstructed"):
        gsat_loss(LATENT, TAU, RECON[missing], q, TARGET, OCCUPIED, CENTER, 1.0, params, recon_rows=missing)
