import math

import numpy as np
import pytest
import shapely

from edge_pred import maps
from edge_pred.errors import MapError
from edge_pred.maps import Lane, LaneCandidate, LaneMap, project_onto_polyline, resample_polyline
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


@pytest.mark.parametrize("horizon_s", [0.5, 1.0, 2.0, 3.0])
def test_candidates_reach_the_margin_times_the_distance_driven_over_the_lane_horizon(horizon_s):
    speed = 20.0
    cands = two_lane_road_with_fork().candidate_lanes(np.array([20.0, 0.0]), 0.0, speed, horizon_s=horizon_s)
    straight_on = next(c for c in cands if c.lane_ids[0] == "R")
    ahead = max(maps.MIN_HORIZON_M, maps.HORIZON_MARGIN * speed * horizon_s)
    assert straight_on.polyline[-1, 0] - 20.0 == pytest.approx(ahead)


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


def _joined_centerline(lane_map: LaneMap, seq: tuple[str, ...]) -> np.ndarray:
    """(3, N): the arc lengths, x and y of a lane sequence's centerlines joined (a next lane's first point left
    out where it lies within 0.05 m, in x and in y, of the previous lane's last point)."""
    parts = [lane_map.lanes[seq[0]].centerline]
    for lane_id in seq[1:]:
        nxt = lane_map.lanes[lane_id].centerline
        gap = nxt[0] - parts[-1][-1]
        parts.append(nxt[1:] if abs(gap[0]) <= 0.05 and abs(gap[1]) <= 0.05 else nxt)
    line = np.concatenate(parts, axis=0)
    return np.concatenate([maps.arc_lengths(line)[None], line.T])


def _reference_sequences(lane_map: LaneMap, start: str, remaining: float, max_sequences: int) -> list[tuple[str, ...]]:
    """Lane sequences from start along successors until `remaining` metres are covered (DFS, the reference)."""
    done: list[tuple[str, ...]] = []
    stack: list[tuple[tuple[str, ...], float]] = [((start,), remaining)]
    while stack and len(done) < max_sequences:
        seq, left = stack.pop()
        successors = [s for s in lane_map.lanes[seq[-1]].successors if s not in seq] if left > 0.0 and len(seq) < 12 else ()
        if not successors:
            done.append(seq)
            continue
        for succ in reversed(successors):
            stack.append((seq + (succ,), left - float(lane_map._cumlen[succ][-1])))
    return done


def _reference_candidate_lanes(
    lane_map: LaneMap, xy: np.ndarray, heading: float, speed: float, max_lanes: int = 8, horizon_s: float = 3.0
) -> list[LaneCandidate]:
    """The lookup as it was before it was batched: one projection, linspace and interp per lane (the reference)."""
    if not np.isfinite(xy).all() or not math.isfinite(heading):
        return []
    starts = []
    for radius in (maps.SEARCH_RADIUS_M, maps.WIDE_SEARCH_RADIUS_M):
        for index in lane_map._tree.query(shapely.Point(xy), predicate="dwithin", distance=radius):
            lane_id = lane_map._ids[int(index)]
            proj = project_onto_polyline(lane_map.lanes[lane_id].centerline, lane_map._cumlen[lane_id], xy)
            if abs(maps.wrap_angle(heading - proj.lane_heading)) <= maps.MAX_HEADING_ERROR:
                starts.append((lane_id, proj))
        if starts:
            break
    known = {lane_id for lane_id, _ in starts}
    for lane_id, _ in list(starts):
        for neighbour in (lane_map.lanes[lane_id].left_neighbour, lane_map.lanes[lane_id].right_neighbour):
            if neighbour and neighbour not in known:
                known.add(neighbour)
                starts.append((neighbour, project_onto_polyline(lane_map.lanes[neighbour].centerline, lane_map._cumlen[neighbour], xy)))
    ahead = max(maps.MIN_HORIZON_M, maps.HORIZON_MARGIN * max(speed, 0.0) * horizon_s)
    candidates, seen = [], set()
    for lane_id, proj in starts:
        remaining = ahead - (float(lane_map._cumlen[lane_id][-1]) - proj.arc_length)
        heading_error = abs(float(maps.wrap_angle(heading - proj.lane_heading)))
        cost = abs(proj.lateral_offset) / maps.OFFSET_SCALE_M + heading_error / maps.HEADING_SCALE_RAD
        for seq in _reference_sequences(lane_map, lane_id, remaining, max_lanes):
            if seq not in seen:
                seen.add(seq)
                cumlen, x, y = _joined_centerline(lane_map, seq)
                start, end = max(0.0, proj.arc_length - maps.BACK_M), min(float(cumlen[-1]), proj.arc_length + ahead)
                target = np.linspace(start, max(start, end), maps.CANDIDATE_POINTS)
                line = np.stack([np.interp(target, cumlen, x), np.interp(target, cumlen, y)], axis=1)
                candidates.append(LaneCandidate(seq, line, proj.lateral_offset, heading_error, cost))
    candidates.sort(key=lambda c: c.cost)
    if len(candidates) < 2:
        return candidates
    shapes = np.stack([c.polyline[::4] for c in candidates])
    diff = shapes[:, None] - shapes[None]
    mean_dist = np.sqrt(np.einsum("abpk,abpk->abp", diff, diff)).mean(axis=2)
    kept: list[int] = []
    for i in range(len(candidates)):
        if all(mean_dist[i, j] > maps.DUPLICATE_MEAN_DISTANCE_M for j in kept):
            kept.append(i)
    return [candidates[i] for i in kept][:max_lanes]


def _same_candidates(ours: list[LaneCandidate], theirs: list[LaneCandidate]) -> bool:
    return [(c.lane_ids, c.polyline.tobytes(), c.lateral_offset, c.heading_error, c.cost) for c in ours] == [
        (c.lane_ids, c.polyline.tobytes(), c.lateral_offset, c.heading_error, c.cost) for c in theirs
    ]


def _sampled_poses(scene, every: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, heading and speed of every `every`-th valid (agent, step) of a scene."""
    agent, step = np.nonzero(scene.valid)
    agent, step = agent[::every], step[::every]
    return scene.positions[agent, step], scene.headings[agent, step], np.linalg.norm(scene.velocities[agent, step], axis=1)


def test_batched_lookup_is_bit_identical_to_the_per_lane_reference_on_real_ngsim(lankershim_scene):
    scene = lankershim_scene
    xy, heading, speed = _sampled_poses(scene, 3)
    batch = scene.lane_map.candidate_lanes_batch(xy, heading, speed)
    assert len(batch.agent) > 3 * batch.num_agents and batch.num_agents == len(xy)
    for i in range(len(xy)):
        reference = _reference_candidate_lanes(scene.lane_map, xy[i], float(heading[i]), float(speed[i]))
        assert _same_candidates(batch.of_agent(i), reference), i
        assert _same_candidates(scene.lane_map.candidate_lanes(xy[i], float(heading[i]), float(speed[i])), reference), i


def test_a_longer_lane_horizon_reaches_further_along_the_same_sequences_as_the_reference(lankershim_scene):
    scene = lankershim_scene
    xy, heading, speed = _sampled_poses(scene, 7)
    short, long = (scene.lane_map.candidate_lanes_batch(xy, heading, speed, horizon_s=h) for h in (3.0, 6.0))
    for i in range(len(xy)):
        assert _same_candidates(long.of_agent(i), _reference_candidate_lanes(scene.lane_map, xy[i], float(heading[i]),
                                                                             float(speed[i]), horizon_s=6.0)), i
    reach = [np.linalg.norm(np.diff(f.polyline, axis=1), axis=2).sum(axis=1) for f in (short, long)]
    assert reach[1].sum() > 1.2 * reach[0].sum()  # the moving agents' candidates run on past the 3 s horizon


def test_batched_lookup_matches_the_reference_off_road_and_for_bad_poses():
    lane_map = two_lane_road_with_fork()
    rng = np.random.default_rng(3)
    xy = np.concatenate([rng.uniform([-20, -15], [220, 20], size=(300, 2)), [[np.nan, 0.0], [50.0, 0.0], [50.0, 0.0]]])
    heading = np.concatenate([rng.uniform(-np.pi, np.pi, 300), [0.0, np.inf, 0.1]])
    speed = np.concatenate([rng.uniform(-5, 40, 300), [10.0, 10.0, np.nan]])
    batch = lane_map.candidate_lanes_batch(xy, heading, speed)
    counts = batch.counts()
    assert batch.of_agent(300) == [] and batch.of_agent(301) == [] and batch.of_agent(302)
    assert (counts > 0).sum() > 50 and (counts == 0).sum() > 50
    for i in range(len(xy)):
        assert _same_candidates(batch.of_agent(i), _reference_candidate_lanes(lane_map, xy[i], float(heading[i]), float(speed[i]))), i
    none = lane_map.candidate_lanes_batch(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    assert none.num_agents == 0 and none.first_lanes(8).shape == (0, 8)
    lost = lane_map.candidate_lanes_batch(np.array([[50.0, 80.0]]), np.zeros(1), np.ones(1))
    assert lost.counts().tolist() == [0] and lost.first_lanes(8).tolist() == [[-1] * 8] and lost.polyline.shape == (0, maps.CANDIDATE_POINTS, 2)


def test_the_frame_arrays_are_each_agents_candidates_best_first_and_their_lane_ids_cut_to_a_width(lankershim_scene):
    scene = lankershim_scene
    present = np.flatnonzero(scene.valid[:, 60])
    xy, heading = scene.positions[present, 60], scene.headings[present, 60]
    batch = scene.lane_map.candidate_lanes_batch(xy, heading, np.linalg.norm(scene.velocities[present, 60], axis=1))
    start = batch.agent_start()
    assert np.array_equal(np.diff(start), batch.counts()) and (np.diff(batch.agent) >= 0).all()
    assert np.array_equal(batch.slot, np.arange(len(batch.agent)) - start[batch.agent])
    for i in range(batch.num_agents):
        costs = batch.cost[start[i] : start[i + 1]]
        assert (np.diff(costs) >= 0).all()
        assert [c.cost for c in batch.of_agent(i)] == costs.tolist()
    wide, two = batch.first_lanes(8), batch.first_lanes(2)
    assert (wide[:, 2] >= 0).any() and np.array_equal(wide[:, :2], two)
    assert [[batch.lane_names[k] for k in row if k >= 0] for row in wide.tolist()] == [
        [c.lane_ids[0] for c in batch.of_agent(i)] for i in range(batch.num_agents)]
    assert ((wide >= 0).sum(axis=1) == batch.counts()).all() and (np.diff((wide >= 0).astype(int), axis=1) <= 0).all()  # -1 after the last
    none = np.full((3, 8), -1)
    assert np.array_equal(batch.on_rows(np.arange(3, 3 + batch.num_agents), batch.num_agents + 5).first_lanes(8),
                          np.concatenate([none, wide, none[:2]]))


def test_a_successor_listed_twice_gives_its_sequences_once_as_the_reference_does():
    lane_map = LaneMap([
        Lane("A", straight(0, 20, 0.0), successors=["B", "B", "C"], left_neighbour="N"),
        Lane("N", straight(0, 20, 3.5), successors=["B"], right_neighbour="A"),
        Lane("B", straight(20, 30, 0.0), successors=["D"]),
        Lane("C", straight(20, 40, 1.0)),
        Lane("D", straight(30, 60, 0.0)),
    ])
    xy = np.array([[15.0, 0.2], [15.0, 2.0], [5.0, 0.0]])
    heading, speed = np.zeros(3), np.array([10.0, 20.0, 5.0])
    for max_lanes in (1, 2, 8):
        batch = lane_map.candidate_lanes_batch(xy, heading, speed, max_lanes)
        assert len({c.lane_ids for c in batch.of_agent(0)}) == batch.counts()[0]
        for i in range(len(xy)):
            reference = _reference_candidate_lanes(lane_map, xy[i], 0.0, float(speed[i]), max_lanes)
            assert _same_candidates(batch.of_agent(i), reference), (max_lanes, i)


def test_a_ring_of_lanes_and_a_long_chain_give_the_reference_sequences():
    ring = [Lane(f"R{k}", straight(10 * k, 10 * k + 10, 0.0), successors=[f"R{(k + 1) % 3}"]) for k in range(3)]
    chain = [Lane(f"C{k}", straight(2 * k, 2 * k + 2, 50.0), successors=[f"C{k + 1}"] if k < 19 else []) for k in range(20)]
    lane_map = LaneMap(ring + chain)
    xy, heading, speed = np.array([[5.0, 0.0], [1.0, 50.0]]), np.zeros(2), np.array([30.0, 30.0])
    batch = lane_map.candidate_lanes_batch(xy, heading, speed)
    assert batch.of_agent(0)[0].lane_ids == ("R0", "R1", "R2")  # the ring is not followed twice
    assert len(batch.of_agent(1)[0].lane_ids) == 12  # a sequence stops growing at 12 lanes
    for i in range(2):
        assert _same_candidates(batch.of_agent(i), _reference_candidate_lanes(lane_map, xy[i], 0.0, 30.0))


def test_ranked_candidates_take_each_agents_costs_in_the_order_of_a_stable_argsort():
    """Equal costs in turn and NaN last, as np.argsort(kind="stable") orders them, up to max_lanes per agent
    (the lines far apart: none is a near duplicate of another)."""
    from edge_pred.kernels.lanes import ranked_candidates

    owner = np.array([0, 0, 0, 0, 0, 0, 2, 2, 2, 5], dtype=np.int64)
    cost = np.array([0.5, np.nan, 0.5, 0.1, np.nan, 0.5, 3.0, 3.0, 1.0, np.nan])
    lines = np.arange(len(owner), dtype=np.float64)[:, None, None] * 100.0 + np.zeros((1, 41, 2))
    for max_lanes in (2, 5, 10):
        kept, slot = ranked_candidates(owner, cost, lines, max_lanes, 1.0)
        expected = [first + r for first, stop in ((0, 6), (6, 9), (9, 10))
                    for r in np.argsort(cost[first:stop], kind="stable")[:max_lanes]]
        assert kept.tolist() == expected
        assert slot.tolist() == [k for first, stop in ((0, 6), (6, 9), (9, 10)) for k in range(min(stop - first, max_lanes))]


def test_sampled_sequences_are_the_joined_centerlines_interpolated_bit_for_bit():
    """A shared end point (within 0.05 m) is kept once, a gap becomes a segment; starts and ends are clipped."""
    from edge_pred.kernels.lanes import sample_sequences

    lanes = [Lane("a", np.array([[0.0, 0.0], [10.0, 0.0]]), successors=["b", "c"]),
             Lane("b", np.array([[10.04, 0.03], [20.0, 0.0], [30.0, 5.0]])),
             Lane("c", np.array([[11.0, 1.0], [15.0, 9.0]]))]
    lane_map = LaneMap(lanes)
    seqs = [("a", "b"), ("a", "c"), ("b",), ("a", "b")]
    start, end = np.array([-3.0, 2.5, 1.0, 12.0]), np.array([40.0, 9.0, 1e3, 11.0])
    index = {lane_id: k for k, lane_id in enumerate(lane_map._ids)}
    seq_start = np.cumsum([0] + [len(s) for s in seqs]).astype(np.int64)
    seq_lanes = np.array([index[lane_id] for s in seqs for lane_id in s], dtype=np.int64)
    lines = sample_sequences(seq_start, seq_lanes, start, end, lane_map._points, lane_map._point_step, lane_map._point_arc,
                             lane_map._point_start, 41)
    for line, seq, lo, hi in zip(lines, seqs, start, end):
        cumlen, x, y = _joined_centerline(lane_map, seq)
        lo, hi = max(0.0, lo), min(float(cumlen[-1]), hi)
        target = np.linspace(lo, max(lo, hi), 41)
        np.testing.assert_array_equal(line, np.stack([np.interp(target, cumlen, x), np.interp(target, cumlen, y)], axis=1))
    assert _joined_centerline(lane_map, ("a", "b")).shape[1] == 4 and _joined_centerline(lane_map, ("a", "c")).shape[1] == 4


def _pair_rows(pairs) -> list[tuple]:
    return list(zip(*(getattr(pairs, f).tolist() for f in maps._PAIR_FIELDS)))


@pytest.fixture(scope="module")
def roundabout_scene(interaction_dir):
    from edge_pred.data.interaction import load_interaction

    return load_interaction(interaction_dir / "tracks" / "DR_USA_Roundabout_FT" / "vehicle_tracks_000.csv")


@pytest.mark.parametrize("tolerance", [0.0, 0.3, np.inf])
@pytest.mark.parametrize("scene_name", ["lankershim_scene", "roundabout_scene"])
def test_start_lanes_on_the_grid_are_the_strtree_queries_on_real_maps(request, scene_name, tolerance):
    """The grid's lanes, in their order, are the two dwithin queries', whichever agents the queries answer
    (all of them at an infinite tolerance, those with a lane within 0.3 m of a radius at 0.3), on NGSIM's
    long lanes and INTERACTION's short lanelets."""
    scene = request.getfixturevalue(scene_name)
    lane_map = scene.lane_map
    xy, heading, _ = _sampled_poses(scene, 2 if scene_name == "lankershim_scene" else 20)
    xy = np.concatenate([xy, xy + np.array([3.0, -2.0]), [[1e12, -1e12]]])  # off the lanes too, and off the grid
    heading = np.concatenate([heading, heading, [0.0]])
    grid = lane_map._start_lanes(xy, heading, tolerance)
    queried = lane_map._queried_start_lanes(xy, heading, np.arange(len(xy)))
    assert len(grid.agent) > len(xy) and _pair_rows(grid) == _pair_rows(queried)


@pytest.mark.parametrize("tolerance", [0.0, 1e-6, 0.3])
@pytest.mark.parametrize("scene_name", ["lankershim_scene", "roundabout_scene"])
def test_passing_over_the_runs_beyond_the_radii_changes_no_start_lane(request, scene_name, tolerance):
    """start_pairs with its boxes against every run of the cell looked at (an infinite reach), bit for bit:
    agents on the lanes, beside them, and on a 0.37 m grid over the map (lanes at every distance)."""
    from edge_pred.kernels.lanes import start_pairs

    lane_map = request.getfixturevalue(scene_name).lane_map
    grid, segments = lane_map._grid, lane_map._segments
    low, high = lane_map._points.min(axis=0), lane_map._points.max(axis=0)
    xs, ys = np.meshgrid(np.arange(low[0], high[0], 1.37), np.arange(low[1], high[1], 1.37))
    on_lanes = np.stack([segments.ax, segments.ay], axis=1)
    xy = np.concatenate([on_lanes, on_lanes + [2.9, -3.1], np.stack([xs.ravel(), ys.ravel()], axis=1)])
    heading = np.random.default_rng(8).uniform(-np.pi, np.pi, len(xy))
    heading[: 2 * len(on_lanes)] = np.tile(segments.heading, 2)
    results = []
    for reach in (maps.WIDE_SEARCH_RADIUS_M + tolerance + maps.BOX_MARGIN_M, np.inf):
        found, uncertain = start_pairs(xy, heading, grid.grid, grid.cell_start, grid.run_lane, grid.run_first, grid.run_stop,
                                       grid.run_box, segments.table, maps._SEARCH_RADII, maps.MAX_HEADING_ERROR, tolerance, reach)
        results.append([a.tobytes() for a in found] + [uncertain.tobytes()])
    assert len(found[0]) > 2 * len(on_lanes) and results[0] == results[1]


def test_the_grid_lists_each_cells_lanes_in_the_strtree_order_its_queries_answer_in(lankershim_scene):
    """The grid's premise: a query answers in one order of the lanes (its full traversal's), whatever its point
    and radius; each cell's runs of segments are in that order, each lane's in segment order, each of at most
    RUN_SEGMENTS segments within its box."""
    lane_map, grid = lankershim_scene.lane_map, lankershim_scene.lane_map._grid
    order = lane_map._tree.query(shapely.box(*shapely.total_bounds(lane_map._tree.geometries)))
    position = np.argsort(order)
    for c in range(len(grid.cell_start) - 1):
        runs = slice(grid.cell_start[c], grid.cell_start[c + 1])
        lane, first, stop = grid.run_lane[runs], grid.run_first[runs], grid.run_stop[runs]
        step = np.diff(position[lane])
        assert (step >= 0).all() and (first[1:][step == 0] >= stop[:-1][step == 0]).all()  # in order
        assert ((lane_map._segments.start[lane] <= first) & (first < stop) & (stop - first <= maps.RUN_SEGMENTS)).all()
        segments = lane_map._segments
        for k in range(grid.cell_start[c], grid.cell_start[c + 1]):
            run = slice(grid.run_first[k], grid.run_stop[k])
            ends = ((segments.ax[run], segments.ay[run]), (segments.ax[run] + segments.abx[run], segments.ay[run] + segments.aby[run]))
            for x, y in ends:
                assert (grid.run_box[0, k] <= x).all() and (x <= grid.run_box[2, k]).all()
                assert (grid.run_box[1, k] <= y).all() and (y <= grid.run_box[3, k]).all()
        assert (stop <= lane_map._segments.start[lane] + lane_map._segments.count[lane]).all()
    xy = lankershim_scene.positions[lankershim_scene.valid][::5]
    for radius in (maps.SEARCH_RADIUS_M, maps.WIDE_SEARCH_RADIUS_M, 50.0):
        which, lanes = lane_map._tree.query(shapely.points(xy), predicate="dwithin", distance=radius)
        for a in np.unique(which):
            assert (np.diff(position[lanes[which == a]]) > 0).all()


def _candidates_kernel_by_kernel(lane_map: LaneMap, xy, heading, speed, max_lanes: int, horizon_s: float) -> list[np.ndarray]:
    """FrameLanes' arrays as candidate_lanes_batch built them before `candidate_rows` ran its kernels in one
    call: each kernel called in turn from numpy, the arrays gathered between them (the reference)."""
    from edge_pred.kernels.lanes import lane_sequences, pair_costs, ranked_candidates, sample_sequences, with_neighbours

    segments = lane_map._segments
    starts = maps._Pairs(*with_neighbours(lane_map._start_lanes(xy, heading).fields(), xy, lane_map._side_start,
                                          lane_map._side, segments.start, segments.count, segments.table))
    ahead = np.fmax(maps.MIN_HORIZON_M, maps.HORIZON_MARGIN * np.maximum(speed, 0.0) * horizon_s)
    heading_error, cost, remaining = pair_costs(starts.fields(), heading, ahead, lane_map._length, maps.OFFSET_SCALE_M,
                                                maps.HEADING_SCALE_RAD)
    pair, seq_start, seq_lanes = lane_sequences(starts.lane, remaining, lane_map._succ_start, lane_map._succ,
                                                lane_map._length, max_lanes)
    arc, owner = starts.arc_length[pair], starts.agent[pair]
    lines = sample_sequences(seq_start, seq_lanes, arc - maps.BACK_M, arc + ahead[owner], lane_map._points,
                             lane_map._point_step, lane_map._point_arc, lane_map._point_start, maps.CANDIDATE_POINTS)
    kept, slot = ranked_candidates(owner, cost[pair], lines, max_lanes, maps.DUPLICATE_MEAN_DISTANCE_M)
    chosen = pair[kept]
    return [owner[kept], slot, lines[kept], starts.lateral_offset[chosen], heading_error[chosen], cost[chosen],
            seq_start[kept], seq_start[kept + 1], seq_lanes]


_FRAME_ARRAYS = ("agent", "slot", "polyline", "lateral_offset", "heading_error", "cost", "lane_start", "lane_stop", "lane_index")


def _on_a_radius(lane_map: LaneMap) -> tuple[np.ndarray, np.ndarray]:
    """Poses SEARCH_RADIUS_M left of the middle of long segments, along them: agents the lane grid leaves to
    the STRtree's queries (`start_pairs`' uncertain agents)."""
    segments = lane_map._segments
    long = np.flatnonzero(segments.length > 2.0)[::50]
    normal = np.stack([-segments.aby[long], segments.abx[long]], axis=1) / segments.length[long, None]
    middle = np.stack([segments.ax[long] + segments.abx[long] / 2, segments.ay[long] + segments.aby[long] / 2], axis=1)
    return middle + maps.SEARCH_RADIUS_M * normal, segments.heading[long]


def _left_to_the_strtree(lane_map: LaneMap, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """The agents whose start lanes `start_pairs` leaves to the STRtree's queries at the lookup's tolerance."""
    from edge_pred.kernels.lanes import start_pairs

    grid = lane_map._grid
    reach = maps.WIDE_SEARCH_RADIUS_M + maps.GEOS_TOLERANCE_M + maps.BOX_MARGIN_M
    return start_pairs(xy, heading, grid.grid, grid.cell_start, grid.run_lane, grid.run_first, grid.run_stop, grid.run_box,
                       lane_map._segments.table, maps._SEARCH_RADII, maps.MAX_HEADING_ERROR, maps.GEOS_TOLERANCE_M, reach)[1]


@pytest.mark.parametrize("case", ["frames", "no agent", "one agent", "bad poses", "no lane", "on a radius"])
def test_the_candidates_in_one_kernel_call_are_the_kernels_called_one_by_one(lankershim_scene, case):
    """candidate_rows (with_neighbours to ranked_candidates in one call) against those kernels called in turn,
    every array bit for bit: real NGSIM frames at two horizons and max_lanes, no agent, one agent, NaN
    and infinite headings and speeds, agents far from every lane, agents whose start lanes the STRtree decides."""
    scene = lankershim_scene
    frames = []
    for t in range(0, scene.num_steps, 40) if case == "frames" else [60]:
        present = np.flatnonzero(scene.valid[:, t])
        frames.append((scene.positions[present, t], scene.headings[present, t],
                       np.linalg.norm(scene.velocities[present, t], axis=1)))
    xy, heading, speed = frames[0]
    if case == "no agent":
        frames = [(xy[:0], heading[:0], speed[:0])]
    elif case == "one agent":
        frames = [(xy[:1], heading[:1], speed[:1])]
    elif case == "bad poses":
        heading, speed = heading.copy(), speed.copy()
        heading[::3], heading[1::7], speed[::2], speed[1::5] = np.nan, np.inf, np.nan, np.inf
        frames = [(xy, heading, speed)]
    elif case == "no lane":
        frames = [(xy + 1e4, heading, speed)]
    elif case == "on a radius":
        xy_r, heading_r = _on_a_radius(scene.lane_map)
        frames = [(np.concatenate([xy, xy_r]), np.concatenate([heading, heading_r]), np.concatenate([speed, speed[: len(xy_r)]]))]
        assert len(_left_to_the_strtree(scene.lane_map, xy_r, heading_r)) > 0
    for xy, heading, speed in frames:
        for max_lanes, horizon_s in ((8, 3.0), (3, 6.0)):
            batch = scene.lane_map.candidate_lanes_batch(xy, heading, speed, max_lanes, horizon_s)
            reference = _candidates_kernel_by_kernel(scene.lane_map, xy, heading, speed, max_lanes, horizon_s)
            assert batch.num_agents == len(xy) and (case != "frames" or len(batch.agent) > 2 * len(xy))
            for name, expected in zip(_FRAME_ARRAYS, reference):
                ours = getattr(batch, name)
                assert ours.dtype == expected.dtype and ours.shape == expected.shape and ours.tobytes() == expected.tobytes(), name
            assert (case != "no lane" and case != "no agent") or len(batch.agent) == 0
