"""What the reliability tools (soak, kill_test, disk_full) share: a real `edge-pred serve` process on a free
loopback port, a zenoh client that publishes perception frames to it and collects what it says, objects
that keep moving along the demo map's lanes, and readers for the MCAP files it leaves.

Both interfaces of serve (`WIRES`): `edge_pred` (JSON frames on the edge_pred keys) and `autoware`
(TrackedObjects in, PredictedObjects out, CDR over rmw_zenoh's wire; serve with runtime/serve-autoware.toml).
A client's frames are told apart by their stamps, which both wires carry (in the log too). Diagnostics are
JSON on both; their `source_seq` is the frame's seq on the edge_pred wire and serve's arrival index on the
autoware one (a ROS message has no sequence number): for a fresh serve fed by one client from seq 0, the
same number, since zenoh delivers one publisher's samples reliably and in order.

Ports, zenoh configs and percentiles come from tools/bench_serve.py.
"""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from mcap.reader import make_reader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_serve import REPO, percentiles, write_zenoh_config  # noqa: E402

from edge_pred.maps import arc_lengths  # noqa: E402
from edge_pred.runtime.autoware.endpoints import RosNode  # noqa: E402
from edge_pred.runtime.autoware.messages import decode_tracked_objects, encode_tracked_objects  # noqa: E402
from edge_pred.runtime.autoware.rmw_zenoh import topic_key  # noqa: E402
from edge_pred.runtime.autoware.types import PREDICTED_OBJECTS, TRACKED_OBJECTS  # noqa: E402
from edge_pred.runtime.config import DEFAULT_CONFIG, load_config  # noqa: E402
from edge_pred.runtime.mapfile import load_map  # noqa: E402
from edge_pred.errors import MalformedFrame  # noqa: E402
from edge_pred.runtime.messages import (  # noqa: E402
    PerceptionFrame, PerceptionObject, decode_perception, decode_prediction, encode_perception,
)
from edge_pred.runtime.zenoh_session import connect_config, open_session, wait_for_port, wait_for_subscriber  # noqa: E402

PERCEPTION, PREDICTION, DIAGNOSTICS = "edge_pred/perception/objects", "edge_pred/prediction/objects", "edge_pred/diagnostics"
AUTOWARE_CONFIG = DEFAULT_CONFIG.parent / "serve-autoware.toml"
MCAP_MAGIC = b"\x89MCAP0\r\n"
_CDR_STAMP = struct.Struct("<iI")  # header.stamp (sec, nanosec) after the 4-byte CDR encapsulation header


class JsonWire:
    """The edge_pred interface: JSON perception frames in, JSON prediction frames out (runtime/serve.toml)."""

    name = "edge_pred"
    prediction_key = PREDICTION
    perception_topic = PERCEPTION  # where the log keeps the received payloads

    def serve_args(self, folder: Path) -> list[str]:
        return []

    def publisher(self, session):
        return session.declare_publisher(PERCEPTION)

    def encode(self, frame: PerceptionFrame) -> bytes:
        return encode_perception(frame)

    def prediction_stamp(self, raw: bytes) -> int:
        return decode_prediction(raw).stamp_ns

    def frame_stamp(self, raw: bytes) -> int:
        return decode_perception(raw, 1 << 30, 1 << 20).stamp_ns


class AutowareWire:
    """The autoware interface (runtime/serve-autoware.toml, its map made absolute): TrackedObjects in as a ROS 2
    node on rmw_zenoh's wire does it (key with type hash, attachment, liveliness), PredictedObjects out."""

    name = "autoware"

    def __init__(self) -> None:
        self.interface = load_config(AUTOWARE_CONFIG).interface
        self.prediction_key = topic_key(self.interface.domain_id, self.interface.predicted_objects, PREDICTED_OBJECTS)
        self.perception_topic = self.interface.tracked_objects

    def serve_args(self, folder: Path) -> list[str]:
        config = folder / "serve-autoware.toml"
        config.write_text(AUTOWARE_CONFIG.read_text().replace('path = "demo_map.json"', f'path = "{AUTOWARE_CONFIG.parent / "demo_map.json"}"'))
        return ["--config", str(config)]

    def publisher(self, session):
        node = RosNode(session, self.interface.domain_id, "/", "reliability_client")
        return node.publisher(self.interface.tracked_objects, TRACKED_OBJECTS, self.interface.depth)

    def encode(self, frame: PerceptionFrame) -> bytes:
        return encode_tracked_objects(frame)

    def prediction_stamp(self, raw: bytes) -> int:
        sec, nanosec = _CDR_STAMP.unpack_from(raw, 4)
        return sec * 1_000_000_000 + nanosec

    def frame_stamp(self, raw: bytes) -> int:
        return decode_tracked_objects(raw, 1 << 30, 1 << 20, 0).stamp_ns


WIRES = {wire.name: wire for wire in (JsonWire(), AutowareWire())}


def default_model(cv_folder: Path) -> Path:
    """The embedded export when it exists, else the test suite's constant-velocity fixture model."""
    export = REPO / "export" / "lane_attention.onnx"
    if export.is_file():
        return export
    sys.path.insert(0, str(REPO))
    from tests.runtime.conftest import cv_graph, write_model_with_manifest

    return write_model_with_manifest(cv_graph(), cv_folder)


def model_label(path: Path) -> str:
    """How docs name a model: its path in the repository, or the fixture model's description."""
    path = Path(path).resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else f"constant-velocity fixture model ({path.name})"


class Traffic:
    """`count` vehicles driving the demo map's routes (entry lane, junction lane, exit lane) at 6..14 m/s.

    A vehicle at the end of its route starts again at the beginning under a new id (`<n>~<lap>`), so
    tracks keep being born and forgotten, as on a real road.
    """

    def __init__(self, count: int, seed: int = 0) -> None:
        lanes = load_map(load_config(DEFAULT_CONFIG).map.path).lanes
        self.routes = []
        for lane in lanes.values():
            for mid in lane.successors:
                for out in lanes[mid].successors or [None]:
                    parts = [lane.centerline, lanes[mid].centerline] + ([lanes[out].centerline] if out else [])
                    line = np.concatenate(parts)
                    self.routes.append((line, arc_lengths(line)))
        rng = np.random.default_rng(seed)
        self.route = rng.integers(0, len(self.routes), count)
        self.speed = rng.uniform(6.0, 14.0, count)
        self.offset = rng.uniform(0.0, 1.0, count)

    def objects(self, step: int, tag: str = "") -> list[PerceptionObject]:
        out = []
        for i, (route, speed, offset) in enumerate(zip(self.route.tolist(), self.speed.tolist(), self.offset.tolist())):
            line, s = self.routes[route]
            travelled = offset * s[-1] + speed * step * 0.1
            lap, at = divmod(travelled, s[-1])
            x, y = float(np.interp(at, s, line[:, 0])), float(np.interp(at, s, line[:, 1]))
            ahead = min(at + 1.0, float(s[-1]))
            heading = math.atan2(np.interp(ahead, s, line[:, 1]) - y, np.interp(ahead, s, line[:, 0]) - x) if ahead > at else 0.0
            out.append(PerceptionObject(f"{i}~{int(lap)}{tag}", "vehicle", x, y, heading,
                                        speed * math.cos(heading), speed * math.sin(heading), 4.5, 1.8))
        return out


def open_router(port: int):
    """A zenoh router on loopback `port` with no scouting, as rmw_zenohd is to the ROS 2 nodes on rmw_zenoh."""
    config = zenoh.Config()
    for key, value in (("mode", "router"), ("listen/endpoints", [f"tcp/127.0.0.1:{port}"]),
                       ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
        config.insert_json5(key, json.dumps(value))
    return open_session(config)


class ServeProcess:
    """`edge-pred serve` in its own process group (so that a test can kill it with its writer child).

    zenoh_template: a zenoh config whose port 7447 is replaced by a free one (default: bench_serve's);
    wire: the interface serve speaks (its config before `extra`, so that an option there wins);
    router: first open a zenoh router on that port, for a zenoh config of a client (runtime/zenoh-autoware.json5).
    """

    def __init__(self, folder: Path, model: Path, *extra: str, prefix: list[str] | None = None,
                 zenoh_template: Path | None = None, wire: JsonWire | AutowareWire = WIRES["edge_pred"],
                 router: bool = False) -> None:
        self.wire = wire
        self.zenoh_config, self.port = write_zenoh_config(folder)
        if zenoh_template is not None:
            self.zenoh_config.write_text(zenoh_template.read_text().replace(":7447", f":{self.port}"))
        self.router = open_router(self.port) if router else None
        self.log_dir = folder / "logs"
        self.output = folder / "serve.out"
        self._out = open(self.output, "w")
        command = [sys.executable, "-m", "edge_pred.cli", "serve", "--model", str(model), "--zenoh-config",
                   str(self.zenoh_config), "--log-dir", str(self.log_dir), *wire.serve_args(folder), *extra]
        self.process = subprocess.Popen((prefix or []) + command, stdout=self._out, stderr=subprocess.STDOUT,
                                        start_new_session=True, cwd=REPO)
        wait_for_port(self.port, 120)

    def stop(self, sig: int | None = signal.SIGTERM, timeout_s: float = 60.0) -> int:
        """Send sig (None: none, the caller has sent one) unless serve has exited; its exit code."""
        if sig is not None and self.process.poll() is None:
            self.process.send_signal(sig)
        code = self.process.wait(timeout_s)
        self._out.close()
        return code

    def __enter__(self) -> "ServeProcess":
        return self

    def __exit__(self, *exc) -> None:
        """Whatever happened, nothing of this serve (nor its writer child, nor the router) is left running."""
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(30)
        self._out.close()
        if self.router is not None:
            self.router.close()


@dataclass
class Heard:
    """What the client heard from serve, with client receive times (ns)."""

    predictions: list[tuple[int, bytes]] = field(default_factory=list)
    diagnostics: list[tuple[int, dict]] = field(default_factory=list)


class Client:
    """A zenoh session on serve's endpoint speaking `wire`: a perception publisher, prediction and diagnostics
    listeners (predictions kept as the raw payloads, decoded when asked)."""

    def __init__(self, zenoh_config: Path, wire: JsonWire | AutowareWire = WIRES["edge_pred"], timeout_s: float = 60.0) -> None:
        self.wire = wire
        self.session = open_session(connect_config(zenoh_config))
        self.heard = Heard()
        self._lock = threading.Lock()
        self._subscribers = [
            self.session.declare_subscriber(wire.prediction_key, lambda s: self._keep(self.heard.predictions, s.payload.to_bytes())),
            self.session.declare_subscriber(DIAGNOSTICS, lambda s: self._keep(self.heard.diagnostics, json.loads(s.payload.to_bytes()))),
        ]
        self.publisher = wire.publisher(self.session)
        if not wait_for_subscriber(self.publisher, timeout_s):
            raise TimeoutError(f"serve never subscribed to the {wire.name} perception topic")
        time.sleep(0.3)  # serve's publishers match our subscribers too
        self.sent: dict[int, int] = {}  # seq -> publish time (ns)
        self.seq_of_stamp: dict[int, int] = {}

    def _keep(self, into: list, item) -> None:
        with self._lock:
            into.append((time.time_ns(), item))

    def send(self, seq: int, objects: list[PerceptionObject], stamp_ns: int) -> None:
        self.sent[seq] = time.time_ns()
        self.seq_of_stamp[stamp_ns] = seq
        self.publisher.put(self.wire.encode(PerceptionFrame(stamp_ns, seq, "map", objects)))

    def predicted_seqs(self) -> set[int]:
        """The seq of every frame whose prediction was heard (by its stamp)."""
        return {self.seq_of_stamp[self.wire.prediction_stamp(raw)] for _, raw in self.heard.predictions}

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self.session.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def paced(rate_hz: float, count: int, start: float | None = None):
    """Indices 0..count-1, each yielded at start + i / rate_hz (monotonic clock)."""
    start = time.monotonic() if start is None else start
    for i in range(count):
        time.sleep(max(0.0, start + i / rate_hz - time.monotonic()))
        yield i


def finished(path: Path) -> bool:
    with open(path, "rb") as stream:
        stream.seek(max(0, path.stat().st_size - len(MCAP_MAGIC)))
        return stream.read() == MCAP_MAGIC


def logged_frames(path: Path) -> dict[str, list]:
    """topic -> messages of a finished MCAP file."""
    by_topic: dict[str, list] = {}
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(message)
    return by_topic


def logged_seqs(paths: list[Path], client: Client) -> set[int]:
    """The client's seq of every perception frame it sent that the given finished files hold (by stamp;
    undecodable payloads skipped)."""
    seqs = set()
    for path in paths:
        for message in logged_frames(path).get(client.wire.perception_topic, []):
            try:
                seqs.add(client.seq_of_stamp[client.wire.frame_stamp(message.data)])
            except (MalformedFrame, KeyError):
                continue
    return seqs


def rss_mb(pid: int) -> float:
    """Resident set size of a process from /proc (MB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return math.nan


def children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def finish_report(report: dict, json_path: Path | None) -> int:
    """Print a tool's JSON report (and write it to json_path); exit code 0 when it passed, else 1."""
    text = json.dumps(report, indent=2)
    print(text)
    if json_path:
        json_path.write_text(text + "\n")
    return 0 if report["passed"] else 1
