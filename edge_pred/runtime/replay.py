"""`edge-pred replay LOG.mcap [LOG2.mcap ...]`: the recorded perception frames through the serve pipeline.

The same stages as serve, no network: the frames are fed in arrival order with serve's own decisions that
depended on the clock (which frames were stale, which were over budget, from the recorded diagnostics), so
that with the same model the prediction frames come out identical. `--batch-frames K` (default 8) takes K
consecutive frames through `prepare_frame` (decode to features), the model once for all of them
(`OnnxPredictor.run_frames`: the same bits per agent as K calls), then each through `complete_frame` (mode
selection with the same seed, map frame, fallback, publish, counters) in order: serve's `process_frame` runs
the two back to back, and so does K 1. With K > 1 each batch's model call runs on a thread of its own while
the main thread completes the batch before and prepares the one after (`overlapped_batches`): two cores.
A frame's model_cpu_ms, inference stage and frame_ms hold its agents' share of the shared call's CPU and wall
time. Reports:
- frames / recorded / predicted / matched: a replayed prediction frame matches the recorded one when it
  has the same objects, fallback flags and mode counts and every prob, xy and sigma value is within
  MATCH_TOLERANCE; max_abs_diff is the largest difference over all compared frames;
- k6 minADE / minFDE / MR of the replayed predictions against the positions the objects were then
  observed at in the same log (objects observed at all 30 later steps; edge_pred.metrics definitions);
- latency_ms p50 / p99 of the replayed pipeline per frame, recorded_latency_ms of serve's
  receive-to-publish, speed_x = the log's time span / replay wall time (cpu_speed_x: / its CPU time;
  overall_speed_x: / the wall time of the whole replay before the plots: reading the log, loading the map
  and model, the pipeline, the comparison and the scoring); model_cpu_share: the exported model's
  `session.run` CPU / replay's CPU, and model_bound_speed_x = the log's span / that model CPU, the speed a
  replay whose every other stage cost nothing would reach;
- `--plot DIR`: pictures and an index.md (`edge_pred.runtime.plots`): `--plot-frames` scenes, a close-up of
  each `--plot-object ID`, the timing chart, accuracy over the log; `--model PATH`: A/B on the same log.
"""

from __future__ import annotations

import argparse
import json
import logging
import struct
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MATCH_TOLERANCE = 1e-4


@dataclass
class RecordedLog:
    """A serve log's contents, by arrival index (rx_index)."""

    metadata: dict[str, str]
    perception: list  # Received, in arrival order
    predictions: dict[int, bytes]
    diagnostics: dict[int, dict]

    @property
    def span_s(self) -> float:
        if len(self.perception) < 2:
            return 0.0
        return (self.perception[-1].received_ns - self.perception[0].received_ns) / 1e9


def read_log(paths: list[Path]) -> RecordedLog:
    """Perception payloads, prediction payloads, diagnostics and metadata of one or more (rotated) files."""
    from mcap.reader import make_reader

    from edge_pred.runtime.autoware.types import TRACKED_OBJECTS
    from edge_pred.runtime.messages import DIAGNOSTICS_SCHEMA, PERCEPTION_SCHEMA, PREDICTION_SCHEMA
    from edge_pred.runtime.pipeline.records import Received
    from edge_pred.runtime.recorder import METADATA_NAME

    metadata: dict[str, str] = {}
    perception, predictions, diagnostics = [], {}, {}
    read = {PERCEPTION_SCHEMA, TRACKED_OBJECTS, PREDICTION_SCHEMA, DIAGNOSTICS_SCHEMA}
    for path in paths:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            for record in reader.iter_metadata():
                if record.name == METADATA_NAME:
                    metadata = dict(record.metadata)
            for name, sequence, log_time, data in log_messages(reader, stream, read):
                if name in (PERCEPTION_SCHEMA, TRACKED_OBJECTS):  # the autoware interface's input: its CDR
                    perception.append(Received(raw=data, received_ns=log_time, rx_index=sequence))
                elif name == PREDICTION_SCHEMA:
                    predictions[sequence] = data
                else:
                    diagnostics[sequence] = json.loads(data)
    perception.sort(key=lambda r: r.rx_index)
    return RecordedLog(metadata, perception, predictions, diagnostics)


RECORD_HEADER = struct.Struct("<BQ")  # an MCAP record's opcode and length
MESSAGE_HEADER = struct.Struct("<HIQQ")  # a message record's channel id, sequence, log time and publish time


def log_messages(reader, stream, schemas: set[str]) -> Iterator[tuple[str, int, int, bytes]]:
    """(schema name, sequence, log time, data) of a file's messages whose schema is one of schemas, in the order
    of mcap's `iter_messages(log_time_order=False)`. In a finished file (a summary with chunk indexes) only the
    chunks holding such messages are read, and of their records only those messages are copied out (mcap's
    iter_messages parses and copies every record of a chunk in Python, the drawn scene's too)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:  # no chunk index: mcap reads the file record by record
        for schema, _, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.name in schemas:
                yield schema.name, message.sequence, message.log_time, message.data
        return
    names = {channel_id: summary.schemas[channel.schema_id].name for channel_id, channel in summary.channels.items()
             if channel.schema_id in summary.schemas}
    wanted = {channel_id: name for channel_id, name in names.items() if name in schemas}
    for index in summary.chunk_indexes:
        if index.message_index_offsets and wanted.keys().isdisjoint(index.message_index_offsets):
            continue
        stream.seek(index.chunk_start_offset + RECORD_HEADER.size)
        yield from chunk_messages(Chunk.read(ReadDataStream(stream)), wanted)


def chunk_messages(chunk, wanted: dict[int, str]) -> Iterator[tuple[str, int, int, bytes]]:
    """(schema name, sequence, log time, data) of the chunk's messages on the wanted channels (id -> schema name)."""
    from mcap.opcode import Opcode
    from mcap.stream_reader import get_chunk_data_stream

    records, size = get_chunk_data_stream(chunk)
    view = memoryview(records.read(size))
    offset = 0
    while offset < size:
        opcode, length = RECORD_HEADER.unpack_from(view, offset)
        offset += RECORD_HEADER.size
        if opcode == Opcode.MESSAGE:
            channel_id, sequence, log_time, _ = MESSAGE_HEADER.unpack_from(view, offset)
            name = wanted.get(channel_id)
            if name is not None:
                yield name, sequence, log_time, view[offset + MESSAGE_HEADER.size:offset + length].tobytes()
        offset += length


class CollectingSink:
    """Replay's sink: nothing leaves the process; the outcomes are kept by the caller."""

    def publish(self, payload: bytes) -> None:
        return None

    def log(self, outcome) -> None:
        return None

    def report(self, diagnostics) -> None:
        return None


@dataclass
class PayloadMatch:
    matched: bool
    max_abs_diff: float


def compare_frames(recorded: bytes, replayed: ReplayedFrame | None) -> PayloadMatch:
    """The match rule of the module docstring (inf difference when the structure differs). Where the recorded
    payload's objects are the same JSON text as the replayed payload's, they are the same values, and only
    the recorded payload is decoded otherwise."""
    from edge_pred.runtime.messages import decode_prediction

    if replayed is None:
        return PayloadMatch(False, float("inf"))
    text = _objects_text(recorded)
    if text is not None and text == _objects_text(replayed.payload):
        return PayloadMatch(True, 0.0)
    a, b = decode_prediction(recorded), replayed.prediction
    same = [o.object_id for o in a.objects] == [o.object_id for o in b.objects] and all(
        x.fallback == y.fallback and len(x.modes) == len(y.modes) for x, y in zip(a.objects, b.objects)
    )
    if not same:
        return PayloadMatch(False, float("inf"))
    diff = 0.0
    for x, y in zip(a.objects, b.objects):
        for mx, my in zip(x.modes, y.modes):
            diff = max(diff, abs(mx.prob - my.prob), float(np.abs(mx.xy - my.xy).max()), float(np.abs(mx.sigma - my.sigma).max()))
    return PayloadMatch(diff <= MATCH_TOLERANCE, diff)


OBJECTS_KEY = b'"objects":'


def _objects_text(payload: bytes) -> bytes | None:
    """A prediction payload from its "objects" key on (the last top-level key encode_prediction writes; a key
    cannot occur earlier inside a string, where quotes are escaped), or None without one."""
    start = payload.find(OBJECTS_KEY)
    return payload[start:] if start >= 0 else None


@dataclass
class ReplayedFrame:
    rx_index: int
    step: int
    frame: object  # PerceptionFrame
    history: object  # AgentHistory
    prediction: object  # PredictionFrame
    payload: bytes


@dataclass
class ReplayRun:
    frames: list[ReplayedFrame]
    frame_ms: list[float]
    stage_ms: dict[str, list[float]]
    wall_s: float
    cpu_s: float  # process CPU time of the replay loop
    model_cpu_s: float  # of it, the exported model's session.run (the frames' diagnostics model_cpu_ms)
    truth: dict[str, tuple[int, np.ndarray]]  # object id -> (first grid step, (steps, 2) observed x, y; NaN unseen)
    batch_frames: int = 1  # consecutive frames given to the model in one call

    def future(self, object_id: str, step: int) -> np.ndarray | None:
        """(PRED_STEPS, 2) observed positions of an object after `step` (a read-only view), or None unless all
        30 were observed."""
        from edge_pred.contract import PRED_STEPS

        first, points = self.truth.get(object_id, (0, NO_POINTS))
        start = step + 1 - first
        if start < 0 or start + PRED_STEPS > len(points):
            return None
        window = points[start:start + PRED_STEPS]
        return None if np.isnan(window[:, 0]).any() else window


NO_POINTS = np.empty((0, 2))


def observed_tracks(seen: dict[str, dict[int, tuple[float, float]]]) -> dict[str, tuple[int, np.ndarray]]:
    """{object id: {grid step: (x, y)}} -> {object id: (first step, (last - first + 1, 2) positions, NaN where
    the object was not seen)}, read-only."""
    tracks = {}
    for object_id, by_step in seen.items():
        steps = np.fromiter(by_step, dtype=np.int64, count=len(by_step))
        first = int(steps.min())
        points = np.full((int(steps.max()) - first + 1, 2), np.nan)
        points[steps - first] = list(by_step.values())
        points.flags.writeable = False
        tracks[object_id] = (first, points)
    return tracks


@dataclass
class RunCollector:
    """What replay keeps of each frame, in frame order (`ReplayRun`'s lists and the observed positions)."""

    frames: list[ReplayedFrame] = field(default_factory=list)
    frame_ms: list[float] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    model_cpu_ms: float = 0.0
    seen: dict[str, dict[int, tuple[float, float]]] = field(default_factory=dict)  # object id -> {grid step: (x, y)}

    def add(self, outcome, frame_ms: float) -> None:
        from edge_pred.runtime.tracks import grid_step

        if outcome.frame is not None:
            step = grid_step(outcome.frame.stamp_ns)
            frame = outcome.frame  # its columns, not its objects (a decoded frame makes those only when read)
            for object_id, xy in zip(frame.object_ids(), frame.object_kinematics()[:, :2].tolist()):
                self.seen.setdefault(object_id, {}).setdefault(step, tuple(xy))
        if outcome.prediction is None:
            return
        self.frame_ms.append(frame_ms)
        self.model_cpu_ms += outcome.diagnostics.model_cpu_ms
        for stage, ms in outcome.diagnostics.stages_ms.items():
            self.stage_ms.setdefault(stage, []).append(ms)
        self.frames.append(ReplayedFrame(outcome.received.rx_index, step, outcome.frame, outcome.history,
                                         outcome.prediction, outcome.payload))


@dataclass
class PreparedBatch:
    """Consecutive frames through `prepare_frame`, each with the wall ns it took."""

    prepared: list  # PreparedFrame
    prepare_ns: list[int]


def replay_frames(recorded: RecordedLog, pipe, batch_frames: int = 1) -> ReplayRun:
    """Every recorded payload through the serve stages, with serve's stale decisions: batch_frames consecutive
    frames at a time through `prepare_frame`, the model once for all of them (`model_outputs`), then each
    through `complete_frame` in order, the model calls beside the other stages (`overlapped_batches`);
    batch_frames 1 is `process_frame` frame by frame. A frame's frame_ms is
    the wall time of its two halves plus its share of the model call's (`OnnxPredictor.run_frames`)."""
    from edge_pred.runtime.pipeline.records import Received

    if batch_frames < 1:
        raise ValueError(f"batch_frames must be >= 1, got {batch_frames}")
    stale = {rx for rx, d in recorded.diagnostics.items() if d.get("status") == "stale"}
    received = [Received(raw=rec.raw, received_ns=rec.received_ns, rx_index=rec.rx_index, stale=rec.rx_index in stale)
                for rec in recorded.perception]
    collector = RunCollector()
    chunks = [received[first:first + batch_frames] for first in range(0, len(received), batch_frames)]
    start, cpu_start = time.perf_counter(), time.process_time()
    if batch_frames == 1:
        for chunk in chunks:
            ready = prepare_batch(pipe, chunk)
            complete_batch(pipe, ready, model_outputs(pipe.predictor, ready.prepared, batch_frames), collector)
    else:
        overlapped_batches(pipe, chunks, batch_frames, collector)
    wall_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
    return ReplayRun(collector.frames, collector.frame_ms, collector.stage_ms, wall_s, cpu_s, collector.model_cpu_ms / 1e3,
                     observed_tracks(collector.seen), batch_frames)


GIL_SWITCH_S = 50e-6  # the interpreter's switch interval while the model thread runs (Python's default: 5 ms)


def overlapped_batches(pipe, chunks: list[list], batch_frames: int, collector: RunCollector) -> None:
    """Each batch's model call on a thread of its own while this thread completes the batch before it and
    prepares the next (ONNX Runtime releases the GIL in session.run; a frame's stages depend on earlier frames
    only through the tracks, which only `prepare_frame` changes, in order); batches are completed in order.
    The switch interval is shortened meanwhile: at Python's 5 ms the model thread waited about that long for
    the GIL before and after each call, behind this thread's stages, and the two barely overlapped."""
    import sys
    from concurrent.futures import ThreadPoolExecutor

    interval = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_S)
    try:
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="replay-model") as model_thread:
            pending = None
            for chunk in chunks:
                ready = prepare_batch(pipe, chunk)
                running = model_thread.submit(model_outputs, pipe.predictor, ready.prepared, batch_frames)
                if pending is not None:
                    complete_batch(pipe, pending[0], pending[1].result(), collector)
                pending = (ready, running)
            if pending is not None:
                complete_batch(pipe, pending[0], pending[1].result(), collector)
    finally:
        sys.setswitchinterval(interval)


def prepare_batch(pipe, chunk: list) -> PreparedBatch:
    from edge_pred.runtime.pipeline.stages import prepare_frame

    batch = PreparedBatch([], [])
    for frame_received in chunk:
        t0 = time.perf_counter_ns()
        batch.prepared.append(prepare_frame(pipe, frame_received))
        batch.prepare_ns.append(time.perf_counter_ns() - t0)
    return batch


def complete_batch(pipe, batch: PreparedBatch, outputs: list, collector: RunCollector) -> None:
    """Each frame of the batch through `complete_frame` with its model outputs, in order, into the collector."""
    from edge_pred.runtime.pipeline.stages import complete_frame

    for ready, shared, spent_ns in zip(batch.prepared, outputs, batch.prepare_ns):
        t0 = time.perf_counter_ns()
        outcome = complete_frame(pipe, ready, shared)
        model_ms = shared.wall_ms if shared is not None else 0.0
        collector.add(outcome, (spent_ns + time.perf_counter_ns() - t0) / 1e6 + model_ms)


def model_outputs(predictor, prepared: list, batch_frames: int) -> list:
    """Each prepared frame's model outputs (ModelOutputs) from one call for all those that make one, None for
    the others; all None frame by frame (batch_frames 1: each calls the model itself, as serve does)."""
    inputs = [p.model_features for p in prepared]
    rows = [i for i, features in enumerate(inputs) if features is not None]
    shared = [None] * len(prepared)
    if batch_frames > 1 and rows:
        for i, outputs in zip(rows, predictor.run_frames([inputs[i] for i in rows])):
            shared[i] = outputs
    return shared


def accuracy(run: ReplayRun) -> dict:
    """k6 minADE / minFDE / MR (and n) of the replayed predictions against the log's later positions."""
    from edge_pred.contract import PRED_STEPS
    from edge_pred.metrics import TargetErrors, summarize, target_errors
    from edge_pred.prediction import Prediction

    by_modes: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}  # mode count -> targets
    for replayed in run.frames:
        for _, batch, index in frame_order(replayed.prediction.batches):
            future = run.future(batch.object_ids[index], replayed.step)
            if future is not None:
                by_modes.setdefault(batch.xy.shape[1], []).append((batch.xy[index], batch.prob[index], future))
    parts = []
    for k, targets in by_modes.items():
        n = len(targets)
        xy, prob, futures = (np.stack(column) for column in zip(*targets))
        prediction = Prediction(xy=xy, sigma=np.zeros((n, k, PRED_STEPS, 3), dtype=np.float32),
                                prob=prob.astype(np.float32), lane_index=np.full((n, k), -1))
        # map-frame paths and truths: identity agent frame (distances do not depend on the frame)
        parts.append(target_errors(prediction, futures, np.zeros((n, 2)), np.zeros(n), None))
    errors = TargetErrors.concat(parts)
    k6 = asdict(summarize(errors).k6)
    return {"minade": k6["minade"], "minfde": k6["minfde"], "mr": k6["mr"], "n": errors.count}


def frame_order(batches: list) -> list[tuple[int, object, int]]:
    """(frame row, batch, index in the batch) of every object of a prediction's batches, in frame order."""
    return sorted((row, batch, index) for batch in batches for index, row in enumerate(batch.frame_rows.tolist()))


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None}
    return {"p50": round(float(np.percentile(values, 50)), 3), "p99": round(float(np.percentile(values, 99)), 3)}


@dataclass
class ReplayReport:
    """The `--json` report (DESIGN keys: frames, matched, max_abs_diff, k6, latency_ms)."""

    frames: int
    recorded: int
    predicted: int
    matched: int
    max_abs_diff: float | None
    k6: dict
    latency_ms: dict
    recorded_latency_ms: dict
    stage_share: dict
    speed_x: float | None
    cpu_speed_x: float | None  # the log's span / replay CPU time: the speed on an idle core
    overall_speed_x: float | None  # the log's span / wall time of all of `run` before the plots
    model_cpu_share: float | None  # the model's session.run CPU / replay's CPU
    model_bound_speed_x: float | None  # the log's span / the model's CPU: the most replay could reach
    batch_frames: int  # consecutive frames given to the model in one call (--batch-frames)
    model_sha256: str
    recorded_model_sha256: str
    counters: dict = field(default_factory=dict)


def build_report(recorded: RecordedLog, run: ReplayRun, model_sha256: str, counters: dict,
                 started: float) -> ReplayReport:
    """The report; started: time.perf_counter() when the replay began (before reading the log)."""
    replayed = {f.rx_index: f for f in run.frames}
    comparisons = [compare_frames(payload, replayed.get(rx)) for rx, payload in sorted(recorded.predictions.items())]
    diffs = [c.max_abs_diff for c in comparisons]
    totals = {stage: float(np.sum(ms)) for stage, ms in run.stage_ms.items()}
    grand = sum(totals.values()) or 1.0
    serve_latency = [d["total_ms"] for d in recorded.diagnostics.values() if d.get("status") == "predicted"]
    return ReplayReport(
        frames=len(recorded.perception),
        recorded=len(recorded.predictions),
        predicted=len(run.frames),
        matched=sum(c.matched for c in comparisons),
        max_abs_diff=max(diffs) if diffs else None,
        k6=accuracy(run),
        latency_ms=_percentiles(run.frame_ms),
        recorded_latency_ms=_percentiles(serve_latency),
        stage_share={stage: round(total / grand, 4) for stage, total in totals.items()},
        speed_x=round(recorded.span_s / run.wall_s, 1) if run.wall_s > 0 and recorded.span_s > 0 else None,
        cpu_speed_x=round(recorded.span_s / run.cpu_s, 1) if run.cpu_s > 0 and recorded.span_s > 0 else None,
        overall_speed_x=round(recorded.span_s / (time.perf_counter() - started), 1) if recorded.span_s > 0 else None,
        model_cpu_share=round(run.model_cpu_s / run.cpu_s, 3) if run.cpu_s > 0 else None,
        model_bound_speed_x=round(recorded.span_s / run.model_cpu_s, 1) if run.model_cpu_s > 0 and recorded.span_s > 0 else None,
        batch_frames=run.batch_frames,
        model_sha256=model_sha256,
        recorded_model_sha256=recorded.metadata.get("model_sha256", ""),
        counters=counters,
    )


def run(args: argparse.Namespace) -> int:
    from edge_pred.errors import ManifestError, MapError
    from edge_pred.runtime.config import config_from_json
    from edge_pred.runtime.mapfile import load_map
    from edge_pred.runtime.pipeline.budget import RecordedBudget
    from edge_pred.runtime.pipeline.build import make_pipeline, settle_garbage_collector
    from edge_pred.runtime.predictor import OnnxPredictor

    if args.batch_frames < 1:
        log.error("--batch-frames must be 1 or more, got %d", args.batch_frames)
        return 2
    started = time.perf_counter()
    recorded = read_log(args.logs)
    if "config" not in recorded.metadata:
        log.error("%s has no edge_pred metadata record: not a serve log", args.logs[0])
        return 2
    config = config_from_json(json.loads(recorded.metadata["config"]))
    try:
        lane_map = load_map(args.map or config.map.path, projection=config.map.lanelet2_projection())
        predictor = OnnxPredictor(args.model or config.model.path, threads=config.model.threads)
    except (MapError, ManifestError, OSError, ValueError) as exc:
        log.error("replay cannot start: %s", exc)
        return 2
    over_budget = {rx for rx, d in recorded.diagnostics.items() if d.get("over_budget")}
    pipe = make_pipeline(config, lane_map, predictor, RecordedBudget(over_budget), CollectingSink())
    settle_garbage_collector()  # as serve does before its first frame
    result = replay_frames(recorded, pipe, args.batch_frames)
    report = build_report(recorded, result, predictor.sha256, asdict(pipe.counters), started)
    if args.plot:
        from edge_pred.runtime.plots import PlotSettings, write_plots

        settings = PlotSettings(config.budget.budget_ms, pipe.scope, args.plot_frames, tuple(args.plot_object))
        write_plots(args.plot, recorded, result, report, lane_map, settings)
    elif args.plot_object:
        log.warning("--plot-object draws nothing without --plot DIR")
    if args.json:
        args.json.write_text(json.dumps(asdict(report), indent=2) + "\n")
    k6 = report.k6
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"
    print(f"replayed {report.frames} frames ({report.predicted} predicted, {report.recorded} recorded): "
          f"{report.matched} matched, max abs diff {report.max_abs_diff}; "
          f"k6 minADE {fmt(k6['minade'])} minFDE {fmt(k6['minfde'])} MR {fmt(k6['mr'])} over {k6['n']} objects; "
          f"latency p50 {report.latency_ms['p50']} ms p99 {report.latency_ms['p99']} ms "
          f"(serve: p50 {report.recorded_latency_ms['p50']} p99 {report.recorded_latency_ms['p99']}); "
          f"{report.speed_x}x real time ({report.cpu_speed_x}x by CPU time; {report.overall_speed_x}x with reading, "
          f"comparing and scoring; the model {report.model_bound_speed_x}x alone)")
    return 0
