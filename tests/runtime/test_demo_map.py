"""The committed demo map is the lane map of the scene `edge-pred sim` publishes by default."""

from __future__ import annotations

import numpy as np

from edge_pred.runtime.config import DEFAULT_CONFIG, load_config
from edge_pred.runtime.mapfile import lane_map_from_json, lane_map_to_json, load_map
from edge_pred.runtime.sim import DEFAULT_DATA, load_scene


def test_the_demo_map_matches_the_default_sim_scene():
    demo = load_map(load_config(DEFAULT_CONFIG).map.path)
    scene_map = load_scene(DEFAULT_DATA, 0).lane_map
    assert demo.lanes.keys() == scene_map.lanes.keys()
    for lane_id, lane in scene_map.lanes.items():
        mine = demo.lanes[lane_id]
        # the scene is generated anew with numpy, whose results can move by an ulp between releases
        np.testing.assert_allclose(mine.centerline, lane.centerline, rtol=0, atol=1e-9)
        assert (mine.successors, mine.predecessors, mine.left_neighbour, mine.right_neighbour) == (
            lane.successors, lane.predecessors, lane.left_neighbour, lane.right_neighbour)


def test_a_map_round_trips_through_the_project_json_format(lankershim_scene):
    original = lankershim_scene.lane_map
    back = lane_map_from_json(lane_map_to_json(original), "copy")
    assert back.lanes.keys() == original.lanes.keys()
    for lane in list(original.lanes.values())[::10]:
        xy, ahead = lane.centerline[0], lane.centerline[1] - lane.centerline[0]
        heading = float(np.arctan2(ahead[1], ahead[0]))
        ours = [c.lane_ids for c in back.candidate_lanes(xy, heading, 10.0)]
        assert ours and ours == [c.lane_ids for c in original.candidate_lanes(xy, heading, 10.0)]
