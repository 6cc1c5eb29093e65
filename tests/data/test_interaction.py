"""The INTERACTION loader on the real recordings, its bad-input rules, the split and the held-out locations."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from edge_pred.data import LoadReport, load_scenes, scene_sources
from edge_pred.data.interaction import COLUMNS, OFFICIAL_VAL, load_interaction, location_map, map_path_of
from edge_pred.data.windows import extract_frames
from edge_pred.errors import SceneError

LOCATION = "DR_USA_Intersection_EP0"


@pytest.fixture(scope="module")
def recording(interaction_dir) -> Path:
    return interaction_dir / "tracks" / LOCATION / "vehicle_tracks_000.csv"


@pytest.fixture(scope="module")
def ep0_map(recording):
    return location_map(map_path_of(recording))


def _rows(path: Path, count: int) -> list[str]:
    return path.read_text().splitlines()[: count + 1]


def _write(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "tracks" / LOCATION / "vehicle_tracks_000.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_recording_keeps_the_given_values_on_the_frame_grid(recording, ep0_map):
    scene = load_interaction(recording, ep0_map)
    first = recording.read_text().splitlines()[1].split(",")
    track, frame = first[0], int(first[1])
    agent = scene.agent_ids.index(track)
    step = frame - 1  # the file's first frame_id is 1
    np.testing.assert_array_equal(scene.positions[agent, step], [float(first[4]), float(first[5])])
    np.testing.assert_array_equal(scene.velocities[agent, step], [float(first[6]), float(first[7])])
    assert scene.headings[agent, step] == float(first[8]) and scene.classes[agent] == "vehicle"
    assert scene.scene_id == f"{LOCATION}/vehicle_tracks_000" and scene.num_agents > 50
    assert 0.99 < scene.lane_map.inside_drivable_area(scene.positions[scene.valid]).mean()


def test_frames_of_a_recording_have_targets_with_candidate_lanes(recording, ep0_map):
    scene = load_interaction(recording, ep0_map)
    frames = list(extract_frames(scene, stride=50))
    targets = sum(int(f.is_target.sum()) for f in frames)
    with_lane = sum(int((f.is_target & f.features.lane_mask.any(1)).sum()) for f in frames)
    assert targets > 100 and with_lane / targets > 0.97


def test_a_column_this_format_does_not_know_is_an_error_naming_it(recording, tmp_path, ep0_map):
    lines = _rows(recording, 3)
    lines = [lines[0] + ",speed"] + [line + ",1.0" for line in lines[1:]]
    with pytest.raises(SceneError, match="unknown column.*speed"):
        load_interaction(_write(tmp_path, lines), ep0_map)


def test_a_missing_column_is_an_error_naming_it(recording, tmp_path, ep0_map):
    header = [c for c in COLUMNS if c != "psi_rad"]
    keep = [COLUMNS.index(c) for c in header]
    lines = [",".join(header)] + [",".join(line.split(",")[k] for k in keep) for line in _rows(recording, 3)[1:]]
    with pytest.raises(SceneError, match="missing column.*psi_rad"):
        load_interaction(_write(tmp_path, lines), ep0_map)


def test_a_malformed_value_is_an_error_naming_the_file(recording, tmp_path, ep0_map):
    lines = _rows(recording, 3)
    lines[2] = lines[2].replace(lines[2].split(",")[1], "two", 1)
    path = _write(tmp_path, lines)
    with pytest.raises(SceneError, match=str(path)):
        load_interaction(path, ep0_map)


def test_a_track_whose_frames_go_backwards_is_dropped_with_its_line(recording, tmp_path, ep0_map, caplog):
    lines = _rows(recording, 40)
    first_track = lines[1].split(",")[0]
    lines[5], lines[6] = lines[6], lines[5]  # two rows of the first track swapped
    with caplog.at_level(logging.WARNING):
        scene = load_interaction(_write(tmp_path, lines), ep0_map)
    assert first_track not in scene.agent_ids
    assert f"line 7: track {first_track}" in caplog.text  # file line 7 holds the earlier frame, now second


def test_a_non_finite_value_makes_its_step_invalid_and_keeps_the_track(recording, tmp_path, ep0_map, caplog):
    lines = _rows(recording, 20)
    cells = lines[4].split(",")
    cells[4] = "nan"
    lines[4] = ",".join(cells)
    with caplog.at_level(logging.WARNING):
        scene = load_interaction(_write(tmp_path, lines), ep0_map)
    agent = scene.agent_ids.index(cells[0])
    step = int(cells[1]) - int(lines[1].split(",")[1])
    assert not scene.valid[agent, step] and scene.valid[agent, step - 1] and scene.valid[agent, step + 1]
    assert "non-finite" in caplog.text and "line 5" in caplog.text


def test_a_track_far_from_every_lane_is_dropped(recording, tmp_path, ep0_map, caplog):
    lines = _rows(recording, 20)
    moved = []
    for line in lines[1:]:
        cells = line.split(",")
        cells[0], cells[4] = "999", str(float(cells[4]) + 5000.0)
        moved.append(",".join(cells))
    with caplog.at_level(logging.WARNING):
        scene = load_interaction(_write(tmp_path, lines + moved), ep0_map)
    assert "999" not in scene.agent_ids and lines[1].split(",")[0] in scene.agent_ids
    assert "track 999 lies off the map" in caplog.text


def test_an_unreadable_recording_is_a_counted_skip(tmp_path):
    path = _write(tmp_path, ["track_id,frame_id", "1,"])
    report = LoadReport()
    assert list(load_scenes(scene_sources(f"interaction:{path}"), report)) == []
    assert len(report.skipped) == 1 and str(path) in report.skipped[0]


def test_the_val_split_is_the_official_list(interaction_dir):
    val = scene_sources(f"interaction:{interaction_dir}", "val")
    train = scene_sources(f"interaction:{interaction_dir}", "train")
    assert len(val) == sum(len(v) for v in OFFICIAL_VAL.values()) and len(val) + len(train) == 58
    names = {(s.location, Path(s.name).name) for s in val}
    assert ("DR_USA_Roundabout_FT", "vehicle_tracks_010.csv") in names
    assert not names & {(s.location, Path(s.name).name) for s in train}


def test_a_held_out_location_is_out_of_training_and_alone_in_evaluation(interaction_dir, ngsim_dir):
    spec = f"interaction:{interaction_dir}+commonroad:{ngsim_dir}"
    held = "DR_USA_Roundabout_FT"
    train = scene_sources(spec, "train", exclude=(held,))
    only = scene_sources(spec, "all", only=(held,))
    assert held not in {s.location for s in train} and {"Lankershim", "DR_USA_Intersection_GL"} <= {s.location for s in train}
    assert {s.location for s in only} == {held} and len(only) == 12
    with pytest.raises(ValueError, match="no location DR_USA_Nowhere"):
        scene_sources(spec, "train", exclude=("DR_USA_Nowhere",))
