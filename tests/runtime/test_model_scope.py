"""Serve holds the model to what it was trained for (its manifest's ModelScope): classes, min_history, max_lanes,
velocities, lane_horizon_s.

The models are the fixture's constant-velocity graph (one mode per valid lane slot) with the scope fields of
their manifest set per test; the frames are the synthetic demo scene's, as sim sends them.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest

from edge_pred.contract import LANE_HORIZON_S, MAX_LANES, OBS_STEPS
from edge_pred.data.synthetic import generate_scene
from edge_pred.errors import ManifestError
from edge_pred.export.manifest import MANIFEST_NAME, ModelScope, load_manifest, verify_manifest
from edge_pred.runtime.config import DEFAULT_CONFIG, load_config, with_overrides
from edge_pred.runtime.messages import encode_perception
from edge_pred.runtime.pipeline.budget import RecordedBudget
from edge_pred.runtime.pipeline.build import make_pipeline
from edge_pred.runtime.pipeline.records import Received
from edge_pred.runtime.pipeline.stages import process_frame
from edge_pred.runtime.predictor import OnnxPredictor
from edge_pred.runtime.replay import CollectingSink
from edge_pred.runtime.sim import scene_frames
from tests.runtime.conftest import EXPORT_MODEL, cv_graph, write_model_with_manifest

T0_NS = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def scene():
    return generate_scene(0, 0)


def scoped_model(folder: Path, **fields) -> Path:
    """The fixture model with its manifest's scope fields set (the sha256 is the model file's: unchanged)."""
    path = write_model_with_manifest(cv_graph(), folder)
    manifest = json.loads((folder / MANIFEST_NAME).read_text())
    for name in ("classes", "min_history", "max_lanes", "velocities", "lane_horizon_s"):
        manifest.pop(name, None)
    (folder / MANIFEST_NAME).write_text(json.dumps({**manifest, **fields}))
    return path


def run(model: Path, lane_map, payloads: list[bytes], max_agents: int = 64, over_budget: set[int] = frozenset()):
    config = with_overrides(load_config(DEFAULT_CONFIG), max_agents=max_agents)
    pipe = make_pipeline(config, lane_map, OnnxPredictor(model), RecordedBudget(set(over_budget)), CollectingSink())
    return pipe, [process_frame(pipe, Received(raw, time.time_ns(), rx)) for rx, raw in enumerate(payloads)]


def payloads(scene, count: int, classes: dict[str, str] | None = None) -> list[bytes]:
    """The first `count` frames of the scene, the objects named in `classes` given that class."""
    out = []
    for frame, _ in zip(scene_frames(scene, T0_NS), range(count)):
        objects = [dataclasses.replace(o, object_class=(classes or {}).get(o.object_id, o.object_class)) for o in frame.objects]
        out.append(encode_perception(dataclasses.replace(frame, objects=objects)))
    return out


def by_id(outcome) -> dict:
    return {o.object_id: o for o in outcome.prediction.objects}


def test_a_pedestrian_in_a_frame_gets_the_fallback_and_its_reason_is_counted(scene, tmp_path):
    vehicle_model = scoped_model(tmp_path / "vehicle", classes=["vehicle"], min_history=20, max_lanes=8)
    _, as_vehicles = run(vehicle_model, scene.lane_map, payloads(scene, 25))
    walker = next(o.object_id for o in as_vehicles[-1].prediction.objects if not o.fallback)

    pipe, outcomes = run(vehicle_model, scene.lane_map, payloads(scene, 25, {walker: "pedestrian"}))
    last = outcomes[-1]
    assert by_id(last)[walker].fallback and len(by_id(last)[walker].modes) == 1
    assert last.diagnostics.fallback_reasons["class"] == 1
    frames_with_walker = sum(walker in by_id(o) for o in outcomes if o.prediction is not None)
    assert pipe.counters.fallback_reasons["class"] == frames_with_walker >= 20
    # every other object is predicted as before (the pedestrian stays a neighbour, as in a training frame)
    others = [(a, by_id(last)[a.object_id]) for a in as_vehicles[-1].prediction.objects if a.object_id != walker]
    assert all(a.fallback == b.fallback and len(a.modes) == len(b.modes) for a, b in others)

    # a model whose manifest says it was trained on pedestrians too gets it
    both = scoped_model(tmp_path / "both", classes=["vehicle", "pedestrian"], min_history=20, max_lanes=8)
    _, outcomes = run(both, scene.lane_map, payloads(scene, 25, {walker: "pedestrian"}))
    assert not by_id(outcomes[-1])[walker].fallback and "class" not in outcomes[-1].diagnostics.fallback_reasons


def test_a_15_step_history_goes_to_the_fallback_under_min_history_20_and_to_the_model_under_10(scene, tmp_path):
    frames = payloads(scene, 15)
    _, strict = run(scoped_model(tmp_path / "20", min_history=20), scene.lane_map, frames)
    _, lenient = run(scoped_model(tmp_path / "10", min_history=10), scene.lane_map, frames)
    steps = strict[-1].history.valid.sum(axis=1)
    fifteen = [i for i, n in zip(strict[-1].history.agent_ids, steps) if n == 15]
    assert len(fifteen) >= 5
    assert all(by_id(strict[-1])[i].fallback for i in fifteen)
    assert strict[-1].diagnostics.fallback_reasons == {"history": len(steps)}  # no object has 20 steps yet
    assert strict[-1].diagnostics.model_agents == 0
    model_ids = {o.object_id for o in lenient[-1].prediction.objects if not o.fallback}
    assert len(model_ids & set(fifteen)) >= 5
    assert all(n >= 10 for i, n in zip(lenient[-1].history.agent_ids, steps) if i in model_ids)


def test_lanes_are_looked_up_with_the_manifests_max_lanes(scene, tmp_path, monkeypatch):
    asked = []
    lookup = scene.lane_map.candidate_lanes_at_last_poses
    monkeypatch.setattr(scene.lane_map, "candidate_lanes_at_last_poses",
                        lambda positions, velocities, headings, rows, max_lanes, *rest:
                        asked.append(max_lanes) or lookup(positions, velocities, headings, rows, max_lanes, *rest))
    frames = payloads(scene, 30)
    _, default = run(scoped_model(tmp_path / "old"), scene.lane_map, frames)
    assert set(asked) == {MAX_LANES}
    lanes = [len({m.lane_id for m in o.modes}) for o in default[-1].prediction.objects if not o.fallback]
    assert max(lanes) > 2  # some object has more than two candidate lanes (the fixture: one path per lane)
    asked.clear()
    _, two = run(scoped_model(tmp_path / "two", max_lanes=2), scene.lane_map, frames)
    assert set(asked) == {2}
    model_objects = [o for o in two[-1].prediction.objects if not o.fallback]
    assert model_objects and max(len({m.lane_id for m in o.modes}) for o in model_objects) == 2


def test_lanes_reach_as_far_ahead_as_the_manifests_lane_horizon(scene, tmp_path, monkeypatch):
    asked, reach = [], []
    lookup = scene.lane_map.candidate_lanes_at_last_poses

    def recorded(positions, velocities, headings, rows, max_lanes, horizon_s):
        found = lookup(positions, velocities, headings, rows, max_lanes, horizon_s)
        asked.append(horizon_s)
        reach.append(np.linalg.norm(np.diff(found.polyline, axis=1), axis=2).sum())
        return found

    monkeypatch.setattr(scene.lane_map, "candidate_lanes_at_last_poses", recorded)
    frames = payloads(scene, 30)
    run(scoped_model(tmp_path / "old"), scene.lane_map, frames)
    assert set(asked) == {LANE_HORIZON_S}
    default_reach = sum(reach)
    asked.clear()
    reach.clear()
    run(scoped_model(tmp_path / "six", lane_horizon_s=6.0), scene.lane_map, frames)
    assert set(asked) == {6.0} and sum(reach) > 1.3 * default_reach


def test_every_fallback_object_is_counted_under_one_reason(scene, tmp_path):
    model = scoped_model(tmp_path / "m")
    _, outcomes = run(model, scene.lane_map, payloads(scene, 30), max_agents=3, over_budget={28})
    predicted = [o for o in outcomes if o.prediction is not None]
    for outcome in predicted:
        d = outcome.diagnostics
        assert sum(d.fallback_reasons.values()) == d.fallback_agents == sum(o.fallback for o in outcome.prediction.objects)
    capped = outcomes[27].diagnostics.fallback_reasons
    assert capped.get("agent_cap", 0) > 0 and outcomes[27].diagnostics.model_agents <= 3
    assert set(outcomes[28].diagnostics.fallback_reasons) <= {"over_budget", "history", "class"}
    assert outcomes[28].diagnostics.fallback_reasons["over_budget"] > 0 and outcomes[28].diagnostics.model_agents == 0


def test_a_manifest_without_the_scope_fields_gets_the_documented_defaults(tmp_path):
    model = scoped_model(tmp_path)
    assert "max_lanes" not in json.loads((tmp_path / MANIFEST_NAME).read_text())
    assert verify_manifest(model).scope == ModelScope(classes=("vehicle",), min_history=OBS_STEPS, max_lanes=MAX_LANES,
                                                      velocities="given", lane_horizon_s=LANE_HORIZON_S)
    assert ModelScope.from_meta({"note": "a checkpoint from before the fields"}) == ModelScope(("vehicle",), 20, 8, "given", 3.0)
    assert ModelScope.from_meta({"lane_horizon_s": 6.0}).lane_horizon_s == 6.0
    assert ModelScope.from_meta({"classes": ["vehicle"], "min_history": 20, "max_lanes": 5}).max_lanes == 5
    assert ModelScope.from_meta({"velocities": "backward"}).velocities == "backward"


@pytest.mark.parametrize("fields", [{"max_lanes": 0}, {"min_history": OBS_STEPS + 1}, {"min_history": 0},
                                    {"classes": "vehicle"}, {"classes": []}, {"max_lanes": 2.5},
                                    {"velocities": "central"}, {"velocities": None}, {"lane_horizon_s": 0},
                                    {"lane_horizon_s": -3.0}, {"lane_horizon_s": "6"}, {"lane_horizon_s": True}])
def test_a_manifest_with_an_impossible_scope_is_refused(tmp_path, fields):
    model = scoped_model(tmp_path, **fields)
    with pytest.raises(ManifestError, match="malformed manifest"):
        OnnxPredictor(model)


def test_the_shipped_manifest_records_what_the_shipped_model_was_trained_for():
    raw = json.loads((EXPORT_MODEL.parent / MANIFEST_NAME).read_text())
    assert (raw["classes"], raw["min_history"], raw["max_lanes"]) == (["vehicle"], 20, 8)
    assert verify_manifest(EXPORT_MODEL).scope == load_manifest(EXPORT_MODEL).scope == ModelScope(("vehicle",), 20, 8, "backward", 6.0)
    assert "--velocities backward" in raw["provenance"]["train_command"]  # trained on causal velocities, as served
    assert "--max-lanes" not in raw["provenance"]["train_command"]  # trained with the default 8 the manifest says
    assert "--lane-horizon 6" in raw["provenance"]["train_command"]


class Recording:
    """An OnnxPredictor that keeps the FeatureBatch of its last call."""

    def __init__(self, model: OnnxPredictor) -> None:
        self.model, self.name, self.sha256, self.manifest = model, model.name, model.sha256, model.manifest
        self.last = None

    def predict(self, features):
        self.last = features
        return self.model.predict(features)


def test_a_backward_velocity_model_gets_velocities_from_positions_not_the_frames(scene, tmp_path):
    payloads = [encode_perception(f) for f in scene_frames(scene, T0_NS)][:30]
    inputs = {}
    for rule in ("given", "backward"):
        model = Recording(OnnxPredictor(scoped_model(tmp_path / rule, velocities=rule)))
        pipe = make_pipeline(load_config(DEFAULT_CONFIG), scene.lane_map, model, RecordedBudget(set()), CollectingSink())
        for seq, raw in enumerate(payloads):
            process_frame(pipe, Received(raw, time.time_ns(), seq))
        inputs[rule] = model.last
    given, backward = inputs["given"], inputs["backward"]
    full = backward.hist_len == OBS_STEPS  # the model's agents (the demo scene's vehicles observe every step)
    assert np.array_equal(given.hist_pos, backward.hist_pos) and full.sum() >= 10
    # every step after the first: the backward difference of the positions (agent frame, 10 Hz, no gap)
    differences = np.diff(backward.hist_pos[full], axis=1) / 0.1
    np.testing.assert_allclose(backward.hist_vel[full, 1:], differences, atol=1e-3)
    assert np.abs(given.hist_vel[full, 1:] - differences).max() > 0.01  # the frames' own vx / vy differ from them


def test_the_models_batch_keeps_the_frames_order_with_a_new_object_first(scene, tmp_path):
    frames = list(zip(scene_frames(scene, T0_NS), range(25)))
    last, _ = frames[-1]
    newcomer = dataclasses.replace(last.objects[0], object_id="new", x=last.objects[0].x + 30.0)
    frames[-1] = (dataclasses.replace(last, objects=[newcomer, *last.objects]), 24)
    config = load_config(DEFAULT_CONFIG)
    recorder = Recording(OnnxPredictor(scoped_model(tmp_path)))
    pipe = make_pipeline(config, scene.lane_map, recorder, RecordedBudget(set()), CollectingSink())
    outcome = [process_frame(pipe, Received(encode_perception(f), time.time_ns(), rx)) for f, rx in frames][-1]
    assert outcome.prediction.objects[0].object_id == "new" and outcome.prediction.objects[0].fallback
    assert outcome.diagnostics.fallback_reasons.get("history", 0) >= 1
    # the newcomer is the batch's first row (a neighbour of the others), as training would hold it
    np.testing.assert_array_equal(recorder.last.hist_len, outcome.history.valid.sum(axis=1))
    assert recorder.last.hist_len[0] == 1 and recorder.last.num_agents == len(outcome.prediction.objects)
