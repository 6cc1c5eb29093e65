"""Runtime fixtures: a tiny ONNX model honouring the model I/O contract, free loopback ports, a demo map.

The fixture model predicts constant velocity (hist_vel at the last valid step) along every lane slot with
equal probability over the valid lanes (slot 0 with probability 1 for an agent without a lane), so that
unit tests do not depend on the trained export; the end-to-end test uses export/lane_attention.onnx.
"""

from __future__ import annotations

import signal
import socket
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edge_pred.contract import DT_S, FEATURE_CONTRACT_VERSION, LANE_POINTS, OBS_STEPS, PRED_STEPS
from edge_pred.export.manifest import MANIFEST_NAME, Manifest, Provenance, TensorSpec, file_sha256

REPO = Path(__file__).resolve().parents[2]
EXPORT_MODEL = REPO / "export" / "lane_attention.onnx"

INPUT_SPECS = [
    ("hist_pos", TensorProto.FLOAT, ["A", OBS_STEPS, 2]),
    ("hist_vel", TensorProto.FLOAT, ["A", OBS_STEPS, 2]),
    ("hist_len", TensorProto.INT64, ["A"]),
    ("lanes", TensorProto.FLOAT, ["A", "L", LANE_POINTS, 2]),
    ("lane_mask", TensorProto.BOOL, ["A", "L"]),
    ("nbr_idx", TensorProto.INT64, ["A", "M"]),
    ("nbr_rel", TensorProto.FLOAT, ["A", "M", 4]),
    ("nbr_mask", TensorProto.BOOL, ["A", "M"]),
]
OUTPUT_SPECS = [
    ("mu", TensorProto.FLOAT, ["A", "L", PRED_STEPS, 2]),
    ("sigma", TensorProto.FLOAT, ["A", "L", PRED_STEPS, 3]),
    ("prob", TensorProto.FLOAT, ["A", "L"]),
    ("lane_index", TensorProto.INT64, ["A", "L"]),
    ("lane_prob", TensorProto.FLOAT, ["A", "L"]),
]
DTYPES = {TensorProto.FLOAT: "float32", TensorProto.INT64: "int64", TensorProto.BOOL: "bool"}


def _const(name: str, value: np.ndarray) -> onnx.NodeProto:
    return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(value, name))


def cv_graph() -> onnx.ModelProto:
    """Constant velocity over every lane slot, as an ONNX graph with dynamic A, L, M."""
    horizon = (DT_S * np.arange(1, PRED_STEPS + 1, dtype=np.float32)).reshape(1, 1, PRED_STEPS, 1)
    sigma = np.tile(np.array([0.5, 0.5, 0.0], dtype=np.float32), (1, 1, PRED_STEPS, 1))
    n = helper.make_node
    nodes = [
        _const("steps", np.arange(OBS_STEPS, dtype=np.int64).reshape(1, OBS_STEPS)),
        _const("one_i", np.array(1, dtype=np.int64)),
        _const("ax1", np.array([1], dtype=np.int64)),
        _const("ax2", np.array([2], dtype=np.int64)),
        _const("ax12", np.array([1, 2], dtype=np.int64)),
        _const("ax23", np.array([2, 3], dtype=np.int64)),
        _const("horizon", horizon),
        _const("sigma_row", sigma),
        _const("zero_f", np.array(0.0, dtype=np.float32)),
        _const("one_f", np.array(1.0, dtype=np.float32)),
        _const("minus_one", np.array(-1, dtype=np.int64)),
        _const("axis1", np.array(1, dtype=np.int64)),
        n("Sub", ["hist_len", "one_i"], ["last"]),
        n("Unsqueeze", ["last", "ax1"], ["last2"]),
        n("Equal", ["steps", "last2"], ["is_last"]),
        n("Cast", ["is_last"], ["is_last_f"], to=TensorProto.FLOAT),
        n("Unsqueeze", ["is_last_f", "ax2"], ["weight"]),
        n("Mul", ["hist_vel", "weight"], ["weighted"]),
        n("ReduceSum", ["weighted", "ax1"], ["velocity"], keepdims=0),
        n("Unsqueeze", ["velocity", "ax12"], ["velocity4"]),
        n("Mul", ["velocity4", "horizon"], ["path"]),
        n("Cast", ["lane_mask"], ["mask_f"], to=TensorProto.FLOAT),
        n("Mul", ["mask_f", "zero_f"], ["zeros_al"]),
        n("Add", ["zeros_al", "one_f"], ["ones_al"]),
        n("Unsqueeze", ["ones_al", "ax23"], ["ones4"]),
        n("Mul", ["path", "ones4"], ["mu"]),
        n("Mul", ["sigma_row", "ones4"], ["sigma"]),
        n("ReduceSum", ["mask_f", "ax1"], ["count"], keepdims=1),
        n("Equal", ["count", "zero_f"], ["no_lane"]),
        n("Cast", ["no_lane"], ["no_lane_f"], to=TensorProto.FLOAT),
        n("CumSum", ["ones_al", "axis1"], ["slot_plus"]),
        n("Sub", ["slot_plus", "one_f"], ["slot_f"]),
        n("Equal", ["slot_f", "zero_f"], ["is_first"]),
        n("Cast", ["is_first"], ["first_f"], to=TensorProto.FLOAT),
        n("Max", ["count", "one_f"], ["count_safe"]),
        n("Div", ["mask_f", "count_safe"], ["lane_share"]),
        n("Mul", ["no_lane_f", "first_f"], ["fallback_share"]),
        n("Add", ["lane_share", "fallback_share"], ["prob"]),
        n("Cast", ["slot_f"], ["slot_i"], to=TensorProto.INT64),
        n("Where", ["lane_mask", "slot_i", "minus_one"], ["lane_index"]),
        n("Identity", ["prob"], ["lane_prob"]),
    ]
    graph = helper.make_graph(
        nodes,
        "cv_fixture",
        [helper.make_tensor_value_info(name, kind, shape) for name, kind, shape in INPUT_SPECS],
        [helper.make_tensor_value_info(name, kind, shape) for name, kind, shape in OUTPUT_SPECS],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    onnx.checker.check_model(model, full_check=True)
    return model


def write_model_with_manifest(model: onnx.ModelProto, folder: Path, name: str = "cv_fixture.onnx") -> Path:
    """The model file and a manifest.json beside it (the export engineer's Manifest format)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    onnx.save(model, path)
    spec = lambda specs: [TensorSpec(name, DTYPES[kind], list(shape)) for name, kind, shape in specs]
    manifest = Manifest(
        model_file=name, sha256=file_sha256(path), size_bytes=path.stat().st_size, opset=18,
        inputs=spec(INPUT_SPECS), outputs=spec(OUTPUT_SPECS), feature_contract_version=FEATURE_CONTRACT_VERSION,
        provenance=Provenance("none", "", "cv-fixture", "none", "none"), torch_version="none",
        onnx_version=onnx.__version__, exported_at=datetime.now(timezone.utc).isoformat(),
    )
    (folder / MANIFEST_NAME).write_text(manifest.to_json())
    return path


@pytest.fixture(scope="session")
def cv_model(tmp_path_factory) -> Path:
    return write_model_with_manifest(cv_graph(), tmp_path_factory.mktemp("cv_model"))


@pytest.fixture(scope="session")
def served_model(cv_model) -> Path:
    """The model the end-to-end run serves: the embedded export once it exists, else the fixture."""
    return EXPORT_MODEL if EXPORT_MODEL.is_file() else cv_model


@pytest.fixture(scope="module")
def loopback_zenoh(tmp_path_factory) -> tuple[Path, int]:
    """A zenoh config on a free loopback port (one per test module), and the port."""
    port = free_port()
    return write_zenoh_config(tmp_path_factory.mktemp("zenoh") / "zenoh.json5", port), port


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def write_zenoh_config(path: Path, port: int) -> Path:
    """A loopback-only zenoh peer config listening on 127.0.0.1:port, no scouting."""
    path.write_text(
        "{ mode: 'peer', listen: { endpoints: ['tcp/127.0.0.1:%d'] }, connect: { endpoints: [] },\n"
        "  scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n" % port
    )
    return path


@contextmanager
def serve_process(args: list[str], **popen) -> Iterator[subprocess.Popen]:
    """`edge-pred serve` started with args (stdout and stderr together, as text), killed on the way out if it
    has not exited by then."""
    serve = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen)
    try:
        yield serve
    finally:
        if serve.poll() is None:
            serve.kill()


def stop_serve(serve: subprocess.Popen) -> str:
    """SIGINT to serve, and its output once it has exited (within 60 s)."""
    serve.send_signal(signal.SIGINT)
    return serve.communicate(timeout=60)[0]
