"""The compiled loops of edge_pred.kernels (lanes, agents, paths) against the numpy expressions they replaced, bit for bit.

(The lane lookup's kernels are checked through `tests/test_maps.py`'s per-lane references.)
"""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from edge_pred.kernels.agents import agent_frame_history, nearest_others
from edge_pred.kernels.compile import compiled
from edge_pred.kernels.paths import map_frame_paths, objects_json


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
        agent_frame_history(positions, velocities, valid, origin, np.cos(yaw), np.sin(yaw),
                            hist_pos, hist_vel, hist_len)
        expected = _numpy_history(positions, velocities, valid, origin, yaw)
    for ours, reference in zip((hist_pos, hist_vel, hist_len), expected):
        assert ours.tobytes() == reference.tobytes()


def test_nearest_others_are_a_stable_sort_of_the_distances():
    rng = np.random.default_rng(2)
    xy = np.round(rng.uniform(0.0, 30.0, (40, 2)))  # many equal distances: ties keep index order
    dx, dy = xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1]
    dist = np.sqrt(dx * dx + dy * dy)
    np.fill_diagonal(dist, np.inf)
    expected = np.argsort(dist, axis=1, kind="stable")[:, :16]
    order, nearest = nearest_others(xy, 16)
    assert np.array_equal(order, expected)
    assert nearest.tobytes() == np.take_along_axis(dist, expected, axis=1).tobytes()
    assert not (order == np.arange(40)[:, None]).any()


def _map_frame(xy, sigma, rows, origin, yaw):
    return map_frame_paths(xy, sigma, rows, origin, np.cos(yaw), np.sin(yaw), 1000.0)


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


def test_map_frame_paths_are_the_numpy_expressions_bit_for_bit():
    rng = np.random.default_rng(3)
    xy = rng.normal(0.0, 30.0, (9, 6, 30, 2)).astype(np.float32)
    sigma = np.concatenate([rng.uniform(0.0, 3.0, (9, 6, 30, 2)), rng.uniform(-1.0, 1.0, (9, 6, 30, 1))], axis=-1).astype(np.float32)
    sigma[0, 0, :5, :2] = 0.0  # degenerate Gaussians: rho becomes 0
    rows = np.array([4, 0, 8, 2])
    origin, yaw = rng.uniform(-5e5, 5e5, (4, 2)), rng.uniform(-np.pi, np.pi, 4)
    for ours, reference in zip(_map_frame(xy, sigma, rows, origin, yaw), _numpy_map_frame(xy, sigma, rows, origin, yaw)):
        assert ours.tobytes() == reference.tobytes()


def test_a_kernel_numba_cannot_cache_is_compiled_without_the_cache():
    """As in a read-only install with no home: numba finds nowhere to write its cache (here: a function with
    no source file), and the kernel must still be compiled instead of failing the import."""
    namespace: dict = {}
    exec("def twice(x):\n    return 2.0 * x\n", namespace)
    assert compiled("float64(float64)")(namespace["twice"])(3.5) == 7.0


def _texts(values: np.ndarray, decimals: int, prob: np.ndarray | None = None) -> list[bytes]:
    """objects_json of one object per row of values (M, T, C), its one mode's xy and sigma both values[m]
    (C = 2) or xy zeros and sigma values[m] (C = 3), ids "0", "1", ..., lane "L"; one text per object."""
    count, steps, cols = values.shape
    xy = values[:, None] if cols == 2 else np.zeros((count, 1, steps, 2))
    sigma = values[:, None] if cols == 3 else np.ascontiguousarray(np.concatenate([values, values[..., :1]], axis=-1)[:, None])
    ids = b"".join(orjson.dumps(str(m)) for m in range(count))
    id_ends = np.cumsum([len(orjson.dumps(str(m))) for m in range(count)], dtype=np.int64)
    lanes = np.frombuffer(bytearray(b'"L"' * count), dtype=np.uint8)
    prob = np.ones((count, 1)) if prob is None else prob
    text, ends = objects_json(np.frombuffer(bytearray(ids), dtype=np.uint8), id_ends, False, prob, lanes,
                              np.arange(1, count + 1, dtype=np.int64) * 3, np.ascontiguousarray(xy), sigma, decimals, 6)
    bounds = [0, *ends.tolist()]
    return [text.tobytes()[a:b] for a, b in zip(bounds, bounds[1:])]


def _orjson_texts(values: np.ndarray, prob: np.ndarray | None = None) -> list[bytes]:
    count, steps, cols = values.shape
    prob = np.ones((count, 1)) if prob is None else prob
    texts = []
    for m in range(count):
        xy = values[m] if cols == 2 else np.zeros((steps, 2))
        sigma = values[m] if cols == 3 else np.concatenate([values[m], values[m, :, :1]], axis=-1)
        mode = {"prob": float(prob[m, 0]), "lane_id": "L", "xy": xy, "sigma": sigma}
        texts.append(orjson.dumps({"id": str(m), "fallback": False, "modes": [mode]}, option=orjson.OPT_SERIALIZE_NUMPY))
    return texts


@pytest.mark.parametrize("decimals", [3, 5, 0])
def test_objects_json_is_the_text_orjson_writes(decimals):
    rng = np.random.default_rng(decimals)
    values = np.round(rng.normal(size=(200, 30, 2)) * 10.0 ** rng.integers(-decimals, 15 - decimals, (200, 30, 2)), decimals)
    values[0, :4, 0] = [0.0, -0.0, 10.0**-decimals, -(10.0**-decimals)]
    values[1, :3, 1] = [round(1.5, decimals), 12.0, 10.0 ** (15 - decimals) - 10.0**-decimals]  # the last: 15 digits, the most
    values = values[np.abs(values).max(axis=(1, 2)) < 10.0 ** (15 - decimals)]  # under MAX_DECIMAL_UNITS
    assert len(values) > 150
    assert _texts(values, decimals) == _orjson_texts(values)


def test_probabilities_are_written_as_orjson_writes_them_exponents_included():
    prob = np.array([[0.0], [1.0], [0.5], [0.000001], [0.000009], [0.00001], [0.123456], [0.999999]])
    values = np.round(np.random.default_rng(0).normal(size=(len(prob), 30, 3)), 3)
    assert _texts(values, 3, prob) == _orjson_texts(values, prob)


def test_an_object_with_a_value_that_is_not_a_decimal_gets_no_text_and_the_others_still_do():
    values = np.round(np.random.default_rng(0).normal(size=(7, 30, 2)) * 100, 3)
    for m, bad in enumerate([np.nan, np.inf, -np.inf, 0.0001, 12.3456, 1e12], start=1):
        values[m, 29, 1] = bad
    texts = _texts(values, 3)
    assert texts[1:] == [b""] * 6
    assert texts[0] == _orjson_texts(values[:1])[0]
    assert _texts(values[:1], 3, np.array([[0.0000025]])) == [b""]  # orjson: 2.5e-6


def test_decimals_orjson_would_write_with_an_exponent_get_no_text():
    assert _texts(np.full((2, 30, 2), 0.000003), 6) == [b"", b""]


def test_the_near_duplicate_mean_distance_is_numpys_mean_within_a_few_ulp():
    """The lane lookup's mean distance between two candidates (every 4th of 41 points) sums in turn where
    numpy sums pairwise: equal to numpy's mean at 1e-14 relative, not bit for bit."""
    from edge_pred.kernels.lanes import _mean_distance

    rng = np.random.default_rng(5)
    lines = np.cumsum(rng.normal(0.0, 2.0, (30, 41, 2)), axis=1) + rng.uniform(-1e5, 1e5, (30, 1, 2))
    for i, j in rng.integers(0, 30, (200, 2)):
        reference = np.sqrt(((lines[i, ::4] - lines[j, ::4]) ** 2).sum(-1)).mean()
        assert _mean_distance(lines, i, j, 4) == pytest.approx(reference, rel=1e-14, abs=1e-12)
