"""Property-based fuzz (hypothesis) of the perception-frame decoder and of the whole frame path.

Generated frames mix valid objects (on and far off the demo map) with invalid ones (wrong types, missing
fields, NaN / inf spelt as strings, huge numbers, duplicated ids, non-objects) and whole payloads that are
not frames at all. The rules pinned: nothing but `MalformedFrame` ever comes out of the decoder, nothing
at all out of `process_frame`; every valid object of a frame is predicted, in frame order; every rejected
object is counted, with a reason. The last two run on both interfaces: as TrackedObjects (CDR), the invalid
objects are those CDR can carry (NaN, infinite or far-off positions, a NaN orientation, speeds over 200 m/s,
sizes out of (0, 100] m, duplicated UUIDs) and the broken payloads are cut short, of another encapsulation or
not CDR; the autoware decoder's any-payload rule is tests/reliability/test_autoware_bad_input.py's. CI runs EXAMPLES examples per property (default 40); the long mode for
docs/RELIABILITY.md sets EDGE_PRED_FUZZ_EXAMPLES and EDGE_PRED_FUZZ_REPORT (a JSON file of frame counts).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_pred.contract import PRED_STEPS
from edge_pred.errors import MalformedFrame
from edge_pred.runtime import messages
from edge_pred.runtime.autoware.messages import decode_tracked_objects, encode_tracked_objects, uuid_of
from edge_pred.runtime.autoware.types import PREDICTED_OBJECTS, type_store
from edge_pred.runtime.config import DEFAULT_CONFIG, load_config
from edge_pred.runtime.messages import PERCEPTION_SCHEMA, PerceptionFrame, PerceptionObject, decode_perception
from edge_pred.runtime.pipeline.records import MAX_REASONS, Received
from edge_pred.runtime.pipeline.stages import process_frame
from edge_pred.runtime.tracks import STEP_NS

EXAMPLES = int(os.environ.get("EDGE_PRED_FUZZ_EXAMPLES", "40"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SHIPPED = load_config(DEFAULT_CONFIG)
CAP_BYTES, CAP_OBJECTS = SHIPPED.budget.max_frame_bytes, SHIPPED.budget.max_objects
T0_NS = 1_700_000_000_000_000_000
LIMITS = {"x": 1e7, "y": 1e7, "heading": 100.0, "vx": 200.0, "vy": 200.0, "length": 100.0, "width": 100.0}
REQUIRED = ("id", "x", "y", "heading")

int64 = st.integers(-(2**63), 2**63 - 1)
json_scalars = st.none() | st.booleans() | int64 | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8)
json_values = st.recursive(json_scalars, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4), max_leaves=12)
non_numbers = st.none() | st.booleans() | st.text(max_size=6) | st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999"]) | st.lists(int64, max_size=2)


@dataclass
class Agent:
    """A vehicle moving at constant velocity from (x, y); `far` ones are kilometres off the map."""

    object_id: str
    x: float
    y: float
    heading: float
    speed: float
    far: bool

    def at(self, k: int, with_velocity: bool) -> dict:
        vx, vy = self.speed * math.cos(self.heading), self.speed * math.sin(self.heading)
        obj = {"id": self.object_id, "class": "vehicle", "x": self.x + vx * k * 0.1, "y": self.y + vy * k * 0.1,
               "heading": self.heading, "length": 4.5, "width": 1.8}
        if with_velocity:
            obj.update(vx=vx, vy=vy)
        return obj

    def tracked(self, k: int, with_velocity: bool) -> PerceptionObject:
        """The object at step k as sim encodes it into a TrackedObject (no velocity: a NaN twist)."""
        o = self.at(k, with_velocity)
        return PerceptionObject(o["id"], o["class"], o["x"], o["y"], o["heading"], o.get("vx", math.nan), o.get("vy", math.nan),
                                o["length"], o["width"])


@st.composite
def agents(draw, demo_lanes) -> list[Agent]:
    count = draw(st.integers(0, 12))
    out = []
    for i in range(count):
        far = draw(st.booleans()) and draw(st.booleans())  # a quarter of them
        if far:
            x, y = (draw(st.floats(1e4, 9e6)) * draw(st.sampled_from([-1, 1])) for _ in range(2))
            heading = draw(st.floats(-math.pi, math.pi))
        else:
            line = demo_lanes[draw(st.integers(0, len(demo_lanes) - 1))]
            j = draw(st.integers(0, len(line) - 2))
            (x0, y0), (x1, y1) = line[j], line[j + 1]
            x, y, heading = float(x0), float(y0), math.atan2(y1 - y0, x1 - x0)
        out.append(Agent(f"a{i}", x, y, heading, draw(st.floats(0.0, 25.0)), far))
    return out


@st.composite
def bad_object(draw, template: dict) -> object:
    """An object that the decoder must reject: one field broken, a required one missing, or no object."""
    obj = dict(template)
    how = draw(st.sampled_from(["type", "range", "missing", "id", "not_object"]))
    if how == "not_object":
        return draw(st.none() | int64 | st.text(max_size=5) | st.lists(int64, max_size=3))
    if how == "id":
        obj["id"] = draw(st.sampled_from(["", "x" * 129]) | int64 | st.none() | st.lists(st.text(max_size=2), max_size=2))
        return obj
    if how == "missing":
        del obj[draw(st.sampled_from(REQUIRED))]
        return obj
    key = draw(st.sampled_from(sorted(LIMITS)))
    if how == "type":
        obj[key] = draw(non_numbers)
    else:
        limit = LIMITS[key]
        low = 0.0 if key in ("length", "width") else None
        value = draw(st.floats(limit * 1.0001, 1e300) | st.floats(-1e300, -limit * 1.0001)) if low is None else draw(
            st.floats(limit * 1.0001, 1e300) | st.floats(-1e300, 0.0))
        obj[key] = value
    return obj


@dataclass
class Case:
    """One frame's payload and what the rules say must come of it (None: the whole payload is malformed)."""

    payload: bytes
    accepted: list[str] | None
    rejected: int


@st.composite
def frame_case(draw, k: int, crowd: list[Agent]) -> Case:
    """Frame k of the crowd, with bad and duplicated objects mixed in, or sometimes no frame at all."""
    top_level = draw(st.integers(0, 9))
    if top_level == 0:
        return Case(draw(st.binary(max_size=64) | json_values.map(orjson.dumps)), None, 0)
    items, labels = [], []  # label: the id of a valid object (its first occurrence is kept), None: invalid
    with_velocity = draw(st.booleans())
    for agent in crowd:
        obj = agent.at(k, with_velocity)
        for _ in range(draw(st.integers(0, 1))):
            items.append(draw(bad_object(obj)))
            labels.append(None)
        items.append(obj)
        labels.append(agent.object_id)
        if draw(st.integers(0, 7)) == 0:  # the same id again, elsewhere: a duplicate
            items.append({**obj, "x": obj["x"] + 3.0})
            labels.append(agent.object_id)
    order = draw(st.permutations(range(len(items))))
    items, labels = [items[i] for i in order], [labels[i] for i in order]
    seen: set[str] = set()
    accepted = []
    for label in labels:
        if label is not None and label not in seen:
            seen.add(label)
            accepted.append(label)
    body = {"schema": PERCEPTION_SCHEMA, "stamp_ns": T0_NS + k * STEP_NS, "seq": k, "frame_id": "map", "objects": items}
    if top_level == 1:  # a broken top level: the frame is dropped whole
        key = draw(st.sampled_from(["schema", "stamp_ns", "seq", "objects"]))
        body[key] = draw(json_scalars.filter(lambda v: not isinstance(v, int) or isinstance(v, bool)))
        return Case(orjson.dumps(body), None, 0)
    return Case(orjson.dumps(body), accepted, len(items) - len(accepted))


beyond = st.floats(1.0001e7, 1e300) | st.floats(-1e300, -1.0001e7) | st.sampled_from([math.nan, math.inf, -math.inf])
too_fast = st.floats(200.01, 1e300) | st.floats(-1e300, -200.01)  # finite: the twist's rotation keeps it over the cap
bad_size = st.floats(100.0001, 1e300) | st.floats(-1e300, 0.0) | st.just(math.nan)  # with the other side kept valid
CDR_BREAKS = {"x": beyond, "y": beyond, "heading": st.just(math.nan), "vx": too_fast, "vy": too_fast,
              "length": bad_size, "width": bad_size}


def broken(obj: PerceptionObject, key: str, value: float) -> PerceptionObject:
    """obj with field key set to value; a velocity broken alone gets a known other part (a NaN twist is an
    unknown velocity, which is valid)."""
    if key in ("vx", "vy"):
        obj = replace(obj, vx=0.0 if math.isnan(obj.vx) else obj.vx, vy=0.0 if math.isnan(obj.vy) else obj.vy)
    return replace(obj, **{key: value})


@st.composite
def cdr_frame_case(draw, k: int, crowd: list[Agent]) -> Case:
    """Frame k of the crowd as TrackedObjects, objects with one field CDR_BREAKS breaks and duplicated UUIDs
    mixed in; or sometimes a payload that is no such CDR (cut short, another encapsulation, other bytes)."""
    top_level = draw(st.integers(0, 9))
    items, labels = [], []  # label: the UUID hex of a valid object (its first occurrence is kept), None: invalid
    with_velocity = draw(st.booleans())
    for agent in crowd:
        obj = agent.tracked(k, with_velocity)
        for _ in range(draw(st.integers(0, 1))):
            key = draw(st.sampled_from(sorted(CDR_BREAKS)))
            items.append(broken(obj, key, draw(CDR_BREAKS[key])))
            labels.append(None)
        items.append(obj)
        labels.append(uuid_of(agent.object_id).hex())
        if draw(st.integers(0, 7)) == 0:  # the same UUID again, elsewhere: a duplicate
            items.append(replace(obj, x=obj.x + 3.0))
            labels.append(uuid_of(agent.object_id).hex())
    order = draw(st.permutations(range(len(items))))
    payload = encode_tracked_objects(PerceptionFrame(T0_NS + k * STEP_NS, k, "map", [items[i] for i in order]))
    if top_level == 0:
        how = draw(st.sampled_from(["cut", "encapsulation", "bytes"]))
        if how == "cut":
            return Case(payload[:draw(st.integers(0, len(payload) - 1))], None, 0)
        if how == "encapsulation":  # big-endian CDR, XCDR2
            return Case(draw(st.sampled_from([b"\x00\x00", b"\x00\x07"])) + payload[2:], None, 0)
        return Case(draw(st.binary(max_size=64).filter(lambda b: b[:2] != payload[:2])), None, 0)
    accepted = list(dict.fromkeys(labels[i] for i in order if labels[i] is not None))
    return Case(payload, accepted, len(items) - len(accepted))


CASES = {"edge_pred": frame_case, "autoware": cdr_frame_case}
DECODERS = {"edge_pred": lambda payload: decode_perception(payload, CAP_BYTES, CAP_OBJECTS),
            "autoware": lambda payload: decode_tracked_objects(payload, CAP_BYTES, CAP_OBJECTS, 0)}


def published_ids(interface: str, payload: bytes) -> list[str]:
    """The object ids of a published prediction payload, read by the interface's own format (for CDR: rosbags)."""
    if interface == "autoware":
        return [bytes(o.object_id.uuid).hex() for o in type_store().deserialize_cdr(payload, PREDICTED_OBJECTS).objects]
    return [o.object_id for o in messages.decode_prediction(payload).objects]


@pytest.fixture(scope="module")
def demo_lanes(demo_map) -> list[np.ndarray]:
    return [lane.centerline for lane in demo_map.lanes.values()]


@pytest.fixture(scope="module")
def tally():
    """Frames run through each property; written to EDGE_PRED_FUZZ_REPORT at the end when it is set."""
    counts = {"decoder_frames": 0, "path_frames": 0, "path_predicted": 0, "path_malformed": 0,
              "objects_predicted": 0, "objects_rejected": 0, "fallback_objects": 0, "max_frame_ms": 0.0, "max_frame_cpu_ms": 0.0}
    yield counts
    if os.environ.get("EDGE_PRED_FUZZ_REPORT"):
        Path(os.environ["EDGE_PRED_FUZZ_REPORT"]).write_text(json.dumps({"examples": EXAMPLES, **counts}, indent=2) + "\n")


@FUZZ
@given(payload=st.binary(max_size=256) | json_values.map(orjson.dumps))
def test_the_decoder_answers_any_payload_with_a_frame_or_a_named_reason(payload, tally):
    """JSON only: its values are JSON's; the CDR decoder's is test_autoware_bad_input.py's mutated CDR."""
    tally["decoder_frames"] += 1
    try:
        frame = decode_perception(payload, CAP_BYTES, CAP_OBJECTS)
    except MalformedFrame as exc:
        assert exc.reason
        return
    assert len({o.object_id for o in frame.objects}) == len(frame.objects)
    for obj in frame.objects:
        assert all(math.isfinite(getattr(obj, key)) for key in ("x", "y", "heading", "length", "width"))


@FUZZ
@given(data=st.data())
def test_the_decoder_keeps_exactly_the_valid_first_occurrences_and_names_every_rejection(data, demo_lanes, tally, interface):
    crowd = data.draw(agents(demo_lanes))
    case = data.draw(CASES[interface](0, crowd))
    decode = DECODERS[interface]
    tally["decoder_frames"] += 1
    if case.accepted is None:
        with pytest.raises(MalformedFrame):
            decode(case.payload)
        return
    frame = decode(case.payload)
    assert [o.object_id for o in frame.objects] == case.accepted
    assert frame.rejected_count == len(frame.rejected) == case.rejected
    assert all(reason.strip() for reason in frame.rejected)
    kinematics = np.array([(o.x, o.y, o.heading, o.vx, o.vy) for o in frame.objects]).reshape(-1, 5)
    np.testing.assert_array_equal(frame.object_kinematics(), kinematics)  # the tracks' input: the objects' own numbers


@FUZZ
@given(data=st.data())
def test_every_valid_object_of_every_frame_is_predicted_and_every_drop_counted(data, demo_lanes, new_pipeline, tally, interface):
    crowd = data.draw(agents(demo_lanes))
    frames = data.draw(st.integers(1, 14))
    pipe = new_pipeline(interface)
    expected_rejected = malformed = 0
    for k in range(frames):
        case = data.draw(CASES[interface](k, crowd))
        start = time.perf_counter()
        outcome = process_frame(pipe, Received(case.payload, time.time_ns(), k))
        tally["max_frame_ms"] = max(tally["max_frame_ms"], (time.perf_counter() - start) * 1e3)
        if outcome.diagnostics.cpu_ms > tally["max_frame_cpu_ms"]:
            tally["max_frame_cpu_ms"], tally["slowest_frame_stages_ms"] = outcome.diagnostics.cpu_ms, outcome.diagnostics.stages_ms
            tally["slowest_frame_objects"] = outcome.diagnostics.objects
        diagnostics = outcome.diagnostics
        if case.accepted is None:
            assert diagnostics.status == "malformed" and diagnostics.reason and outcome.prediction is None
            malformed += 1
            continue
        assert diagnostics.status == "predicted", diagnostics.reason
        objects = outcome.prediction.objects
        assert [o.object_id for o in objects] == case.accepted
        assert diagnostics.rejected_objects == case.rejected and len(diagnostics.rejected) == min(case.rejected, MAX_REASONS)
        expected_rejected += case.rejected
        far = {uuid_of(a.object_id).hex() if interface == "autoware" else a.object_id for a in crowd if a.far}
        for obj in objects:
            assert obj.modes and abs(sum(m.prob for m in obj.modes) - 1.0) < 1e-4
            assert all(m.xy.shape == (PRED_STEPS, 2) and np.isfinite(m.xy).all() for m in obj.modes)
            assert obj.fallback or obj.object_id not in far
        assert published_ids(interface, outcome.payload) == case.accepted  # the published bytes are a valid prediction
        tally["objects_predicted"] += len(objects)
        tally["fallback_objects"] += sum(o.fallback for o in objects)
    counters = pipe.counters
    assert counters.received == frames and counters.malformed == malformed and counters.predicted == frames - malformed
    assert counters.rejected_objects == expected_rejected
    tally["path_frames"] += frames
    tally["path_predicted"] += counters.predicted
    tally["path_malformed"] += malformed
    tally["objects_rejected"] += expected_rejected


def test_a_50_mb_payload_is_refused_by_the_cap_without_being_parsed(monkeypatch, new_pipeline):
    """JSON only: the JSON parser is what it must not reach (the CDR cap: test_autoware_bad_input.py)."""
    payload = b'{"schema": "%s", "objects": [' % PERCEPTION_SCHEMA.encode() + b" " * (50 << 20) + b"]}"

    def no_parsing(_raw):
        raise AssertionError("a payload over the cap reached the JSON parser")

    monkeypatch.setattr(messages.orjson, "loads", no_parsing)
    pipe = new_pipeline()
    start = time.perf_counter()
    outcome = process_frame(pipe, Received(payload, time.time_ns(), 0))
    assert time.perf_counter() - start < 0.05
    assert outcome.diagnostics.status == "malformed"
    assert outcome.diagnostics.reason == f"payload of {len(payload)} bytes is over the {CAP_BYTES}-byte cap"
    assert pipe.counters.malformed == 1


def test_a_frame_of_10000_objects_predicts_the_first_max_objects_and_counts_the_rest(new_pipeline, demo_lanes):
    """JSON only: 10,000 TrackedObjects are over the byte cap, test_autoware_bad_input.py pins both limits there."""
    line = demo_lanes[0]
    heading = math.atan2(line[1, 1] - line[0, 1], line[1, 0] - line[0, 0])
    crowd = [Agent(str(i), float(line[0, 0]) + 0.01 * i, float(line[0, 1]), heading, 10.0, False) for i in range(10_000)]
    payload = orjson.dumps({"schema": PERCEPTION_SCHEMA, "stamp_ns": T0_NS, "seq": 0, "objects": [a.at(0, True) for a in crowd]})
    assert len(payload) < CAP_BYTES
    pipe = new_pipeline()
    outcome = process_frame(pipe, Received(payload, time.time_ns(), 0))
    assert [o.object_id for o in outcome.prediction.objects] == [str(i) for i in range(CAP_OBJECTS)]
    assert outcome.diagnostics.rejected == [f"{10_000 - CAP_OBJECTS} object(s) after the first {CAP_OBJECTS}: over the {CAP_OBJECTS}-object cap"]
    assert pipe.counters.rejected_objects == 10_000 - CAP_OBJECTS
    assert sum(o.fallback for o in outcome.prediction.objects) == CAP_OBJECTS  # no history yet: constant velocity
