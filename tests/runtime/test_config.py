"""serve.toml: the shipped file is valid, every wrong field is named, overrides apply."""

from __future__ import annotations

from pathlib import Path

import pytest

from edge_pred.defaults import REPO_ROOT
from edge_pred.errors import ConfigError
from edge_pred.runtime.config import DEFAULT_CONFIG, config_from_json, load_config, with_overrides


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "serve.toml"
    path.write_text(text)
    return path


def test_the_shipped_config_points_at_the_embedded_model_demo_map_and_loopback_zenoh(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the log folder is relative to where serve starts, the rest to the config file
    config = load_config(DEFAULT_CONFIG)
    assert config.model.path == REPO_ROOT / "export" / "lane_attention.onnx"
    assert config.map.path == REPO_ROOT / "runtime" / "demo_map.json" and config.map.path.is_file()
    assert config.zenoh.config.is_file() and "tcp/127.0.0.1:" in config.zenoh.config.read_text()
    assert config.log.dir == tmp_path / "logs"
    assert (config.budget.budget_ms, config.budget.max_agents, config.model.threads) == (50.0, 64, 1)


def test_relative_paths_are_relative_to_the_config_file(tmp_path):
    config = load_config(write(tmp_path, '[map]\npath = "maps/a.json"\n'))
    assert config.map.path == tmp_path / "maps" / "a.json"
    assert config.zenoh.config == tmp_path / "zenoh.json5"  # defaults resolve there too


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[budget]\nbudget_ms = 'fast'\n", "budget.budget_ms must be a number"),
        ("[budget]\nmax_agents = 2.5\n", "budget.max_agents must be an integer"),
        ("[budget]\nmax_agents = 0\n", "budget.max_agents = 0 is outside [1, 4096]"),
        ("[model]\nthreads = true\n", "model.threads must be an integer"),
        ("[log]\nenabled = 1\n", "log.enabled must be true or false"),
        ("[log]\ndirectory = 'x'\n", "[log] has unknown key(s) directory"),
        ("[serve]\nport = 1\n", "unknown section(s) serve"),
        ("[topics]\nperception = ''\n", "topics.perception must be a non-empty string"),
        ("[tracks]\ndrop_after_s = 0.0\n", "tracks.drop_after_s = 0.0 is outside"),
        ("[budget\n", "is not valid TOML"),
    ],
)
def test_a_wrong_field_is_named_in_the_error(tmp_path, text, message):
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, text))
    assert message in str(info.value)


def test_command_line_overrides_replace_fields_and_are_validated(tmp_path):
    config = with_overrides(load_config(DEFAULT_CONFIG), budget_ms=20.0, max_agents=8, log_dir=tmp_path, model=None)
    assert (config.budget.budget_ms, config.budget.max_agents, config.log.dir) == (20.0, 8, tmp_path)
    assert config.model.path == REPO_ROOT / "export" / "lane_attention.onnx"
    with pytest.raises(ConfigError, match="budget.budget_ms"):
        with_overrides(config, budget_ms=0.0)


def test_the_config_survives_the_log_metadata_round_trip():
    config = load_config(DEFAULT_CONFIG)
    assert config_from_json(config.to_json()) == config
