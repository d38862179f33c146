"""The model sources (facts.MODEL_SOURCES): one rule, asked by the config and by build_model.

Every source has a builder and a config key; two sources, another source's option or an
unknown key are one line naming them, from a config file (through the CLI) and from a plain dict.
"""

from __future__ import annotations

import pytest

from soc_cli import models
from soc_cli.config import ModelSection
from soc_cli.errors import ModelError
from soc_cli.facts import DEFAULT_MODEL, DEFAULT_MODEL_SOURCE, MODEL_KEYS, MODEL_SOURCES, model_source
from soc_cli.models import BUILTIN_MODELS, build_model
from tests.clirun import invoke, stderr_of, write_yaml
from tests.tiny import tiny_config


def test_every_source_has_a_config_key_and_a_builder():
    assert list(MODEL_SOURCES) == ["name", "factory", "command"]
    assert all(source.key == key for key, source in MODEL_SOURCES.items())
    assert set(ModelSection.model_fields) == set(MODEL_KEYS)
    assert set(models._BUILDERS) == set(MODEL_SOURCES)
    assert MODEL_SOURCES["command"].options == ("timeout_s",)
    assert DEFAULT_MODEL_SOURCE == "name" and DEFAULT_MODEL in BUILTIN_MODELS


@pytest.mark.parametrize("section, source", [
    ({}, "name"), ({"name": "heat2d"}, "name"), ({"factory": "m:f"}, "factory"),
    ({"command": ["./sim"], "timeout_s": 5.0}, "command"), ({"name": None, "factory": "m:f"}, "factory"),
])
def test_the_rule_names_the_source(section, source):
    assert model_source(section) == source


@pytest.mark.parametrize("section, message", [
    ({"name": "heat1d", "factory": "m:f"}, "give one of 'name', 'factory' or 'command', not name and factory"),
    ({"factory": "m:f", "command": ["./sim"]}, "give one of 'name', 'factory' or 'command', not factory and command"),
    ({"factory": "m:f", "timeout_s": 3.0}, "'timeout_s' applies to a simulator run by 'command' only"),
    ({"timeout_s": 3.0}, "'timeout_s' applies to a simulator run by 'command' only"),
])
def test_two_sources_or_a_foreign_option_is_one_line_everywhere(tmp_path, section, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        model_source(section)
    with pytest.raises(ModelError) as info:
        build_model(section)
    assert str(info.value) == f"model: {message}"
    cfg = write_yaml(tmp_path / "cfg.yaml", tiny_config(model=section) | {"model": section})
    result = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    err = stderr_of(result).strip()
    assert result.exit_code == 2 and len(err.splitlines()) == 1, err
    assert err.endswith(f"cfg.yaml: model: {message}"), err


def test_an_unknown_key_in_a_plain_dict_is_named():
    with pytest.raises(ModelError) as info:
        build_model({"url": "http://sim", "params": {}})
    assert str(info.value) == ("model: unknown key 'url'; expected some of: "
                               "name, factory, command, params, timeout_s")


def test_an_unknown_built_in_names_the_other_sources(tmp_path):
    with pytest.raises(ModelError) as info:
        build_model({"name": "heat9d"})
    assert str(info.value) == ("model.name: unknown model 'heat9d'; built-ins are controlgym, heat1d, heat2d, heat3d "
                               "(or use model.factory or model.command)")
    cfg = write_yaml(tmp_path / "cfg.yaml", tiny_config() | {"model": {"name": "heat9d"}})
    result = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    assert result.exit_code == 2 and "model.name: unknown model 'heat9d'" in stderr_of(result)


def test_no_source_is_the_default_built_in():
    model = build_model({"params": {"n": 10}})
    assert model.label == DEFAULT_MODEL and model.n_x == 10
    assert ModelSection().name == DEFAULT_MODEL
