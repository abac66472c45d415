"""Operator, recording and read-back: simulate() output through gsat.data.kitti (and the bag reader)."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest

from gsat.data.kitti import open_sequence
from gsat.sim.config import sim_config
from gsat.sim.drive import drive, simulate
from gsat.sim.io import load_npz
from gsat.sim.terrain import nearest_cell
from gsat.sim.world import build_world
from gsat.supervision import tau_from_velocity

SMALL = ["world.size=40"]


def _digests(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short legged sequence in a small trail world, with its summary."""
    out = tmp_path_factory.mktemp("sim")
    summary = simulate(
        "trail", "legged", 1, 6, "00", out, png=out / "00" / "world.png", overrides=SMALL, progress=False
    )
    return out, summary


def test_recorded_folder_reads_back(recorded):
    out, summary = recorded
    seq = open_sequence(out, "00")
    assert len(seq) == 6 == summary["frames"]
    folder = Path(summary["path"])
    for k in range(6):
        raw = seq.raw_points(k)
        assert raw.shape == (1024 * 64, 4)  # organized, no-returns kept as zeros
        labels = np.fromfile(folder / "os1_cloud_node_semantickitti_label_id" / f"{k:06d}.label", "<u4")
        assert labels.shape == (len(raw),)
        frame = seq[k]
        assert len(frame.points) == len(frame.labels) == int((~(raw[:, :3] == 0).all(axis=1)).sum())
        assert (frame.semantic > 0).all()
        assert frame.stamp == pytest.approx(0.1 * k)
        assert frame.cmd_vel is not None and frame.meas_vel is not None
        assert 0.3 - 1e-9 <= frame.cmd_vel[0] <= 1.5 + 1e-9
    w = load_npz(folder / "world.npz")
    assert w["traj_true_poses"].shape == (6, 4, 4)
    np.testing.assert_allclose(seq.poses, w["traj_true_poses"], atol=1e-6)  # no drift configured
    tau = tau_from_velocity(seq.cmd_vel, seq.meas_vel)
    np.testing.assert_allclose(tau, w["traj_tau"], atol=1e-6)  # GT tau agrees with the supervision
    assert (folder / "sim.yaml").is_file()
    assert summary["class_counts"] and sum(summary["class_counts"].values()) == pytest.approx(
        summary["points_per_scan"] * 6, abs=1
    )


def test_same_arguments_give_identical_files(recorded, tmp_path):
    out, _ = recorded
    simulate(
        "trail", "legged", 1, 6, "00", tmp_path, png=tmp_path / "00" / "world.png", overrides=SMALL, progress=False
    )
    digests = _digests(tmp_path / "00")
    assert "world.png" in digests and "world.npz" in digests and "velocity.txt" in digests
    assert _digests(out / "00") == digests


def test_route_seed_gives_a_new_route_through_the_same_world(recorded, tmp_path):
    out, _ = recorded
    simulate("trail", "legged", 1, 6, "00", tmp_path, route_seed=9, overrides=SMALL, progress=False)
    a, b = load_npz(out / "00" / "world.npz"), load_npz(tmp_path / "00" / "world.npz")
    for key in ("height", "classes", "gt_legged", "gt_wheeled", "obj_x"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.allclose(a["traj_base"], b["traj_base"])


@pytest.mark.parametrize("platform", ["wheeled", "legged"])
def test_operator_never_drives_into_obstacles(platform):
    cfg = sim_config("hill", ["world.size=60"], platform)
    world = build_world("hill", 2, cfg)
    run = drive(world, platform, cfg, 400, route_seed=2)
    ix, iy = nearest_cell(world.grid, run.base[:, :2])
    model = world.models[platform]
    assert not model.blocked[ix, iy].any()
    assert (run.cmd[:, 0] >= 0.3 - 1e-9).all() and (run.cmd[:, 0] <= 1.5 + 1e-9).all()
    step = np.linalg.norm(np.diff(run.base[:, :2], axis=0), axis=1)
    assert step.sum() > 400 * 0.1 * 0.3  # it keeps moving
    on = world.terrain.on_trail[ix, iy]
    if platform == "wheeled":
        assert on.mean() > 0.95  # the wheeled robot keeps to trails
    # Poses carry the terrain's roll and pitch (levelling matters on the hill).
    z_axis = run.true_poses[:, :3, 2]
    tilt = np.degrees(np.arccos(np.clip(z_axis[:, 2], -1, 1)))
    assert tilt.max() > 2.0


def test_legged_operator_leaves_the_trail_for_low_bushes():
    cfg = sim_config("hill", ["world.size=60", "drive.excursion_share=0.8", "objects.low_bush_patches=40"], "legged")
    world = build_world("hill", 2, cfg)
    run = drive(world, "legged", cfg, 600, route_seed=4)
    ix, iy = nearest_cell(world.grid, run.base[:, :2])
    assert run.route.excursions > 0
    assert (~world.terrain.on_trail[ix, iy]).mean() > 0.05
    # ... and walks through low bushes (low_bush_share), not only the grass that covers most of the world
    from gsat.sim.platform import LOW_BUSH_VEG

    gi, gj = nearest_cell(world.grid, run.route.goals)
    assert (world.rasters["veg_kind"][gi, gj] == LOW_BUSH_VEG).any()
    assert (world.rasters["veg_kind"][ix, iy] == LOW_BUSH_VEG).sum() >= 10  # frames with the base in a bush


def test_wheeled_operator_crosses_open_grass_it_can_drive():
    from gsat.sim.platform import GRASS_VEG

    cfg = sim_config("trail", ["world.size=60", "drive.grass_share=0.8"], "wheeled")
    world = build_world("trail", 3, cfg)
    run = drive(world, "wheeled", cfg, 600, route_seed=2)
    ix, iy = nearest_cell(world.grid, run.base[:, :2])
    assert run.route.excursions > 0
    off = ~world.terrain.on_trail[ix, iy]
    assert off.mean() > 0.05  # it leaves the trail ...
    veg = world.rasters["veg_kind"][ix, iy][off]
    assert (veg == GRASS_VEG).mean() > 0.3  # ... onto grass (or bare ground), never into bushes
    assert np.isin(veg, (0, GRASS_VEG)).mean() > 0.95
    assert np.median(world.rasters["gt_wheeled"][ix, iy][off]) > 0.8  # that it drives well


def test_drift_perturbs_recorded_poses_only():
    cfg = sim_config("trail", ["world.size=40", "drive.drift=0.05", "drive.drift_yaw_deg=0.5"], "wheeled")
    world = build_world("trail", 1, cfg)
    run = drive(world, "wheeled", cfg, 100, route_seed=1)
    err = np.linalg.norm(run.poses[:, :3, 3] - run.true_poses[:100, :3, 3], axis=1)
    assert err[0] == pytest.approx(0.0, abs=1e-9) and err[-1] > 1e-3


def test_bag_reads_back_into_the_same_frames(tmp_path):
    pytest.importorskip("rosbags")
    from gsat.sim.bag import read_sim_bag

    for i, bag in enumerate((tmp_path / "ros2", tmp_path / "ros1.bag")):
        out = tmp_path / f"seq{i}"
        simulate("park", "wheeled", 0, 3, "00", out, bag=bag, overrides=SMALL, progress=False)
        seq = open_sequence(out, "00")
        frames = list(read_sim_bag(bag))
        assert len(frames) == len(seq) == 3
        for a, b in zip(seq, frames, strict=True):
            key_a = np.lexsort(a.points.T[::-1])
            key_b = np.lexsort(b.points.T[::-1])
            np.testing.assert_array_equal(a.points[key_a], b.points[key_b])
            np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)
            assert a.stamp == pytest.approx(b.stamp)
            np.testing.assert_allclose(a.cmd_vel, b.cmd_vel, atol=1e-9)
            np.testing.assert_allclose(a.meas_vel, b.meas_vel, atol=1e-9)


def test_existing_bag_is_refused_before_any_work(tmp_path):
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    with pytest.raises(FileExistsError, match="exists"):
        simulate("trail", "wheeled", 0, 2, "00", tmp_path / "out", bag=bag, overrides=SMALL, progress=False)
    assert not (tmp_path / "out").exists()


def test_operator_can_be_sent_over_hillsides():
    """cross_country_share, slope_share and a lower tau_cost: the operator climbs steeper ground, never blocked."""
    base = ["world.size=60", "drive.excursion_share=0.8"]
    steep = [*base, "drive.cross_country_share=0.6", "drive.slope_share=1.0", "drive.tau_cost=2"]
    slopes = []
    for overrides in (base, steep):
        cfg = sim_config("hill", overrides, "legged")
        world = build_world("hill", 2, cfg)
        run = drive(world, "legged", cfg, 600, route_seed=4)
        ix, iy = nearest_cell(world.grid, run.base[:, :2])
        assert not world.models["legged"].blocked[ix, iy].any()
        slopes.append(np.degrees(np.arctan(np.hypot(world.factors.gx, world.factors.gy)[ix, iy])))
    assert np.percentile(slopes[1], 90) > np.percentile(slopes[0], 90) + 1.0


def test_cross_country_goal_lies_in_reach_and_clear():
    from gsat.sim.route import cross_country_goal, make_planner

    cfg = sim_config("hill", ["world.size=60"], "legged")
    world = build_world("hill", 2, cfg)
    planner = make_planner(world, world.models["legged"], cfg.drive, 1, 1)
    rng = np.random.default_rng(0)
    pos = np.array([0.0, 0.0])
    for _ in range(20):
        goal = cross_country_goal(world, planner, pos, rng)
        assert 6.0 - 0.2 < np.hypot(*(goal - pos)) < 15.0 + 0.2
        gi, gj = nearest_cell(world.grid, goal[None])
        assert planner.allowed[gi, gj].all() and (planner.clearance[gi, gj] >= 0.8).all()
    assert cross_country_goal(world, planner, pos, rng, 100.0, 101.0) is None  # nothing that far in a 60 m world


def test_bush_goals_put_the_operator_in_low_bushes():
    """bush_goal_share: goals in drivable low bushes up to 25 m away; the drive spends more time in them."""
    from gsat.sim.platform import LOW_BUSH_VEG
    from gsat.sim.route import bush_goal, make_planner

    base = ["world.size=60", "drive.excursion_share=0.8", "drive.low_bush_share=0.0", "legged.bush_cost=0.5",
            "objects.low_bush_patches=12", "objects.low_bushes_per_patch=45"]  # the navigation world's bushes
    cfg = sim_config("hill", base, "legged")
    world = build_world("hill", 2, cfg)
    planner = make_planner(world, world.models["legged"], cfg.drive, 1, 1)
    rng = np.random.default_rng(0)
    for _ in range(10):
        goal = bush_goal(world, planner, np.zeros(2), rng)
        gi, gj = nearest_cell(world.grid, goal[None])
        assert world.rasters["veg_kind"][gi, gj] == LOW_BUSH_VEG and 3.0 - 0.2 < np.hypot(*goal) < 25.0 + 0.2
        assert planner.allowed[gi, gj].all()
    shares = []
    for overrides in (base, [*base, "drive.bush_goal_share=0.5"]):
        cfg = sim_config("hill", overrides, "legged")
        run = drive(world, "legged", cfg, 600, route_seed=4)
        ix, iy = nearest_cell(world.grid, run.base[:, :2])
        assert not world.models["legged"].blocked[ix, iy].any()
        shares.append(float(np.mean(world.rasters["veg_kind"][ix, iy] == LOW_BUSH_VEG)))
    assert shares[1] > shares[0] + 0.05, shares


def test_clearance_cost_sets_how_wide_a_berth_the_operator_gives_obstacles():
    """drive.clearance_cost: the route cost near obstacles; 0 leaves only the platform's radius."""
    from gsat.config import ConfigError
    from gsat.sim.route import make_planner

    cfg = sim_config("hill", ["world.size=60"], "legged")
    world = build_world("hill", 2, cfg)
    model = world.models["legged"]
    wide = make_planner(world, model, cfg.drive, 1, 1)
    close = make_planner(world, model, dataclasses.replace(cfg.drive, clearance_cost=0.0), 1, 1)
    assert np.array_equal(wide.allowed, close.allowed)  # the radius still holds
    ok = wide.allowed
    # 3 per metre of path at the radius, falling linearly to nothing at 1.5 m of clearance
    extra = wide.cost[ok] - close.cost[ok]
    assert np.allclose(extra, 3.0 * np.clip(1.5 - wide.clearance[ok], 0.0, None))
    assert extra.max() > 2.0 and np.all(extra[wide.clearance[ok] >= 1.5] == 0.0)
    with pytest.raises(ConfigError, match="drive.clearance_cost"):
        sim_config("hill", ["drive.clearance_cost=-1"], "legged")
