"""The stages of the hot path, perception payload -> published prediction (serve and replay).

`process_frame` calls one function per stage and times each: decode, tracks, lanes, features, inference,
publish, log. Where the frame comes from and where its results go is the caller's business: serve hands in
frames from zenoh and a sink that publishes and logs, replay hands in recorded frames and a sink that
collects; the stages are the same functions (tracks -> `lookup_lanes` -> `build_features`, as in training).
They come in two halves, `prepare_frame` (decode to features) and `complete_frame` (inference to log), which
`process_frame` runs back to back; replay runs the first half for several frames, the model once for all of
them, then the second half for each (`edge_pred.runtime.replay`).

Fallback rule (constant velocity, `fallback: true`), so that the model only gets what it was trained on
(the model's `ModelScope`, from its manifest): each object that goes to the fallback is counted under the
first of these reasons that holds (`FrameDiagnostics.fallback_reasons`, `RuntimeCounters.fallback_reasons`):
- `class`: its class is not one of the model's `classes` (a pedestrian or cyclist for a vehicle model);
- `history`: fewer observed steps than the model's `min_history` (training's targets have all OBS_STEPS);
- `over_budget`: every other object of a frame that would overrun the budget;
- `agent_cap`: beyond the first `max_agents` objects of the frame (the objects fit for the model first,
  in frame order);
- `no_lane`: no candidate lane (looked up with the model's `max_lanes` and lane horizon, as in training).
Objects unfit for the model within the agent cap stay in the model's batch as neighbours, as every agent
present at t0 is in a training frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from edge_pred.baselines import ConstantVelocityModes
from edge_pred.contract import DT_S
from edge_pred.errors import MalformedFrame
from edge_pred.export.manifest import ModelScope
from edge_pred.features import AgentHistory, FeatureBatch, build_features, lookup_lanes_of_rows, own_history_features
from edge_pred.kernels.agents import observed_at_least
from edge_pred.kernels.map_frame import map_frame_constant_velocity, map_frame_hypotheses, map_frame_modes
from edge_pred.maps import FrameLanes, LaneMap
from edge_pred.prediction import HypothesisModes, Prediction, Predictor, normal_pairs
from edge_pred.runtime.messages import (
    PROB_DECIMALS,
    XY_DECIMALS,
    PerceptionFrame,
)
from edge_pred.runtime.pipeline.budget import FALLBACK_PART, FEATURES_PART, LANES_PART, MODEL_PART, OUTPUT_PART
from edge_pred.runtime.pipeline.records import (
    AGENT_CAP_REASON,
    CLASS_REASON,
    HISTORY_REASON,
    MAX_REASONS,
    NO_LANE_REASON,
    OVER_BUDGET_REASON,
    REASON_DTYPE,
    STAGES,
    AgentPlan,
    BudgetPolicy,
    FrameDiagnostics,
    FrameOutcome,
    InterfaceCodec,
    Limits,
    PathBatch,
    PreparedFrame,
    Received,
    RoutedFeatures,
    RuntimeCounters,
    BatchedPrediction,
    Sink,
)
from edge_pred.runtime.tracks import TrackTable

if TYPE_CHECKING:
    from edge_pred.runtime.predictor import ModelOutputs


@dataclass
class Pipeline:
    """The state and collaborators of the hot path (one per serve process or replay run)."""

    tracks: TrackTable
    lane_map: LaneMap
    predictor: Predictor
    fallback: Predictor
    model_sha256: str
    limits: Limits
    budget: BudgetPolicy
    sink: Sink
    codec: InterfaceCodec  # the interface's payloads
    scope: ModelScope = field(default_factory=ModelScope)  # what the model was trained for (its manifest)
    counters: RuntimeCounters = field(default_factory=RuntimeCounters)


class StageTimer:
    """Runs one stage function and records its wall time in ms; `cpu_ms` is this thread's CPU time while the
    timer runs (from creation, less its pauses: replay prepares other frames between a frame's two halves), plus
    the CPU of work done for the frame elsewhere (`add`: its share of a model call made for several frames)."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._cpu_ns = 0
        self._cpu_start = time.thread_time_ns()

    def cpu_ms(self) -> float:
        return (self._cpu_ns + time.thread_time_ns() - self._cpu_start) / 1e6

    def pause(self) -> None:
        self._cpu_ns += time.thread_time_ns() - self._cpu_start

    def resume(self) -> None:
        self._cpu_start = time.thread_time_ns()

    def add(self, stage: str, ms: float, cpu_ms: float) -> None:
        """Wall ms and CPU ms spent on the frame's stage outside this timer."""
        self.ms[stage] = self.ms.get(stage, 0.0) + ms
        self._cpu_ns += round(cpu_ms * 1e6)

    def run(self, stage: str, fn: Callable, *args):
        start = time.perf_counter_ns()
        try:
            return fn(*args)
        finally:
            self.ms[stage] = (time.perf_counter_ns() - start) / 1e6


_HISTORY_OR_NONE = np.array([HISTORY_REASON, ""], dtype=REASON_DTYPE)  # plan_agents' reason, indexed by enough (0 / 1)


def plan_agents(history: AgentHistory, classes: list[str], scope: ModelScope, max_agents: int) -> AgentPlan:
    """The fallback rule's class, history and agent-cap parts (classes: each history row's object class): the
    model's batch takes the first max_agents objects, those fit for the model first (frame order), then the
    rest, and keeps them in frame order, as a training frame holds its agents in the scene's order. A frame
    within the cap (serve's usual one) takes every row as it is, without ordering them; a frame of trained
    classes only (one set test) is fit where its history is long enough."""
    enough = observed_at_least(np.ascontiguousarray(history.valid), scope.min_history)
    reason = _HISTORY_OR_NONE[enough.astype(np.intp)]  # one lookup: "" where enough, else HISTORY_REASON
    if set(classes).issubset(scope.classes):
        fit = enough
    else:
        trained_class = np.array([c in scope.classes for c in classes], dtype=bool)
        fit = trained_class & enough
        reason[~trained_class] = CLASS_REASON
    if history.num_agents <= max_agents:
        rows = np.arange(history.num_agents)
        return AgentPlan(model_rows=rows, other_rows=rows[:0], usable=fit, reason=reason)
    order = np.concatenate([np.flatnonzero(fit), np.flatnonzero(~fit)])
    model_rows, other_rows = np.sort(order[:max_agents]), order[max_agents:]
    reason[other_rows[fit[other_rows]]] = AGENT_CAP_REASON
    return AgentPlan(model_rows=model_rows, other_rows=other_rows, usable=fit[model_rows], reason=reason)


def fallback_plan(plan: AgentPlan) -> AgentPlan:
    """Every object of the plan to the fallback (a frame over budget): those fit for the model for that reason."""
    none = np.zeros(0, dtype=np.int64)
    rows = np.arange(len(plan.reason))
    reason = np.where(np.isin(plan.reason, (CLASS_REASON, HISTORY_REASON)), plan.reason, OVER_BUDGET_REASON)
    return AgentPlan(model_rows=none, other_rows=rows, usable=none.astype(bool), reason=reason.astype(REASON_DTYPE))


def lookup_frame_lanes(pipe: Pipeline, history: AgentHistory, plan: AgentPlan) -> FrameLanes:
    """Candidate lanes of the model rows fit for the model (the training lookup, with the model's max_lanes and
    lane horizon)."""
    return lookup_lanes_of_rows(history, pipe.lane_map, np.where(plan.usable, plan.model_rows, -1), pipe.scope.max_lanes,
                                pipe.scope.lane_horizon_s)


def fallback_features(history: AgentHistory, rows: np.ndarray) -> FeatureBatch | None:
    """Inputs of the constant-velocity fallback (own history only, no lanes, no neighbours, its own velocities
    where the history has them) for the given rows."""
    if not len(rows):
        return None
    velocities = history.velocities if history.fallback_velocities is None else history.fallback_velocities
    return own_history_features(history, rows, velocities)


def frame_features(history: AgentHistory, plan: AgentPlan, candidates: FrameLanes, max_lanes: int) -> RoutedFeatures:
    model = build_features(history.subset(plan.model_rows), candidates, max_lanes) if len(plan.model_rows) else None
    used = plan.usable & (candidates.counts() > 0)
    if np.count_nonzero(used) == len(used) and not len(plan.other_rows):  # every object on the model (serve's usual frame)
        rows = plan.other_rows  # empty
    else:
        rows = np.sort(np.concatenate([plan.model_rows[~used], plan.other_rows])).astype(np.int64)
    return RoutedFeatures(model=model, model_used=used, fallback_rows=rows, fallback=fallback_features(history, rows))


def fallback_reasons(plan: AgentPlan, features: RoutedFeatures) -> dict[str, int]:
    """How many of the frame's fallback objects each reason of the fallback rule sent there (in the order the
    rows first give them): a fallback row without a reason in the plan is a usable model row without a lane."""
    if not len(features.fallback_rows):  # every object on the model
        return {}
    counts: dict[str, int] = {}
    for reason in plan.reason[features.fallback_rows].tolist():
        counts[reason] = counts.get(reason, 0) + 1
    if "" in counts:
        return {reason or NO_LANE_REASON: count for reason, count in counts.items()}
    return counts


def map_frame_batch(
    agent_ids: list[str], prediction: Prediction, features: FeatureBatch, fallback: bool, rows: np.ndarray, frame_rows: np.ndarray
) -> PathBatch:
    """The predictions of the given rows (int64) of features (frame_rows: their rows in the frame, int64) as a
    PathBatch in the map frame, xy and sigma rounded to XY_DECIMALS (float64, so that map coordinates of
    millions of metres, UTM, keep their millimetres), prob to PROB_DECIMALS, each mode's lane the first lane of
    the candidate it follows: one kernel call (`kernels.map_frame`), reading the modes where the prediction holds
    them (no gather copy first): the model's selected from its hypotheses, the fallback's extrapolated, in the
    same pass."""
    names, origin, yaw, scales = features.lane_names, features.origin, features.yaw, (10.0**XY_DECIMALS, 10.0**PROB_DECIMALS)
    if isinstance(prediction, HypothesisModes):
        h = prediction.hypotheses
        z = normal_pairs(h.seed, len(h.prob) * (h.k - 1))
        arrays = map_frame_hypotheses(h.mu, h.sigma, h.prob, h.lane_index, h.k, z, rows, origin, yaw, features.first_lane, len(names),
                                      *scales)
    elif isinstance(prediction, ConstantVelocityModes):
        f = prediction.features
        arrays = map_frame_constant_velocity(f.hist_pos, f.hist_vel, f.hist_len, prediction.gains, prediction.sigmas, DT_S, rows, origin,
                                             yaw, *scales)
    else:
        paths = prediction.mode_paths()
        arrays = map_frame_modes(paths.xy, paths.sigma, paths.source, paths.lane_index, prediction.prob, rows, origin, np.cos(yaw),
                                 np.sin(yaw), features.first_lane, len(names), *scales)
    xy, sigma, prob, lane_index, used = arrays
    return PathBatch([agent_ids[r] for r in frame_rows.tolist()], fallback, prob, lane_index, [names[i] for i in used.tolist()],
                     xy, sigma, frame_rows)


def predict_batches(pipe: Pipeline, history: AgentHistory, plan: AgentPlan, features: RoutedFeatures,
                    shared: ModelOutputs | None) -> tuple[list[PathBatch], float]:
    """Model predictions where the fallback rule allows, constant velocity elsewhere: one PathBatch each, and
    the CPU ms of the model's own call (`Prediction.model_cpu_ms`). shared: the frame's outputs of a model call
    made for several frames (replay), None to call the model here."""
    batches, model_cpu_ms = [], 0.0
    if np.count_nonzero(features.model_used):
        start = time.perf_counter_ns()
        used = np.flatnonzero(features.model_used)
        if shared is None:
            prediction = pipe.predictor.predict(features.model)
        else:
            prediction = pipe.predictor.select(shared.outputs, shared.model_cpu_ms)
        model_cpu_ms = prediction.model_cpu_ms
        batches.append(map_frame_batch(history.agent_ids, prediction, features.model, False, used, plan.model_rows[used]))
        pipe.budget.observe(MODEL_PART, len(plan.model_rows), (time.perf_counter_ns() - start) / 1e6)
    if features.fallback is not None:
        start = time.perf_counter_ns()
        rows = features.fallback_rows
        cv = pipe.fallback.predict(features.fallback)
        batches.append(map_frame_batch(history.agent_ids, cv, features.fallback, True, np.arange(len(rows)), rows))
        pipe.budget.observe(FALLBACK_PART, len(rows), (time.perf_counter_ns() - start) / 1e6)
    return batches, model_cpu_ms


def publish_prediction(pipe: Pipeline, frame: PerceptionFrame, batches: list[PathBatch], received: Received):
    """Encode the prediction frame (the interface's codec) and hand it to the sink; returns (frame, payload)."""
    prediction = BatchedPrediction(frame.stamp_ns, frame.seq, pipe.model_sha256, DT_S,
                                   (time.time_ns() - received.received_ns) / 1e6, batches)
    payload = pipe.codec.encode(prediction, frame, batches)
    pipe.sink.publish(payload)
    return prediction, payload


def _count(pipe: Pipeline, diagnostics: FrameDiagnostics, track_counters: tuple[int, int]) -> None:
    counters = pipe.counters
    counters.received += 1
    setattr(counters, diagnostics.status, getattr(counters, diagnostics.status) + 1)
    counters.rejected_objects += diagnostics.rejected_objects
    counters.fallback_objects += diagnostics.fallback_agents
    for reason, count in diagnostics.fallback_reasons.items():
        counters.fallback_reasons[reason] = counters.fallback_reasons.get(reason, 0) + count
    counters.over_budget_frames += int(diagnostics.over_budget)
    counters.track_restarts, counters.dropped_tracks = track_counters


def finish(pipe: Pipeline, prepared: PreparedFrame) -> FrameOutcome:
    """Log the frame, count it and report its diagnostics."""
    outcome, timer = prepared.outcome, prepared.timer
    diagnostics = outcome.diagnostics
    _count(pipe, diagnostics, prepared.track_counters)
    timer.run("log", pipe.sink.log, outcome)
    diagnostics.stages_ms = {stage: round(timer.ms.get(stage, 0.0), 4) for stage in STAGES}
    diagnostics.total_ms = round((time.time_ns() - outcome.received.received_ns) / 1e6, 4)
    diagnostics.cpu_ms = round(timer.cpu_ms(), 4)
    diagnostics.counters = pipe.counters.snapshot()
    if diagnostics.status == "predicted":
        pipe.budget.observe(OUTPUT_PART, diagnostics.model_agents + diagnostics.fallback_agents, timer.ms["publish"] + timer.ms["log"])
    pipe.sink.report(diagnostics)
    return outcome


def process_frame(pipe: Pipeline, received: Received) -> FrameOutcome:
    """One received payload through every stage (see the module docstring): `prepare_frame`'s stages, then
    `complete_frame`'s, with no pause between."""
    return _complete(pipe, _prepare(pipe, received), None)


def prepare_frame(pipe: Pipeline, received: Received) -> PreparedFrame:
    """The stages up to the features: decode, tracks, the fallback rule's plan, lanes, features. Its timer is
    paused at the end (`complete_frame` resumes it), so that frames prepared after it do not count in its CPU."""
    prepared = _prepare(pipe, received)
    prepared.timer.pause()
    return prepared


def complete_frame(pipe: Pipeline, prepared: PreparedFrame, shared: ModelOutputs | None = None) -> FrameOutcome:
    """The stages from the inference on: inference, publish, log (`finish`). shared: the frame's outputs of a
    model call made for several frames (replay), whose wall and CPU shares count in its inference stage."""
    prepared.timer.resume()
    return _complete(pipe, prepared, shared)


def _prepare(pipe: Pipeline, received: Received) -> PreparedFrame:
    timer = StageTimer()
    diagnostics = FrameDiagnostics(rx_index=received.rx_index, received_ns=received.received_ns, status="malformed")
    outcome = FrameOutcome(received=received, diagnostics=diagnostics)
    limits, tracks = pipe.limits, pipe.tracks
    try:
        if received.refused:
            raise MalformedFrame(received.refused)
        frame = timer.run("decode", pipe.codec.decode, received, limits)
    except MalformedFrame as exc:
        diagnostics.reason = exc.reason
        return PreparedFrame(outcome, timer, (tracks.counters.restarts, tracks.counters.dropped_tracks))
    outcome.frame = frame
    classes = frame.object_classes()
    diagnostics.source_seq, diagnostics.objects = frame.seq, len(classes)
    diagnostics.rejected, diagnostics.rejected_objects = frame.rejected[:MAX_REASONS], frame.rejected_count
    history = timer.run("tracks", tracks.update, frame, received.received_ns)
    diagnostics.status = "stale" if received.stale else tracks.last_status
    track_counters = (tracks.counters.restarts, tracks.counters.dropped_tracks)
    if history is None or received.stale:
        return PreparedFrame(outcome, timer, track_counters)
    outcome.history = history
    plan = plan_agents(history, classes, pipe.scope, limits.max_agents)
    usable = int(np.count_nonzero(plan.usable))
    diagnostics.over_budget = bool(usable) and pipe.budget.over_budget(received, plan)
    if diagnostics.over_budget:
        plan, usable = fallback_plan(plan), 0
    candidates = timer.run("lanes", lookup_frame_lanes, pipe, history, plan)
    pipe.budget.observe(LANES_PART, usable, timer.ms["lanes"])
    features = timer.run("features", frame_features, history, plan, candidates, pipe.scope.max_lanes)
    pipe.budget.observe(FEATURES_PART, history.num_agents, timer.ms["features"])
    return PreparedFrame(outcome, timer, track_counters, plan, features)


def _complete(pipe: Pipeline, prepared: PreparedFrame, shared: ModelOutputs | None) -> FrameOutcome:
    timer, outcome = prepared.timer, prepared.outcome
    if prepared.features is None:
        return finish(pipe, prepared)
    diagnostics, history, plan, features = outcome.diagnostics, outcome.history, prepared.plan, prepared.features
    batches, model_cpu_ms = timer.run("inference", predict_batches, pipe, history, plan, features, shared)
    if shared is not None:
        timer.add("inference", shared.wall_ms, shared.cpu_ms)
    diagnostics.model_cpu_ms = round(model_cpu_ms, 4)
    outcome.batches = batches
    diagnostics.status = "predicted"
    diagnostics.model_agents = sum(len(b.object_ids) for b in batches if not b.fallback)
    diagnostics.fallback_agents = history.num_agents - diagnostics.model_agents
    diagnostics.fallback_reasons = fallback_reasons(plan, features)
    outcome.prediction, outcome.payload = timer.run("publish", publish_prediction, pipe, outcome.frame, batches, outcome.received)
    return finish(pipe, prepared)
