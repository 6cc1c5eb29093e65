"""Predictor specs (`--predictor`) to predictor objects: `name` and `predict(FeatureBatch) -> Prediction`."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

from edge_pred.data.windows import Frame
from edge_pred.features import FeatureBatch
from edge_pred.prediction import Prediction

PREDICTOR_SPECS = ("cv", "cv-fan", "lane-follow", "checkpoint:PATH", "onnx:PATH")


class Predictor(Protocol):
    name: str

    def predict(self, features: FeatureBatch) -> Prediction: ...


def make_predictor(spec: str, train_frames: Iterable[Frame] | None = None) -> Predictor:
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
