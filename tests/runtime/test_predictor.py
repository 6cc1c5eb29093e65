"""OnnxPredictor: refuses a model that does not match its manifest, pins threads, never needs torch."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from edge_pred.cli import main
from edge_pred.errors import ModelIntegrityError
from edge_pred.runtime.predictor import OnnxPredictor, dummy_features, joined_inputs


@pytest.fixture
def tampered_model(cv_model, tmp_path):
    folder = tmp_path / "tampered"
    shutil.copytree(cv_model.parent, folder)
    path = folder / cv_model.name
    with open(path, "ab") as handle:
        handle.write(b"\x00")
    return path


def test_a_model_whose_sha256_differs_from_its_manifest_is_refused(tampered_model):
    with pytest.raises(ModelIntegrityError, match="does not match its manifest"):
        OnnxPredictor(tampered_model)


def test_serve_with_a_tampered_model_exits_non_zero_before_opening_anything(tampered_model, tmp_path, caplog):
    code = main(["serve", "--model", str(tampered_model), "--log-dir", str(tmp_path / "logs"), "--duration", "1"])
    assert code == 2
    assert "does not match its manifest" in caplog.text
    assert not (tmp_path / "logs").exists()


def test_threads_are_pinned_and_predictions_are_normalised(cv_model):
    predictor = OnnxPredictor(cv_model, threads=2)
    options = predictor.session.get_session_options()
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (2, 1)
    prediction = predictor.predict(dummy_features(5, 3, 4))
    assert prediction.xy.shape == (5, 6, 30, 2)
    np.testing.assert_allclose(prediction.prob.sum(axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(prediction.xy[:, 0, -1], [[30.0, 0.0]] * 5, atol=1e-4)  # 10 m/s for 3 s


def test_no_runtime_module_imports_torch(cv_model):
    """Import every runtime module and run a frame with torch made unimportable."""
    script = textwrap.dedent(
        f"""
        import sys, time, pkgutil, importlib
        sys.modules["torch"] = None  # any `import torch` now raises ImportError
        import edge_pred.runtime as runtime
        for info in pkgutil.walk_packages(runtime.__path__, "edge_pred.runtime."):
            importlib.import_module(info.name)
        from edge_pred.data.synthetic import generate_scene
        from edge_pred.runtime.config import DEFAULT_CONFIG, load_config
        from edge_pred.runtime.messages import encode_perception
        from edge_pred.runtime.pipeline.budget import RecordedBudget
        from edge_pred.runtime.pipeline.build import make_pipeline
        from edge_pred.runtime.pipeline.records import Received
        from edge_pred.runtime.pipeline.stages import process_frame
        from edge_pred.runtime.predictor import OnnxPredictor
        from edge_pred.runtime.replay import CollectingSink
        from edge_pred.runtime.sim import scene_frames
        scene = generate_scene(0, 0)
        pipe = make_pipeline(load_config(DEFAULT_CONFIG), scene.lane_map, OnnxPredictor({str(cv_model)!r}),
                             RecordedBudget(set()), CollectingSink())
        for rx, frame in zip(range(12), scene_frames(scene, 0)):
            outcome = process_frame(pipe, Received(encode_perception(frame), time.time_ns(), rx))
        assert outcome.prediction.objects and "torch" not in [m.split(".")[0] for m in sys.modules if sys.modules[m]]
        print("ok")
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def random_features(rng: np.random.Generator, agents: int, lanes: int, neighbours: int):
    """dummy_features' shapes with varied histories, lanes, masks and neighbours (every agent with a lane)."""
    features = dummy_features(agents, lanes, neighbours)
    features.hist_pos += rng.normal(scale=2.0, size=features.hist_pos.shape).astype(np.float32)
    features.hist_vel += rng.normal(scale=1.0, size=features.hist_vel.shape).astype(np.float32)
    features.hist_len[:] = rng.integers(1, features.hist_pos.shape[1] + 1, agents)
    features.lanes += rng.normal(scale=3.0, size=features.lanes.shape).astype(np.float32)
    features.lane_mask[:] = rng.random((agents, lanes)) < 0.7
    features.lane_mask[:, 0] = True
    features.nbr_idx[:] = rng.integers(0, agents, (agents, neighbours))
    features.nbr_rel[:] = rng.normal(scale=10.0, size=features.nbr_rel.shape).astype(np.float32)
    features.nbr_mask[:] = rng.random((agents, neighbours)) < 0.6
    return features


def test_one_call_for_several_frames_gives_each_frame_the_bits_of_its_own_call(served_model):
    """run_frames (replay's batches): frames of other lane and neighbour widths beside a frame, padded to the
    widest, change none of its outputs; the call's time is split by agent count."""
    predictor = OnnxPredictor(served_model)
    rng = np.random.default_rng(7)
    frames = [random_features(rng, agents, lanes, neighbours) for agents, lanes, neighbours in ((9, 4, 8), (1, 1, 1), (17, 8, 16), (5, 6, 3))]
    shared = predictor.run_frames(frames)
    for features, outputs in zip(frames, shared):
        for alone, joined in zip(predictor.raw_outputs(features), outputs.outputs):
            assert alone.dtype == joined.dtype and np.array_equal(alone, joined)
        alone, joined = predictor.predict(features), predictor.select(outputs.outputs, outputs.model_cpu_ms)
        assert np.array_equal(alone.xy, joined.xy) and np.array_equal(alone.sigma, joined.sigma)
        assert np.array_equal(alone.prob, joined.prob) and np.array_equal(alone.lane_index, joined.lane_index)
    per_agent = [(o.model_cpu_ms / f.num_agents, o.cpu_ms / f.num_agents, o.wall_ms / f.num_agents) for f, o in zip(frames, shared)]
    np.testing.assert_allclose(per_agent, [per_agent[0]] * len(frames), rtol=1e-9)
    assert all(0.0 < o.model_cpu_ms <= o.cpu_ms for o in shared)


def test_the_joined_inputs_are_those_of_the_training_join():
    """joined_inputs (replay's batches) gives the model the arrays concat_batches gives it, dtypes included."""
    from edge_pred.features import concat_batches

    rng = np.random.default_rng(3)
    frames = [random_features(rng, agents, lanes, neighbours) for agents, lanes, neighbours in ((9, 4, 8), (1, 1, 1), (17, 8, 16), (5, 6, 3))]
    reference = concat_batches(frames).model_inputs()
    joined = joined_inputs(frames)
    assert list(joined) == list(reference)
    for name, array in reference.items():
        assert joined[name].dtype == array.dtype and np.array_equal(joined[name], array), name


def test_a_model_with_a_hypothesis_per_lane_slot_selects_the_same_modes_from_a_shared_call(cv_model):
    """The fixture's hypotheses are its lane slots: a frame beside wider ones gets padded slots, of probability
    0, which the mode selection never takes, so that its modes are the same bits as from its own call."""
    predictor = OnnxPredictor(cv_model)
    rng = np.random.default_rng(11)
    frames = [random_features(rng, agents, lanes, neighbours) for agents, lanes, neighbours in ((6, 2, 3), (4, 8, 5), (3, 1, 1))]
    for features, outputs in zip(frames, predictor.run_frames(frames)):
        alone, joined = predictor.predict(features), predictor.select(outputs.outputs, outputs.model_cpu_ms)
        for name in ("xy", "sigma", "prob", "lane_index"):
            assert np.array_equal(getattr(alone, name), getattr(joined, name)), name
