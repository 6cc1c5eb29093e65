"""The export-time rewrites compute what the model as trained computes."""

from __future__ import annotations

import copy

import numpy as np
import onnx
import pytest
import torch
from torch import nn

from edge_pred.contract import PRED_STEPS
from edge_pred.export.check import VALIDATION_CASES, case_inputs, run_torch
from edge_pred.export.manifest import load_manifest
from edge_pred.export.rewrite import (
    BLOCKED_DECODER_REWRITE,
    CUSTOM_TRANSLATIONS,
    HOIST_REWRITE,
    LANE_GEMM_REWRITE,
    LAST_HIDDEN_REWRITE,
    ROWS_LINEAR_REWRITE,
    BlockedMLPDecoder,
    GemmLaneEncoder,
    LastHiddenTrajectoryEncoder,
    RepeatedInputLSTM,
    RowsLinear,
    export_rewrites,
)
from edge_pred.model.lane_attention import InteractionAttention, LaneAttentionHead, LaneEncoder, MLPDecoder, TrajectoryEncoder


def test_repeated_input_lstm_equals_nn_lstm_on_a_repeated_input():
    torch.manual_seed(3)
    lstm = nn.LSTM(12, 8, batch_first=True)
    x = torch.randn(5, 1, 12).expand(-1, 30, -1)
    expected, (h, c) = lstm(x)
    got, (h2, c2) = RepeatedInputLSTM(lstm)(x)
    assert torch.allclose(got, expected, atol=1e-6) and torch.allclose(h2, h, atol=1e-6) and torch.allclose(c2, c, atol=1e-6)


def _histories(agents: int, steps: int = 20, seed: int = 4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Right-padded histories of every length from 1 to `steps`: positions, velocities, lengths."""
    generator = torch.Generator().manual_seed(seed)
    lengths = torch.arange(agents) % steps + 1
    valid = (torch.arange(steps)[None, :] < lengths[:, None]).unsqueeze(-1)
    vel = torch.randn(agents, steps, 2, generator=generator) * 8.0 * valid
    return torch.cumsum(vel * 0.1, dim=1) * valid, vel, lengths


@pytest.mark.parametrize("use_position", [True, False])
def test_last_hidden_encoder_equals_the_lstms_gathered_at_hist_len(use_position):
    torch.manual_seed(6)
    encoder = TrajectoryEncoder(16, use_position).eval()
    hist_pos, hist_vel, hist_len = _histories(23)
    with torch.no_grad():
        expected = encoder(hist_pos, hist_vel, hist_len)
        got = LastHiddenTrajectoryEncoder(encoder)(hist_pos, hist_vel, hist_len)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


@pytest.mark.filterwarnings("ignore:.*axis name.*will not be used:UserWarning")  # as edge_pred.export.exporter.to_onnx
@pytest.mark.filterwarnings("ignore::FutureWarning")  # torch.export internals
def test_last_hidden_encoder_exports_to_lstm_nodes_whose_final_state_onnx_runtime_matches(tmp_path):
    """The ONNX LSTM nodes, given hist_len as sequence_lens, compute in ONNX Runtime what the encoder as trained
    computes in torch; no gather of every step's output is left."""
    import onnxruntime as ort
    from torch.export import Dim

    torch.manual_seed(8)
    encoder = TrajectoryEncoder(16, True).eval()
    hist_pos, hist_vel, hist_len = _histories(7)
    agents = Dim("A", min=1)
    program = torch.onnx.export(LastHiddenTrajectoryEncoder(encoder).eval(), (hist_pos, hist_vel, hist_len), dynamo=True,
                                dynamic_shapes=({0: agents}, {0: agents}, {0: agents}), verbose=False,
                                custom_translation_table=CUSTOM_TRANSLATIONS)  # fmt: skip
    graph = program.model_proto.graph
    ops = [node.op_type for node in graph.node]
    assert ops.count("LSTM") == 2 and "GatherElements" not in ops
    session = ort.InferenceSession(program.model_proto.SerializeToString(), providers=["CPUExecutionProvider"])
    hist_pos, hist_vel, hist_len = _histories(41, seed=5)  # another agent count than traced
    feeds = dict(zip([i.name for i in graph.input], (hist_pos.numpy(), hist_vel.numpy(), hist_len.numpy())))
    with torch.no_grad():
        expected = encoder(hist_pos, hist_vel, hist_len).numpy()
    np.testing.assert_allclose(session.run(None, feeds)[0], expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize("lane_dim", [16, 64])
def test_gemm_lane_encoder_equals_the_convolutions_on_masked_lanes(lane_dim):
    torch.manual_seed(5)
    encoder = LaneEncoder(lane_dim).eval()
    lanes = torch.cumsum(torch.randn(9, 6, 20, 2), dim=2) * 3.0  # map-scale polylines, first and last points included
    mask = torch.rand(9, 6) < 0.6
    mask[0] = False  # an agent without lanes
    with torch.no_grad():
        expected, got = encoder(lanes, mask), GemmLaneEncoder(encoder)(lanes, mask)
    torch.testing.assert_close(got, expected, rtol=0, atol=2e-5)
    assert not got[~mask].any()


def test_blocked_decoder_equals_the_mlp_decoder_value_for_value():
    torch.manual_seed(9)
    decoder = MLPDecoder(in_dim=24, hidden=8, hypotheses=3, sigma_floor=0.05).eval()
    with torch.no_grad():
        decoder.head.weight.normal_()  # every output moves (training starts the mean corrections at zero)
        context, anchors = torch.randn(7, 24), torch.randn(7, 3, PRED_STEPS, 2)
        expected, got = decoder(context, anchors), BlockedMLPDecoder(decoder)(context, anchors)
    for name in ("mu", "sigma", "speed_logits"):
        torch.testing.assert_close(getattr(got, name), getattr(expected, name), rtol=1e-6, atol=1e-6, msg=name)


def test_rows_linear_attention_layers_equal_the_layers_as_trained_bit_for_bit():
    """The interaction and the lane attention with every layer as `RowsLinear` give the same bits."""
    from edge_pred.export.rewrite import _with_rows_linears

    torch.manual_seed(12)
    interaction, head = InteractionAttention(traj_dim=16, hidden=8).eval(), LaneAttentionHead(16, 12, 8).eval()
    traj, nbr_idx = torch.randn(9, 16), torch.randint(0, 9, (9, 5))
    nbr_rel, nbr_mask, lanes = torch.randn(9, 5, 4), torch.rand(9, 5) < 0.7, torch.randn(9, 6, 12)
    with torch.no_grad():
        expected = interaction(traj, nbr_idx, nbr_rel, nbr_mask), head(traj, lanes)
        rewritten = [copy.deepcopy(module) for module in (interaction, head)]
        assert [_with_rows_linears(module) for module in rewritten] == [4, 2]  # a Sequential counts once
        got = rewritten[0](traj, nbr_idx, nbr_rel, nbr_mask), rewritten[1](traj, lanes)
    assert isinstance(rewritten[0].neighbour, RowsLinear) and isinstance(rewritten[1].key, RowsLinear)
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=0, atol=0)


def test_rewritten_model_matches_the_model_as_trained_and_leaves_it_untouched(exported_tiny):
    model = exported_tiny.torch_model
    rewritten, applied = export_rewrites(model)
    assert isinstance(rewritten.decoder.lstm, RepeatedInputLSTM) and isinstance(rewritten.lanes, GemmLaneEncoder)
    assert isinstance(rewritten.trajectory, LastHiddenTrajectoryEncoder)
    assert isinstance(model.decoder.lstm, nn.LSTM) and isinstance(model.lanes, LaneEncoder)
    assert isinstance(model.trajectory, TrajectoryEncoder)
    assert applied == [HOIST_REWRITE, LANE_GEMM_REWRITE, ROWS_LINEAR_REWRITE, LAST_HIDDEN_REWRITE]
    inputs = case_inputs(next(c for c in VALIDATION_CASES if c.name == "ragged_histories"))
    expected, got = run_torch(model, inputs), run_torch(rewritten, inputs)
    for name in expected:
        np.testing.assert_allclose(got[name], expected[name], atol=1e-5, err_msg=name)


def test_manifest_names_the_rewrites_the_shipped_graph_went_through(exported_tiny):
    assert load_manifest(exported_tiny.model_path).rewrites == [HOIST_REWRITE, LANE_GEMM_REWRITE, ROWS_LINEAR_REWRITE,
                                                                 LAST_HIDDEN_REWRITE]


def test_the_shipped_setting_exports_with_its_rewrites_and_is_checked_against_the_same_setting(tmp_path):
    """The shipped model's setting: an MLP decoder, and the two most probable lanes decoded (given at export)."""
    from edge_pred.export.exporter import check_only, export_checkpoint
    from edge_pred.export.check import graph_axes
    from edge_pred.model.checkpoint import save_checkpoint
    from edge_pred.model.lane_attention import LaneAttention, LaneAttentionConfig
    from tests.export.conftest import trained_a_few_steps

    torch.manual_seed(11)
    config = LaneAttentionConfig(variant="full-speed", hidden=8, lane_dim=16, speed_hypotheses=2, decoder="mlp")
    meta = {"data": ["synthetic:7"], "train_split": "train", "command": "edge-pred train --decoder mlp", "max_lanes": 6,
            "min_history": 20, "classes": ["vehicle"], "velocities": "backward"}  # fmt: skip
    save_checkpoint(tmp_path / "mlp.pt", trained_a_few_steps(LaneAttention(config)), config, meta)
    out = tmp_path / "lane_attention.onnx"
    report = export_checkpoint(tmp_path / "mlp.pt", out, decode_lanes=2)
    assert report.passed, report.table() + "\n" + "\n".join(report.problems)
    manifest = load_manifest(out)
    assert manifest.rewrites == [BLOCKED_DECODER_REWRITE, LANE_GEMM_REWRITE, ROWS_LINEAR_REWRITE, LAST_HIDDEN_REWRITE]
    assert manifest.provenance.decode_lanes == 2
    shapes = graph_axes(onnx.load(str(out)))
    assert shapes["prob"] == ("A", 2 * 2) and shapes["mu"] == ("A", 2 * 2, PRED_STEPS, 2) and shapes["lane_prob"] == ("A", "L")
    again = check_only(out, None)  # the reference is rebuilt from the manifest: the checkpoint, 2 decoded lanes
    assert again.passed and not again.skipped, again.table()


def test_a_model_without_lanes_or_a_rewritable_decoder_exports_as_it_is():
    from edge_pred.model.lane_attention import LaneAttention, LaneAttentionConfig

    model = LaneAttention(LaneAttentionConfig(variant="lstm-posvel", hidden=8, lane_dim=16, speed_hypotheses=2, decoder="lstm"))
    model.decoder.lstm = nn.LSTM(model.decoder.lstm.input_size, 8, batch_first=True, num_layers=2)  # not rewritable
    model.trajectory.vel_lstm = nn.LSTM(2, 8, batch_first=True, num_layers=2)
    assert export_rewrites(model) == (model, [])


def test_unread_optional_outputs_are_unnamed_and_the_graph_computes_the_same():
    """The LSTM's per-step Y, read by no node, loses its name (ONNX Runtime then never writes it); TopK's values,
    also unread but required by its schema, keep theirs; Y_h is the same bits."""
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from edge_pred.export.exporter import drop_unused_optional_outputs

    rng = np.random.default_rng(13)
    weights = [numpy_helper.from_array(rng.standard_normal(shape).astype(np.float32), name)
               for name, shape in (("W", (1, 32, 2)), ("R", (1, 32, 8)), ("B", (1, 64)))]  # fmt: skip
    weights.append(numpy_helper.from_array(np.array([2], dtype=np.int64), "k"))
    nodes = [helper.make_node("LSTM", ["x", "W", "R", "B"], ["y_all", "y_last"], hidden_size=8),
             helper.make_node("Squeeze", ["y_last"], ["h"]),
             helper.make_node("TopK", ["h", "k"], ["top_values", "top_index"])]  # fmt: skip
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [5, 3, 2])],
                              [helper.make_empty_tensor_value_info(n) for n in ("h", "top_index")], weights)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    x = {"x": rng.standard_normal((5, 3, 2)).astype(np.float32)}
    before = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, x)
    assert drop_unused_optional_outputs(model) == ["y_all"]
    assert list(model.graph.node[0].output) == ["", "y_last"]
    assert list(model.graph.node[2].output) == ["top_values", "top_index"]
    after = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, x)
    for b, a in zip(before, after):
        np.testing.assert_array_equal(a, b)
