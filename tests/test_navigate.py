"""Navigation protocol: trials, a short mission in a small world, reports, training-world guard, recording."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from gsat.nav_stats import paired_comparison
from gsat.navigate import (
    TrialParams,
    bush_patches,
    husky_model,
    make_trials,
    nav_world,
    navigate,
    paired_comparisons,
    prepare_nav_models,
    rigid_obstacles_near,
    summarise,
    table_iii,
)
from gsat.sim.nav import NavParams, TrialResult
from gsat.sim.platform import LOW_BUSH_VEG
from gsat.sim.terrain import nearest_cell

SMALL = ["world.size=40"]
SHORT = TrialParams(approach_min=4.0, approach_max=5.0, min_obstacles=1, margin=5.0, min_patch_area=10.0,
                    end_clearance=1.0, route="planned")  # a 40 m world has no straight crossing this short


@pytest.fixture(scope="module")
def world60():
    world = nav_world(3, ["world.size=60"])
    return world, husky_model(world)


@pytest.mark.parametrize("route", ["straight", "planned"])
def test_trials_cross_low_bushes_near_rigid_obstacles_and_repeat(world60, route):
    world, model = world60
    tp = TrialParams(approach_min=5.0, approach_max=7.0, margin=6.0, route=route,
                     min_obstacles=1 if route == "straight" else 3)  # short legs in a small world
    trials = make_trials(world, model, 3, seed=0, params=tp)
    again = make_trials(world, model, 3, seed=0, params=tp)
    other = make_trials(world, model, 3, seed=1, params=tp)
    low = world.rasters["veg_kind"] == LOW_BUSH_VEG
    patches = [p["centre"] for p in bush_patches(world, model, tp.min_patch_area)]
    for t, u, o in zip(trials, again, other, strict=True):
        np.testing.assert_array_equal(t.start, u.start)
        np.testing.assert_array_equal(t.waypoints, u.waypoints)
        assert t.seed == u.seed and t.seed != o.seed
        assert not np.array_equal(t.start, o.start)
        ix, iy = nearest_cell(world.grid, t.waypoints)
        assert low[ix, iy].any()  # a local goal inside a low-bush patch: the route must cross it
        assert min(np.hypot(*(t.waypoints - c).T).min() for c in patches) < 0.5  # the patch's centre
        assert t.info["route"] == route
        if route == "planned":
            assert rigid_obstacles_near(world, model, t.route, tp.obstacle_radius) >= tp.min_obstacles
            gaps = np.linalg.norm(np.diff(np.vstack([t.start[None, :2], t.waypoints]), axis=0), axis=1)
            assert gaps.max() <= tp.waypoint_spacing + 0.5
            assert not model.blocked[nearest_cell(world.grid, t.route)].any()  # the route is drivable in truth
        else:  # two local goals, the patch centre and the goal, on straight legs that run into obstacles
            assert len(t.waypoints) == 2 and t.route.shape == (3, 2)
            np.testing.assert_allclose(t.route[0], t.start[:2])
            legs = np.concatenate([np.linspace(a, b, 200) for a, b in zip(t.route[:-1], t.route[1:], strict=True)])
            assert rigid_obstacles_near(world, model, legs, tp.cross_radius) >= tp.min_crossed
            assert t.info["rigid_obstacles_crossed"] >= tp.min_crossed
            assert t.info["planned_length_m"] >= t.info["route_length_m"]  # the way around is longer
    assert len({t.seed for t in trials}) == 3


def test_trial_params_refuse_an_unknown_route():
    with pytest.raises(ValueError, match="route"):
        TrialParams(route="global")


def test_accept_redraws_refused_trials_and_truth_feasible_trials_succeed_for_the_truth(world60):
    from gsat.navigate import make_method, truth_feasible
    from gsat.sim.nav import Navigator

    world, model = world60
    tp = TrialParams(approach_min=5.0, approach_max=7.0, margin=6.0)
    plain = make_trials(world, model, 1, seed=0, params=tp)[0]
    seen = []

    def refuse_first(trial):
        seen.append(trial.start.copy())
        return len(seen) > 1

    redrawn = make_trials(world, model, 1, seed=0, params=tp, accept=refuse_first)[0]
    np.testing.assert_array_equal(seen[0], plain.start)  # the first draw was offered, refused, replaced
    assert not np.array_equal(redrawn.start, plain.start) and redrawn.seed == plain.seed
    checked = make_trials(world, model, 1, seed=0, params=tp, accept=truth_feasible(world, model))[0]
    assert checked.info["truth_checked"]
    res = Navigator(world, model, make_method("truth", model=model)).run(checked)
    assert res.success and res.collisions == 0  # the same mission again: deterministic


def test_short_truth_mission_in_a_small_world_succeeds_and_reports(tmp_path):
    out = navigate("truth", world_seed=3, trials=1, overrides=SMALL, trial_params=SHORT, json=tmp_path / "nav.json",
                   png=tmp_path / "nav.png", progress=False, trial_cache=tmp_path / "trials")
    assert out["truth_success"] == 1 and out["truth_collisions_mean"] == 0.0
    assert not out["trials_from_cache"] and len(list((tmp_path / "trials").glob("trials-*.json"))) == 1
    assert out["truth_path_length_m"] > 6.0 and 0 < out["truth_time_s"] < 60.0
    assert "| Ground truth | 1/1 | 0.21-1.00 | 0.0 |" in out["table"]
    assert out["truth_success_ci95"] == pytest.approx([0.207, 1.0], abs=1e-3) and out["paired"] == {}
    saved = json.loads((tmp_path / "nav.json").read_text())
    assert saved["world_seed"] == 3 and saved["per_trial"][0]["success"] is True
    assert saved["trial_specs"][0]["patch_area_m2"] >= SHORT.min_patch_area
    assert (tmp_path / "nav.png").stat().st_size > 10_000


def test_worker_processes_draw_and_run_the_same_trials_as_one_process():
    kwargs = dict(world_seed=6, trials=2, overrides=SMALL, trial_params=dataclasses.replace(SHORT, truth_check=False),
                  progress=False, audit=True)  # (world 3 has one such trial; truth-checked draws take 2 x 15 s)
    one = navigate("truth", **kwargs)
    two = navigate("truth", **kwargs, jobs=2)  # the draw and the missions in two spawned workers
    assert two["trial_specs"] == one["trial_specs"] and len(one["trial_specs"]) == 2
    plain = [{k: v for k, v in r.items() if not k.startswith("timing_")} for r in one["per_trial"]]
    assert [{k: v for k, v in r.items() if not k.startswith("timing_")} for r in two["per_trial"]] == plain
    assert two["truth_map_audit"] == one["truth_map_audit"]  # the workers' audit counts add up to one process's
    assert sum(row["free"] for band in one["truth_map_audit"].values() for row in band.values()) > 1000
    with pytest.raises(ValueError, match="jobs must be 0"):
        navigate("truth", **kwargs, jobs=-1)


def test_trial_round_trips_through_its_dict_exactly():
    from gsat.sim.nav import Trial

    t = Trial(4, np.array([1.0 / 3.0, -2.5, 0.1]), np.array([[0.7, 1e-9], [3.0, 4.0]]), 123456789,
              np.array([[0.0, 0.1], [0.2, 0.3]]), {"route": "straight", "truth_checked": True})
    u = Trial.from_dict(json.loads(json.dumps(t.to_dict())))
    np.testing.assert_array_equal(u.start, t.start)
    np.testing.assert_array_equal(u.waypoints, t.waypoints)
    np.testing.assert_array_equal(u.route, t.route)
    assert (u.index, u.seed, u.info) == (t.index, t.seed, t.info)
    with pytest.raises(ValueError, match="not a trial"):
        Trial.from_dict({"index": 0, "start": [0.0, 1.0], "waypoints": [[1.0, 2.0]], "seed": 1})


def test_cached_trials_are_drawn_once_then_read_and_a_damaged_cache_is_redrawn(world60, tmp_path, monkeypatch,
                                                                               caplog):
    import gsat.navigate as navmod

    world, model = world60
    tp = TrialParams(approach_min=5.0, approach_max=7.0, margin=6.0, truth_check=False)  # no missions: fast
    params = NavParams()
    first, hit = navmod.cached_trials(world, model, 2, 0, tp, params, tmp_path)
    files = list(tmp_path.glob("trials-*.json"))
    assert not hit and len(files) == 1

    def no_draw(*args, **kwargs):
        raise AssertionError("drawn again")

    monkeypatch.setattr(navmod, "make_trials", no_draw)
    again, hit = navmod.cached_trials(world, model, 2, 0, tp, params, tmp_path)
    assert hit
    for t, u in zip(first, again, strict=True):
        np.testing.assert_array_equal(t.start, u.start)
        np.testing.assert_array_equal(t.waypoints, u.waypoints)
        assert (t.index, t.seed, t.info) == (u.index, u.seed, u.info)
    for other in ({"seed": 1}, {"params": NavParams(columns=256)}, {"n": 1}):  # other inputs: another list
        args = {"n": 2, "seed": 0, "params": params, **other}
        with pytest.raises(AssertionError, match="drawn again"):
            navmod.cached_trials(world, model, args["n"], args["seed"], tp, args["params"], tmp_path)
    monkeypatch.undo()
    files[0].write_text("{not json")  # damaged: drawn again with a warning, never trusted, then rewritten
    with caplog.at_level("WARNING", logger="gsat.navigate"):
        redrawn, hit = navmod.cached_trials(world, model, 2, 0, tp, params, tmp_path)
    assert not hit and "trial cache not used" in caplog.text
    assert [t.seed for t in redrawn] == [t.seed for t in first]
    assert [t["seed"] for t in json.loads(files[0].read_text())["trials"]] == [t.seed for t in first]
    blocker = tmp_path / "file"
    blocker.write_text("")
    with caplog.at_level("WARNING", logger="gsat.navigate"):  # an unwritable cache folder: drawn, not cached
        drawn, hit = navmod.cached_trials(world, model, 2, 0, tp, params, blocker / "trials")
    assert not hit and [t.seed for t in drawn] == [t.seed for t in first] and "trials not cached" in caplog.text


def test_map_audit_scores_the_truth_perfectly_and_an_all_free_map_as_blind(world60):
    from gsat.bev import Grid
    from gsat.compare import terrain_classes
    from gsat.navigate import MapAudit, audit_table, proximity_table, stuck_line
    from gsat.sim.nav import BlindPredictor, TruthPredictor

    world, model = world60
    grid = Grid.centered(8.0, 8.0, 0.15)
    truth = TruthPredictor(model, grid)

    trial = make_trials(world, model, 1, seed=0, params=TrialParams(approach_min=5.0, approach_max=7.0, margin=6.0))[0]
    pose = np.eye(4)
    pose[:2, 3] = trial.info["patch_centre"]  # in the low-bush patch, rigid obstacles around
    pose[2, 3] = 0.75
    yy, xx = np.meshgrid(np.arange(-3.9, 4.0, 0.05), np.arange(-3.9, 4.0, 0.05), indexing="ij")
    points = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)  # one point in every local cell
    classes = terrain_classes(world.npz_arrays())
    a, b = MapAudit(truth, model, grid, classes), MapAudit(BlindPredictor(grid), model, grid, classes)
    for _ in range(2):
        a.predict_at(points, pose)
        b.predict_at(points, pose)
    ta, tb = a.table(), b.table()
    assert ta.keys() == tb.keys() and "low bush" in ta
    blocked = sum(r["blocked"] for rows in ta.values() for r in rows.values())
    free = sum(r["free"] for rows in ta.values() for r in rows.values())
    assert blocked > 0 and free > 0
    # Cells within 4 m of the sensor only, each scored once per scan.
    assert blocked + free == 2 * int((np.hypot(*np.meshgrid(*grid.cell_centers(), indexing="ij")) < 4.0).sum())
    for rows in ta.values():
        for r in rows.values():
            assert r["false_obstacle"] in (0.0, None) and r["missed"] in (0.0, None)
    for rows in tb.values():
        for r in rows.values():
            assert r["false_obstacle"] in (0.0, None) and r["missed"] in (1.0, None)
    text = audit_table({"truth": ta, "free": tb})
    assert "| low bush | 0-2.5m |" in text and "1.00" in text

    # By distance to the nearest obstructed cell: every free cell once per scan, none called an obstacle by the
    # truth or the all-free map; a map of obstacles only calls every one of them an obstacle.
    class AllBlocked(BlindPredictor):
        def predict(self, pts):
            lm = super().predict(pts)
            return dataclasses.replace(lm, traversability=np.where(np.isfinite(lm.traversability), 0.0, np.nan))

    c = MapAudit(AllBlocked(grid), model, grid, classes)
    for _ in range(2):
        c.predict_at(points, pose)
    pa, pb, pc = a.proximity_table(), b.proximity_table(), c.proximity_table()
    assert list(pa) == ["0-0.3m", "0.3-0.6m", "0.6-0.9m", "0.9-1.2m", "1.2-1.8m", ">1.8m"]
    assert sum(r["free"] for r in pa.values()) == free and pa == pb
    assert pa["0-0.3m"]["free"] > 0 and pa[">1.8m"]["free"] > 0  # obstacles in view, and open ground
    assert all(r["false_obstacle"] in (0.0, None) for r in pa.values())
    assert all(r["false_obstacle"] in (1.0, None) for r in pc.values()) and pc.keys() == pa.keys()
    near = proximity_table({"truth": pa, "all blocked": pc})
    assert "| 0-0.3m | 0.00 (" in near and "| 1.00 (" in near
    # The same split by the terrain class of the nearest obstructed cell: the classes' counts add up to the
    # table's, and each class holds the free cells whose nearest obstacle it is.
    ka, kc = a.proximity_by_class(), c.proximity_by_class()
    assert ka.keys() == kc.keys() and set(ka) <= set(a.class_names) and len(ka) >= 2
    for band in pa:
        assert sum(rows[band]["free"] for rows in ka.values()) == pa[band]["free"]
        assert all(rows[band]["false_obstacle"] in (1.0, None) for rows in kc.values())
    nearest = a.obstacle_class[model.obstructed]  # an obstructed cell is its own nearest obstacle
    assert (nearest == classes[model.obstructed]).all()
    assert "| 0-0.3m |" in proximity_table(ka, {}) and list(ka)[0] in proximity_table(ka, {})

    # A stuck recovery's corridor: an all-obstacle costmap calls every free corridor cell a false obstacle, the
    # truth's none; the cells lie within 1 m of the line to the goal, 0.3-4 m along it.
    class Window:  # what `corridor_at_stuck` reads of a RollingCostmap: its grid and fused traversability
        def __init__(self, value):
            local = Grid.centered(8.0, 8.0, 0.15)
            self.grid = Grid(local.x_min + pose[0, 3], local.y_min + pose[1, 3], 0.15, local.nx, local.ny)
            self.value = value

        def traversability(self):
            return self.grid, np.full(self.grid.shape, self.value, np.float32)

    x, y = pose[0, 3], pose[1, 3]
    goal = np.array([x + 10.0, y])
    c.corridor_at_stuck(Window(0.0), x, y, goal)
    a.corridor_at_stuck(Window(1.0), x, y, goal)
    a.corridor_at_stuck(Window(np.nan), x, y, goal)
    sc, sa = c.stuck_table(), a.stuck_table()
    assert sc["recoveries"] == 1 and sa["recoveries"] == 2 and sa["false_obstacles"] == 0
    assert sc["corridor_cells"] == pytest.approx(3.7 * 2.0 / 0.15**2, rel=0.1)  # the 3.7 m x 2 m corridor
    assert sc["false_obstacles"] == sc["corridor_cells"] - sc["blocked_cells"] > 0
    assert sum(sc["by_class"].values()) == sum(sc["by_nearest_obstacle"].values()) == sc["false_obstacles"]
    assert set(sc["by_nearest_obstacle"]) <= {*c.class_names, "none within 1.8m"}
    assert "1 stuck recoveries" in stuck_line("all blocked", sc) and "no stuck" in stuck_line("x", b.stuck_table())

    # The anomaly layer's medians per class: the truth's is 1 - traversability (free 0, blocked 1).
    for rows in ta.values():
        for r in rows.values():
            assert r["anomaly_median_free"] == (0.025 if r["free"] else None)
            assert r["anomaly_median_blocked"] == (1.025 if r["blocked"] else None)

    class Scaled:  # anomaly 0.12 on the free cells, 3.12 on the blocked ones, 12 (beyond the histogram) nowhere
        def predict_at(self, pts, pose_):
            lm = truth.predict_at(pts, pose_)
            return dataclasses.replace(lm, anomaly=(3.0 * lm.anomaly + 0.12).astype(np.float32))

    c = MapAudit(Scaled(), model, grid, classes)
    c.predict_at(points, pose)
    medians = [(r["anomaly_median_free"], r["anomaly_median_blocked"]) for rows in c.table().values()
               for r in rows.values()]
    assert {m for m, _ in medians} <= {0.125, None} and {m for _, m in medians} <= {3.125, None}
    assert c.anomaly_hist.sum() == sum(r["free"] + r["blocked"] for rows in c.table().values() for r in rows.values())


def test_map_correction_turns_wrong_maps_into_the_truth_on_the_chosen_classes(world60):
    from gsat.bev import Grid
    from gsat.compare import TERRAIN_CLASSES, terrain_classes
    from gsat.mapping import LocalMap
    from gsat.navigate import MapCorrection, correction_classes
    from gsat.sim.nav import BlindPredictor, TruthPredictor, local_cell_centres, world_cells

    world, model = world60
    grid = Grid.centered(8.0, 8.0, 0.15)
    trial = make_trials(world, model, 1, seed=0, params=TrialParams(approach_min=5.0, approach_max=7.0, margin=6.0))[0]
    pose = np.eye(4)
    pose[:2, 3] = trial.info["patch_centre"]
    pose[2, 3] = 0.75
    yy, xx = np.meshgrid(np.arange(-3.9, 4.0, 0.05), np.arange(-3.9, 4.0, 0.05), indexing="ij")
    points = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    classes = terrain_classes(world.npz_arrays())
    truth = TruthPredictor(model, grid).predict_at(points, pose).traversability

    class Walls:  # every observed cell an obstacle
        def predict(self, pts):
            lm = BlindPredictor(grid).predict(pts)
            return LocalMap(grid, lm.traversability * 0.0, lm.anomaly, lm.normal, lm.elevation, lm.observed)

    missed = MapCorrection(BlindPredictor(grid), model, grid, classes, "missed")
    np.testing.assert_array_equal(missed.predict_at(points, pose).traversability, truth)
    assert missed.corrected == int((truth == 0).sum()) > 0
    false = MapCorrection(Walls(), model, grid, classes, "false")
    np.testing.assert_array_equal(false.predict_at(points, pose).traversability, truth)
    assert MapCorrection(TruthPredictor(model, grid), model, grid, classes, "false").predict_at(
        points, pose).traversability.tolist() == truth.tolist()

    # Only the chosen class changes: the blind map's obstacles of one class (the commonest blocked one here).
    ix, iy = world_cells(local_cell_centres(grid), pose, model.f.grid)
    local_cls = classes[ix, iy].reshape(grid.shape)
    name = ("other", *TERRAIN_CLASSES)[int(np.bincount(local_cls[truth == 0]).argmax())]
    codes = correction_classes(f"road,{name}")
    assert codes == (1, ("other", *TERRAIN_CLASSES).index(name)) and correction_classes("all") is None
    part = MapCorrection(BlindPredictor(grid), model, grid, classes, "missed", codes).predict_at(points, pose)
    changed = part.traversability == 0
    assert changed.any() and (changed == ((truth == 0) & np.isin(local_cls, codes))).all()
    assert changed.sum() < (truth == 0).sum()  # other classes are blocked here too, and stay free
    with pytest.raises(ValueError, match="terrain class 'bush'"):
        correction_classes("bush")
    with pytest.raises(ValueError, match="correction 'both'"):
        MapCorrection(BlindPredictor(grid), model, grid, classes, "both")


def test_short_dem_trav_mission_runs_and_is_deterministic():
    kwargs = dict(world_seed=3, trials=1, overrides=SMALL, progress=False, params=NavParams(time_limit=6.0),
                  trial_params=dataclasses.replace(SHORT, truth_check=False))  # no 6 s truth mission completes
    a = navigate("dem-trav", **kwargs, audit=True)
    b = navigate("dem-trav", **kwargs)
    c = navigate("dem-trav", **kwargs, correct="missed")
    assert c["correct"] == "missed" and c["per_trial"][0]["collisions"] == 0
    assert c["dem-trav_corrected_cells"] >= 0 and "dem-trav_corrected_cells" not in b
    assert "dem-trav_map_audit" in a and "| slope | 0-2.5m |" in a["audit_table"] and "audit_table" not in b
    near = a["dem-trav_false_obstacles_by_obstacle_distance"]
    assert sum(r["free"] for r in near.values()) == sum(r["free"] for rows in a["dem-trav_map_audit"].values()
                                                        for r in rows.values())
    assert "| >1.8m |" in a["proximity_table"] and "proximity_table" not in b
    by_class = a["dem-trav_false_obstacles_by_obstacle_class"]
    assert sum(rows[k]["free"] for rows in by_class.values() for k in rows) == sum(r["free"] for r in near.values())
    assert "| 0-0.3m |" in a["proximity_class_tables"]["dem-trav"]
    stuck = a["dem-trav_stuck_corridors"]
    assert stuck["recoveries"] >= 0 and stuck["false_obstacles"] == sum(stuck["by_class"].values())
    assert a["per_trial"][0]["steps"] == 60 or a["dem-trav_success"] == 1
    for key in ("steps", "path_length_m", "collisions", "reason"):
        assert a["per_trial"][0][key] == b["per_trial"][0][key]
    assert a["per_trial"][0]["path_length_m"] > 1.0
    d = navigate("dem-trav", **kwargs, baseline_elevation="fused")  # DEM-Trav on the pose-fused elevation map
    assert d["baseline_elevation"] == "fused" and b["baseline_elevation"] == "scan"
    assert d["per_trial"][0]["path_length_m"] > 1.0
    with pytest.raises(ValueError, match="baseline elevation 'mesh'"):
        navigate("dem-trav", **kwargs, baseline_elevation="mesh")
    e = navigate("dem-trav", **kwargs, slope_gate=1.0)  # every cell steeper than 1 deg an obstacle: the map changes
    assert e["slope_gate_deg"] == 1.0 and b["slope_gate_deg"] == 0.0
    assert e["per_trial"][0]["path_length_m"] < b["per_trial"][0]["path_length_m"]  # hemmed in by "steep" cells


def test_each_mission_starts_with_a_fresh_fused_elevation_map(world60):
    from gsat.baselines.dem_trav import dem_trav_preset
    from gsat.compare import terrain_classes
    from gsat.navigate import MapAudit, MapCorrection, make_method
    from gsat.predict import DemTravPredictor, FusedElevationPredictor
    from gsat.sim.nav import reset_method

    world, model = world60
    fused = FusedElevationPredictor(make_method("dem-trav"), model.f.grid)  # what navigate builds for "fused"
    assert fused.map_grid.resolution == fused.grid.resolution == 0.15
    assert fused.map_grid.nx * 0.15 >= model.f.grid.nx * model.f.grid.resolution
    classes = terrain_classes(world.npz_arrays())
    wrapped = MapAudit(MapCorrection(fused, model, fused.grid, classes, "missed"), model, fused.grid, classes)
    pose = np.eye(4)
    pose[:2, 3] = model.f.grid.x_min + 30.0, model.f.grid.y_min + 30.0
    points = np.array([[1.0, 0.0, -0.75], [1.1, 0.2, -0.7]])
    wrapped.predict_at(points, pose)
    assert fused.fused.scans == 1 and fused.fused.count.sum() == 2
    reset_method(wrapped)  # what Navigator.run does at the start of every mission, through the wrappers
    assert fused.fused.scans == 0 and fused.fused.count.sum() == 0
    reset_method(DemTravPredictor(fused.grid, dem_trav_preset("husky")))  # stateless methods: nothing to do


def test_evaluation_refuses_the_training_world(tmp_path):
    (tmp_path / "nav_models.json").write_text(json.dumps({"world_seed_train": 5, "gsat_checkpoint": "x.pt"}))
    with pytest.raises(ValueError, match="training world"):
        navigate("dem-trav", world_seed=5, models=tmp_path, progress=False)
    with pytest.raises(ValueError, match="training world"):
        navigate("dem-trav", world_seed=7, train_world_seed=7, progress=False)
    with pytest.raises(FileNotFoundError):
        navigate("dem-trav", world_seed=1, models=tmp_path / "missing", progress=False)
    with pytest.raises(ValueError, match="checkpoint"):
        navigate("gsat", world_seed=3, trials=1, overrides=SMALL, trial_params=SHORT, progress=False)
    with pytest.raises(ValueError, match="at least 1"):
        navigate("dem-trav", world_seed=3, trials=0, progress=False)


def test_cli_reports_bad_navigation_arguments_without_a_traceback(tmp_path, capsys):
    from gsat.cli import main

    (tmp_path / "nav_models.json").write_text(json.dumps({"world_seed_train": 5, "gsat_checkpoint": "x.pt"}))
    assert main(["navigate", "--method", "dem-trav", "--models", str(tmp_path), "--world-seed", "5"]) == 2
    assert "training world" in capsys.readouterr().err
    assert main(["navigate", "--method", "dem-trav", "--trials", "-1"]) == 2
    assert "--trials -1" in capsys.readouterr().err
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    assert main(["navigate", "--method", "gsat", "--checkpoint", str(tmp_path / "bad.pt"), "--trials", "1"]) == 2
    err = capsys.readouterr().err
    assert "bad.pt: not a readable gsat checkpoint" in err and "weights_only" not in err
    assert main(["navigate", "--method", "blind", "--correct", "false", "--correct-classes", "bush"]) == 2
    assert "terrain class 'bush'" in capsys.readouterr().err
    assert main(["navigate", "--method", "blind", "--slope-gate", "95"]) == 2
    assert "slope gate 95.0 deg" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # argparse: the two protocols only
        main(["navigate", "--method", "blind", "--route", "global"])
    assert exc.value.code == 2 and "straight" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["navigate", "--method", "dem-trav", "--baseline-elevation", "mesh"])
    assert exc.value.code == 2 and "fused" in capsys.readouterr().err


def _result(success: bool, collisions: int, length: float, t: float, reason: str) -> TrialResult:
    return TrialResult(success, reason, collisions, np.zeros((collisions, 2)), ["rubble"] * collisions, length, t,
                       np.zeros((1, 3)), 0, 0, 1, {})


def test_summary_and_table_iii():
    res = [_result(True, 0, 20.0, 40.0, "goal"), _result(False, 3, 5.0, 90.0, "stuck"),
           _result(True, 1, 22.0, 50.0, "goal")]
    s = summarise(res)
    assert s["success"] == 2 and s["trials"] == 3
    assert s["collisions_mean"] == pytest.approx(4 / 3, abs=1e-3)
    assert s["path_length_m"] == pytest.approx(21.0) and s["time_s"] == pytest.approx(45.0)
    assert s["time_all_s"] == pytest.approx(60.0)
    assert s["reasons"] == "goal:2,stuck:1"
    assert s["collided_with"] == "rubble:4"
    table = table_iii({"dem-trav": s, "gsat": summarise(res[:1])})
    lines = table.splitlines()
    assert s["success_ci95"] == pytest.approx([0.208, 0.939], abs=1e-3)  # Wilson, 2 of 3
    assert lines[0].startswith("| Method | Success | 95 % CI | Avg. collisions")
    assert lines[2] == "| DEM-Trav | 2/3 | 0.21-0.94 | 1.3 | 21.0 | 45.0 | 4/10, 6.6 |"
    assert lines[3] == "| GSAT (ours) | 1/1 | 0.21-1.00 | 0.0 | 20.0 | 40.0 | 10/10, 0.2 |"
    assert "| - | - |" in table_iii({"lesta": summarise([res[1]])})
    paired = paired_comparisons({"dem-trav": res, "gsat": res[::-1]})  # gsat is the reference
    assert list(paired) == ["gsat_vs_dem-trav"]
    assert paired["gsat_vs_dem-trav"]["only_a_succeeded"] == 0 and paired["gsat_vs_dem-trav"]["trials"] == 3
    assert paired_comparisons({"gsat": res}) == {}


def test_prepare_records_husky_drives_and_splits(tmp_path, monkeypatch):
    calls = {}

    def fake_train(data, train_seqs, val_seqs, out, cfg, device=None, seed=None, epochs=None, progress=True):
        calls["gsat"] = (Path(data), list(train_seqs), list(val_seqs), epochs)
        return {"epochs": epochs, "completed": epochs, "best": {}}

    def fake_lesta(samples, grid, params, seed):
        calls["lesta"] = (grid.nx, params.max_traversable_step)
        return {}, {"stop_reason": "test", "cells": 0}

    monkeypatch.setattr("gsat.train.train", fake_train)
    monkeypatch.setattr("gsat.baselines.lesta.train_lesta", fake_lesta)
    monkeypatch.setattr("gsat.baselines.lesta.save_lesta", lambda path, *a, **k: Path(path))
    manifest = prepare_nav_models(tmp_path, world_seed_train=11, sequences=2, frames=6, epochs=3, progress=False)
    assert manifest["gsat_checkpoint"] == str(tmp_path / "gsat" / "last.pt")  # no best.pt written
    assert calls["gsat"] == (tmp_path / "data", ["00"], ["01"], 3)
    assert calls["lesta"] == (53, 0.2)  # 8 m x 8 m at 0.15 m, the husky preset
    assert manifest["world_seed_train"] == 11 and manifest["train_seqs"] == ["00"]
    assert json.loads((tmp_path / "nav_models.json").read_text())["val_seqs"] == ["01"]
    sim = yaml.safe_load((tmp_path / "data" / "00" / "sim.yaml").read_text())
    assert sim["args"]["platform"] == "legged" and sim["args"]["columns"] == 512
    legged = sim["config"]["legged"]
    assert legged["length"] == pytest.approx(0.99) and legged["max_step"] == pytest.approx(0.15)
    assert legged["gait_amplitude"] == 0.0 and sim["config"]["objects"]["low_bushes_per_patch"] == 45
    assert sim["config"]["drive"]["excursion_share"] == 0.8 and legged["off_trail_cost"] == 0.3  # RECORD_OVERRIDES
    drive_cfg = sim["config"]["drive"]
    assert (drive_cfg["cross_country_share"], drive_cfg["slope_share"], drive_cfg["tau_cost"]) == (0.5, 0.5, 2.0)
    assert drive_cfg["bush_goal_share"] == 0.7
    (tmp_path / "gsat").mkdir(exist_ok=True)
    (tmp_path / "gsat" / "best.pt").write_bytes(b"")
    again = prepare_nav_models(tmp_path, world_seed_train=11, sequences=2, frames=6, epochs=3, progress=False)
    assert all(s.get("skipped") for s in again["sequences"])  # recorded drives are reused
    assert again["gsat_checkpoint"] == str(tmp_path / "gsat" / "best.pt")  # the validated epoch when there is one


def test_prepare_an_ensemble_trains_one_run_per_seed(tmp_path, monkeypatch):
    calls = []

    def fake_train(data, train_seqs, val_seqs, out, cfg, device=None, seed=None, epochs=None, progress=True):
        calls.append((Path(data), Path(out), seed))
        (Path(out)).mkdir(parents=True, exist_ok=True)
        (Path(out) / "best.pt").write_bytes(b"")
        return {"epochs": epochs, "completed": epochs, "best": {}}

    monkeypatch.setattr("gsat.train.train", fake_train)
    monkeypatch.setattr("gsat.baselines.lesta.train_lesta", lambda *a, **k: ({}, {"stop_reason": "test", "cells": 0}))
    monkeypatch.setattr("gsat.baselines.lesta.save_lesta", lambda path, *a, **k: Path(path))
    manifest = prepare_nav_models(tmp_path, world_seed_train=11, sequences=2, frames=6, epochs=3, seed=4,
                                  ensemble=3, progress=False)
    assert calls == [(tmp_path / "data", tmp_path / "gsat", 4),  # the others train from the first run's samples
                     (tmp_path / "gsat" / "cache", tmp_path / "gsat_seed5", 5),
                     (tmp_path / "gsat" / "cache", tmp_path / "gsat_seed6", 6)]
    assert manifest["gsat_ensemble"] == 3
    assert manifest["gsat_checkpoint"].split(",") == [str(tmp_path / d / "best.pt")
                                                      for d in ("gsat", "gsat_seed5", "gsat_seed6")]
    with pytest.raises(ValueError, match="at least 1"):
        prepare_nav_models(tmp_path, sequences=2, frames=6, ensemble=0, progress=False)


def test_cli_prepare_trains_the_models_then_runs_or_stops(tmp_path, monkeypatch, capsys):
    from gsat.cli import main

    calls = {}

    def fake_prepare(out, **kw):
        calls["prepare"] = (str(out), kw)
        return {"gsat_checkpoint": "g.pt", "lesta_checkpoint": "l.pt", "train_seqs": ["00"], "val_seqs": ["01"]}

    monkeypatch.setattr("gsat.navigate.prepare_nav_models", fake_prepare)
    monkeypatch.setattr("gsat.navigate.navigate", lambda **kw: calls.setdefault("navigate", kw) and {"table": "T"})
    models = str(tmp_path / "m")
    assert main(["navigate", "--prepare", "--models", models, "--trials", "0", "--frames", "6", "--sequences",
                 "2", "--epochs", "1", "--train-world-seed", "11"]) == 0
    out, kw = calls["prepare"]
    assert out == models and kw == {"world_seed_train": 11, "sequences": 2, "frames": 6, "epochs": 1, "seed": 0,
                                    "device": "cpu"}
    assert "navigate" not in calls and "g.pt" in capsys.readouterr().out
    assert main(["navigate", "--all", "--prepare", "--models", models, "--trials", "2"]) == 0
    assert calls["navigate"]["models"] == models and calls["navigate"]["trials"] == 2
    calls.pop("navigate")
    assert main(["navigate", "--method", "truth", "--trials", "1"]) == 0  # the oracle costmap needs no models
    assert calls["navigate"]["method"] == "truth" and calls["navigate"]["correct"] is None
    calls.pop("navigate")
    assert main(["navigate", "--method", "blind", "--correct", "missed", "--correct-classes", "rock,tree"]) == 0
    assert (calls["navigate"]["correct"], calls["navigate"]["correct_classes"]) == ("missed", "rock,tree")
    with pytest.raises(SystemExit):  # the oracle is a navigation method only: `gsat map` has no truth maps
        main(["map", "--method", "truth"])
    assert main(["navigate", "--prepare"]) == 2  # needs --models
    assert main(["navigate", "--prepare", "--models", models, "--trials", "0",
                 "--train-set", "loss.unlabeled_mean=unlabeled"]) == 0
    assert calls["prepare"][1]["cfg"].loss.unlabeled_mean == "unlabeled"
    assert main(["navigate", "--prepare", "--models", models, "--trials", "0", "--train-set", "loss.bogus=1"]) == 2
    config = tmp_path / "nav.yaml"
    config.write_text("loss:\n  split_scale: 1.45\n")
    assert main(["navigate", "--prepare", "--models", models, "--trials", "0", "--train-config", str(config),
                 "--train-set", "model.permeability=true", "--ensemble", "3"]) == 0
    cfg = calls["prepare"][1]["cfg"]
    assert cfg.loss.split_scale == 1.45 and cfg.model.permeability and calls["prepare"][1]["ensemble"] == 3


def test_set_nav_keys_reach_the_closed_loop_and_bad_ones_are_named(capsys):
    from gsat.cli import main
    from gsat.navigate import split_nav_overrides

    world, params = split_nav_overrides(["nav.slope_contact=cell", "nav.obstacle_threshold=1", "objects.rocks=3",
                                         "nav.dwa.v_max=0.8"])
    assert world == ["objects.rocks=3"]
    assert params.slope_contact == "cell" and params.obstacle_threshold == 1.0 and params.dwa.v_max == 0.8
    assert NavParams().dwa.v_max == 1.0  # the defaults untouched
    for bad, words in (("nav.slope_contact=wheel", "expected one of"), ("nav.speed=2", "NavParams"),
                       ("nav.substeps=fast", "expected an integer"), ("nav.dwa.nope=1", "DWAParams"),
                       ("nav.dwa.v_max.x=1", "nav.dwa.KEY")):
        with pytest.raises(ValueError, match=words):
            split_nav_overrides([bad])
    assert main(["navigate", "--method", "blind", "--set", "nav.speed=2"]) == 2
    assert "nav.speed" in capsys.readouterr().err


def test_gsat_method_of_several_checkpoints_is_their_ensemble(monkeypatch):
    from gsat.bench import fresh_predictor
    from gsat.navigate import make_method, map_grid
    from gsat.predict import EnsemblePredictor, GSATPredictor

    loaded = []

    def fake_load(cls, path, grid=None, device="cpu", z_range=None):
        loaded.append((str(path), grid))
        return fresh_predictor(grid, seed=len(loaded))

    monkeypatch.setattr(GSATPredictor, "from_checkpoint", classmethod(fake_load))
    one = make_method("gsat", "runs/a/best.pt")
    assert isinstance(one, GSATPredictor)
    ens = make_method("gsat", "runs/a/best.pt,runs/b/best.pt")
    assert isinstance(ens, EnsemblePredictor) and len(ens.members) == 2 and ens.grid == map_grid()
    assert [p for p, _ in loaded[1:]] == ["runs/a/best.pt", "runs/b/best.pt"]
    assert all(g == map_grid() for _, g in loaded)  # every member on the benchmark's grid


def test_cli_prints_the_paired_comparisons(monkeypatch, capsys):
    from gsat.cli import main

    comp = paired_comparison([True, True, False], [False, True, False], [0, 1, 2], [1, 1, 0])
    result = {"table": "T\n", "methods": ["dem-trav", "gsat"], "paired": {"gsat_vs_dem-trav": comp}}
    monkeypatch.setattr("gsat.navigate.navigate", lambda **kw: result)
    assert main(["navigate", "--all", "--trials", "3"]) == 0
    out = capsys.readouterr().out
    assert "gsat vs dem-trav on the same 3 trials: only gsat succeeded in 1, only dem-trav in 0" in out
    assert "collided less in 1, more in 1" in out
