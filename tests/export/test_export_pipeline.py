"""`edge-pred export` on a tiny real LaneAttention checkpoint: one file, symbolic axes, ONNX == torch."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from edge_pred.errors import InvalidModelError
from edge_pred.export.check import (
    TOLERANCE,
    assert_symbolic_axes,
    graph_axes,
    ort_session,
    run_ort,
    run_torch,
    within_tolerance,
)
from edge_pred.export.manifest import ModelScope, file_sha256, load_manifest
from edge_pred.features import concat_batches
from edge_pred.runtime.predictor import OnnxPredictor


def test_export_passes_the_checker_and_matches_torch_on_every_case(exported_tiny):
    report = exported_tiny.report
    assert report.passed, report.table() + "\n" + "\n".join(report.problems)
    assert len(report.cases) >= 12 and report.sha256_ok and not report.skipped
    for result in report.cases:  # the tiny model's paths are short: every output within the absolute tolerance
        assert max(result.max_abs_diff.values()) <= TOLERANCE, result.case.name


def test_agents_lanes_and_neighbours_are_symbolic_and_the_rest_fixed(exported_tiny):
    shapes = graph_axes(onnx.load(str(exported_tiny.model_path)))
    assert shapes["hist_pos"] == ("A", 20, 2) and shapes["lanes"] == ("A", "L", 20, 2)
    assert shapes["nbr_rel"] == ("A", "M", 4) and shapes["lane_mask"] == ("A", "L")
    assert shapes["mu"][0] == "A" and shapes["mu"][2:] == (30, 2) and isinstance(shapes["mu"][1], str)


def test_axis_check_rejects_a_graph_whose_lane_axis_was_specialised(exported_tiny):
    model = onnx.load(str(exported_tiny.model_path))
    lanes = next(v for v in model.graph.input if v.name == "lanes")
    lanes.type.tensor_type.shape.dim[1].dim_value = 4  # what an example size of 4 and a bad op would leave
    with pytest.raises(InvalidModelError, match="input lanes axis 1 is 4, expected symbolic 'L'"):
        assert_symbolic_axes(model)


def test_export_is_one_self_contained_file_without_debug_metadata(exported_tiny):
    folder = exported_tiny.model_path.parent
    assert sorted(p.name for p in folder.iterdir() if p.suffix != ".pt") == ["lane_attention.onnx", "manifest.json"]
    model = onnx.load(str(exported_tiny.model_path), load_external_data=False)
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    assert not any(node.doc_string or node.metadata_props for node in model.graph.node)
    weights = sum(p.numel() for p in exported_tiny.torch_model.parameters()) * 4
    assert exported_tiny.model_path.stat().st_size < 2 * weights + 200_000


def test_manifest_records_hash_io_contract_and_the_checkpoint_provenance(exported_tiny):
    manifest = load_manifest(exported_tiny.model_path)
    assert manifest.sha256 == file_sha256(exported_tiny.model_path)
    assert manifest.opset >= 18 and manifest.feature_contract_version == 1
    assert [(s.name, s.dtype) for s in manifest.inputs][:3] == [("hist_pos", "float32"), ("hist_vel", "float32"), ("hist_len", "int64")]
    assert manifest.inputs[3].shape == ["A", "L", 20, 2] and manifest.outputs[3].dtype == "int64"
    source = manifest.provenance
    assert source.training_data == "synthetic:7" and source.training_split == "train"
    assert source.val_metrics == {"k6.minfde": 4.25, "k6.mr": 0.5, "ns.k6.minfde": 6.5} and source.variant == "full-speed"
    assert source.train_command == "edge-pred train --data synthetic:7 --max-lanes 6"
    assert source.checkpoint_sha256 == file_sha256(exported_tiny.checkpoint)
    assert manifest.torch_version.startswith("2.") and manifest.onnx_version
    # what the checkpoint's meta says the model was trained for, which serve enforces
    assert (manifest.classes, manifest.min_history, manifest.max_lanes, manifest.velocities) == (["vehicle"], 20, 6, "backward")
    assert manifest.lane_horizon_s == 4.5
    assert OnnxPredictor(exported_tiny.model_path).manifest.scope == ModelScope(("vehicle",), 20, 6, "backward", 4.5)


def test_onnx_matches_torch_on_real_ngsim_frames(exported_tiny, lankershim_scene):
    from edge_pred.data.windows import extract_frames

    frames = [f for _, f in zip(range(4), extract_frames(lankershim_scene, stride=40))]
    inputs = concat_batches([f.features for f in frames]).model_inputs()
    assert inputs["lane_mask"].shape[0] >= 20 and inputs["lane_mask"].shape[1] >= 2
    ort_out = run_ort(ort_session(exported_tiny.model_path), inputs)
    torch_out = run_torch(exported_tiny.torch_model, inputs)
    for name, value in ort_out.items():
        assert within_tolerance(name, value, torch_out[name]), name

