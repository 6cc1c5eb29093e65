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
from edge_pred.runtime.predictor import OnnxPredictor, dummy_features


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
