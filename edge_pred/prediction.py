"""Predictions as every predictor returns them, the protocol they all follow, and the top-K mode selection
shared by all of them.

The network (torch or ONNX) returns H hypotheses per agent; `select_modes` keeps the K most probable and,
when an agent has fewer than K, draws the missing modes from the predicted Gaussians of its hypotheses.
This step lives outside the ONNX graph (a compiled plan, `plan_modes`, and compiled gathers) so that torch,
ONNX Runtime and the runtime share it. Modes that repeat their hypotheses' means are gathered only when read
(`SelectedModes`): the runtime's map-frame kernel reads them in the hypotheses (`Prediction.mode_paths`). The
ONNX predictor's `HypothesisModes` selects only when read: the runtime's map-frame kernel selects and maps them
in one pass from the network's outputs (`Hypotheses`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Protocol

import numpy as np

from edge_pred.contract import MAX_MODES
from edge_pred.kernels.modes import MAX_PLAN_MODES, gather_lanes, gather_modes, mode_plan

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

    def mode_paths(self) -> ModePaths:
        """Where the modes' paths, Gaussians and lanes are: here, each in its own row."""
        return ModePaths(xy=np.ascontiguousarray(self.xy, dtype=np.float32),
                         sigma=np.ascontiguousarray(self.sigma, dtype=np.float32),
                         source=np.arange(self.prob.shape[1])[None].repeat(self.prob.shape[0], axis=0),
                         lane_index=np.ascontiguousarray(self.lane_index, dtype=np.int64))


@dataclass
class ModePaths:
    """The paths, Gaussians and lanes that A agents' K modes repeat: mode m of agent a is xy[a, source[a, m]],
    sigma[a, source[a, m]] and follows candidate lane_index[a, source[a, m]].

    xy: (A, P, T, 2) float32; sigma: (A, P, T, 3) float32; source: (A, K) int64; lane_index: (A, P) int64
    """

    xy: np.ndarray
    sigma: np.ndarray
    source: np.ndarray
    lane_index: np.ndarray


class SelectedModes(Prediction):
    """`select_modes`' Prediction where every mode keeps its hypothesis's mean: xy, sigma and lane_index
    gathered from the hypotheses (`paths`, which must not change after) when first read, the map-frame kernel
    reads them there (`mode_paths`)."""

    def __init__(self, paths: ModePaths, prob: np.ndarray) -> None:
        self.paths, self.prob, self.model_cpu_ms = paths, prob, 0.0

    @cached_property
    def _gathered(self) -> tuple[np.ndarray, np.ndarray]:
        return gather_modes(self.paths.xy, self.paths.sigma, self.paths.source)

    @cached_property
    def xy(self) -> np.ndarray:
        return self._gathered[0]

    @cached_property
    def sigma(self) -> np.ndarray:
        return self._gathered[1]

    @cached_property
    def lane_index(self) -> np.ndarray:
        return gather_lanes(self.paths.lane_index, self.paths.source)

    def mode_paths(self) -> ModePaths:
        return self.paths


@dataclass
class Hypotheses:
    """A network's H hypotheses per agent (agent frame) and the top-k rule `select_modes` applies to them.

    mu: (A, H, T, 2) float32; sigma: (A, H, T, 3) float32; prob: (A, H) float32; lane_index: (A, H) int64;
    k modes, missing ones drawn from the generator seeded with seed
    """

    mu: np.ndarray
    sigma: np.ndarray
    prob: np.ndarray
    lane_index: np.ndarray
    k: int = MAX_MODES
    seed: int = 0


class HypothesisModes(Prediction):
    """`select_modes` of the hypotheses (which must not change after), selected when first read; the runtime's
    output stage selects and maps them in one pass instead (`kernels.map_frame.map_frame_hypotheses`)."""

    def __init__(self, hypotheses: Hypotheses, model_cpu_ms: float = 0.0) -> None:
        self.hypotheses, self.model_cpu_ms = hypotheses, model_cpu_ms

    @cached_property
    def _selected(self) -> Prediction:
        h = self.hypotheses
        return select_modes(h.mu, h.sigma, h.prob, h.lane_index, k=h.k, seed=h.seed)

    @property
    def xy(self) -> np.ndarray:
        return self._selected.xy

    @property
    def sigma(self) -> np.ndarray:
        return self._selected.sigma

    @property
    def prob(self) -> np.ndarray:
        return self._selected.prob

    @property
    def lane_index(self) -> np.ndarray:
        return self._selected.lane_index

    def mode_paths(self) -> ModePaths:
        return self._selected.mode_paths()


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


@dataclass
class ModeSelection:
    """The top-k rule's choice for A agents (`plan_modes`), modes in their final order (probability, descending).

    source: (A, k) int64 the hypothesis each mode repeats
    prob: (A, k) float32, each row sums to 1
    draw: (A, k) int64 for a drawn mode its row of z, -1 for a mode that keeps its hypothesis's mean
    z: (D, 2) float64 the normal pair of each drawn mode
    """

    source: np.ndarray
    prob: np.ndarray
    draw: np.ndarray
    z: np.ndarray


def plan_modes(prob: np.ndarray, k: int = MAX_MODES, seed: int = 0) -> ModeSelection:
    """The selection rule of `select_modes` on hypothesis probabilities prob (A, H), H >= 1."""
    if not 1 <= k <= MAX_PLAN_MODES:
        raise ValueError(f"k must be 1 to {MAX_PLAN_MODES}, got {k}")
    source, out_prob, draw, drawn = mode_plan(np.ascontiguousarray(prob, dtype=np.float64), k)
    return ModeSelection(source=source, prob=out_prob, draw=draw, z=normal_pairs(seed, drawn)[:drawn])


_NORMAL_PAIRS: dict[int, np.ndarray] = {}


def normal_pairs(seed: int, count: int) -> np.ndarray:
    """At least count (count, 2 or more rows) normal pairs of np.random.default_rng(seed).standard_normal, read-only:
    its first count pairs are those of standard_normal((count, 2)) (the generator fills in order), drawn once per
    seed and size and kept."""
    pairs = _NORMAL_PAIRS.get(seed, np.zeros((0, 2)))
    if len(pairs) < count:
        pairs = np.random.default_rng(seed).standard_normal((max(count, 2 * len(pairs), 64), 2))
        pairs.setflags(write=False)
        _NORMAL_PAIRS[seed] = pairs
    return pairs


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
    split evenly between its modes (floored at 1e-6); each agent's probabilities are renormalised to sum to 1
    and the modes sorted by them (stable). The rule itself is `plan_modes`.
    """
    plan = plan_modes(prob, k, seed)
    paths = ModePaths(np.ascontiguousarray(mu, dtype=np.float32), np.ascontiguousarray(sigma, dtype=np.float32), plan.source,
                      np.ascontiguousarray(lane_index, dtype=np.int64))
    if not len(plan.z):
        return SelectedModes(paths, plan.prob)
    mode_lanes = gather_lanes(paths.lane_index, plan.source)
    xy, mode_sigma = gather_modes(paths.xy, paths.sigma, plan.source)
    # the drawn modes, from the hypotheses as given (float64 ones in float64)
    flat = (plan.source + np.arange(prob.shape[0])[:, None] * prob.shape[1]).ravel()  # rows of (A * H, ...)
    drawn = plan.draw.ravel() >= 0
    xy.reshape((-1,) + xy.shape[2:])[drawn] = _draw(gather_rows(mu, flat[drawn]), gather_rows(sigma, flat[drawn]),
                                                     plan.z[plan.draw.ravel()[drawn]])
    return Prediction(xy=xy, sigma=mode_sigma, prob=plan.prob, lane_index=mode_lanes)


def gather_rows(values: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Rows flat of values (A, H, ...) seen as (A * H, ...) rows: a new (len(flat), ...) array."""
    return np.take(values.reshape((-1,) + values.shape[2:]), flat, axis=0)
