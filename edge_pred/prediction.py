"""Predictions as every predictor returns them, the protocol they all follow, and the top-K mode selection
shared by all of them.

The network (torch or ONNX) returns H hypotheses per agent; `select_modes` keeps the K most probable and,
when an agent has fewer than K, draws the missing modes from the predicted Gaussians of its hypotheses.
This step lives in numpy (not in the ONNX graph) so that torch, ONNX Runtime and the runtime share it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from edge_pred.contract import MAX_MODES

if TYPE_CHECKING:
    from edge_pred.features import FeatureBatch


@dataclass
class Prediction:
    """K modes per agent, agent frame, sorted by probability (descending).

    xy: (A, K, PRED_STEPS, 2) float32 mean positions
    sigma: (A, K, PRED_STEPS, 3) float32 (sigma_x, sigma_y, rho); zeros for predictors without spread
    prob: (A, K) float32, each row sums to 1
    lane_index: (A, K) int64 candidate lane each mode follows, -1 for none
    model_cpu_ms: this thread's CPU time in the exported graph's `session.run` (0.0 where no such call made it)
    """

    xy: np.ndarray
    sigma: np.ndarray
    prob: np.ndarray
    lane_index: np.ndarray
    model_cpu_ms: float = 0.0

    @property
    def num_modes(self) -> int:
        return int(self.prob.shape[1])


class Predictor(Protocol):
    """What eval, serve and replay call: the baselines, `TorchPredictor` and `OnnxPredictor` alike."""

    name: str

    def predict(self, features: FeatureBatch) -> Prediction: ...


def _draw(mu: np.ndarray, sigma: np.ndarray, z: np.ndarray) -> np.ndarray:
    """One path per row from per-step bivariate Gaussians mu (D, T, 2), sigma (D, T, 3), each row with its
    own normal pair z (D, 2) shared by all its steps."""
    sx, sy, rho = sigma[..., 0], sigma[..., 1], sigma[..., 2]
    z0, z1 = z[:, 0:1], z[:, 1:2]
    dx = sx * z0
    dy = sy * (rho * z0 + np.sqrt(np.clip(1.0 - rho**2, 0.0, 1.0)) * z1)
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
    The n = min(k, hypotheses with prob > 0) most probable (at least one) are kept; modes n..k-1 repeat
    them in turn, each drawn from the Gaussians of the hypothesis it repeats (one normal pair per drawn
    mode, in agent then mode order, from a generator seeded with `seed`). A hypothesis's probability is
    split evenly between its modes (floored at 1e-6); each agent's probabilities are renormalised to sum to 1.
    """
    order = np.argsort(-prob, axis=1, kind="stable")  # hypotheses with prob > 0 first: they are a prefix
    kept = np.clip((prob > 0.0).sum(axis=1), 1, k)[:, None]  # (A, 1)
    mode = np.arange(k)[None]
    slot = mode % kept  # (A, k) position in `order` of the hypothesis each mode repeats
    source = np.take_along_axis(order, slot, axis=1)
    shares = (k - slot + kept - 1) // kept  # modes that repeat the same hypothesis
    rows = np.arange(prob.shape[0])[:, None]
    xy = mu[rows, source].astype(np.float32)
    drawn = mode >= kept
    if drawn.any():
        z = np.random.default_rng(seed).standard_normal((int(drawn.sum()), 2))
        rows_drawn, hyps_drawn = np.broadcast_to(rows, drawn.shape)[drawn], source[drawn]
        xy[drawn] = _draw(mu[rows_drawn, hyps_drawn], sigma[rows_drawn, hyps_drawn], z)
    out_prob = (np.maximum(prob[rows, source].astype(np.float64), 1e-6) / shares).astype(np.float32)
    out_prob /= out_prob.sum(axis=1, keepdims=True)
    resort = np.argsort(-out_prob, axis=1, kind="stable")
    final = source[rows, resort]  # the hypothesis of each mode in the final order
    return Prediction(
        xy=xy[rows, resort],
        sigma=sigma[rows, final].astype(np.float32),
        prob=out_prob[rows, resort],
        lane_index=lane_index[rows, final].astype(np.int64),
    )
