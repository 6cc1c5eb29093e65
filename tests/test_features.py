from dataclasses import fields, replace

import numpy as np
import pytest

from edge_pred.contract import LANE_POINTS, MAX_NEIGHBOURS, NEIGHBOUR_RADIUS_M, OBS_STEPS
from edge_pred.features import (
    agent_yaw,
    build_features,
    concat_batches,
    from_agent_frame,
    lookup_lanes,
    lookup_lanes_of_rows,
    own_history_features,
    to_agent_frame,
)
from tests.helpers import brute_force_neighbours, history_along, separate_call_features, two_lane_road_with_fork


def test_agent_frame_round_trip_is_exact():
    rng = np.random.default_rng(0)
    origin, yaw = rng.normal(size=(5, 2)) * 100, rng.uniform(-np.pi, np.pi, 5)
    pts = rng.normal(size=(5, 7, 30, 2)) * 50
    assert np.allclose(from_agent_frame(to_agent_frame(pts, origin, yaw), origin, yaw), pts)


def test_agent_frame_puts_the_agent_at_the_origin_heading_along_x():
    history = history_along(np.array([[10.0, 5.0]]), np.array([[0.0, 8.0]]))  # driving north at 8 m/s
    batch = build_features(history, None)
    assert np.allclose(batch.hist_pos[0, -1], 0.0, atol=1e-6)
    assert np.allclose(batch.hist_pos[0, 0], [-(OBS_STEPS - 1) * 0.8, 0.0], atol=1e-5)
    assert np.allclose(batch.hist_vel[0], [8.0, 0.0], atol=1e-5)


def test_history_with_gaps_is_right_padded_in_time_order():
    valid = np.ones((1, OBS_STEPS), dtype=bool)
    valid[0, :5] = False
    valid[0, 10] = False
    history = history_along(np.array([[0.0, 0.0]]), np.array([[10.0, 0.0]]), valid)
    history.positions[~valid] = np.nan
    batch = build_features(history, None)
    n = OBS_STEPS - 6
    assert batch.hist_len[0] == n
    xs = batch.hist_pos[0, :n, 0]
    assert np.all(np.diff(xs) > 0) and xs[-1] == 0.0
    assert np.all(batch.hist_pos[0, n:] == 0.0)


def test_lanes_are_resampled_into_the_agent_frame_and_masked():
    lane_map = two_lane_road_with_fork()
    history = history_along(np.array([[50.0, 0.0], [60.0, 3.5]]), np.array([[10.0, 0.0], [10.0, 0.0]]))
    cands = lookup_lanes(history, lane_map, np.array([True, False]))
    batch = build_features(history, cands)
    assert batch.lanes.shape[2:] == (LANE_POINTS, 2)
    assert batch.lane_mask[0].sum() == cands.counts()[0] > 1 and not batch.lane_mask[1].any()
    assert batch.candidate_lane_ids(0) == [c.lane_ids[0] for c in cands.of_agent(0)] and batch.candidate_lane_ids(1) == []
    assert batch.first_lane.shape == batch.lane_mask.shape and np.array_equal(batch.first_lane >= 0, batch.lane_mask)
    own = batch.lanes[0, 0]
    assert np.allclose(own[:, 1], 0.0, atol=1e-5) and own[0, 0] < 0 < own[-1, 0]


def test_neighbours_are_nearest_first_with_relative_pose():
    history = history_along(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, -3.0], [500.0, 0.0]]), np.tile([[5.0, 0.0]], (4, 1)))
    batch = build_features(history, None)
    assert batch.nbr_idx[0, 0] == 2 and batch.nbr_idx[0, 1] == 1
    assert np.allclose(batch.nbr_rel[0, 0], [0.0, -3.0, 1.0, 0.0], atol=1e-6)
    far = batch.nbr_idx[0] == 3
    assert not batch.nbr_mask[0][far].any()  # 500 m away: beyond the neighbour radius
    assert not batch.nbr_mask[3].any() and (batch.nbr_idx[3] == 3).all()


def _assert_brute_force_neighbours(batch) -> None:
    expected = brute_force_neighbours(batch.origin, batch.yaw, MAX_NEIGHBOURS, NEIGHBOUR_RADIUS_M)
    for name, reference in zip(("nbr_idx", "nbr_rel", "nbr_mask"), expected):
        ours = getattr(batch, name)
        assert ours.dtype == reference.dtype and ours.shape == reference.shape and ours.tobytes() == reference.tobytes(), name


@pytest.mark.parametrize("agents", [0, 1, 2, 3, 10, 17, 64, 256])
def test_neighbours_are_the_brute_force_nearest_within_the_radius_bit_for_bit(agents):
    """Ties (a 2 m grid, two agents at one place), agents far beyond the radius, fewer others than slots."""
    rng = np.random.default_rng(100 + agents)
    xy = np.round(rng.uniform(-80.0, 80.0, (agents, 2)) / 2.0) * 2.0 + [3e5, 4e6]
    xy[agents // 2 : agents // 2 + agents // 8] += [500.0, 0.0]
    if agents > 2:
        xy[2] = xy[1]
    history = history_along(xy, rng.normal(0.0, 8.0, (agents, 2)))
    batch = build_features(history, None)
    _assert_brute_force_neighbours(batch)
    assert batch.nbr_idx.shape == (agents, min(max(1, min(MAX_NEIGHBOURS, agents - 1)), agents))


def test_the_neighbours_of_real_frames_are_the_brute_force_ones_bit_for_bit(ngsim_dir, interaction_dir):
    """Every frame that training extracts from a freeway, an arterial and an intersection recording."""
    from edge_pred.data import scene_sources
    from edge_pred.data.windows import extract_frames

    specs = [f"commonroad:{ngsim_dir / 'US101' / 'USA_US101-20_1_T-1.xml'}",
             f"commonroad:{ngsim_dir / 'Lankershim' / 'USA_Lanker-2_6_T-1.xml'}",
             f"interaction:{interaction_dir / 'tracks' / 'DR_USA_Intersection_MA' / 'vehicle_tracks_000.csv'}"]
    frames = [f for spec in specs for f in extract_frames(scene_sources(spec)[0].load(), stride=5)]
    assert len(frames) > 40 and max(f.features.num_agents for f in frames) > 40
    assert any(f.features.nbr_mask.all(axis=1).any() and not f.features.nbr_mask.all() for f in frames)
    for frame in frames:
        _assert_brute_force_neighbours(frame.features)


def test_concatenated_frames_keep_neighbours_within_their_frame():
    a = build_features(history_along(np.array([[0.0, 0.0], [5.0, 0.0]]), np.tile([[5.0, 0.0]], (2, 1))), None)
    b = build_features(history_along(np.array([[0.0, 0.0], [5.0, 0.0], [9.0, 0.0]]), np.tile([[5.0, 0.0]], (3, 1))), None)
    joined = concat_batches([a, b])
    assert joined.num_agents == 5
    assert joined.nbr_idx[0, 0] == 1 and joined.nbr_idx[2, 0] == 3
    assert (joined.nbr_idx[:2] < 2).all() and (joined.nbr_idx[2:] >= 2).all()


def test_frame_lanes_are_the_per_agent_lookups_resampled_one_by_one(lankershim_scene):
    from edge_pred.data.windows import frame_history
    from edge_pred.maps import resample_polyline

    scene = lankershim_scene
    present = np.flatnonzero(scene.valid[:, 40])
    history = frame_history(scene, 40, present)
    wanted = np.arange(len(present)) % 3 != 0
    cands = lookup_lanes(history, scene.lane_map, wanted)
    batch = build_features(history, cands)
    assert len(present) > 20 and np.array_equal(cands.counts() > 0, wanted)
    speed = np.linalg.norm(history.velocities[:, -1], axis=1)
    for i in range(len(present)):
        agent_cands = cands.of_agent(i)
        one = scene.lane_map.candidate_lanes(history.positions[i, -1], float(batch.yaw[i]), float(speed[i]))
        assert [c.lane_ids for c in agent_cands] == ([c.lane_ids for c in one] if wanted[i] else [])
        assert batch.candidate_lane_ids(i) == [c.lane_ids[0] for c in agent_cands]
        assert batch.lane_mask[i].sum() == len(agent_cands)
        for j, c in enumerate(agent_cands):
            assert c.polyline.tobytes() == one[j].polyline.tobytes()
            own = to_agent_frame(resample_polyline(c.polyline, LANE_POINTS)[None], batch.origin[i : i + 1], batch.yaw[i : i + 1])
            assert batch.lanes[i, j].tobytes() == own[0].astype(np.float32).tobytes()


def test_the_lookup_of_rows_in_one_call_is_the_batch_lookup_at_agent_yaw_and_the_last_speeds(lankershim_scene):
    """lookup_lanes_of_rows (poses and candidates in one kernel call) against candidate_lanes_batch at
    agent_yaw's headings and the norms of the last velocities (NaN 0, as np.nan_to_num) of the rows' subset, every array bit for bit: a real NGSIM
    frame, rows out of order, -1 rows, NaN and infinite headings and velocities."""
    from edge_pred.data.windows import frame_history

    scene = lankershim_scene
    present = np.flatnonzero(scene.valid[:, 40])
    history = frame_history(scene, 40, present)
    history.headings[::4, -1], history.headings[1::9, -1] = np.nan, np.inf
    history.velocities[::8, -1, 0], history.velocities[2::11, -1, 1] = np.nan, np.inf
    rows = np.random.default_rng(3).permutation(len(present))
    rows[::5] = -1
    for max_lanes, horizon_s in ((8, 3.0), (3, 6.0)):
        ours = lookup_lanes_of_rows(history, scene.lane_map, rows, max_lanes, horizon_s)
        kept = np.flatnonzero(rows >= 0)
        own = history.subset(rows[kept])
        with np.errstate(over="ignore"):
            speed = np.linalg.norm(np.nan_to_num(own.velocities[:, -1]), axis=1)
        expected = scene.lane_map.candidate_lanes_batch(own.positions[:, -1], agent_yaw(own), speed, max_lanes, horizon_s)
        expected = expected.on_rows(kept, len(rows))
        assert ours.num_agents == expected.num_agents == len(rows) and len(ours.agent) > len(rows)
        for name in ("agent", "slot", "polyline", "lateral_offset", "heading_error", "cost", "lane_start", "lane_stop",
                     "lane_index"):
            a, b = getattr(ours, name), getattr(expected, name)
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name


def test_a_subset_of_every_row_in_order_is_the_history_itself_and_any_other_is_those_rows():
    history = history_along(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, -3.0]]), np.tile([[5.0, 0.0]], (3, 1)))
    assert history.subset(np.arange(3)) is history
    other = history.subset(np.array([2, 0]))
    assert other.agent_ids == [history.agent_ids[2], history.agent_ids[0]]
    assert np.array_equal(other.positions, history.positions[[2, 0]]) and np.array_equal(other.valid, history.valid[[2, 0]])
    assert history.subset(np.array([0, 1])).num_agents == 2 and history.subset(np.array([1, 0, 2])).agent_ids[0] == history.agent_ids[1]


def test_the_yaw_is_the_last_heading_or_where_it_is_missing_the_direction_of_the_last_velocity():
    """Against the expression agent_yaw replaced (np.nan_to_num of every last velocity, np.arctan2 where the
    heading is not finite), bit for bit: NaN and infinite headings, NaN and infinite velocities."""
    rng = np.random.default_rng(4)
    history = history_along(rng.normal(0.0, 50.0, (7, 2)), rng.normal(0.0, 10.0, (7, 2)))
    history.headings[:, -1] = [0.3, np.nan, np.inf, np.nan, -2.0, np.nan, np.nan]
    history.velocities[3, -1], history.velocities[5, -1], history.velocities[6, -1] = [np.nan, 2.0], [np.inf, -1.0], 0.0
    yaw = history.headings[:, -1].copy()
    missing = ~np.isfinite(yaw)
    vel = np.nan_to_num(history.velocities[:, -1])
    yaw[missing] = np.arctan2(vel[missing, 1], vel[missing, 0])
    assert agent_yaw(history).tobytes() == yaw.tobytes()
    assert agent_yaw(history_along(np.zeros((0, 2)), np.zeros((0, 2)))).shape == (0,)


@pytest.mark.parametrize("agents", [0, 1, 5])
def test_no_neighbours_wanted_pads_the_one_slot_and_leaves_the_rest_as_it_is(agents):
    """max_neighbours=0 (the constant-velocity fallback's inputs): one padded slot per agent (self, zeros, no
    mask), every other input as with neighbours."""
    history = history_along(np.arange(agents * 2.0).reshape(agents, 2) * 3.0, np.tile([[5.0, 1.0]], (agents, 1)))
    alone, full = build_features(history, None, max_neighbours=0), build_features(history, None)
    slots = min(agents, 1)
    assert alone.nbr_idx.shape == alone.nbr_mask.shape == (agents, slots) and alone.nbr_rel.shape == (agents, slots, 4)
    assert (alone.nbr_idx == np.arange(agents)[:, None]).all() and not alone.nbr_mask.any() and not alone.nbr_rel.any()
    for name in ("hist_pos", "hist_vel", "hist_len", "lanes", "lane_mask", "origin", "yaw"):
        assert getattr(alone, name).tobytes() == getattr(full, name).tobytes(), name


@pytest.mark.parametrize("rows", [[4, 1, 6], [], [0, 1, 2, 3, 4, 5, 6]])
def test_own_history_features_are_build_features_of_the_rows_subset_with_those_velocities(rows):
    """The fallback's inputs built from the rows' arrays: what build_features gives the rows' subset with the
    other velocities, no lanes, no neighbours, bit for bit (missing headings, gaps and NaN velocities among them)."""
    rng = np.random.default_rng(8)
    valid = rng.random((7, OBS_STEPS)) > 0.3
    valid[:, -1] = True
    history = history_along(rng.normal(0.0, 50.0, (7, 2)), rng.normal(0.0, 10.0, (7, 2)), valid)
    history.positions[~valid] = np.nan
    history.headings[[1, 4, 6], -1] = [np.nan, np.inf, np.nan]
    velocities = history.velocities + rng.normal(0.0, 1.0, history.velocities.shape)
    velocities[6, -1] = [np.nan, 3.0]
    rows = np.array(rows, dtype=np.int64)
    ours = own_history_features(history, rows, velocities)
    own = history.subset(rows)
    reference = build_features(replace(own, velocities=velocities[rows]), None, max_neighbours=0)
    for field in fields(reference):
        a, b = getattr(ours, field.name), getattr(reference, field.name)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), field.name
        else:
            assert a == b, field.name


def _assert_fields_equal(batch, expected: dict) -> None:
    for name, reference in expected.items():
        ours = getattr(batch, name)
        assert ours.dtype == reference.dtype and ours.shape == reference.shape and ours.tobytes() == reference.tobytes(), name


def test_the_two_kernel_calls_are_the_former_separate_calls_bit_for_bit_on_real_frames(lankershim_scene):
    """build_features and own_history_features (frame_poses, agent_features) against the numpy yaw, widths and
    trigonometry around one kernel per part that they replaced: real NGSIM frames with their candidate lanes,
    agents without lanes, missing headings and NaN velocities, narrower lane and neighbour caps, no agent."""
    from edge_pred.data.windows import frame_history

    scene = lankershim_scene
    for step in (20, 40, 60, 80):
        present = np.flatnonzero(scene.valid[:, step])
        history = frame_history(scene, step, present)
        history.headings[::7, -1] = np.nan
        history.velocities[1::9, -1, 0] = np.nan
        cands = lookup_lanes(history, scene.lane_map, np.arange(len(present)) % 4 != 1)
        assert len(present) > 20 and cands.counts().max() > 2
        for max_lanes, max_neighbours in ((8, MAX_NEIGHBOURS), (2, 3), (8, 0)):
            _assert_fields_equal(build_features(history, cands, max_lanes, max_neighbours),
                                 separate_call_features(history, cands, max_lanes, max_neighbours))
        _assert_fields_equal(build_features(history, None), separate_call_features(history, None, 8, MAX_NEIGHBOURS))
        rows = np.flatnonzero(np.arange(len(present)) % 3 == 0).astype(np.int64)[::-1].copy()
        velocities = history.velocities * 1.5
        _assert_fields_equal(own_history_features(history, rows, velocities),
                             separate_call_features(history, None, 8, 0, rows, velocities))
    empty = history.subset(np.zeros(0, dtype=np.int64))
    _assert_fields_equal(build_features(empty, None), separate_call_features(empty, None, 8, MAX_NEIGHBOURS))
