"""A torch checkpoint as a predictor (protocol: `name`, `predict(FeatureBatch) -> Prediction`)."""

from __future__ import annotations

from pathlib import Path

import torch

from edge_pred.contract import MAX_MODES
from edge_pred.features import FeatureBatch
from edge_pred.model.batch import model_tensors
from edge_pred.model.checkpoint import load_checkpoint
from edge_pred.model.lane_attention import LaneAttention
from edge_pred.prediction import Prediction, select_modes


def predict_with_model(model: LaneAttention, features: FeatureBatch, k: int = MAX_MODES, seed: int = 0) -> Prediction:
    """Run the inference path over every candidate lane and keep the top k modes (select_modes)."""
    with torch.no_grad():
        mu, sigma, prob, lane_index, _ = model(**model_tensors(features))
    return select_modes(mu.numpy(), sigma.numpy(), prob.numpy(), lane_index.numpy(), k=k, seed=seed)


class TorchPredictor:
    """LaneAttention from a checkpoint written by `edge-pred train`."""

    def __init__(self, checkpoint_path: str | Path, k: int = MAX_MODES, seed: int = 0) -> None:
        self.model, self.config, self.meta = load_checkpoint(checkpoint_path)
        self.name = f"checkpoint:{checkpoint_path}"
        self.k = k
        self.seed = seed

    def predict(self, features: FeatureBatch) -> Prediction:
        return predict_with_model(self.model, features, self.k, self.seed)
