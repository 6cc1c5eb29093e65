"""Bad input on the autoware interface: counted and dropped or sent to the fallback, never fatal.

In process (the pipeline with the autoware codec): mutated and truncated CDR (hypothesis), NaN poses, zero
quaternions, duplicated UUIDs, 10,000 objects. Over the wire (serve in Autoware mode on loopback): a sample
with another type hash, one without an attachment, truncated CDR, then good frames, which are predicted."""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_pred.errors import MalformedFrame
from edge_pred.runtime.autoware.messages import encode_tracked_objects, uuid_of
from edge_pred.runtime.autoware.rmw_zenoh import Attachment, topic_key
from edge_pred.runtime.autoware.types import TRACKED_OBJECTS
from edge_pred.runtime.config import DEFAULT_CONFIG
from edge_pred.runtime.messages import PerceptionFrame, PerceptionObject
from edge_pred.runtime.pipeline.records import Received
from edge_pred.runtime.pipeline.stages import process_frame
from edge_pred.runtime.zenoh_session import connect_config, open_session, wait_for_port
from tests.reliability.conftest import AUTOWARE
from tests.runtime.conftest import serve_process, stop_serve

T0_NS = 1_700_000_000_000_000_000
TOPIC = AUTOWARE.interface.tracked_objects
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def frame(step: int, count: int = 5, **changes) -> PerceptionFrame:
    objects = [PerceptionObject(f"v{i}", "vehicle", 10.0 * i + step, 2.0, 0.0, 10.0, 0.0, 4.5, 1.8) for i in range(count)]
    for i, values in changes.items():
        objects[int(i[1:])] = replace(objects[int(i[1:])], **values)
    return PerceptionFrame(T0_NS + step * 100_000_000, step, "map", objects)


@pytest.fixture
def autoware_pipeline(new_pipeline):
    return new_pipeline("autoware")


@FUZZ
@given(cuts=st.lists(st.integers(0, 10**6), min_size=1, max_size=4), flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6))
def test_mutated_cdr_is_never_fatal_and_only_ever_malformed(autoware_pipeline, cuts, flips):
    """The pipeline lives across hypothesis's examples: each example's frame is a step after the last, so an
    intact payload is predicted; a mutated stamp may also make a frame late or a duplicate of an earlier one."""
    step = autoware_pipeline.counters.received
    payload = bytearray(encode_tracked_objects(frame(step, 4)))
    for at, value in flips:
        payload[at % len(payload)] = value
    kept = max(cuts) % (len(payload) + 1)
    intact = not flips and kept == len(payload)
    payload = bytes(payload[:kept])
    outcome = process_frame(autoware_pipeline, Received(payload, time.time_ns(), step))
    assert outcome.diagnostics.status in ("predicted", "malformed", "late", "duplicate")
    if outcome.diagnostics.status == "malformed":
        assert outcome.diagnostics.reason
    if intact:
        assert outcome.diagnostics.status == "predicted"


def test_nan_poses_zero_quaternions_and_duplicated_uuids_are_rejected_the_rest_predicted(autoware_pipeline):
    bad = frame(0, 6, o1={"x": math.nan}, o3={"object_id": "v2"})
    payload = bytearray(encode_tracked_objects(bad))
    # a zero quaternion for object 4: its orientation z, w (doubles 5 and 6 of its kinematics) set to 0
    from edge_pred.runtime.autoware.messages import _scan

    kinematics_at = int(_scan(bytes(payload), 24, 6).kinematics[4])
    payload[kinematics_at + 40:kinematics_at + 56] = bytes(16)
    outcome = process_frame(autoware_pipeline, Received(bytes(payload), time.time_ns(), 0))
    d = outcome.diagnostics
    assert d.status == "predicted" and d.rejected_objects == 3 and d.objects == 3
    reasons = " | ".join(d.rejected)
    assert "position (nan, 2.0) out of range" in reasons and "duplicate UUID" in reasons and "zero quaternion" in reasons
    assert [o.object_id for o in outcome.prediction.objects] == [uuid_of(f"v{i}").hex() for i in (0, 2, 5)]


def test_ten_thousand_objects_are_refused_by_size_and_three_thousand_capped_and_counted(autoware_pipeline):
    huge = encode_tracked_objects(frame(0, 10_000))  # about 1 KB a TrackedObject: 10.7 MB, over max_frame_bytes
    outcome = process_frame(autoware_pipeline, Received(huge, time.time_ns(), 0))
    assert outcome.diagnostics.status == "malformed" and "over the 4000000-byte cap" in outcome.diagnostics.reason
    outcome = process_frame(autoware_pipeline, Received(encode_tracked_objects(frame(1, 3000)), time.time_ns(), 1))
    cap = AUTOWARE.budget.max_objects
    assert outcome.diagnostics.status == "predicted" and len(outcome.prediction.objects) == cap
    assert outcome.diagnostics.rejected_objects == 3000 - cap


def test_over_the_wire_a_wrong_hash_a_missing_attachment_and_truncated_cdr_are_counted_and_serving_goes_on(
        tmp_path, cv_model, loopback_zenoh):
    zenoh_config, port = loopback_zenoh
    config = tmp_path / "serve.toml"
    config.write_text((DEFAULT_CONFIG.parent / "serve-autoware.toml").read_text()
                      .replace('path = "demo_map.json"', f'path = "{DEFAULT_CONFIG.parent / "demo_map.json"}"')
                      .replace('path = "../export/lane_attention.onnx"', f'path = "{cv_model}"')
                      .replace("enabled = true", "enabled = false"))
    diagnostics: list[dict] = []
    with serve_process([sys.executable, "-m", "edge_pred.cli", "serve", "--config", str(config), "--zenoh-config",
                        str(zenoh_config), "--budget-ms", "1000", "--duration", "90"]) as serve:
        wait_for_port(port, 60)
        session = open_session(connect_config(zenoh_config))
        session.declare_subscriber(AUTOWARE.topics.diagnostics, lambda s: diagnostics.append(json.loads(s.payload.to_bytes())))
        good = session.declare_publisher(topic_key(0, TOPIC, TRACKED_OBJECTS))
        wrong = session.declare_publisher(topic_key(0, TOPIC, TRACKED_OBJECTS, "RIHS01_" + "ab" * 32))
        deadline = time.monotonic() + 60
        while not good.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        attach = lambda k: Attachment(k, time.time_ns(), bytes(16)).encode()
        wrong.put(encode_tracked_objects(frame(0)), attachment=attach(1))
        time.sleep(0.3)
        good.put(encode_tracked_objects(frame(1)))  # no attachment
        time.sleep(0.3)
        good.put(encode_tracked_objects(frame(2))[:100], attachment=attach(2))
        time.sleep(0.3)
        for step in range(3, 8):
            good.put(encode_tracked_objects(frame(step)), attachment=attach(step))
            time.sleep(0.2)
        time.sleep(1.0)
        session.close()
        output = stop_serve(serve)
    assert serve.returncode == 0, output
    statuses = [d["status"] for d in diagnostics]
    assert statuses[:3] == ["malformed"] * 3 and statuses[3:] == ["predicted"] * 5, statuses
    reasons = [d["reason"] for d in diagnostics[:3]]
    assert "type hash RIHS01_abab" in reasons[0] and "no rmw_zenoh attachment" in reasons[1] and "do not fit in the 100-byte payload" in reasons[2]
    assert diagnostics[-1]["counters"]["malformed"] == 3 and diagnostics[-1]["counters"]["predicted"] == 5
