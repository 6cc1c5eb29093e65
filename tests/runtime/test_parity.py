"""Train/serve parity: a real NGSIM scene gives the model the same inputs in serve as in training.

(The NGSIM scenes observe every vehicle without gaps from the first step, so no object with a short history
is ever beside a target there; the synthetic demo scene, where vehicles enter all the time, is run the same
way so that such neighbours, which training keeps in its frames and serve in the model's batch, are covered.)

The scene goes through serve's pipeline as sim publishes it (one perception payload per 10 Hz step, through
`process_frame` with serve's default config and the shipped model's scope, never over budget), and through
training's `extract_frames` with the same scope's lane settings (`max_lanes`, `lane_horizon_s`). At every instant t0 training takes, the batch the model is given in serve and the
training frame's FeatureBatch hold the same agents in the same order with the same histories, neighbours and
agent frames, and every target has the same candidate lanes, within FLOAT_TOL. The NGSIM scene runs twice:
with the shipped model's scope, and as for a model trained on `--velocities backward` (its manifest says so),
where serve must derive every velocity from the tracked positions, ignoring the frames' `vx`/`vy`, as
training's `with_velocities(scene, "backward")` does.

The one difference by design: lanes are looked up in serve for every object fit for the model (a vehicle
observed at all 20 history steps) and in training for the targets only (those that also have 30 future
steps, which serve cannot know), so the lanes of non-targets are not compared; the model never mixes one
agent's lanes into another's prediction (the interaction attention reads the neighbours' trajectories).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from edge_pred.data.commonroad import load_commonroad
from edge_pred.data.shards import with_velocities
from edge_pred.data.synthetic import generate_scene
from edge_pred.data.windows import extract_frames
from edge_pred.export.manifest import load_manifest
from edge_pred.features import FeatureBatch
from edge_pred.runtime.config import DEFAULT_CONFIG, load_config
from edge_pred.runtime.messages import encode_perception
from edge_pred.runtime.pipeline.budget import RecordedBudget
from edge_pred.runtime.pipeline.build import make_pipeline
from edge_pred.runtime.pipeline.records import Received
from edge_pred.runtime.pipeline.stages import process_frame
from edge_pred.runtime.predictor import OnnxPredictor
from edge_pred.runtime.replay import CollectingSink
from edge_pred.runtime.sim import scene_frames
from tests.runtime.conftest import EXPORT_MODEL

SCENE = "Lankershim/USA_Lanker-2_16_T-1.xml"  # an urban arterial with intersections, 43 vehicles, 91 steps
T0_NS = 1_700_000_000_000_000_000
FLOAT_TOL = 1e-6  # float32 model inputs (m, m/s); origin and yaw (float64) within 1e-9
AGENT_ARRAYS = ("hist_pos", "hist_vel", "hist_len", "nbr_idx", "nbr_rel", "nbr_mask")


class RecordingPredictor:
    """The shipped model, keeping the FeatureBatch of each call by the grid step of the frame being served."""

    def __init__(self, model, velocities: str) -> None:
        self.model = model
        self.name, self.sha256 = model.name, model.sha256
        self.manifest = dataclasses.replace(model.manifest, velocities=velocities)
        self.step: int | None = None
        self.inputs: dict[int, FeatureBatch] = {}

    def predict(self, features: FeatureBatch):
        assert self.step not in self.inputs  # one model call per frame
        self.inputs[self.step] = features
        return self.model.predict(features)


@pytest.fixture(scope="module", params=[("ngsim", "given"), ("ngsim", "backward"), ("synthetic", "given")],
                ids=["ngsim", "ngsim-backward-velocities", "synthetic"])
def served(request):
    """The scene as training sees it (with the velocities of the model's rule), the model inputs serve built at
    each step, and serve's prediction objects by id per step."""
    source, velocities = request.param
    if source == "ngsim":
        scene = load_commonroad(request.getfixturevalue("ngsim_dir") / SCENE)
    else:
        scene = generate_scene(0, 0)
    config = load_config(DEFAULT_CONFIG)
    assert scene.valid.sum(axis=0).max() <= config.budget.max_agents  # no object beyond the agent cap
    recorder = RecordingPredictor(OnnxPredictor(EXPORT_MODEL), velocities)
    pipe = make_pipeline(config, scene.lane_map, recorder, RecordedBudget(set()), CollectingSink())
    objects = {}
    for step, frame in enumerate(scene_frames(scene, T0_NS)):
        recorder.step = step
        outcome = process_frame(pipe, Received(encode_perception(frame), time.time_ns(), step))
        objects[step] = {o.object_id: o for o in outcome.prediction.objects}
    return with_velocities(scene, velocities), recorder.inputs, objects


def test_serve_gives_the_model_the_inputs_training_extracts_for_the_same_targets(served):
    scene, inputs, objects = served
    scope = load_manifest(EXPORT_MODEL).scope
    frames = list(extract_frames(scene, 1, "all", scope.max_lanes, scope.lane_horizon_s))  # every instant training could take
    assert len(frames) >= 40 and sum(int(f.is_target.sum()) for f in frames) >= 500
    for frame in frames:
        train, serve = frame.features, inputs[frame.t0]
        ids = [scene.agent_ids[i] for i in np.flatnonzero(scene.valid[:, frame.t0])]
        assert list(objects[frame.t0]) == ids  # the same agents, in the same order
        assert serve.num_agents == train.num_agents == len(ids)
        for name in AGENT_ARRAYS:
            np.testing.assert_allclose(getattr(serve, name), getattr(train, name), rtol=0, atol=FLOAT_TOL,
                                       err_msg=f"{name} at t0 {frame.t0}")
        np.testing.assert_allclose(serve.origin, train.origin, rtol=0, atol=1e-9)
        np.testing.assert_allclose(serve.yaw, train.yaw, rtol=0, atol=1e-9)
        for row in np.flatnonzero(frame.is_target):
            where = f"target {ids[row]} at t0 {frame.t0}"
            lanes = int(train.lane_mask[row].sum())
            assert serve.lane_mask[row].sum() == lanes, where
            assert serve.lane_mask[row, :lanes].all() and train.lane_mask[row, :lanes].all(), where
            np.testing.assert_allclose(serve.lanes[row, :lanes], train.lanes[row, :lanes], rtol=0, atol=FLOAT_TOL,
                                       err_msg=where)
            assert serve.candidate_lane_ids(row) == train.candidate_lane_ids(row), where
            # the model's prediction is what serve publishes for a target with a lane, the fallback's otherwise
            assert objects[frame.t0][ids[row]].fallback == (lanes == 0), where


def test_serve_gives_objects_training_never_predicts_the_fallback(served):
    scene, inputs, objects = served
    short = on_model = 0
    for step, by_id in objects.items():
        steps = scene.valid[:, max(0, step - 19) : step + 1].sum(axis=1)
        for a in np.flatnonzero(scene.valid[:, step]):
            if steps[a] < 20:  # never a training target at this instant: fewer than 20 observed steps
                assert by_id[scene.agent_ids[a]].fallback, (scene.agent_ids[a], step)
                short += 1
            on_model += not by_id[scene.agent_ids[a]].fallback
    assert short >= 19 * 5 and on_model >= 500
