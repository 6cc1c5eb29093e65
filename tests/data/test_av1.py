import re

import numpy as np
import pytest

from edge_pred.data import LoadReport, load_scenes, scene_sources
from edge_pred.data.av1 import load_av1, load_av1_maps, parse_av1_map
from edge_pred.data.windows import extract_frames
from edge_pred.scene import SceneError
from tests.data.conftest import AV1_T0, av1_csv_rows, av1_map_xml, write_av1_csv

AGENT = "00000000-0000-0000-0000-00000000a9e1"
PARKED = "00000000-0000-0000-0000-0000000000aa"
SHORT = "00000000-0000-0000-0000-0000000000bb"


@pytest.fixture
def scene(av1_dirs):
    csv_dir, map_dir = av1_dirs
    return load_av1(next(csv_dir.rglob("*.csv")), load_av1_maps(map_dir))


def test_jittered_timestamps_snap_to_the_10hz_grid(scene):
    assert scene.scene_id == "2645"
    assert scene.num_steps == 50
    assert scene.agent_ids[scene.focal[0]] == AGENT
    agent = scene.agent_ids.index(AGENT)
    assert scene.valid[agent].all()
    np.testing.assert_allclose(scene.positions[agent, 20], [25.0, 0.0])
    assert scene.timestamps_ns[0] == round(AV1_T0 * 1e9)
    assert scene.timestamps_ns[10] - scene.timestamps_ns[0] == 1_000_000_000


def test_velocities_are_finite_differences_and_heading_follows_them(scene):
    agent = scene.agent_ids.index(AGENT)
    np.testing.assert_allclose(scene.velocities[agent], np.tile([10.0, 0.0], (50, 1)), atol=1e-9)
    np.testing.assert_allclose(scene.headings[agent], 0.0, atol=1e-9)
    parked = scene.agent_ids.index(PARKED)
    np.testing.assert_allclose(scene.velocities[parked], 0.0)
    assert (scene.headings[parked] == 0.0).all()  # never moves: heading unknown, 0 by the documented rule


def test_an_empty_coordinate_marks_only_that_step_invalid(scene):
    short = scene.agent_ids.index(SHORT)
    assert scene.valid[short].tolist() == [True, True, False] + [True] * 7 + [False] * 40
    assert np.isnan(scene.positions[short, 2]).all()
    # steps next to the gap use one-sided differences; an isolated step would get zero
    np.testing.assert_allclose(scene.velocities[short, [0, 1, 3, 5]], [[10.0, 0.0]] * 4, atol=1e-9)


def test_vector_map_lanes_topology_and_buffered_drivable_area(av1_dirs):
    _, map_dir = av1_dirs
    maps = load_av1_maps(map_dir)
    assert list(maps) == ["PIT"]
    lanes = maps["PIT"].lanes
    assert sorted(lanes) == ["100", "101", "102", "103"]
    np.testing.assert_allclose(lanes["100"].centerline, [[0, 0], [25, 0], [50, 0]])
    assert lanes["100"].successors == ["101"]  # 555 was pruned from the map
    assert lanes["101"].predecessors == ["100"]
    assert lanes["100"].left_neighbour == "102" and lanes["102"].right_neighbour == "100"
    assert lanes["102"].left_neighbour is None  # 103 drives the other way
    inside = maps["PIT"].inside_drivable_area(np.array([[30.0, 1.5], [30.0, -2.5]]))
    assert inside.tolist() == [True, False]


def test_av1_spec_gives_a_frame_with_candidate_lanes_for_the_agent(av1_dirs):
    csv_dir, map_dir = av1_dirs
    sources = scene_sources(f"av1:{csv_dir}", map_dir=str(map_dir))
    scene = next(load_scenes(sources, LoadReport()))
    frames = list(extract_frames(scene, stride=5, agents="focal"))
    assert [f.t0 for f in frames] == [19]
    row = np.flatnonzero(scene.valid[:, 19]).tolist().index(scene.focal[0])
    assert frames[0].is_target[row]
    assert frames[0].candidates[row][0].lane_ids[:2] == ("100", "101")
    assert frames[0].target_lane[row] == 0


def test_a_missing_column_is_named(tmp_path, av1_dirs):
    _, map_dir = av1_dirs
    rows = [row[:4] + row[5:] for row in av1_csv_rows()]
    path = write_av1_csv(tmp_path / "bad.csv", rows, header="TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,CITY_NAME")
    with pytest.raises(SceneError, match=f"{re.escape(str(path))}: missing column.*Y"):
        load_av1(path, load_av1_maps(map_dir))


def test_a_truncated_csv_and_an_unknown_city_are_scene_errors(tmp_path, av1_dirs):
    _, map_dir = av1_dirs
    maps = load_av1_maps(map_dir)
    good = write_av1_csv(tmp_path / "good.csv")
    truncated = tmp_path / "truncated.csv"
    truncated.write_text(good.read_text()[:500].rsplit(",", 2)[0])
    with pytest.raises(SceneError, match=re.escape(str(truncated))):
        load_av1(truncated, maps)
    miami = write_av1_csv(tmp_path / "mia.csv", [r[:5] + ("MIA",) for r in av1_csv_rows()])
    with pytest.raises(SceneError, match="no vector map for city MIA"):
        load_av1(miami, maps)
    no_agent = write_av1_csv(tmp_path / "no_agent.csv", [r for r in av1_csv_rows() if r[2] != "AGENT"])
    with pytest.raises(SceneError, match="expected one AGENT track, found 0"):
        load_av1(no_agent, maps)


def test_broken_vector_maps_are_scene_errors_naming_file_and_element(tmp_path):
    folder = tmp_path / "maps"
    folder.mkdir()
    path = folder / "pruned_argoverse_MIA_10316_vector_map.xml"
    path.write_text(av1_map_xml()[:700])
    with pytest.raises(SceneError, match=f"{re.escape(str(path))}: not a readable XML"):
        load_av1_maps(folder)
    path.write_text(av1_map_xml('<way lane_id="7"><nd ref="0" /><nd ref="42" /></way>'))
    with pytest.raises(SceneError, match="way 7: refers to missing node.*42"):
        parse_av1_map(path)
    path.write_text(av1_map_xml(""))
    with pytest.raises(SceneError, match="the map has no lanes"):
        parse_av1_map(path)
    path.write_text(av1_map_xml().replace('<node id="3" x="75"', '<node id="3" x="nan"'))
    with pytest.raises(SceneError, match="node 3 has non-finite coordinates"):
        parse_av1_map(path)
    with pytest.raises(SceneError, match="no pruned_argoverse_.*vector_map.xml"):
        load_av1_maps(tmp_path / "nothing-here")


def test_of_two_rows_on_one_step_the_later_wins(tmp_path, av1_dirs):
    _, map_dir = av1_dirs
    rows = av1_csv_rows()
    rows.append((AV1_T0 + 2.01, AGENT, "AGENT", 99.0, 1.0, "PIT"))  # lands on step 20 again
    scene = load_av1(write_av1_csv(tmp_path / "dup.csv", rows), load_av1_maps(map_dir))
    agent = scene.agent_ids.index(AGENT)
    np.testing.assert_allclose(scene.positions[agent, 20], [99.0, 1.0])
    np.testing.assert_allclose(scene.positions[agent, 19], [24.0, 0.0])
