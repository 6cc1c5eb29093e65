"""Displacement metrics of DESIGN.md: per target, then aggregated over all targets and the NS subset.

Definitions (modes sorted by probability, the most probable first; all in metres, agent frame):
- K=1: ADE / FDE of the most probable mode; MR = share of targets whose FDE exceeds MISS_THRESHOLD_M.
- K=3, 6: over the K most probable modes (all of them when a predictor returns fewer), the *best* mode is
  the one with the smallest final displacement (the Argoverse rule); minFDE is its final displacement,
  minADE its average displacement, MR the share of targets with minFDE > MISS_THRESHOLD_M.
- DAC: share of the predicted points of the K=6 modes (K x 30 per target) inside the map's drivable
  area, after mapping them back to the map frame.
- brier-minFDE (Argoverse 2): minFDE6 + (1 - p_best)^2, p_best the probability of the best mode, with
  the probabilities of the K=6 modes renormalised to sum to 1.
A subset with no target reports None for every metric (JSON null).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

import numpy as np

from edge_pred.data.windows import LabelledSample
from edge_pred.features import from_agent_frame
from edge_pred.maps import LaneMap
from edge_pred.prediction import Prediction

log = logging.getLogger(__name__)

MISS_THRESHOLD_M = 2.0


@dataclass
class TargetErrors:
    """Per-target metric values of N targets, each (N,) float64 (`miss_*` as 0/1)."""

    ade: np.ndarray
    fde: np.ndarray
    minade3: np.ndarray
    minfde3: np.ndarray
    minade6: np.ndarray
    minfde6: np.ndarray
    dac: np.ndarray
    brier_minfde: np.ndarray

    @classmethod
    def empty(cls) -> TargetErrors:
        return cls(**{name: np.zeros(0) for name in cls.__dataclass_fields__})

    @classmethod
    def concat(cls, parts: list[TargetErrors]) -> TargetErrors:
        if not parts:
            return cls.empty()
        return cls(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in cls.__dataclass_fields__})

    def subset(self, mask: np.ndarray) -> TargetErrors:
        return TargetErrors(**{name: getattr(self, name)[mask] for name in self.__dataclass_fields__})

    @property
    def count(self) -> int:
        return int(self.fde.shape[0])


def _drivable_share(xy: np.ndarray, origin: np.ndarray, yaw: np.ndarray, lane_map: LaneMap) -> np.ndarray:
    """(N,) the share of each target's mode points (xy (N, K, T, 2), agent frame) inside the drivable area."""
    inside = lane_map.inside_drivable_area(from_agent_frame(xy, origin, yaw))
    return inside.reshape(len(xy), -1).mean(axis=1)


def _best_of_k(dist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best-by-FDE mode among the first k of dist (N, K, T): (index (N,), its ADE (N,), its FDE (N,))."""
    top = dist[:, :k]
    best = np.argmin(top[:, :, -1], axis=1)
    rows = np.arange(dist.shape[0])
    return best, top[rows, best].mean(axis=1), top[rows, best, -1]


def target_errors(
    prediction: Prediction,
    future: np.ndarray,
    origin: np.ndarray,
    yaw: np.ndarray,
    lane_map: LaneMap | None,
) -> TargetErrors:
    """Metrics of N targets.

    prediction: the targets' rows, xy (N, K, 30, 2) agent frame; future: (N, 30, 2) true positions, agent
    frame; origin (N, 2), yaw (N,): the agent frames, to map the modes back for DAC on lane_map (None: no DAC,
    NaN, for a caller that does not report it).
    """
    count = future.shape[0]
    if count == 0:
        return TargetErrors.empty()
    xy = prediction.xy.astype(np.float64)
    dist = np.linalg.norm(xy - future[:, None].astype(np.float64), axis=-1)  # (N, K, T)
    minade3, minfde3 = _best_of_k(dist, 3)[1:]
    best6, minade6, minfde6 = _best_of_k(dist, 6)
    prob6 = prediction.prob[:, :6].astype(np.float64)
    prob6 = prob6 / prob6.sum(axis=1, keepdims=True)
    p_best = prob6[np.arange(count), best6]
    dac = np.full(count, np.nan) if lane_map is None else _drivable_share(xy[:, :6], origin, yaw, lane_map)
    return TargetErrors(
        ade=dist[:, 0].mean(axis=1),
        fde=dist[:, 0, -1],
        minade3=minade3,
        minfde3=minfde3,
        minade6=minade6,
        minfde6=minfde6,
        dac=dac,
        brier_minfde=minfde6 + (1.0 - p_best) ** 2,
    )


@dataclass
class K1Summary:
    ade: float | None
    fde: float | None
    mr: float | None


@dataclass
class TopKSummary:
    minade: float | None
    minfde: float | None
    mr: float | None


@dataclass
class K6Summary(TopKSummary):
    dac: float | None
    brier_minfde: float | None


@dataclass
class MetricSummary:
    """The aggregated metrics of one subset (the `all` or `ns` entry of the report)."""

    k1: K1Summary
    k3: TopKSummary
    k6: K6Summary


def _mean(values: np.ndarray) -> float | None:
    return float(values.mean()) if values.size else None


def _miss_rate(final: np.ndarray) -> float | None:
    return _mean((final > MISS_THRESHOLD_M).astype(np.float64))


def summarize(errors: TargetErrors) -> MetricSummary:
    """Means over the targets of `errors`; None for every metric when there is no target."""
    return MetricSummary(
        k1=K1Summary(ade=_mean(errors.ade), fde=_mean(errors.fde), mr=_miss_rate(errors.fde)),
        k3=TopKSummary(minade=_mean(errors.minade3), minfde=_mean(errors.minfde3), mr=_miss_rate(errors.minfde3)),
        k6=K6Summary(
            minade=_mean(errors.minade6),
            minfde=_mean(errors.minfde6),
            mr=_miss_rate(errors.minfde6),
            dac=_mean(errors.dac),
            brier_minfde=_mean(errors.brier_minfde),
        ),
    )


@dataclass
class SkipCounts:
    """What could not be evaluated: unreadable files / frames (reasons), targets without a lane, and
    targets whose prediction was not finite (a predictor bug, never averaged in)."""

    files: list[str] = field(default_factory=list)
    no_lane: int = 0
    nonfinite: int = 0


@dataclass
class EvalReport:
    """The eval report of DESIGN.md (`to_json` gives its exact keys, plus settings and `skipped`)."""

    n: int
    n_ns: int
    predictor: str
    data: str
    all: MetricSummary
    ns: MetricSummary
    split: str
    stride: int
    agents: str
    skipped: SkipCounts
    holdout_locations: list[str] = field(default_factory=list)  # evaluated on these locations only

    def to_json(self) -> dict:
        """The JSON object; JSON null for metrics of an empty subset."""
        return asdict(self)


@dataclass
class MetricAccumulator:
    """Collects per-target errors frame by frame, with each target's NS tag."""

    parts: list[TargetErrors] = field(default_factory=list)
    ns_parts: list[np.ndarray] = field(default_factory=list)
    no_lane: int = 0
    nonfinite: int = 0

    def add(
        self,
        prediction: Prediction,
        future: np.ndarray,
        is_target: np.ndarray,
        has_lane: np.ndarray,
        non_straight: np.ndarray,
        origin: np.ndarray,
        yaw: np.ndarray,
        lane_map: LaneMap,
    ) -> None:
        """Add the targets of one batch of A agents (all arrays indexed by agent, as in a LabelledSample).

        Targets without any candidate lane are counted in `no_lane`, targets with a non-finite predicted
        position or probability in `nonfinite` (and logged); neither is evaluated.
        """
        finite = np.isfinite(prediction.xy).all(axis=(1, 2, 3)) & np.isfinite(prediction.prob).all(axis=1)
        self.no_lane += int((is_target & ~has_lane).sum())
        bad = is_target & has_lane & ~finite
        if bad.any():
            log.warning("%d target(s) with a non-finite prediction, not evaluated", int(bad.sum()))
        self.nonfinite += int(bad.sum())
        keep = is_target & has_lane & finite
        rows = Prediction(
            xy=prediction.xy[keep], sigma=prediction.sigma[keep], prob=prediction.prob[keep], lane_index=prediction.lane_index[keep]
        )
        self.parts.append(target_errors(rows, future[keep], origin[keep], yaw[keep], lane_map))
        self.ns_parts.append(non_straight[keep])

    def add_frame(self, prediction: Prediction, frame: LabelledSample, lane_map: LaneMap) -> None:
        """`add` with the targets, futures, NS tags and agent frames of one extracted LabelledSample."""
        feats = frame.features
        self.add(
            prediction, frame.future, frame.is_target, feats.lane_mask.any(axis=1), frame.non_straight,
            feats.origin, feats.yaw, lane_map,
        )  # fmt: skip

    def errors(self) -> tuple[TargetErrors, np.ndarray]:
        """All per-target errors and the (N,) NS mask."""
        ns = np.concatenate(self.ns_parts) if self.ns_parts else np.zeros(0, dtype=bool)
        return TargetErrors.concat(self.parts), ns.astype(bool)
