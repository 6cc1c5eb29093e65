"""`edge-pred serve`: perception frames from zenoh through the pipeline, predictions and diagnostics back
out on zenoh, everything into the MCAP log.

Freshest frame wins: the zenoh callback only stamps and queues payloads; the main loop takes everything
queued, runs every payload but the newest as `stale` (decoded, tracked, logged, never predicted) and
predicts the newest. SIGINT / SIGTERM (or `--duration`) stop the loop; the log is then finished and
readable.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path

log = logging.getLogger(__name__)

PENDING_CAP = 1000  # payloads queued beyond this (a stalled loop) are dropped, counted as stale
PENDING_BYTES = 64 << 20  # nor more bytes than this: the oldest queued payloads go first


class Mailbox:
    """Payloads from the zenoh callback thread, stamped with their receive time and arrival index.

    A payload over `max_bytes` is not copied out of zenoh: it is queued empty, with the reason it was refused.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._cond = threading.Condition()
        self._items: list = []
        self._bytes = 0
        self._next_rx = 0
        self.overflow = 0

    def put(self, payload, refused: str | None = None) -> None:
        """payload: bytes, or a zenoh.ZBytes (copied to bytes only when within the cap and not refused);
        refused: why the interface refused the sample at receipt (a wrong type hash, no attachment)."""
        from edge_pred.runtime.pipeline.records import Received

        size = len(payload)
        if refused is None and size > self.max_bytes:
            refused = f"payload of {size} bytes is over the {self.max_bytes}-byte cap"
        raw = b"" if refused else payload if isinstance(payload, bytes) else payload.to_bytes()
        with self._cond:
            while self._items and (len(self._items) >= PENDING_CAP or self._bytes + len(raw) > PENDING_BYTES):
                self._bytes -= len(self._items.pop(0).raw)
                self.overflow += 1
            self._items.append(Received(raw=raw, received_ns=time.time_ns(), rx_index=self._next_rx, refused=refused))
            self._bytes += len(raw)
            self._next_rx += 1
            self._cond.notify()

    def take(self, timeout_s: float) -> list:
        """Everything queued (oldest first, all but the newest marked stale); [] after timeout_s."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout_s)
            items, self._items, self._bytes = self._items, [], 0
        for item in items[:-1]:
            item.stale = True
        return items


class DropLog:
    """Malformed frames and rejected objects, logged as one warning per DROP_LOG_S at most (every one of
    them is also counted and in the frame's diagnostics)."""

    DROP_LOG_S = 10.0

    def __init__(self) -> None:
        self.frames = self.objects = 0
        self.last_reason = ""
        self._next_log = 0.0

    def note(self, diagnostics) -> None:
        if diagnostics.status == "malformed":
            self.frames += 1
            self.last_reason = diagnostics.reason or ""
        elif diagnostics.rejected_objects:
            self.objects += diagnostics.rejected_objects
            self.last_reason = diagnostics.rejected[0] if diagnostics.rejected else ""
        now = time.monotonic()
        if (self.frames or self.objects) and now >= self._next_log:
            log.warning("dropped %d malformed frame(s) and rejected %d object(s) since the last report; last reason: %s",
                        self.frames, self.objects, self.last_reason[:200])
            self.frames = self.objects = 0
            self._next_log = now + self.DROP_LOG_S


class ServeSink:
    """Publishes on zenoh and hands log records to the MCAP writer process, with the prediction's batches
    where the writer draws the scene (what it needs beside the published JSON's paths) or, with their arrays,
    where it writes the JSON frame beside the output (ros: the autoware interface, whose output is CDR)."""

    def __init__(self, prediction_pub, diagnostics_pub, writer, ros: bool = False) -> None:
        self.prediction_pub, self.diagnostics_pub, self.writer, self.ros = prediction_pub, diagnostics_pub, writer, ros

    def publish(self, payload: bytes) -> None:
        self.prediction_pub.put(payload)

    def log(self, outcome) -> None:
        if self.writer is None:
            return
        received, prediction = outcome.received, outcome.prediction
        published_ns = received.received_ns + int(prediction.latency_ms * 1e6) if prediction else 0
        record = None
        if prediction is not None and (self.ros or self.writer.scene):
            from edge_pred.runtime.recorder import prediction_record

            record = prediction_record(prediction, outcome.batches, arrays=self.ros)
        self.writer.submit_frame(received.raw, received.received_ns, received.rx_index, outcome.payload, published_ns, record)

    def report(self, diagnostics) -> None:
        payload = diagnostics.encode()
        self.diagnostics_pub.put(payload)
        if self.writer is not None:
            stamp = diagnostics.received_ns + int(diagnostics.total_ms * 1e6)
            self.writer.submit_diagnostics(payload, stamp, diagnostics.rx_index)


def log_metadata(config, predictor, lane_map) -> dict[str, str]:
    import json
    from importlib.metadata import PackageNotFoundError, version

    try:
        package_version = version("edge-pred")
    except PackageNotFoundError:
        package_version = "unknown"
    return {
        "model_sha256": predictor.sha256,
        "model_path": str(config.model.path),
        "config": json.dumps(config.to_json()),
        "package_version": package_version,
        "map": lane_map.name,
        "map_path": str(config.map.path),
    }


def check_log_dir(folder: Path) -> None:
    """The log folder exists (created if need be) and this process may write in it; OSError otherwise."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot create the log folder {folder}: {exc.strerror or exc}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"the log folder {folder} is not writable by this user")


def load_runtime(args: argparse.Namespace):
    """Config, map, model, zenoh config and log folder, validated: (config, lane map, predictor, the parsed
    zenoh config); raises ConfigError / MapError / ManifestError / ModelLoadError / OSError with a clear
    text. Nothing is started."""
    import zenoh

    from edge_pred.errors import ConfigError
    from edge_pred.runtime.config import DEFAULT_CONFIG, load_config, with_overrides
    from edge_pred.runtime.mapfile import load_map
    from edge_pred.runtime.predictor import OnnxPredictor
    from edge_pred.runtime.zenoh_session import listen_config

    config = with_overrides(
        load_config(args.config or DEFAULT_CONFIG), model=args.model, map=args.map, log_dir=args.log_dir,
        zenoh_config=args.zenoh_config, budget_ms=args.budget_ms, max_agents=args.max_agents,
    )
    try:
        zenoh_config = listen_config(config.zenoh.config)
    except zenoh.ZError as exc:
        raise ConfigError(f"{config.zenoh.config} is not a usable zenoh configuration: {exc}") from None
    lane_map = load_map(config.map.path, projection=config.map.lanelet2_projection())
    predictor = OnnxPredictor(config.model.path, threads=config.model.threads)
    if config.log.enabled:
        check_log_dir(config.log.dir)
    return config, lane_map, predictor, zenoh_config


def log_writer(config, predictor, lane_map):
    """The MCAP writer process of config.log (folder, rotation, scene view, queue) with the log's metadata."""
    from edge_pred.runtime.recorder import LogTopics, LogWriter, RecorderSpec, RosTopics, Rotation
    from edge_pred.runtime.scene_update import lane_centerlines

    t, c, i = config.topics, config.log, config.interface
    ros = RosTopics(i.tracked_objects, i.predicted_objects, i.depth) if i.kind == "autoware" else None
    spec = RecorderSpec(c.dir, LogTopics(t.perception, t.prediction, t.diagnostics, ros),
                        log_metadata(config, predictor, lane_map), lane_centerlines(lane_map),
                        Rotation(int(c.rotate_mb * 1e6), c.rotate_s, c.flush_s), c.scene)
    return LogWriter(spec, c.queue)


def open_outputs(config, predictor, lane_map, zenoh_config):
    """The zenoh session (listening, from the parsed zenoh_config), then the MCAP writer; if either fails,
    nothing is left running."""
    from edge_pred.runtime.zenoh_session import open_session

    session = open_session(zenoh_config)
    if not config.log.enabled:
        return session, None
    try:
        return session, log_writer(config, predictor, lane_map)
    except BaseException:
        session.close()
        raise


def run(args: argparse.Namespace) -> int:
    import zenoh

    from edge_pred.errors import ConfigError, ManifestError, MapError

    try:
        config, lane_map, predictor, zenoh_config = load_runtime(args)
        session, writer = open_outputs(config, predictor, lane_map, zenoh_config)
    except (ConfigError, MapError, ManifestError, OSError, ValueError, zenoh.ZError) as exc:
        log.error("serve cannot start: %s", exc)
        return 2
    return serve(config, lane_map, predictor, session, writer, args.duration)


def open_endpoints(config, session, mailbox: Mailbox):
    """The interface's way in and out on the session: (the prediction publisher (put(payload)), what to
    undeclare at the end). edge_pred: the JSON keys of [topics]; autoware: a ROS 2 node on rmw_zenoh with a
    TrackedObjects subscription and a PredictedObjects publisher ([interface])."""
    if config.interface.kind == "autoware":
        from edge_pred.runtime.autoware.endpoints import RosNode
        from edge_pred.runtime.autoware.types import PREDICTED_OBJECTS, TRACKED_OBJECTS

        i = config.interface
        node = RosNode(session, i.domain_id, i.namespace, i.node_name)
        node.subscription(i.tracked_objects, TRACKED_OBJECTS, i.depth, mailbox.put)
        return node.publisher(i.predicted_objects, PREDICTED_OBJECTS, i.depth), [node]
    publisher = session.declare_publisher(config.topics.prediction)
    return publisher, [session.declare_subscriber(config.topics.perception, lambda s: mailbox.put(s.payload))]


def serve(config, lane_map, predictor, session, writer, duration_s: float | None) -> int:
    """Run until SIGINT / SIGTERM or duration_s; 0 on a clean stop. Closes the session and the writer."""
    from edge_pred.runtime.pipeline.budget import DeadlineBudget
    from edge_pred.runtime.pipeline.build import make_pipeline, settle_garbage_collector
    from edge_pred.runtime.pipeline.stages import process_frame

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    mailbox, drops = Mailbox(config.budget.max_frame_bytes), DropLog()
    try:
        diagnostics_pub = session.declare_publisher(config.topics.diagnostics)
        prediction_pub, endpoints = open_endpoints(config, session, mailbox)
        sink = ServeSink(prediction_pub, diagnostics_pub, writer, ros=config.interface.kind == "autoware")
        pipe = make_pipeline(config, lane_map, predictor, DeadlineBudget(config.budget.budget_ms), sink)
        settle_garbage_collector()
        scope = pipe.scope
        source = (f"{config.interface.tracked_objects} (autoware, domain {config.interface.domain_id})"
                  if config.interface.kind == "autoware" else config.topics.perception)
        log.info("serving %s on %s with %s (map %s, %d lanes; the model for %s objects with %d+ observed steps, "
                 "%d candidate lanes over %g s)", source, config.zenoh.config, predictor.name, lane_map.name,
                 len(lane_map), "/".join(scope.classes), scope.min_history, scope.max_lanes, scope.lane_horizon_s)
        deadline = time.monotonic() + duration_s if duration_s else None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            for received in mailbox.take(0.1):
                if writer is not None:
                    pipe.counters.log_dropped, pipe.counters.log_errors = writer.dropped, writer.errors
                drops.note(process_frame(pipe, received).diagnostics)
        for endpoint in endpoints:
            endpoint.undeclare()
        pipe.counters.stale += mailbox.overflow
    finally:
        files = writer.close() if writer is not None else []
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.info("stopped: %s; log %s", asdict(pipe.counters), ", ".join(str(f) for f in files) or "off")
    return 0
