"""Python config files: loading, typed overrides with suggestions, JSON round trip."""
from __future__ import annotations

import os

import pytest

from ddeval.config import ConfigError, apply_override, config_from_dict, config_to_dict, load_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", ["constant_velocity", "gt_oracle", "ego_mlp"])
def test_baseline_configs_load_and_round_trip(name):
    config = load_config(os.path.join(ROOT, "configs", "baselines", f"{name}.py"))
    assert config.name == name
    assert config_from_dict(config_to_dict(config)) == config
    assert config.model.build() is not None


def test_overrides_are_typed_and_suggest_names():
    config = load_config(os.path.join(ROOT, "configs", "baselines", "ego_mlp.py"), ["train.lr=3e-4", "model.hidden=64"])
    assert config.train.lr == 3e-4 and config.model.hidden == 64
    assert apply_override(config, "train.iterations=10").train.iterations == 10
    assert apply_override(config, "data.input_size=[352, 128]").data.input_size == (352, 128)
    with pytest.raises(ConfigError, match="did you mean 'lr'"):
        apply_override(config, "train.lrr=1")
    with pytest.raises(ConfigError, match="expected float, found 'fast'"):
        apply_override(config, "train.lr=fast")
    with pytest.raises(ConfigError, match="expected int"):
        apply_override(config, "train.iterations=1.5")
    with pytest.raises(ConfigError, match="expected key=value"):
        apply_override(config, "train.lr")
    with pytest.raises(ConfigError, match="expected one of|expected typing.Literal|expected Literal"):
        apply_override(config, "data.loader='video'")


def test_bool_overrides_take_json_spellings_but_strings_stay_strings():
    stage2 = load_config(os.path.join(ROOT, "configs", "tiny_stage2.py"))
    for text, want in (("False", False), ("false", False), ("FALSE", False), ("true", True), ("True", True)):
        assert apply_override(stage2, f"model.use_rescore={text}").model.use_rescore is want
    with pytest.raises(ConfigError, match="expected bool, found 'no'"):
        apply_override(stage2, "model.use_rescore=no")
    assert apply_override(stage2, "model.init_from=none").model.init_from == "none"  # the documented opt-out
    assert apply_override(stage2, "model.init_from=true").model.init_from == "true"  # a str field keeps the word


def test_bad_config_files(tmp_path):
    (tmp_path / "none.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match="module-level `config"):
        load_config(str(tmp_path / "none.py"))
    (tmp_path / "typo.py").write_text("from ddeval.experiment import TrainConfig\nconfig = TrainConfig(lrr=1)\n")
    with pytest.raises(ConfigError, match="lrr"):
        load_config(str(tmp_path / "typo.py"))
    with pytest.raises(ConfigError, match="not found"):
        load_config(str(tmp_path / "missing.py"))
