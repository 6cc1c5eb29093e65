"""Baselines on hand-built histories: the Kalman CV, the fitted fan and lane following on a curve."""

from __future__ import annotations

import numpy as np
import pytest

from edge_pred.baselines import (
    FAN_ACCELERATIONS_MPS2,
    HORIZON_S,
    CvFanPredictor,
    KalmanCvPredictor,
    LaneFollowPredictor,
    braking_distance,
)
from edge_pred.contract import DT_S, OBS_STEPS, PRED_STEPS
from edge_pred.data.windows import LabelledSample
from edge_pred.features import AgentHistory, build_features, to_agent_frame
from edge_pred.predictors import make_predictor
from tests.helpers import hand_made_lanes, libm_cos_sin

PAST_S = DT_S * np.arange(-(OBS_STEPS - 1), 1)  # (20,) seconds, 0 = now


def _history(positions: np.ndarray, velocities: np.ndarray) -> AgentHistory:
    """positions, velocities: (A, OBS_STEPS, 2) map frame; headings from the velocities."""
    count = positions.shape[0]
    return AgentHistory(
        agent_ids=[str(i) for i in range(count)],
        positions=positions,
        velocities=velocities,
        headings=np.arctan2(velocities[..., 1], velocities[..., 0]),
        valid=np.ones((count, OBS_STEPS), dtype=bool),
    )


def _constant_velocity(start: np.ndarray, velocity: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(A, T, 2) positions start (A, 2) + velocity (A, 2) * times (T,)."""
    return start[:, None] + velocity[:, None] * times[None, :, None]


def test_kalman_cv_is_exact_on_a_constant_velocity_track():
    start = np.array([[100.0, -20.0], [3.0, 4.0]])
    velocity = np.array([[8.0, 3.0], [-2.0, 0.5]])
    history = _history(_constant_velocity(start, velocity, PAST_S), np.repeat(velocity[:, None], OBS_STEPS, axis=1))
    features = build_features(history, None)
    prediction = KalmanCvPredictor().predict(features)
    truth = to_agent_frame(_constant_velocity(start, velocity, HORIZON_S), features.origin, features.yaw)
    assert prediction.xy.shape == (2, 1, PRED_STEPS, 2)
    np.testing.assert_allclose(prediction.xy[:, 0], truth, atol=1e-3)
    assert (np.diff(prediction.sigma[:, 0, :, 0], axis=1) > 0).all()  # uncertainty grows with time


def _reference_kalman(features):
    """The filter with one covariance per agent, updated step by step (what kalman_filter shares)."""
    from edge_pred.baselines import KF_POSITION_SIGMA_M, KF_VELOCITY_SIGMA_MPS, _cv_matrices

    z = np.concatenate([features.hist_pos, features.hist_vel], axis=-1).astype(np.float64)
    r = np.diag([KF_POSITION_SIGMA_M**2] * 2 + [KF_VELOCITY_SIGMA_MPS**2] * 2)
    mean, cov = z[:, 0].copy(), np.tile(r, (z.shape[0], 1, 1))
    f, q = _cv_matrices(DT_S)
    for t in range(1, z.shape[1]):
        active = features.hist_len > t
        pred_mean, pred_cov = mean @ f.T, f @ cov @ f.T + q
        gain = pred_cov @ np.linalg.inv(pred_cov + r)
        mean = np.where(active[:, None], pred_mean + np.einsum("aij,aj->ai", gain, z[:, t] - pred_mean), mean)
        cov = np.where(active[:, None, None], pred_cov - gain @ pred_cov, cov)
    return mean, cov


def test_the_shared_covariance_filter_equals_one_covariance_per_agent_on_ragged_histories():
    from edge_pred.baselines import kalman_filter

    rng = np.random.default_rng(3)
    count = 40
    positions = np.cumsum(rng.normal(0, 1, (count, OBS_STEPS, 2)), axis=1)
    history = _history(positions, rng.normal(0, 5, (count, OBS_STEPS, 2)))
    history.valid[:, : OBS_STEPS // 2] = rng.random((count, OBS_STEPS // 2)) < 0.5  # ragged starts
    features = build_features(history, None)
    assert len(set(features.hist_len.tolist())) > 3
    state = kalman_filter(features)
    mean, cov = _reference_kalman(features)
    np.testing.assert_allclose(state.mean, mean, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(state.cov, cov)


def test_kalman_cv_extrapolates_the_filtered_state_and_its_covariance_step_by_step():
    """The fallback's paths and Gaussians: F applied to the filtered mean, P <- F P F' + Q from the filtered
    covariance, per agent of ragged histories (the 30 steps and the sigmas' table are written in place)."""
    from edge_pred.baselines import _cv_matrices, kalman_filter

    rng = np.random.default_rng(5)
    count = 30
    history = _history(np.cumsum(rng.normal(0, 1, (count, OBS_STEPS, 2)), axis=1), rng.normal(0, 5, (count, OBS_STEPS, 2)))
    history.valid[:, : OBS_STEPS - 2] = rng.random((count, OBS_STEPS - 2)) < 0.6
    features = build_features(history, None)
    out = KalmanCvPredictor().predict(features)
    state, (f, q) = kalman_filter(features), _cv_matrices(DT_S)
    assert out.xy.shape == (count, 1, PRED_STEPS, 2) and out.xy.dtype == out.sigma.dtype == np.float32
    mean, cov = state.mean.copy(), state.cov.copy()
    for t in range(PRED_STEPS):
        mean, cov = mean @ f.T, f @ cov @ f.T + q
        sx, sy = np.sqrt(cov[:, 0, 0]), np.sqrt(cov[:, 1, 1])
        np.testing.assert_array_equal(out.xy[:, 0, t], mean[:, :2].astype(np.float32))
        np.testing.assert_allclose(out.sigma[:, 0, t], np.stack([sx, sy, cov[:, 0, 1] / (sx * sy)], axis=-1), rtol=1e-5)


def test_kalman_cv_s_one_pass_is_kalman_filter_s_means_moved_on_and_the_sigmas_of_their_updates_bit_for_bit():
    """The one kernel call against what it replaced: `kalman_filter`, its means moved on step by step in
    float64, the table `predicted_sigmas` at each agent's number of updates."""
    from edge_pred.baselines import kalman_filter, predicted_sigmas

    rng = np.random.default_rng(9)
    count = 25
    history = _history(np.cumsum(rng.normal(0, 1, (count, OBS_STEPS, 2)), axis=1), rng.normal(0, 5, (count, OBS_STEPS, 2)))
    history.valid[:, : OBS_STEPS - 1] = rng.random((count, OBS_STEPS - 1)) < 0.5  # ragged, some of one step
    features = build_features(history, None)
    out = KalmanCvPredictor().predict(features)
    state = kalman_filter(features)
    x, y, vx, vy = (state.mean[:, i].copy() for i in range(4))
    steps = []
    for _ in range(PRED_STEPS):
        x, y = x + vx * DT_S, y + vy * DT_S
        steps.append(np.stack([x, y], axis=-1))
    assert out.xy.tobytes() == np.stack(steps, axis=1).astype(np.float32)[:, None].tobytes()
    assert out.sigma.tobytes() == predicted_sigmas(len(state.covs))[state.updates][:, None].tobytes()
    assert out.prob.tolist() == [[1.0]] * count and out.lane_index.tolist() == [[-1]] * count


def test_the_filter_tables_of_short_histories_are_the_first_rows_of_the_shared_table_bit_for_bit():
    """`filtered_covariances` and `predicted_sigmas` of k steps (views of one table of OBS_STEPS steps or more)
    against the same tables computed for a run of k steps alone, below, at and above OBS_STEPS."""
    from edge_pred.baselines import _filter_table, _sigma_table, filtered_covariances, predicted_sigmas

    for steps in range(1, OBS_STEPS + 4):
        covs, gains = filtered_covariances(steps)
        alone_covs, alone_gains = _filter_table.__wrapped__(steps)
        assert covs.shape == (steps, 4, 4) and gains.shape == (steps - 1, 4, 4)
        assert covs.tobytes() == alone_covs.tobytes() and gains.tobytes() == alone_gains.tobytes()
        assert predicted_sigmas(steps).tobytes() == _sigma_table.__wrapped__(steps).tobytes()
        assert not covs.flags.writeable and not predicted_sigmas(steps).flags.writeable


def test_kalman_cv_s_modes_map_to_the_map_frame_in_one_pass_as_the_modes_read_bit_for_bit():
    """The fallback's one-pass map-frame kernel against its modes as read (`constant_velocity_modes`) mapped by
    `map_frame_modes`: the same paths, Gaussians, probabilities, lanes."""
    from edge_pred.kernels.map_frame import map_frame_constant_velocity, map_frame_modes

    rng = np.random.default_rng(10)
    count = 20
    history = _history(np.cumsum(rng.normal(0, 1, (count, OBS_STEPS, 2)), axis=1) + 4e5, rng.normal(0, 5, (count, OBS_STEPS, 2)))
    history.valid[:, : OBS_STEPS - 1] = rng.random((count, OBS_STEPS - 1)) < 0.5
    features = build_features(history, None)
    out = KalmanCvPredictor().predict(features)
    rows, yaw = np.array([3, 0, 19, 7, 7]), features.yaw
    ours = map_frame_constant_velocity(features.hist_pos, features.hist_vel, features.hist_len, out.gains, out.sigmas, DT_S, rows,
                                       features.origin, yaw, 1000.0, 1e6)
    reference = map_frame_modes(out.xy, out.sigma, np.zeros((count, 1), dtype=np.int64), out.lane_index, out.prob, rows, features.origin,
                                *libm_cos_sin(yaw), np.full((count, 1), -1), 0, 1000.0, 1e6)
    for got, want in zip(ours, reference):
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


def test_kalman_cv_beats_last_step_extrapolation_on_noisy_tracks():
    rng = np.random.default_rng(7)
    count = 300
    start = rng.uniform(-50, 50, (count, 2))
    angle = rng.uniform(-np.pi, np.pi, count)
    velocity = rng.uniform(3, 15, count)[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    clean = _constant_velocity(start, velocity, PAST_S)
    positions = clean + rng.normal(0.0, 0.3, clean.shape)
    velocities = velocity[:, None] + rng.normal(0.0, 0.3, clean.shape)
    features = build_features(_history(positions, velocities), None)
    truth = to_agent_frame(_constant_velocity(start, velocity, HORIZON_S), features.origin, features.yaw)
    kalman = KalmanCvPredictor().predict(features).xy[:, 0]
    last = features.hist_pos[:, -1]
    last_step = last[:, None] + (last - features.hist_pos[:, -2])[:, None] / DT_S * HORIZON_S[None, :, None]
    kalman_fde = np.linalg.norm(kalman[:, -1] - truth[:, -1], axis=1).mean()
    last_step_fde = np.linalg.norm(last_step[:, -1] - truth[:, -1], axis=1).mean()
    assert kalman_fde < 0.5 * last_step_fde


def test_fan_paths_stop_instead_of_reversing():
    dist = braking_distance(np.array([2.0]), -3.0)[0]
    assert dist[-1] == pytest.approx(2.0**2 / (2 * 3.0))  # stops after 2/3 s
    assert (np.diff(dist) >= 0).all()
    assert braking_distance(np.array([10.0]), 1.5)[0, -1] == pytest.approx(10 * 3.0 + 0.5 * 1.5 * 9.0)


def _straight_frame(speed: float, accelerations: list[float]) -> LabelledSample:
    """Agents driving along +x at `speed`, then each under its own acceleration over the horizon."""
    count = len(accelerations)
    start = np.stack([np.zeros(count), 10.0 * np.arange(count)], axis=1)  # 10 m apart sideways
    velocity = np.tile([speed, 0.0], (count, 1))
    history = _history(_constant_velocity(start, velocity, PAST_S), np.repeat(velocity[:, None], OBS_STEPS, axis=1))
    features = build_features(history, None)
    ahead = np.stack([braking_distance(np.array([speed]), a)[0] for a in accelerations])  # (A, T)
    future_world = start[:, None] + np.stack([ahead, np.zeros_like(ahead)], axis=-1)
    return LabelledSample(
        scene_id="straight",
        t0=OBS_STEPS - 1,
        features=features,
        future=to_agent_frame(future_world, features.origin, features.yaw).astype(np.float32),
        future_world=future_world,
        is_target=np.ones(count, dtype=bool),
        target_lane=np.full(count, -1),
        non_straight=np.zeros(count, dtype=bool),
        candidates=None,
    )


def test_cv_fan_probabilities_are_laplace_smoothed_training_frequencies():
    frame = _straight_frame(10.0, [-1.5] * 7 + [0.0] * 3)
    fan = CvFanPredictor.fit([frame])
    expected = np.array([1, 8, 1, 4, 1, 1]) / 16  # one extra count per acceleration
    np.testing.assert_allclose(fan.probabilities, expected)
    prediction = fan.predict(frame.features)
    assert prediction.num_modes == len(FAN_ACCELERATIONS_MPS2)
    np.testing.assert_allclose(prediction.prob[0], np.sort(expected)[::-1], rtol=1e-6)
    # the most probable mode is the -1.5 m/s^2 path, which is exactly the truth of the first agent
    np.testing.assert_allclose(prediction.xy[0, 0], frame.future[0], atol=1e-3)


def test_make_predictor_refuses_an_unfitted_fan_and_unknown_names():
    with pytest.raises(ValueError, match="training frames"):
        make_predictor("cv-fan")
    with pytest.raises(ValueError, match="no target"):
        make_predictor("cv-fan", train_frames=iter([]))
    with pytest.raises(ValueError, match="cv, cv-fan, lane-follow"):
        make_predictor("kalman")


RADIUS_M = 40.0


def _arc(s: np.ndarray, radius: float = RADIUS_M) -> np.ndarray:
    """Points at arc lengths s of a left-turning circle through the origin heading +x, centre (0, R)."""
    return np.stack([radius * np.sin(s / RADIUS_M), RADIUS_M - radius * np.cos(s / RADIUS_M)], axis=-1)


def test_lane_follow_drives_along_a_curved_lane_and_prefers_the_lane_it_is_on():
    speed = 10.0
    s_past = speed * PAST_S
    positions = _arc(s_past)[None]
    headings = s_past / RADIUS_M
    velocities = speed * np.stack([np.cos(headings), np.sin(headings)], axis=-1)[None]
    history = _history(positions, velocities)
    curve = _arc(np.linspace(-5.0, 60.0, 200))
    straight = np.stack([np.linspace(-5.0, 60.0, 200), np.full(200, -3.5)], axis=1)  # 3.5 m to the right
    features = build_features(history, hand_made_lanes([[straight, curve]], [["straight", "curve"]]))
    prediction = LaneFollowPredictor().predict(features)
    assert prediction.lane_index[0, 0] == 1  # the curve it is on
    assert prediction.prob[0, prediction.lane_index[0] == 1].sum() > 0.99
    end_map = prediction.xy[0, 0, -1]  # agent frame == map frame here (origin 0, heading 0)
    np.testing.assert_allclose(features.origin[0], 0.0, atol=1e-9)
    travelled = RADIUS_M * np.arctan2(end_map[0], RADIUS_M - end_map[1])
    assert np.linalg.norm(end_map - [0.0, RADIUS_M]) == pytest.approx(RADIUS_M, abs=0.1)
    assert travelled == pytest.approx(speed * PRED_STEPS * DT_S, abs=0.3)
    cv_end = KalmanCvPredictor().predict(features).xy[0, 0, -1]
    assert np.linalg.norm(cv_end - [0.0, RADIUS_M]) - RADIUS_M > 5.0  # the straight line leaves the curve


def test_lane_follow_keeps_the_agents_offset_within_its_lane():
    speed = 8.0
    start = np.array([[0.0, 0.6]])  # 0.6 m left of a straight lane along the x axis
    velocity = np.array([[speed, 0.0]])
    history = _history(_constant_velocity(start, velocity, PAST_S), np.repeat(velocity[:, None], OBS_STEPS, axis=1))
    lane = np.stack([np.linspace(-10.0, 60.0, 30), np.zeros(30)], axis=1)
    left = lane + [0.0, 3.6]
    features = build_features(history, hand_made_lanes([[lane, left]], [["own", "left"]]))
    prediction = LaneFollowPredictor().predict(features)
    own = prediction.lane_index[0] == 0
    np.testing.assert_allclose(prediction.xy[0, own][0, :, 1], 0.0, atol=1e-4)  # stays 0.6 m left of own
    change = prediction.xy[0, prediction.lane_index[0] == 1][0]
    assert change[-1, 1] == pytest.approx(3.6, abs=1e-3)  # ends 0.6 m left of the left lane's centre
    assert prediction.lane_index[0, 0] == 0
    assert prediction.prob[0, own].sum() > 0.9
