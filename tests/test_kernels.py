"""The compiled loops of edge_pred.kernels (lanes, agents, paths, tracks) against the numpy expressions they replaced, bit for bit.

(The lane lookup's kernels are checked through `tests/test_maps.py`'s per-lane references.)
"""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from edge_pred.kernels.agents import agent_frame_history, nearest_within, neighbour_poses, observed_at_least
from edge_pred.kernels.compile import compiled
from edge_pred.kernels.modes import gather_modes
from edge_pred.kernels.map_frame import map_frame_modes
from edge_pred.kernels.paths import objects_json
from edge_pred.kernels.tracks import gather_window
from tests.helpers import brute_force_nearest


def _numpy_history(positions, velocities, valid, origin, yaw):
    """to_agent_frame of np.nan_to_num'd positions and velocities, valid steps moved first (stable argsort)."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]

    def rotate(d):
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)

    valid = valid & np.isfinite(positions).all(-1)
    order = np.argsort(~valid, axis=1, kind="stable")[..., None]
    pack = lambda v: np.take_along_axis(np.where(valid[..., None], v, 0.0), order, axis=1).astype(np.float32)
    local_pos = rotate(np.nan_to_num(positions) - origin[:, None])
    local_vel = rotate(np.nan_to_num(velocities) - np.zeros((len(yaw), 1, 2)))
    return pack(local_pos), pack(local_vel), valid.sum(axis=1)


def test_agent_frame_histories_are_the_numpy_expressions_bit_for_bit():
    rng = np.random.default_rng(1)
    positions = rng.normal(1e5, 50.0, (12, 20, 2))
    velocities = rng.normal(0.0, 10.0, (12, 20, 2))
    valid = rng.random((12, 20)) > 0.3
    valid[:, -1] = True
    positions[3, 4] = np.nan  # a marked-valid step without a position is left out
    velocities[2, 5:9, 0] = [np.nan, np.inf, -np.inf, 1e308]
    origin, yaw = positions[:, -1].copy(), rng.uniform(-np.pi, np.pi, 12)
    hist_pos, hist_vel = (np.full((12, 20, 2), 7.0, dtype=np.float32) for _ in range(2))
    hist_len = np.zeros(12, dtype=np.int64)
    with np.errstate(over="ignore"):
        agent_frame_history(positions, velocities, valid, np.arange(12), origin, np.cos(yaw), np.sin(yaw),
                            hist_pos, hist_vel, hist_len)
        expected = _numpy_history(positions, velocities, valid, origin, yaw)
    for ours, reference in zip((hist_pos, hist_vel, hist_len), expected):
        assert ours.tobytes() == reference.tobytes()
    state = np.zeros((12, 20, 7))  # as the track table holds them: positions and velocities are strided views
    state[..., 0:2], state[..., 3:5] = positions, velocities
    strided = [np.zeros_like(hist_pos), np.zeros_like(hist_vel), np.zeros_like(hist_len)]
    with np.errstate(over="ignore"):
        agent_frame_history(state[..., 0:2], state[..., 3:5], valid, np.arange(12), origin, np.cos(yaw), np.sin(yaw), *strided)
    for ours, reference in zip(strided, expected):
        assert ours.tobytes() == reference.tobytes()
    rows = np.array([5, 0, 11, 5, 3])  # some rows, one twice, read in place: as the rows gathered first
    some = [np.zeros((5, 20, 2), dtype=np.float32), np.zeros((5, 20, 2), dtype=np.float32), np.zeros(5, dtype=np.int64)]
    with np.errstate(over="ignore"):
        agent_frame_history(state[..., 0:2], state[..., 3:5], valid, rows, origin[rows], np.cos(yaw[rows]), np.sin(yaw[rows]),
                            *some)
        gathered = _numpy_history(positions[rows], velocities[rows], valid[rows], origin[rows], yaw[rows])
    for ours, reference in zip(some, gathered):
        assert ours.tobytes() == reference.tobytes()


def test_the_last_poses_speeds_are_the_norm_of_the_nan_to_num_velocity_bit_for_bit():
    from edge_pred.kernels.lanes import last_poses

    rng = np.random.default_rng(2)
    velocities = rng.normal(0.0, 10.0, (9, 20, 2))
    velocities[:6, -1] = [[np.nan, 3.0], [np.inf, 0.0], [-np.inf, np.nan], [1e200, 1e200], [0.0, -0.0], [3.0, 4.0]]
    positions, headings = np.zeros_like(velocities), np.zeros(velocities.shape[:2])
    rows = np.array([8, 0, 1, 2, 3, 4, 5, 0], dtype=np.int64)
    with np.errstate(over="ignore"):
        reference = np.linalg.norm(np.nan_to_num(velocities[:, -1]), axis=1)[rows]
    assert last_poses(positions, velocities, headings, rows)[2].tobytes() == reference.tobytes()
    assert last_poses(positions, velocities, headings, rows[:0])[2].shape == (0,)


@pytest.mark.parametrize("agents", [0, 1, 2, 3, 12, 17, 40, 256])
def test_nearest_within_is_the_brute_force_search_with_ties_in_index_order(agents):
    rng = np.random.default_rng(agents)
    xy = np.round(rng.uniform(-60.0, 60.0, (agents, 2)) / 5.0) * 5.0  # a 5 m grid: many equal distances
    xy[: agents // 4] = np.round(rng.uniform(-10.0, 10.0, (agents // 4, 2)))  # a crowd: more than 16 within 50 m
    xy[agents // 4 : agents // 3] += 1e5  # a group of its own far away
    if agents > 3:
        xy[1], xy[2] = xy[0], [xy[0, 0] + 50.0, xy[0, 1]]  # the same place; exactly at the radius
        xy[3, 0] = np.nan
    for count in {min(c, agents) for c in (16, max(agents - 1, 0), 4, 1)}:
        for points in (xy, xy[:, ::-1].copy(), xy * [1.0, 20.0]):  # scanned by x, by y (wider), by y
            idx, mask = nearest_within(points, count, 50.0)
            _, ref_idx, ref_mask = brute_force_nearest(points, count, 50.0)
            assert np.array_equal(idx, ref_idx) and np.array_equal(mask, ref_mask), count
    if agents > 3:
        assert 0 < mask.sum() < mask.size and mask[0, 0] and idx[0, 0] == 1 and not mask[3].any()


def test_nearest_within_misses_no_neighbour_at_the_limits_of_floating_point():
    xy = np.array([[0.0, 0.0], [50.0, 0.0], [np.nextafter(50.0, 60.0), 0.0], [-50.0, 1e-9], [1e308, 0.0], [-1e308, 0.0]])
    idx, mask = nearest_within(xy, 5, 50.0)
    assert idx[0].tolist() == [1, 3, 0, 0, 0] and mask[0].tolist() == [True, True, False, False, False]
    assert not mask[4:].any()
    crowd = np.zeros((18, 2))
    crowd[0, 0] = 1e-170  # its dx * dx underflows to 0: at distance 0 from each of the 17 others, as they are
    assert np.array_equal(nearest_within(crowd, 16, 50.0)[0], brute_force_nearest(crowd, 16, 50.0)[1])


def test_nearest_within_passes_over_no_neighbour_a_few_ulp_within_the_radius_or_the_farthest_kept():
    """The squared-distance test before the square root: others at the radius and at the full slots' farthest
    kept distance, and a few ulp either side of them, in every direction, as the brute-force search has them."""
    rng = np.random.default_rng(11)
    for _ in range(100):
        centre = rng.normal(0.0, 1e4, 2)
        angle = rng.uniform(0.0, 2 * np.pi, 40)
        reach = np.where(np.arange(40) < 20, 50.0, 30.0) * (1.0 + rng.integers(-4, 5, 40) * 2.0**-52)
        xy = np.concatenate([[centre], centre + np.stack([reach * np.cos(angle), reach * np.sin(angle)], axis=1)])
        for count in (5, 20, 40):
            idx, mask = nearest_within(xy, count, 50.0)
            _, ref_idx, ref_mask = brute_force_nearest(xy, count, 50.0)
            assert np.array_equal(idx, ref_idx) and np.array_equal(mask, ref_mask), count


def _map_frame_modes(xy, sigma, source, rows, origin, yaw, prob=None, lane_index=None, first_lane=None, names=0):
    """map_frame_modes of the given rows, origin (R, 2) and yaw (R,) those rows'; no lanes and zero
    probabilities unless given."""
    agents, hyps = xy.shape[:2]
    full_origin, full_yaw = np.zeros((agents, 2)), np.zeros(agents)
    full_origin[rows], full_yaw[rows] = origin, yaw
    prob = np.zeros(source.shape, dtype=np.float32) if prob is None else prob
    lane_index = np.full((agents, hyps), -1) if lane_index is None else lane_index
    first_lane = np.full((agents, 1), -1) if first_lane is None else first_lane
    return map_frame_modes(xy, sigma, source, lane_index, prob, rows, full_origin, np.cos(full_yaw), np.sin(full_yaw), first_lane,
                           names, 1000.0, 1e6)


def _map_frame(xy, sigma, rows, origin, yaw):
    """Every path of each row, in its order."""
    source = np.broadcast_to(np.arange(xy.shape[1]), xy.shape[:2]).copy()
    return _map_frame_modes(xy, sigma, source, rows, origin, yaw)[:2]


def test_rotating_a_gaussian_by_a_quarter_turn_swaps_its_axes_and_moves_the_path_to_the_origin():
    xy, sigma = np.array([[[[1.0, 0.0]]]], dtype=np.float32), np.array([[[[2.0, 0.5, 0.3]]]], dtype=np.float32)
    map_xy, map_sigma = _map_frame(xy, sigma, np.array([0]), np.array([[10.0, 20.0]]), np.array([np.pi / 2]))
    np.testing.assert_allclose(map_xy[0, 0, 0], [10.0, 21.0], atol=1e-9)
    np.testing.assert_allclose(map_sigma[0, 0, 0], [0.5, 2.0, -0.3], atol=1e-6)


def _numpy_map_frame(xy, sigma, rows, origin, yaw):
    """The numpy expressions the kernel replaced (from_agent_frame, the covariance rotation, np.round)."""
    c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    x, y = xy[rows, ..., 0].astype(np.float64), xy[rows, ..., 1].astype(np.float64)
    map_xy = np.stack([c * x - s * y, s * x + c * y], axis=-1) + origin[:, None, None]
    sx, sy, rho = (sigma[rows, ..., k].astype(np.float64) for k in range(3))
    cxx, cyy, cxy = sx**2, sy**2, rho * sx * sy
    mxx = c * c * cxx - 2 * c * s * cxy + s * s * cyy
    myy = s * s * cxx + 2 * c * s * cxy + c * c * cyy
    mxy = c * s * (cxx - cyy) + (c * c - s * s) * cxy
    msx, msy = np.sqrt(np.maximum(mxx, 0.0)), np.sqrt(np.maximum(myy, 0.0))
    mrho = np.where(msx * msy > 1e-12, mxy / np.maximum(msx * msy, 1e-12), 0.0)
    return np.round(map_xy, 3), np.round(np.stack([msx, msy, np.clip(mrho, -1.0, 1.0)], axis=-1), 3)


def test_map_frame_modes_are_the_numpy_expressions_bit_for_bit():
    rng = np.random.default_rng(3)
    xy = rng.normal(0.0, 30.0, (9, 6, 30, 2)).astype(np.float32)
    sigma = np.concatenate([rng.uniform(0.0, 3.0, (9, 6, 30, 2)), rng.uniform(-1.0, 1.0, (9, 6, 30, 1))], axis=-1).astype(np.float32)
    sigma[0, 0, :5, :2] = 0.0  # degenerate Gaussians: rho becomes 0
    rows = np.array([4, 0, 8, 2])
    origin, yaw = rng.uniform(-5e5, 5e5, (4, 2)), rng.uniform(-np.pi, np.pi, 4)
    sigma[1, 2, 7] = np.nan  # NaN stays NaN
    for ours, reference in zip(_map_frame(xy, sigma, rows, origin, yaw), _numpy_map_frame(xy, sigma, rows, origin, yaw)):
        assert ours.tobytes() == reference.tobytes()
    none = _map_frame(xy, sigma, rows[:0], origin[:0], yaw[:0])
    assert none[0].shape == (0, 6, 30, 2) and none[1].shape == (0, 6, 30, 3)


def test_map_frame_modes_read_each_mode_in_the_hypothesis_it_repeats_as_from_the_gathered_modes():
    rng = np.random.default_rng(4)
    xy = rng.normal(0.0, 30.0, (9, 12, 30, 2)).astype(np.float32)
    sigma = np.concatenate([rng.uniform(0.0, 3.0, (9, 12, 30, 2)), rng.uniform(-1.0, 1.0, (9, 12, 30, 1))], axis=-1).astype(np.float32)
    source = np.stack([rng.permutation(12)[:6] for _ in range(9)])
    source[2] = 5  # a hypothesis repeated by every mode
    rows = np.array([4, 0, 8, 2])
    origin, yaw = rng.uniform(-5e5, 5e5, (4, 2)), rng.uniform(-np.pi, np.pi, 4)
    gathered = gather_modes(xy, sigma, source)
    ours = _map_frame_modes(xy, sigma, source, rows, origin, yaw)[:2]
    for path, reference in zip(ours, _map_frame(*gathered, rows, origin, yaw)):
        assert path.shape == (4, 6, 30, path.shape[-1]) and path.tobytes() == reference.tobytes()


def test_map_frame_modes_number_the_lanes_the_modes_follow_in_order_of_first_appearance():
    rng = np.random.default_rng(6)
    first_lane = rng.integers(-1, 40, (30, 5))  # agents' candidates' first lanes, of 40 names
    first_lane[3] = -1  # an agent without a candidate
    lane_index = rng.integers(-1, 7, (30, 8))  # each hypothesis's candidate: -1, and 5 and 6 beyond the 5 slots
    source = np.stack([rng.permutation(8)[:6] for _ in range(30)])
    xy, sigma = np.zeros((30, 8, 2, 2), dtype=np.float32), np.zeros((30, 8, 2, 3), dtype=np.float32)
    rows = np.array([3, 0, 29, 7, 7, 12])
    index, used = _map_frame_modes(xy, sigma, source, rows, np.zeros((6, 2)), np.zeros(6), lane_index=lane_index,
                                   first_lane=first_lane, names=40)[3:]
    slots = np.take_along_axis(lane_index, source, axis=1)[rows]
    followed = (slots >= 0) & (slots < 5)
    lane = np.where(followed, first_lane[rows[:, None], np.where(followed, slots, 0)], -1)
    assert np.array_equal(np.where(index >= 0, used[index], -1), lane)
    assert used.tolist() == list(dict.fromkeys(lane[lane >= 0].tolist()))  # each once, as first met
    none, unused = _map_frame_modes(xy, sigma, source, rows[:0], np.zeros((0, 2)), np.zeros(0), lane_index=lane_index,
                                    first_lane=first_lane, names=40)[3:]
    assert none.shape == (0, 6) and len(unused) == 0


def test_map_frame_modes_round_the_probabilities_as_np_round():
    rng = np.random.default_rng(7)
    prob = rng.random((20, 6)).astype(np.float32)
    prob[0, :3] = [0.0, 1.0, 5e-7]
    xy, sigma = np.zeros((20, 6, 2, 2), dtype=np.float32), np.zeros((20, 6, 2, 3), dtype=np.float32)
    source = np.broadcast_to(np.arange(6), (20, 6)).copy()
    rows = np.array([5, 0, 19])
    ours = _map_frame_modes(xy, sigma, source, rows, np.zeros((3, 2)), np.zeros(3), prob=prob)[2]
    assert ours.tobytes() == np.round(prob[rows].astype(np.float64), 6).tobytes()


def test_a_kernel_numba_cannot_cache_is_compiled_without_the_cache():
    """As in a read-only install with no home: numba finds nowhere to write its cache (here: a function with
    no source file), and the kernel must still be compiled instead of failing the import."""
    namespace: dict = {}
    exec("def twice(x):\n    return 2.0 * x\n", namespace)
    assert compiled("float64(float64)")(namespace["twice"])(3.5) == 7.0


def _strings(strings: list[str]) -> np.ndarray:
    return np.frombuffer(orjson.dumps(strings), dtype=np.uint8)


def _object_texts(ids: list[str], fallback: bool, prob: np.ndarray, lanes: list[list[str | None]], xy: np.ndarray,
                  sigma: np.ndarray, decimals: int = 3) -> list[bytes]:
    """objects_json of objects given as arrays (xy (R, H, T, 2), sigma (R, H, T, 3)), one text per object."""
    names = sorted({lane for row in lanes for lane in row if lane is not None})
    index = np.array([[names.index(lane) if lane is not None else -1 for lane in row] for row in lanes], dtype=np.int64)
    text, ends = objects_json(_strings(ids + names), fallback, prob, 6,
                              index.reshape(prob.shape), xy, sigma, decimals)
    bounds = [0, *ends.tolist()]
    return [text.tobytes()[a:b] for a, b in zip(bounds, bounds[1:])]


def _orjson_object(object_id, fallback, probs, lanes, xy, sigma) -> bytes:
    modes = [{"prob": p, "lane_id": lane, "xy": x, "sigma": s} for p, lane, x, s in zip(probs, lanes, xy, sigma)]
    return orjson.dumps({"id": object_id, "fallback": fallback, "modes": modes}, option=orjson.OPT_SERIALIZE_NUMPY)


def _value_texts(values: np.ndarray, decimals: int) -> list[bytes]:
    """objects_json of one object per m of values (M, T, 3): its xy the first two columns, its sigma all three."""
    xy, sigma = np.ascontiguousarray(values[:, None, :, :2]), np.ascontiguousarray(values[:, None])
    return _object_texts([str(m) for m in range(len(values))], False, np.full((len(values), 1), 0.5), [[None]] * len(values),
                         xy, sigma, decimals)


def _orjson_value_texts(values: np.ndarray) -> list[bytes]:
    return [_orjson_object(str(m), False, [0.5], [None], np.ascontiguousarray(v[None, :, :2]), v[None]) for m, v in enumerate(values)]


@pytest.mark.parametrize("decimals", [3, 5, 0, 1, 2, 4])
def test_values_are_the_text_orjson_writes(decimals):
    rng = np.random.default_rng(decimals)
    values = np.round(rng.normal(size=(200, 30, 3)) * 10.0 ** rng.integers(-decimals, 15 - decimals, (200, 30, 3)), decimals)
    values[0, :4, 0] = [0.0, -0.0, 10.0**-decimals, -(10.0**-decimals)]
    values[1, :3, 1] = [round(1.5, decimals), 12.0, 10.0 ** (15 - decimals) - 10.0**-decimals]  # the last: 15 digits, the most
    values[2, :, 2] = np.round(rng.uniform(-1.0, 1.0, 30), decimals)  # rho, sign and negative zero included
    values[2, 0, 2] = -0.0
    values[3, :, 0] = np.round(rng.uniform(0.0, 1e6, 30) + np.array([512_345.0, 4_123_456.0] * 15), decimals)  # UTM
    widths = 10.0 ** (np.arange(30) % (15 - decimals))  # every whole part's width: 1, 10, ... and 0.9, 9.9, ...
    values[4, :, 0], values[4, :, 1] = widths, np.round(widths - 10.0**-decimals, decimals)
    last = round(1000.0 - 10.0**-decimals, decimals)  # the edges of the whole parts the writer's tables hold
    values[5, :6, 2] = [last, -last, 1000.0, -1000.0, 999.0, -(10.0**-decimals)]
    values = values[np.abs(values).max(axis=(1, 2)) < 10.0 ** (15 - decimals)]  # under MAX_DECIMAL_UNITS
    assert len(values) > 150
    assert _value_texts(values, decimals) == _orjson_value_texts(values)


def test_an_object_with_a_value_that_is_not_a_decimal_gets_no_text_and_the_others_still_do():
    values = np.round(np.random.default_rng(0).normal(size=(7, 30, 3)) * 100, 3)
    for m, bad in enumerate([np.nan, np.inf, -np.inf, 0.0001, 12.3456, 1e12], start=1):
        values[m, 29, 1] = bad
    texts = _value_texts(values, 3)
    assert texts[1:] == [b""] * 6
    assert texts[0] == _orjson_value_texts(values[:1])[0]


def test_paths_of_no_steps_are_the_empty_lists_orjson_writes():
    assert _value_texts(np.zeros((2, 0, 3)), 3) == _orjson_value_texts(np.zeros((2, 0, 3)))


def test_decimals_orjson_would_write_with_an_exponent_get_no_text():
    assert _value_texts(np.full((2, 30, 3), 0.000003), 6) == [b"", b""]


def test_objects_json_is_the_text_orjson_writes_ids_lanes_and_tiny_probabilities_included():
    rng = np.random.default_rng(4)
    count, modes = 9, 6
    prob = np.array([[round(float(p), 6) for p in row] for row in rng.dirichlet(np.ones(modes), count)])
    prob[0, :5] = [0.0, 1.0, 0.000001, 0.000009, 0.00001]  # orjson: 0.0, 1.0, 1e-6, 9e-6, 0.00001
    ids = ["17", 'a "quoted" id', "é", 'a \\ and a \\"', "", *map(str, range(count - 5))]
    lanes = [[None if (r + h) % 3 == 0 else f"lane {r}.{h}" for h in range(modes)] for r in range(count)]
    xy = np.round(rng.normal(size=(count, modes, 30, 2)) * 1e3 + 5e5, 3)
    sigma = np.round(np.abs(rng.normal(size=(count, modes, 30, 3))), 3)
    for fallback in (False, True):
        expected = [_orjson_object(i, fallback, p, lane, x, s) for i, p, lane, x, s in zip(ids, prob.tolist(), lanes, xy, sigma)]
        assert _object_texts(ids, fallback, prob, lanes, xy, sigma) == expected


def test_an_object_objects_json_cannot_write_gets_no_text_and_the_others_still_do():
    rng = np.random.default_rng(5)
    xy, sigma = np.round(rng.normal(size=(4, 2, 30, 2)) * 100, 3), np.round(np.abs(rng.normal(size=(4, 2, 30, 3))), 3)
    prob = np.full((4, 2), 0.5)
    xy[1, 1, 7, 0], sigma[2, 0, 0, 2], prob[3, 1] = np.nan, 0.0001, 0.0000025  # NaN, finer than 1 mm, orjson's 2.5e-6
    lanes = [["a", None]] * 4
    texts = _object_texts(list("wxyz"), False, prob, lanes, xy, sigma)
    assert texts[1:] == [b""] * 3
    assert texts[0] == _orjson_object("w", False, prob[0].tolist(), lanes[0], xy[0], sigma[0])


def test_the_near_duplicate_test_is_the_whole_mean_distances_and_numpys_within_a_few_ulp():
    """The lane lookup's test of the mean distance between two candidates (every 4th of 41 points), which stops
    at the first point that settles it, against the whole sum in turn at thresholds on either side of it and
    of each running sum; the mean in turn is numpy's pairwise mean at 1e-14 relative, not bit for bit."""
    from edge_pred.kernels.lanes import _farther_on_average

    rng = np.random.default_rng(5)
    lines = np.cumsum(rng.normal(0.0, 2.0, (30, 41, 2)), axis=1) + rng.uniform(-1e5, 1e5, (30, 1, 2))
    lines[1] = lines[0]  # equal lines: a mean of 0
    lines[2, 20:] = lines[0, 20:]  # a fork joined: equal from the middle on
    for i, j in [(0, 1), (0, 2), (2, 0)] + rng.integers(0, 30, (200, 2)).tolist():
        running = np.cumsum([math.sqrt(dx * dx + dy * dy) for dx, dy in (lines[i, ::4] - lines[j, ::4]).tolist()]) / 11
        mean = running[-1]
        assert mean == pytest.approx(np.sqrt(((lines[i, ::4] - lines[j, ::4]) ** 2).sum(-1)).mean(), rel=1e-14, abs=1e-12)
        for near in [mean, 0.5, 0.0, *running[::3]]:
            for threshold in (near, np.nextafter(near, -np.inf), np.nextafter(near, np.inf)):
                assert _farther_on_average(lines, i, j, 4, threshold) == (mean > threshold), (i, j, threshold)


def test_neighbour_poses_are_the_numpy_expressions_bit_for_bit():
    rng = np.random.default_rng(3)
    origin, yaw = rng.normal(1e5, 40.0, (30, 2)), rng.uniform(-np.pi, np.pi, 30)
    idx, mask = nearest_within(origin, 12, 50.0)
    rel_yaw = yaw[idx] - yaw[:, None]
    rel = neighbour_poses(origin, np.cos(yaw), np.sin(yaw), idx, mask, np.cos(rel_yaw), np.sin(rel_yaw))
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    d = origin[idx] - origin[:, None]
    reference = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], np.cos(rel_yaw), np.sin(rel_yaw)], axis=-1)
    assert 0 < mask.sum() < mask.size  # some neighbours beyond the radius
    assert rel.tobytes() == np.where(mask[..., None], reference, 0.0).astype(np.float32).tobytes()


def test_agent_frame_lanes_are_each_line_resampled_and_turned_as_numpy_does_bit_for_bit():
    """Each chosen line (zero-length steps and a line of one repeated point among them) resampled as
    `maps.resample_polyline` (np.linspace, np.interp) and moved into its agent's frame as
    `features.to_agent_frame`, in float32, in its agent's slot; the other slots left as they were."""
    from edge_pred.features import to_agent_frame
    from edge_pred.kernels.lanes import agent_frame_lanes
    from edge_pred.maps import resample_polyline

    rng = np.random.default_rng(6)
    lines = np.cumsum(rng.normal(0.0, 2.0, (40, 41, 2)), axis=1) + rng.uniform(-1e5, 1e5, (40, 1, 2))
    lines[3, 5] = lines[3, 4]  # a zero-length step
    lines[7] = lines[7, :1]  # no length at all
    origin, yaw = rng.uniform(-1e5, 1e5, (6, 2)), rng.uniform(-np.pi, np.pi, 6)
    lines = lines[[0, 3, 7, 12, 30, 39, 8]]
    agent, slot = np.array([0, 0, 2, 2, 2, 5, 5], dtype=np.int64), np.array([0, 1, 0, 1, 3, 0, 4], dtype=np.int64)
    lanes, mask = np.full((6, 4, 20, 2), 7.0, dtype=np.float32), np.zeros((6, 4), dtype=bool)
    agent_frame_lanes(lines, agent, slot, origin, np.cos(yaw), np.sin(yaw), lanes, mask)
    for k, (a, j) in enumerate(zip(agent[:-1], slot[:-1])):  # the last one's slot is beyond the 4 there are
        expected = to_agent_frame(resample_polyline(lines[k], 20)[None], origin[a : a + 1], yaw[a : a + 1])[0]
        assert lanes[a, j].tobytes() == expected.astype(np.float32).tobytes(), k
    expected_mask = np.zeros((6, 4), dtype=bool)
    expected_mask[agent[:-1], slot[:-1]] = True
    assert np.array_equal(mask, expected_mask) and (lanes[~expected_mask] == 7.0).all()


def _numpy_window(state, steps, rows, step):
    """The window TrackTable.history took with numpy before `gather_window`: fancy indexing and np.where."""
    wanted = np.arange(step - steps.shape[1] + 1, step + 1)
    slots = wanted % steps.shape[1]
    valid = steps[rows[:, None], slots] == wanted
    return np.where(valid[..., None], state[rows[:, None], slots], np.nan), valid


@pytest.mark.parametrize("step", [0, 3, 19, 20, 57, -5])
def test_gather_window_is_the_numpy_window_bit_for_bit(step):
    rng = np.random.default_rng(step + 10)
    rows_held, window = 9, 20
    state = rng.normal(0.0, 100.0, (rows_held, window, 7))
    state[2, 4, 3:] = [np.nan, np.inf, -0.0, 1e308]
    slot_steps = np.arange(step - window + 1, step + 1)
    steps = np.empty((rows_held, window), dtype=np.int64)
    steps[:, slot_steps % window] = slot_steps  # every slot of its window held ...
    steps[rng.random((rows_held, window)) < 0.3] = -(2**62)  # ... but gaps (empty slots)
    steps[4] = steps[4] - window  # a row whose ring holds the previous window only
    rows = np.array([3, 0, 8, 4, 3], dtype=np.int64)  # any order, a row twice
    planes, headings = np.empty((3, len(rows), window, 2)), np.empty((len(rows), window))
    valid = np.empty((len(rows), window), dtype=bool)
    gather_window(state, steps, rows, step, planes, headings, valid)
    expected, expected_valid = _numpy_window(state, steps, rows, step)
    np.testing.assert_array_equal(valid, expected_valid)
    assert not valid[3].any()
    for ours, columns in zip([*planes, headings], [slice(0, 2), slice(3, 5), slice(5, 7), 2]):  # NaN, -0.0 and inf bits
        np.testing.assert_array_equal(ours.view(np.int64), expected[..., columns].view(np.int64))


def test_observed_at_least_is_numpy_s_count_of_each_row():
    rng = np.random.default_rng(8)
    valid = rng.random((50, 20)) < 0.6
    valid[3], valid[4] = True, False
    for steps in (0, 1, 10, 20, 21):
        assert np.array_equal(observed_at_least(valid, steps), valid.sum(axis=1) >= steps)
    assert observed_at_least(valid[:0], 10).shape == (0,)
