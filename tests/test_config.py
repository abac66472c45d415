"""Config: paper defaults, YAML round trip, overrides and their validation."""

import pytest
import yaml

from gsat.config import Config, ConfigError, apply_overrides, config_from_dict, dump_yaml, load_config


def test_defaults_follow_the_paper():
    cfg = Config()
    assert (cfg.train.lr, cfg.train.batch_size, cfg.train.epochs) == (5e-4, 12, 100)
    assert (cfg.loss.lambda_anom, cfg.loss.lambda_recon, cfg.loss.lambda_reg) == (1.0, 1.0, 20.0)
    assert cfg.loss.zeta == 1e-6 and cfg.loss.mode == "normal_anomalous"
    assert (cfg.hypersphere.center_every, cfg.hypersphere.radius_momentum) == (5, 0.5)
    assert (cfg.grid.length_x, cfg.grid.resolution) == (12.0, 0.15)
    assert cfg.pillars.max_points == 32 and cfg.supervision.window == 50
    assert cfg.augment.yaw_max_deg == 90.0 and cfg.augment.flip_prob == 0.5


def test_yaml_round_trip(tmp_path):
    cfg = apply_overrides(Config(), ["train.epochs=7", "loss.mode=none", "grid.length_x=24"])
    path = tmp_path / "c.yaml"
    path.write_text(dump_yaml(cfg))
    again = load_config(path)
    assert again == cfg
    assert yaml.safe_load(dump_yaml(cfg))["train"]["epochs"] == 7


def test_int_accepted_for_float_but_not_reverse():
    cfg = apply_overrides(Config(), ["train.lr=1"])
    assert cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float)
    with pytest.raises(ConfigError, match="train.epochs.*integer"):
        apply_overrides(Config(), ["train.epochs=1.5"])


def test_exponents_without_a_dot_are_numbers_in_float_fields(tmp_path):
    # PyYAML (YAML 1.1) reads 1e-5 as the string '1e-5'; a float field takes it as the number it means
    cfg = apply_overrides(Config(), ["train.weight_decay=1e-5", "loss.zeta=2E-7", "train.lr=+5e-4"])
    assert (cfg.train.weight_decay, cfg.loss.zeta, cfg.train.lr) == (1e-5, 2e-7, 5e-4)
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  weight_decay: 1e-5\n")
    assert load_config(path).train.weight_decay == 1e-5
    with pytest.raises(ConfigError, match="expected a number"):
        apply_overrides(Config(), ["train.lr=1e"])
    with pytest.raises(ConfigError, match="expected an integer"):  # integer fields stay integers
        apply_overrides(Config(), ["train.epochs=1e2"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.nope=1", "unknown key 'nope'"),
        ("nosection.x=1", "unknown section 'nosection'"),
        ("train.epochs=abc", "expected an integer"),
        ("augment.flip=maybe", "expected true/false"),
        ("loss.mode=bogus", "is not one of"),
        ("loss.unlabeled_mean=bogus", "loss.unlabeled_mean.*is not one of"),
        ("trainepochs", "section.key=value"),
    ],
)
def test_bad_overrides_are_named(override, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(Config(), [override])


def test_bad_file_names_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("train:\n  epoch: 3\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.*unknown key 'epoch'"):
        load_config(path)
    with pytest.raises(ConfigError, match="missing.yaml"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="mapping"):
        config_from_dict({"train": 3})


def test_shipped_husky_nav_config_changes_only_its_four_settings():
    from pathlib import Path

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "husky-nav.yaml")
    assert (cfg.loss.split_scale, cfg.loss.synthetic_weight, cfg.model.permeability, cfg.augment.obstacles) == (
        1.45, 0.3, True, 4)
    reset = apply_overrides(cfg, ["loss.split_scale=1", "loss.synthetic_weight=1", "model.permeability=false",
                                  "augment.obstacles=0"])
    assert reset == Config()


def test_shipped_legged_config_changes_only_its_four_settings():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "configs" / "legged.yaml"
    cfg = load_config(path)
    assert cfg.supervision.past_window == 50 and cfg.model.dropout == 0.3 and cfg.model.cell_skip == "none"
    assert (cfg.grid.length_x, cfg.grid.length_y) == (18.0, 18.0) and cfg.evaluation.length_x == 12.0
    assert Config().supervision.past_window == 0  # the paper's future-only window stays the default
    reset = apply_overrides(cfg, ["supervision.past_window=0", "model.dropout=0.2", "model.cell_skip=pillar",
                                  "grid.length_x=12", "grid.length_y=12"])
    from gsat.config import platform_config

    assert platform_config("legged") == load_config(path)  # the demo's and bench_quality's legged settings
    assert platform_config("wheeled") == Config()
    assert reset == Config()
    with pytest.raises(ConfigError, match="past_window"):
        apply_overrides(Config(), ["supervision.past_window=-1"])
    assert Config().model.ground_radius == 0.0  # the paper's 7 point features
    assert Config().model.permeability is False
    with pytest.raises(ConfigError, match="model.ground_radius"):
        apply_overrides(Config(), ["model.ground_radius=-0.5"])
    assert Config().model.slope_radius == 0.0  # no slope feature, as the paper
    assert Config().pillars.overhang_height == 0.0  # every height kept, as the paper
    assert apply_overrides(Config(), ["pillars.overhang_height=1.2"]).pillars.overhang_height == 1.2
    for bad in ("pillars.overhang_height=-0.1", "pillars.overhang_radius=0"):
        with pytest.raises(ConfigError, match="pillars.overhang"):
            apply_overrides(Config(), [bad])
    assert apply_overrides(Config(), ["model.slope_radius=0.45"]).model.slope_radius == 0.45
    with pytest.raises(ConfigError, match="model.slope_radius"):
        apply_overrides(Config(), ["model.slope_radius=-1"])
    with pytest.raises(ConfigError, match="augment.obstacle_height_min"):
        apply_overrides(Config(), ["augment.obstacles=4", "augment.obstacle_height_min=0.6"])  # above the max
    with pytest.raises(ConfigError, match="augment.obstacle_bush"):
        apply_overrides(Config(), ["augment.obstacle_bushes=2", "augment.obstacle_bush_density=0"])
    assert Config().augment.obstacle_bushes == 0  # off: the paper
    assert Config().loss.split_scale == 1.0  # eq. 9 splits at the radius
    with pytest.raises(ConfigError, match="loss.split_scale"):
        apply_overrides(Config(), ["loss.split_scale=0"])
    assert (Config().model.backbone_convs, Config().model.backbone_dilation) == (3, 1)  # the authors' backbone
    with pytest.raises(ConfigError, match="model.backbone_dilation"):
        apply_overrides(Config(), ["model.backbone_dilation=0"])


def test_a_stored_config_without_a_key_whose_default_changed_gets_the_former_default():
    from gsat.config import FORMER_DEFAULTS, config_to_dict, with_former_defaults

    assert Config().model.cell_skip == "pillar" and FORMER_DEFAULTS[("model", "cell_skip")] == "none"
    stored = config_to_dict(Config())
    del stored["model"]["cell_skip"]
    upgraded = with_former_defaults(stored)
    assert upgraded["model"]["cell_skip"] == "none" and "cell_skip" not in stored["model"]  # a copy
    assert config_from_dict(upgraded).model.cell_skip == "none"
    kept = with_former_defaults(config_to_dict(Config()))  # a key that is there is kept
    assert kept["model"]["cell_skip"] == "pillar"
    assert with_former_defaults({"grid": {"z_min": -3}}) == {"grid": {"z_min": -3}}  # no such sections: none added
    # best.pt of a run written before `train.select` existed was picked by the split's F1
    assert with_former_defaults({"train": {"epochs": 3}}) == {"train": {"epochs": 3, "select": "f1"}}
    assert Config().train.select == "min_f1"
    with pytest.raises(ConfigError, match="train.select"):
        apply_overrides(Config(), ["train.select=auroc"])
