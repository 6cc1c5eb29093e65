"""Frames to torch tensors: the model inputs of a FeatureBatch and the training labels of its targets."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from edge_pred.data.windows import LabelledSample
from edge_pred.features import FeatureBatch, concat_batches


def model_tensors(features: FeatureBatch) -> dict[str, torch.Tensor]:
    """The network inputs of a FeatureBatch, by MODEL_INPUTS name, as torch tensors (no copy)."""
    return {name: torch.from_numpy(np.ascontiguousarray(arr)) for name, arr in features.model_inputs().items()}


@dataclass
class TrainingBatch:
    """Several frames joined along the agent axis; labels only for the N target rows.

    inputs: model tensors over all A agents; targets: (N,) int64 row indices of the targets;
    target_lane: (N,) int64 (-1: no candidate); future: (N, PRED_STEPS, 2) float32 agent frame
    non_straight: (N,) bool
    """

    features: FeatureBatch
    inputs: dict[str, torch.Tensor]
    targets: torch.Tensor
    target_lane: torch.Tensor
    future: torch.Tensor
    non_straight: torch.Tensor

    @property
    def num_targets(self) -> int:
        return int(self.targets.shape[0])


def collate(frames: list[LabelledSample]) -> TrainingBatch:
    """Concatenate frames (concat_batches keeps neighbour indices pointing into the joined batch)."""
    features = concat_batches([f.features for f in frames])
    is_target = np.concatenate([f.is_target for f in frames])
    targets = np.flatnonzero(is_target)
    return TrainingBatch(
        features=features,
        inputs=model_tensors(features),
        targets=torch.from_numpy(targets.astype(np.int64)),
        target_lane=torch.from_numpy(np.concatenate([f.target_lane for f in frames])[targets]),
        future=torch.from_numpy(np.concatenate([f.future for f in frames])[targets]),
        non_straight=torch.from_numpy(np.concatenate([f.non_straight for f in frames])[targets]),
    )
