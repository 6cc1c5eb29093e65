"""Predictor specs (`--predictor`) to predictor objects: `name` and `predict(FeatureBatch) -> Prediction`."""

from __future__ import annotations

import logging
from collections.abc import Iterable

from edge_pred.data.windows import LabelledSample
from edge_pred.export.manifest import ModelScope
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


def trained_scope(spec: str) -> ModelScope | None:
    """What the model of an `onnx:` or `checkpoint:` spec was trained for (its manifest's or checkpoint meta's
    ModelScope; `edge_pred.export.manifest`'s defaults for one written before a field); None for the baselines,
    which have no such settings."""

    kind, sep, path = spec.partition(":")
    if kind == "onnx" and sep and path:
        from edge_pred.export.manifest import load_manifest

        return load_manifest(path).scope
    if kind == "checkpoint" and sep and path:
        from edge_pred.model.checkpoint import read_meta

        return ModelScope.from_meta(read_meta(path))
    return None


def max_lanes_for(spec: str, given: int | None) -> int:
    """The lane lookup's max_lanes for a predictor: `given` (--max-lanes) when set, with a warning where the
    model was trained with another; else the model's (trained_scope); else the contract's MAX_LANES."""
    from edge_pred.contract import MAX_LANES

    scope = trained_scope(spec)
    trained = scope.max_lanes if scope else None
    if given is not None and trained is not None and given != trained:
        log.warning("--max-lanes %d: %s was trained with %d candidate lanes per agent", given, spec, trained)
    return given if given is not None else trained if trained is not None else MAX_LANES


def lane_horizon_for(spec: str) -> float:
    """The lane lookup's horizon for a predictor: the model's (trained_scope), else the contract's LANE_HORIZON_S."""
    from edge_pred.contract import LANE_HORIZON_S

    scope = trained_scope(spec)
    return scope.lane_horizon_s if scope else LANE_HORIZON_S
