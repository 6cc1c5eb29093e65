"""serve's [map] projection fields: Lanelet2 .osm maps load with each projection; wrong fields are named."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import pytest

from edge_pred.data.lanelet2 import LocalProjection, MgrsProjection, UtmProjection
from edge_pred.errors import ConfigError
from edge_pred.runtime.config import DEFAULT_CONFIG, config_from_json, load_config
from edge_pred.runtime.mapfile import load_map

AUTOWARE = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "maps-autoware"
SIMPLE_CROSS = AUTOWARE / "simple_cross" / "lanelet2_map.osm"
KASHIWANOHA = AUTOWARE / "kashiwanoha" / "lanelet2_map.osm"


@pytest.fixture(scope="module")
def autoware() -> Path:
    if not SIMPLE_CROSS.is_file() or not KASHIWANOHA.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"CI must have the shared Autoware maps under {AUTOWARE}")
        pytest.skip(f"the shared Autoware maps are not under {AUTOWARE}")
    return AUTOWARE


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "serve.toml"
    path.write_text(text)
    return path


def test_the_shipped_config_keeps_the_demo_map_and_utm_about_0_0():
    config = load_config(DEFAULT_CONFIG)
    assert config.map.path.name == "demo_map.json"
    assert (config.map.projection, config.map.origin_lat, config.map.origin_lon, config.map.mgrs_grid) == ("utm", 0.0, 0.0, "")
    assert config.map.lanelet2_projection() == UtmProjection(0.0, 0.0)


@pytest.mark.parametrize(
    ("map_section", "projection", "lanes", "first_x"),
    [
        (f'path = "{KASHIWANOHA}"\nprojection = "mgrs"\n', MgrsProjection(None), 77, (3600.0, 3900.0)),
        (f'path = "{KASHIWANOHA}"\nprojection = "mgrs"\nmgrs_grid = "54SVE"\n', MgrsProjection("54SVE"), 77,
         (3600.0, 3900.0)),
        (f'path = "{SIMPLE_CROSS}"\nprojection = "local"\n', LocalProjection(), 8, (3600.0, 3900.0)),
        # UTM about a node of the map itself: metres within a few hundred of the origin
        (f'path = "{SIMPLE_CROSS}"\nprojection = "utm"\norigin_lat = 0.6656\norigin_lon = -0.5594\n',
         UtmProjection(0.6656, -0.5594), 8, (-300.0, 300.0)),
    ],
)
def test_a_config_naming_a_lanelet2_map_loads_it_with_its_projection(autoware, tmp_path, map_section, projection, lanes, first_x):
    config = load_config(write(tmp_path, "[map]\n" + map_section))
    assert config.map.lanelet2_projection() == projection
    lane_map = load_map(config.map.path, projection=config.map.lanelet2_projection())
    assert len(lane_map) == lanes and sum(bool(lane.successors) for lane in lane_map.lanes.values()) >= 4
    x = np.concatenate([lane.centerline[:, 0] for lane in lane_map.lanes.values()])
    assert first_x[0] < x.min() and x.max() < first_x[1]
    assert config_from_json(config.to_json()) == config  # the log's metadata keeps the projection


def test_serve_starts_on_an_autoware_map_given_by_map(autoware, tmp_path, cv_model):
    from edge_pred.runtime.node import load_runtime

    config_path = write(tmp_path, f'[map]\nprojection = "mgrs"\n[log]\ndir = "{tmp_path / "logs"}"\n')
    args = argparse.Namespace(config=config_path, model=cv_model, map=KASHIWANOHA, log_dir=None,
                              zenoh_config=DEFAULT_CONFIG.parent / "zenoh.json5", budget_ms=None, max_agents=None)
    config, lane_map, _, _ = load_runtime(args)
    assert (config.map.path.resolve(), lane_map.name, len(lane_map)) == (KASHIWANOHA.resolve(), "kashiwanoha", 77)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[map]\nprojection = "lambert"\n', "map.projection = 'lambert' is not one of utm, mgrs, local"),
        ('[map]\nprojection = ""\n', "map.projection must be a non-empty string"),
        ('[map]\nprojection = "mgrs"\nmgrs_grid = "54SIE"\n', "map.mgrs_grid: '54SIE' is not an MGRS 100 km square"),
        ('[map]\nprojection = "mgrs"\nmgrs_grid = 54\n', "map.mgrs_grid must be a string"),
        ('[map]\nmgrs_grid = "54SVE"\n', "map.mgrs_grid = '54SVE' is set but map.projection is 'utm', not 'mgrs'"),
        ('[map]\nprojection = "local"\norigin_lat = 35.9\n', "map.origin_lat/origin_lon are set but map.projection is 'local'"),
        ('[map]\norigin_lat = 85.0\n', "map.origin_lat = 85.0 is outside [-80.0, 84.0]"),
        ('[map]\norigin_lon = "east"\n', "map.origin_lon must be a number"),
        ('[map]\nprojections = "utm"\n', "[map] has unknown key(s) projections"),
    ],
)
def test_a_wrong_projection_field_is_a_config_error_naming_it(tmp_path, text, message):
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, text))
    assert message in str(info.value)


def test_an_osm_map_without_a_projection_uses_utm_about_0_0(autoware):
    by_default = load_map(SIMPLE_CROSS)
    by_name = load_map(SIMPLE_CROSS, projection=UtmProjection(0.0, 0.0))
    lane_id = next(iter(by_default.lanes))
    np.testing.assert_array_equal(by_default.lanes[lane_id].centerline, by_name.lanes[lane_id].centerline)
