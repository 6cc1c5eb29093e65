import numpy as np

from edge_pred.prediction import select_modes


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
