"""Track buffers: the documented rules for new, duplicate, late and gapped frames, and no train/serve skew."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_pred.contract import OBS_STEPS
from edge_pred.data.windows import frame_history
from edge_pred.features import build_features, lookup_lanes
from edge_pred.runtime.messages import PerceptionFrame, PerceptionObject, decode_perception, encode_perception
from edge_pred.runtime.sim import scene_frames
from edge_pred.runtime.tracks import STEP_NS, TrackTable

T0_NS = 1_700_000_000_000_000_000


def obj(object_id: str, x: float, y: float = 0.0, vx: float = 10.0) -> PerceptionObject:
    return PerceptionObject(object_id, "vehicle", x, y, 0.0, vx, 0.0, 4.5, 1.8)


def frame_at(step: int, *objects: PerceptionObject) -> PerceptionFrame:
    return PerceptionFrame(stamp_ns=T0_NS + step * STEP_NS, seq=step, frame_id="map", objects=list(objects))


def test_a_late_frame_fills_its_gap_without_being_predicted():
    table = TrackTable(drop_after_steps=10)
    assert table.update(frame_at(0, obj("a", 0.0))) is not None
    history = table.update(frame_at(2, obj("a", 2.0)))
    assert history.valid[0, -3:].tolist() == [True, False, True]  # step 1 missing: a gap
    assert table.update(frame_at(1, obj("a", 1.0))) is None  # late: repairs, not predicted
    assert table.counters.late == 1
    history = table.update(frame_at(3, obj("a", 3.0)))
    assert history.valid[0].tolist() == [False] * (OBS_STEPS - 4) + [True] * 4
    np.testing.assert_allclose(history.positions[0, -4:, 0], [0.0, 1.0, 2.0, 3.0])
    assert table.counters.new == 3 and table.counters.late == 1


def test_last_status_is_what_classify_said_of_the_frame_before_its_update():
    table = TrackTable(drop_after_steps=10)
    steps, received = [0, 2, 2, 1, 3, 0], [0, 1, 2, 3, 4, 100]  # receive steps; new, new, duplicate, late, new, restart
    for step, at in zip(steps, received):
        frame = frame_at(step, obj("a", float(step)))
        said = table.classify(frame, at * STEP_NS)
        table.update(frame, at * STEP_NS)
        assert table.last_status == said
    assert [table.counters.new, table.counters.duplicate, table.counters.late, table.counters.restarts] == [4, 1, 1, 1]


def test_a_duplicate_frame_never_overwrites_the_first_observation():
    table = TrackTable(drop_after_steps=10)
    table.update(frame_at(0, obj("a", 0.0)))
    table.update(frame_at(1, obj("a", 1.0)))
    assert table.update(frame_at(1, obj("a", 99.0), obj("b", 5.0))) is None
    assert table.counters.duplicate == 1
    history = table.update(frame_at(2, obj("a", 2.0)))
    np.testing.assert_allclose(history.positions[0, -3:, 0], [0.0, 1.0, 2.0])
    assert "b" not in table.tracks  # a duplicate frame starts no track


def test_stamps_off_the_grid_round_to_the_nearest_step():
    table = TrackTable(drop_after_steps=10)
    table.update(PerceptionFrame(T0_NS + 40_000_000, 0, "map", [obj("a", 0.0)]))  # +40 ms -> step 0
    history = table.update(PerceptionFrame(T0_NS + 160_000_000, 1, "map", [obj("a", 1.6)]))  # +160 ms -> 2
    assert history.valid[0, -3:].tolist() == [True, False, True]


def test_objects_unseen_for_longer_than_drop_after_are_forgotten_and_start_afresh():
    table = TrackTable(drop_after_steps=3)
    for step in range(5):
        table.update(frame_at(step, obj("a", float(step)), obj("b", 50.0 + step)))
    table.update(frame_at(8, obj("b", 58.0)))  # a last seen at step 4: 4 steps ago > 3
    assert set(table.tracks) == {"b"} and table.counters.dropped_tracks == 1
    history = table.update(frame_at(9, obj("a", 100.0), obj("b", 59.0)))
    assert history.valid[0].sum() == 1  # the returning id has only its new observation
    assert history.valid[1, -6:].tolist() == [True, False, False, False, True, True]


def test_the_history_window_holds_only_the_last_obs_steps():
    table = TrackTable(drop_after_steps=10)
    for step in range(OBS_STEPS + 7):
        history = table.update(frame_at(step, obj("a", float(step), y=0.5 * step, vx=float(step))))
    assert history.agent_ids == ["a"] and history.valid.shape == (1, OBS_STEPS) and history.valid.all()
    steps = np.arange(7, OBS_STEPS + 7)
    np.testing.assert_allclose(history.positions[0], np.stack([steps, 0.5 * steps], axis=-1))
    np.testing.assert_allclose(history.velocities[0], np.stack([steps, np.zeros(OBS_STEPS)], axis=-1))
    np.testing.assert_allclose(history.headings[0], 0.0)


def test_missing_velocity_is_derived_from_the_previous_observation():
    table = TrackTable(drop_after_steps=10)
    nan = math.nan
    table.update(frame_at(0, obj("a", 0.0, vx=nan)))
    table.update(frame_at(2, PerceptionObject("a", "vehicle", 3.0, 1.0, 0.0, nan, nan, 4.5, 1.8)))
    history = table.update(frame_at(3, PerceptionObject("a", "vehicle", 4.5, 1.0, 0.0, nan, nan, 4.5, 1.8)))
    assert np.isnan(history.velocities[0, -4]).all()  # first observation: nothing to derive from
    np.testing.assert_allclose(history.velocities[0, -2], [15.0, 5.0])  # 3 m, 1 m over 0.2 s
    np.testing.assert_allclose(history.velocities[0, -1], [15.0, 0.0])


def test_tracks_from_perception_frames_equal_the_training_history(lankershim_scene):
    """Frames of a real scene, sent as JSON, give exactly the history and features training builds."""
    scene = lankershim_scene
    table = TrackTable(drop_after_steps=10)
    checked = 0
    for t, frame in enumerate(scene_frames(scene, T0_NS)):
        decoded = decode_perception(encode_perception(frame), 10_000_000, 10_000)
        history = table.update(decoded)
        if t < OBS_STEPS - 1 or t % 10:
            continue
        present = np.flatnonzero(scene.valid[:, t])
        expected = frame_history(scene, t, present)
        assert history.agent_ids == expected.agent_ids
        np.testing.assert_array_equal(history.valid, expected.valid)
        np.testing.assert_array_equal(np.nan_to_num(history.positions), np.nan_to_num(expected.positions))
        np.testing.assert_array_equal(np.nan_to_num(history.velocities), np.nan_to_num(expected.velocities))
        wanted = history.valid.sum(axis=1) >= 10
        ours = build_features(history, lookup_lanes(history, scene.lane_map, wanted))
        theirs = build_features(expected, lookup_lanes(expected, scene.lane_map, wanted))
        for name, value in ours.model_inputs().items():
            np.testing.assert_array_equal(value, getattr(theirs, name), err_msg=name)
        checked += 1
    assert checked >= 5


@pytest.mark.parametrize("derive", [False, True])
def test_the_history_arrays_are_contiguous_so_lanes_and_features_copy_none(derive):
    """Each array of a history is C-contiguous float64 of its own: np.ascontiguousarray (the lane lookup's,
    the features') hands back a view of the same memory, no copy."""
    table = TrackTable(drop_after_steps=3, derive_velocities=derive)
    for step in range(4):
        history = table.update(frame_at(step, obj("a", float(step)), obj("b", 50.0 - step)))
    arrays = [history.positions, history.velocities, history.headings] + [history.fallback_velocities] * derive
    for array in arrays:
        assert array.dtype == np.float64 and array.flags.c_contiguous
        assert np.ascontiguousarray(array, dtype=float).ctypes.data == array.ctypes.data  # a view of it, no copy
    assert history.positions.shape == (2, OBS_STEPS, 2) and history.headings.shape == (2, OBS_STEPS)
    np.testing.assert_array_equal(history.positions[0, -4:, 0], [0.0, 1.0, 2.0, 3.0])


def test_a_source_restarting_with_its_clock_set_back_drops_every_track():
    table = TrackTable(drop_after_steps=3)
    for step in range(5):
        table.update(frame_at(step, obj("a", float(step)), obj("b", 50.0)), received_ns=step * STEP_NS)
    restart_ns = 4 * STEP_NS + 4 * STEP_NS  # 4 steps of receive time without a new frame: more than 3
    history = table.update(frame_at(0, obj("c", 7.0)), received_ns=restart_ns)
    assert history is not None and history.agent_ids == ["c"] and history.valid[0].sum() == 1
    assert set(table.tracks) == {"c"}
    assert (table.counters.restarts, table.counters.dropped_tracks) == (1, 2)
    assert table.update(frame_at(0, obj("c", 7.0)), received_ns=restart_ns + STEP_NS) is None  # then a duplicate


def test_derived_velocities_leave_the_frames_own_to_the_fallback():
    """A model trained on backward differences gets them; the fallback keeps the tracker's velocity, so that an
    object seen once (nothing to derive from) is not predicted standing still."""
    table = TrackTable(drop_after_steps=10, derive_velocities=True)
    first = table.update(frame_at(0, PerceptionObject("a", "vehicle", 0.0, 0.0, 0.0, 9.0, 1.0, 4.5, 1.8)))
    assert np.isnan(first.velocities[0, -1]).all()
    np.testing.assert_array_equal(first.fallback_velocities[0, -1], [9.0, 1.0])
    second = table.update(frame_at(1, PerceptionObject("a", "vehicle", 1.0, 0.0, 0.0, 9.0, 1.0, 4.5, 1.8)))
    np.testing.assert_allclose(second.velocities[0, -1], [10.0, 0.0])  # 1 m in 0.1 s, not the frame's (9, 1)
    np.testing.assert_array_equal(second.fallback_velocities[0, -1], [9.0, 1.0])
    assert TrackTable(drop_after_steps=10).update(frame_at(0, obj("a", 0.0))).fallback_velocities is None


def test_many_tracks_coming_and_going_keep_the_windows_of_the_rules():
    """Random frames (new, duplicate and late; objects appearing, leaving, coming back after being dropped, so
    that rows are freed and reused) against the rules kept in plain dicts: id -> {step: x}, id -> last step."""
    rng = np.random.default_rng(3)
    table, drop = TrackTable(drop_after_steps=4), 4
    held: dict[str, dict[int, float]] = {}
    last_seen: dict[str, int] = {}
    newest = -1
    for _ in range(400):
        step = newest + 1 if rng.random() < 0.8 else int(rng.integers(max(0, newest - 25), newest + 1))
        ids = [f"o{i}" for i in rng.choice(40, size=int(rng.integers(0, 25)), replace=False)]
        objects = [obj(i, float(rng.normal())) for i in ids]
        history = table.update(frame_at(step, *objects))
        if step > newest:
            newest = step
            for i, o in zip(ids, objects):
                held.setdefault(i, {}).setdefault(step, o.x)
                last_seen[i] = step
            for i in [i for i, seen in last_seen.items() if step - seen > drop]:
                del held[i], last_seen[i]
            window = range(step - OBS_STEPS + 1, step + 1)
            expected = np.array([[held[i].get(s, np.nan) for s in window] for i in ids]).reshape(-1, OBS_STEPS)
            assert history.agent_ids == ids
            np.testing.assert_array_equal(history.positions[..., 0], expected)
            np.testing.assert_array_equal(history.valid, ~np.isnan(expected))
        else:
            assert history is None
            for i, o in zip(ids, objects):
                if i in held and step > newest - OBS_STEPS:
                    held[i].setdefault(step, o.x)
                    last_seen[i] = max(last_seen[i], step)  # a late observation is still the latest of its track
        assert set(table.tracks) == set(held)


def test_an_id_twice_in_a_frame_built_by_hand_is_one_track():
    table = TrackTable(drop_after_steps=2)
    history = table.update(frame_at(0, obj("a", 1.0), obj("a", 2.0)))
    assert history.agent_ids == ["a", "a"] and len(table.tracks) == 1
    np.testing.assert_array_equal(history.positions[:, -1, 0], [1.0, 1.0])  # the first observation of the step
    table.update(frame_at(5, obj("b", 0.0)))  # "a" dropped; its row freed once
    assert set(table.tracks) == {"b"} and table.counters.dropped_tracks == 1
