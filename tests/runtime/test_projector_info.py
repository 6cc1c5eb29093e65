"""Autoware's map_projector_info.yaml: each projector type loads the shared Autoware maps as its projection."""

from __future__ import annotations

import numpy as np
import pytest

from edge_pred.data.lanelet2 import LocalProjection, MgrsProjection, UtmProjection
from edge_pred.errors import ConfigError
from edge_pred.runtime.config import load_config
from edge_pred.runtime.mapfile import load_map
from edge_pred.runtime.projector_info import TransverseMercatorProjection, read_projector_info
from tests.runtime.test_map_projection import KASHIWANOHA, SIMPLE_CROSS, autoware  # noqa: F401


def map_folder(tmp_path, osm, info: str):
    folder = tmp_path / osm.parent.name
    folder.mkdir()
    (folder / "lanelet2_map.osm").symlink_to(osm)
    (folder / "map_projector_info.yaml").write_text(info)
    return folder / "lanelet2_map.osm"


@pytest.mark.parametrize(("info", "projection"), [
    ("projector_type: MGRS\nvertical_datum: WGS84\nmgrs_grid: 54SVE\n", MgrsProjection("54SVE")),
    ("projector_type: MGRS\nvertical_datum: WGS84\n", MgrsProjection(None)),
    ("projector_type: LocalCartesianUTM\nvertical_datum: WGS84\nmap_origin:\n  latitude: 35.9\n  longitude: 139.93\n  altitude: 0.0\n",
     UtmProjection(35.9, 139.93)),
    ("projector_type: TransverseMercator\nvertical_datum: WGS84\nmap_origin:\n  latitude: 35.9\n  longitude: 139.93\n",
     TransverseMercatorProjection(35.9, 139.93)),
    ("projector_type: Local\n", LocalProjection()),
])
def test_each_projector_type_names_its_projection(tmp_path, info, projection):
    path = tmp_path / "map_projector_info.yaml"
    path.write_text(info)
    assert read_projector_info(path) == projection


def test_serve_reads_the_projection_from_the_yaml_beside_the_map_and_the_centerlines_agree_with_the_tags(autoware, tmp_path):  # noqa: F811
    osm = map_folder(tmp_path, SIMPLE_CROSS, "projector_type: MGRS\nvertical_datum: WGS84\n")
    config = tmp_path / "serve.toml"
    config.write_text(f'[map]\npath = "{osm}"\nprojection = "autoware"\n')
    by_yaml = load_map(osm, projection=load_config(config).map.lanelet2_projection())
    by_tags = load_map(SIMPLE_CROSS, projection=LocalProjection())
    assert set(by_yaml.lanes) == set(by_tags.lanes) and len(by_yaml) == 8
    for lane_id in list(by_tags.lanes)[:4]:  # MGRS of lat/lon against Autoware's own local_x/local_y tags
        np.testing.assert_allclose(by_yaml.lanes[lane_id].centerline, by_tags.lanes[lane_id].centerline, atol=0.05)


def test_a_transverse_mercator_about_a_node_keeps_the_tags_distances(autoware, tmp_path):  # noqa: F811
    tags = load_map(SIMPLE_CROSS, projection=LocalProjection())
    lane = next(iter(tags.lanes.values()))
    lat0, lon0 = 0.6656, -0.5594  # near the map (as test_map_projection's UTM case)
    tm = load_map(SIMPLE_CROSS, projection=TransverseMercatorProjection(lat0, lon0))
    utm = load_map(SIMPLE_CROSS, projection=UtmProjection(lat0, lon0))
    a, b = tm.lanes[lane.lane_id].centerline, utm.lanes[lane.lane_id].centerline
    assert np.abs(a).max() < 1000.0
    # the same shape as the tags' (distances between its points) but for the scales (0.9996 on the origin's
    # meridian, the UTM zone's scale 2.4 degrees off its own meridian for the tags): within 0.3 %
    np.testing.assert_allclose(np.linalg.norm(np.diff(a, axis=0), axis=1), np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1), rtol=3e-3)
    np.testing.assert_allclose(a, b, atol=0.003 * np.abs(b).max() + 0.01)


def test_an_unusable_projector_info_is_a_config_error(tmp_path):
    osm = tmp_path / "lanelet2_map.osm"
    osm.write_text("<osm/>")
    config = tmp_path / "serve.toml"
    config.write_text(f'[map]\npath = "{osm}"\nprojection = "autoware"\n')
    with pytest.raises(ConfigError, match="no map_projector_info.yaml"):
        load_config(config)
    (tmp_path / "map_projector_info.yaml").write_text("projector_type: LocalCartesian\n")
    with pytest.raises(ConfigError, match="LocalCartesian is not supported"):
        load_config(config)
    (tmp_path / "map_projector_info.yaml").write_text("projector_type: TransverseMercator\n")
    with pytest.raises(ConfigError, match="needs map_origin"):
        load_config(config)
