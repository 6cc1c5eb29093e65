"""Bad files at start: a clear error naming the file, exit code 2, nothing half started (no log file, no
listening port), on both interfaces of serve (autoware: runtime/serve-autoware.toml, its map made absolute).
The config cases run once: the file is read, and refused, before it picks an interface. The sha256-mismatch
case is pinned in tests/runtime/test_predictor.py."""

from __future__ import annotations

import hashlib
import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from serve_harness import WIRES

from edge_pred.cli import main
from edge_pred.export.manifest import MANIFEST_NAME
from edge_pred.runtime.config import DEFAULT_CONFIG, load_config


def model_copy(cv_model: Path, folder: Path, content: bytes | None = None) -> Path:
    """The fixture model in `folder`, optionally with other bytes and a manifest re-hashed to match them."""
    shutil.copytree(cv_model.parent, folder)
    path = folder / cv_model.name
    if content is not None:
        path.write_bytes(content)
        manifest = json.loads((folder / MANIFEST_NAME).read_text())
        manifest.update(sha256=hashlib.sha256(content).hexdigest(), size_bytes=len(content))
        (folder / MANIFEST_NAME).write_text(json.dumps(manifest))
    return path


def broken_topology_map(tmp_path: Path) -> Path:
    raw = json.loads(load_config(DEFAULT_CONFIG).map.path.read_text())
    raw["lanes"][0]["successors"] = ["no-such-lane"]
    path = tmp_path / "broken_topology.json"
    path.write_text(json.dumps(raw))
    return path


def one_point_lane_map(tmp_path: Path) -> Path:
    raw = json.loads(load_config(DEFAULT_CONFIG).map.path.read_text())
    raw["lanes"][3]["centerline"] = raw["lanes"][3]["centerline"][:1]
    path = tmp_path / "short_lane.json"
    path.write_text(json.dumps(raw))
    return path


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


FILE_CASES = {
    # name: (extra serve arguments built from (cv_model, tmp_path), words the error must contain)
    "truncated_model": (lambda m, t: ["--model", str(model_copy(m, t / "m", m.read_bytes()[: m.stat().st_size // 2]))],
                        ["cv_fixture.onnx", "ONNX Runtime cannot load the model"]),
    "not_onnx": (lambda m, t: ["--model", str(model_copy(m, t / "m", b'{"weights": [1, 2, 3]}'))],
                 ["cv_fixture.onnx", "ONNX Runtime cannot load the model"]),
    "no_manifest": (lambda m, t: ["--model", str(shutil.copy(m, t / "alone.onnx"))], ["no manifest beside", "alone.onnx"]),
    "broken_topology": (lambda m, t: ["--map", str(broken_topology_map(t))], ["refers to missing lane(s) no-such-lane"]),
    "one_point_lane": (lambda m, t: ["--map", str(one_point_lane_map(t))], ["needs a centerline of at least 2 points"]),
    "map_not_json": (lambda m, t: ["--map", str(write(t / "map.json", "{lanes: oops"))], ["map.json: not a JSON file"]),
    "zenoh_config_broken": (lambda m, t: ["--zenoh-config", str(write(t / "z.json5", "{ mode: 'peer', listen: { endpoints: [7447 }"))],
                            ["z.json5 is not a usable zenoh configuration"]),
    "log_dir_under_a_file": (lambda m, t: ["--log-dir", str(write(t / "a_file", "") / "logs")], ["cannot create the log folder", "a_file"]),
}
CONFIG_CASES = {
    # name: (the serve.toml text, words the error must contain)
    "config_wrong_type": ('[budget]\nbudget_ms = "fast"\n', ["budget.budget_ms must be a number, got 'fast'"]),
    "config_out_of_bounds": ("[model]\nthreads = 0\n", ["model.threads = 0 is outside [1, 64]"]),
    "config_typo": ("[budget]\nbudget_msec = 5.0\n", ["unknown key(s) budget_msec"]),
    "interface_unknown": ('[interface]\nkind = "ros2"\n', ["interface.kind = 'ros2' is not one of edge_pred, autoware"]),
    "interface_domain_out_of_bounds": ("[interface]\nkind = \"autoware\"\ndomain_id = 233\n", ["interface.domain_id = 233 is outside [0, 232]"]),
}


def serve_args(cv_model: Path, tmp_path: Path, zenoh_config: Path, extra: list[str]) -> list[str]:
    args = ["serve", "--model", str(cv_model), "--zenoh-config", str(zenoh_config), "--log-dir", str(tmp_path / "logs"),
            "--duration", "1"]
    return args + extra  # a later option wins


def listening(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def assert_refused_at_start(args: list[str], words: list[str], tmp_path: Path, port: int, caplog) -> None:
    assert main(args) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and errors[0].startswith("serve cannot start: ")
    assert all(word in errors[0] for word in words), errors[0]
    assert not list(tmp_path.glob("logs/*")) and not listening(port)


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_a_bad_file_stops_serve_at_start_with_a_clear_error(case, interface, cv_model, loopback_zenoh, tmp_path, caplog):
    build, words = FILE_CASES[case]
    zenoh_config, port = loopback_zenoh
    extra = WIRES[interface].serve_args(tmp_path) + build(cv_model, tmp_path)  # a later option wins
    assert_refused_at_start(serve_args(cv_model, tmp_path, zenoh_config, extra), words, tmp_path, port, caplog)


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_a_bad_config_stops_serve_at_start_with_a_clear_error(case, cv_model, loopback_zenoh, tmp_path, caplog):
    text, words = CONFIG_CASES[case]
    zenoh_config, port = loopback_zenoh
    extra = ["--config", str(write(tmp_path / "serve.toml", text))]
    assert_refused_at_start(serve_args(cv_model, tmp_path, zenoh_config, extra), words, tmp_path, port, caplog)


def test_a_taken_port_stops_serve_before_any_log_file_is_written(interface, cv_model, loopback_zenoh, tmp_path, caplog):
    zenoh_config, port = loopback_zenoh
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", port))
        taken.listen()
        code = main(serve_args(cv_model, tmp_path, zenoh_config, WIRES[interface].serve_args(tmp_path)))
    assert code == 2 and "Address already in use" in caplog.text
    assert not list(tmp_path.glob("logs/*"))


def test_the_serve_process_exits_2_with_one_error_line_and_no_traceback(cv_model, loopback_zenoh, tmp_path):
    """Once: how the process reports a start error is the same code for both interfaces."""
    zenoh_config, _ = loopback_zenoh
    extra, _ = FILE_CASES["truncated_model"]
    result = subprocess.run([sys.executable, "-m", "edge_pred.cli", *serve_args(cv_model, tmp_path, zenoh_config, extra(cv_model, tmp_path))],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and result.stderr.count("ERROR") == 1
