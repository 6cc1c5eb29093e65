"""Predictions as every predictor returns them, and the top-K mode selection shared by all of them.

The network (torch or ONNX) returns H hypotheses per agent; `select_modes` keeps the K most probable and,
when an agent has fewer than K, draws the missing modes from the predicted Gaussians of its hypotheses.
This step lives in numpy (not in the ONNX graph) so that torch, ONNX Runtime and the runtime share it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge_pred.contract import MAX_MODES


@dataclass
class Prediction:
    """K modes per agent, agent frame, sorted by probability (descending).

    xy: (A, K, PRED_STEPS, 2) float32 mean positions
    sigma: (A, K, PRED_STEPS, 3) float32 (sigma_x, sigma_y, rho); zeros for predictors without spread
    prob: (A, K) float32, each row sums to 1
    lane_index: (A, K) int64 candidate lane each mode follows, -1 for none
    """

    xy: np.ndarray
    sigma: np.ndarray
    prob: np.ndarray
    lane_index: np.ndarray

    @property
    def num_modes(self) -> int:
        return int(self.prob.shape[1])


def _draw(mu: np.ndarray, sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One path from per-step bivariate Gaussians mu (T, 2), sigma (T, 3), with one shared normal draw."""
    z = rng.standard_normal(2)
    sx, sy, rho = sigma[:, 0], sigma[:, 1], sigma[:, 2]
    dx = sx * z[0]
    dy = sy * (rho * z[0] + np.sqrt(np.clip(1.0 - rho**2, 0.0, 1.0)) * z[1])
    return mu + np.stack([dx, dy], axis=-1)


def select_modes(
    mu: np.ndarray,
    sigma: np.ndarray,
    prob: np.ndarray,
    lane_index: np.ndarray,
    k: int = MAX_MODES,
    seed: int = 0,
) -> Prediction:
    """Top-k hypotheses by probability; missing modes are drawn from the Gaussians.

    mu: (A, H, T, 2); sigma: (A, H, T, 3); prob: (A, H), 0 for padded hypotheses; lane_index: (A, H).
    A drawn mode copies the probability mass of the hypothesis it was drawn from, split evenly between
    that hypothesis and its draws; the probabilities of each agent are renormalised to sum to 1.
    """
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
            drawn = m >= len(chosen)
            xy[a, m] = _draw(mu[a, h], sigma[a, h], rng) if drawn else mu[a, h]
            out_sigma[a, m] = sigma[a, h]
            out_prob[a, m] = max(float(prob[a, h]), 1e-6) / shares[h]
            out_lane[a, m] = lane_index[a, h]
        out_prob[a] /= out_prob[a].sum()
    resort = np.argsort(-out_prob, axis=1, kind="stable")
    take = lambda arr: np.take_along_axis(arr, resort.reshape(resort.shape + (1,) * (arr.ndim - 2)), axis=1)
    return Prediction(xy=take(xy), sigma=take(out_sigma), prob=take(out_prob), lane_index=take(out_lane))
