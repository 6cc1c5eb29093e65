"""The `edge_pred` interface's codec: the JSON perception and prediction frames of DESIGN.md (`messages`),
the prediction written from the pipeline's arrays (`PathBatch`) by one kernel call per batch (each object's
text, `kernels.paths.objects_json`), its objects' texts copied once, into the payload, byte for byte what
orjson writes for the same frame (`encode_prediction`)."""

from __future__ import annotations

import numpy as np
import orjson

from edge_pred.kernels.paths import objects_json
from edge_pred.runtime.messages import (
    PROB_DECIMALS,
    XY_DECIMALS,
    PerceptionFrame,
    PredictionFrame,
    decode_perception,
    encode_prediction,
    object_json,
)
from edge_pred.runtime.pipeline.records import Limits, PathBatch, Received

def object_texts(batch: PathBatch) -> list[bytes | memoryview]:
    """Each object's JSON text: the kernel's (a view into its output), or orjson's for an object with a value
    the kernel does not write (NaN, a value finer than XY_DECIMALS)."""
    strings = np.frombuffer(orjson.dumps(batch.object_ids + batch.lane_names), dtype=np.uint8)  # ids' texts, one call
    text, ends = objects_json(strings, batch.fallback, np.ascontiguousarray(batch.prob, dtype=np.float64), PROB_DECIMALS,
                              np.ascontiguousarray(batch.lane_index, dtype=np.int64), np.ascontiguousarray(batch.xy),
                              np.ascontiguousarray(batch.sigma), XY_DECIMALS)
    view, bounds = memoryview(text), [0, *ends.tolist()]
    return [view[a:b] if b > a else _orjson_object(batch, r) for r, (a, b) in enumerate(zip(bounds, bounds[1:]))]


def _orjson_object(batch: PathBatch, row: int) -> bytes:
    obj = batch.predicted_object(row)
    return orjson.dumps(object_json(obj.object_id, obj.fallback, obj.modes), option=orjson.OPT_SERIALIZE_NUMPY)


def encode_prediction_batches(prediction: PredictionFrame, batches: list[PathBatch]) -> bytes:
    """The prediction frame's JSON payload, its objects written from the batches in frame order: the bytes
    `encode_prediction(prediction)` writes when prediction.objects are the batches' objects (the objects'
    texts copied once, into the payload)."""
    by_row: dict[int, bytes | memoryview] = {}
    for batch in batches:
        by_row.update(zip(batch.frame_rows.tolist(), object_texts(batch)))
    head = encode_prediction(PredictionFrame(prediction.stamp_ns, prediction.source_seq, prediction.model_sha256,
                                             prediction.dt_s, prediction.latency_ms, []))  # ... "objects":[]}
    separated: list[bytes | memoryview] = [b","] * (2 * len(by_row))  # text, comma, text, ..., comma
    separated[::2] = [by_row[row] for row in sorted(by_row)]
    return b"".join([head[:-2], *separated[:-1], b"]}"])


class JsonCodec:
    """The `edge_pred` interface: the JSON perception and prediction frames (messages.py)."""

    def decode(self, received: Received, limits: Limits) -> PerceptionFrame:
        return decode_perception(received.raw, limits.max_frame_bytes, limits.max_objects)

    def encode(self, prediction: PredictionFrame, frame: PerceptionFrame, batches: list[PathBatch]) -> bytes:
        return encode_prediction_batches(prediction, batches)
