"""Each metric of edge_pred.metrics against values worked out by hand on tiny arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_pred.maps import Lane, LaneMap
from edge_pred.metrics import MetricAccumulator, summarize, target_errors
from edge_pred.prediction import Prediction

STEPS = 30
TRUTH = np.stack([np.arange(1.0, STEPS + 1), np.zeros(STEPS)], axis=1)  # 1 m per step along x


def _prediction(modes: list[np.ndarray], probs: list[float]) -> Prediction:
    """One agent's prediction from its mode paths (30, 2) and probabilities (already sorted)."""
    xy = np.stack(modes)[None].astype(np.float32)
    k = len(modes)
    return Prediction(xy=xy, sigma=np.zeros((1, k, STEPS, 3), np.float32), prob=np.array([probs], np.float32),
                      lane_index=np.full((1, k), -1))


def _shifted(dy: float, last_dy: float | None = None) -> np.ndarray:
    path = TRUTH + [0.0, dy]
    if last_dy is not None:
        path[-1, 1] = last_dy
    return path


@pytest.fixture
def square_map() -> LaneMap:
    """One straight lane along x from 0 to 100 m, bounds at y = +-2 m: drivable = [0, 100] x [-2, 2]."""
    lane = Lane("1", np.array([[0.0, 0.0], [100.0, 0.0]]), left=np.array([[0.0, 2.0], [100.0, 2.0]]),
                right=np.array([[0.0, -2.0], [100.0, -2.0]]))
    return LaneMap([lane], "square")


def _errors(prediction, lane_map, origin=(10.0, 0.0), yaw=0.0, truth=TRUTH):
    return target_errors(prediction, truth[None], np.array([origin]), np.array([yaw]), lane_map)


def test_top1_and_best_of_k_follow_the_argoverse_rules(square_map):
    # mode 0: 1 m off everywhere; mode 1: exact but 0.5 m off at the end; mode 2: 4 m off but 0.2 m at the
    # end; mode 3: 10 m off; mode 4: exact; mode 5: 3 m off.
    modes = [_shifted(1.0), _shifted(0.0, 0.5), _shifted(4.0, 0.2), _shifted(10.0), _shifted(0.0), _shifted(3.0)]
    errors = _errors(_prediction(modes, [0.4, 0.2, 0.15, 0.1, 0.1, 0.05]), square_map)
    assert errors.ade[0] == pytest.approx(1.0)
    assert errors.fde[0] == pytest.approx(1.0)
    # K=3: best by final displacement is mode 2 (0.2 m), not mode 1 whose ADE is far smaller
    assert errors.minfde3[0] == pytest.approx(0.2)
    assert errors.minade3[0] == pytest.approx((4.0 * 29 + 0.2) / 30)
    # K=6: mode 4 is exact; brier adds (1 - 0.1)^2
    assert errors.minfde6[0] == pytest.approx(0.0)
    assert errors.minade6[0] == pytest.approx(0.0)
    assert errors.brier_minfde[0] == pytest.approx(0.81)


def test_fewer_modes_than_k_use_all_of_them(square_map):
    errors = _errors(_prediction([_shifted(1.5)], [1.0]), square_map)
    assert errors.minfde3[0] == errors.minfde6[0] == errors.fde[0] == pytest.approx(1.5)
    assert errors.brier_minfde[0] == pytest.approx(1.5)  # p_best = 1


def test_brier_renormalises_the_six_most_probable_modes(square_map):
    # eight modes, the best (exact) is the 6th: its probability 0.1 of the top-6 mass 0.9
    probs = [0.3, 0.2, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05]
    modes = [_shifted(5.0)] * 5 + [_shifted(0.0)] + [_shifted(0.0)] * 2
    errors = _errors(_prediction(modes, probs), square_map)
    assert errors.minfde6[0] == pytest.approx(0.0)
    assert errors.brier_minfde[0] == pytest.approx((1.0 - 0.1 / 0.9) ** 2, rel=1e-5)


def test_miss_rate_counts_only_final_displacement_over_two_metres(square_map):
    at_threshold = _errors(_prediction([_shifted(2.0)], [1.0]), square_map)
    just_over = _errors(_prediction([_shifted(2.001)], [1.0]), square_map)
    summary_at, summary_over = summarize(at_threshold), summarize(just_over)
    assert summary_at.k1.mr == 0.0 and summary_at.k6.mr == 0.0
    assert summary_over.k1.mr == 1.0 and summary_over.k3.mr == 1.0 and summary_over.k6.mr == 1.0


def test_dac_is_the_share_of_points_inside_the_drivable_area_in_map_frame(square_map):
    # agent frame: 15 points on the x axis, 15 at y = 5 m; origin (10, 0), yaw 0 -> map y = 0 or 5
    path = TRUTH.copy()
    path[15:, 1] = 5.0
    inside_half = _errors(_prediction([path] * 6, [1 / 6] * 6), square_map)
    assert inside_half.dac[0] == pytest.approx(0.5)
    # the same agent-frame points for an agent at (50, -30) heading +y (yaw pi/2): agent x -> map +y,
    # agent y -> map -x. Map y = -30 + x_agent is inside [-2, 2] only for x_agent in 28..30 (3 of 30 steps).
    rotated = _errors(_prediction([TRUTH] * 6, [1 / 6] * 6), square_map, origin=(50.0, -30.0), yaw=math.pi / 2)
    assert rotated.dac[0] == pytest.approx(3 / 30)


def test_accumulator_scores_targets_with_lanes_and_splits_out_the_ns_subset(square_map):
    # three agents: a straight target 1 m off, an NS target 3 m off, one target without a lane, one
    # non-target neighbour
    xy = np.stack([_shifted(1.0), _shifted(3.0), _shifted(7.0), _shifted(9.0)])[:, None].astype(np.float32)
    prediction = Prediction(xy=xy, sigma=np.zeros((4, 1, STEPS, 3), np.float32), prob=np.ones((4, 1), np.float32),
                            lane_index=np.full((4, 1), -1))
    acc = MetricAccumulator()
    acc.add(
        prediction,
        future=np.repeat(TRUTH[None], 4, axis=0),
        is_target=np.array([True, True, True, False]),
        has_lane=np.array([True, True, False, True]),
        non_straight=np.array([False, True, False, False]),
        origin=np.zeros((4, 2)),
        yaw=np.zeros(4),
        lane_map=square_map,
    )
    errors, ns = acc.errors()
    assert acc.no_lane == 1
    assert errors.count == 2 and ns.tolist() == [False, True]
    everything, subset = summarize(errors), summarize(errors.subset(ns))
    assert everything.k1.fde == pytest.approx(2.0) and everything.k1.mr == pytest.approx(0.5)
    assert subset.k1.ade == pytest.approx(3.0) and subset.k1.mr == 1.0


def test_an_empty_subset_reports_none_not_nan(square_map):
    errors, ns = MetricAccumulator().errors()
    summary = summarize(errors.subset(ns))
    assert summary.k1.ade is None and summary.k6.dac is None and summary.k6.brier_minfde is None


def test_a_non_finite_prediction_is_counted_and_kept_out_of_the_means(square_map):
    xy = np.stack([_shifted(1.0), _shifted(1.0)])[:, None].astype(np.float32)
    xy[1, 0, 10, 0] = np.nan
    prediction = Prediction(xy=xy, sigma=np.zeros((2, 1, STEPS, 3), np.float32), prob=np.ones((2, 1), np.float32),
                            lane_index=np.full((2, 1), -1))
    acc = MetricAccumulator()
    acc.add(prediction, np.repeat(TRUTH[None], 2, axis=0), np.ones(2, bool), np.ones(2, bool), np.zeros(2, bool),
            np.zeros((2, 2)), np.zeros(2), square_map)
    errors, _ = acc.errors()
    assert acc.nonfinite == 1 and errors.count == 1
    assert summarize(errors).k1.ade == pytest.approx(1.0)
