"""Perception-frame decoding: strict, capped before parsing, bad objects rejected alone."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import astuple

import numpy as np
import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_pred.errors import MalformedFrame
from edge_pred.runtime import messages
from edge_pred.runtime.messages import (
    PERCEPTION_SCHEMA,
    PredictedMode,
    PredictedObject,
    PredictionFrame,
    decode_perception,
    decode_prediction,
    encode_prediction,
    kinematics_of,
)

CAP_BYTES, CAP_OBJECTS = 100_000, 50


def frame_bytes(objects: list, **top) -> bytes:
    body = {"schema": PERCEPTION_SCHEMA, "stamp_ns": 1_700_000_000_000_000_000, "seq": 7, "frame_id": "map", "objects": objects}
    body.update(top)
    return orjson.dumps(body)


def car(object_id: str, **fields) -> dict:
    obj = {"id": object_id, "class": "vehicle", "x": 12.3, "y": -4.5, "heading": 1.57, "vx": 5.0, "vy": 0.1,
           "length": 4.5, "width": 1.9}
    obj.update(fields)
    return obj


def test_design_example_frame_decodes_with_every_field():
    frame = decode_perception(frame_bytes([car("17")]), CAP_BYTES, CAP_OBJECTS)
    obj = frame.objects[0]
    assert (frame.stamp_ns, frame.seq, frame.frame_id) == (1_700_000_000_000_000_000, 7, "map")
    assert (obj.object_id, obj.x, obj.y, obj.heading, obj.vx, obj.vy, obj.length, obj.width) == (
        "17", 12.3, -4.5, 1.57, 5.0, 0.1, 4.5, 1.9)
    assert frame.rejected == []


def test_unknown_fields_are_ignored_and_missing_velocity_is_nan():
    obj = car("3", colour="red", extra={"nested": [1, 2]})
    del obj["vx"], obj["vy"]
    frame = decode_perception(frame_bytes([obj], producer="lidar-7"), CAP_BYTES, CAP_OBJECTS)
    assert math.isnan(frame.objects[0].vx) and math.isnan(frame.objects[0].vy)
    assert frame.objects[0].x == 12.3


def test_oversize_payload_is_refused_before_parsing():
    huge = b"{" + b" " * (CAP_BYTES + 10)  # not even JSON: the cap must answer first
    with pytest.raises(MalformedFrame, match="over the 100000-byte cap"):
        decode_perception(huge, CAP_BYTES, CAP_OBJECTS)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"not json", "not UTF-8 JSON"),
        (b"\xff\xfe", "not UTF-8 JSON"),
        (b"[1, 2]", "not a JSON object"),
        (frame_bytes([], schema="other/1"), "schema is 'other/1'"),
        (frame_bytes([], stamp_ns="soon"), "stamp_ns is not an integer"),
        (frame_bytes([], stamp_ns=-5), "stamp_ns=-5 out of range"),
        (frame_bytes([], seq=True), "seq is not an integer"),
        (frame_bytes({"id": "1"}), "objects is not a list"),
        (b'{"schema": "edge_pred.PerceptionFrame/1", "stamp_ns": 1, "seq": 1, "objects": [{"id": "1", "x": NaN}]}', "not UTF-8 JSON"),
    ],
)
def test_malformed_frames_raise_a_named_reason(payload, reason):
    with pytest.raises(MalformedFrame) as info:
        decode_perception(payload, CAP_BYTES, CAP_OBJECTS)
    assert reason in info.value.reason


def test_a_bad_object_is_rejected_alone_and_the_others_are_kept():
    objects = [car("1"), car("2", x="far"), car("3", y=1e12), {"x": 1.0}, car("1"), car("4", heading=None), car("5")]
    frame = decode_perception(frame_bytes(objects), CAP_BYTES, CAP_OBJECTS)
    assert [o.object_id for o in frame.objects] == ["1", "5"]
    assert len(frame.rejected) == 5
    assert any("object 2: x is not a number" in r for r in frame.rejected)
    assert any("duplicate id" in r for r in frame.rejected)
    assert any("object 4: missing heading" in r for r in frame.rejected)


def test_objects_beyond_the_cap_are_rejected_and_counted():
    frame = decode_perception(frame_bytes([car(str(i)) for i in range(CAP_OBJECTS + 3)]), CAP_BYTES * 10, CAP_OBJECTS)
    assert len(frame.objects) == CAP_OBJECTS
    assert frame.rejected_count == 3 and "3 object(s) after the first 50: over the 50-object cap" in frame.rejected


def test_prediction_frame_round_trips_through_its_json():
    xy = np.round(np.random.default_rng(0).normal(size=(30, 2)) * 40 + [5.0e5, 4.0e6], 3)  # UTM-sized coordinates
    sigma = np.abs(xy[:, :1]).repeat(3, axis=1) / 100
    frame = PredictionFrame(5, 9, "abc", 0.1, 3.25, [PredictedObject("17", False, [PredictedMode(0.7, "1203", xy, sigma)])])
    back = decode_prediction(encode_prediction(frame))
    assert (back.stamp_ns, back.source_seq, back.model_sha256, back.latency_ms) == (5, 9, "abc", 3.25)
    mode = back.objects[0].modes[0]
    assert mode.lane_id == "1203" and mode.prob == pytest.approx(0.7)
    np.testing.assert_array_equal(mode.xy, xy)
    np.testing.assert_array_equal(mode.sigma, sigma)


def _item_by_item(items: list) -> tuple[list, list[str]]:
    """The objects and reasons of the rules applied to one item after the other (`_checked_object` per item,
    then the ids seen before rejected): what the decode, by its fast path or not, must give."""
    objects, rejected, seen = [], [], set()
    for item in items:
        try:
            obj = messages._checked_object(item)
        except MalformedFrame as exc:
            rejected.append(exc.reason)
            continue
        if obj.object_id in seen:
            rejected.append(f"object {obj.object_id}: duplicate id in the frame")
        else:
            seen.add(obj.object_id)
            objects.append(obj)
    return objects, rejected


def _typed(obj) -> list[tuple[type, str]]:
    return [(type(v), repr(v)) for v in astuple(obj)]  # NaN equal to NaN, 1 unequal to 1.0


any_value = st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.text(max_size=3) | st.lists(st.integers(-5, 5), max_size=2)
number = st.floats(-300.0, 300.0) | st.floats(allow_nan=False, allow_infinity=False) | st.integers(-5, 200) | any_value
object_id = st.sampled_from(["1", "2", "3", "", "x" * 128, "x" * 129]) | any_value


@st.composite
def perception_item(draw) -> object:
    """An item of a frame's object list: mostly what a sender writes (every number a float), else any mix."""
    if draw(st.integers(0, 19)) == 0:
        return draw(any_value)
    item = {"id": draw(st.sampled_from([str(i) for i in range(40)]))}  # an id twice now and then
    for key in ("x", "y", "heading", "vx", "vy", "length", "width"):
        item[key] = draw(st.floats(0.5, 50.0))
    for key in draw(st.sampled_from([(), ("vx", "vy"), ("vx",), ("vy",)])):  # velocity given, left out, half given
        del item[key]
    for _ in range(draw(st.integers(0, 2))):
        key = draw(st.sampled_from(["id", "class", "x", "y", "heading", "vx", "vy", "length", "width", "extra"]))
        if draw(st.integers(0, 3)) == 0:
            item.pop(key, None)
        else:
            item[key] = draw(object_id if key == "id" else st.text(max_size=40) | any_value if key == "class" else number)
    return item


@given(st.lists(perception_item(), max_size=12))
@settings(max_examples=300, deadline=None)
def test_the_decode_is_the_rules_applied_item_by_item_kinematics_included(items):
    frame = decode_perception(frame_bytes(items), CAP_BYTES * 10, CAP_OBJECTS)
    objects, rejected = _item_by_item(orjson.loads(frame_bytes(items))["objects"])
    assert [_typed(o) for o in frame.objects] == [_typed(o) for o in objects]
    assert frame.rejected == rejected and frame.rejected_count == len(rejected)
    assert frame.kinematics.flags.c_contiguous and frame.kinematics.dtype == np.float64
    np.testing.assert_array_equal(frame.kinematics.view(np.int64), kinematics_of(objects).view(np.int64))


def test_a_copy_of_a_decoded_frame_with_other_objects_reads_their_kinematics():
    frame = decode_perception(frame_bytes([car("1"), car("2", x=7.5)]), CAP_BYTES, CAP_OBJECTS)
    np.testing.assert_array_equal(frame.object_kinematics()[:, 0], [12.3, 7.5])
    fewer = dataclasses.replace(frame, objects=frame.objects[1:])
    assert fewer.kinematics is None and fewer.object_kinematics().tolist() == [[7.5, -4.5, 1.57, 5.0, 0.1]]


@given(st.lists(perception_item(), max_size=12))
@settings(max_examples=100, deadline=None)
def test_a_decoded_frames_ids_and_classes_are_its_objects(items):
    frame = decode_perception(frame_bytes(items), CAP_BYTES * 10, CAP_OBJECTS)
    ids, classes = frame.object_ids(), frame.object_classes()  # the columns, read before the objects are made
    assert ids == [o.object_id for o in frame.objects] and classes == [o.object_class for o in frame.objects]
    other = dataclasses.replace(frame, objects=frame.objects[::-1])
    assert other.object_ids() == ids[::-1] and other.object_classes() == classes[::-1]


@pytest.mark.parametrize("key", ["x", "y", "heading", "vx", "vy", "length", "width"])
def test_a_well_formed_frame_with_one_number_at_or_past_its_limit_decodes_as_item_by_item(key):
    limit = {"x": 1e7, "y": 1e7, "heading": 100.0, "vx": 200.0, "vy": 200.0, "length": 100.0, "width": 100.0}[key]
    for value in (limit, -limit, limit * (1 + 1e-15), -limit * (1 + 1e-15), 0.0, -0.0, 5e-324, 1e308):
        items = [car("1"), car("2", **{key: value}), car("3")]
        frame = decode_perception(frame_bytes(items), CAP_BYTES, CAP_OBJECTS)
        objects, rejected = _item_by_item(orjson.loads(frame_bytes(items))["objects"])
        assert [_typed(o) for o in frame.objects] == [_typed(o) for o in objects] and frame.rejected == rejected, value
