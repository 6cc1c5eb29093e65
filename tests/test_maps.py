import math

import numpy as np
import pytest

from edge_pred.maps import Lane, LaneMap, MapError, resample_polyline
from tests.helpers import straight, two_lane_road_with_fork


def test_own_lane_ranks_first_and_left_neighbour_is_offered_for_a_lane_change():
    lane_map = two_lane_road_with_fork()
    cands = lane_map.candidate_lanes(np.array([50.0, 0.3]), 0.0, 10.0)
    assert cands[0].lane_ids[0] == "R"
    assert any(c.lane_ids[0] == "L" for c in cands)
    assert abs(cands[0].lateral_offset - 0.3) < 1e-9


def test_a_fork_gives_one_sequence_per_branch():
    cands = two_lane_road_with_fork().candidate_lanes(np.array([90.0, 0.0]), 0.0, 12.0)
    sequences = {c.lane_ids for c in cands}
    assert ("R", "R2") in sequences and ("R", "F") in sequences


def test_candidates_cover_the_horizon_at_the_agents_speed():
    speed = 30.0
    cands = two_lane_road_with_fork().candidate_lanes(np.array([20.0, 0.0]), 0.0, speed)
    straight_on = next(c for c in cands if c.lane_ids[:2] == ("R", "R2"))
    ahead = straight_on.polyline[-1, 0] - 20.0
    assert ahead >= speed * 3.0
    assert straight_on.polyline[0, 0] == pytest.approx(15.0)  # 5 m kept behind


def test_opposite_lanes_and_far_agents_get_no_candidate():
    lane_map = two_lane_road_with_fork()
    westbound = lane_map.candidate_lanes(np.array([50.0, -3.5]), 0.0, 10.0)
    assert all(c.lane_ids[0] != "W" for c in westbound)
    assert lane_map.candidate_lanes(np.array([50.0, 80.0]), 0.0, 10.0) == []
    assert lane_map.candidate_lanes(np.array([np.nan, 0.0]), 0.0, 10.0) == []


def test_max_lanes_caps_the_candidates():
    lane_map = two_lane_road_with_fork()
    assert len(lane_map.candidate_lanes(np.array([90.0, 1.0]), 0.0, 12.0, max_lanes=2)) == 2


def test_broken_maps_are_refused_naming_the_lane():
    with pytest.raises(MapError, match="lane A refers to missing lane"):
        LaneMap([Lane("A", straight(0, 10, 0), successors=["nope"])])
    with pytest.raises(MapError, match="lane B needs a centerline"):
        LaneMap([Lane("B", np.zeros((1, 2)))])
    with pytest.raises(MapError, match="lane C has non-finite"):
        LaneMap([Lane("C", np.array([[0.0, 0.0], [np.nan, 1.0]]))])
    with pytest.raises(MapError, match="defined twice"):
        LaneMap([Lane("D", straight(0, 1, 0)), Lane("D", straight(0, 1, 0))])


def test_drivable_area_is_the_union_of_lane_polygons():
    lane_map = two_lane_road_with_fork()
    inside = lane_map.inside_drivable_area(np.array([[50.0, 0.0], [50.0, 5.0], [50.0, 30.0]]))
    assert inside.tolist() == [True, True, False]


def test_resample_polyline_spaces_points_equally():
    out = resample_polyline(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]]), 5)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert np.allclose(steps, 1.0)


def test_most_real_ngsim_agents_find_an_aligned_lane(lankershim_scene):
    scene = lankershim_scene
    found, total = 0, 0
    for a in range(scene.num_agents):
        t = int(np.flatnonzero(scene.valid[a])[len(np.flatnonzero(scene.valid[a])) // 2])
        speed = float(np.linalg.norm(scene.velocities[a, t]))
        cands = scene.lane_map.candidate_lanes(scene.positions[a, t], float(scene.headings[a, t]), speed)
        total += 1
        if cands:
            found += 1
            assert abs(cands[0].lateral_offset) <= 10.0  # the wide search radius
            assert cands[0].heading_error <= math.radians(60) + 1e-9
    assert found / total > 0.95
