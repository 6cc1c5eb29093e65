"""The hot path's state for a serve config (`make_pipeline`: serve and replay build it the same way), and the
process settings both apply before their first frame."""

from __future__ import annotations

import gc

from edge_pred.baselines import KalmanCvPredictor
from edge_pred.contract import DT_S
from edge_pred.runtime.pipeline.records import BudgetPolicy, Limits, Sink
from edge_pred.runtime.pipeline.stages import Pipeline
from edge_pred.runtime.tracks import TrackTable

YOUNG_GC_THRESHOLD = 10_000  # net new container objects that set off a young collection (Python's default: 700)


def make_pipeline(config, lane_map, predictor, budget: BudgetPolicy, sink: Sink) -> Pipeline:
    """The hot path's state for a config (a ServeConfig), held to what the model was trained for (its
    manifest's ModelScope: classes, min_history, max_lanes, velocities), with the codec of the config's
    interface."""
    b = config.budget
    scope = predictor.manifest.scope
    if config.interface.kind == "autoware":
        from edge_pred.runtime.autoware.messages import AutowareCodec

        codec = AutowareCodec()
    else:
        from edge_pred.runtime.json_codec import JsonCodec

        codec = JsonCodec()
    return Pipeline(
        tracks=TrackTable(max(1, round(config.tracks.drop_after_s / DT_S)), derive_velocities=scope.velocities == "backward"),
        lane_map=lane_map,
        predictor=predictor,
        fallback=KalmanCvPredictor(),
        model_sha256=predictor.sha256,
        limits=Limits(max_agents=b.max_agents, max_objects=b.max_objects, max_frame_bytes=b.max_frame_bytes),
        budget=budget,
        sink=sink,
        codec=codec,
        scope=scope,
    )


def settle_garbage_collector() -> None:
    """Before the first frame: collect, then move every object alive now (modules, map, model session,
    pipeline) out of the collector's reach, so that a full collection scans only what was created since;
    and raise the young generation's threshold to YOUNG_GC_THRESHOLD, so that the short-lived objects of a
    frame (predicted modes, their JSON dicts: more than the default 700 alive at once) do not set off
    collections inside it."""
    gc.collect()
    gc.freeze()
    _, middle, old = gc.get_threshold()
    gc.set_threshold(YOUNG_GC_THRESHOLD, middle, old)
