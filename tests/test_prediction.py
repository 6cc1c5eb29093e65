import numpy as np

from edge_pred.kernels.modes import MAX_PLAN_MODES, mode_plan
from edge_pred.kernels.map_frame import map_frame_hypotheses, map_frame_modes
from edge_pred.prediction import Hypotheses, HypothesisModes, SelectedModes, normal_pairs, plan_modes, select_modes
from tests.helpers import libm_cos_sin


def _hypotheses(probs: list[float]):
    h = len(probs)
    mu = np.zeros((1, h, 30, 2), dtype=np.float32)
    mu[0, :, :, 0] = np.arange(h)[:, None] + 1.0  # hypothesis h drives at x = h + 1
    sigma = np.ones((1, h, 30, 3), dtype=np.float32)
    sigma[..., 2] = 0.0
    return mu, sigma, np.array([probs], dtype=np.float32), np.arange(h)[None].astype(np.int64)


def test_top_k_is_sorted_by_probability_and_sums_to_one():
    mu, sigma, prob, lanes = _hypotheses([0.1, 0.5, 0.05, 0.2, 0.1, 0.03, 0.02])
    out = select_modes(mu, sigma, prob, lanes, k=3)
    assert out.lane_index[0].tolist() == [1, 3, 0]  # ties keep hypothesis order
    assert np.all(np.diff(out.prob[0]) <= 0) and np.isclose(out.prob[0].sum(), 1.0)
    assert np.allclose(out.xy[0, 0, :, 0], 2.0)


def test_missing_modes_are_drawn_from_the_gaussians_reproducibly():
    mu, sigma, prob, lanes = _hypotheses([0.7, 0.3, 0.0])  # the third hypothesis is padding
    out = select_modes(mu, sigma, prob, lanes, k=6, seed=3)
    again = select_modes(mu, sigma, prob, lanes, k=6, seed=3)
    assert np.array_equal(out.xy, again.xy)
    assert set(out.lane_index[0].tolist()) == {0, 1}
    assert np.isclose(out.prob[0].sum(), 1.0)
    assert np.isclose(out.prob[0][out.lane_index[0] == 0].sum(), 0.7, atol=1e-5)
    drawn = out.xy[0][~np.isin(out.xy[0, :, 0, 0], [1.0, 2.0])]
    assert len(drawn) == 4 and np.all(np.abs(drawn[:, :, 1]) < 6.0)  # within 6 sigma


def _reference_select_modes(mu, sigma, prob, lane_index, k, seed):
    """select_modes as it was before its vectorisation (one agent and one mode at a time)."""
    count, hyps = prob.shape
    rng = np.random.default_rng(seed)
    order = np.argsort(-prob, axis=1, kind="stable")
    xy = np.zeros((count, k) + mu.shape[2:], dtype=np.float32)
    out_sigma = np.zeros((count, k) + sigma.shape[2:], dtype=np.float32)
    out_prob = np.zeros((count, k), dtype=np.float32)
    out_lane = np.full((count, k), -1, dtype=np.int64)
    for a in range(count):
        valid = [h for h in order[a] if prob[a, h] > 0.0] or [int(order[a, 0])]
        chosen = valid[:k]
        sources = [chosen[i % len(chosen)] for i in range(k)]
        shares = np.bincount(sources, minlength=hyps)
        for m, h in enumerate(sources):
            if m >= len(chosen):
                z = rng.standard_normal(2)
                sx, sy, rho = sigma[a, h, :, 0], sigma[a, h, :, 1], sigma[a, h, :, 2]
                dy = sy * (rho * z[0] + np.sqrt(np.clip(1.0 - rho**2, 0.0, 1.0)) * z[1])
                xy[a, m] = mu[a, h] + np.stack([sx * z[0], dy], axis=-1)
            else:
                xy[a, m] = mu[a, h]
            out_sigma[a, m] = sigma[a, h]
            out_prob[a, m] = max(float(prob[a, h]), 1e-6) / shares[h]
            out_lane[a, m] = lane_index[a, h]
        out_prob[a] /= out_prob[a].sum()
    resort = np.argsort(-out_prob, axis=1, kind="stable")
    take = lambda arr: np.take_along_axis(arr, resort.reshape(resort.shape + (1,) * (arr.ndim - 2)), axis=1)
    return take(xy), take(out_sigma), take(out_prob), take(out_lane)


def _random_hypotheses(rng: np.random.Generator, agents: int, hyps: int, dtype):
    """Random outputs of a network: some hypotheses padded (prob 0), some agents with none, tied probabilities."""
    mu = (rng.standard_normal((agents, hyps, 30, 2)) * 20).astype(dtype)
    sigma = np.abs(rng.standard_normal((agents, hyps, 30, 3))).astype(dtype)
    sigma[..., 2] = rng.uniform(-1.2, 1.2, (agents, hyps, 30))  # |rho| > 1 is clipped in the draw
    prob = rng.choice([0.0, 0.0, 1e-7, 0.05, 0.1, 0.25], size=(agents, hyps)) * rng.choice([1.0, rng.random()], size=(agents, 1))
    prob[rng.random(agents) < 0.1] = 0.0
    lane_index = rng.integers(-1, 8, (agents, hyps))
    return mu, sigma, prob.astype(np.float32), lane_index


def test_select_modes_equals_its_per_agent_reference_bit_for_bit():
    rng = np.random.default_rng(11)
    for trial in range(60):
        agents, hyps, k = int(rng.integers(0, 40)), int(rng.integers(1, 60)), int(rng.integers(1, 9))
        dtype = np.float32 if trial % 3 else np.float64
        mu, sigma, prob, lane_index = _random_hypotheses(rng, agents, hyps, dtype)
        out = select_modes(mu, sigma, prob, lane_index, k=k, seed=trial)
        expected = _reference_select_modes(mu, sigma, prob, lane_index, k, trial)
        for got, want in zip((out.xy, out.sigma, out.prob, out.lane_index), expected):
            assert got.dtype == want.dtype and got.shape == want.shape
            assert np.array_equal(got, want), f"trial {trial}: agents {agents}, hypotheses {hyps}, k {k}"


def test_select_modes_of_no_agent_and_of_one_hypothesis_are_empty_and_that_hypothesis():
    rng = np.random.default_rng(12)
    for agents, hyps in ((0, 6), (1, 1), (3, 1)):
        mu, sigma, prob, lane_index = _random_hypotheses(rng, agents, hyps, np.float32)
        out = select_modes(mu, sigma, prob, lane_index, k=6, seed=1)
        expected = _reference_select_modes(mu, sigma, prob, lane_index, 6, 1)
        assert out.xy.shape == (agents, 6, 30, 2) and out.sigma.shape == (agents, 6, 30, 3)
        for got, want in zip((out.xy, out.sigma, out.prob, out.lane_index), expected):
            assert got.dtype == want.dtype and np.array_equal(got, want)


def _numpy_plan(prob, k):
    """The vectorised index plan that `edge_pred.kernels.modes.mode_plan` replaced: (source, prob, drawn order)."""
    order = np.argsort(-prob, axis=1, kind="stable")
    kept = np.clip((prob > 0.0).sum(axis=1), 1, k)[:, None]
    mode = np.arange(k)[None]
    slot = mode % kept
    source = np.take_along_axis(order, slot, axis=1)
    shares = (k - slot + kept - 1) // kept
    rows = np.arange(prob.shape[0])[:, None]
    draw = np.full(source.shape, -1, dtype=np.int64)
    draw[mode >= kept] = np.arange(int((mode >= kept).sum()))
    out_prob = (np.maximum(prob[rows, source].astype(np.float64), 1e-6) / shares).astype(np.float32)
    out_prob /= out_prob.sum(axis=1, keepdims=True)
    resort = np.argsort(-out_prob, axis=1, kind="stable")
    return source[rows, resort], out_prob[rows, resort], draw[rows, resort]


def test_the_compiled_mode_plan_is_the_numpy_plan_bit_for_bit():
    """Drawn modes, agents with fewer hypotheses than k, ties, NaN and the pairwise float32 sum (k >= 8)."""
    rng = np.random.default_rng(5)
    for trial in range(80):
        agents, hyps = int(rng.integers(0, 30)), int(rng.integers(1, 20))
        k = int(rng.choice([1, 2, 3, 5, 6, 7, 8, 9, 16, 17, 40, MAX_PLAN_MODES]))
        prob = _random_hypotheses(rng, agents, hyps, np.float32)[2]
        if trial % 4 == 0 and agents:
            prob[0, 0] = np.nan
        source, out_prob, draw, drawn = mode_plan(prob.astype(np.float64), k)
        expected = _numpy_plan(prob, k)
        for got, want in zip((source, out_prob, draw), expected):
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), f"trial {trial}: k {k}, hypotheses {hyps}"
        assert drawn == int((draw >= 0).sum())


def test_plan_modes_draws_only_where_an_agent_has_fewer_hypotheses_than_k():
    prob = np.array([[0.5, 0.3, 0.2], [0.6, 0.4, 0.0]], dtype=np.float32)
    plan = plan_modes(prob, k=3, seed=1)
    assert plan.draw[0].tolist() == [-1, -1, -1] and sorted(plan.draw[1].tolist()) == [-1, -1, 0]
    assert np.array_equal(plan.z, np.random.default_rng(1).standard_normal((1, 2)))
    assert len(plan_modes(prob[:1], k=3).z) == 0


def test_the_modes_read_through_mode_paths_are_the_prediction_s_paths_with_or_without_drawn_modes():
    rng = np.random.default_rng(13)
    kept = draws = 0
    for trial in range(30):
        mu, sigma, prob, lane_index = _random_hypotheses(rng, int(rng.integers(1, 20)), int(rng.integers(1, 14)), np.float32)
        out = select_modes(mu, sigma, prob, lane_index, k=3, seed=trial)
        paths = out.mode_paths()
        pick = paths.source[:, :, None, None]
        assert np.array_equal(np.take_along_axis(paths.xy, pick, axis=1), out.xy)
        assert np.array_equal(np.take_along_axis(paths.sigma, pick, axis=1), out.sigma)
        kept, draws = kept + isinstance(out, SelectedModes), draws + (not isinstance(out, SelectedModes))
    assert kept and draws  # the modes left in the hypotheses, and those gathered for their draws


def test_normal_pairs_are_the_generator_s_first_draws_whatever_was_asked_before():
    for seed in (0, 7):
        for count in (0, 1, 5, 64, 65, 300, 2):
            pairs = normal_pairs(seed, count)
            assert len(pairs) >= count and not pairs.flags.writeable
            assert np.array_equal(pairs[:count], np.random.default_rng(seed).standard_normal((count, 2)))


def _map_frame_of(prediction, rows, origin, yaw, first_lane, names):
    paths = prediction.mode_paths()
    return map_frame_modes(paths.xy, paths.sigma, paths.source, paths.lane_index, prediction.prob, rows, origin, *libm_cos_sin(yaw),
                           first_lane, names, 1000.0, 1e6)


def test_map_frame_hypotheses_are_the_selected_modes_mapped_bit_for_bit_drawn_modes_included():
    """The one pass from the network's outputs against select_modes then map_frame_modes, on random hypotheses
    (padded ones, agents with fewer than k, |rho| > 1 in the draws, NaN Gaussians) and rows of some agents."""
    rng = np.random.default_rng(21)
    draws = 0
    for trial in range(40):
        agents, hyps, k = int(rng.integers(0, 30)), int(rng.integers(1, 14)), int(rng.choice([1, 3, 6, 9]))
        mu, sigma, prob, lane_index = _random_hypotheses(rng, agents, hyps, np.float32)
        if agents:
            sigma[0, 0, 3] = np.nan
        rows = rng.integers(0, agents, int(rng.integers(0, agents + 1))) if agents else np.zeros(0, dtype=np.int64)
        origin, yaw = rng.uniform(-5e5, 5e5, (agents, 2)), rng.uniform(-np.pi, np.pi, agents)
        first_lane = rng.integers(-1, 12, (agents, 6))
        expected = _map_frame_of(select_modes(mu, sigma, prob, lane_index, k=k, seed=trial), rows, origin, yaw, first_lane, 12)
        ours = map_frame_hypotheses(mu, sigma, prob, lane_index, k, normal_pairs(trial, agents * (k - 1)), rows, origin, yaw,
                                    first_lane, 12, 1000.0, 1e6)
        for got, want in zip(ours, expected):
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), f"trial {trial}"
        draws += plan_modes(prob, k).draw[rows].max(initial=-1) >= 0
    assert draws > 10


def test_hypothesis_modes_read_as_select_modes_of_their_hypotheses():
    rng = np.random.default_rng(22)
    mu, sigma, prob, lane_index = _random_hypotheses(rng, 12, 8, np.float32)
    lazy = HypothesisModes(Hypotheses(mu, sigma, prob, lane_index, k=6, seed=4), model_cpu_ms=1.5)
    eager = select_modes(mu, sigma, prob, lane_index, k=6, seed=4)
    for name in ("xy", "sigma", "prob", "lane_index"):
        assert np.array_equal(getattr(lazy, name), getattr(eager, name))
    assert lazy.num_modes == 6 and lazy.model_cpu_ms == 1.5
