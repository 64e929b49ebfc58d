"""Training configurations: presets, TOML files, validation."""

import dataclasses
from pathlib import Path

import pytest

from s3d_model.config import (PRESETS, ConfigError, DataConfig, ModelConfig, TrainConfig,
                              config_from_dict, load_config, preset)

CONFIG_DIR = Path(__file__).resolve().parents[2] / "s3d_model" / "configs"


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_load_and_match_their_toml_files(name):
    cfg = preset(name)
    assert cfg.name == name
    assert load_config(name) == cfg
    assert load_config(CONFIG_DIR / f"{name}.toml") == cfg


def test_paper_preset_keeps_the_authors_network():
    # As mees/self-supervised-3D's ss3d/imageTo3D.py builds it.
    cfg = preset("paper")
    m = cfg.model
    assert m.width == 1.0
    assert m.encoder_channels == (64, 128, 256)
    assert m.bottleneck == (1024, 1024, 512)
    assert m.decoder_fc == 4 * 4 * 4 * 512 and m.decoder_channels == (256, 128)
    assert m.pose_hypotheses == 1 and m.residual == "add" and m.basis_size == 0
    assert cfg.residual_l2 == 0.0 and cfg.pose_steps == 300_000
    assert cfg.data.silhouette_size == 64


def test_every_field_has_a_docstring():
    import inspect
    import s3d_model.config as mod
    src = inspect.getsource(mod)
    for cls in (TrainConfig, ModelConfig, DataConfig):
        for f in dataclasses.fields(cls):
            if f.name in ("model", "data"):
                continue
            after = src.split(f"    {f.name}: ", 1)[1].split("\n", 2)[1]
            assert after.strip().startswith('"""'), f"{cls.__name__}.{f.name} has no docstring"


def test_toml_round_trip_ignores_the_run_table(tmp_path):
    cfg = preset("cpu").replace(seed=7)
    path = tmp_path / "run.toml"
    path.write_text(cfg.to_toml({"manifest_sha256": "ab" * 32, "versions": {"torch": "2"}}))
    assert load_config(path) == cfg


def test_base_and_overrides(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('base = "cpu"\nsteps = 77\npose_steps = 7\n[model]\nwidth = 0.5\n')
    cfg = load_config(path)
    assert cfg.name == "mine" and cfg.steps == 77 and cfg.model.width == 0.5
    assert cfg.model.pose_hypotheses == preset("cpu").model.pose_hypotheses
    assert cfg.data == preset("cpu").data


@pytest.mark.parametrize("text,key", [
    ("stepz = 3\n", "stepz"),
    ("[model]\nwidht = 1.0\n", "[model] widht"),
    ("[data]\nbatch_size = 0\n", "[data] batch_size"),
    ("[model]\nwidth = \"wide\"\n", "[model] width"),
    ("supervision = \"depth\"\n", "supervision"),
    ("[model]\nencoder_channels = [64]\nbottleneck = [1, 2, 3, 4, 5, 6, 7]\n", "[model] bottleneck"),
    ("steps = 10\npose_steps = 20\n", "pose_steps"),
    ("base = \"gpu\"\n", "base"),
    ("[data]\nsilhouette_size = 32\nhypothesis_size = 12\n", "hypothesis_size"),
    ("[model]\nresidual = \"sum\"\n", "[model] residual"),
    ("amp = 1\n", "amp"),
    ("model = 3\n", "[model]"),
])
def test_bad_values_name_the_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert str(path) in str(e.value) and key.split()[-1] in str(e.value)


def test_missing_file_bad_toml_and_unknown_preset(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")
    (tmp_path / "broken.toml").write_text("steps = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(tmp_path / "broken.toml")
    with pytest.raises(ConfigError, match="unknown config 'fast'"):
        load_config("fast")


def test_configs_are_frozen():
    cfg = preset("smoke")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.steps = 3
    assert config_from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_example_configs_ship_with_the_package(name):
    """The TOML files are package data (importlib.resources finds them) and
    config_path names them."""
    from importlib import resources

    from s3d_model.config import config_path

    res = resources.files("s3d_model").joinpath("configs", f"{name}.toml")
    assert res.is_file()
    assert load_config(config_path(name)) == preset(name)
    with pytest.raises(ConfigError, match="no example config"):
        config_path("gpu")
    # and they name every key, so a user who copies one sees them all
    import tomllib
    with open(config_path(name), "rb") as f:
        written = tomllib.load(f)
    assert written == tomllib.loads(preset(name).to_toml(None))


@pytest.mark.parametrize("key", ["model.pose_select_shape", "data.hypothesis_shape"])
def test_no_mean_shape_refuses_what_would_project_it(key):
    section, name = key.split(".")
    # Without the mean shape there is no basis about it: a free residual.
    # (The cpu preset judges its hypotheses by the mean shape and fits the
    # basis at test time: both set back here.)
    free = {"shape_prior": "none", "basis_size": 0, "free_residual": True, "fit_steps": 0}
    cfg = {"base": "cpu", "basis_prior": 0.0, "model": dict(free),
           "data": {"hypothesis_shape": "predicted"}}
    cfg[section][name] = "meanshape"
    with pytest.raises(ConfigError, match=rf'\[{section}\] {name} = "meanshape" needs'):
        config_from_dict(cfg)
    assert config_from_dict({"base": "cpu", "basis_prior": 0.0, "model": free,
                             "data": {"hypothesis_shape": "predicted"}}).model.shape_prior == "none"


def test_crop_fill_is_off_or_a_fill(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('base = "smoke"\n[data]\ncrop_fill = 0.01\n')
    with pytest.raises(ConfigError, match="crop_fill"):
        load_config(path)
    path.write_text('base = "smoke"\n[data]\ncrop_fill = 0.75\n')
    assert load_config(path).data.crop_fill == 0.75


def test_the_fit_needs_a_basis():
    with pytest.raises(ConfigError, match="fit_steps = 100 needs basis_size > 0.*fit_steps = 0"):
        config_from_dict({"base": "cpu", "basis_prior": 0.0,
                          "model": {"basis_size": 0, "free_residual": True}})
