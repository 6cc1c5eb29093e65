"""The records of the hot path: what the stages hand each other, the sink and the diagnostics, and the
protocols of the pipeline's collaborators (interface codec, sink, budget policy).

Fallback reasons, in the order of the fallback rule (`edge_pred.runtime.pipeline.stages`): CLASS_REASON,
HISTORY_REASON, OVER_BUDGET_REASON, AGENT_CAP_REASON, NO_LANE_REASON.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Protocol

import numpy as np
import orjson

from edge_pred.runtime.messages import DIAGNOSTICS_SCHEMA, PerceptionFrame, PredictedMode, PredictedObject, PredictionFrame

if TYPE_CHECKING:
    from edge_pred.features import AgentHistory, FeatureBatch
    from edge_pred.runtime.pipeline.stages import StageTimer

STAGES = ("decode", "tracks", "lanes", "features", "inference", "publish", "log")
# Why an object got the fallback, in the order of the fallback rule
CLASS_REASON, HISTORY_REASON, OVER_BUDGET_REASON, AGENT_CAP_REASON, NO_LANE_REASON = (
    "class", "history", "over_budget", "agent_cap", "no_lane")
MAX_REASONS = 16  # rejection reasons kept in a frame's diagnostics (all rejected objects are counted)
REASON_DTYPE = np.dtype("<U16")  # a dtype object: arrays of it made without parsing its name


@dataclass
class Received:
    """One perception payload as it arrived: bytes, wall-clock receive time, arrival index.

    stale: a newer frame arrived before this one could be processed (serve), or was recorded so (replay).
    refused: why the payload was refused at receipt (raw is then empty), e.g. over the size cap.
    """

    raw: bytes
    received_ns: int
    rx_index: int
    stale: bool = False
    refused: str | None = None


@dataclass
class Limits:
    max_agents: int
    max_objects: int
    max_frame_bytes: int


@dataclass
class RuntimeCounters:
    """Cumulative counts since start: every received frame ends in exactly one of the status counters
    (predicted, stale, duplicate, late, malformed); track_restarts and dropped_tracks are the track table's
    (`edge_pred.runtime.tracks`: sources that restarted with their clock set back, and tracks forgotten,
    unseen for longer than [tracks] drop_after_s or at such a restart)."""

    received: int = 0
    predicted: int = 0
    stale: int = 0
    duplicate: int = 0
    late: int = 0
    malformed: int = 0
    rejected_objects: int = 0
    over_budget_frames: int = 0
    fallback_objects: int = 0
    log_dropped: int = 0
    log_errors: int = 0
    track_restarts: int = 0
    dropped_tracks: int = 0
    fallback_reasons: dict[str, int] = field(default_factory=dict)  # fallback objects by reason (the fallback rule)

    def snapshot(self) -> RuntimeCounters:
        """A copy that later counts leave alone (its own fallback_reasons): dataclasses.replace's result, without
        its walk over the fields."""
        copy = object.__new__(RuntimeCounters)
        copy.__dict__.update(self.__dict__)
        copy.fallback_reasons = dict(self.fallback_reasons)
        return copy


@dataclass
class FrameDiagnostics:
    """What happened to one received frame (`edge_pred/diagnostics`, and the log)."""

    rx_index: int
    received_ns: int
    status: str  # predicted | stale | duplicate | late | malformed
    source_seq: int | None = None
    reason: str | None = None
    objects: int = 0
    model_agents: int = 0
    fallback_agents: int = 0
    fallback_reasons: dict[str, int] = field(default_factory=dict)  # the fallback agents by reason (the fallback rule)
    rejected: list[str] = field(default_factory=list)  # the first MAX_REASONS reasons
    rejected_objects: int = 0
    over_budget: bool = False
    stages_ms: dict[str, float] = field(default_factory=dict)
    total_ms: float = 0.0  # receive time to the end of the log stage (wall clock)
    cpu_ms: float = 0.0  # CPU time of this thread on the frame (what the frame cost, without waiting)
    model_cpu_ms: float = 0.0  # of cpu_ms, the part inside the exported model's session.run (the inference stage's core)
    counters: RuntimeCounters = field(default_factory=RuntimeCounters)

    def encode(self) -> bytes:
        """The JSON record: the schema, then every field in order (orjson writes the dataclass itself, its
        counters' dataclass within: 2x faster than a dict of the fields, 16x than dataclasses.asdict's copy)."""
        return _DIAGNOSTICS_HEAD + orjson.dumps(self)[1:]


_DIAGNOSTICS_HEAD = orjson.dumps({"schema": DIAGNOSTICS_SCHEMA})[:-1] + b","  # the record up to its first field


@dataclass
class AgentPlan:
    """Which rows of a frame's history go to the model (model_rows) and which do not (other_rows).

    usable: (len(model_rows),) bool, the row is fit for the model (its class and history), so that the model's
    prediction is used. reason: (A,) str per row of the history, why it goes to the fallback whatever its lanes
    (class, history, over_budget, agent_cap), "" where it may get the model.
    """

    model_rows: np.ndarray
    other_rows: np.ndarray
    usable: np.ndarray
    reason: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=REASON_DTYPE))


@dataclass
class RoutedFeatures:
    """Model inputs of the model rows; fallback inputs (no lanes) of the rows that cannot use the model.

    model_used: (len(model_rows),) bool, the row has enough history and a candidate lane.
    fallback_rows: indices into the frame's history of every other row; fallback: their inputs (or None).
    """

    model: FeatureBatch | None
    model_used: np.ndarray
    fallback_rows: np.ndarray
    fallback: FeatureBatch | None


@dataclass
class FrameOutcome:
    """Everything one frame produced, for the sink (publish, log) and for replay's comparisons."""

    received: Received
    diagnostics: FrameDiagnostics
    frame: PerceptionFrame | None = None
    history: AgentHistory | None = None
    prediction: PredictionFrame | None = None
    payload: bytes | None = None
    batches: list[PathBatch] = field(default_factory=list)  # the prediction's paths by batch (the log's Gaussians)


@dataclass
class PreparedFrame:
    """A frame through the stages up to its features (`stages.prepare_frame`), its inference, publish and log to
    come (`stages.complete_frame`). plan and features are None where it ends without a prediction (malformed,
    stale, not tracked); track_counters: the track table's (restarts, dropped_tracks) after its tracks stage,
    which its counters report whatever frames were tracked since."""

    outcome: FrameOutcome
    timer: StageTimer
    track_counters: tuple[int, int]
    plan: AgentPlan | None = None
    features: RoutedFeatures | None = None

    @property
    def model_features(self) -> FeatureBatch | None:
        """The inputs of the frame's model call, None where it makes none."""
        features = self.features
        return features.model if features is not None and np.count_nonzero(features.model_used) else None


@dataclass
class PathBatch:
    """R objects of one predictor (model or fallback), H modes each, as arrays, so that the output stage
    writes them in one pass: object_ids (R), fallback (the batch's), prob (R, H) float64 rounded to
    PROB_DECIMALS, lane_index (R, H) int64: each mode's lane id as an index into lane_names (the batch's
    distinct lane ids), -1 for none, map-frame paths xy (R, H, T, 2) and Gaussians sigma (R, H, T, 3)
    float64 rounded to XY_DECIMALS, frame_rows (R,) int64: each object's row in its frame (the published
    order)."""

    object_ids: list[str]
    fallback: bool
    prob: np.ndarray
    lane_index: np.ndarray
    lane_names: list[str]
    xy: np.ndarray
    sigma: np.ndarray
    frame_rows: np.ndarray

    def lane_ids(self, row: int) -> list[str | None]:
        """The lane id of each mode of the batch's object of that row, None for none."""
        return [self.lane_names[i] if i >= 0 else None for i in self.lane_index[row].tolist()]

    def predicted_object(self, row: int) -> PredictedObject:
        """The batch's object of that row, each mode's arrays a view into xy and sigma."""
        modes = [PredictedMode(*mode) for mode in zip(self.prob[row].tolist(), self.lane_ids(row), self.xy[row], self.sigma[row])]
        return PredictedObject(self.object_ids[row], self.fallback, modes)

    def predicted_objects(self) -> list[PredictedObject]:
        return [self.predicted_object(row) for row in range(len(self.object_ids))]


def objects_in_frame_order(batches: list[PathBatch]) -> list[PredictedObject]:
    """Every batch's objects, in the order of their frame rows."""
    by_row = {}
    for batch in batches:
        by_row.update(zip(batch.frame_rows.tolist(), batch.predicted_objects()))
    return [by_row[row] for row in sorted(by_row)]


class BatchedPrediction(PredictionFrame):
    """The pipeline's prediction frame: its objects are made from its batches when first read. Serve's codecs
    write from the batches and never read them; replay and the tests do."""

    def __init__(self, stamp_ns: int, source_seq: int, model_sha256: str, dt_s: float, latency_ms: float,
                 batches: list[PathBatch]) -> None:
        self.stamp_ns, self.source_seq, self.model_sha256, self.dt_s, self.latency_ms = (
            stamp_ns, source_seq, model_sha256, dt_s, latency_ms)
        self.batches = batches

    @cached_property
    def objects(self) -> list[PredictedObject]:
        return objects_in_frame_order(self.batches)


class InterfaceCodec(Protocol):
    """The interface's input decoding and output encoding (the only parts of the hot path that differ)."""

    def decode(self, received: Received, limits: Limits) -> PerceptionFrame: ...

    def encode(self, prediction: PredictionFrame, frame: PerceptionFrame, batches: list[PathBatch]) -> bytes: ...


class Sink(Protocol):
    def publish(self, payload: bytes) -> None: ...

    def log(self, outcome: FrameOutcome) -> None: ...

    def report(self, diagnostics: FrameDiagnostics) -> None: ...


class BudgetPolicy(Protocol):
    def over_budget(self, received: Received, plan: AgentPlan) -> bool: ...

    def observe(self, part: str, count: int, ms: float) -> None: ...
