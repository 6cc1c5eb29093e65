"""Replay's match rule (recorded prediction payloads against the replayed frames) and its observed futures."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from edge_pred.runtime.messages import PredictedMode, PredictedObject, PredictionFrame, encode_prediction
from edge_pred.runtime.replay import (PayloadMatch, RecordedLog, ReplayedFrame, ReplayRun, compare_frames, observed_tracks,
                                      read_log)


def prediction(latency_ms: float = 3.25, shift: float = 0.0, object_id: str = "17") -> PredictionFrame:
    rng = np.random.default_rng(0)
    modes = [PredictedMode(p, lane, np.round(rng.normal(size=(30, 2)) * 40 + [5.0e5, 4.0e6] + shift, 3),
                           np.round(np.abs(rng.normal(size=(30, 3))), 3)) for p, lane in ((0.75, "1203"), (0.25, None))]
    return PredictionFrame(5, 9, "abc", 0.1, latency_ms, [PredictedObject(object_id, False, modes)])


def replayed(frame: PredictionFrame) -> ReplayedFrame:
    return ReplayedFrame(rx_index=9, step=0, frame=None, history=None, prediction=frame, payload=encode_prediction(frame))


def test_the_same_objects_at_another_latency_match_exactly():
    assert compare_frames(encode_prediction(prediction(latency_ms=9.5)), replayed(prediction())) == PayloadMatch(True, 0.0)


def test_the_same_values_written_otherwise_are_decoded_and_match():
    recorded = json.loads(encode_prediction(prediction()))
    written_otherwise = json.dumps(dict(reversed(list(recorded.items()))), indent=1).encode()
    assert compare_frames(written_otherwise, replayed(prediction())) == PayloadMatch(True, 0.0)


def test_moved_paths_do_not_match_and_give_the_difference():
    result = compare_frames(encode_prediction(prediction(shift=0.01)), replayed(prediction()))
    assert not result.matched and result.max_abs_diff == pytest.approx(0.01, abs=1e-6)


def test_another_object_or_no_replayed_frame_is_an_infinite_difference():
    assert compare_frames(encode_prediction(prediction(object_id="18")), replayed(prediction())) == PayloadMatch(False, float("inf"))
    assert compare_frames(encode_prediction(prediction()), None) == PayloadMatch(False, float("inf"))


def test_a_replayed_frame_with_fewer_modes_does_not_match():
    fewer = prediction()
    fewer.objects[0] = dataclasses.replace(fewer.objects[0], modes=fewer.objects[0].modes[:1])
    assert compare_frames(encode_prediction(prediction()), replayed(fewer)).max_abs_diff == float("inf")


def test_a_future_is_the_next_30_observed_steps_and_none_with_any_unobserved():
    seen = {"a": {step: (float(step), -float(step)) for step in range(3, 72) if step != 40}, "b": {5: (1.0, 2.0)}}
    run = ReplayRun([], [], {}, 0.0, 0.0, 0.0, observed_tracks(seen))
    assert np.array_equal(run.future("a", 2), np.column_stack([np.arange(3.0, 33.0), -np.arange(3.0, 33.0)]))
    assert run.future("a", 9) is not None and run.future("a", 10) is None  # step 40 unobserved
    assert run.future("a", 41) is not None and run.future("a", 42) is None  # the last one is 71
    assert run.future("a", 1) is None and run.future("b", 4) is None and run.future("c", 0) is None


def write_log(path, use_chunking: bool = True) -> None:
    """A small serve-like log: the replay's three channels and a drawn scene, chunks of a few messages each."""
    from mcap.writer import CompressionType, Writer

    from edge_pred.runtime.messages import DIAGNOSTICS_SCHEMA, PERCEPTION_SCHEMA, PREDICTION_SCHEMA
    from edge_pred.runtime.recorder import METADATA_NAME

    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=2048, compression=CompressionType.ZSTD, use_chunking=use_chunking)
        writer.start()
        writer.add_metadata(METADATA_NAME, {"config": "{}", "model_sha256": "ab"})
        channels = {name: writer.register_channel(topic, "json", writer.register_schema(name, "jsonschema", b"{}"))
                    for name, topic in ((PERCEPTION_SCHEMA, "p"), (PREDICTION_SCHEMA, "q"), (DIAGNOSTICS_SCHEMA, "d"),
                                        ("foxglove.SceneUpdate", "/scene"))}
        rng = np.random.default_rng(1)
        for rx in (3, 0, 2, 1, 4):  # arrival indices out of order, as rotated files may hold them
            for name, data in ((PERCEPTION_SCHEMA, rng.bytes(300)), ("foxglove.SceneUpdate", rng.bytes(1500)),
                               (PREDICTION_SCHEMA, rng.bytes(700)), (DIAGNOSTICS_SCHEMA, json.dumps({"rx": rx}).encode())):
                writer.add_message(channels[name], log_time=1_000 + rx, publish_time=rx, data=data, sequence=rx)
        writer.finish()


def reference_log(path) -> RecordedLog:
    """The log as mcap's own iter_messages reads it (read_log before it read the chunks itself)."""
    from mcap.reader import make_reader

    from edge_pred.runtime.messages import DIAGNOSTICS_SCHEMA, PERCEPTION_SCHEMA, PREDICTION_SCHEMA
    from edge_pred.runtime.pipeline.records import Received

    recorded = RecordedLog({}, [], {}, {})
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        recorded.metadata = dict(next(iter(reader.iter_metadata())).metadata)
        for schema, _, message in reader.iter_messages(log_time_order=False):
            if schema.name == PERCEPTION_SCHEMA:
                recorded.perception.append(Received(raw=message.data, received_ns=message.log_time, rx_index=message.sequence))
            elif schema.name == PREDICTION_SCHEMA:
                recorded.predictions[message.sequence] = message.data
            elif schema.name == DIAGNOSTICS_SCHEMA:
                recorded.diagnostics[message.sequence] = json.loads(message.data)
    recorded.perception.sort(key=lambda r: r.rx_index)
    return recorded


@pytest.mark.parametrize("use_chunking", [True, False], ids=["chunked", "unchunked"])
def test_the_log_reads_as_mcaps_own_reader_reads_it(tmp_path, use_chunking):
    path = tmp_path / "serve.mcap"
    write_log(path, use_chunking)
    got, expected = read_log([path]), reference_log(path)
    assert got.metadata == expected.metadata and got.predictions == expected.predictions
    assert got.diagnostics == expected.diagnostics == {rx: {"rx": rx} for rx in range(5)}
    assert [(r.raw, r.received_ns, r.rx_index) for r in got.perception] == \
        [(r.raw, r.received_ns, r.rx_index) for r in expected.perception]
    assert [r.rx_index for r in got.perception] == list(range(5))


def test_a_batch_of_no_frames_is_refused_before_the_log_is_read(tmp_path, caplog):
    from edge_pred.cli import main

    assert main(["replay", str(tmp_path / "absent.mcap"), "--batch-frames", "0"]) == 2
    assert "--batch-frames must be 1 or more" in caplog.text
