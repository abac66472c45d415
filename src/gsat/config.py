"""Typed configuration with the paper's defaults, YAML load/dump (safe_load only) and `--set` overrides."""

from __future__ import annotations

import copy
import dataclasses
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A configuration file or override is invalid (unknown key, wrong type, bad value)."""


@dataclass
class GridConfig:
    """BEV grid centred on the sensor (DESIGN.md: 12 m x 12 m at 0.15 m = 80 x 80)."""

    length_x: float = 12.0  # [m] extent along x, centred on the sensor
    length_y: float = 12.0  # [m] extent along y
    resolution: float = 0.15  # [m] cell size
    z_min: float = -2.0  # [m] crop, levelled sensor frame
    z_max: float = 2.0  # [m]


@dataclass
class SupervisionConfig:
    """Velocity-tracking score tau (eqs. 2-3) and the trajectory window of each scan."""

    eta: float = 20.0  # sigmoid sharpness [s^2/m^2]
    v_th: float = 0.2  # midpoint of the sigmoid, on v_error [m^2/s^2]
    window: int = 50  # n: future samples (or frames, see window_unit) supervising each scan
    window_unit: str = "samples"  # "samples": n x sample_period seconds of poses (authors: 50 x 0.3 s); "frames"
    past_window: int = 0  # also the poses this many samples (frames) BEFORE the scan; 0: the paper (future only)
    min_gap: float = 0.2  # [m] poses thinned to at least this spacing
    near_range: float = 1.5  # [m] poses (and points) closer than this to the sensor are dropped
    footprint_length: float = 1.2  # [m] along the heading
    footprint_width: float = 1.0  # [m]
    sample_period: float = 0.3  # [s] at most one training sample per this interval
    require_motion: bool = True  # skip scans with zero commanded velocity (when commands exist)
    drop_near_points: bool = False  # also drop LiDAR points within near_range (authors' choice)


@dataclass
class PillarConfig:
    """Pillarization (eq. 4): at most M points per pillar, 7 features each."""

    max_points: int = 32  # M
    seed: int = 0  # seed of the random subset when a pillar holds more than M points
    # > 0: points more than this above their local ground (the lowest point within overhang_radius) are dropped
    # before pillarization: tree crowns and branches the platform passes under (`gsat.bev.below_overhang`;
    # beyond the paper, which keeps the whole z range)
    overhang_height: float = 0.0  # [m]
    overhang_radius: float = 0.45  # [m]


@dataclass
class ModelConfig:
    """PointPillars-style network widths (paper Sec. III-B; authors' sizes)."""

    pillar_channels: int = 16
    backbone_channels: int = 16
    # 3x3 convs after the stride-2 one and their dilation: receptive field 3 + 4 * dilation * convs cells
    # (authors: 3 convs, dilation 1: 15 cells, 2.25 m at 0.15 m)
    backbone_convs: int = 3
    backbone_dilation: int = 1
    feature_dim: int = 32  # q in R^32
    encoder_hidden: int = 16
    latent_dim: int = 8  # z in R^8
    recon_hidden: int = 16
    dropout: float = 0.2
    latent_activation: bool = True  # branches read BN + ReLU + dropout of z (authors' layout), else z itself
    # q += a per-pillar Linear + BN + ReLU at full resolution (not in the authors' code, whose stride-2 backbone
    # and x2 upsampling blur one-cell obstacles into the ground): pillar (the pillar features, default) |
    # stats (each pillar's mean x_l, y_l, z and sigma_z) | none (the authors' layout); 0 on empty cells
    cell_skip: str = "pillar"
    # > 0: an 8th point feature, each point's height above the local ground (the lowest point within this
    # half-width [m], `gsat.bev.local_ground`), beside eq. 4's absolute z; 0: the paper's 7 features
    ground_radius: float = 0.0  # [m]
    # a further point feature, each pillar's ray permeability (`gsat.permeability`: the share of the scan's rays
    # that pass through the cell's occupied height band; rocks stop them, foliage does not); false: the paper
    permeability: bool = False
    # > 0: a further point feature, each pillar's local ground slope (tan of a least-squares plane through the
    # lowest z of the occupied cells within this half-width [m], `gsat.bev.local_slope`); 0: the paper
    slope_radius: float = 0.0  # [m]
    empty_cells_unknown: bool = True  # maps mark cells without points unknown


@dataclass
class LossConfig:
    """Joint objective (eqs. 10-13) and the Table I configurations."""

    mode: str = "normal_anomalous"  # none | all_unlabeled | anomalous_only | normal_anomalous
    lambda_anom: float = 1.0
    lambda_recon: float = 1.0
    lambda_reg: float = 20.0
    zeta: float = 1e-6
    include_empty: bool = False  # supervise cells without points as unlabeled (the paper does)
    recon_standardize: bool = True  # eq. 11 target: detached q z-scored per feature over the batch
    unlabeled_mean: str = "per_set"  # eq. 10's normal and anomalous terms: per-set means (paper) | "unlabeled"
    # the training split (eq. 9): unlabeled cells with d <= split_scale * r are normal; 1 = the paper. Maps,
    # validation and evaluation keep d <= r
    split_scale: float = 1.0
    # weight of the synthetic obstacles' own terms in eqs. 10 and 12 (augment.obstacles; beyond the paper)
    synthetic_weight: float = 1.0


@dataclass
class HypersphereConfig:
    """Positive hypersphere: centre every k epochs, radius EMA every epoch."""

    center_every: int = 5  # k [epochs]
    radius_momentum: float = 0.5  # epsilon
    calibrate_bn: bool = True  # BN running statistics from one pass over the data before the epoch-0 centre
    unit_radius: bool = True  # after each radius update, rescale the latent so that r = 1 (function-preserving)
    # split the unlabeled cells (eq. 9) in training by the eval-mode head's latents, in which o and r were
    # estimated (training-mode latents lie several r further out: BN batch statistics, dropout; see docs/training.md)
    eval_split: bool = True
    # ... and by the eval-mode backbone's q of the same batch (one more forward without grad): with the
    # training-mode backbone (batch statistics) the split drifted from the eval-mode sphere over the epochs
    eval_split_backbone: bool = True


@dataclass
class AugmentConfig:
    """Geometric augmentations of training samples (Sec. III-D, Table II)."""

    flip: bool = True
    flip_prob: float = 0.5
    yaw: bool = True
    yaw_max_deg: float = 90.0
    pitch: bool = True
    pitch_max_ground_slope_deg: float = 10.0  # only scans whose single ground segment is flatter
    ransac_threshold: float = 0.1  # [m] inlier distance to the ground plane
    ransac_iterations: int = 64
    # synthetic solid obstacles cast into each training scan and labelled anomalous (beyond the paper;
    # gsat.synthetic_obstacles): count per scan (0 = off), top height and width ranges [m]
    obstacles: int = 0
    obstacle_height_min: float = 0.2
    obstacle_height_max: float = 0.5
    obstacle_width_min: float = 0.3
    obstacle_width_max: float = 1.0
    # porous synthetic obstacles, vegetation taller than the platform pushes through (cast after the solid
    # ones, labelled the same): count per scan (0 = off), top height and width ranges [m], extinction [1/m]
    obstacle_bushes: int = 0
    obstacle_bush_height_min: float = 0.8
    obstacle_bush_height_max: float = 1.6
    obstacle_bush_width_min: float = 0.6
    obstacle_bush_width_max: float = 1.6
    obstacle_bush_density: float = 1.6


@dataclass
class TrainConfig:
    """Optimisation (paper Sec. IV-A: Adam, lr 5e-4, batch 12, 100 epochs)."""

    optimizer: str = "adam"
    lr: float = 5e-4
    weight_decay: float = 0.0
    batch_size: int = 12
    epochs: int = 100
    seed: int = 0
    workers: int = -1  # DataLoader workers per loader (-1 = auto: 0 on a <= 2-core CPU run, else half the cores)
    threads: int = 0  # torch intra-op threads of training (0 = auto: on CPU the cores the workers leave free)
    amp: bool = True  # used on CUDA only
    # pillar encoder, backbone and neck normalise by their running statistics in training too (frozen BN),
    # recalibrated by one pass over the non-augmented training set before every hypersphere estimate: the
    # training forward is the network as it maps, and the eval-mode split needs no second backbone pass
    frozen_bn: bool = False
    # validation metric that picks best.pt: "f1" of the hypersphere split (d <= r, the paper's protocol),
    # "tau_f1" of the traversability head (tau >= 0.5, what maps use), or "min_f1", the smaller of the two:
    # a checkpoint is best when both its outputs are (the split can be good before the tau head is trained)
    select: str = "min_f1"
    # weight averaging (SWA, Izmailov et al. 2018): the mean of the weights at the end of each of the last N
    # epochs, its BN statistics recalibrated and its hypersphere estimated afresh, written as RUN/average.pt
    # (0 = off); the end-of-epoch weights swing from epoch to epoch while the validation F1 barely moves
    average_epochs: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N


@dataclass
class EvaluationConfig:
    """Paper protocol (Sec. V-A): 12 m x 12 m at 0.15 m, unknown cells excluded."""

    length_x: float = 12.0
    length_y: float = 12.0
    resolution: float = 0.15
    tau_threshold: float = 0.5  # for `--gt platform`


@dataclass
class DataConfig:
    """Dataset options shared by readers."""

    ontology: str = ""  # optional YAML overriding the normal/anomalous/ignored mapping
    max_pose_gap: float = 0.5  # [s] scans across larger gaps between poses are skipped (bags)


@dataclass
class Config:
    """The whole configuration; each section is a dataclass with the paper's defaults."""

    grid: GridConfig = field(default_factory=GridConfig)
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)
    pillars: PillarConfig = field(default_factory=PillarConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    hypersphere: HypersphereConfig = field(default_factory=HypersphereConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    data: DataConfig = field(default_factory=DataConfig)


LOSS_MODES = ("none", "all_unlabeled", "anomalous_only", "normal_anomalous")
WINDOW_UNITS = ("samples", "frames")  # what the supervision window n counts
UNLABELED_MEANS = ("per_set", "unlabeled")  # how eq. 10 averages its normal and anomalous terms
SELECT_METRICS = ("f1", "tau_f1", "min_f1")  # which validation F1 picks best.pt
_CHOICES = (("loss", "mode", LOSS_MODES), ("loss", "unlabeled_mean", UNLABELED_MEANS),
            ("supervision", "window_unit", WINDOW_UNITS),
            ("train", "select", SELECT_METRICS))  # (section, key, allowed values) checked by _validate


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


# YAML 1.1 (PyYAML) reads exponents without a dot ("1e-5") as strings; a float field takes them as numbers
_EXPONENT_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _coerce(value: Any, kind: Any, where: str) -> Any:
    """Check `value` against the annotated type `kind`; ints are accepted for floats."""
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in typing.get_args(kind):
            try:
                return _coerce(value, option, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} matches none of {kind}")
    if kind is type(None):
        if value is None:
            return None
        raise ConfigError(f"{where}: expected null, got {value!r}")
    if origin in (list, tuple):
        (item,) = typing.get_args(kind)[:1] or (Any,)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        return [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if kind is Any:
        return value
    if kind is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {type(value).__name__} {value!r}")
    if kind is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str) and _EXPONENT_NUMBER.fullmatch(value.strip()):
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    if kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected an integer, got {type(value).__name__} {value!r}")
    if kind is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {type(value).__name__} {value!r}")
    raise ConfigError(f"{where}: unsupported type {kind}")


def merge_section(section: Any, values: dict, where: str) -> None:
    """Set fields of a dataclass `section` from a mapping, checking keys and types."""
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: expected a mapping of keys, got {type(values).__name__}")
    kinds = _field_types(type(section))
    for key, value in values.items():
        if key not in kinds:
            raise ConfigError(f"{where}: unknown key '{key}' (known: {', '.join(sorted(kinds))})")
        setattr(section, key, _coerce(value, kinds[key], f"{where}.{key}"))


def _validate(cfg: Config) -> None:
    for sec, key, allowed in _CHOICES:
        value = getattr(getattr(cfg, sec), key)
        if value not in allowed:
            raise ConfigError(f"{sec}.{key}: '{value}' is not one of {', '.join(allowed)}")
    for name in ("length_x", "length_y", "resolution"):
        for sec in ("grid", "evaluation"):
            if getattr(getattr(cfg, sec), name) <= 0:
                raise ConfigError(f"{sec}.{name}: must be positive")
    if cfg.grid.z_min >= cfg.grid.z_max:
        raise ConfigError("grid.z_min must be below grid.z_max")
    if cfg.pillars.max_points < 1:
        raise ConfigError("pillars.max_points: must be at least 1")
    if cfg.loss.synthetic_weight < 0:
        raise ConfigError("loss.synthetic_weight: must be >= 0")
    a = cfg.augment
    if a.obstacles < 0 or not (0 < a.obstacle_height_min <= a.obstacle_height_max
                               and 0 < a.obstacle_width_min <= a.obstacle_width_max):
        raise ConfigError("augment.obstacles must be >= 0, and augment.obstacle_height_min/max and "
                          "obstacle_width_min/max positive ranges (min <= max) [m]")
    if a.obstacle_bushes < 0 or a.obstacle_bush_density <= 0 or not (
            0 < a.obstacle_bush_height_min <= a.obstacle_bush_height_max
            and 0 < a.obstacle_bush_width_min <= a.obstacle_bush_width_max):
        raise ConfigError("augment.obstacle_bushes must be >= 0, augment.obstacle_bush_density > 0 [1/m], and "
                          "obstacle_bush_height_min/max and obstacle_bush_width_min/max positive ranges [m]")
    if cfg.loss.split_scale <= 0:
        raise ConfigError("loss.split_scale: must be positive (1: the paper's split at the radius)")
    if cfg.model.backbone_convs < 0 or cfg.model.backbone_dilation < 1:
        raise ConfigError("model.backbone_convs must be >= 0 and model.backbone_dilation >= 1")
    if cfg.pillars.overhang_height < 0 or cfg.pillars.overhang_radius <= 0:
        raise ConfigError("pillars.overhang_height must be >= 0 [m] (0: keep every height, as the paper) and "
                          "pillars.overhang_radius > 0 [m]")
    if cfg.model.ground_radius < 0:
        raise ConfigError("model.ground_radius: must be >= 0 [m] (0: the paper's 7 point features)")
    if cfg.model.slope_radius < 0:
        raise ConfigError("model.slope_radius: must be >= 0 [m] (0: no slope feature, as the paper)")
    if cfg.train.batch_size < 1 or cfg.train.epochs < 0:
        raise ConfigError("train.batch_size must be >= 1 and train.epochs >= 0")
    if cfg.train.average_epochs < 0:
        raise ConfigError(f"train.average_epochs must be >= 0 (0 = off), got {cfg.train.average_epochs}")
    if not 0.0 <= cfg.hypersphere.radius_momentum <= 1.0:
        raise ConfigError("hypersphere.radius_momentum: must lie in [0, 1]")
    if cfg.hypersphere.center_every < 1:
        raise ConfigError("hypersphere.center_every: must be at least 1")
    if cfg.supervision.window < 0 or cfg.supervision.past_window < 0:
        raise ConfigError("supervision.window and supervision.past_window: must be >= 0 (poses after / before)")


def config_from_dict(values: dict | None, where: str = "config") -> Config:
    """Build a Config from a nested mapping, rejecting unknown keys and wrong types."""
    cfg = Config()
    values = values or {}
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: the top level must be a mapping of sections")
    sections = _field_types(Config)
    for name, sub in values.items():
        if name not in sections:
            raise ConfigError(f"{where}: unknown section '{name}' (known: {', '.join(sections)})")
        merge_section(getattr(cfg, name), sub or {}, f"{where}: {name}")
    _validate(cfg)
    return cfg


# The settings of the shipped per-platform configs (configs/<platform>.yaml holds the same, for `--config`):
# what `gsat demo` and `bench_quality` train each platform with. The wheeled platform uses the defaults.
PLATFORM_OVERRIDES = {"legged": ("grid.length_x=18", "grid.length_y=18", "supervision.past_window=50",
                                  "model.dropout=0.3", "model.cell_skip=none")}  # = configs/legged.yaml


def platform_config(platform: str, base: Config | None = None) -> Config:
    """A copy of `base` (default: the defaults) with the platform's `PLATFORM_OVERRIDES` applied."""
    return apply_overrides(copy.deepcopy(base) if base is not None else Config(),
                           list(PLATFORM_OVERRIDES.get(platform, ())))


# Settings whose default changed: a stored config (a checkpoint's) that lacks one was written while the former
# default applied, so it gets that value rather than today's default.
FORMER_DEFAULTS = {("model", "cell_skip"): "none",  # the per-pillar skip became the default after this key existed
                   ("train", "select"): "f1"}  # best.pt was picked by the split's F1 before this key existed


def with_former_defaults(values: dict) -> dict:
    """A copy of a stored nested config with `FORMER_DEFAULTS` filled in where its section lacks the key."""
    out = {name: dict(sub) if isinstance(sub, dict) else sub for name, sub in values.items()}
    for (section, key), former in FORMER_DEFAULTS.items():
        sub = out.get(section)
        if isinstance(sub, dict) and key not in sub:
            sub[key] = former
    return out


def config_to_dict(cfg: Config) -> dict:
    """Nested plain-dict form of a Config (for YAML and checkpoints)."""
    return dataclasses.asdict(cfg)


def dump_yaml(cfg: Config) -> str:
    """The config as YAML text, sections in declaration order."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def apply_overrides(cfg: Config, overrides: list[str] | None) -> Config:
    """Apply `section.key=value` strings (values parsed as YAML scalars) and validate."""
    sections = _field_types(Config)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        path, raw = item.split("=", 1)
        parts = path.strip().split(".")
        if len(parts) != 2:
            raise ConfigError(f"--set {item!r}: expected section.key=value (e.g. train.epochs=5)")
        name, key = parts
        if name not in sections:
            raise ConfigError(f"--set {item!r}: unknown section '{name}' (known: {', '.join(sections)})")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: cannot parse value: {exc}") from exc
        merge_section(getattr(cfg, name), {key: value}, f"--set {name}")
    _validate(cfg)
    return cfg


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Defaults, then the YAML file (if any), then `--set` overrides."""
    values: dict = {}
    where = "config"
    if path:
        path = Path(path)
        where = str(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config file: {exc.strerror}") from exc
        try:
            values = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: invalid YAML: {exc}") from exc
    cfg = config_from_dict(values, where)
    return apply_overrides(cfg, overrides)
