"""Closed loop: truth collisions, recovery and mission failure on hand-made worlds, rolling costmap, short missions."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from gsat.bev import Grid
from gsat.mapping import LocalMap, elevation_layer
from gsat.sim.config import husky_defaults, sim_config
from gsat.sim.nav import (
    BlindPredictor,
    Navigator,
    NavParams,
    RollingCostmap,
    Trial,
    TruthPredictor,
    contact_object,
    contact_side,
    in_collision,
    waypoint_reached,
)
from gsat.sim.platform import PlatformModel, terrain_factors
from gsat.sim.terrain import cell_centres, world_grid
from gsat.sim.world import WorldMesh, heightfield_faces

LOCAL = Grid.centered(8.0, 8.0, 0.15)


def flat_world(size: float = 24.0, res: float = 0.2):
    """A flat dirt world (mesh, terrain, factors) without objects and the Husky's model on it."""
    grid = world_grid(size, res)
    n = grid.nx
    height = np.zeros((n, n))
    X, Y = cell_centres(grid)
    faces, _ = heightfield_faces(n, n)
    f = len(faces)
    mesh = WorldMesh(np.stack([X.ravel(), Y.ravel(), height.ravel()], 1).astype(np.float32), faces.astype(np.int32),
                     np.ones(f, np.uint8), np.zeros(f, np.uint32), np.zeros(f, np.float32), np.zeros(f, np.float32))
    z = np.zeros((n, n))
    factors = terrain_factors(grid, height, np.ones((n, n), np.uint8), z, np.zeros((n, n), np.uint8), z)
    world = SimpleNamespace(grid=grid, terrain=SimpleNamespace(height=height), mesh=mesh, cfg=sim_config("trail"),
                            factors=factors, seed=0)
    return world, PlatformModel("husky", husky_defaults(), factors)


def block(model: PlatformModel, x0: float, x1: float, y0: float, y1: float) -> None:
    """Mark the cells whose centres lie in [x0, x1] x [y0, y1] as impassable in the truth (not in the mesh)."""
    X, Y = cell_centres(model.f.grid)
    inside = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    model.blocked[inside] = model.obstructed[inside] = True
    model.static_eta[inside] = 0.0


def Blind() -> BlindPredictor:
    """The reference method that calls every observed cell traversable (it misses the hand-made obstacles)."""
    return BlindPredictor(LOCAL)


def test_blind_map_is_free_on_the_observed_cells_and_unknown_elsewhere():
    pts = np.array([[0.1, 0.1, 0.0], [2.0, -1.0, 0.4], [2.01, -1.01, 0.9]])
    m = Blind().predict(pts)
    _, observed = elevation_layer(pts, LOCAL)
    assert observed.sum() == 2
    np.testing.assert_array_equal(m.traversability[observed], 1.0)
    assert np.isnan(m.traversability[~observed]).all()


def straight_trial(length: float = 8.0) -> Trial:
    return Trial(0, np.array([0.0, 0.0, 0.0]), np.array([[length / 2, 0.0], [length, 0.0]]), seed=3)


def test_footprint_collision_against_the_truth():
    _, model = flat_world()
    block(model, 0.95, 1.25, -0.35, 0.35)  # cells [1.0, 1.2] x [-0.4, 0.4] (cell centres on odd tenths)
    scale = 0.8  # contact patch: 0.79 m x 0.54 m
    assert not in_collision(model, 0.0, 0.0, 0.0, scale)
    assert in_collision(model, 0.65, 0.0, 0.0, scale)  # front edge at 1.046 m
    assert not in_collision(model, 0.55, 0.0, 0.0, scale)  # front edge at 0.946 m
    assert not in_collision(model, 0.65, 0.0, np.pi / 2, scale)  # turned: only 0.27 m long in x
    assert in_collision(model, 11.8, 0.0, 0.0, scale)  # beyond the world's edge
    assert contact_side(model, 0.7, -0.6, 0.0, scale) > 0  # obstacle on the robot's left
    assert contact_side(model, 0.7, 0.6, 0.0, scale) < 0
    assert contact_side(model, 0.0, 0.0, 0.0, scale) == 0.0


def test_slopes_collide_where_the_body_rests_on_them_or_per_cell():
    _, flat = flat_world()
    f = flat.f
    X, _ = cell_centres(f.grid)
    limit = np.tan(np.radians(husky_defaults().max_slope_deg))
    f.gx[...] = 0.0
    f.gx[X > 1.0] = 0.9 * limit  # a slope field just within the limit ...
    f.gx[np.abs(X - 1.1) < 0.05] = 1.05 * limit  # ... whose first column lies 5 % beyond it
    f.gx[X > 3.0] = 1.3 * limit  # and a steep flank farther on
    model = PlatformModel("husky", husky_defaults(), f)
    assert model.steep[np.abs(X - 1.1) < 0.05].all() and not model.obstructed.any()
    scale = 0.8  # contact patch: 0.79 m x 0.54 m
    # The front edge on the steep column: a graze per cell, the body still rests on flat ground
    assert in_collision(model, 0.75, 0.0, 0.0, scale, "cell")
    assert not in_collision(model, 0.75, 0.0, 0.0, scale, "body")
    assert not in_collision(model, 2.0, 0.0, 0.0, scale, "body")  # on the slope within the limit
    assert in_collision(model, 3.6, 0.0, 0.0, scale, "body") and in_collision(model, 3.6, 0.0, 0.0, scale, "cell")
    assert contact_object(model, np.ones(model.blocked.shape, np.uint8), 3.6, 0.0, 0.0, scale) == "slope"
    # low bushes on the steep flank (bush class, vegetation that does not stop the platform): still a slope
    assert not model.tall_vegetation.any()
    assert contact_object(model, np.full(model.blocked.shape, 19, np.uint8), 3.6, 0.0, 0.0, scale) == "slope"
    with pytest.raises(ValueError, match="slope_contact"):
        in_collision(model, 0.0, 0.0, 0.0, scale, "wheel")
    with pytest.raises(ValueError, match="nav.slope_contact"):
        NavParams(slope_contact="wheel")


def test_collisions_are_named_by_what_they_touch():
    _, model = flat_world()
    block(model, 0.95, 1.65, -0.35, 0.35)  # columns of cells centred at x = 1.1, 1.3 and 1.5 m
    scale = 0.8  # contact patch: 0.79 m x 0.54 m
    classes = np.ones(model.blocked.shape, np.uint8)  # dirt
    assert contact_object(model, classes, 0.65, 0.0, 0.0, scale) == "obstacle"  # hand-made blocked ground
    X, _ = cell_centres(model.f.grid)
    classes[np.abs(X - 1.1) < 0.05] = 34  # the first column is a rock, the two behind it a bush
    bush = (np.abs(X - 1.3) < 0.05) | (np.abs(X - 1.5) < 0.05)
    classes[bush] = 19
    assert contact_object(model, classes, 1.2, 0.0, 0.0, scale) == "rubble"  # bush cells without tall vegetation
    model.tall_vegetation[bush] = True  # a high bush there
    assert contact_object(model, classes, 0.65, 0.0, 0.0, scale) == "rubble"  # front edge 1.05 m: the rock only
    assert contact_object(model, classes, 1.2, 0.0, 0.0, scale) == "high bush"  # front edge 1.6 m: more bush
    assert contact_object(model, classes, 11.8, 5.0, 0.0, scale) == "world edge"
    assert contact_object(model, None, 0.65, 0.0, 0.0, scale) == "obstacle"
    assert contact_object(model, classes, -2.0, 0.0, 0.0, scale) == "none"
    f = flat_world()[1].f
    f.step[np.abs(X - 1.1) < 0.05] = husky_defaults().max_step + 0.01  # a terrain step just beyond the platform
    stepped = PlatformModel("husky", husky_defaults(), f)
    assert contact_object(stepped, np.ones(stepped.blocked.shape, np.uint8), 0.7, 0.0, 0.0, scale) == "step"
    stepped.tall_vegetation[:] = stepped.obstructed[:] = stepped.blocked[:] = np.abs(X - 1.1) < 0.05
    f.step[...] = 0.0  # the same cells stopped by tall grass instead
    assert contact_object(stepped, np.ones(stepped.blocked.shape, np.uint8), 0.7, 0.0, 0.0, scale) == "tall vegetation"


def test_waypoints_count_when_reached_or_passed():
    wps = np.array([[4.0, 0.0], [8.0, 0.0]])
    p = NavParams(goal_tolerance=1.0, pass_width=1.5)
    assert waypoint_reached(np.array([3.2, 0.3]), wps, 0, p)
    assert not waypoint_reached(np.array([2.0, 0.0]), wps, 0, p)
    assert waypoint_reached(np.array([4.5, 1.4]), wps, 0, p)  # past it along the route, 1.4 m aside
    assert not waypoint_reached(np.array([4.5, 2.0]), wps, 0, p)  # too far aside
    assert not waypoint_reached(np.array([8.5, 1.4]), wps, 1, p)  # the goal itself must be reached
    assert waypoint_reached(np.array([8.5, 0.5]), wps, 1, p)


def test_rolling_costmap_fuses_scans_and_forgets_what_leaves_the_window():
    extent = Grid(-20.0, -20.0, 0.2, 200, 200)
    rc = RollingCostmap(extent, 8.0, 0.15)
    pose = np.eye(4)
    trav = np.full(LOCAL.shape, np.nan, np.float32)
    trav[40, 26] = 0.0  # 2.1 m ahead of the sensor: an obstacle
    trav[30, 26] = 0.9
    lm = LocalMap(LOCAL, trav, 1 - trav, trav, trav, np.isfinite(trav))
    rc.add(lm, pose)
    grid, fused = rc.traversability()
    assert grid.nx == grid.ny == 53
    assert np.isfinite(fused).sum() == 2
    ix, iy, _ = grid.cell_index(np.array([[2.1 + 0.05, 0.05]]))
    assert fused[ix[0], iy[0]] == pytest.approx(0.1)  # p clipped to [0.1, 0.9] before the log-odds update
    rc.add(lm, pose)
    l_max = 3.5  # two observations agree: more confident, up to the clamp
    assert rc.traversability()[1][ix[0], iy[0]] == pytest.approx(1.0 / (1.0 + np.exp(l_max)))
    cm = rc.costmap()
    assert cm.obstacle.sum() == 1
    moved = np.eye(4)
    moved[0, 3] = -3.0  # the obstacle at x = 2.1 m is now 5.1 m away, outside the 8 m window
    empty = np.full(LOCAL.shape, np.nan, np.float32)
    rc.add(LocalMap(LOCAL, empty, empty, empty, empty, np.zeros(LOCAL.shape, bool)), moved)
    assert not rc.costmap().obstacle.any()
    rc.add(lm, np.eye(4))  # back: it was forgotten, so it is a single observation again
    assert rc.traversability()[1][ix[0], iy[0]] == pytest.approx(0.1)


def test_truth_map_passes_an_obstacle_without_collision():
    world, model = flat_world()
    block(model, 2.9, 3.5, -0.3, 0.5)  # a post on the straight line to the goal; the route's local goal avoids it
    trial = Trial(0, np.array([0.0, 0.0, -0.4]), np.array([[3.2, -1.3], [8.0, 0.0]]), seed=3)
    res = Navigator(world, model, TruthPredictor(model, LOCAL), NavParams()).run(trial)
    assert res.success and res.reason == "goal"
    assert res.collisions == 0
    assert res.waypoints_reached == 2
    assert res.path_length > 8.0 - 1.0 and res.time < 20.0
    assert res.trajectory.shape == (res.steps + 1, 3)
    assert set(res.timing) == {"scan", "map", "plan", "move"}


def test_blind_robot_collides_recovers_and_goes_on():
    world, model = flat_world()
    block(model, 3.0, 3.4, -0.5, 0.2)
    res = Navigator(world, model, Blind(), NavParams(max_collisions_per_leg=6)).run(straight_trial())
    assert res.collisions >= 1 and res.recoveries >= 1
    assert res.collision_with == ["obstacle"] * res.collisions  # a hand-made world has no class raster
    assert res.success  # ... and still reaches the goal
    first = res.collision_xy[0]
    assert 2.3 < first[0] < 2.9  # stopped with the contact patch's front at the post
    k = int(np.argmin(np.hypot(*(res.trajectory[:, :2] - first).T)))
    after = res.trajectory[k : k + 40]
    assert after[:, 0].min() < first[0] - 0.3  # backed off
    assert np.ptp(np.unwrap(after[:, 2])) > np.radians(40)  # and rotated


def test_mission_fails_after_too_many_collisions():
    world, model = flat_world()
    block(model, 3.0, 3.4, -12.0, 12.0)  # a wall the blind method does not see
    p = NavParams(max_collisions_per_leg=3)
    res = Navigator(world, model, Blind(), p).run(straight_trial())
    assert not res.success and res.reason == "collisions"
    assert res.collisions == 4 and res.recoveries == 3
    assert (res.collision_xy[:, 0] < 3.0).all()


def test_mission_fails_when_the_recovery_collides():
    world, model = flat_world()
    block(model, 0.65, 0.75, -12.0, 12.0)  # cells [0.6, 0.8]: hit after about 0.2 m
    block(model, -0.55, -0.45, -12.0, 12.0)  # cells [-0.6, -0.4]: just behind the rear at the start
    res = Navigator(world, model, Blind(), NavParams()).run(straight_trial())
    assert not res.success and res.reason == "recovery"
    assert res.collisions == 2


def test_start_in_collision_is_rejected():
    world, model = flat_world()
    block(model, -0.2, 0.2, -0.2, 0.2)
    with pytest.raises(ValueError, match="touches an obstacle"):
        Navigator(world, model, Blind(), NavParams()).run(straight_trial())


def test_stuck_robot_gives_up():
    world, model = flat_world()
    model.static_eta[:] = 0.0  # no traction anywhere: commands do not move the robot
    p = NavParams(stuck_time=2.0, max_stuck_recoveries=1)
    nav = Navigator(world, model, Blind(), p)
    seen = []
    nav.on_stuck = lambda costmap, x, y, goal: seen.append((costmap.traversability()[1].shape, x, y, tuple(goal)))
    trial = straight_trial()
    res = nav.run(trial)
    assert not res.success and res.reason == "stuck"
    assert res.recoveries == 1 and res.waypoints_reached == 0
    assert res.path_length < 3.0  # velocity noise only
    # the hook saw the one stuck recovery, with the rolling costmap, the pose and the waypoint of the leg
    assert len(seen) == 1 and seen[0][3] == tuple(trial.waypoints[0])
    assert np.hypot(seen[0][1] - trial.start[0], seen[0][2] - trial.start[1]) < 3.0
