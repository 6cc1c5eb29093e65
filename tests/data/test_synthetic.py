import math

import numpy as np
import pytest

from edge_pred.data import SYNTHETIC_SCENES, scene_sources
from edge_pred.data.synthetic import LANE_WIDTH_M, generate_scene
from edge_pred.data.windows import TURN_THRESHOLD_RAD, extract_frames
from edge_pred.maps import wrap_angle

INDICES = range(8)  # two of each layout (index % 4: intersection, freeway, intersection, arterial)


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(0, i) for i in INDICES]


@pytest.fixture(scope="module")
def frames(scenes):
    return {s.scene_id: list(extract_frames(s, stride=10)) for s in scenes}


def _target_rows(scene, frame):
    """(agent index, frame row) of every target of a frame."""
    present = np.flatnonzero(scene.valid[:, frame.t0])
    return [(int(present[r]), int(r)) for r in np.flatnonzero(frame.is_target)]


def test_the_same_seed_and_index_give_identical_scenes():
    a, b = generate_scene(11, 5), generate_scene(11, 5)
    assert a.agent_ids == b.agent_ids
    for name in ("positions", "headings", "velocities", "valid", "sizes"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert sorted(a.lane_map.lanes) == sorted(b.lane_map.lanes)
    c = generate_scene(11, 9)  # same layout kind, different draw
    assert c.positions.shape != a.positions.shape or not np.array_equal(c.valid, a.valid)


def test_scenes_have_the_documented_size_and_time_base(scenes):
    for scene in scenes:
        assert 15 <= scene.num_agents <= 40
        assert scene.num_steps == 150
        assert np.diff(scene.timestamps_ns).tolist() == [100_000_000] * 149
        assert len(scene.focal) == 1 and scene.valid[scene.focal[0]].sum() == scene.valid.sum(axis=1).max()
    assert any(s.valid[:, 0].sum() < s.num_agents for s in scenes)  # vehicles also enter later


def test_lane_topology_is_connected_reciprocal_and_same_direction(scenes):
    for scene in scenes:
        lanes = scene.lane_map.lanes
        for lane in lanes.values():
            for succ in lane.successors:
                assert np.linalg.norm(lanes[succ].centerline[0] - lane.centerline[-1]) < 0.05
                assert lane.lane_id in lanes[succ].predecessors
            for side, back in (("left_neighbour", "right_neighbour"), ("right_neighbour", "left_neighbour")):
                other = getattr(lane, side)
                if other:
                    assert getattr(lanes[other], back) == lane.lane_id
                    gap = np.linalg.norm(lanes[other].centerline - lane.centerline, axis=1)
                    np.testing.assert_allclose(gap, LANE_WIDTH_M, atol=0.05)
            width = np.linalg.norm(lane.left - lane.right, axis=1)
            np.testing.assert_allclose(width, LANE_WIDTH_M, atol=0.05)


def test_intersections_offer_left_straight_and_right_successors(scenes):
    for scene in scenes[0::2]:
        moves = {lane_id.rsplit(".", 1)[-1] for lane_id in scene.lane_map.lanes if lane_id.startswith("x")}
        assert moves == {"L", "S", "R"}
        forks = [lane for lane in scene.lane_map.lanes.values() if len(lane.successors) >= 2]
        assert forks


def test_scenes_contain_turns_and_lane_changes(scenes, frames):
    """NS targets split by the windows rule: a heading change over 25 degrees is a turn, else a lane change."""
    counts = {"turn": 0, "lane change": 0, "targets": 0, "intersection targets": 0}
    for k, scene in enumerate(scenes):
        for frame in frames[scene.scene_id]:
            for agent, row in _target_rows(scene, frame):
                counts["targets"] += 1
                counts["intersection targets"] += k % 2 == 0
                if frame.non_straight[row]:
                    turn = abs(wrap_angle(scene.headings[agent, frame.t0 + 30] - scene.headings[agent, frame.t0]))
                    counts["turn" if turn > TURN_THRESHOLD_RAD else "lane change"] += 1
    assert counts["targets"] > 800, counts
    assert counts["turn"] / counts["intersection targets"] > 0.05, counts
    assert counts["lane change"] / counts["targets"] > 0.04, counts


def test_vehicles_stay_on_the_drivable_area_and_targets_find_candidate_lanes(scenes, frames):
    for scene in scenes:
        inside = scene.lane_map.inside_drivable_area(scene.positions[scene.valid])
        assert inside.mean() > 0.98, scene.scene_id
        rows = [f.target_lane[f.is_target] for f in frames[scene.scene_id]]
        labelled = np.concatenate(rows)
        assert (labelled >= 0).mean() > 0.95, scene.scene_id


def test_velocities_and_headings_agree_with_the_positions(scenes):
    for scene in scenes:
        span = 10  # 1 s central differences average out the 0.1 m position noise
        pos = scene.positions
        fd = (pos[:, span:] - pos[:, :-span]) / (span * 0.1)
        mean_vel = np.stack([scene.velocities[:, k : k + pos.shape[1] - span] for k in range(span + 1)]).mean(0)
        err = np.linalg.norm(fd - mean_vel, axis=-1)
        assert np.nanmedian(err) < 0.3, scene.scene_id
        speed = np.linalg.norm(scene.velocities, axis=-1)
        moving = scene.valid & (speed > 3.0)
        direction = np.arctan2(scene.velocities[..., 1], scene.velocities[..., 0])
        assert np.abs(wrap_angle(direction - scene.headings))[moving].max() < 0.15


def test_vehicles_brake_accelerate_and_queue_at_red_lights(scenes):
    for scene in scenes:
        speed = np.linalg.norm(scene.velocities, axis=-1)
        smooth = (speed[:, 10:] - speed[:, :-10]) / 1.0  # m/s^2 over 1 s
        assert np.nanmin(smooth) < -1.0 and np.nanmax(smooth) > 0.8, scene.scene_id
    stopped = [np.nansum(np.linalg.norm(s.velocities, axis=-1) < 0.5) for s in scenes[0::2]]
    assert sum(stopped) > 100


def test_the_synthetic_spec_names_40_scenes_split_by_index():
    everything = scene_sources("synthetic:3", split="all")
    train, val = scene_sources("synthetic:3", split="train"), scene_sources("synthetic:3", split="val")
    assert len(everything) == SYNTHETIC_SCENES == 40
    assert sorted(s.name for s in train + val) == sorted(s.name for s in everything)
    first = val[0]
    assert first.load().scene_id == first.name
    assert math.isfinite(first.load().positions[first.load().valid].sum())
