"""The MCAP audit log: what serve received, what it said, how long it took, and a Foxglove view of it.

Channels (message encoding `json`, schemas `jsonschema`):
- the perception key (`edge_pred/perception/objects`): every payload exactly as received, log_time = receive
  time (ns since the Unix epoch), sequence = arrival index (also for malformed payloads);
- the prediction key: every published prediction frame, sequence = arrival index of its perception frame;
- the diagnostics key: one `edge_pred.Diagnostics/1` record per received frame;
- `/scene` (`foxglove.SceneUpdate`): boxes, predicted paths, probabilities; `/map`: the lanes, once per file.
A metadata record `edge_pred` holds model sha256 and path, the config, the package version and the map.

With the `autoware` interface the log is also a ROS 2 bag (MCAP profile `ros2`), so that Foxglove and
`ros2 bag info/play` read it: the TrackedObjects as received and the PredictedObjects as published are CDR
messages (`cdr` encoding) under their ROS 2 topic names, with `ros2msg` schemas named by their types and the
channels' `offered_qos_profiles`; beside them the prediction frames (the prediction key, `json`: what a
PredictedPath cannot hold, the per-step Gaussians, lane ids, fallback flags), the diagnostics and the scene.

Durability: the open chunk is closed and flushed at least every `flush_s` (so a killed process loses at most
that much), and a new file is started when the current one reaches `rotate_bytes` or `rotate_s`.
A write that fails (disk full, I/O error) abandons the open file as it is (`edge-pred log recover` reads
it up to the failure); records are then dropped and counted, and a new file is tried every RETRY_S, so
logging resumes by itself when room returns.
Writing happens in a child process (`LogWriter`), off the hot path and off serve's GIL: serve hands it
the payloads (bytes) and the prediction's batches, the child builds the scene, compresses and writes. A full queue drops the record and
counts it; a failing write is counted and logged, never fatal to serving. The child ignores SIGINT /
SIGTERM (serve closes it after the last frame) and, should serve die without closing it, finishes the
file by itself within a flush interval.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import queue
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from edge_pred.runtime.messages import (
    DIAGNOSTICS_SCHEMA,
    PERCEPTION_SCHEMA,
    PREDICTION_SCHEMA,
    decode_perception,
)
from edge_pred.runtime.scene_update import SCENE_SCHEMA_NAME, map_scene, prediction_scene, scene_batch, scene_json_schema

log = logging.getLogger(__name__)

METADATA_NAME = "edge_pred"
SCENE_TOPIC = "/scene"
MAP_TOPIC = "/map"
CHUNK_BYTES = 256 * 1024
RETRY_S = 1.0


@dataclass(frozen=True)
class RosTopics:
    """The autoware interface's ROS 2 topics and the keep-last depth of their QoS."""

    tracked_objects: str
    predicted_objects: str
    depth: int = 1


@dataclass(frozen=True)
class LogTopics:
    perception: str
    prediction: str
    diagnostics: str
    ros: RosTopics | None = None  # the autoware interface: its input and output are logged as ROS 2 messages


def offered_qos_profiles(depth: int) -> str:
    """rosbag2's channel metadata for a reliable, volatile, keep-last `depth` endpoint (its integer form,
    which every rosbag2 release reads): deadline, lifespan and lease infinite."""
    infinite = "\n    sec: 2147483647\n    nsec: 4294967295"
    return (f"- history: 1\n  depth: {depth}\n  reliability: 1\n  durability: 2\n  deadline:{infinite}\n  lifespan:{infinite}\n"
            f"  liveliness: 1\n  liveliness_lease_duration:{infinite}\n  avoid_ros_namespace_conventions: false\n")


@dataclass
class PredictionRecord:
    """A prediction frame as the writer process gets it beside the payload, for the scene (and, from the
    autoware interface, which publishes CDR, for the prediction key's JSON): the frame's fields and the
    pipeline's batches: PathBatch (the arrays, for that JSON) or SceneBatch (what the scene takes beside
    the paths, which it reads from the published JSON)."""

    stamp_ns: int
    source_seq: int
    model_sha256: str
    dt_s: float
    latency_ms: float
    batches: list  # list[PathBatch] or list[SceneBatch]


def prediction_record(prediction, batches, arrays: bool) -> PredictionRecord:
    """The record of a PredictionFrame and the pipeline's PathBatch list; arrays: with the batches' arrays
    (the autoware interface: the writer writes the JSON), else their SceneBatch (a few kB to pickle, not
    the paths and Gaussians: 0.4 ms of serve's GIL a frame at 64 objects)."""
    batches = [b for b in batches if b.object_ids]
    return PredictionRecord(prediction.stamp_ns, prediction.source_seq, prediction.model_sha256, prediction.dt_s,
                            prediction.latency_ms, batches if arrays else list(map(scene_batch, batches)))


def prediction_header(record: PredictionRecord):
    """The record's frame fields as a PredictionFrame without objects (the JSON codec writes them from the
    batches)."""
    from edge_pred.runtime.messages import PredictionFrame

    return PredictionFrame(record.stamp_ns, record.source_seq, record.model_sha256, record.dt_s, record.latency_ms, [])


@dataclass(frozen=True)
class Rotation:
    max_bytes: int
    max_age_s: float
    flush_s: float


def _json_schema(title: str, required: list[str]) -> bytes:
    return orjson.dumps({"title": title, "type": "object", "required": required})


class McapRecorder:
    """Writes the channels of the module docstring into rotating files `serve-<UTC time>-<n>.mcap`."""

    def __init__(self, log_dir: Path, topics: LogTopics, metadata: dict[str, str], lanes: dict[str, np.ndarray],
                 rotation: Rotation, scene: bool = True) -> None:
        """lanes: lane id -> (N, 2) centerline, for the /map view."""
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.topics, self.metadata, self.lanes = topics, metadata, lanes
        self.rotation, self.scene = rotation, scene
        self.files: list[Path] = []
        self._stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        self._writer: Writer | None = None
        self._retry_at = 0.0
        self._open_next()

    @property
    def writing(self) -> bool:
        """False after a failed write, until a new file could be opened."""
        return self._writer is not None

    def _open_next(self) -> None:
        path = self.log_dir / f"serve-{self._stamp}-{len(self.files):03d}.mcap"
        self._stream = open(path, "wb")
        writer = Writer(self._stream, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        ros = self.topics.ros
        writer.start(profile="ros2" if ros else "", library="edge-pred")
        schemas = {} if ros else {
            "perception": writer.register_schema(PERCEPTION_SCHEMA, "jsonschema", _json_schema(PERCEPTION_SCHEMA, ["schema", "stamp_ns", "seq", "objects"]))}
        schemas |= {
            "prediction": writer.register_schema(PREDICTION_SCHEMA, "jsonschema", _json_schema(PREDICTION_SCHEMA, ["schema", "stamp_ns", "source_seq", "objects"])),
            "diagnostics": writer.register_schema(DIAGNOSTICS_SCHEMA, "jsonschema", _json_schema(DIAGNOSTICS_SCHEMA, ["schema", "rx_index", "status"])),
        }
        self._channels = {
            kind: writer.register_channel(getattr(self.topics, kind), "json", schema_id)
            for kind, schema_id in schemas.items()
        }
        if ros:
            from edge_pred.runtime.autoware.types import PREDICTED_OBJECTS, TRACKED_OBJECTS, message_definition

            metadata = {"offered_qos_profiles": offered_qos_profiles(ros.depth)}
            for kind, topic, type_name in (("tracked", ros.tracked_objects, TRACKED_OBJECTS),
                                           ("predicted", ros.predicted_objects, PREDICTED_OBJECTS)):
                schema_id = writer.register_schema(type_name, "ros2msg", message_definition(type_name).encode())
                self._channels[kind] = writer.register_channel(topic, "cdr", schema_id, metadata)
        if self.scene:
            scene_schema = writer.register_schema(SCENE_SCHEMA_NAME, "jsonschema", scene_json_schema())
            self._channels["scene"] = writer.register_channel(SCENE_TOPIC, "json", scene_schema)
            self._channels["map"] = writer.register_channel(MAP_TOPIC, "json", scene_schema)
        writer.add_metadata(METADATA_NAME, self.metadata)
        self._writer, self._opened, self._flushed = writer, time.monotonic(), time.monotonic()
        if self.scene:
            now = time.time_ns()
            self._add("map", map_scene(self.lanes, now), now, 0)
        self._stream.flush()  # a disk without room fails here, not at some later write
        self.files.append(path)
        log.info("logging to %s", path)

    def _add(self, kind: str, data: bytes, log_ns: int, sequence: int) -> None:
        self._writer.add_message(self._channels[kind], log_time=log_ns, data=data, publish_time=log_ns, sequence=sequence)

    def write(self, kind: str, data: bytes, log_ns: int, sequence: int = 0) -> None:
        """One message on a channel (perception, prediction, diagnostics, scene); then flush / rotate.

        OSError when the message could not be written (it is lost; see the module docstring)."""
        if kind == "scene" and not self.scene:
            return
        if self._writer is None:
            self._reopen()
        with self._abandon_on_error():
            self._add(kind, data, log_ns, sequence)
            if self._stream.tell() >= self.rotation.max_bytes or time.monotonic() - self._opened >= self.rotation.max_age_s:
                self._close_current()
                self._open_next()
            else:
                self.flush_if_due()

    def flush_if_due(self) -> None:
        if self._writer is not None and time.monotonic() - self._flushed >= self.rotation.flush_s:
            with self._abandon_on_error():
                self._writer.flush()
            self._flushed = time.monotonic()

    @contextlib.contextmanager
    def _abandon_on_error(self) -> Iterator[None]:
        """Run the block; an OSError in it abandons the open file (`_abandon`) and propagates."""
        try:
            yield
        except OSError:
            self._abandon()
            raise

    def _abandon(self) -> None:
        """Leave the open file as it is after a failed write; the next file is tried after RETRY_S."""
        with contextlib.suppress(OSError):
            self._stream.close()
        self._writer = None
        self._retry_at = time.monotonic() + RETRY_S

    def _reopen(self) -> None:
        if time.monotonic() < self._retry_at:
            raise OSError(f"the log is not writable; next try in {self._retry_at - time.monotonic():.1f} s")
        with self._abandon_on_error():
            self._open_next()

    def _close_current(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._stream.close()
            self._writer = None

    def close(self) -> None:
        """Finish the file (summary, indexes): readable by any MCAP reader. OSError if that fails."""
        with self._abandon_on_error():
            self._close_current()


def record_frame(recorder: McapRecorder, raw: bytes, received_ns: int, rx_index: int,
                 prediction: bytes | None, published_ns: int, record: PredictionRecord | None = None) -> None:
    """A received payload, and its prediction frame and scene when it was predicted (record: the prediction,
    given with the scene on and with the autoware interface, whose raw and prediction are CDR: TrackedObjects,
    PredictedObjects). The scene is drawn from the record's batches and the prediction JSON's "xy" texts:
    decoding the JSON back took the writer longer than the scene itself (18 ms a frame at 64 objects)."""
    if recorder.topics.ros is None:
        recorder.write("perception", raw, received_ns, rx_index)
        if prediction is not None:
            recorder.write("prediction", prediction, published_ns, rx_index)
            if recorder.scene:
                perception = decode_perception(raw, len(raw), 1 << 30)
                recorder.write("scene", prediction_scene(perception, record.stamp_ns, record.batches, prediction), published_ns, rx_index)
        return
    from edge_pred.runtime.autoware.messages import decode_tracked_objects

    recorder.write("tracked", raw, received_ns, rx_index)
    if prediction is not None:
        recorder.write("predicted", prediction, published_ns, rx_index)
        from edge_pred.runtime.json_codec import encode_prediction_batches

        prediction_json = encode_prediction_batches(prediction_header(record), record.batches)
        recorder.write("prediction", prediction_json, published_ns, rx_index)
        if recorder.scene:
            perception = decode_tracked_objects(raw, len(raw), 1 << 30, rx_index)
            recorder.write("scene", prediction_scene(perception, record.stamp_ns, record.batches, prediction_json), published_ns, rx_index)


@dataclass(frozen=True)
class RecorderSpec:
    """Everything the writer process needs to build its McapRecorder (picklable)."""

    log_dir: Path
    topics: LogTopics
    metadata: dict[str, str]
    lanes: dict[str, np.ndarray]
    rotation: Rotation
    scene: bool


def _writer_main(spec: RecorderSpec, jobs: mp.Queue, replies: mp.Queue, errors, parent_pid: int) -> None:
    """The writer process: replies None (started) or an error text, then runs ("frame", ...) /
    ("diagnostics", ...) jobs until None or until serve is gone, then replies the list of files."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        recorder = McapRecorder(spec.log_dir, spec.topics, spec.metadata, spec.lanes, spec.rotation, spec.scene)
    except OSError as exc:
        replies.put(f"cannot start the MCAP log in {spec.log_dir}: {exc}")
        return
    if spec.topics.ros is not None:  # the prediction JSON's kernel (kernels.paths): loaded now, not at the first frame
        import edge_pred.runtime.json_codec  # noqa: F401
    replies.put(None)
    attempt = _Attempts(recorder, errors)
    while True:
        try:
            job = jobs.get(timeout=spec.rotation.flush_s)
        except queue.Empty:
            attempt(recorder.flush_if_due)
            if os.getppid() != parent_pid:  # serve died without closing us: finish the file
                break
            continue
        if job is None:
            break
        if job[0] == "frame":
            attempt(record_frame, recorder, *job[1:])
        else:
            attempt(recorder.write, "diagnostics", *job[1:])
    attempt(recorder.close)
    replies.put([str(f) for f in recorder.files])


class _Attempts:
    """Runs one log job; a failure counts one error (a record lost) and is logged when writing stops and
    when it resumes, not at every record."""

    def __init__(self, recorder: McapRecorder, errors) -> None:
        self.recorder, self.errors, self.failing = recorder, errors, False

    def __call__(self, fn, *args) -> None:
        try:
            fn(*args)
        except (OSError, ValueError) as exc:
            with self.errors.get_lock():
                self.errors.value += 1
            if not self.failing:
                log.error("log write failed (%s); records are dropped and counted until writing works again, serving goes on", exc)
            self.failing = not self.recorder.writing
            return
        if self.failing and self.recorder.writing:
            log.warning("logging resumed in %s", self.recorder.files[-1])
            self.failing = False


class LogWriter:
    """The MCAP recorder in a child process; `submit_*` never block (a full queue counts a drop).

    The constructor returns once the child has opened its first file, and raises OSError when it cannot.
    """

    START_TIMEOUT_S = 60.0

    def __init__(self, spec: RecorderSpec, queue_size: int) -> None:
        context = mp.get_context("spawn")
        self._jobs = context.Queue(maxsize=queue_size)
        self._replies = context.Queue()
        self._errors = context.Value("i", 0)
        self.dropped = 0
        self.scene = spec.scene  # the writer draws the scene: a predicted frame's record is needed
        self._process = context.Process(target=_writer_main, name="mcap-writer", daemon=False,
                                        args=(spec, self._jobs, self._replies, self._errors, os.getpid()))
        self._process.start()
        try:
            failure = self._replies.get(timeout=self.START_TIMEOUT_S)
        except queue.Empty:
            failure = f"the MCAP writer did not start within {self.START_TIMEOUT_S:.0f} s"
        if failure is not None:
            self._process.kill()
            self._process.join()
            raise OSError(failure)

    @property
    def errors(self) -> int:
        return int(self._errors.value)

    def _submit(self, job: tuple) -> None:
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            self.dropped += 1

    def submit_frame(self, raw: bytes, received_ns: int, rx_index: int, prediction: bytes | None, published_ns: int,
                     record: PredictionRecord | None = None) -> None:
        self._submit(("frame", raw, received_ns, rx_index, prediction, published_ns, record))

    def submit_diagnostics(self, payload: bytes, log_ns: int, rx_index: int) -> None:
        self._submit(("diagnostics", payload, log_ns, rx_index))

    def close(self, timeout_s: float = 60.0) -> list[Path]:
        """Write what is queued, finish the file; returns every file written."""
        self._jobs.put(None)
        try:
            files = [Path(f) for f in self._replies.get(timeout=timeout_s)]
        except queue.Empty:
            log.error("the MCAP writer did not finish within %.0f s", timeout_s)
            files = []
        self._process.join(timeout=5.0)
        return files
