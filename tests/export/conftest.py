"""Fixtures of the export suite: a tiny real checkpoint exported once per session, and the model under test.

The model under test is `--model PATH`, else the embedded export/lane_attention.onnx, else the model this
session exports from the tiny checkpoint. Its torch reference is the checkpoint its manifest names, when
that file exists here (runs/ is not in git, so a fresh clone checks the embedded model without torch).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

EMBEDDED_MODEL = Path(__file__).resolve().parents[2] / "export" / "lane_attention.onnx"


@dataclass
class ExportedTiny:
    """A tiny real LaneAttention (3 speed hypotheses per lane) after a few training steps, saved and exported."""

    checkpoint: Path
    model_path: Path
    torch_model: object
    report: object


def trained_a_few_steps(model, steps: int = 5):
    """The model after a few Adam steps on frames of a synthetic scene (weights away from their init)."""
    import torch

    from edge_pred.data.synthetic import generate_scene
    from edge_pred.data.windows import extract_frames
    from edge_pred.model.batch import collate
    from edge_pred.model.losses import lane_attention_loss

    batch = collate(list(extract_frames(generate_scene(7, 0), stride=10))[:2])
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(steps):
        out = model.forward_train(**batch.inputs, target_lane=batch.target_lane, targets=batch.targets)
        loss = lane_attention_loss(out, batch.inputs["lane_mask"][batch.targets], batch.target_lane, batch.future)
        optimizer.zero_grad()
        loss.total.backward()
        optimizer.step()
    return model.eval()


@pytest.fixture(scope="session")
def exported_tiny(tmp_path_factory) -> ExportedTiny:
    import torch

    from edge_pred.export.exporter import export_checkpoint
    from edge_pred.model.checkpoint import load_checkpoint, save_checkpoint
    from edge_pred.model.lane_attention import LaneAttention, LaneAttentionConfig

    folder = tmp_path_factory.mktemp("tiny_export")
    torch.manual_seed(7)
    config = LaneAttentionConfig(variant="full-speed", hidden=16, lane_dim=32, speed_hypotheses=3)
    meta = {"data": ["synthetic:7"], "train_split": "train", "val": {"k6": {"minfde": 4.25, "mr": 0.5}},
            "val_ns": {"k6": {"minfde": 6.5}}, "command": "edge-pred train --data synthetic:7 --max-lanes 6",
            "max_lanes": 6, "min_history": 20, "classes": ["vehicle"], "velocities": "backward",
            "lane_horizon_s": 4.5}  # fmt: skip
    save_checkpoint(folder / "tiny.pt", trained_a_few_steps(LaneAttention(config)), config, meta)
    report = export_checkpoint(folder / "tiny.pt", folder / "lane_attention.onnx")
    return ExportedTiny(folder / "tiny.pt", folder / "lane_attention.onnx", load_checkpoint(folder / "tiny.pt")[0], report)


@pytest.fixture(scope="session")
def model_under_test(request) -> Path:
    chosen = request.config.getoption("--model")
    if chosen is not None:
        return Path(chosen)
    if EMBEDDED_MODEL.is_file():
        return EMBEDDED_MODEL
    return request.getfixturevalue("exported_tiny").model_path


@pytest.fixture(scope="session")
def reference_torch_model(model_under_test):
    """The torch model behind model_under_test, or skip when its checkpoint is not on this machine."""
    from edge_pred.errors import ManifestError
    from edge_pred.export.exporter import reference_checkpoint, reference_model

    try:
        checkpoint = reference_checkpoint(model_under_test, None)
    except ManifestError as exc:
        pytest.skip(f"no usable manifest, so no checkpoint to compare with: {exc}")
    if checkpoint is None:
        pytest.skip(f"the checkpoint named in {model_under_test}'s manifest is not here: nothing to compare torch with")
    return reference_model(model_under_test, checkpoint)
