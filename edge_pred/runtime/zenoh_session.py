"""Zenoh sessions from `runtime/zenoh.json5`: serve listens on the file's endpoints, clients connect to them.

zenoh 1.x notes: payloads are bytes; a put right after a remote subscriber is declared can be lost, so a
publisher that must not lose its first frames waits for `matching_status` first (`wait_for_subscriber`).
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import zenoh


def listen_config(path: Path) -> zenoh.Config:
    """The file as it is: the serving side listens on its `listen.endpoints`."""
    return zenoh.Config.from_file(str(path))


def _endpoints(config: zenoh.Config, which: str) -> list:
    endpoints = json.loads(config.get_json(f"{which}/endpoints"))
    if isinstance(endpoints, dict):  # per-mode form {"peer": [...], "router": [...]}
        endpoints = endpoints.get("peer") or endpoints.get("client") or next(iter(endpoints.values()), [])
    return endpoints or []


def connect_config(path: Path) -> zenoh.Config:
    """The same file for a client: connect to its listen endpoints, listen on none. A file that listens on
    nothing but connects somewhere (a client of a router, e.g. runtime/zenoh-autoware.json5 and rmw_zenohd)
    is used as it is."""
    config = zenoh.Config.from_file(str(path))
    endpoints = _endpoints(config, "listen")
    if not endpoints and _endpoints(config, "connect"):
        return config
    if not endpoints:
        raise ValueError(f"{path} has no listen endpoints to connect to")
    config.insert_json5("connect/endpoints", json.dumps(endpoints))
    config.insert_json5("listen/endpoints", "[]")
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    return zenoh.open(config)


def wait_for_subscriber(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Block until a subscriber matches the publisher's key (True) or timeout_s passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if publisher.matching_status.matching:
            return True
        time.sleep(0.02)
    return publisher.matching_status.matching


def wait_for_port(port: int, timeout_s: float = 60.0, host: str = "127.0.0.1") -> None:
    """Block until something accepts TCP connections on host:port (a serve that is listening); TimeoutError."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex((host, port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on {host}:{port} after {timeout_s} s")
