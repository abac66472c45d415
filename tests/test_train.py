"""Training: loss goes down, run directory contract, checkpoints, exact resume, two-process DDP on gloo."""

import copy
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from gsat.batching import cell_values, collate_items
from gsat.config import Config, ConfigError, config_to_dict, dump_yaml
from gsat.data.dataset import SampleDataset, ensure_cache, model_grid, sample_params, synthetic_drive
from gsat.data.frame import DataError
from gsat.hypersphere import Hypersphere
from gsat.losses import loss_params
from gsat.model import build_model
from gsat.train import (
    DistInfo,
    forward_loss,
    hypersphere_pass,
    load_checkpoint,
    make_loader,
    model_from_checkpoint,
    read_metrics,
    resolve_device,
    train,
)


def tiny_cfg(workers=0, **train):
    """6 m x 6 m grid (40 x 40 cells), batch 4, one intra-op thread: a training epoch takes a fraction of a second."""
    cfg = Config()
    cfg.grid.length_x = cfg.grid.length_y = 6.0
    cfg.evaluation.length_x = cfg.evaluation.length_y = 6.0
    cfg.train.batch_size, cfg.train.workers, cfg.train.threads = 4, workers, 1
    cfg.hypersphere.center_every = 2  # a centre update inside the resumed part too
    for k, v in train.items():
        setattr(cfg.train, k, v)
    return cfg


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A tiny prepared dataset: 12 training scans (flat ground, boxes, straight drive) and 6 validation scans."""
    root = tmp_path_factory.mktemp("train")
    synthetic_drive(root / "data", "00", frames=12, points=2000, extent=5.0, seed=0)
    synthetic_drive(root / "data", "01", frames=6, points=2000, extent=5.0, seed=1, heading=0.5)
    return ensure_cache(root / "data", ["00", "01"], root / "cache", tiny_cfg(), progress=False)


def _same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _objective(net, loader, sphere, cfg) -> float:
    """Mean joint loss over a loader as training computes it (train mode: BN batch statistics), same dropout."""
    net = copy.deepcopy(net).train()
    torch.manual_seed(0)
    with torch.no_grad():
        losses = [forward_loss(net, b, sphere, loss_params(cfg.loss))[1].total.item() for b in loader]
    return float(np.mean(losses))


def test_one_epoch_lowers_the_loss(cache, tmp_path):
    cfg = tiny_cfg()
    train(cache, ["00"], ["00"], tmp_path / "run", cfg, device="cpu", epochs=1, progress=False)
    net, sphere = model_from_checkpoint(load_checkpoint(tmp_path / "run" / "last.pt"))  # + its sphere
    grid = model_grid(cfg)
    plain = SampleDataset(cache, ["00"], sample_params(cfg, grid, train=False, labels=False))
    loader = make_loader(plain, range(12), 4, 0, torch.device("cpu"))
    torch.manual_seed(cfg.train.seed)
    initial = build_model(cfg.model, grid.nx, grid.ny)  # the weights training started from
    before, after = _objective(initial, loader, sphere, cfg), _objective(net, loader, sphere, cfg)
    assert after < 0.95 * before, (before, after)


@pytest.mark.parametrize(("ground_radius", "permeability", "slope_radius"),
                         [(0.6, False, 0.0), (0.6, True, 0.0), (0.0, True, 0.45)])
def test_the_extra_point_features_train_and_map(cache, tmp_path, ground_radius, permeability, slope_radius):
    from gsat.predict import GSATPredictor

    cfg = tiny_cfg()
    cfg.model.ground_radius, cfg.model.permeability = ground_radius, permeability
    cfg.model.slope_radius = slope_radius
    n_in = 7 + (ground_radius > 0) + permeability + (slope_radius > 0)
    train(cache, ["00"], ["01"], tmp_path / "run", cfg, device="cpu", epochs=1, progress=False)
    net, _ = model_from_checkpoint(load_checkpoint(tmp_path / "run" / "last.pt"))
    assert net.pillar_encoder.linear.in_features == n_in
    item = SampleDataset(cache, ["01"], sample_params(cfg, model_grid(cfg), train=True))[0]
    assert item.pillars.n_features == n_in and (item.pillars.ground is not None) == (ground_radius > 0)
    assert (item.pillars.permeability is not None) == permeability
    assert (item.pillars.slope is not None) == (slope_radius > 0)
    pred = GSATPredictor.from_checkpoint(tmp_path / "run" / "last.pt")
    assert pred.ground_radius == ground_radius and pred.permeability == permeability
    assert pred.slope_radius == slope_radius
    scan = np.load(sorted((cache / "01").glob("*.npz"))[0])["points"]
    layers = pred.predict(scan)
    assert np.isfinite(layers.traversability[layers.observed]).all() and layers.observed.sum() > 100


def test_the_overhang_height_reaches_the_samples_pillars(cache):
    from gsat.bev import local_ground

    cfg = tiny_cfg()
    grid = model_grid(cfg)
    plain = SampleDataset(cache, ["01"], sample_params(cfg, grid, train=False, labels=False))[0].pillars
    cfg.pillars.overhang_height = 0.3
    params = sample_params(cfg, grid, train=False, labels=False)
    assert (params.overhang_height, params.overhang_radius) == (0.3, 0.45)
    low = SampleDataset(cache, ["01"], params)[0].pillars
    ground = local_ground(plain.cell_index(), -plain.offsets[:, 2], grid, 0.45)  # under the mean z: a bound
    assert (plain.z_max - ground).max() > 0.5  # the scan holds points well above their ground ...
    assert low.z_max.max() < plain.z_max.max() and len(low.counts) <= len(plain.counts)  # ... which are dropped


def test_run_directory_and_checkpoint_contents(cache, tmp_path):
    cfg = tiny_cfg()
    cfg.hypersphere.center_every = 2
    run = tmp_path / "run"
    summary = train(cache, ["00"], ["01"], run, cfg, device="cpu", epochs=2, seed=7, progress=False)
    assert summary["completed"] == 2 and torch.get_num_threads() >= 1
    cfg.train.seed, cfg.train.epochs, cfg.train.device = 7, 2, "cpu"
    assert (run / "config.yaml").read_text() == dump_yaml(cfg)  # the exact config
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1]
    for key in ("train_loss", "train_anom", "train_recon", "train_reg", "radius", "train_frac_normal",
                "train_frac_anomalous", "val_loss", "val_precision", "val_recall", "val_f1", "val_auroc", "val_cells",
                "val_tau_precision", "val_tau_recall", "val_tau_f1", "val_tau_auroc", "val_min_f1"):
        assert all(np.isfinite(r[key]) for r in rows), key
    # the sphere is re-estimated after each epoch, for the next: the centre after epoch 1 (k = 2), not after 0
    assert not rows[0]["center_updated"] and rows[1]["center_updated"]
    ckpt = load_checkpoint(run / "last.pt")
    for key in ("model", "optimizer", "scheduler", "epoch", "hypersphere", "center", "radius", "rng", "config",
                "version", "grid"):
        assert key in ckpt, key
    assert ckpt["epoch"] == 1 and ckpt["config"] == config_to_dict(cfg)
    assert ckpt["grid"]["nx"] == 40 and ckpt["center"].shape == (8,) and ckpt["radius"] == rows[1]["radius"]
    assert torch.equal(ckpt["hypersphere"]["center"], ckpt["center"])
    assert all(r["val_min_f1"] in (min(r["val_f1"], r["val_tau_f1"]), 0.0) for r in rows)
    best = load_checkpoint(run / "best.pt")["best"]
    assert (run / "best.pt").is_file() and best["metric"] == "val_min_f1"  # train.select = min_f1 (default)
    assert best["value"] == max(r["val_min_f1"] for r in rows)
    assert load_checkpoint(run / "best.pt")["epoch"] == max(rows, key=lambda r: r["val_min_f1"])["epoch"]
    assert yaml.safe_load((run / "config.yaml").read_text())["train"]["seed"] == 7


def test_average_pt_holds_the_mean_of_the_last_epochs_with_its_own_hypersphere_and_resumes_exactly(cache, tmp_path):
    def cfg():
        return tiny_cfg(average_epochs=2)

    summary = train(cache, ["00"], ["01"], tmp_path / "straight", cfg(), device="cpu", epochs=3, progress=False)
    killed = tmp_path / "killed"  # 2 epochs (its window: epochs 0-1), then resumed to 3 (window 1-2)
    train(cache, ["00"], ["01"], killed, cfg(), device="cpu", epochs=2, progress=False)
    epoch1 = load_checkpoint(killed / "last.pt")
    train(cache, ["00"], ["01"], killed, cfg(), device="cpu", epochs=3, resume=True, progress=False)
    straight = tmp_path / "straight"
    avg, last = load_checkpoint(straight / "average.pt"), load_checkpoint(straight / "last.pt")
    assert _same_weights(avg["model"], load_checkpoint(killed / "average.pt")["model"])
    assert avg["metrics"]["averaged_epochs"] == [1, 2] and summary["average"]["averaged_epochs"] == [1, 2]
    assert avg["optimizer"] is None and "val_f1" in avg["metrics"] and avg["radius"] == 1.0
    net, sphere = model_from_checkpoint(avg)
    rescaled = {n for n, p in net.named_parameters() if any(p is q for q in net.head.encoder[-1].parameters())}
    for name, _ in net.named_parameters():
        mean = (epoch1["model"][name] + last["model"][name]) / 2
        if name in rescaled:  # the latent's unit is the averaged network's own radius: a common factor
            ratio = avg["model"][name] / mean
            assert torch.allclose(ratio, ratio.flatten()[0].expand_as(ratio), rtol=1e-4), name
        else:
            assert torch.allclose(avg["model"][name], mean, atol=1e-6), name
    # its BN statistics are its own (recalibrated), not those of the last epoch
    bn = next(n for n in avg["model"] if n.endswith("running_mean"))
    assert not torch.equal(avg["model"][bn], last["model"][bn])
    # the centre is the averaged network's mean positive latent
    ds = SampleDataset(cache, ["00"], sample_params(cfg(), model_grid(cfg()), train=False, labels=False))
    check = Hypersphere(sphere.latent_dim)
    hypersphere_pass(net, make_loader(ds, range(len(ds)), 4, 0, torch.device("cpu")), check, 0, False,
                     torch.device("cpu"), DistInfo())
    assert torch.allclose(check.center, sphere.center, atol=1e-5) and abs(check.radius - 1.0) < 1e-4
    no_avg = train(cache, ["00"], [], tmp_path / "off", tiny_cfg(), device="cpu", epochs=1, progress=False)
    assert "average" not in no_avg and not (tmp_path / "off" / "average.pt").exists()


def test_selection_score_follows_train_select():
    from gsat.train import selection_score

    m = {"val_f1": 0.93, "val_tau_f1": 0.27, "val_min_f1": 0.27}  # a good split, an untrained tau head
    assert selection_score(m, "f1") == 0.93 and selection_score(m, "tau_f1") == 0.27
    assert selection_score(m, "min_f1") == 0.27
    assert selection_score({"val_loss": 1.0}, "min_f1") is None  # no labels: the caller falls back to a loss


def test_an_output_that_calls_every_cell_traversable_scores_zero_for_min_f1():
    from gsat.bev import ANOMALOUS, NORMAL
    from gsat.metrics import BinaryAccumulator
    from gsat.train import informative_f1

    truth = np.r_[np.full(78, NORMAL), np.full(22, ANOMALOUS)].astype(np.uint8)  # 78 % traversable
    everything = BinaryAccumulator()
    everything.add(np.ones(100, bool), truth)
    res = everything.result()
    assert res["f1"] == pytest.approx(2 * 0.78 / 1.78) and informative_f1(res) == 0.0  # F1 0.88, no information
    working = BinaryAccumulator()
    pred = truth == NORMAL
    pred[:30] = False  # misses 30 traversable cells, rejects every obstacle
    working.add(pred, truth)
    res = working.result()
    assert res["f1"] < 0.88 and informative_f1(res) == res["f1"]  # lower F1, but it is the one that works


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_gives_the_weights_of_an_uninterrupted_run(cache, tmp_path, workers):
    cfg = tiny_cfg(workers)
    train(cache, ["00"], ["01"], tmp_path / "straight", cfg, device="cpu", epochs=3, progress=False)
    killed = tmp_path / "killed"
    train(cache, ["00"], ["01"], killed, tiny_cfg(workers), device="cpu", epochs=2, progress=False)
    with open(killed / "metrics.jsonl", "a") as fh:  # killed after logging epoch 2, before its checkpoint
        fh.write(json.dumps({"epoch": 2, "train_loss": -1.0}) + "\n")
    train(cache, ["00"], ["01"], killed, tiny_cfg(workers), device="cpu", epochs=3, resume=True, progress=False)
    a, b = load_checkpoint(tmp_path / "straight" / "last.pt"), load_checkpoint(killed / "last.pt")
    assert _same_weights(a["model"], b["model"])
    assert a["radius"] == b["radius"] and torch.equal(a["center"], b["center"])
    assert [r["epoch"] for r in read_metrics(killed)] == [0, 1, 2]
    assert read_metrics(killed)[2]["train_loss"] == read_metrics(tmp_path / "straight")[2]["train_loss"]


def test_synthetic_obstacles_enter_the_loss_and_resume_exactly(cache, tmp_path):
    def cfg():
        c = tiny_cfg()
        c.augment.obstacles = 2
        return c

    train(cache, ["00"], [], tmp_path / "plain", tiny_cfg(), device="cpu", epochs=2, progress=False)
    train(cache, ["00"], [], tmp_path / "straight", cfg(), device="cpu", epochs=2, progress=False)
    train(cache, ["00"], [], tmp_path / "killed", cfg(), device="cpu", epochs=1, progress=False)
    train(cache, ["00"], [], tmp_path / "killed", cfg(), device="cpu", epochs=2, resume=True, progress=False)
    a, b = load_checkpoint(tmp_path / "straight" / "last.pt"), load_checkpoint(tmp_path / "killed" / "last.pt")
    assert _same_weights(a["model"], b["model"])
    plain, straight = read_metrics(tmp_path / "plain"), read_metrics(tmp_path / "straight")
    assert straight[0]["train_anom"] != plain[0]["train_anom"]  # the synthetic cells' own terms are in the loss


def test_workers_do_not_change_the_result(cache, tmp_path):
    train(cache, ["00"], [], tmp_path / "w0", tiny_cfg(0), device="cpu", epochs=1, progress=False)
    train(cache, ["00"], [], tmp_path / "w2", tiny_cfg(2), device="cpu", epochs=1, progress=False)
    a, b = load_checkpoint(tmp_path / "w0" / "last.pt"), load_checkpoint(tmp_path / "w2" / "last.pt")
    assert _same_weights(a["model"], b["model"]) and a["best"]["metric"] == "train_loss"


@pytest.mark.parametrize("cell_skip", ["none", "stats"])
def test_hypersphere_pass_uses_the_mean_positive_latent(cache, cell_skip):
    """Centre and radius from the BN-folded positive latents = the eval-mode forward's, sample by sample."""
    cfg = tiny_cfg()
    cfg.model.cell_skip = cell_skip
    grid = model_grid(cfg)
    ds = SampleDataset(cache, ["00"], sample_params(cfg, grid, train=False, labels=False))
    loader = make_loader(ds, range(len(ds)), 4, 0, torch.device("cpu"))
    torch.manual_seed(0)
    net = build_model(cfg.model, grid.nx, grid.ny).train()
    with torch.no_grad():  # running statistics away from BN's initial (0, 1), so that folding them matters
        for b in loader:
            net(b.features, b.coords, b.counts, b.batch_size)
    net.eval()
    sphere = Hypersphere(8, center_every=5, momentum=0.5)
    assert hypersphere_pass(net, loader, sphere, 0, False, torch.device("cpu"), DistInfo())
    with torch.no_grad():
        zs = []
        for i in range(len(ds)):  # by hand, one sample at a time
            b = collate_items([ds[i]])
            out = net(b.features, b.coords, b.counts, 1)
            zs.append(out.latent[cell_values(b.supervision, out.cells) >= 0])
        z = torch.cat(zs).double()
    np.testing.assert_allclose(sphere.center.numpy(), z.mean(0).numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sphere.radius, (z - z.mean(0)).norm(dim=1).mean().item(), rtol=1e-5)
    r0 = sphere.radius
    assert not hypersphere_pass(net, loader, sphere, 1, False, torch.device("cpu"), DistInfo())  # no new centre
    np.testing.assert_allclose(sphere.radius, r0, rtol=1e-6)  # EMA of an unchanged mean distance


def test_hypersphere_pass_without_positive_cells_names_the_data_problem(cache):
    from gsat.data.frame import DataError

    cfg = tiny_cfg()
    grid = model_grid(cfg)
    ds = SampleDataset(cache, ["00"], sample_params(cfg, grid, train=False, labels=False))
    batches = list(make_loader(ds, range(len(ds)), 4, 0, torch.device("cpu")))
    for b in batches:
        b.supervision[...] = -1  # nothing driven over
    net = build_model(cfg.model, grid.nx, grid.ny).eval()
    with pytest.raises(DataError, match="no positive cells"):
        hypersphere_pass(net, batches, Hypersphere(8), 0, False, torch.device("cpu"), DistInfo())


def test_device_errors_are_clear():
    assert resolve_device("cpu").type == "cpu" and resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(ConfigError, match="expected auto, cpu"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("cuda:0")


def _one_epoch_model_and_batch(cache, tmp_path):
    """A 1-epoch tiny model, its hypersphere, the loss parameters and a batch of 8 non-augmented samples."""
    cfg = tiny_cfg()
    train(cache, ["00"], [], tmp_path / "run", cfg, device="cpu", epochs=1, progress=False)
    net, sphere = model_from_checkpoint(load_checkpoint(tmp_path / "run" / "last.pt"))
    grid = model_grid(cfg)
    batch = next(iter(make_loader(SampleDataset(cache, ["00"], sample_params(cfg, grid, train=False, labels=False)),
                                  range(8), 8, 0, torch.device("cpu"))))
    return net, sphere, loss_params(cfg.loss), batch


def test_eval_split_uses_the_eval_mode_latents_of_the_training_forward(cache, tmp_path):
    from gsat.train import eval_mode_distance

    net, sphere, lp, batch = _one_epoch_model_and_batch(cache, tmp_path)
    net.train()
    torch.manual_seed(0)
    out, lb = forward_loss(net, batch, sphere, lp, eval_split=True)
    assert net.head.training and all(m.training for m in net.head.modules())  # mode restored
    unlabeled = (cell_values(batch.supervision, out.cells) < 0) & out.occupied
    d_eval = eval_mode_distance(net.head, out.q, sphere.center)
    d_train = sphere.distance(out.latent.detach())
    assert lb.n_normal == int((unlabeled & (d_eval <= sphere.radius)).sum())
    assert lb.n_normal != int((unlabeled & (d_train <= sphere.radius)).sum())  # BN batch statistics, dropout
    lb.total.backward()  # the losses still act on the training-mode latents
    assert net.head.encoder[0][0].weight.grad is not None


def test_eval_split_backbone_splits_by_the_network_as_it_maps(cache, tmp_path):
    import copy

    from gsat.train import eval_mode_distance

    net, sphere, lp, batch = _one_epoch_model_and_batch(cache, tmp_path)
    twin = copy.deepcopy(net).train()
    net.train()
    torch.manual_seed(0)
    out, lb = forward_loss(net, batch, sphere, lp, eval_split=True, eval_backbone=True)
    assert all(m.training for m in net.modules())  # every module's mode restored
    torch.manual_seed(0)
    out_head, lb_head = forward_loss(twin, batch, sphere, lp, eval_split=True)
    for a, b in zip(net.buffers(), twin.buffers(), strict=True):  # the extra forward leaves the BN statistics
        assert torch.equal(a, b)
    reference = copy.deepcopy(net).eval()  # the whole network in eval mode, as `gsat map` runs it
    with torch.no_grad():
        q = reference.gather_cells(reference.feature_map(batch.features, batch.coords, batch.counts,
                                                         batch.batch_size), out.cells)
    d_map = eval_mode_distance(reference.head, q, sphere.center)
    unlabeled = (cell_values(batch.supervision, out.cells) < 0) & out.occupied
    assert lb.n_normal == int((unlabeled & (d_map <= sphere.radius)).sum())
    assert lb.n_normal + lb.n_anom == int(unlabeled.sum())
    assert lb_head.n_normal != lb.n_normal  # the training-mode backbone (batch statistics) splits differently
    lb.total.backward()
    assert all(p.grad is not None for p in net.backbone.parameters())  # the losses train the backbone


def test_resume_without_checkpoint_starts_afresh_and_bad_checkpoints_are_named(cache, tmp_path):
    run = tmp_path / "fresh"
    summary = train(cache, ["00"], [], run, tiny_cfg(), device="cpu", epochs=1, resume=True, progress=False)
    assert summary["completed"] == 1 and load_checkpoint(run / "last.pt")["epoch"] == 0
    (run / "last.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="last.pt"):
        train(cache, ["00"], [], run, tiny_cfg(), device="cpu", epochs=2, resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="none.pt"):
        load_checkpoint(tmp_path / "none.pt")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_on_gloo_matches_the_single_process_hypersphere(cache, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "gsat.cli", "train", "--data", str(cache), "--train-seqs", "00",
           "--val-seqs", "01", "--out", str(run), "--epochs", "1", "--device", "cpu",
           "--set", "grid.length_x=6", "--set", "grid.length_y=6", "--set", "train.batch_size=4",
           "--set", "train.workers=0", "--set", "train.threads=1", "--set", "evaluation.length_x=6",
           "--set", "evaluation.length_y=6", "--set", "hypersphere.calibrate_bn=false",
           "--set", "train.average_epochs=1"]  # the average's BN and hypersphere passes reduce over ranks too
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (row,) = read_metrics(run)
    assert row["train_samples"] == 12  # 6 per rank, summed over ranks
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2
    assert summary["average"]["averaged_epochs"] == [0] and model_from_checkpoint(load_checkpoint(run / "average.pt"))
    # The epoch-0 hypersphere comes from the initial weights: reduced over both shards it equals one process's.
    # (BN calibration off: its running averages depend on how the samples are split into batches)
    cfg = tiny_cfg()
    cfg.hypersphere.calibrate_bn = False
    single = train(cache, ["00"], ["01"], tmp_path / "single", cfg, device="cpu", epochs=1, progress=False)
    a, b = summary["initial_sphere"], single["initial_sphere"]
    np.testing.assert_allclose(a["center"], b["center"], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(a["radius_raw"], b["radius_raw"], rtol=1e-5)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_retain_freed_memory_reuses_big_blocks_instead_of_faulting_them_in():
    import resource

    from gsat.train import retain_freed_memory

    assert retain_freed_memory()
    rows = (40 << 20) // 128  # a 40 MiB (rows, 32) float32 tensor: above glibc's default 32 MiB mmap limit
    for _ in range(3):  # warm-up: the heap grows to hold the block
        torch.ones(rows, 32).add_(1.0)
    faults = []
    for _ in range(5):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        torch.ones(rows, 32).add_(1.0)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    # fresh mmap pages: 10240 faults per allocation (51k in all measured without the setting); one allocation
    # may still grow the heap when earlier tests left it fragmented
    assert sorted(faults)[3] < 2000, faults


def test_frozen_bn_trains_the_features_on_running_statistics_recalibrated_before_each_estimate(cache, tmp_path):
    import copy

    from gsat.train import calibrate_batch_norm, train_epoch

    cfg = tiny_cfg(frozen_bn=True)
    train(cache, ["00"], [], tmp_path / "run", cfg, device="cpu", epochs=2, progress=False)
    net, sphere = model_from_checkpoint(load_checkpoint(tmp_path / "run" / "last.pt"))
    grid = model_grid(cfg)
    plain_set = SampleDataset(cache, ["00"], sample_params(cfg, grid, train=False, labels=False))
    plain = make_loader(plain_set, range(len(plain_set)), 4, 0, torch.device("cpu"))
    again = copy.deepcopy(net)
    calibrate_batch_norm(again, plain, False, torch.device("cpu"), DistInfo())
    for part in ("pillar_encoder", "backbone", "neck"):  # the checkpoint holds calibrated statistics (no dropout
        for a, b in zip(getattr(net, part).buffers(), getattr(again, part).buffers(), strict=True):  # upstream)
            torch.testing.assert_close(a.float(), b.float())
    features = [m for part in (net.pillar_encoder, net.backbone, net.neck) for m in part.modules()
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    before = [m.running_mean.clone() for m in features]
    head_before = net.head.latent_bn.running_mean.clone() if net.head.latent_bn is not None else None
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    train_epoch(net, plain, opt, scaler, sphere, loss_params(cfg.loss), torch.device("cpu"), False, "t", False,
                eval_split=True, frozen_bn=True)
    for m, b in zip(features, before, strict=True):  # the feature BN statistics stay put while training
        assert torch.equal(m.running_mean, b)
    assert net.backbone.layers[0][0].weight.grad is not None  # ... while the weights learn
    if head_before is not None:  # the head still normalises by its batches
        assert not torch.equal(net.head.latent_bn.running_mean, head_before)


def test_checkpoints_written_before_the_cell_skip_option_load_with_the_authors_layout(tmp_path):
    from dataclasses import asdict

    from gsat.bev import Grid

    cfg = Config()
    assert cfg.model.cell_skip == "pillar"  # today's default
    cfg.model.cell_skip = "none"  # what an older gsat built
    grid = Grid.centered(3.0, 3.0, 0.15)
    net = build_model(cfg.model, grid.nx, grid.ny)
    sphere = Hypersphere(cfg.model.latent_dim)
    sphere.update_center(torch.zeros(cfg.model.latent_dim), 0)
    sphere.update_radius(1.0)
    old = config_to_dict(cfg)
    del old["model"]["cell_skip"]  # as an older gsat wrote it: no skip existed, so its former default applies
    torch.save({"model": net.state_dict(), "hypersphere": sphere.state_dict(), "config": old, "grid": asdict(grid),
                "epoch": 0}, tmp_path / "old.pt")
    loaded, _ = model_from_checkpoint(load_checkpoint(tmp_path / "old.pt"))
    assert loaded.cell_skip == "none" and loaded.skip is None
