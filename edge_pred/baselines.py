"""Baseline predictors on the model's own inputs (`FeatureBatch`, agent frame), so that they share its path.

- `KalmanCvPredictor` (`cv`): a constant-velocity Kalman filter over the observed positions and
  velocities, extrapolated over the horizon; one mode, the predicted position covariance as sigma.
- `CvFanPredictor` (`cv-fan`): FAN_ACCELERATIONS_MPS2 applied along the current heading from the filter's
  speed (speed clipped at 0); probabilities = Laplace-smoothed frequencies, on training frames, of which
  acceleration's endpoint lies nearest the true endpoint.
- `LaneFollowPredictor` (`lane-follow`, after Autoware's map_based_prediction): one path per candidate lane
  at the filter's speed along the lane centerline from the agent's projection onto it, the lateral offset
  blended over LANE_BLEND_S (smoothstep) to the offset the agent keeps in its own lane (the candidate
  nearest to it, clipped to LANE_KEEP_OFFSET_MAX_M; on the NGSIM train split this beat blending to the
  centerline); confidence softmax(-cost) with cost =
  0.5 (offset / LANE_OFFSET_SIGMA_M)^2 + 0.5 (heading error / LANE_HEADING_SIGMA_RAD)^2; top MAX_MODES
  modes. Agents without a candidate lane get the constant-velocity path (lane_index -1).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from edge_pred.contract import DT_S, MAX_MODES, OBS_STEPS, PRED_STEPS
from edge_pred.data.windows import LabelledSample
from edge_pred.features import FeatureBatch
from edge_pred.kernels.kalman import constant_velocity_modes, filtered_means
from edge_pred.maps import project_onto_polyline, wrap_angle
from edge_pred.prediction import Prediction, select_modes

log = logging.getLogger(__name__)

# Kalman filter noise, chosen by FDE of `cv` on the NGSIM train split (velocity measurements matter most)
KF_ACCEL_SIGMA_MPS2 = 3.0  # white-acceleration process noise
KF_POSITION_SIGMA_M = 0.5  # position measurement noise
KF_VELOCITY_SIGMA_MPS = 0.1  # velocity measurement noise
FAN_ACCELERATIONS_MPS2 = (-3.0, -1.5, -0.5, 0.0, 0.7, 1.5)
LANE_BLEND_S = 2.0
LANE_KEEP_OFFSET_MAX_M = 1.0  # the offset within its own lane an agent keeps on every lane, clipped
LANE_OFFSET_SIGMA_M = 1.0
LANE_HEADING_SIGMA_RAD = 0.2
HORIZON_S = DT_S * np.arange(1, PRED_STEPS + 1)  # (PRED_STEPS,) seconds after now


@dataclass
class KalmanState:
    """Filtered constant-velocity state of A agents at their last observed step (agent frame).

    mean: (A, 4) float64 (x, y, vx, vy); covs: (U, 4, 4) float64, the covariance after 0 .. U - 1 updates
    (the same for every agent: it does not depend on the measurements); updates: (A,) int, each agent's
    number of updates, so that its covariance is covs[updates]
    """

    mean: np.ndarray
    covs: np.ndarray
    updates: np.ndarray

    @property
    def velocity(self) -> np.ndarray:
        return self.mean[:, 2:]

    @property
    def cov(self) -> np.ndarray:
        """(A, 4, 4) each agent's covariance."""
        return self.covs[self.updates]


@lru_cache(maxsize=None)
def _cv_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition F (4, 4) and process noise Q (4, 4) of the white-acceleration CV model; read-only."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    g = np.array([[dt**2 / 2, 0.0], [0.0, dt**2 / 2], [dt, 0.0], [0.0, dt]])
    return _read_only(f, KF_ACCEL_SIGMA_MPS2**2 * g @ g.T)


def kalman_filter(features: FeatureBatch) -> KalmanState:
    """Run the CV Kalman filter over each agent's hist_len valid (right-padded) positions and velocities.

    Measurement z = (x, y, vx, vy) with noise KF_POSITION_SIGMA_M / KF_VELOCITY_SIGMA_MPS; initialised on
    the first observed step. Steps are taken to be DT_S apart. The covariance and the gain do not depend on
    the measurements, only on how many updates an agent has had: they are computed once per step for all
    agents (`filtered_covariances`), and only the means are updated per agent (`kernels.kalman`).
    """
    length = features.hist_len.astype(np.int64)
    covs, gains = filtered_covariances(int(length.max(initial=1)))
    mean = filtered_means(features.hist_pos, features.hist_vel, length, gains, DT_S)
    updates = np.minimum(np.maximum(length - 1, 0), len(covs) - 1)  # np.clip, 3x slower on so few rows (numpy 2.4)
    return KalmanState(mean=mean, covs=covs, updates=updates)


def _read_only(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """The arrays, made read-only: cached results that every caller shares."""
    for array in arrays:
        array.setflags(write=False)
    return arrays


def filtered_covariances(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(covariance after 0 .. steps - 1 updates (steps, 4, 4), the gain of updates 1 .. steps - 1 (steps - 1, 4, 4))
    of the filter started on one measurement, the same for every agent; read-only views of one table of at least
    OBS_STEPS steps, computed once (the first k steps of a longer run are those of a run of k steps), so that the
    first frames of a stream, whose histories grow one step a frame, share it."""
    covs, gains = _filter_table(max(steps, OBS_STEPS))
    return covs[:steps], gains[:steps - 1]


def predicted_sigmas(steps: int) -> np.ndarray:
    """(steps, PRED_STEPS, 3) float32 (sigma_x, sigma_y, rho) of the position covariance at each future step of
    an agent filtered with 0 .. steps - 1 updates; a read-only view of one table, as `filtered_covariances`."""
    return _sigma_table(max(steps, OBS_STEPS))[:steps]


@lru_cache(maxsize=None)
def _filter_table(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """`filtered_covariances` of steps steps, computed; read-only."""
    r = np.diag([KF_POSITION_SIGMA_M**2] * 2 + [KF_VELOCITY_SIGMA_MPS**2] * 2)
    f, q = _cv_matrices(DT_S)
    covs, gains = [r], []
    for _ in range(1, steps):
        pred_cov = f @ covs[-1] @ f.T + q
        gain = pred_cov @ np.linalg.inv(pred_cov + r)
        gains.append(gain)
        covs.append(pred_cov - gain @ pred_cov)
    return _read_only(np.stack(covs), np.array(gains).reshape(-1, 4, 4))


@lru_cache(maxsize=None)
def _sigma_table(steps: int) -> np.ndarray:
    """`predicted_sigmas` of steps steps, computed from `_filter_table(steps)`'s covariances propagated by the
    CV model; read-only."""
    f, q = _cv_matrices(DT_S)
    cov, position_cov = _filter_table(steps)[0], []
    for _ in range(PRED_STEPS):
        cov = f @ cov @ f.T + q
        position_cov.append(cov[:, :2, :2])
    c = np.stack(position_cov, axis=1)
    sx, sy = np.sqrt(c[..., 0, 0]), np.sqrt(c[..., 1, 1])
    return _read_only(np.stack([sx, sy, c[..., 0, 1] / (sx * sy)], axis=-1).astype(np.float32))[0]


def forward_speed(state: KalmanState) -> np.ndarray:
    """(A,) filtered speed along the agent's heading (the agent frame's x axis), clipped at 0."""
    return np.maximum(state.velocity[:, 0], 0.0)


def braking_distance(speed: np.ndarray, accel: float, times: np.ndarray = HORIZON_S) -> np.ndarray:
    """Distance (A, T) driven from speed (A,) under constant accel, the speed clipped at 0 (no reversing)."""
    t = times[None, :]
    v = speed[:, None]
    if accel >= 0.0:
        return v * t + 0.5 * accel * t**2
    stop = v / -accel
    tc = np.minimum(t, stop)
    return v * tc + 0.5 * accel * tc**2


@lru_cache(maxsize=None)
def _window_tables(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The filter's gains and predicted sigmas (`filtered_covariances`, `predicted_sigmas`) of histories of up to
    steps steps, a window's: each history reads the rows of its own length, the same as in the tables of its
    batch's longest (no reduction over the batch's lengths: 50 to 70 us in a frame, its code cold)."""
    return filtered_covariances(steps)[1], predicted_sigmas(steps)


class ConstantVelocityModes(Prediction):
    """`KalmanCvPredictor`'s one mode per agent of features (which must not change after): `kalman_filter`'s means
    extrapolated, the sigmas of each agent's updates (gains and sigmas: the filter's tables for its window),
    computed when first read; the runtime's output stage extrapolates and maps them in one pass instead
    (`kernels.map_frame.map_frame_constant_velocity`)."""

    def __init__(self, features: FeatureBatch) -> None:
        self.features, self.model_cpu_ms = features, 0.0
        self.gains, self.sigmas = _window_tables(max(features.hist_pos.shape[1], 1))

    @cached_property
    def _modes(self) -> tuple[np.ndarray, np.ndarray]:
        f = self.features
        return constant_velocity_modes(f.hist_pos, f.hist_vel, f.hist_len, self.gains, self.sigmas, DT_S, PRED_STEPS)

    @property
    def xy(self) -> np.ndarray:
        return self._modes[0]

    @property
    def sigma(self) -> np.ndarray:
        return self._modes[1]

    @cached_property
    def prob(self) -> np.ndarray:
        return np.ones((len(self.features.hist_len), 1), dtype=np.float32)

    @cached_property
    def lane_index(self) -> np.ndarray:
        return np.full((len(self.features.hist_len), 1), -1, dtype=np.int64)


class KalmanCvPredictor:
    """`cv`: constant-velocity Kalman filter, one mode, sigma from the predicted position covariance."""

    name = "cv"

    def predict(self, features: FeatureBatch) -> Prediction:
        """`kalman_filter`'s means extrapolated, the sigmas of each agent's updates (`ConstantVelocityModes`: one
        kernel call when read, none in serve but the map-frame kernel's)."""
        return ConstantVelocityModes(features)


class CvFanPredictor:
    """`cv-fan`: one mode per acceleration of FAN_ACCELERATIONS_MPS2 along the current heading."""

    name = "cv-fan"

    def __init__(self, probabilities: np.ndarray) -> None:
        """probabilities: (len(FAN_ACCELERATIONS_MPS2),), one per acceleration, summing to 1."""
        probabilities = np.asarray(probabilities, dtype=np.float64)
        if probabilities.shape != (len(FAN_ACCELERATIONS_MPS2),) or not np.isclose(probabilities.sum(), 1.0):
            raise ValueError(f"cv-fan needs {len(FAN_ACCELERATIONS_MPS2)} probabilities summing to 1, got {probabilities}")
        self.probabilities = probabilities

    @staticmethod
    def fan_paths(features: FeatureBatch) -> np.ndarray:
        """(A, F, PRED_STEPS, 2) agent-frame paths, one per fan acceleration."""
        speed = forward_speed(kalman_filter(features))
        dist = np.stack([braking_distance(speed, a) for a in FAN_ACCELERATIONS_MPS2], axis=1)
        return np.stack([dist, np.zeros_like(dist)], axis=-1)

    @classmethod
    def fit(cls, frames: Iterable[LabelledSample]) -> CvFanPredictor:
        """Laplace-smoothed frequencies of the acceleration whose endpoint is nearest each target's truth."""
        counts = np.ones(len(FAN_ACCELERATIONS_MPS2))
        for frame in frames:
            targets = frame.is_target
            if not targets.any():
                continue
            ends = cls.fan_paths(frame.features)[targets, :, -1]  # (N, F, 2)
            nearest = np.argmin(np.linalg.norm(ends - frame.future[targets, None, -1], axis=-1), axis=1)
            counts += np.bincount(nearest, minlength=len(FAN_ACCELERATIONS_MPS2))
        if counts.sum() == len(counts):
            raise ValueError("cv-fan: the training frames hold no target to fit its probabilities on")
        probabilities = counts / counts.sum()
        log.info("cv-fan fitted on %d targets: %s", int(counts.sum()) - len(counts),
                 ", ".join(f"{a:+.1f} m/s2: {p:.3f}" for a, p in zip(FAN_ACCELERATIONS_MPS2, probabilities)))
        return cls(probabilities)

    def predict(self, features: FeatureBatch) -> Prediction:
        paths = self.fan_paths(features)
        count, fan = paths.shape[:2]
        return select_modes(
            mu=paths,
            sigma=np.zeros(paths.shape[:-1] + (3,)),
            prob=np.tile(self.probabilities, (count, 1)),
            lane_index=np.full((count, fan), -1, dtype=np.int64),
            k=MAX_MODES,
        )


@dataclass
class LanePath:
    """A path along one lane and the pose of the agent relative to the lane at its projection.

    xy: (PRED_STEPS, 2) agent frame, the lateral offset blended to 0; normal: (PRED_STEPS, 2) the lane's
    left normal at each point
    """

    xy: np.ndarray
    normal: np.ndarray
    lateral_offset: float  # agent's signed offset from the centerline, left positive
    heading_error: float  # |lane heading at the projection| in the agent frame, rad

    def ending_at(self, end_offset: float, blend_s: float = LANE_BLEND_S) -> np.ndarray:
        """(PRED_STEPS, 2) the path whose lateral offset blends to end_offset instead of 0."""
        return self.xy + end_offset * _smoothstep(HORIZON_S / blend_s)[:, None] * self.normal


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def follow_lane(lane: np.ndarray, speed: float, blend_s: float = LANE_BLEND_S) -> LanePath:
    """Path at constant speed along a lane centerline (P, 2), agent frame, from the agent (the origin).

    The lateral offset goes from the agent's offset at its projection to 0 over blend_s (smoothstep);
    beyond the lane's end the path continues along its last segment.
    """
    seg = np.diff(lane, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-6
    if not keep.any():
        raise ValueError("a lane needs two distinct points")
    points = np.concatenate([lane[:1], lane[1:][keep]])
    seg, seg_len = seg[keep], seg_len[keep]
    cumlen = np.concatenate([[0.0], np.cumsum(seg_len)])
    proj = project_onto_polyline(points, cumlen, np.zeros(2))
    s = proj.arc_length + speed * HORIZON_S  # (T,) arc lengths
    index = np.clip(np.searchsorted(cumlen, s, side="right") - 1, 0, len(seg) - 1)
    unit = seg[index] / seg_len[index, None]
    normal = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    lateral = proj.lateral_offset * (1.0 - _smoothstep(HORIZON_S / blend_s))
    xy = points[index] + (s - cumlen[index])[:, None] * unit + lateral[:, None] * normal
    heading_error = abs(float(wrap_angle(proj.lane_heading)))
    return LanePath(xy=xy, normal=normal, lateral_offset=proj.lateral_offset, heading_error=heading_error)


def _lane_length(lane: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(lane, axis=0), axis=1).sum())


def lane_cost(path: LanePath) -> float:
    """The documented confidence cost of following a lane (lower is likelier)."""
    return 0.5 * (path.lateral_offset / LANE_OFFSET_SIGMA_M) ** 2 + 0.5 * (path.heading_error / LANE_HEADING_SIGMA_RAD) ** 2


class LaneFollowPredictor:
    """`lane-follow`: one constant-speed path per candidate lane, confidence from offset and heading."""

    name = "lane-follow"

    def predict(self, features: FeatureBatch) -> Prediction:
        state = kalman_filter(features)
        speed = forward_speed(state)
        count, lanes = features.lane_mask.shape
        hyps = max(lanes, 1)
        mu = np.zeros((count, hyps, PRED_STEPS, 2))
        prob = np.zeros((count, hyps))
        lane_index = np.full((count, hyps), -1, dtype=np.int64)
        for a in range(count):
            slots = [j for j in np.flatnonzero(features.lane_mask[a]) if _lane_length(features.lanes[a, j]) > 1e-3]
            if not slots:
                mu[a, 0, :, 0] = braking_distance(speed[a : a + 1], 0.0)[0]
                prob[a, 0] = 1.0
                continue
            paths = [follow_lane(features.lanes[a, j].astype(np.float64), float(speed[a])) for j in slots]
            own = paths[int(np.argmin([abs(p.lateral_offset) for p in paths]))].lateral_offset
            keep = float(np.clip(own, -LANE_KEEP_OFFSET_MAX_M, LANE_KEEP_OFFSET_MAX_M))
            costs = np.array([lane_cost(p) for p in paths])
            weights = np.exp(-(costs - costs.min()))
            mu[a, slots] = np.stack([p.ending_at(keep) for p in paths])
            prob[a, slots] = weights / weights.sum()
            lane_index[a, slots] = slots
        return select_modes(mu, np.zeros(mu.shape[:-1] + (3,)), prob, lane_index, k=MAX_MODES)
