"""Each replayed prediction against the log's later positions, per object and per frame (no matplotlib).

The targets and the definitions are replay's (`ReplayRun.future`, `edge_pred.metrics`): an object is
scored in a frame when it was observed at all 30 later steps; minFDE6 is the smallest final displacement of
its (at most six) most probable modes, a miss a minFDE6 over MISS_THRESHOLD_M. The mean of `minfde6` over
all targets is the replay report's k6 minFDE.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from edge_pred.metrics import MISS_THRESHOLD_M

if TYPE_CHECKING:
    from edge_pred.runtime.replay import ReplayRun

K = 6


def mode_errors(obj, future: np.ndarray) -> np.ndarray:
    """(H, PRED_STEPS) displacement in metres of each of the object's H modes from future (PRED_STEPS, 2)."""
    xy = np.stack([m.xy for m in obj.modes]).astype(np.float64)
    return np.linalg.norm(xy - future[None], axis=-1)


@dataclass
class TargetScores:
    """One row per scored (frame, object): frame (N,) int index into run.frames, fallback (N,) bool,
    minfde6 (N,) float64 m, miss (N,) bool."""

    frame: np.ndarray
    fallback: np.ndarray
    minfde6: np.ndarray

    @property
    def miss(self) -> np.ndarray:
        return self.minfde6 > MISS_THRESHOLD_M

    def subset(self, mask: np.ndarray) -> TargetScores:
        return TargetScores(self.frame[mask], self.fallback[mask], self.minfde6[mask])


def score_targets(run: ReplayRun) -> TargetScores:
    frames, fallback, minfde = [], [], []
    for i, replayed in enumerate(run.frames):
        for obj in replayed.prediction.objects:
            future = run.future(obj.object_id, replayed.step)
            if future is None:
                continue
            frames.append(i)
            fallback.append(obj.fallback)
            minfde.append(float(mode_errors(obj, future)[:K, -1].min()))
    return TargetScores(np.asarray(frames, dtype=np.int64), np.asarray(fallback, dtype=bool), np.asarray(minfde, dtype=np.float64))


@dataclass
class BinnedScores:
    """Targets grouped by time bin: start_s (B,) bin start in seconds since the log's start (a frame's time
    where width_s is 0: one bin per frame), count (B,) scored targets, minfde6 (B,) and mr (B,) their mean
    (NaN where count is 0)."""

    width_s: float
    start_s: np.ndarray
    count: np.ndarray
    minfde6: np.ndarray
    mr: np.ndarray


def bin_scores(scores: TargetScores, frame_s: np.ndarray, width_s: float | None) -> BinnedScores:
    """frame_s: (F,) time of each replayed frame (s since the log's start); width_s: bin width, or None
    for one bin per replayed frame (at its time)."""
    frame_s = np.asarray(frame_s, dtype=float)
    if width_s is None:
        which, starts, width = scores.frame, frame_s, 0.0
    else:
        bin_of = np.floor(frame_s / width_s + 1e-9).astype(np.int64)
        bins = int(bin_of.max()) + 1 if len(bin_of) else 0
        which, starts, width = bin_of[scores.frame], np.arange(bins) * width_s, width_s
    bins = len(starts)
    count = np.bincount(which, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        minfde = np.bincount(which, weights=scores.minfde6, minlength=bins) / count
        mr = np.bincount(which, weights=scores.miss.astype(float), minlength=bins) / count
    return BinnedScores(width, starts, count, minfde, mr)
