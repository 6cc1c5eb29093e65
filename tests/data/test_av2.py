import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely

from edge_pred.data import LoadReport, load_scenes, scene_sources
from edge_pred.data.av2 import find_av2_scenarios, load_av2, parse_av2_map
from edge_pred.data.synthetic import generate_scene
from edge_pred.data.windows import extract_frames
from edge_pred.errors import SceneError
from tests.data.conftest import AV2_ID, AV2_START_NS, av2_map, av2_tracks, scene_to_av2, write_av2_scenario


def _map_file(tmp_path, the_map) -> object:
    path = tmp_path / "log_map_archive_x.json"
    path.write_text(json.dumps(the_map))
    return path


def test_tracks_are_read_onto_the_scenario_grid(av2_root):
    scene = load_av2(av2_root / "val" / AV2_ID)
    assert scene.scene_id == AV2_ID
    assert scene.agent_ids == ["F", "B", "P"]
    assert scene.classes == ["vehicle", "vehicle", "pedestrian"]
    assert scene.focal == [0]
    assert scene.positions.shape == (3, 110, 2)
    np.testing.assert_allclose(scene.positions[0, 37], [42.0, 0.1])
    np.testing.assert_allclose(scene.velocities[0, 37], [10.0, 0.0])
    assert scene.headings[0, 37] == 0.0
    assert scene.sizes[1].tolist() == [12.0, 2.5]  # a bus
    assert scene.timestamps_ns[0] == AV2_START_NS
    assert scene.timestamps_ns[-1] - scene.timestamps_ns[0] == 109 * 100_000_000


def test_steps_without_a_row_or_with_nan_coordinates_are_invalid(av2_root):
    scene = load_av2(av2_root / "val" / AV2_ID)
    assert scene.valid[0].all()
    assert not scene.valid[1, 50] and scene.valid[1, 49] and scene.valid[1, 51]
    assert np.isnan(scene.positions[1, 50]).all()
    pedestrian = np.flatnonzero(scene.valid[2])
    assert pedestrian[0] == 10 and pedestrian[-1] == 40 and len(pedestrian) == 31


def test_map_topology_keeps_same_direction_neighbours_and_drops_outside_references(tmp_path):
    lane_map = parse_av2_map(_map_file(tmp_path, av2_map()))
    assert sorted(lane_map.lanes) == ["1", "2", "3", "5"]  # the bike lane is not a vehicle goal
    one, three = lane_map.lanes["1"], lane_map.lanes["3"]
    assert one.successors == ["2"]  # 999 lies outside the local map
    assert one.left_neighbour == "3" and one.right_neighbour is None
    assert three.right_neighbour == "1" and three.left_neighbour is None  # lane 5 drives the other way
    assert lane_map.lanes["2"].predecessors == ["1"]


def test_centerline_is_the_mean_of_the_boundaries_unless_the_map_gives_one(tmp_path):
    lane_map = parse_av2_map(_map_file(tmp_path, av2_map()))
    centre = lane_map.lanes["1"].centerline  # boundaries of 4 and 7 points
    assert len(centre) == 7
    np.testing.assert_allclose(centre[:, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(centre[[0, -1], 0], [0.0, 60.0])
    np.testing.assert_allclose(lane_map.lanes["2"].centerline[:, 1], 0.2)


def test_drivable_area_comes_from_the_map_polygons(tmp_path):
    lane_map = parse_av2_map(_map_file(tmp_path, av2_map()))
    # (100, 8) is inside the drivable polygon but on no lane; (100, -5) is outside
    assert lane_map.inside_drivable_area(np.array([[100.0, 8.0], [100.0, -5.0], [10.0, 0.0]])).tolist() == [
        True, False, True]


def test_av2_spec_gives_frames_with_candidate_lanes(av2_root):
    sources = scene_sources(f"av2:{av2_root}", split="all")
    assert [s.name for s in sources] == [str(av2_root / "val" / AV2_ID)]
    scene = next(load_scenes(sources, LoadReport()))
    frames = list(extract_frames(scene, stride=10, agents="focal"))
    assert [f.t0 for f in frames] == [19, 29, 39, 49, 59, 69, 79]
    for frame in frames:
        focal = np.flatnonzero(scene.valid[:, frame.t0]).tolist().index(scene.focal[0])
        assert frame.is_target[focal]
        assert frame.candidates.of_agent(focal)[0].lane_ids[0] in ("1", "2")
        assert frame.target_lane[focal] >= 0


def test_find_scenarios_lists_folders_with_a_scenario_parquet(tmp_path):
    write_av2_scenario(tmp_path / "train", "b-2")
    write_av2_scenario(tmp_path / "train", "a-1")
    (tmp_path / "train" / "empty").mkdir()
    assert [p.name for p in find_av2_scenarios(tmp_path)] == ["a-1", "b-2"]
    with pytest.raises(FileNotFoundError):
        find_av2_scenarios(tmp_path / "nope")


def test_a_truncated_parquet_is_a_scene_error_naming_the_file(av2_root):
    parquet = next((av2_root / "val" / AV2_ID).glob("scenario_*.parquet"))
    parquet.write_bytes(parquet.read_bytes()[:300])
    with pytest.raises(SceneError, match=f"{re.escape(str(parquet))}: not a readable parquet"):
        load_av2(parquet.parent)


def test_a_missing_column_is_named(av2_root):
    parquet = next((av2_root / "val" / AV2_ID).glob("scenario_*.parquet"))
    table = pq.read_table(parquet)
    pq.write_table(table.drop_columns(["heading"]), parquet)
    with pytest.raises(SceneError, match="missing column.*heading"):
        load_av2(parquet.parent)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda rows: rows["timestep"].__setitem__(3, 110), "timestep outside 0..109"),
        (lambda rows: rows["timestep"].__setitem__(3, 2), "two rows for the same timestep"),
        (lambda rows: rows["timestep"].__setitem__(3, None), "timestep has empty or non-integer values"),
    ],
)
def test_timesteps_off_the_scenario_grid_are_refused(tmp_path, edit, message):
    rows = av2_tracks()
    edit(rows)
    with pytest.raises(SceneError, match=message):
        load_av2(write_av2_scenario(tmp_path, "bad-steps", rows=rows))


def test_a_focal_track_without_rows_is_refused(tmp_path):
    rows = av2_tracks()
    keep = [i for i, t in enumerate(rows["track_id"]) if t != "F"]
    rows = {k: [v[i] for i in keep] for k, v in rows.items()}
    folder = write_av2_scenario(tmp_path, "no-focal", rows=rows)
    with pytest.raises(SceneError, match="focal_track_id F has no track"):
        load_av2(folder)


@pytest.mark.parametrize(
    "broken, message",
    [
        (lambda m: m.update(lane_segments={}), "no lane segments"),
        (lambda m: m.pop("drivable_areas"), "missing drivable_areas"),
        (lambda m: m["lane_segments"]["3"].pop("successors"), "lane segment 3: missing field.*successors"),
        (lambda m: m["lane_segments"]["2"]["left_lane_boundary"][0].pop("x"), "lane segment 2 left_lane_boundary"),
        (lambda m: m["lane_segments"]["5"].update(right_lane_boundary=[{"x": 1, "y": 2, "z": 0}]),
         "lane segment 5 right_lane_boundary: needs at least 2 points"),
        (lambda m: m["drivable_areas"]["7"].update(area_boundary=[{"x": 0, "y": 0, "z": 0}] * 2),
         "drivable area 7: area_boundary needs at least 3 points"),
    ],
)
def test_broken_maps_are_scene_errors_naming_file_and_element(tmp_path, broken, message):
    the_map = av2_map()
    broken(the_map)
    path = _map_file(tmp_path, the_map)
    with pytest.raises(SceneError, match=f"{re.escape(str(path))}: .*{message}"):
        parse_av2_map(path)


def test_malformed_json_is_a_scene_error_and_loading_skips_it(tmp_path, av2_root):
    bad = write_av2_scenario(av2_root / "val", "bad-1")
    next(bad.glob("log_map_archive_*.json")).write_text('{"lane_segments": {"1": ')
    with pytest.raises(SceneError, match="bad-1.*not a readable JSON map"):
        load_av2(bad)
    report = LoadReport()
    scenes = list(load_scenes(scene_sources(f"av2:{av2_root}"), report))
    assert [s.scene_id for s in scenes] == [AV2_ID]
    assert report.loaded == 1 and len(report.skipped) == 1 and "bad-1" in report.skipped[0]


def test_a_synthetic_intersection_survives_the_av2_format(tmp_path):
    original = generate_scene(2, 4)
    scene = load_av2(scene_to_av2(original, tmp_path))
    order = [scene.agent_ids.index(a) for a in original.agent_ids]
    np.testing.assert_array_equal(scene.valid[order], original.valid)
    np.testing.assert_allclose(scene.positions[order][original.valid], original.positions[original.valid])
    assert scene.agent_ids[scene.focal[0]] == original.agent_ids[original.focal[0]]
    number = {lane_id: str(i + 1) for i, lane_id in enumerate(original.lane_map.lanes)}
    for lane_id, lane in original.lane_map.lanes.items():
        loaded = scene.lane_map.lanes[number[lane_id]]
        # computed from the two boundaries: on the true centerline (resampling moves points along it only)
        np.testing.assert_allclose(loaded.centerline[[0, -1]], lane.centerline[[0, -1]], atol=1e-9)
        off_line = shapely.distance(shapely.LineString(lane.centerline), shapely.points(loaded.centerline))
        assert off_line.max() < 0.1, lane_id
        assert loaded.successors == [number[s] for s in lane.successors]
        assert loaded.left_neighbour == (number[lane.left_neighbour] if lane.left_neighbour else None)
