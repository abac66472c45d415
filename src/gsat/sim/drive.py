"""Human-like operator and recording: pure pursuit along a planned route, 10 Hz poses, `simulate`.

The operator follows the route with pure pursuit (lookahead grows with speed), a preferred speed
that wanders in [speed_min, speed_max] (Ornstein-Uhlenbeck), slows for curves (v <= sqrt(a / k))
and for terrain it expects to be hard (the platform's ground-truth tau ahead). The robot moves with
the velocity the platform model measures (slip, drag), so the commanded and measured velocities
differ exactly as the model says. Poses are world <- sensor at each scan's stamp, with the
terrain's roll and pitch under the footprint; optional SLAM-like drift perturbs the recorded poses.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from gsat.data.frame import Frame
from gsat.data.kitti import SequenceWriter, atomic_write_text
from gsat.data.ontology import class_name
from gsat.sim.config import PlatformConfig, SimConfig, config_dict, sim_config
from gsat.sim.io import save_npz
from gsat.sim.lidar import Raycaster, sensor_model, simulate_scan
from gsat.sim.noise import rng_for
from gsat.sim.platform import PlatformModel
from gsat.sim.route import ROUTE_STEP, Route, plan_route
from gsat.sim.terrain import bilinear
from gsat.sim.world import World, build_world
from gsat.supervision import tau_from_velocity

log = logging.getLogger(__name__)

FRAME_PERIOD = 0.1  # [s] scans and poses at 10 Hz
W_MAX = 1.0  # [rad/s] largest commanded yaw rate


def rot_x(a: float) -> np.ndarray:
    """3x3 rotation about x by a [rad]."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """3x3 rotation about y by a [rad] (positive tilts +x down)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """3x3 rotation about z by a [rad]."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def base_pose(world: World, cfg: PlatformConfig, x: float, y: float, yaw: float, t: float) -> np.ndarray:
    """World <- base (4, 4) of a robot at (x, y, yaw) standing on the terrain at time t [s].

    Height, pitch and roll come from the ground under the footprint's corners; a legged body
    compensates `body_levelling` of them and sways with its gait.
    """
    cs, sn = np.cos(yaw), np.sin(yaw)
    local = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * [0.5 * cfg.length, 0.5 * cfg.width]
    corners = np.c_[x + cs * local[:, 0] - sn * local[:, 1], y + sn * local[:, 0] + cs * local[:, 1]]
    h = bilinear(world.grid, world.terrain.height, corners)  # front-left, front-right, rear-left, rear-right
    keep = 1.0 - cfg.body_levelling
    nose_up = keep * np.arctan2(0.5 * (h[0] + h[1] - h[2] - h[3]), cfg.length)
    left_up = keep * np.arctan2(0.5 * (h[0] + h[2] - h[1] - h[3]), cfg.width)
    z = float(h.mean())
    if cfg.gait_amplitude > 0:
        ph = 2 * np.pi * cfg.gait_frequency * t
        nose_up += np.radians(0.8) * np.sin(ph)
        left_up += np.radians(0.8) * np.sin(0.5 * ph + 0.7)
        z += 0.01 * np.sin(2 * ph)
    pose = np.eye(4)
    pose[:3, :3] = rot_z(yaw) @ rot_y(-nose_up) @ rot_x(left_up)
    pose[:3, 3] = [x, y, z]
    return pose


def mount(cfg: PlatformConfig) -> np.ndarray:
    """Base <- sensor (4, 4): the sensor `mount_height` above the ground, tilted down by mount_pitch."""
    m = np.eye(4)
    m[:3, :3] = rot_y(np.radians(cfg.mount_pitch_deg))
    m[:3, 3] = [cfg.mount_x, 0.0, cfg.mount_height]
    return m


@dataclass
class Drive:
    """A driven sequence: true and recorded sensor poses, stamps, velocities, tau."""

    true_poses: np.ndarray  # (K + 1, 4, 4) world <- sensor (one extra pose: end of the last sweep)
    poses: np.ndarray  # (K, 4, 4) recorded (with drift if configured)
    stamps: np.ndarray  # (K,) [s]
    cmd: np.ndarray  # (K, 3) [vx, vy, wz] commanded, body frame
    meas: np.ndarray  # (K, 3) measured, body frame
    tau: np.ndarray  # (K,)
    base: np.ndarray  # (K + 1, 3) [x, y, yaw] of the base
    route: Route


def _curvature(points: np.ndarray) -> np.ndarray:
    """|curvature| (M,) [1/m] along a polyline sampled ROUTE_STEP apart."""
    d = np.gradient(points, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return np.abs(np.gradient(heading)) / ROUTE_STEP


def drive(world: World, platform: str, cfg: SimConfig, frames: int, route_seed: int) -> Drive:
    """Plan a route and drive it for `frames` scans at 10 Hz (deterministic in world and route seed)."""
    model: PlatformModel = world.models[platform]
    pc: PlatformConfig = getattr(cfg, platform)
    dc = cfg.drive
    rng_route = rng_for(route_seed, "route", world.seed)
    rng_speed = rng_for(route_seed, "speed", world.seed)
    rng_track = rng_for(route_seed, "tracking", world.seed)
    rng_drift = rng_for(route_seed, "drift", world.seed)
    need = frames * FRAME_PERIOD * dc.speed_max * 1.1 + 20.0
    route = plan_route(world, model, dc, rng_route, need)
    pts = route.points
    if len(pts) < 3:
        raise RuntimeError(f"{world.preset} seed {world.seed}: no drivable route for the {platform} platform")
    length = len(pts) * ROUTE_STEP
    if length < need:  # a short route is driven back and forth (the operator turns around at its ends)
        log.info("route of %.0f m is shorter than the %.0f m needed; driving it back and forth", length, need)
        laps = int(np.ceil(need / length))
        pts = np.concatenate([pts if i % 2 == 0 else pts[::-1] for i in range(laps + 1)])
    curv = _curvature(pts)
    gt = bilinear(world.grid, world.rasters[f"gt_{platform}"], pts)  # (M,) expected tau along the route
    d0 = pts[min(5, len(pts) - 1)] - pts[0]
    x, y, yaw = float(pts[0, 0]), float(pts[0, 1]), float(np.arctan2(d0[1], d0[0]))
    v = dc.speed_min
    v_pref = dc.speed_mean
    steer_noise = 0.0
    near = 0
    ended = False
    dt = FRAME_PERIOD / dc.substeps
    base, cmds, meas = [], [], []
    for k in range(frames + 1):
        t = k * FRAME_PERIOD
        base.append((x, y, yaw))
        if k == frames:
            break
        # Nearest route point ahead (searching 5 m forward), lookahead target.
        win = pts[near : near + 50]
        near += int(np.argmin(np.hypot(win[:, 0] - x, win[:, 1] - y)))
        ahead = slice(near, min(near + 30, len(pts)))
        # Speed: preferred speed (OU), curve and terrain limits, acceleration limit.
        v_pref += (dc.speed_mean - v_pref) * FRAME_PERIOD / dc.speed_tau + 0.25 * np.sqrt(
            2 * FRAME_PERIOD / dc.speed_tau
        ) * rng_speed.standard_normal()
        v_pref = float(np.clip(v_pref, dc.speed_min, dc.speed_max))
        v_curve = np.sqrt(dc.lateral_accel / max(float(curv[ahead].max()), 1e-3))
        v_terrain = dc.speed_max * (0.3 + 0.7 * float(gt[ahead].min()) ** 2)
        target = float(np.clip(min(v_pref, v_curve, v_terrain), dc.speed_min, dc.speed_max))
        v = float(
            np.clip(
                v + np.clip(target - v, -dc.accel_max * FRAME_PERIOD, dc.accel_max * FRAME_PERIOD),
                dc.speed_min,
                dc.speed_max,
            )
        )
        look = max(0.8, dc.lookahead * v)
        j = min(near + int(look / ROUTE_STEP), len(pts) - 1)
        alpha = np.angle(np.exp(1j * (np.arctan2(pts[j, 1] - y, pts[j, 0] - x) - yaw)))
        steer_noise += -steer_noise * 0.2 + 0.02 * rng_speed.standard_normal()
        w = float(np.clip(2.0 * v * np.sin(alpha) / look + steer_noise, -W_MAX, W_MAX))
        cmd = np.array([v, 0.0, w])
        m = model.measured(cmd, x, y, yaw, t, rng_track)
        cmds.append(cmd)
        meas.append(m)
        for _ in range(dc.substeps):  # the robot moves with the measured (true) body velocity
            c, s = np.cos(yaw), np.sin(yaw)
            x += (c * m[0] - s * m[1]) * dt
            y += (s * m[0] + c * m[1]) * dt
            yaw += m[2] * dt
        if near >= len(pts) - 2 and not ended:
            ended = True
            log.warning("route ended after %d of %d frames; the robot keeps its last command", k + 1, frames)
    base = np.asarray(base)
    mnt = mount(pc)
    true_poses = np.stack(
        [base_pose(world, pc, bx, by, byaw, i * FRAME_PERIOD) @ mnt for i, (bx, by, byaw) in enumerate(base)]
    )
    poses = add_drift(true_poses[:frames], dc.drift, np.radians(dc.drift_yaw_deg), rng_drift)
    cmd_a, meas_a = np.asarray(cmds), np.asarray(meas)
    return Drive(
        true_poses,
        poses,
        np.arange(frames) * FRAME_PERIOD,
        cmd_a,
        meas_a,
        tau_from_velocity(cmd_a, meas_a),
        base,
        route,
    )


def add_drift(poses: np.ndarray, drift: float, drift_yaw: float, rng: np.random.Generator) -> np.ndarray:
    """Recorded poses (K, 4, 4): a random walk in position [m/sqrt(m)] and heading [rad/sqrt(m)]."""
    if drift <= 0 and drift_yaw <= 0:
        return poses.copy()
    out = np.empty_like(poses)
    d = np.eye(4)
    prev = poses[0][:3, 3]
    for k, p in enumerate(poses):  # one step per pose: the drift accumulates along the path
        ds = float(np.linalg.norm(p[:3, 3] - prev))
        prev = p[:3, 3]
        est = d @ p
        step = np.eye(4)
        step[:3, :3] = rot_z(drift_yaw * np.sqrt(ds) * rng.standard_normal())
        c = est[:3, 3]
        step[:3, 3] = c - step[:3, :3] @ c + drift * np.sqrt(ds) * rng.standard_normal(3) * [1.0, 1.0, 0.3]
        d = step @ d
        out[k] = d @ p
    return out


# ----------------------------------------------------------------------------- recording


def simulate(
    preset: str,
    platform: str,
    seed: int,
    frames: int,
    sequence: str,
    out: str | Path,
    lidar: str = "os1-64",
    columns: int = 1024,
    route_seed: int | None = None,
    bag: str | Path | None = None,
    png: str | Path | None = None,
    overrides: Sequence[str] | Mapping[str, Any] | None = None,
    progress: bool = True,
) -> dict:
    """Build a world, drive it and record `out/<sequence>/` (RELLIS-3D layout + world.npz); summary dict.

    Files in `out/<sequence>/`: os1_cloud_node_kitti_bin/, os1_cloud_node_semantickitti_label_id/,
    poses.txt, times.txt, calib.txt, velocity.txt (gsat.data.kitti.SequenceWriter), world.npz (world
    rasters and GT, see gsat.sim.world, plus traj_* arrays of this drive: true sensor poses, base
    x/y/yaw, tau per scan, the route; meta_platform, meta_route_seed, meta_lidar) and sim.yaml
    (arguments and full configuration). With `bag`
    the same frames also go to a ROS bag (gsat.sim.bag: `.bag` = ROS 1, else a ROS 2 mcap folder);
    `png` draws the world and the path (gsat.viz.sim). Same arguments give byte-identical files
    (bags included, with the pinned rosbags). `route_seed` (default: `seed`) drives a new route
    through the same world.
    """
    t_start = time.perf_counter()
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    if bag and Path(bag).exists():
        raise FileExistsError(f"{bag}: exists already; remove it or choose another --bag path")
    cfg = sim_config(preset, overrides, platform)
    route_seed = seed if route_seed is None else int(route_seed)
    world = build_world(preset, seed, cfg)
    sensor = sensor_model(lidar, columns)
    caster = Raycaster(world.mesh)
    t_world = time.perf_counter() - t_start
    t0 = time.perf_counter()
    run = drive(world, platform, cfg, frames, route_seed)
    t_drive = time.perf_counter() - t0
    seq_dir = Path(out) / sequence
    counts = np.zeros(256, dtype=np.int64)
    t_scan = t_write = 0.0
    n_valid = 0
    bar = tqdm(range(frames), desc=f"simulate {sequence}", unit="scan", disable=not (progress and sys.stderr.isatty()))
    bag_writer = None
    if bag:
        from gsat.sim.bag import SimBagWriter  # needs rosbags, only for --bag

        bag_writer = SimBagWriter(bag, sensor, mount(getattr(cfg, platform)))
    with SequenceWriter(seq_dir, layout="rellis") as writer, bag_writer or contextlib.nullcontext():
        for k in bar:
            t0 = time.perf_counter()
            scan = simulate_scan(
                caster,
                sensor,
                run.true_poses[k],
                run.true_poses[k + 1],
                cfg.lidar,
                rng_for(seed, "lidar", route_seed, k),
            )
            t_scan += time.perf_counter() - t0
            t0 = time.perf_counter()
            frame = Frame(
                points=scan.points,
                pose=run.poses[k],
                stamp=float(run.stamps[k]),
                labels=scan.labels,
                cmd_vel=run.cmd[k],
                meas_vel=run.meas[k],
                index=k,
            )
            writer.add(frame)
            if bag_writer is not None:
                bag_writer.add(frame)
            valid = scan.valid
            n_valid += int(valid.sum())
            counts += np.bincount(scan.labels[valid] & 0xFFFF, minlength=256)[:256]
            t_write += time.perf_counter() - t0
    t0 = time.perf_counter()
    arrays = world.npz_arrays()
    arrays.update(
        {
            "traj_true_poses": run.true_poses[:frames],
            "traj_base": run.base[:frames],
            "traj_tau": run.tau,
            "traj_route": run.route.points.astype(np.float32),
            "meta_platform": np.array(platform),
            "meta_route_seed": np.array(route_seed),
            "meta_lidar": np.array(f"{lidar}x{columns}"),
        }
    )
    save_npz(seq_dir / "world.npz", arrays)
    args = {
        "preset": preset,
        "platform": platform,
        "seed": int(seed),
        "frames": int(frames),
        "sequence": sequence,
        "lidar": lidar,
        "columns": int(columns),
        "route_seed": route_seed,
        "overrides": _plain_overrides(overrides),
    }
    atomic_write_text(seq_dir / "sim.yaml", yaml.safe_dump({"args": args, "config": config_dict(cfg)}, sort_keys=False))
    if png:
        from gsat.viz.sim import draw_world  # plotting stays out of the numerical modules

        draw_world(arrays, png, platform=platform, title=f"{preset} seed {seed} ({platform}, {sequence})")
    t_files = time.perf_counter() - t0
    total = time.perf_counter() - t_start
    return {
        "path": str(seq_dir),
        "frames": int(frames),
        "preset": preset,
        "platform": platform,
        "seed": int(seed),
        "route_seed": route_seed,
        "lidar": lidar,
        "columns": int(columns),
        "world_build_s": round(t_world, 3),
        "drive_s": round(t_drive, 3),
        "scan_s": round(t_scan, 3),
        "write_s": round(t_write + t_files, 3),
        "total_s": round(total, 3),
        "scans_per_s": round(frames / max(t_scan, 1e-9), 2),
        "points_per_scan": round(n_valid / frames, 1),
        "class_counts": {class_name(c): int(n) for c, n in enumerate(counts) if n},
        "tau_mean": round(float(run.tau.mean()), 4),
        "tau_min": round(float(run.tau.min()), 4),
        "speed_mean": round(float(run.cmd[:, 0].mean()), 3),
        "route_length_m": round(float(np.linalg.norm(np.diff(run.base[:, :2], axis=0), axis=1).sum()), 2),
        "excursions": int(run.route.excursions),
        "bag": str(bag) if bag else None,
        "png": str(png) if png else None,
    }


def _plain_overrides(overrides) -> list[str] | dict | None:
    """Overrides as YAML-safe plain data."""
    if overrides is None:
        return None
    if isinstance(overrides, Mapping):
        return json.loads(json.dumps(dict(overrides)))
    return [str(o) for o in overrides]
