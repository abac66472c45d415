"""Closed-loop traversability-aware navigation in the simulator (paper Sec. VI-B): scan -> map -> DWA -> motion.

Every control period (10 Hz, `NavParams.control_period`):

1. plan: DWA (gsat.sim.dwa) on the rolling costmap towards the current waypoint of the trial's route
   (a list of local goals; no global map), or the next command of a running recovery;
2. move: the platform model (gsat.sim.platform.PlatformModel.measured) turns the command into the body
   velocity (slip on slopes, drag in vegetation, mud), integrated in `substeps` steps; commands are
   limited by the DWA acceleration limits (the wheel controllers' set point is the last command);
3. collide: after each substep the footprint (`footprint_scale` of length x width, the platform model's
   contact patch) is checked against the world's truth, the platform's `blocked` raster (trees, rocks and
   other solid objects above max_step, high bushes, steps; slopes beyond the platform where the body rests
   on one, `NavParams.slope_contact`) and the world's edge; a collision stops the robot at its last free
   pose, is counted and starts a recovery;
4. sense: one OS1 scan from the sensor pose at the start of the period to the pose at its end (mount
   height and pitch on the terrain's roll and pitch, motion distortion), levelled with the start pose;
5. map: the method's 8 m x 8 m local map at 0.15 m (any object with `predict(points) -> LocalMap`, or
   `predict_at(points, pose)`) is fused into the rolling costmap.

Rolling costmap (`RollingCostmap`): a world-aligned window of map_length x map_length metres centred on
the robot (ROS's rolling-window local costmap); each scan's known cells are fused in log-odds
(p clipped to [0.1, 0.9], |L| <= 3.5, the `gsat.mapping.FusedMap` rule) so that one noisy scan cannot
flip a cell; cells that leave the window are forgotten. The DWA costmap thresholds it at 0.5.

Unknown cells are free (`unknown="free"`, nav2's default for local costmaps), the same for every
method: the OS1-64 0.75 m above the ground sees no ground within about 2.5 m (lowest beam -16.4 deg)
and nothing behind obstacles, so treating unknown as obstacle would box every method in at the start
and behind every obstacle; tall obstacles next to the robot are still seen by the upper beams, and the
rolling window remembers what was seen from farther away.

Recovery (after a collision): back off `backoff_distance` at `backoff_speed`, rotate `rotate_angle_deg`
away from the side that touched, resume. A stuck robot (no `stuck_progress` towards the waypoint within
`stuck_time`) rotates towards the freer side. The mission fails when a recovery manoeuvre itself
collides, after more than `max_collisions_per_leg` collisions or `max_stuck_recoveries` stuck recoveries
between two waypoints, or when the time limit runs out. Waypoints count as reached within
`goal_tolerance`, or (all but the last) once the robot is past them along the route within `pass_width`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from gsat.bev import Grid
from gsat.data.frame import finite_returns
from gsat.mapping import LocalMap, elevation_layer, world_lookup
from gsat.sim.config import LidarConfig, PlatformConfig
from gsat.sim.drive import base_pose, mount
from gsat.sim.dwa import Costmap, DWAParams, plan, point_clearance
from gsat.sim.lidar import Raycaster, SensorModel, sensor_model, simulate_scan
from gsat.sim.objects import BARRIER, BUILDING, BUSH, FENCE, LOG, PERSON, POLE, RUBBLE, TREE, VEHICLE
from gsat.sim.platform import PlatformModel
from gsat.sim.terrain import nearest_cell
from gsat.supervision import level_points

log = logging.getLogger(__name__)

RNG_TRACKING, RNG_LIDAR = 1, 2  # sub-streams of a trial's noise seed
SLOPE_CONTACTS = ("body", "cell")  # NavParams.slope_contact (see `contact`)


@dataclass
class NavParams:
    """Closed-loop parameters (paper Sec. VI-B where it says; units in the comments)."""

    control_period: float = 0.1  # [s] 10 Hz: one scan, one map and one plan per period
    substeps: int = 5  # integration and collision-check steps per period
    lidar: str = "os1-64"
    columns: int = 512  # OS1-64 in its 512 x 10 Hz mode
    range_max: float = 8.0  # [m] rays are cast no farther (the 8 m map reaches 5.7 m from the sensor)
    map_length: float = 8.0  # [m] local map and costmap side (paper: 8 m x 8 m)
    map_resolution: float = 0.15  # [m] (paper: 0.15 m)
    obstacle_threshold: float = 0.5  # costmap: traversability below this is an obstacle (paper: 0.5)
    unknown: str = "free"  # unknown costmap cells: "free" or "obstacle" (see the module docstring)
    fusion_p_clip: float = 0.1  # per-scan probabilities clipped to [p, 1 - p] before the log-odds update
    fusion_l_max: float = 3.5  # |log-odds| clamp
    goal_tolerance: float = 1.0  # [m] a waypoint is reached this close
    pass_width: float = 1.5  # [m] an intermediate waypoint also counts once passed within this lateral offset
    footprint_scale: float = 0.8  # share of length x width checked for collisions (the model's contact patch)
    # slopes beyond the platform collide where the body's contact patch rests on one ("body": the mean gradient
    # under the footprint), or wherever a footprint point touches a too steep cell ("cell"); see `contact`
    slope_contact: str = "body"
    backoff_distance: float = 0.5  # [m] recovery: reverse this far
    backoff_speed: float = 0.3  # [m/s]
    rotate_angle_deg: float = 60.0  # [deg] recovery: then rotate in place this much
    rotate_speed: float = 0.6  # [rad/s]
    recovery_timeout: float = 6.0  # [s] per recovery phase (a phase that cannot finish ends after this)
    max_collisions_per_leg: int = 3  # more collisions between two waypoints: the mission fails
    stuck_time: float = 10.0  # [s] window of the progress check
    stuck_progress: float = 0.3  # [m] the distance to the waypoint must shrink this much within stuck_time
    max_stuck_recoveries: int = 2  # more stuck recoveries between two waypoints: the mission fails
    time_limit: float = 0.0  # [s] mission time limit; 0: 30 s + 3 x route length / v_max
    stop_at_goal: bool = True  # False: keep driving (benchmarks) until the time limit
    dwa: DWAParams = field(default_factory=DWAParams)

    def __post_init__(self) -> None:
        if self.slope_contact not in SLOPE_CONTACTS:
            raise ValueError(f"nav.slope_contact={self.slope_contact!r}: expected one of {', '.join(SLOPE_CONTACTS)}")
        if self.unknown not in ("free", "obstacle"):
            raise ValueError(f"nav.unknown={self.unknown!r}: expected 'free' or 'obstacle'")
        if self.substeps < 1 or self.control_period <= 0:
            raise ValueError("nav.substeps must be >= 1 and nav.control_period > 0 [s]")


@dataclass
class Trial:
    """One navigation task: start pose, route (list of local goals) and its noise seed."""

    index: int
    start: np.ndarray  # (3,) [x m, y m, yaw rad] of the base
    waypoints: np.ndarray  # (W, 2) [m] local goals, the last one is the goal
    seed: int  # tracking and LiDAR noise
    route: np.ndarray | None = None  # (M, 2) [m] the reference path the waypoints were taken from (plots)
    info: dict = field(default_factory=dict)

    @property
    def length(self) -> float:
        """Route length [m] from the start through the waypoints."""
        pts = np.vstack([self.start[None, :2], self.waypoints])
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    def to_dict(self) -> dict:
        """JSON-ready fields (floats as Python floats, which JSON round-trips exactly)."""
        return {"index": int(self.index), "start": np.asarray(self.start, float).tolist(),
                "waypoints": np.asarray(self.waypoints, float).tolist(), "seed": int(self.seed),
                "route": None if self.route is None else np.asarray(self.route, float).tolist(), "info": self.info}

    @classmethod
    def from_dict(cls, d: dict) -> Trial:
        """The trial of `to_dict`'s output; ValueError when a field is missing or has the wrong shape."""
        try:
            start = np.asarray(d["start"], dtype=float)
            waypoints = np.asarray(d["waypoints"], dtype=float).reshape(-1, 2)
            route = None if d.get("route") is None else np.asarray(d["route"], dtype=float).reshape(-1, 2)
            trial = cls(int(d["index"]), start, waypoints, int(d["seed"]), route, dict(d.get("info") or {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a trial: {exc}") from exc
        if start.shape != (3,) or len(waypoints) == 0:
            raise ValueError(f"not a trial: start {start.shape}, {len(waypoints)} waypoints")
        return trial


@dataclass
class TrialResult:
    """Outcome of one mission."""

    success: bool
    reason: str  # "goal", "timeout", "collisions", "stuck", "recovery"
    collisions: int
    collision_xy: np.ndarray  # (C, 2) [m]
    collision_with: list[str]  # (C,) what each collision touched (`contact_object`)
    path_length: float  # [m] driven
    time: float  # [s] mission time until the goal or the failure
    trajectory: np.ndarray  # (K, 3) [x, y, yaw] of the base, one row per control period
    waypoints_reached: int
    recoveries: int
    steps: int
    timing: dict  # wall seconds per stage: scan, map, plan, move

    def summary(self) -> dict:
        """Plain JSON-able numbers of the result (no arrays)."""
        return {
            "success": bool(self.success),
            "reason": self.reason,
            "collisions": int(self.collisions),
            "collision_with": list(self.collision_with),
            "path_length_m": round(float(self.path_length), 3),
            "time_s": round(float(self.time), 2),
            "waypoints_reached": int(self.waypoints_reached),
            "recoveries": int(self.recoveries),
            "steps": int(self.steps),
        }


# ----------------------------------------------------------------------------- truth and collisions


def footprint_points(cfg: PlatformConfig, x: float, y: float, yaw: float, scale: float) -> np.ndarray:
    """Points (P, 2) [m] at most 0.1 m apart over `scale` of the platform's length x width rectangle at a pose."""
    length, width = scale * cfg.length, scale * cfg.width
    u = np.linspace(-0.5 * length, 0.5 * length, int(np.ceil(length / 0.1)) + 1)
    w = np.linspace(-0.5 * width, 0.5 * width, int(np.ceil(width / 0.1)) + 1)
    uu, ww = (a.ravel() for a in np.meshgrid(u, w, indexing="ij"))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([x + c * uu - s * ww, y + s * uu + c * ww], axis=1)


def contact(model: PlatformModel, x: float, y: float, yaw: float, scale: float,
            slope_contact: str = "body") -> np.ndarray:
    """Footprint points (P,) bool that touch the truth: blocked cells of the platform or beyond the world's edge.

    Slopes beyond the platform's `max_slope_deg`: with `slope_contact="body"` they count where the body
    stands on them, when the mean terrain gradient under the footprint's points (the plane the contact patch
    rests on) is steeper than the limit; its points on too steep cells then touch. With "cell" any point on a
    cell steeper than the limit touches, so a corner grazing the first cell of a smooth slope field 0.1 deg
    beyond the limit counts as a collision. Vegetation, steps and objects count per point either way.
    """
    g = model.f.grid
    pts = footprint_points(model.cfg, x, y, yaw, scale)
    ix, iy = nearest_cell(g, pts)
    outside = (pts[:, 0] < g.x_min) | (pts[:, 0] >= g.x_max) | (pts[:, 1] < g.y_min) | (pts[:, 1] >= g.y_max)
    if slope_contact == "cell":
        return model.blocked[ix, iy] | outside
    if slope_contact != "body":
        raise ValueError(f"slope_contact={slope_contact!r}: expected one of {', '.join(SLOPE_CONTACTS)}")
    hit = model.obstructed[ix, iy] | outside
    steep = model.steep[ix, iy]
    if steep.any():  # the mean gradient can exceed the limit only where some cell does
        tilt = np.hypot(model.f.gx[ix, iy].mean(), model.f.gy[ix, iy].mean())  # tan of the body's slope
        if tilt > np.tan(np.radians(model.cfg.max_slope_deg)):
            hit |= steep
    return hit


def in_collision(model: PlatformModel, x: float, y: float, yaw: float, scale: float = 0.8,
                 slope_contact: str = "body") -> bool:
    """True when the footprint at a pose touches the truth (see `contact`)."""
    return bool(contact(model, x, y, yaw, scale, slope_contact).any())


OBSTACLE_CLASSES = (TREE, POLE, VEHICLE, BUILDING, LOG, PERSON, FENCE, BUSH, BARRIER, RUBBLE)  # RELLIS-3D ids


def contact_object(model: PlatformModel, classes: np.ndarray | None, x: float, y: float, yaw: float,
                   scale: float, slope_contact: str = "body") -> str:
    """What a touching footprint hits: the commonest object class name, else 'step', 'slope', 'tall vegetation'
    or 'world edge'.

    classes: the world's (nx, ny) RELLIS-3D class raster, or None (a hand-made world: 'obstacle'). An object
    class names a touching point only where the point is obstructed (`PlatformModel.obstructed`), not merely
    steep: grass or low bushes on a slope beyond the platform are a slope. A bush cell counts where its
    vegetation stops the platform (`PlatformModel.tall_vegetation`) and is called a high bush; a low bush on a
    terrain step is a step. Without an object: 'step' where a touching point's terrain step exceeds the
    platform's max_step, else 'tall vegetation' (of a non-bush class), else 'slope' where one is too steep.
    """
    from gsat.data.ontology import class_name

    g = model.f.grid
    pts = footprint_points(model.cfg, x, y, yaw, scale)
    hit = contact(model, x, y, yaw, scale, slope_contact)
    inside = (pts[:, 0] >= g.x_min) & (pts[:, 0] < g.x_max) & (pts[:, 1] >= g.y_min) & (pts[:, 1] < g.y_max)
    if not (hit & inside).any():
        return "world edge" if hit.any() else "none"
    if classes is None:
        return "obstacle"
    ix, iy = nearest_cell(g, pts[hit & inside])
    cls = classes[ix, iy]
    solid = np.isin(cls, OBSTACLE_CLASSES) & model.obstructed[ix, iy] & ((cls != BUSH) | model.tall_vegetation[ix, iy])
    if not solid.any():
        if (model.f.step[ix, iy] > model.cfg.max_step).any():
            return "step"
        if model.tall_vegetation[ix, iy].any():
            return "tall vegetation"
        return "slope" if model.steep[ix, iy].any() else "obstacle"  # 'obstacle': a hand-made truth
    values, counts = np.unique(cls[solid], return_counts=True)
    top = int(values[np.argmax(counts)])
    return "high bush" if top == BUSH else class_name(top)


def contact_side(model: PlatformModel, x: float, y: float, yaw: float, scale: float,
                 slope_contact: str = "body") -> float:
    """Mean lateral offset [m] of the touching footprint points (> 0: obstacle on the left), 0 when none."""
    pts = footprint_points(model.cfg, x, y, yaw, scale)
    hit = contact(model, x, y, yaw, scale, slope_contact)
    if not hit.any():
        return 0.0
    lateral = -np.sin(yaw) * (pts[hit, 0] - x) + np.cos(yaw) * (pts[hit, 1] - y)
    return float(lateral.mean())


def local_cell_centres(grid: Grid) -> np.ndarray:
    """Centres (C, 2) [m] of a local grid's cells in the levelled sensor frame, in ravel order."""
    cx, cy = grid.cell_centers()
    return np.stack([a.ravel() for a in np.meshgrid(cx, cy, indexing="ij")], axis=1)


def world_cells(local_xy: np.ndarray, pose: np.ndarray, world: Grid) -> tuple[np.ndarray, np.ndarray]:
    """World raster cells (ix, iy) (C,) under local points (C, 2) [m] of a levelled scan at pose (4, 4)."""
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = local_xy.T
    xy = np.stack([pose[0, 3] + c * lx - s * ly, pose[1, 3] + s * lx + c * ly], axis=1)  # (C, 2) world [m]
    return nearest_cell(world, xy)


def method_map(method, points: np.ndarray, pose: np.ndarray) -> LocalMap:
    """A mapping method's local map of a levelled scan taken at pose (`predict_at` when it has one)."""
    if hasattr(method, "predict_at"):
        return method.predict_at(points, pose)
    return method.predict(points)


def reset_method(method) -> None:
    """Start a mission: a method that keeps state over scans (a `reset()` method) forgets it; others are unchanged."""
    if hasattr(method, "reset"):
        method.reset()


class TruthPredictor:
    """Oracle method for tests and upper bounds: traversability 0 on the platform's blocked cells, else 1.

    Like the real methods it only knows the cells its scan's points fall in (levelled sensor frame).
    """

    name = "truth"

    def __init__(self, model: PlatformModel, grid: Grid):
        self.model, self.grid = model, grid
        self.local = local_cell_centres(grid)  # (C, 2)

    def predict_at(self, points: np.ndarray, pose: np.ndarray) -> LocalMap:
        """Local map of a levelled scan (N, >=3) taken at pose (4, 4) world <- sensor."""
        elevation, observed = elevation_layer(points, self.grid)
        ix, iy = world_cells(self.local, pose, self.model.f.grid)
        free = (~self.model.blocked[ix, iy]).reshape(self.grid.shape).astype(np.float32)
        trav = np.where(observed, free, np.nan).astype(np.float32)
        return LocalMap(self.grid, trav, 1.0 - trav, trav.copy(), elevation, observed)


class BlindPredictor:
    """Reference method: every observed cell traversable, i.e. a robot that follows its local goals and sees nothing.

    What a benchmark's routes give away: a method should do better than this.
    """

    name = "blind"

    def __init__(self, grid: Grid):
        self.grid = grid

    def predict(self, points: np.ndarray) -> LocalMap:
        """Local map of a levelled scan (N, >=3): 1 on the observed cells, NaN elsewhere."""
        elevation, observed = elevation_layer(points, self.grid)
        trav = np.where(observed, 1.0, np.nan).astype(np.float32)
        return LocalMap(self.grid, trav, 1.0 - trav, trav.copy(), elevation, observed)


# ----------------------------------------------------------------------------- rolling costmap


class RollingCostmap:
    """World-aligned square window around the robot holding log-odds traversability fused over scans."""

    def __init__(self, extent: Grid, length: float = 8.0, resolution: float = 0.15, p_clip: float = 0.1,
                 l_max: float = 3.5):
        nx = int(np.ceil((extent.x_max - extent.x_min) / resolution))
        ny = int(np.ceil((extent.y_max - extent.y_min) / resolution))
        self.grid = Grid(extent.x_min, extent.y_min, resolution, nx, ny)  # world-fixed storage
        self.n = int(round(length / resolution))  # window side in cells
        self.p_clip, self.l_max = p_clip, l_max
        self.logodds = np.zeros(self.grid.shape, dtype=np.float32)
        self.seen = np.zeros(self.grid.shape, dtype=bool)
        self.origin: tuple[int, int] | None = None  # (i0, j0) of the current window

    def window_origin(self, x: float, y: float) -> tuple[int, int]:
        """Storage indices (i0, j0) of the window centred on (x, y) [m]."""
        g = self.grid
        return (int(np.floor((x - g.x_min) / g.resolution - 0.5 * self.n)),
                int(np.floor((y - g.y_min) / g.resolution - 0.5 * self.n)))

    def window_grid(self) -> Grid:
        """The current window as a world-frame Grid."""
        i0, j0 = self.origin or (0, 0)
        g = self.grid
        return Grid(g.x_min + i0 * g.resolution, g.y_min + j0 * g.resolution, g.resolution, self.n, self.n)

    def _block(self, i0: int, j0: int) -> tuple[slice, slice]:
        g = self.grid
        return (slice(max(i0, 0), min(i0 + self.n, g.nx)), slice(max(j0, 0), min(j0 + self.n, g.ny)))

    def recentre(self, x: float, y: float) -> None:
        """Move the window to (x, y) [m]; cells that leave it are forgotten."""
        new = self.window_origin(x, y)
        if self.origin is not None and new != self.origin:
            si, sj = self._block(*self.origin)
            ii = np.arange(si.start, si.stop)[:, None]
            jj = np.arange(sj.start, sj.stop)[None, :]
            gone = (ii < new[0]) | (ii >= new[0] + self.n) | (jj < new[1]) | (jj >= new[1] + self.n)
            self.seen[si, sj] &= ~gone
            self.logodds[si, sj] = np.where(gone, 0.0, self.logodds[si, sj])
        self.origin = new

    def add(self, local: LocalMap, pose: np.ndarray) -> None:
        """Fuse a local map (levelled sensor frame) taken at pose (4, 4) world <- sensor; window centred on it."""
        self.recentre(float(pose[0, 3]), float(pose[1, 3]))
        world, cell, _ = world_lookup(local.grid, pose, self.grid)
        trav = local.traversability.ravel()[cell]
        i, j = np.divmod(world, self.grid.ny)
        i0, j0 = self.origin
        use = np.isfinite(trav) & (i >= i0) & (i < i0 + self.n) & (j >= j0) & (j < j0 + self.n)
        p = np.clip(trav[use].astype(np.float64), self.p_clip, 1.0 - self.p_clip)
        flat_l, flat_s = self.logodds.ravel(), self.seen.ravel()  # views
        w = world[use]
        flat_l[w] = np.clip(flat_l[w] + np.log(p / (1.0 - p)), -self.l_max, self.l_max)
        flat_s[w] = True

    def traversability(self) -> tuple[Grid, np.ndarray]:
        """The window's grid and fused traversability (n, n) float32 in [0, 1], NaN unknown."""
        grid = self.window_grid()
        out = np.full((self.n, self.n), np.nan, dtype=np.float32)
        i0, j0 = self.origin or (0, 0)
        si, sj = self._block(i0, j0)
        sub = out[si.start - i0 : si.stop - i0, sj.start - j0 : sj.stop - j0]
        prob = 1.0 / (1.0 + np.exp(-self.logodds[si, sj]))
        sub[...] = np.where(self.seen[si, sj], prob, np.nan)
        return grid, out

    def costmap(self, threshold: float = 0.5, unknown: str = "free") -> Costmap:
        """DWA costmap of the current window."""
        grid, trav = self.traversability()
        return Costmap.from_traversability(grid, trav, threshold, unknown)


# ----------------------------------------------------------------------------- the loop


def limit_command(cmd: tuple[float, float], prev: tuple[float, float], p: DWAParams, period: float
                  ) -> tuple[float, float]:
    """Command (v, w) moved towards `cmd` from `prev` by at most the acceleration limits over one period."""
    dv, dw = p.accel_v * period, p.accel_w * period
    return (float(prev[0] + np.clip(cmd[0] - prev[0], -dv, dv)), float(prev[1] + np.clip(cmd[1] - prev[1], -dw, dw)))


def waypoint_reached(xy: np.ndarray, waypoints: np.ndarray, k: int, p: NavParams) -> bool:
    """Whether waypoint k is reached from xy (2,): within goal_tolerance, or passed (all but the last)."""
    wk = waypoints[k]
    if np.hypot(*(xy - wk)) <= p.goal_tolerance:
        return True
    if k + 1 >= len(waypoints):
        return False
    d = waypoints[k + 1] - wk
    n = np.hypot(*d)
    if n < 1e-9:
        return True
    rel = xy - wk
    along = (rel @ d) / n
    lateral = abs(rel[0] * d[1] - rel[1] * d[0]) / n
    return bool(along > 0 and lateral <= p.pass_width)


@dataclass
class _Recovery:
    """A running recovery: phases of (v, w, amount) done in order; amount in m (backoff) or rad (rotate)."""

    phases: list  # [(kind, v, w, amount)]
    start_xy: np.ndarray
    start_yaw: float
    started: float  # [s] mission time at the start of the current phase
    flipped: bool = False  # a rotation that touched was turned round once


class Navigator:
    """Runs missions of one platform in one world with one mapping method (scan simulation included)."""

    def __init__(self, world, model: PlatformModel, method, params: NavParams | None = None,
                 caster: Raycaster | None = None, sensor: SensorModel | None = None):
        self.world, self.model, self.method = world, model, method
        self.p = params or NavParams()
        self.caster = caster or Raycaster(world.mesh)
        self.sensor = sensor or sensor_model(self.p.lidar, self.p.columns)
        lc: LidarConfig = world.cfg.lidar
        self.lidar_cfg = dataclasses.replace(lc, range_max=min(lc.range_max, self.p.range_max))
        self.mount = mount(model.cfg)
        self.local_grid = Grid.centered(self.p.map_length, self.p.map_length, self.p.map_resolution)
        # called at every stuck recovery with (rolling costmap, x, y [m], current waypoint (2,) [m]); None: nothing
        self.on_stuck = None

    def sensor_pose(self, x: float, y: float, yaw: float, t: float) -> np.ndarray:
        """World <- sensor (4, 4) of the base at (x, y, yaw) standing on the terrain at time t [s]."""
        return base_pose(self.world, self.model.cfg, x, y, yaw, t) @ self.mount

    def local_map(self, points: np.ndarray, pose: np.ndarray) -> LocalMap:
        """The method's local map of a levelled scan taken at pose."""
        return method_map(self.method, points, pose)

    def sense(self, pose0: np.ndarray, pose1: np.ndarray, rng: np.random.Generator, costmap: RollingCostmap,
              timing: dict) -> None:
        """Scan from pose0 to pose1, map it with the method and fuse it into the rolling costmap."""
        t0 = time.perf_counter()
        scan = simulate_scan(self.caster, self.sensor, pose0, pose1, self.lidar_cfg, rng)
        pts = level_points(scan.points[finite_returns(scan.points)], pose0)
        t1 = time.perf_counter()
        costmap.add(self.local_map(pts, pose0), pose0)
        t2 = time.perf_counter()
        timing["scan"] += t1 - t0
        timing["map"] += t2 - t1

    def run(self, trial: Trial) -> TrialResult:
        """Drive one mission; returns its outcome."""
        p, model, dwa = self.p, self.model, self.p.dwa
        period, sub = p.control_period, p.substeps
        rng_track = np.random.default_rng([int(trial.seed), RNG_TRACKING])
        rng_lidar = np.random.default_rng([int(trial.seed), RNG_LIDAR])
        limit = p.time_limit if p.time_limit > 0 else 30.0 + 3.0 * trial.length / dwa.v_max
        costmap = RollingCostmap(model.f.grid, p.map_length, p.map_resolution, p.fusion_p_clip, p.fusion_l_max)
        reset_method(self.method)  # what a method fused over the last mission's scans is forgotten with its costmap
        timing = {"scan": 0.0, "map": 0.0, "plan": 0.0, "move": 0.0}
        x, y, yaw = (float(v) for v in trial.start)
        if in_collision(model, x, y, yaw, p.footprint_scale, p.slope_contact):
            raise ValueError(f"trial {trial.index}: the start pose {trial.start} touches an obstacle")
        t, cmd = 0.0, (0.0, 0.0)
        pose = self.sensor_pose(x, y, yaw, t)
        self.sense(pose, pose, rng_lidar, costmap, timing)
        traj, hits, touched = [(x, y, yaw)], [], []
        classes = getattr(self.world, "rasters", {}).get("classes")  # (nx, ny) RELLIS-3D ids, None: hand-made
        leg, leg_collisions, leg_stuck = 0, 0, 0
        collisions = recoveries = 0
        best_d, best_t = np.inf, 0.0
        recovery: _Recovery | None = None
        reason, success = "timeout", False
        steps = int(np.ceil(limit / period - 1e-9))
        k = 0
        for k in range(1, steps + 1):
            goal = trial.waypoints[leg]
            # 1. plan (or recover)
            t0 = time.perf_counter()
            if recovery is None:
                cm = costmap.costmap(p.obstacle_threshold, p.unknown)
                res = plan(np.array([x, y, yaw]), cmd, goal, cm, dwa)
                cmd = (res.v, res.w)
            else:
                cmd, done = self._recovery_command(recovery, cmd, x, y, yaw, t)
                if done:
                    recovery = None
                    best_d, best_t = np.hypot(x - goal[0], y - goal[1]), t
            t1 = time.perf_counter()
            timing["plan"] += t1 - t0
            # 2. move with the platform model, 3. collide
            meas = model.measured(np.array([cmd[0], 0.0, cmd[1]]), x, y, yaw, t, rng_track)
            dt = period / sub
            hit = False
            for _ in range(sub):
                c, s = np.cos(yaw), np.sin(yaw)
                nxt = (x + (c * meas[0] - s * meas[1]) * dt, y + (s * meas[0] + c * meas[1]) * dt, yaw + meas[2] * dt)
                if in_collision(model, *nxt, p.footprint_scale, p.slope_contact):
                    hit = True
                    side = contact_side(model, *nxt, p.footprint_scale, p.slope_contact)
                    touched.append(contact_object(model, classes, *nxt, p.footprint_scale, p.slope_contact))
                    break
                x, y, yaw = nxt
            yaw = float(np.angle(np.exp(1j * yaw)))
            t = k * period
            timing["move"] += time.perf_counter() - t1
            traj.append((x, y, yaw))
            # 4. sense and 5. map
            pose1 = self.sensor_pose(x, y, yaw, t)
            self.sense(pose, pose1, rng_lidar, costmap, timing)
            pose = pose1
            if hit:
                collisions += 1
                leg_collisions += 1
                hits.append((x, y))
                cmd = (0.0, 0.0)
                if recovery is not None:
                    phase = recovery.phases[0] if recovery.phases else None
                    if phase is not None and phase[0] == "rotate" and not recovery.flipped:
                        recovery.phases[0] = ("rotate", 0.0, -phase[2], phase[3])  # try the other way round
                        recovery.flipped, recovery.start_yaw, recovery.started = True, yaw, t
                        continue
                    reason = "recovery"
                    break
                if leg_collisions > p.max_collisions_per_leg:
                    reason = "collisions"
                    break
                recoveries += 1
                turn = -np.sign(side) if side != 0 else 1.0
                recovery = _Recovery([("backoff", -p.backoff_speed, 0.0, p.backoff_distance),
                                      ("rotate", 0.0, turn * p.rotate_speed, np.radians(p.rotate_angle_deg))],
                                     np.array([x, y]), yaw, t)
                continue
            # waypoints, progress
            xy = np.array([x, y])
            while leg < len(trial.waypoints) and waypoint_reached(xy, trial.waypoints, leg, p):
                leg += 1
                leg_collisions = leg_stuck = 0
                best_d, best_t = np.inf, t
            if leg >= len(trial.waypoints):
                if p.stop_at_goal:
                    reason, success = "goal", True
                    break
                leg = len(trial.waypoints) - 1
            if recovery is None:
                d = float(np.hypot(*(xy - trial.waypoints[leg])))
                if d < best_d - p.stuck_progress or not np.isfinite(best_d):
                    best_d, best_t = d, t
                elif t - best_t > p.stuck_time:
                    leg_stuck += 1
                    if leg_stuck > p.max_stuck_recoveries:
                        reason = "stuck"
                        break
                    recoveries += 1
                    if self.on_stuck is not None:
                        self.on_stuck(costmap, x, y, trial.waypoints[leg])
                    turn = self._freer_side(costmap, x, y, yaw)
                    recovery = _Recovery([("rotate", 0.0, turn * p.rotate_speed, np.radians(p.rotate_angle_deg))],
                                         xy, yaw, t)
                    best_t = t
        trajectory = np.asarray(traj)
        length = float(np.linalg.norm(np.diff(trajectory[:, :2], axis=0), axis=1).sum())
        return TrialResult(success, reason, collisions, np.asarray(hits, dtype=np.float64).reshape(-1, 2), touched,
                           length, k * period, trajectory, leg, recoveries, k,
                           {n: round(v, 4) for n, v in timing.items()})

    def _recovery_command(self, rec: _Recovery, prev: tuple[float, float], x: float, y: float, yaw: float,
                          t: float) -> tuple[tuple[float, float], bool]:
        """Next command of a recovery and whether it has finished (phases end on their amount or timeout)."""
        p = self.p
        while rec.phases:
            kind, v, w, amount = rec.phases[0]
            done_amount = (np.hypot(x - rec.start_xy[0], y - rec.start_xy[1]) if kind == "backoff"
                           else abs(np.angle(np.exp(1j * (yaw - rec.start_yaw)))))
            if done_amount < amount and t - rec.started < p.recovery_timeout:
                return limit_command((v, w), prev, p.dwa, p.control_period), False
            rec.phases.pop(0)
            rec.start_xy, rec.start_yaw, rec.started = np.array([x, y]), yaw, t
        return limit_command((0.0, 0.0), prev, p.dwa, p.control_period), True

    def _freer_side(self, costmap: RollingCostmap, x: float, y: float, yaw: float) -> float:
        """+1 (turn left) or -1: the side whose heading, rotate_angle away, has more clearance 1.5 m ahead."""
        cm = costmap.costmap(self.p.obstacle_threshold, self.p.unknown)
        a = np.radians(self.p.rotate_angle_deg)
        heads = np.array([yaw + a, yaw - a])
        pts = np.stack([x + 1.5 * np.cos(heads), y + 1.5 * np.sin(heads)], axis=1)
        clear = point_clearance(pts, cm, self.p.dwa.clearance_max)
        return 1.0 if clear[0] >= clear[1] else -1.0


def run_trial(world, model: PlatformModel, method, trial: Trial, params: NavParams | None = None,
              caster: Raycaster | None = None) -> TrialResult:
    """One mission of `trial` with a mapping method (see `Navigator`)."""
    return Navigator(world, model, method, params, caster).run(trial)
