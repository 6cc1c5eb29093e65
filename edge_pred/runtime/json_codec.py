"""The `edge_pred` interface's codec: the JSON perception and prediction frames of DESIGN.md (`messages`),
with each mode's paths written as JSON text by one kernel call per batch."""

from __future__ import annotations

import numpy as np
import orjson

from edge_pred.kernels.paths import decimal_json_lists
from edge_pred.runtime.messages import (
    XY_DECIMALS,
    PerceptionFrame,
    PredictionFrame,
    decode_perception,
    encode_prediction,
)
from edge_pred.runtime.pipeline.records import Limits, PathBatch, Received


def write_json_text(batch: PathBatch) -> None:
    """Sets each mode's xy_json and sigma_json: the text orjson would write for its arrays (None where a
    value is not a whole number of millimetres, e.g. NaN, and orjson has to write that array)."""
    modes = [mode for obj in batch.objects for mode in obj.modes]  # row-major, as the arrays
    for mode, xy_text, sigma_text in zip(modes, _json_texts(batch.xy), _json_texts(batch.sigma)):
        mode.xy_json, mode.sigma_json = xy_text, sigma_text


def _json_texts(values: np.ndarray) -> list[orjson.Fragment | None]:
    """Per (row, mode) of values (R, H, T, C), in that order, its JSON text or None."""
    text, ends = decimal_json_lists(values.reshape(-1, *values.shape[2:]), XY_DECIMALS)
    text, bounds = text.tobytes(), [0, *ends.tolist()]
    return [orjson.Fragment(text[a:b]) if b > a else None for a, b in zip(bounds, bounds[1:])]


class JsonCodec:
    """The `edge_pred` interface: the JSON perception and prediction frames (messages.py)."""

    def decode(self, received: Received, limits: Limits) -> PerceptionFrame:
        return decode_perception(received.raw, limits.max_frame_bytes, limits.max_objects)

    def encode(self, prediction: PredictionFrame, frame: PerceptionFrame, batches: list[PathBatch]) -> bytes:
        for batch in batches:
            write_json_text(batch)
        return encode_prediction(prediction)
