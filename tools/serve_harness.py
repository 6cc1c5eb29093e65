"""What the reliability tools (soak, kill_test, disk_full) share: a real `edge-pred serve` process on a free
loopback port, a zenoh client that publishes perception frames to it and collects what it says, objects
that keep moving along the demo map's lanes, and readers for the MCAP files it leaves.

Ports, zenoh configs and percentiles come from tools/bench_serve.py.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_serve import REPO, percentiles, write_zenoh_config  # noqa: E402

from edge_pred.maps import arc_lengths  # noqa: E402
from edge_pred.runtime.config import DEFAULT_CONFIG, load_config  # noqa: E402
from edge_pred.runtime.mapfile import load_map  # noqa: E402
from edge_pred.runtime.messages import PerceptionFrame, PerceptionObject, decode_perception, encode_perception  # noqa: E402
from edge_pred.runtime.zenoh_session import connect_config, open_session, wait_for_port, wait_for_subscriber  # noqa: E402

PERCEPTION, PREDICTION, DIAGNOSTICS = "edge_pred/perception/objects", "edge_pred/prediction/objects", "edge_pred/diagnostics"
MCAP_MAGIC = b"\x89MCAP0\r\n"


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


class ServeProcess:
    """`edge-pred serve` in its own process group (so that a test can kill it with its writer child).

    zenoh_template: a zenoh config whose port 7447 is replaced by a free one (default: bench_serve's).
    """

    def __init__(self, folder: Path, model: Path, *extra: str, prefix: list[str] | None = None,
                 zenoh_template: Path | None = None) -> None:
        self.zenoh_config, self.port = write_zenoh_config(folder)
        if zenoh_template is not None:
            self.zenoh_config.write_text(zenoh_template.read_text().replace(":7447", f":{self.port}"))
        self.log_dir = folder / "logs"
        self.output = folder / "serve.out"
        self._out = open(self.output, "w")
        command = [sys.executable, "-m", "edge_pred.cli", "serve", "--model", str(model), "--zenoh-config",
                   str(self.zenoh_config), "--log-dir", str(self.log_dir), *extra]
        self.process = subprocess.Popen((prefix or []) + command, stdout=self._out, stderr=subprocess.STDOUT,
                                        start_new_session=True, cwd=REPO)
        wait_for_port(self.port, 120)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 60.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(sig)
        code = self.process.wait(timeout_s)
        self._out.close()
        return code

    def __enter__(self) -> "ServeProcess":
        return self

    def __exit__(self, *exc) -> None:
        """Whatever happened, nothing of this serve (nor its writer child) is left running."""
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(30)
        self._out.close()


@dataclass
class Heard:
    """What the client heard from serve, with client receive times (ns)."""

    predictions: list[tuple[int, bytes]] = field(default_factory=list)
    diagnostics: list[tuple[int, dict]] = field(default_factory=list)


class Client:
    """A zenoh session on serve's endpoint: a perception publisher, prediction and diagnostics listeners."""

    def __init__(self, zenoh_config: Path, timeout_s: float = 60.0) -> None:
        self.session = open_session(connect_config(zenoh_config))
        self.heard = Heard()
        self._lock = threading.Lock()
        self._subscribers = [
            self.session.declare_subscriber(PREDICTION, lambda s: self._keep(self.heard.predictions, s.payload.to_bytes())),
            self.session.declare_subscriber(DIAGNOSTICS, lambda s: self._keep(self.heard.diagnostics, json.loads(s.payload.to_bytes()))),
        ]
        self.publisher = self.session.declare_publisher(PERCEPTION)
        if not wait_for_subscriber(self.publisher, timeout_s):
            raise TimeoutError("serve never subscribed to the perception key")
        time.sleep(0.3)  # serve's publishers match our subscribers too
        self.sent: dict[int, int] = {}  # seq -> publish time (ns)

    def _keep(self, into: list, item) -> None:
        with self._lock:
            into.append((time.time_ns(), item))

    def send(self, seq: int, objects: list[PerceptionObject], stamp_ns: int) -> None:
        self.sent[seq] = time.time_ns()
        self.publisher.put(encode_perception(PerceptionFrame(stamp_ns, seq, "map", objects)))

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


def logged_seqs(paths: list[Path]) -> set[int]:
    """Source seq of every perception frame in the given finished files (undecodable payloads skipped)."""
    seqs = set()
    for path in paths:
        for message in logged_frames(path).get(PERCEPTION, []):
            try:
                seqs.add(decode_perception(message.data, 1 << 30, 1 << 20).seq)
            except ValueError:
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
