import re

import numpy as np
import pytest

from edge_pred.data import LoadReport, load_scenes, scene_sources
from edge_pred.data.commonroad import load_commonroad
from edge_pred.data.windows import extract_frames
from edge_pred.errors import SceneError

SMALL = "US101/USA_US101-1_1_T-1.xml"  # 6 lanelets, 2 tracks (SOURCE.md)


def test_lankershim_file_matches_the_source_table(lankershim_scene):
    scene = lankershim_scene  # Lankershim/USA_Lanker-2_10_T-1.xml: 116 lanelets, 68 tracks, 62 >= 50 steps, longest 91
    lengths = scene.valid.sum(axis=1)
    assert scene.num_agents == 68
    assert len(scene.lane_map) == 116
    assert (lengths >= 50).sum() == 62
    assert lengths.max() == 91
    assert set(scene.classes) == {"vehicle"}
    assert (scene.sizes > 0).all()


def test_real_velocities_agree_with_the_positions(lankershim_scene):
    """The recorded speed along the recorded orientation against a central difference of the positions: within
    5 cm/s at half the steps and 0.5 m/s at nine in ten (the rest: accelerations over 0.2 s, NGSIM's noise);
    the median speed is about 2 m/s, so a velocity of the wrong size or direction would miss both."""
    scene = lankershim_scene
    fd = (scene.positions[:, 2:] - scene.positions[:, :-2]) / 0.2
    err = np.linalg.norm(fd - scene.velocities[:, 1:-1], axis=-1)
    assert np.isfinite(err).sum() > 5000
    assert np.nanmedian(err) < 0.05
    assert np.nanpercentile(err, 90) < 0.5


def test_real_scene_gives_frames_whose_targets_have_candidate_lanes(lankershim_scene):
    frames = list(extract_frames(lankershim_scene, stride=10))
    labels = np.concatenate([f.target_lane[f.is_target] for f in frames])
    assert len(labels) > 100
    assert (labels >= 0).mean() > 0.9


def test_spec_loads_the_small_file(ngsim_dir):
    scenes = list(load_scenes(scene_sources(f"commonroad:{ngsim_dir / SMALL}"), LoadReport()))
    assert [s.agent_ids for s in scenes] == [["484", "489"]]
    assert len(scenes[0].lane_map) == 6


def _broken_copy(ngsim_dir, tmp_path, edit):
    path = tmp_path / "USA_US101-1_1_T-1.xml"
    path.write_text(edit((ngsim_dir / SMALL).read_text()))
    return path


def test_a_truncated_file_is_a_scene_error_naming_it(ngsim_dir, tmp_path):
    path = _broken_copy(ngsim_dir, tmp_path, lambda text: text[: len(text) // 2])
    with pytest.raises(SceneError, match=f"{re.escape(str(path))}: not a readable XML"):
        load_commonroad(path)


def test_a_missing_bound_names_the_lanelet(ngsim_dir, tmp_path):
    def drop_first_left_bound(text):
        start, end = text.index("<leftBound>"), text.index("</leftBound>") + len("</leftBound>")
        return text[:start] + text[end:]

    path = _broken_copy(ngsim_dir, tmp_path, drop_first_left_bound)
    with pytest.raises(SceneError, match=f"{re.escape(str(path))}: lanelet 534 leftBound: missing boundary"):
        load_commonroad(path)


def test_a_state_without_position_names_the_obstacle(ngsim_dir, tmp_path):
    def drop_a_position(text):
        start = text.index("<position>", text.index('<dynamicObstacle id="489">'))
        return text[:start] + text[text.index("</position>", start) + len("</position>") :]

    path = _broken_copy(ngsim_dir, tmp_path, drop_a_position)
    with pytest.raises(SceneError, match=f"{re.escape(str(path))}: dynamicObstacle 489"):
        load_commonroad(path)


def test_nan_coordinates_mark_only_that_step_invalid(ngsim_dir, tmp_path):
    def nan_in_a_trajectory_state(text):
        first = text.index("<state>", text.index('<dynamicObstacle id="484">'))
        x = text.index("<x>", first)
        return text[: x + 3] + "nan" + text[text.index("</x>", x) :]

    scene = load_commonroad(_broken_copy(ngsim_dir, tmp_path, nan_in_a_trajectory_state))
    intact = load_commonroad(ngsim_dir / SMALL)
    changed = np.argwhere(scene.valid != intact.valid)
    assert changed.tolist() == [[0, 1]]  # agent 484, its first trajectory state (time step 1)
