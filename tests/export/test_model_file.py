"""The pre-shipping checks on one model file: `pytest tests/export --model PATH` (see conftest.py)."""

from __future__ import annotations

import numpy as np
import pytest

from edge_pred.export.check import (
    TOLERANCE,
    VALIDATION_CASES,
    assert_symbolic_axes,
    case_inputs,
    compare_case,
    load_onnx,
    ort_session,
    run_checker,
)
from edge_pred.export.manifest import file_sha256, verify_manifest


@pytest.fixture(scope="module")
def session(model_under_test):
    return ort_session(model_under_test)


def test_model_passes_the_full_onnx_checker(model_under_test):
    run_checker(model_under_test)


def test_model_bytes_match_the_manifest_sha256(model_under_test):
    manifest = verify_manifest(model_under_test)
    assert manifest.sha256 == file_sha256(model_under_test)
    assert manifest.opset >= 18


def test_model_has_symbolic_agent_lane_and_neighbour_axes(model_under_test):
    assert_symbolic_axes(load_onnx(model_under_test))


def test_validation_covers_at_least_twelve_shapes_including_the_edge_cases():
    shapes = {(c.agents, c.lanes) for c in VALIDATION_CASES}
    assert len(VALIDATION_CASES) >= 12 and (1, 1) in shapes and (1, 8) in shapes and (128, 8) in shapes
    no_lane = case_inputs(next(c for c in VALIDATION_CASES if c.name == "some_agents_without_lanes"))
    assert (~no_lane["lane_mask"].any(axis=1)).any() and no_lane["lane_mask"].any(axis=1).any()
    no_nbr = case_inputs(next(c for c in VALIDATION_CASES if c.name == "zero_neighbour_agents"))
    assert not no_nbr["nbr_mask"].any()


@pytest.mark.parametrize("case", VALIDATION_CASES, ids=lambda c: c.name)
def test_onnx_runtime_outputs_are_finite_and_well_formed(session, case):
    result = compare_case(session, case)
    assert result.passed, result.problems


@pytest.mark.parametrize("case", VALIDATION_CASES, ids=lambda c: c.name)
def test_onnx_runtime_matches_the_torch_checkpoint(session, reference_torch_model, case):
    result = compare_case(session, case, reference_torch_model)
    assert result.passed, result.problems
    assert max(result.max_abs_diff.values()) <= TOLERANCE


def test_an_agent_without_lanes_keeps_one_hypothesis_with_all_its_probability(session):
    case = next(c for c in VALIDATION_CASES if c.name == "some_agents_without_lanes")
    inputs = case_inputs(case)
    prob, lane_index = session.run(["prob", "lane_index"], inputs)
    without = ~inputs["lane_mask"].any(axis=1)
    assert np.allclose(prob[without].sum(axis=1), 1.0, atol=1e-5)
    assert (lane_index[without] == -1).all()
