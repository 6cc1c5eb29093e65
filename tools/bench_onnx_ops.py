"""Single ONNX Runtime kernels on the shipped decoder's shapes: why the model writes softplus and two
products the way it does (`edge_pred.model.lane_attention.stable_softplus`, `speed_anchors`, the rho head).

    .venv/bin/python tools/bench_onnx_ops.py [--calls 500]

Each candidate is a one-node (or few-node) graph on a random float32 input, run in one ONNX Runtime session
with one intra-op thread; the figure is this thread's CPU time per call, after 20 warm-up calls.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper

SIGMAS = [128, 6, 30, 2]  # (agents x decoded lanes, speed hypotheses, steps, 2) at 64 agents, 2 lanes
RHO = [128, 6, 30, 1]


def graph(shape: list[int], nodes: list, constants: dict[str, float] | None = None) -> bytes:
    """A serialised model of `nodes` from input x (shape) to output y; constants are float scalars."""
    inits = [helper.make_tensor(name, TensorProto.FLOAT, [], [value]) for name, value in (constants or {}).items()]
    body = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
                             [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], initializer=inits)  # fmt: skip
    return helper.make_model(body, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()


def candidates() -> dict[str, tuple[list[int], bytes]]:
    node = helper.make_node
    return {
        f"Softplus {SIGMAS}": (SIGMAS, graph(SIGMAS, [node("Softplus", ["x"], ["y"])])),
        f"Exp + Add + Log {SIGMAS}": (SIGMAS, graph(SIGMAS, [
            node("Exp", ["x"], ["e"]), node("Add", ["e", "one"], ["a"]), node("Log", ["a"], ["y"])], {"one": 1.0})),
        f"Exp {SIGMAS}": (SIGMAS, graph(SIGMAS, [node("Exp", ["x"], ["y"])])),
        f"Mul by a scalar {RHO}": (RHO, graph(RHO, [node("Mul", ["x", "c"], ["y"])], {"c": 0.99})),
        f"Mul by a scalar {RHO[:-1]}": (RHO[:-1], graph(RHO[:-1], [node("Mul", ["x", "c"], ["y"])], {"c": 0.99})),
    }  # fmt: skip


def cpu_us_per_call(model: bytes, shape: list[int], calls: int) -> float:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    x = {"x": np.random.default_rng(0).standard_normal(shape).astype(np.float32)}
    for _ in range(20):
        session.run(None, x)
    start = time.thread_time()
    for _ in range(calls):
        session.run(None, x)
    return (time.thread_time() - start) / calls * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=500)
    args = parser.parse_args()
    print("| graph | CPU us per call |\n|---|---|")
    for name, (shape, model) in candidates().items():
        print(f"| {name} | {cpu_us_per_call(model, shape, args.calls):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
