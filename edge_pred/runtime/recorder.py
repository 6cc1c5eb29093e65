"""The MCAP audit log: what serve received, what it said, how long it took, and a Foxglove view of it.

Channels (message encoding `json`, schemas `jsonschema`):
- the perception key (`edge_pred/perception/objects`): every payload exactly as received, log_time = receive
  time (ns since the Unix epoch), sequence = arrival index (also for malformed payloads);
- the prediction key: every published prediction frame, sequence = arrival index of its perception frame;
- the diagnostics key: one `edge_pred.Diagnostics/1` record per received frame;
- `/scene` (`foxglove.SceneUpdate`): boxes, predicted paths, probabilities; `/map`: the lanes, once per file.
A metadata record `edge_pred` holds model sha256 and path, the config, the package version and the map.

Durability: the open chunk is closed and flushed at least every `flush_s` (so a killed process loses at most
that much), and a new file is started when the current one reaches `rotate_bytes` or `rotate_s`.
Writing happens on one background thread (`LogWriter`), off the hot path; a full queue drops the record
and counts it, a failing disk is counted and retried on the next file, never fatal to serving.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import orjson
from mcap.writer import CompressionType, Writer

from edge_pred.maps import LaneMap
from edge_pred.runtime.messages import DIAGNOSTICS_SCHEMA, PERCEPTION_SCHEMA, PREDICTION_SCHEMA
from edge_pred.runtime.scene_update import SCENE_SCHEMA_NAME, map_scene, scene_json_schema

log = logging.getLogger(__name__)

METADATA_NAME = "edge_pred"
SCENE_TOPIC = "/scene"
MAP_TOPIC = "/map"
CHUNK_BYTES = 256 * 1024


@dataclass(frozen=True)
class LogTopics:
    perception: str
    prediction: str
    diagnostics: str


@dataclass(frozen=True)
class Rotation:
    max_bytes: int
    max_age_s: float
    flush_s: float


def _json_schema(title: str, required: list[str]) -> bytes:
    return orjson.dumps({"title": title, "type": "object", "required": required})


class McapRecorder:
    """Writes the channels of the module docstring into rotating files `serve-<UTC time>-<n>.mcap`."""

    def __init__(self, log_dir: Path, topics: LogTopics, metadata: dict[str, str], lane_map: LaneMap,
                 rotation: Rotation, scene: bool = True) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.topics, self.metadata, self.lane_map = topics, metadata, lane_map
        self.rotation, self.scene = rotation, scene
        self.files: list[Path] = []
        self._stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        self._writer: Writer | None = None
        self._open_next()

    def _open_next(self) -> None:
        path = self.log_dir / f"serve-{self._stamp}-{len(self.files):03d}.mcap"
        self._stream = open(path, "wb")
        writer = Writer(self._stream, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        writer.start(profile="", library="edge-pred")
        schemas = {
            "perception": writer.register_schema(PERCEPTION_SCHEMA, "jsonschema", _json_schema(PERCEPTION_SCHEMA, ["schema", "stamp_ns", "seq", "objects"])),
            "prediction": writer.register_schema(PREDICTION_SCHEMA, "jsonschema", _json_schema(PREDICTION_SCHEMA, ["schema", "stamp_ns", "source_seq", "objects"])),
            "diagnostics": writer.register_schema(DIAGNOSTICS_SCHEMA, "jsonschema", _json_schema(DIAGNOSTICS_SCHEMA, ["schema", "rx_index", "status"])),
        }
        self._channels = {
            kind: writer.register_channel(getattr(self.topics, kind), "json", schema_id)
            for kind, schema_id in schemas.items()
        }
        if self.scene:
            scene_schema = writer.register_schema(SCENE_SCHEMA_NAME, "jsonschema", scene_json_schema())
            self._channels["scene"] = writer.register_channel(SCENE_TOPIC, "json", scene_schema)
            self._channels["map"] = writer.register_channel(MAP_TOPIC, "json", scene_schema)
        writer.add_metadata(METADATA_NAME, self.metadata)
        self._writer, self._opened, self._flushed = writer, time.monotonic(), time.monotonic()
        self.files.append(path)
        if self.scene:
            now = time.time_ns()
            self._add("map", map_scene(self.lane_map, now), now, 0)
        log.info("logging to %s", path)

    def _add(self, kind: str, data: bytes, log_ns: int, sequence: int) -> None:
        self._writer.add_message(self._channels[kind], log_time=log_ns, data=data, publish_time=log_ns, sequence=sequence)

    def write(self, kind: str, data: bytes, log_ns: int, sequence: int = 0) -> None:
        """One message on a channel (perception, prediction, diagnostics, scene); then flush / rotate."""
        if kind == "scene" and not self.scene:
            return
        self._add(kind, data, log_ns, sequence)
        if self._stream.tell() >= self.rotation.max_bytes or time.monotonic() - self._opened >= self.rotation.max_age_s:
            self._close_current()
            self._open_next()
        else:
            self.flush_if_due()

    def flush_if_due(self) -> None:
        if self._writer is not None and time.monotonic() - self._flushed >= self.rotation.flush_s:
            self._writer.flush()
            self._flushed = time.monotonic()

    def _close_current(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._stream.close()
            self._writer = None

    def close(self) -> None:
        """Finish the file (summary, indexes): readable by any MCAP reader."""
        self._close_current()


class LogWriter:
    """Runs every recorder call on one background thread, in order; bounded queue, counted drops."""

    def __init__(self, make_recorder: Callable[[], McapRecorder], queue_size: int) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.dropped = 0
        self.errors = 0
        self.recorder = make_recorder()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def submit(self, job: Callable[[McapRecorder], None]) -> None:
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            try:
                job = self._queue.get(timeout=self.recorder.rotation.flush_s)
            except queue.Empty:
                self._guard(McapRecorder.flush_if_due)
                continue
            if job is None:
                break
            self._guard(job)

    def _guard(self, job: Callable[[McapRecorder], None]) -> None:
        try:
            job(self.recorder)
        except OSError as exc:
            self.errors += 1
            log.error("log write failed (%s); serving goes on", exc)

    def close(self) -> list[Path]:
        """Write what is queued, finish the file; returns every file written."""
        self._queue.put(None)
        self._thread.join()
        self._guard(McapRecorder.close)
        return self.recorder.files
