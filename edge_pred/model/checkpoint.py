"""Checkpoints: weights, the LaneAttentionConfig as a dict and plain-typed metadata, loadable with weights_only=True."""

from __future__ import annotations

from pathlib import Path

import torch

from edge_pred.contract import FEATURE_CONTRACT_VERSION
from edge_pred.errors import CheckpointError
from edge_pred.model.lane_attention import LaneAttention, LaneAttentionConfig


def save_checkpoint(
    path: str | Path,
    model: LaneAttention,
    config: LaneAttentionConfig,
    meta: dict,
    training_state: dict | None = None,
) -> None:
    """Write model weights, config and meta (plain python types); training_state (optimizer, epoch) for resume."""
    payload = {
        "state_dict": model.state_dict(),
        "config": config.to_dict(),
        "meta": {"feature_contract_version": FEATURE_CONTRACT_VERSION, **meta},
    }
    if training_state is not None:
        payload["training_state"] = training_state
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def _read(path: str | Path) -> dict:
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or not {"state_dict", "config", "meta"} <= payload.keys():
        raise CheckpointError(f"{path}: not an edge-pred checkpoint (needs state_dict, config, meta)")
    version = payload["meta"].get("feature_contract_version")
    if version != FEATURE_CONTRACT_VERSION:
        raise CheckpointError(f"{path}: feature contract {version}, this code has {FEATURE_CONTRACT_VERSION}")
    return payload


def load_checkpoint(path: str | Path) -> tuple[LaneAttention, LaneAttentionConfig, dict]:
    """(model in eval mode, its config, its meta) from a checkpoint written by save_checkpoint."""
    payload = _read(path)
    config = LaneAttentionConfig(**payload["config"])
    model = LaneAttention(config)
    model.load_state_dict(payload["state_dict"])
    return model.eval(), config, payload["meta"]


def read_meta(path: str | Path) -> dict:
    """The meta of a checkpoint written by save_checkpoint (e.g. the max_lanes it was trained with)."""
    return _read(path)["meta"]


def load_training_state(path: str | Path) -> dict:
    """The optimizer state and last finished epoch stored for --resume."""
    payload = _read(path)
    if "training_state" not in payload:
        raise CheckpointError(f"{path}: has no training state to resume from")
    return payload["training_state"]
