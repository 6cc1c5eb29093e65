import re

import numpy as np
import pytest

from edge_pred.contract import MODEL_INPUTS
from edge_pred.data import LoadReport, load_scenes, scene_sources
from edge_pred.data.av1 import headings_from_velocities, load_av1, load_av1_maps, parse_av1_map
from edge_pred.data.windows import extract_frame, extract_frames
from edge_pred.errors import SceneError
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


def test_velocities_are_backward_differences_and_none_at_a_tracks_first_step(scene):
    agent = scene.agent_ids.index(AGENT)
    assert np.isnan(scene.velocities[agent, 0]).all()  # no earlier position: marked, never taken from step 1
    np.testing.assert_allclose(scene.velocities[agent, 1:], np.tile([10.0, 0.0], (49, 1)), atol=1e-9)
    np.testing.assert_allclose(scene.headings[agent], 0.0, atol=1e-9)
    parked = scene.agent_ids.index(PARKED)
    np.testing.assert_allclose(scene.velocities[parked, 1:], 0.0)
    assert (scene.headings[parked] == 0.0).all()  # never moves: heading unknown, 0 by the documented rule


def test_heading_is_the_last_moving_direction_so_far_and_zero_before_the_first():
    # still for 2 steps, north at 2 m/s for 2, still (0.1 m/s east: below the moving speed) for 2, then west
    vel = np.array([[[0.0, 0.0], [0.1, 0.0], [0.0, 2.0], [0.0, 2.0], [0.1, 0.0], [0.0, 0.0], [-3.0, 0.0]]])
    valid = np.ones(vel.shape[:2], dtype=bool)
    valid[0, 5] = False
    headings = headings_from_velocities(vel, valid)
    np.testing.assert_allclose(headings[0, [0, 1, 2, 3, 4, 6]], [0.0, 0.0, np.pi / 2, np.pi / 2, np.pi / 2, np.pi])
    assert np.isnan(headings[0, 5])


def test_an_empty_coordinate_marks_only_that_step_invalid(scene):
    short = scene.agent_ids.index(SHORT)
    assert scene.valid[short].tolist() == [True, True, False] + [True] * 7 + [False] * 40
    assert np.isnan(scene.positions[short, 2]).all()
    # the step after the gap differences back over it (step 1, 0.2 s earlier); the first step has no velocity
    np.testing.assert_allclose(scene.velocities[short, [1, 3, 4, 5]], [[10.0, 0.0]] * 4, atol=1e-9)
    assert np.isnan(scene.velocities[short, 0]).all()


def rows_moved_after(step: int, seed: int) -> list[tuple]:
    """The CSV rows, every position after `step` (on the 10 Hz grid) moved by up to 10 m at random."""
    rng = np.random.default_rng(seed)
    rows = []
    for stamp, track, kind, x, y, city in av1_csv_rows():
        if round((stamp - AV1_T0) / 0.1) > step and x != "":
            x, y = x + rng.uniform(-10, 10), y + rng.uniform(-10, 10)
        rows.append((stamp, track, kind, x, y, city))
    return rows


@pytest.mark.parametrize("step", [0, 1, 3, 19, 30])
def test_positions_after_a_step_never_change_anything_at_or_before_it(tmp_path, av1_dirs, step):
    _, map_dir = av1_dirs
    maps = load_av1_maps(map_dir)
    original = load_av1(write_av1_csv(tmp_path / "a" / "2645.csv"), maps)
    moved = load_av1(write_av1_csv(tmp_path / "b" / "2645.csv", rows_moved_after(step, seed=step)), maps)
    assert not np.allclose(original.positions[:, step + 1], moved.positions[:, step + 1], equal_nan=True)
    past = slice(0, step + 1)
    for name in ("positions", "velocities", "headings", "valid"):
        np.testing.assert_array_equal(getattr(moved, name)[:, past], getattr(original, name)[:, past], err_msg=name)
    if step >= 19:  # the frame at t0 = 19: the model inputs of every agent in it
        before, after = extract_frame(original, 19).features, extract_frame(moved, 19).features
        for name in MODEL_INPUTS:
            np.testing.assert_array_equal(getattr(after, name), getattr(before, name), err_msg=name)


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
    assert frames[0].candidates.of_agent(row)[0].lane_ids[:2] == ("100", "101")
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
