"""Typed simulator configuration: world, terrain, objects, lidar, platform and operator sections.

`sim_config(preset, overrides)` gives the preset's defaults with `section.key=value` overrides
applied and validated through `gsat.config.merge_section`. Sections: `world`, `terrain`, `objects`,
`lidar`, `drive`, `wheeled`, `legged`; `platform.key=value` is an alias for the simulated platform's
section (resolved by `simulate`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import yaml

from gsat.config import ConfigError, merge_section

PRESETS = ("trail", "park", "hill")
PLATFORMS = ("wheeled", "legged")


@dataclass
class WorldConfig:
    """Extent and raster resolution of the square world, centred on the origin."""

    size: float = 100.0  # [m] side length
    resolution: float = 0.2  # [m] heightfield / raster cell


@dataclass
class TerrainConfig:
    """Heightfield, trails and roads, surfaces and patches."""

    hill_amplitude: float = 1.5  # [m] amplitude of the largest octave of the hills
    hill_wavelength: float = 40.0  # [m] wavelength of the largest octave
    octaves: int = 4  # each octave: half the wavelength, `persistence` times the amplitude
    persistence: float = 0.3
    max_slope_deg: float = 30.0  # hills are scaled down until the 99th-percentile slope is below this
    incline_deg: float = 0.0  # [deg] global hillside incline (along a seeded direction)
    grass_cover: float = 0.75  # share of the off-trail ground covered by grass (rest: dirt)
    grass_height_min: float = 0.05  # [m] porous grass layer height range
    grass_height_max: float = 0.3
    trail_kind: str = "dirt"  # surface of the main loop: dirt | concrete | asphalt
    trail_width_min: float = 2.0  # [m] trails and paths are 2-4 m wide bands
    trail_width_max: float = 4.0
    trail_smoothing: float = 6.0  # [m] std of the smoothing of the hills' profile along trails
    loop_radius: float = 0.32  # main loop radius as a share of the world size
    side_trails: int = 1  # extra trails (surface trail_kind) crossing the world
    roads: int = 0  # straight-ish asphalt roads (4 m)
    paths: int = 0  # extra concrete paths (park)
    trail_rough_share: float = 0.25  # share of the trail length that is uneven ("uneven road")
    trail_rough_amplitude: float = 0.02  # [m] std of the uneven trail relief
    rough_share: float = 0.08  # share of the off-trail area in rough patches
    rough_amplitude: float = 0.06  # [m] std of the rough patches' relief
    mud_patches: int = 3  # flat mud patches (on or beside trails)
    puddle_patches: int = 3  # flat puddles (on trails)
    patch_radius: float = 2.0  # [m] mean radius of mud / puddle patches
    ledges: int = 0  # terrain steps (ledges) of height up to ledge_height
    ledge_height: float = 0.25  # [m]


@dataclass
class ObjectsConfig:
    """Object counts for a 100 m x 100 m world (scaled with the area; at least 1 if non-zero)."""

    trees: int = 60
    conifer_share: float = 0.4
    tree_groves: int = 4  # share of trees clustered in groves around this many centres
    low_bush_patches: int = 6  # patches of low (< 0.6 m) bushes
    low_bushes_per_patch: int = 14
    high_bushes: int = 40  # single high (>= 0.6 m) bushes
    rocks: int = 40  # rocks 0.2-1.5 m
    rubble_piles: int = 4  # piles of small rocks (one instance each)
    logs: int = 8
    fences: int = 2  # fence lines
    poles: int = 6
    buildings: int = 0
    barriers: int = 4
    vehicles: int = 2
    persons: int = 3
    near_trail_share: float = 0.6  # share of the objects placed within a few metres of a trail
    trail_clearance: float = 0.6  # [m] free margin between trail bands and solid objects


@dataclass
class LidarConfig:
    """Sensor effects (the beam table and columns come from the model and `columns`)."""

    range_min: float = 0.8  # [m]
    range_max: float = 120.0  # [m]
    range_noise: float = 0.02  # [m] std along the ray
    dropout: float = 0.003  # probability of a lost return, everywhere
    far_dropout: float = 0.25  # extra dropout probability reached at range_max (linear from 40 m)
    grazing_dropout: float = 0.5  # extra dropout for incidence cosines below 0.05
    puddle_dropout: float = 0.7  # specular water: most returns are lost
    porous_rounds: int = 4  # re-casting rounds through porous surfaces
    motion_distortion: bool = True  # each column cast from the pose at its firing time
    intensity_noise: float = 0.15  # relative std of the intensity


@dataclass
class PlatformConfig:
    """Geometry, sensor mount and the tracking model's parameters of one platform (see platform.py)."""

    length: float = 0.6  # [m] footprint along the heading
    width: float = 0.55  # [m]
    radius: float = 0.45  # [m] clearance the operator keeps to obstacles
    mount_x: float = 0.0  # [m] sensor ahead of the base centre
    mount_height: float = 0.6  # [m] sensor above the ground
    mount_pitch_deg: float = 0.0  # [deg] positive tilts the sensor down
    nominal_speed: float = 1.0  # [m/s] commanded speed of the ground-truth raster
    slope_free_deg: float = 6.0  # [deg] no slowdown below this slope along the heading
    slope_stop_deg: float = 24.0  # [deg] full stop at this slope (uphill)
    max_slope_deg: float = 25.0  # [deg] cells steeper than this (any direction) cannot be entered
    downhill_factor: float = 0.5  # downhill slopes count this much
    side_slip: float = 0.8  # lateral slip [m/s per m/s] per unit sine of the cross slope
    slide_onset_deg: float = 90.0  # [deg] slope (any direction) above which the platform slides down the fall line
    slide_gain: float = 0.0  # [m/s per m/s] sliding speed at max_slope_deg (grows quadratically from the onset)
    roughness_scale: float = 0.03  # [m] rho0 in eta_rough = 1 / (1 + (rho / rho0)^2)
    max_step: float = 0.1  # [m] larger steps cannot be entered
    step_loss: float = 0.8  # eta_step = 1 - step_loss * (h / max_step)^2
    grass_drag: float = 0.8  # [1/m] eta_veg = exp(-drag * immersed height)
    bush_drag: float = 6.0  # [1/m]
    max_veg_height: float = 0.6  # [m] vegetation at least this high cannot be entered
    mud_efficiency: float = 0.5  # eta in mud
    puddle_efficiency: float = 0.85  # eta in puddles
    noise_v: float = 0.03  # [m/s] velocity noise std, grows with (1 - eta)
    noise_w: float = 0.03  # [rad/s]
    gait_amplitude: float = 0.0  # [m/s] periodic velocity oscillation of the gait
    gait_frequency: float = 2.0  # [Hz]
    body_levelling: float = 0.0  # share of the terrain's roll/pitch the body compensates (legs)
    off_trail_cost: float = 40.0  # operator's extra cost per metre off trails / roads
    bush_cost: float = 1000.0  # operator's extra cost per metre in low bushes


def wheeled_defaults() -> PlatformConfig:
    """SCOUT MINI / Husky-like skid-steer platform: low clearance, sensitive to slopes and roughness."""
    return PlatformConfig()


def legged_defaults() -> PlatformConfig:
    """Go2-like quadruped: climbs 0.18 m steps and steep slopes, walks through low bushes."""
    return PlatformConfig(
        length=0.7,
        width=0.4,
        radius=0.45,
        mount_x=0.1,
        mount_height=0.45,
        mount_pitch_deg=5.0,
        slope_free_deg=10.0,
        slope_stop_deg=40.0,
        max_slope_deg=35.0,
        downhill_factor=0.5,
        side_slip=0.3,
        roughness_scale=0.15,
        max_step=0.18,
        step_loss=0.3,
        grass_drag=0.4,
        bush_drag=0.8,
        max_veg_height=0.6,
        mud_efficiency=0.75,
        puddle_efficiency=0.8,
        noise_v=0.04,
        noise_w=0.04,
        gait_amplitude=0.04,
        gait_frequency=2.0,
        body_levelling=0.5,
        off_trail_cost=1.5,
        bush_cost=0.5,
    )


def husky_defaults() -> PlatformConfig:
    """Clearpath Husky-like skid-steer (0.99 m x 0.67 m, OS1-64 on top): 0.15 m steps, pushes through low bushes.

    Not one of the world's built-in platforms (`PLATFORMS`): the navigation benchmark (gsat.sim.nav,
    gsat.navigate) builds its `PlatformModel` from this section, and records its training drives by
    giving these values to the `legged` section (the operator that walks through low bushes).
    """
    return PlatformConfig(
        length=0.99,
        width=0.67,
        radius=0.6,
        mount_x=0.0,
        mount_height=0.75,
        mount_pitch_deg=0.0,
        nominal_speed=1.0,
        slope_free_deg=8.0,
        slope_stop_deg=32.0,
        max_slope_deg=27.0,
        downhill_factor=0.5,
        side_slip=0.6,
        roughness_scale=0.06,
        max_step=0.15,
        step_loss=0.6,
        grass_drag=0.5,
        bush_drag=1.0,
        max_veg_height=0.6,
        mud_efficiency=0.6,
        puddle_efficiency=0.85,
        noise_v=0.03,
        noise_w=0.03,
        gait_amplitude=0.0,
        body_levelling=0.0,
        off_trail_cost=1.5,
        bush_cost=0.5,
    )


@dataclass
class DriveConfig:
    """Human-like operator, route bias, SLAM-like drift."""

    speed_min: float = 0.3  # [m/s]
    speed_max: float = 1.5  # [m/s]
    speed_mean: float = 0.9  # [m/s] mean preferred speed (Ornstein-Uhlenbeck)
    speed_tau: float = 8.0  # [s] correlation time of the preferred speed
    accel_max: float = 0.5  # [m/s^2]
    lateral_accel: float = 0.4  # [m/s^2] speed limit in curves: v <= sqrt(a / curvature)
    lookahead: float = 1.2  # [m] pure pursuit lookahead at 1 m/s (scaled with speed, >= 0.8 m)
    goal_spacing: float = 8.0  # [m] between route goals along the trail
    side_offset: float = 0.3  # preferred lateral offset, share of the half width of the trail
    side_keep: float = 0.85  # probability that a goal lies on the preferred side
    excursion_share: float = 0.5  # legged: share of goals in low bushes / rough patches / grass off trail
    low_bush_share: float = 0.5  # legged: share of those excursions aimed at a low bush when one is in reach
    cross_country_share: float = 0.0  # share of goals anywhere the platform can go 6-15 m away (over hillsides)
    bush_goal_share: float = 0.0  # share of goals in a drivable low bush 3-25 m away (the operator seeks the patches)
    slope_share: float = 0.0  # legged: share of the other excursions aimed at a climbable slope when one is in reach
    slope_min_deg: float = 12.0  # [deg] a slope goal's ground is at least this steep ...
    slope_margin_deg: float = 3.0  # [deg] ... and this much below the platform's max_slope_deg
    grass_share: float = 0.35  # wheeled: share of goals on open grass beside the trail (RELLIS-like driving)
    plan_resolution: float = 0.4  # [m] planning grid
    tau_cost: float = 8.0  # route cost per metre of (1 - ground-truth tau): how much the operator avoids hard ground
    # route cost per metre of max(0, clearance_soft - clearance) [per m of path and m of clearance]: how wide a
    # berth the operator gives obstacles beyond the platform's radius (0: it passes them as closely as allowed)
    clearance_cost: float = 3.0
    clearance_soft: float = 1.5  # [m]
    drift: float = 0.0  # SLAM drift: translation random walk [m per sqrt(m) travelled]
    drift_yaw_deg: float = 0.0  # [deg per sqrt(m)] heading random walk
    substeps: int = 5  # integration steps per 0.1 s frame


@dataclass
class SimConfig:
    """All simulator sections; `sim_config(preset)` fills the preset's defaults."""

    world: WorldConfig = field(default_factory=WorldConfig)
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    wheeled: PlatformConfig = field(default_factory=wheeled_defaults)
    legged: PlatformConfig = field(default_factory=legged_defaults)


# Preset values applied on top of the dataclass defaults (section -> key -> value).
PRESET_VALUES: dict[str, dict[str, dict[str, Any]]] = {
    # RELLIS-3D-like: a dirt trail loop through grass with puddles and mud, tree groves, bushes,
    # some rocks, a fence, parked vehicles, people.
    "trail": {
        "terrain": {
            "hill_amplitude": 0.7,
            "hill_wavelength": 50.0,
            "mud_patches": 4,
            "puddle_patches": 5,
            "side_trails": 1,
        },
        # Denser than the defaults so that the 12 m x 12 m evaluation window holds RELLIS-3D's share of
        # obstacle cells: 81 % of the labelled cells normal on route 02 of world 7 (the fixture scan of
        # RELLIS-3D: 84 %); with the defaults it was 92 %, where "everything traversable" scores F1 0.96.
        "objects": {
            "trees": 150,
            "high_bushes": 120,
            "rocks": 80,
            "low_bush_patches": 12,
            "near_trail_share": 0.8,
            "buildings": 0,
            "poles": 4,
            "fences": 2,
            "barriers": 4,
            "vehicles": 2,
        },
    },
    # DITER++-like park: concrete paths and an asphalt road, mown lawns, trees, lamp poles,
    # fences, buildings, benches-like barriers, few rocks.
    "park": {
        "terrain": {
            "hill_amplitude": 0.4,
            "hill_wavelength": 50.0,
            "trail_kind": "concrete",
            "side_trails": 0,
            "paths": 2,
            "roads": 1,
            "grass_cover": 0.92,
            "grass_height_min": 0.05,
            "grass_height_max": 0.12,
            "trail_rough_share": 0.1,
            "trail_rough_amplitude": 0.015,
            "rough_share": 0.02,
            "mud_patches": 1,
            "puddle_patches": 2,
        },
        "objects": {
            "trees": 70,
            "conifer_share": 0.2,
            "tree_groves": 2,
            "low_bush_patches": 4,
            "high_bushes": 30,
            "rocks": 10,
            "rubble_piles": 1,
            "logs": 2,
            "fences": 4,
            "poles": 16,
            "buildings": 3,
            "barriers": 8,
            "vehicles": 3,
            "persons": 6,
        },
    },
    # The paper's Gazebo hill world: a hillside with slopes, trees, rocks, high bushes and passable
    # low bushes, ledges.
    "hill": {
        "terrain": {
            "hill_amplitude": 3.5,
            "hill_wavelength": 45.0,
            "incline_deg": 8.0,
            "trail_smoothing": 15.0,
            "grass_cover": 0.5,
            "side_trails": 1,
            "rough_share": 0.15,
            "trail_rough_share": 0.35,
            "mud_patches": 2,
            "puddle_patches": 1,
            "ledges": 6,
        },
        "objects": {
            "trees": 70,
            "conifer_share": 0.6,
            "low_bush_patches": 9,
            "high_bushes": 60,
            "rocks": 70,
            "rubble_piles": 6,
            "logs": 10,
            "fences": 1,
            "poles": 2,
            "buildings": 0,
            "barriers": 2,
            "vehicles": 1,
            "persons": 2,
        },
    },
}

# Classes every preset must contain (RELLIS-3D ids), checked by the tests.
PRESET_CLASSES: dict[str, tuple[int, ...]] = {
    "trail": (1, 3, 4, 5, 8, 15, 17, 18, 19, 27, 31, 33, 34),
    "park": (1, 3, 4, 5, 8, 10, 12, 17, 18, 19, 23, 27, 31, 34),
    "hill": (1, 3, 4, 5, 8, 15, 17, 18, 19, 27, 31, 33, 34),
}


def _parse_overrides(overrides: Sequence[str] | Mapping[str, Any] | None) -> list[tuple[str, str, Any]]:
    """(section, key, value) triples from `section.key=value` strings or a {'section.key': value} map."""
    items: list[tuple[str, Any]] = []
    if overrides is None:
        return []
    if isinstance(overrides, Mapping):
        items = list(overrides.items())
    else:
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"--set {item!r}: expected section.key=value (e.g. world.size=80)")
            path, raw = item.split("=", 1)
            try:
                value = yaml.safe_load(raw) if raw.strip() else ""
            except yaml.YAMLError as exc:
                raise ConfigError(f"--set {item!r}: cannot parse value: {exc}") from exc
            items.append((path, value))
    out = []
    for path, value in items:
        parts = str(path).strip().split(".")
        if len(parts) != 2:
            raise ConfigError(f"--set {path!r}: expected section.key=value (e.g. terrain.hill_amplitude=3)")
        out.append((parts[0], parts[1], value))
    return out


def sim_config(
    preset: str = "trail",
    overrides: Sequence[str] | Mapping[str, Any] | None = None,
    platform: str = "wheeled",
) -> SimConfig:
    """The preset's configuration with overrides applied (`platform.*` goes to `platform`'s section)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    if platform not in PLATFORMS:
        raise ConfigError(f"unknown platform {platform!r} (known: {', '.join(PLATFORMS)})")
    cfg = SimConfig()
    for name, values in PRESET_VALUES[preset].items():
        merge_section(getattr(cfg, name), values, f"preset {preset}: {name}")
    sections = {f.name for f in dataclasses.fields(SimConfig)}
    for section, key, value in _parse_overrides(overrides):
        name = platform if section == "platform" else section
        if name not in sections:
            known = ", ".join(sorted(sections | {"platform"}))
            raise ConfigError(f"--set {section}.{key}: unknown section '{section}' (known: {known})")
        merge_section(getattr(cfg, name), {key: value}, f"--set {section}")
    validate(cfg)
    return cfg


def validate(cfg: SimConfig) -> None:
    """Reject values the simulator cannot work with, naming the key."""
    w, t, d = cfg.world, cfg.terrain, cfg.drive
    if not 20.0 <= w.size <= 400.0:
        raise ConfigError(f"world.size: {w.size} m is outside [20, 400]")
    if not 0.05 <= w.resolution <= 1.0:
        raise ConfigError(f"world.resolution: {w.resolution} m is outside [0.05, 1]")
    if t.trail_kind not in ("dirt", "concrete", "asphalt"):
        raise ConfigError(f"terrain.trail_kind: {t.trail_kind!r} is not dirt, concrete or asphalt")
    if not 0 < t.trail_width_min <= t.trail_width_max:
        raise ConfigError("terrain.trail_width_min must be positive and <= terrain.trail_width_max")
    if not 0 <= t.grass_height_min <= t.grass_height_max:
        raise ConfigError("terrain.grass_height_min must be >= 0 and <= terrain.grass_height_max")
    if t.octaves < 1:
        raise ConfigError("terrain.octaves: must be at least 1")
    if not 0.05 <= t.loop_radius <= 0.45:
        raise ConfigError("terrain.loop_radius: must lie in [0.05, 0.45] (share of world.size)")
    if not 0 < d.speed_min <= d.speed_mean <= d.speed_max:
        raise ConfigError("drive: need 0 < speed_min <= speed_mean <= speed_max")
    if d.substeps < 1:
        raise ConfigError("drive.substeps: must be at least 1")
    if d.clearance_cost < 0.0 or d.clearance_soft <= 0.0:
        raise ConfigError(f"drive.clearance_cost must be >= 0 and drive.clearance_soft > 0 [m], got "
                          f"{d.clearance_cost} and {d.clearance_soft}")
    for name in ("excursion_share", "low_bush_share", "grass_share", "cross_country_share", "bush_goal_share",
                 "slope_share"):
        if not 0.0 <= getattr(d, name) <= 1.0:
            raise ConfigError(f"drive.{name}: must lie in [0, 1], got {getattr(d, name)}")
    for name in ("wheeled", "legged"):
        pc = getattr(cfg, name)
        if pc.slide_gain < 0.0:
            raise ConfigError(f"{name}.slide_gain: must be >= 0, got {pc.slide_gain}")
        if pc.slide_gain > 0.0 and not 0.0 <= pc.slide_onset_deg < pc.max_slope_deg:
            raise ConfigError(f"{name}.slide_onset_deg: {pc.slide_onset_deg} must lie in [0, max_slope_deg = "
                              f"{pc.max_slope_deg}) when slide_gain > 0")
    if cfg.lidar.porous_rounds < 1:
        raise ConfigError("lidar.porous_rounds: must be at least 1")
    if not 0 < cfg.lidar.range_min < cfg.lidar.range_max:
        raise ConfigError("lidar: need 0 < range_min < range_max")


def config_dict(cfg: SimConfig) -> dict:
    """Plain nested dict of a SimConfig (for YAML / npz metadata)."""
    return dataclasses.asdict(cfg)


def world_key(cfg: SimConfig) -> dict:
    """The sections that determine the world (a world depends on these, the preset and the seed)."""
    d = config_dict(cfg)
    return {k: d[k] for k in ("world", "terrain", "objects", "wheeled", "legged")}
