"""Predictor specs (`--predictor`) to predictor objects: `name` and `predict(FeatureBatch) -> Prediction`."""

from __future__ import annotations

import logging
from collections.abc import Iterable

from edge_pred.data.windows import LabelledSample
from edge_pred.prediction import Predictor

log = logging.getLogger(__name__)

PREDICTOR_SPECS = ("cv", "cv-fan", "lane-follow", "checkpoint:PATH", "onnx:PATH")


def make_predictor(spec: str, train_frames: Iterable[LabelledSample] | None = None) -> Predictor:
    """The predictor a spec names; `cv-fan` fits its probabilities on train_frames (consumed only then)."""
    from edge_pred.baselines import CvFanPredictor, KalmanCvPredictor, LaneFollowPredictor

    kind, sep, path = spec.partition(":")
    if spec == "cv":
        return KalmanCvPredictor()
    if spec == "lane-follow":
        return LaneFollowPredictor()
    if spec == "cv-fan":
        if train_frames is None:
            raise ValueError("cv-fan fits its mode probabilities on training frames; none were given")
        return CvFanPredictor.fit(train_frames)
    if kind == "checkpoint" and sep and path:
        from edge_pred.model.predictor import TorchPredictor

        return TorchPredictor(path)
    if kind == "onnx" and sep and path:
        from edge_pred.runtime.predictor import OnnxPredictor

        return OnnxPredictor(path)
    raise ValueError(f"unknown predictor {spec!r}; use one of {', '.join(PREDICTOR_SPECS)}")


def trained_max_lanes(spec: str) -> int | None:
    """The candidate lanes per agent the model of an `onnx:` or `checkpoint:` spec was trained with (its
    manifest's or checkpoint meta's max_lanes; `edge_pred.export.manifest`'s default for one written before
    the field); None for the baselines, which have no such setting."""
    from edge_pred.export.manifest import ModelScope

    kind, sep, path = spec.partition(":")
    if kind == "onnx" and sep and path:
        from edge_pred.export.manifest import load_manifest

        return load_manifest(path).scope.max_lanes
    if kind == "checkpoint" and sep and path:
        from edge_pred.model.checkpoint import read_meta

        return ModelScope.from_meta(read_meta(path)).max_lanes
    return None


def max_lanes_for(spec: str, given: int | None) -> int:
    """The lane lookup's max_lanes for a predictor: `given` (--max-lanes) when set, with a warning where the
    model was trained with another; else the model's (trained_max_lanes); else the contract's MAX_LANES."""
    from edge_pred.contract import MAX_LANES

    trained = trained_max_lanes(spec)
    if given is not None and trained is not None and given != trained:
        log.warning("--max-lanes %d: %s was trained with %d candidate lanes per agent", given, spec, trained)
    return given if given is not None else trained if trained is not None else MAX_LANES
