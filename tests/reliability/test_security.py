"""Security: serve with the shipped zenoh settings binds nothing beyond loopback and no UDP (no scouting),
every received payload meets a size cap (both on both interfaces; with runtime/zenoh-autoware.json5, serve is
a client of a loopback router, as of rmw_zenohd, and listens on nothing), only ONNX / JSON / TOML are ever loaded (no pickle), the systemd
unit runs serve unprivileged, and the vehicle zenoh settings (mutual TLS + access control) are valid zenoh
config that, on loopback with test certificates, admits only certified peers, each in its role."""

from __future__ import annotations

import ast
import configparser
import ipaddress
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import orjson
import pytest
import zenoh
from serve_harness import WIRES, Client, ServeProcess, children

from edge_pred.runtime.config import DEFAULT_CONFIG, load_config
from tests.runtime.conftest import REPO

SHIPPED = load_config(DEFAULT_CONFIG)
UNIT = REPO / "runtime" / "edge-pred-serve.service"
VEHICLE_ZENOH = REPO / "runtime" / "zenoh-vehicle.json5"
AUTOWARE_ZENOH = REPO / "runtime" / "zenoh-autoware.json5"


def socket_inodes(pid: int) -> set[int]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def inet_sockets(pid: int) -> list[tuple[str, str, int, str]]:
    """(protocol, local address, local port, TCP state) of the process's IPv4 / IPv6 sockets (/proc/net)."""
    mine, out = socket_inodes(pid), []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
            fields = line.split()
            if int(fields[9]) not in mine:
                continue
            address, port = fields[1].split(":")
            raw = bytes.fromhex(address)
            words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # /proc prints host-order words
            out.append((proto, str(ipaddress.ip_address(words)), int(port, 16), fields[3]))
    return out


def is_loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address)
    return ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback)


@pytest.fixture(scope="module")
def shipped_serve(tmp_path_factory, cv_model, interface):
    """serve speaking the interface with runtime/zenoh.json5 (on a free port), a client connected, both kept
    for the module."""
    folder = tmp_path_factory.mktemp("security")
    with (ServeProcess(folder, cv_model, zenoh_template=REPO / "runtime" / "zenoh.json5", wire=WIRES[interface]) as serve,
          Client(serve.zenoh_config, serve.wire) as client):
        yield serve, client


def serve_sockets(serve: ServeProcess) -> list[tuple[str, str, int, str]]:
    """The inet sockets of serve and its writer child; asserts that none is off loopback or UDP (scouting)."""
    sockets = [s for pid in [serve.process.pid, *children(serve.process.pid)] for s in inet_sockets(pid)]
    assert all(is_loopback(address) for _, address, _, _ in sockets), sockets
    assert not [s for s in sockets if s[0].startswith("udp")], f"UDP sockets (scouting?): {sockets}"
    return sockets


def listening(sockets: list[tuple[str, str, int, str]]) -> list[tuple[str, str, int, str]]:
    return [s for s in sockets if s[0].startswith("tcp") and s[3] == "0A"]  # 0A: LISTEN


def test_serve_with_the_shipped_zenoh_settings_binds_only_loopback_tcp(shipped_serve):
    serve, _ = shipped_serve
    assert listening(serve_sockets(serve))


def test_serve_as_a_client_of_a_router_listens_on_nothing_and_serves_through_it(tmp_path, cv_model):
    """Autoware only: runtime/zenoh-autoware.json5 makes serve a client of rmw_zenohd (here a loopback router)."""
    with (ServeProcess(tmp_path, cv_model, zenoh_template=AUTOWARE_ZENOH, wire=WIRES["autoware"], router=True) as serve,
          Client(serve.zenoh_config, serve.wire) as client):
        sockets = serve_sockets(serve)
        # One frame every 0.5 s until an answer comes back: through a router, serve may publish its first answer
        # before our subscribers' declarations have reached it (zenoh drops a sample nobody is known to want).
        deadline, seq = time.monotonic() + 20, 0
        while time.monotonic() < deadline and not client.heard.predictions:
            client.send(seq, [], time.time_ns())
            seq += 1
            time.sleep(0.5)
        time.sleep(1.0)
    assert sockets and not listening(sockets), sockets
    statuses = [d["status"] for _, d in client.heard.diagnostics]
    assert client.heard.predictions and set(statuses) == {"predicted"} and len(statuses) <= seq, statuses


def test_every_received_payload_meets_a_size_cap_and_serving_goes_on(shipped_serve):
    """Over serve's cap (4 MB): refused unparsed and counted; over zenoh's (8 MiB): dropped by zenoh."""
    serve, client = shipped_serve
    client.publisher.put(b"{" + b" " * (6 << 20))
    client.publisher.put(b"{" + b" " * (50 << 20))
    client.send(0, [], time.time_ns())  # an empty frame: predicted, with no objects
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not any(d["status"] == "predicted" for _, d in client.heard.diagnostics):
        time.sleep(0.05)
    statuses = [(d["status"], d["reason"]) for _, d in client.heard.diagnostics]
    cap = SHIPPED.budget.max_frame_bytes
    assert statuses == [("malformed", f"payload of {(6 << 20) + 1} bytes is over the {cap}-byte cap"), ("predicted", None)]
    assert client.heard.diagnostics[-1][1]["counters"]["malformed"] == 1
    assert "dropped 1 malformed frame(s) and rejected 0 object(s) since the last report; last reason: payload of" in serve.output.read_text()


def test_shipped_zenoh_files_scout_nothing_and_cap_message_size():
    for path in (REPO / "runtime" / "zenoh.json5", AUTOWARE_ZENOH, VEHICLE_ZENOH):
        config = zenoh.Config.from_file(str(path))  # zenoh rejects unknown keys: the settings are real
        assert config.get_json("scouting/multicast/enabled") == "false" and config.get_json("scouting/gossip/enabled") == "false"
        assert SHIPPED.budget.max_frame_bytes <= int(config.get_json("transport/link/rx/max_message_size")) <= 64 << 20
        assert "0.0.0.0" not in config.get_json("listen/endpoints") and "[::]" not in config.get_json("listen/endpoints")
    assert config.get_json("listen/endpoints").startswith('["tls/')
    assert config.get_json("transport/link/tls/enable_mtls") == "true"
    assert config.get_json("access_control/enabled") == "true" and config.get_json("access_control/default_permission") == '"deny"'


UNSAFE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}


def calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and isinstance(node.func.value, ast.Name):
            yield node.func.value.id, node.func.attr, {k.arg: k.value for k in node.keywords}


@pytest.mark.parametrize("path", sorted((REPO / "edge_pred").rglob("*.py")), ids=lambda p: str(p.relative_to(REPO)))
def test_no_module_loads_pickle(path):
    """No pickle-family import anywhere; torch.load only with weights_only=True; numpy never allows pickle."""
    tree = ast.parse(path.read_text())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    assert not imported & UNSAFE_MODULES
    for owner, attr, keywords in calls(tree):
        if (owner, attr) == ("torch", "load"):
            assert isinstance(keywords.get("weights_only"), ast.Constant) and keywords["weights_only"].value is True
        if owner in ("np", "numpy") and attr == "load":
            assert not (isinstance(keywords.get("allow_pickle"), ast.Constant) and keywords["allow_pickle"].value)


def test_the_systemd_unit_runs_serve_as_an_unprivileged_user_with_no_capabilities():
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # systemd keys are case-sensitive
    unit.read_string(UNIT.read_text())
    service = unit["Service"]
    assert service["User"] not in ("", "root", "0") and service["Group"] not in ("", "root", "0")
    assert service["ExecStart"].split()[1:2] == ["serve"] and "sudo" not in service["ExecStart"]
    assert service["NoNewPrivileges"] == "yes" and service["ProtectSystem"] == "strict" and service["ProtectHome"] == "yes"
    assert service["CapabilityBoundingSet"] == "" and service["AmbientCapabilities"] == ""
    assert service["KillSignal"] == "SIGTERM"  # serve finishes its log on SIGTERM
    assert "PermissionsStartOnly" not in service and not service.get("ExecStartPre", "").startswith("+")


def make_certificates(folder: Path) -> None:
    """A vehicle CA with serve / perception / planner certificates, and a rogue CA's 'perception'."""
    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("ca", "rogue-ca"):
        run("req", "-x509", *ec, "-days", "2", "-subj", f"/CN={ca}", "-keyout", f"{ca}.key", "-out", f"{ca}.pem")
    (folder / "leaf.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                                     "extendedKeyUsage=serverAuth,clientAuth\n")
    for name, cn, ca in (("serve", "edge-pred.vehicle.local", "ca"), ("perception", "perception.vehicle.local", "ca"),
                         ("planner", "planner.vehicle.local", "ca"), ("rogue", "perception.vehicle.local", "rogue-ca")):
        run("req", *ec, "-subj", f"/CN={cn}", "-keyout", f"{name}.key", "-out", f"{name}.csr")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial", "-days", "2",
            "-extfile", "leaf.ext", "-out", f"{name}.pem")


def tls_client(folder: Path, port: int, name: str) -> zenoh.Session:
    config = zenoh.Config()
    for key, value in (("mode", "peer"), ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False),
                       ("connect/endpoints", [f"tls/localhost:{port}"]), ("listen/endpoints", []),
                       ("transport/link/tls", {"root_ca_certificate": str(folder / "ca.pem"), "enable_mtls": True,
                                               "connect_certificate": str(folder / f"{name}.pem"),
                                               "connect_private_key": str(folder / f"{name}.key")})):
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test certificates")
def test_the_vehicle_settings_admit_only_certified_peers_in_their_roles(tmp_path, cv_model):
    """runtime/zenoh-vehicle.json5 on loopback (its address and certificate paths replaced): mutual TLS, and
    the access control lets perception only publish frames and the planner only hear predictions. Once: its
    rules name the edge_pred keys (an Autoware vehicle's network is rmw_zenohd's to secure)."""
    make_certificates(tmp_path)
    template = tmp_path / "vehicle.json5"
    template.write_text(VEHICLE_ZENOH.read_text().replace("tls/192.168.10.5:7447", "tls/localhost:7447")
                        .replace("/etc/edge-pred/tls/vehicle-ca.pem", str(tmp_path / "ca.pem"))
                        .replace("/etc/edge-pred/tls/edge-pred", str(tmp_path / "serve")))
    heard: dict[str, list] = {"perception": [], "planner": [], "rogue": []}
    with ServeProcess(tmp_path, cv_model, zenoh_template=template) as serve:
        sessions = {name: tls_client(tmp_path, serve.port, name) for name in heard}
        for name, session in sessions.items():
            session.declare_subscriber("edge_pred/diagnostics", lambda s, name=name: heard[name].append(json.loads(s.payload.to_bytes())))
        publishers = {name: session.declare_publisher("edge_pred/perception/objects") for name, session in sessions.items()}
        time.sleep(1.5)
        matching = {name: p.matching_status.matching for name, p in publishers.items()}
        for seq, name in enumerate(("rogue", "planner", "perception")):  # only the last may reach serve
            publishers[name].put(orjson.dumps({"schema": "edge_pred.PerceptionFrame/1", "stamp_ns": time.time_ns(), "seq": seq, "objects": []}))
            time.sleep(0.5)
        time.sleep(1.0)
        for session in sessions.values():
            session.close()
    assert matching == {"perception": True, "planner": False, "rogue": False}
    assert [d["source_seq"] for d in heard["planner"]] == [2]  # serve got perception's frame only, the planner heard it
    assert heard["perception"] == [] and heard["rogue"] == []
