import numpy as np

from edge_pred.contract import OBS_STEPS, PRED_STEPS
from edge_pred.data.windows import extract_frames, is_non_straight, target_lane_index
from edge_pred.features import from_agent_frame
from tests.helpers import two_lane_road_with_fork


def _lane_change_track() -> tuple[np.ndarray, np.ndarray]:
    """From t0 on: x advances 1 m a step, y moves from lane R (0) to lane L (3.5)."""
    x = 40.0 + np.arange(PRED_STEPS + 1)
    y = 3.5 * np.clip(np.arange(PRED_STEPS + 1) / 20.0, 0, 1)
    return np.stack([x, y], axis=1), np.zeros(PRED_STEPS + 1)


def test_the_target_lane_is_the_one_the_future_ends_up_on():
    lane_map = two_lane_road_with_fork()
    cands = lane_map.candidate_lanes(np.array([40.0, 0.0]), 0.0, 10.0)
    track, _ = _lane_change_track()
    best = target_lane_index(np.stack([c.polyline for c in cands]), track[1:])
    assert cands[best].lane_ids[0] == "L"


def test_a_lane_change_is_non_straight_and_keeping_lane_is_not():
    lane_map = two_lane_road_with_fork()
    lines = np.stack([c.polyline for c in lane_map.candidate_lanes(np.array([40.0, 0.0]), 0.0, 10.0)])
    track, heading = _lane_change_track()
    assert is_non_straight(lines, track, heading)
    keep = track.copy()
    keep[:, 1] = 0.2
    assert not is_non_straight(lines, keep, heading)
    assert is_non_straight(lines[:0], keep, np.linspace(0, 0.6, PRED_STEPS + 1))  # a 34 degree turn


def test_real_frames_have_targets_with_full_windows_and_consistent_futures(lankershim_scene):
    scene = lankershim_scene
    frames = list(extract_frames(scene, stride=10))
    assert frames
    for frame in frames:
        present = np.flatnonzero(scene.valid[:, frame.t0])
        assert frame.features.num_agents == len(present)
        full = scene.valid[present, frame.t0 - OBS_STEPS + 1 : frame.t0 + PRED_STEPS + 1].all(axis=1)
        assert (frame.is_target == full).all()
        t = frame.is_target
        back = from_agent_frame(frame.future[t].astype(float), frame.features.origin[t], frame.features.yaw[t])
        assert np.allclose(back, frame.future_world[t], atol=1e-3)
        has_lane = frame.features.lane_mask[t].any(axis=1)
        assert (frame.target_lane[t][has_lane] >= 0).all()
