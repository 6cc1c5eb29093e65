"""The export-time decoder rewrite computes what the model as trained computes."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from edge_pred.export.check import VALIDATION_CASES, case_inputs, run_torch
from edge_pred.export.manifest import load_manifest
from edge_pred.export.rewrite import RepeatedInputLSTM, hoist_decoder_input_projection


def test_repeated_input_lstm_equals_nn_lstm_on_a_repeated_input():
    torch.manual_seed(3)
    lstm = nn.LSTM(12, 8, batch_first=True)
    x = torch.randn(5, 1, 12).expand(-1, 30, -1)
    expected, (h, c) = lstm(x)
    got, (h2, c2) = RepeatedInputLSTM(lstm)(x)
    assert torch.allclose(got, expected, atol=1e-6) and torch.allclose(h2, h, atol=1e-6) and torch.allclose(c2, c, atol=1e-6)


def test_hoisted_model_matches_the_model_as_trained_and_leaves_it_untouched(exported_tiny):
    model = exported_tiny.torch_model
    hoisted = hoist_decoder_input_projection(model)
    assert isinstance(hoisted.decoder.lstm, RepeatedInputLSTM) and isinstance(model.decoder.lstm, nn.LSTM)
    inputs = case_inputs(next(c for c in VALIDATION_CASES if c.name == "ragged_histories"))
    expected, got = run_torch(model, inputs), run_torch(hoisted, inputs)
    for name in expected:
        np.testing.assert_allclose(got[name], expected[name], atol=1e-5, err_msg=name)


def test_manifest_names_the_rewrite_the_shipped_graph_went_through(exported_tiny):
    assert any("RepeatedInputLSTM" in r for r in load_manifest(exported_tiny.model_path).rewrites)


def test_an_mlp_decoder_exports_as_trained_and_passes_the_check(tmp_path):
    from edge_pred.export.exporter import export_checkpoint
    from edge_pred.model.checkpoint import save_checkpoint
    from edge_pred.model.lane_attention import LaneAttention, LaneAttentionConfig
    from tests.export.conftest import trained_a_few_steps

    torch.manual_seed(11)
    config = LaneAttentionConfig(variant="full-speed", hidden=8, lane_dim=16, speed_hypotheses=2, decode_lanes=2, decoder="mlp")
    meta = {"data": ["synthetic:7"], "train_split": "train", "command": "edge-pred train --decoder mlp", "max_lanes": 6,
            "min_history": 20, "classes": ["vehicle"], "velocities": "backward"}  # fmt: skip
    save_checkpoint(tmp_path / "mlp.pt", trained_a_few_steps(LaneAttention(config)), config, meta)
    report = export_checkpoint(tmp_path / "mlp.pt", tmp_path / "lane_attention.onnx")
    assert report.passed, report.table() + "\n" + "\n".join(report.problems)
    manifest = load_manifest(tmp_path / "lane_attention.onnx")
    assert not any("RepeatedInputLSTM" in r for r in manifest.rewrites)
