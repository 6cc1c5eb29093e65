"""The hot path on a synthetic scene: fallback paths, budget, malformed frames, map-frame outputs."""

from __future__ import annotations

import dataclasses
import pickle
import time

import numpy as np
import orjson
import pytest

from edge_pred.contract import DT_S, MIN_MODEL_HISTORY
from edge_pred.data.synthetic import generate_scene
from edge_pred.export.manifest import ModelScope
from edge_pred.maps import LaneMap
from edge_pred.prediction import Prediction
from edge_pred.runtime.config import DEFAULT_CONFIG, load_config, with_overrides
from edge_pred.runtime.json_codec import encode_prediction_batches, object_texts
from edge_pred.runtime.messages import (
    DIAGNOSTICS_SCHEMA,
    PredictionFrame,
    decode_perception,
    decode_prediction,
    encode_perception,
    encode_prediction,
    object_json,
)
from edge_pred.runtime.pipeline.budget import (
    FALLBACK_PART,
    FEATURES_PART,
    LANES_PART,
    MODEL_PART,
    OUTPUT_PART,
    DeadlineBudget,
    RecordedBudget,
)
from edge_pred.runtime.pipeline.build import make_pipeline
from edge_pred.runtime.pipeline.records import (
    AGENT_CAP_REASON,
    CLASS_REASON,
    HISTORY_REASON,
    REASON_DTYPE,
    AgentPlan,
    PathBatch,
    Received,
    RoutedFeatures,
    RuntimeCounters,
    objects_in_frame_order,
)
from edge_pred.runtime.pipeline.stages import fallback_reasons, map_frame_batch, plan_agents, process_frame
from edge_pred.runtime.predictor import OnnxPredictor, dummy_features
from edge_pred.runtime.recorder import prediction_record
from edge_pred.runtime.replay import CollectingSink
from edge_pred.runtime.scene_update import prediction_scene
from edge_pred.runtime.sim import scene_frames

T0_NS = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def scene():
    return generate_scene(0, 0)


@pytest.fixture(scope="module")
def predictor(cv_model):
    return OnnxPredictor(cv_model)


def make(predictor, lane_map, max_agents: int = 64, budget=None):
    config = with_overrides(load_config(DEFAULT_CONFIG), max_agents=max_agents)
    return make_pipeline(config, lane_map, predictor, budget or RecordedBudget(set()), CollectingSink())


def run_frames(pipe, payloads: list[bytes], stale: set[int] = frozenset()):
    return [process_frame(pipe, Received(raw, time.time_ns(), rx, rx in stale)) for rx, raw in enumerate(payloads)]


def scene_payloads(scene, count: int) -> list[bytes]:
    return [encode_perception(f) for f, _ in zip(scene_frames(scene, T0_NS), range(count))]


def test_objects_with_short_history_get_the_fallback_then_the_model(scene, predictor):
    outcomes = run_frames(make(predictor, scene.lane_map), scene_payloads(scene, 30))
    early = outcomes[MIN_MODEL_HISTORY - 2].prediction
    assert early.objects and all(o.fallback for o in early.objects)
    late = outcomes[-1]
    history_len = late.history.valid.sum(axis=1)
    for obj, length in zip(late.prediction.objects, history_len):
        if length < MIN_MODEL_HISTORY:
            assert obj.fallback
    assert sum(not o.fallback for o in late.prediction.objects) >= 5
    assert late.diagnostics.model_agents + late.diagnostics.fallback_agents == len(late.prediction.objects)
    counted = [(sum(o.diagnostics.fallback_reasons.values()), o.diagnostics.fallback_agents) for o in outcomes]
    assert all(reasons == agents for reasons, agents in counted)


def test_model_paths_come_back_in_the_map_frame(scene, predictor):
    outcome = run_frames(make(predictor, scene.lane_map), scene_payloads(scene, 25))[-1]
    by_id = {o.object_id: o for o in outcome.frame.objects}
    model_objects = [o for o in outcome.prediction.objects if not o.fallback]
    assert model_objects
    for obj in model_objects:
        seen = by_id[obj.object_id]
        # the fixture model extrapolates the last velocity: first point = position + v * dt
        np.testing.assert_allclose(obj.modes[0].xy[0], [seen.x + seen.vx * DT_S, seen.y + seen.vy * DT_S], atol=2e-3)
        assert obj.modes[0].lane_id in scene.lane_map.lanes
        probs = [m.prob for m in obj.modes]
        assert probs == sorted(probs, reverse=True) and sum(probs) == pytest.approx(1.0, abs=1e-5)


def shifted(scene, offset: np.ndarray):
    """The scene's lane map and perception payloads moved by offset (map frame, metres)."""
    lanes = [dataclasses.replace(lane, centerline=lane.centerline + offset,
                                 left=None if lane.left is None else lane.left + offset,
                                 right=None if lane.right is None else lane.right + offset)
             for lane in scene.lane_map.lanes.values()]
    frames = []
    for frame, _ in zip(scene_frames(scene, T0_NS), range(25)):
        objects = [dataclasses.replace(o, x=o.x + float(offset[0]), y=o.y + float(offset[1])) for o in frame.objects]
        frames.append(encode_perception(dataclasses.replace(frame, objects=objects)))
    return LaneMap(lanes, "shifted"), frames


def test_predictions_keep_their_millimetres_at_utm_sized_coordinates(scene, predictor):
    offset = np.array([512_345.0, 4_123_456.0])  # a UTM easting and northing: float32 steps there are 0.03 and 0.25 m
    near = run_frames(make(predictor, scene.lane_map), scene_payloads(scene, 25))[-1].prediction
    lane_map, payloads = shifted(scene, offset)
    far = run_frames(make(predictor, lane_map), payloads)[-1].prediction
    assert [o.object_id for o in far.objects] == [o.object_id for o in near.objects]
    assert any(not o.fallback for o in far.objects)
    for a, b in zip(near.objects, far.objects):
        for ma, mb in zip(a.modes, b.modes):
            np.testing.assert_allclose(mb.xy - offset, ma.xy, rtol=0, atol=2e-3)
    published = orjson.loads(encode_prediction(far))["objects"][0]["modes"][0]["xy"][0]
    np.testing.assert_allclose(published, far.objects[0].modes[0].xy[0], rtol=0, atol=1e-9)


def test_published_payloads_are_the_bytes_orjson_writes_for_the_arrays(scene, predictor):
    lane_map, payloads = shifted(scene, np.array([512_345.0, 4_123_456.0]))
    outcomes = run_frames(make(predictor, lane_map, max_agents=4), payloads)  # model and fallback objects
    assert {o.fallback for o in outcomes[-1].prediction.objects} == {True, False}
    assert len(outcomes[-1].batches) == 2
    for outcome in outcomes:
        if outcome.prediction is not None:
            assert outcome.payload == encode_prediction(outcome.prediction)


def reference_scene(perception, prediction: PredictionFrame) -> bytes:
    """The /scene message as scene_update wrote it from a PredictionFrame's objects, a dict per point."""
    from edge_pred.runtime.scene_update import ENTITY_LIFETIME_NS, _entity, _pose, _strip

    boxes = {o.object_id: o for o in perception.objects}
    entities = []
    for obj in prediction.objects:
        box = boxes[obj.object_id]
        base = (1.0, 0.55, 0.0) if obj.fallback else (0.1, 0.5, 1.0)
        lines = [_strip([{"x": x, "y": y, "z": 0.0} for x, y in m.xy.tolist()],
                        {"r": base[0], "g": base[1], "b": base[2], "a": 0.25 + 0.75 * m.prob}, 0.1 + 0.3 * m.prob)
                 for m in obj.modes]
        label = f"{obj.object_id}{' cv' if obj.fallback else ''} " + " ".join(f"{m.prob:.2f}" for m in obj.modes)
        entities.append(_entity(
            f"object/{obj.object_id}", prediction.stamp_ns, perception.frame_id, ENTITY_LIFETIME_NS,
            cubes=[{"pose": _pose(box.x, box.y, box.heading), "size": {"x": box.length, "y": box.width, "z": 1.5},
                    "color": {"r": base[0], "g": base[1], "b": base[2], "a": 0.6}}],
            lines=lines,
            texts=[{"pose": _pose(box.x, box.y + 1.5), "billboard": True, "font_size": 12.0, "scale_invariant": True,
                    "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}, "text": label}],
        ))
    return orjson.dumps({"deletions": [], "entities": entities})


@pytest.mark.parametrize("arrays", [False, True], ids=["scene batches", "path batches (autoware)"])
def test_the_logged_scene_drawn_from_the_prediction_record_is_that_of_the_published_payload(scene, predictor, arrays):
    """The MCAP writer draws the scene from the record's batches (pickled to its process: SceneBatch, or the
    PathBatch arrays the autoware interface hands it) and the paths' texts of the prediction JSON, in bulk,
    instead of decoding the payload back and building a dict per point: the same scene, byte for byte."""
    outcomes = run_frames(make(predictor, scene.lane_map, max_agents=4), scene_payloads(scene, 25))  # model and fallback
    assert {o.fallback for o in outcomes[-1].prediction.objects} == {True, False}
    for outcome in outcomes[-5:]:
        record = pickle.loads(pickle.dumps(prediction_record(outcome.prediction, outcome.batches, arrays)))
        assert all(isinstance(b, PathBatch) == arrays for b in record.batches)
        perception = decode_perception(outcome.received.raw, len(outcome.received.raw), 1 << 30)
        drawn = prediction_scene(perception, record.stamp_ns, record.batches, outcome.payload)
        assert drawn == reference_scene(perception, decode_prediction(outcome.payload))


def test_an_object_with_a_value_that_is_no_millimetre_is_written_by_orjson(scene, predictor):
    outcome = run_frames(make(predictor, scene.lane_map), scene_payloads(scene, 25))[-1]
    batch = next(b for b in outcome.batches if not b.fallback and len(b.object_ids) > 1)
    sigma = batch.sigma.copy()
    sigma[0, 0, 3, 2] = np.nan
    xy = batch.xy.copy()
    xy[-1, -1, -1, 0] += 0.0001  # finer than a millimetre
    broken = dataclasses.replace(batch, xy=xy, sigma=sigma)
    texts = object_texts(broken)
    assert texts[0] == orjson.dumps(object_json(*_object_fields(broken, 0)), option=orjson.OPT_SERIALIZE_NUMPY)
    assert b"null" in texts[0] and b"NaN" not in texts[0]
    assert orjson.loads(texts[-1])["modes"][-1]["xy"][-1][0] == xy[-1, -1, -1, 0]
    assert texts[1:-1] == object_texts(batch)[1:-1]
    header = outcome.prediction
    frame = PredictionFrame(header.stamp_ns, header.source_seq, header.model_sha256, header.dt_s, header.latency_ms,
                            objects_in_frame_order([broken]))
    assert encode_prediction_batches(frame, [broken]) == encode_prediction(frame)


def _reference_mode_lane_ids(row_lanes: list[str], modes: list[int]) -> list[str | None]:
    """The rule map_frame_batch's lanes replaced (on each candidate's first lane id): None for none (-1) or beyond them."""
    return [row_lanes[j] if 0 <= j < len(row_lanes) else None for j in modes]


@pytest.mark.parametrize("rows, slots", [
    ([2, 0, 1, 3], [[0, -1], [1, 0], [0, 0], [2, 1]]),  # -1, a row with no lanes, a slot beyond a row's lanes
    ([0], [[1, 1, 0]]),  # one agent, two modes on one lane
    ([1, 1], [[-1], [-1]]),  # nothing but the fallback's -1
    ([0, 2], np.zeros((2, 0), dtype=np.int64)),  # no modes
    ([], np.zeros((0, 6), dtype=np.int64)),  # no rows
])
def test_map_frame_batch_names_each_modes_first_lane_id_as_the_lists_did(rows, slots):
    first_lane = np.array([[0, 2, -1], [-1, -1, -1], [0, -1, -1], [3, 1, -1]])  # into lanes "a", "b", "c", "d", "e"
    features = dataclasses.replace(dummy_features(4, 3, 1), first_lane=first_lane, lane_names=list("abcde"))
    rows, slots = np.array(rows, dtype=np.int64), np.array(slots, dtype=np.int64)
    lane_index = np.full((4, slots.shape[1]), 7)  # the rows not given: never read
    lane_index[rows] = slots
    modes = slots.shape[1]
    prediction = Prediction(np.zeros((4, modes, 30, 2)), np.zeros((4, modes, 30, 3)), np.zeros((4, modes), dtype=np.float32),
                            lane_index)
    batch = map_frame_batch(list("wxyz"), prediction, features, False, rows, rows)
    index, names = batch.lane_index, batch.lane_names
    assert index.shape == slots.shape and index.dtype == np.int64 and len(set(names)) == len(names)
    named = [batch.lane_ids(row) for row in range(len(rows))]
    assert named == [_reference_mode_lane_ids(features.candidate_lane_ids(r), m) for r, m in zip(rows.tolist(), slots.tolist())]


def _object_fields(batch: PathBatch, row: int):
    return batch.object_ids[row], batch.fallback, batch.predicted_objects()[row].modes


def test_objects_beyond_max_agents_get_the_fallback(scene, predictor):
    """The model takes the first max_agents objects fit for it (frame order); the other fit ones fall back
    as over the cap, those with too short a history as such."""
    outcome = run_frames(make(predictor, scene.lane_map, max_agents=3), scene_payloads(scene, 25))[-1]
    model_rows = [i for i, o in enumerate(outcome.prediction.objects) if not o.fallback]
    fit = outcome.history.valid.sum(axis=1) >= MIN_MODEL_HISTORY
    assert fit.sum() > 3 and (~fit).sum() > 0
    assert model_rows == np.flatnonzero(fit)[:3].tolist()
    assert outcome.diagnostics.fallback_reasons == {"agent_cap": int(fit.sum()) - 3, "history": int((~fit).sum())}


def _reference_plan(history, classes, scope, max_agents) -> AgentPlan:
    """plan_agents as it was before its within-the-cap path (every frame ordered, fit rows first)."""
    trained_class = np.fromiter((c in scope.classes for c in classes), dtype=bool, count=len(classes))
    enough = history.valid.sum(axis=1) >= scope.min_history
    fit = trained_class & enough
    reason = np.full(history.num_agents, "", dtype=REASON_DTYPE)
    reason[~enough] = HISTORY_REASON
    reason[~trained_class] = CLASS_REASON
    order = np.concatenate([np.flatnonzero(fit), np.flatnonzero(~fit)])
    model_rows, other_rows = np.sort(order[:max_agents]), order[max_agents:]
    reason[other_rows[fit[other_rows]]] = AGENT_CAP_REASON
    return AgentPlan(model_rows=model_rows, other_rows=other_rows, usable=fit[model_rows], reason=reason)


def test_the_agent_plan_is_the_rule_that_orders_every_frame(scene, predictor):
    history = run_frames(make(predictor, scene.lane_map), scene_payloads(scene, 12))[-1].history
    count = history.num_agents
    short = dataclasses.replace(history, valid=history.valid.copy())
    short.valid[::3, :-1] = False  # a third of the rows with one observed step
    vehicles, mixed = ["vehicle"] * count, ["pedestrian" if i % 4 == 1 else "vehicle" for i in range(count)]
    for h, classes in ((history, vehicles), (short, vehicles), (short, mixed), (history, ["bicycle"] * count)):
        for cap in (count + 5, count, count - 1, 2, 0):
            ours, reference = plan_agents(h, classes, ModelScope(), cap), _reference_plan(h, classes, ModelScope(), cap)
            for name in ("model_rows", "other_rows", "usable", "reason"):
                a, b = getattr(ours, name), getattr(reference, name)
                assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), (name, cap)


def test_a_frame_over_budget_is_predicted_entirely_by_the_fallback(scene, predictor):
    payloads = scene_payloads(scene, 25)
    outcomes = run_frames(make(predictor, scene.lane_map, budget=RecordedBudget({24})), payloads)
    assert not outcomes[23].diagnostics.over_budget and not all(o.fallback for o in outcomes[23].prediction.objects)
    assert outcomes[24].diagnostics.over_budget and all(o.fallback for o in outcomes[24].prediction.objects)


def test_the_diagnostics_give_the_model_call_s_share_of_the_frame_cpu(scene, predictor):
    payloads = scene_payloads(scene, 25)
    outcomes = run_frames(make(predictor, scene.lane_map, budget=RecordedBudget({24})), payloads)
    modelled, over_budget = outcomes[23].diagnostics, outcomes[24].diagnostics
    assert modelled.model_agents > 0 and 0.0 < modelled.model_cpu_ms < modelled.cpu_ms
    assert modelled.model_cpu_ms <= modelled.stages_ms["inference"] + 1.0  # CPU inside that stage's wall time
    assert over_budget.model_agents == 0 and over_budget.model_cpu_ms == 0.0  # no model call, no model time


def seeded_budget() -> DeadlineBudget:
    """Per agent: 0.1 ms of lanes, 0.3 of model; per object: 0.1 of fallback, 0.02 of features, 0.03 of output."""
    budget = DeadlineBudget(budget_ms=50.0)
    budget.ms_per.update({LANES_PART: 0.1, MODEL_PART: 0.3, FALLBACK_PART: 0.1, FEATURES_PART: 0.02, OUTPUT_PART: 0.03})
    return budget


def agent_plan(model_agents: int, other_objects: int) -> AgentPlan:
    rows = np.arange(model_agents + other_objects)
    return AgentPlan(model_rows=rows[:model_agents], other_rows=rows[model_agents:], usable=np.ones(model_agents, dtype=bool))


def test_a_frame_all_on_the_model_counts_no_fallback_reason():
    plan = dataclasses.replace(agent_plan(3, 0), reason=np.full(3, "", dtype=REASON_DTYPE))
    features = RoutedFeatures(model=None, model_used=np.ones(3, dtype=bool), fallback_rows=np.zeros(0, dtype=np.int64),
                              fallback=None)
    assert fallback_reasons(plan, features) == {}
    features.model_used[1] = False  # no lane: that row on the fallback
    features.fallback_rows = np.array([1])
    assert fallback_reasons(plan, features) == {"no_lane": 1}


def test_the_deadline_budget_counts_time_already_spent_since_receipt():
    budget = seeded_budget()
    fresh = Received(b"", time.time_ns(), 0)
    old = Received(b"", time.time_ns() - 60_000_000, 1)  # received 60 ms ago
    assert not budget.over_budget(fresh, agent_plan(10, 0))
    assert budget.over_budget(old, agent_plan(10, 0))


def test_the_deadline_budget_prices_every_part_of_the_rest_of_the_frame():
    budget = seeded_budget()
    assert budget.expected_ms(agent_plan(64, 192)) == pytest.approx(64 * (0.1 + 0.3) + 192 * 0.1 + 256 * (0.02 + 0.03))
    received_20ms_ago = Received(b"", time.time_ns() - 20_000_000, 0)
    assert not budget.over_budget(received_20ms_ago, agent_plan(64, 0))  # 20 + 25.6 + 3.2
    assert budget.over_budget(received_20ms_ago, agent_plan(64, 192))  # 20 + 25.6 + 19.2 + 12.8


def test_the_deadline_budget_forgets_a_slow_spell_while_frames_fall_back():
    budget = seeded_budget()
    budget.ms_per[MODEL_PART] = 10.0  # a frame of 10 model agents looks 100 ms long
    decisions = [budget.over_budget(Received(b"", time.time_ns(), rx), agent_plan(10, 0)) for rx in range(10)]
    assert all(decisions[:3]) and not decisions[-1]


def test_frames_teach_the_deadline_budget_each_part(scene, predictor):
    budget = DeadlineBudget(budget_ms=1e4)
    outcomes = run_frames(make(predictor, scene.lane_map, max_agents=5, budget=budget), scene_payloads(scene, 30))
    assert outcomes[-1].diagnostics.fallback_agents > 0 and outcomes[-1].diagnostics.model_agents > 0
    assert all(ms > 0 for ms in budget.ms_per.values())


def test_a_frame_over_budget_skips_the_lane_lookup(scene, predictor, monkeypatch):
    budget = DeadlineBudget(budget_ms=1e4)
    pipe = make(predictor, scene.lane_map, budget=budget)
    looked_up, lookup = [], scene.lane_map.candidate_lanes_at_last_poses  # how many rows each frame looks up

    def counted(positions, velocities, headings, rows, *rest):
        looked_up.append(int((rows >= 0).sum()))
        return lookup(positions, velocities, headings, rows, *rest)

    monkeypatch.setattr(scene.lane_map, "candidate_lanes_at_last_poses", counted)
    outcomes = run_frames(pipe, scene_payloads(scene, 30))
    budget.budget_ms = 0.0
    late = run_frames(pipe, scene_payloads(scene, 31)[30:])[0]
    assert not outcomes[-1].diagnostics.over_budget and looked_up[-2] > 0
    assert late.diagnostics.over_budget and all(o.fallback for o in late.prediction.objects)
    assert looked_up[-1] == 0  # no agent's lanes were looked up


def test_an_object_off_the_map_gets_the_fallback(scene, predictor):
    frames = list(scene_frames(scene, T0_NS))[:25]
    for k, frame in enumerate(frames):
        far = frame.objects[0].__class__("far", "vehicle", 1e5 + 10.0 * k * DT_S, 1e5, 0.0, 10.0, 0.0, 4.5, 1.8)
        frame.objects.append(far)
    outcome = run_frames(make(predictor, scene.lane_map), [encode_perception(f) for f in frames])[-1]
    far_prediction = next(o for o in outcome.prediction.objects if o.object_id == "far")
    assert far_prediction.fallback and far_prediction.modes[0].lane_id is None
    np.testing.assert_allclose(far_prediction.modes[0].xy[-1], [1e5 + 24.0 + 30.0, 1e5], atol=0.5)


def test_malformed_frames_are_counted_and_never_stop_the_next_frame(scene, predictor):
    payloads = scene_payloads(scene, 12)
    payloads[5:5] = [b"{broken", b'{"schema": "x"}', b"\x00" * 10]
    pipe = make(predictor, scene.lane_map)
    outcomes = run_frames(pipe, payloads)
    assert [o.diagnostics.status for o in outcomes[5:8]] == ["malformed"] * 3
    assert outcomes[5].diagnostics.reason.startswith("not UTF-8 JSON")
    assert outcomes[8].prediction is not None and outcomes[-1].prediction is not None
    assert pipe.counters.malformed == 3 and pipe.counters.predicted == 12 and pipe.counters.received == 15


def test_a_frame_with_one_bad_object_still_predicts_the_others(scene, predictor):
    payloads = scene_payloads(scene, 15)
    body = orjson.loads(payloads[-1])
    body["objects"].append({"id": "bad", "x": "nowhere", "y": 0.0, "heading": 0.0})
    payloads[-1] = orjson.dumps(body)
    outcome = run_frames(make(predictor, scene.lane_map), payloads)[-1]
    assert [o.object_id for o in outcome.prediction.objects] == [o["id"] for o in body["objects"][:-1]]
    assert outcome.diagnostics.rejected == ["object bad: x is not a number"]


def test_stale_frames_are_tracked_but_not_predicted(scene, predictor):
    pipe = make(predictor, scene.lane_map)
    outcomes = run_frames(pipe, scene_payloads(scene, 15), stale={12, 13})
    assert outcomes[12].prediction is None and outcomes[12].diagnostics.status == "stale"
    assert outcomes[14].history.valid[:, -3:-1].any()  # the stale steps are in the history
    assert pipe.counters.stale == 2 and pipe.counters.predicted == 13



def test_the_diagnostics_count_track_restarts_and_dropped_tracks(scene, predictor):
    """A source that starts again with its clock set back (after more than drop_after_s without a new frame)
    restarts the tracks: every track it had is dropped, and the frame's diagnostics say so."""
    pipe = make(predictor, scene.lane_map)
    payloads = scene_payloads(scene, 5)
    now = time.time_ns()
    for rx, raw in enumerate(payloads):
        outcome = process_frame(pipe, Received(raw, now + rx * 100_000_000, rx))
    tracked = len(pipe.tracks.tracks)
    assert tracked > 0 and outcome.diagnostics.counters.track_restarts == 0
    late_start = now + 4 * 100_000_000 + int(load_config(DEFAULT_CONFIG).tracks.drop_after_s * 1e9) + 200_000_000
    again = process_frame(pipe, Received(payloads[0], late_start, len(payloads)))
    assert again.diagnostics.status == "predicted"
    assert again.diagnostics.counters.track_restarts == 1 and again.diagnostics.counters.dropped_tracks == tracked
    assert orjson.loads(again.diagnostics.encode())["counters"]["dropped_tracks"] == tracked


def test_the_diagnostics_record_is_the_schema_then_every_field_in_order(scene, predictor):
    pipe = make(predictor, scene.lane_map)
    now = time.time_ns()
    for rx, raw in enumerate(scene_payloads(scene, 3)):
        diagnostics = process_frame(pipe, Received(raw, now + rx * 100_000_000, rx)).diagnostics
    malformed = process_frame(pipe, Received(b"{", now + 3 * 100_000_000, 3)).diagnostics
    record = orjson.loads(diagnostics.encode())
    assert record == {"schema": DIAGNOSTICS_SCHEMA, **dataclasses.asdict(diagnostics)}
    assert list(record) == ["schema", *(f.name for f in dataclasses.fields(diagnostics))]
    assert record["counters"]["received"] == 3 and record["stages_ms"]["lanes"] > 0
    for d in (diagnostics, malformed):  # the bytes of a dict of the fields, as the record was written before
        fields = {f.name: getattr(d, f.name) for f in dataclasses.fields(d)}
        assert d.encode() == orjson.dumps({"schema": DIAGNOSTICS_SCHEMA, **fields})


def test_a_counters_snapshot_is_dataclasses_replace_s_copy_and_later_counts_leave_it_alone():
    counters = RuntimeCounters(received=7, predicted=5, fallback_objects=3, fallback_reasons={"class": 2, "no_lane": 1})
    snapshot = counters.snapshot()
    assert snapshot == dataclasses.replace(counters, fallback_reasons=dict(counters.fallback_reasons))
    counters.received += 1
    counters.fallback_reasons["class"] += 1
    assert snapshot.received == 7 and snapshot.fallback_reasons == {"class": 2, "no_lane": 1}
