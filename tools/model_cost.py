"""What the model costs against what this core can do: the graph's FLOPs, single-core float32 GEMM
throughput, and the model's own throughput on the same core, measured side by side in one run.

    .venv/bin/python tools/model_cost.py [--model export/lane_attention.onnx] [--agents 64] [--json FILE]

FLOPs: 2 x the multiply-adds of the graph's MatMul, Gemm, Conv and LSTM nodes after one call at the inputs'
shapes (element-wise nodes not counted), on `edge_pred.export.check.case_inputs` (realistic agent-frame
histories, up to MAX_LANES candidate lanes per agent with some padded, up to MAX_NEIGHBOURS neighbours).
GEMM: 512 x 512 float32 on one thread, numpy/OpenBLAS (OPENBLAS_NUM_THREADS=1, set before numpy loads) and
torch where it is installed (the faster of the two on this CPU); the model's share is of the faster.
The model: ONNX Runtime with one intra-op thread (the serve setting), the median thread CPU time of
`session.run`, and its GFLOP/s as a share of the GEMM's, measured in the same run.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # numpy's GEMM on one core (set before numpy loads)

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import onnx  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_pred.contract import MAX_LANES, MAX_NEIGHBOURS  # noqa: E402
from edge_pred.export.check import ValidationCase, case_inputs, ort_session  # noqa: E402

FLOP_OPS = ("MatMul", "Gemm", "Conv", "LSTM")
GEMM_SIZE = 512


def bench_inputs(agents: int) -> dict[str, np.ndarray]:
    """Up to MAX_LANES lanes (ragged, padded to 8) and up to MAX_NEIGHBOURS neighbours per agent."""
    neighbours = max(1, min(MAX_NEIGHBOURS, agents - 1))
    case = ValidationCase(f"bench_{agents}", agents, MAX_LANES, neighbours, lane_counts="ragged",
                          nbr_counts="ragged" if agents > 1 else "none", hist="ragged")  # fmt: skip
    return case_inputs(case, seed=agents)


def value_shapes(path: Path, inputs: dict[str, np.ndarray]) -> dict[str, tuple[int, ...]]:
    """Shapes of the inputs and outputs of every FLOP_OPS node, from one ONNX Runtime call on `inputs`."""
    import onnxruntime as ort

    model = onnx.load(str(path))
    shapes = {t.name: tuple(t.dims) for t in model.graph.initializer}
    shapes.update({name: value.shape for name, value in inputs.items()})
    wanted = {name for n in model.graph.node if n.op_type in FLOP_OPS for name in list(n.input) + list(n.output)}
    wanted -= set(shapes) | {o.name for o in model.graph.output} | {""}
    model.graph.output.extend(onnx.helper.make_empty_tensor_value_info(name) for name in sorted(wanted))
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    shapes.update({name: value.shape for name, value in zip(names, session.run(names, inputs))})
    return shapes


def graph_flops(path: Path, inputs: dict[str, np.ndarray]) -> float:
    """2 x multiply-adds of the MatMul, Gemm, Conv and LSTM nodes of one call on `inputs`."""
    model = onnx.load(str(path))
    shape = value_shapes(path, inputs)
    total = 0.0
    for node in model.graph.node:
        if node.op_type == "MatMul":
            total += 2.0 * np.prod(shape[node.output[0]]) * shape[node.input[0]][-1]
        elif node.op_type == "Gemm":
            trans_a = next((a.i for a in node.attribute if a.name == "transA"), 0)
            a = shape[node.input[0]]
            total += 2.0 * np.prod(shape[node.output[0]]) * (a[0] if trans_a else a[1])
        elif node.op_type == "Conv":
            total += 2.0 * np.prod(shape[node.output[0]]) * np.prod(shape[node.input[1]][1:])
        elif node.op_type == "LSTM":
            layout = next((a.i for a in node.attribute if a.name == "layout"), 0)
            x, w, r = shape[node.input[0]], shape[node.input[1]], shape[node.input[2]]
            seq, batch = (x[1], x[0]) if layout else (x[0], x[1])
            total += 2.0 * seq * batch * w[0] * w[1] * (w[2] + r[2])
    return total


def median_cpu_s(call, repeats: int) -> float:
    """Median thread CPU seconds of `call` over `repeats` calls, after one warm-up call."""
    call()
    samples = []
    for _ in range(repeats):
        start = time.thread_time_ns()
        call()
        samples.append((time.thread_time_ns() - start) / 1e9)
    return float(np.median(samples))


def numpy_gemm_gflops(size: int = GEMM_SIZE, repeats: int = 30) -> float:
    """Single-thread float32 GEMM throughput of numpy/OpenBLAS, GFLOP/s (by thread CPU time)."""
    a = np.random.default_rng(0).standard_normal((size, size)).astype(np.float32)
    b = a.T.copy()
    return 2.0 * size**3 / median_cpu_s(lambda: a @ b, repeats) / 1e9


def torch_gemm_gflops(size: int = GEMM_SIZE, repeats: int = 30) -> float | None:
    """The same GEMM in torch on one thread (oneDNN/MKL: faster than OpenBLAS here), None without torch."""
    try:
        import torch
    except ImportError:
        return None
    torch.set_num_threads(1)
    a = torch.from_numpy(np.random.default_rng(0).standard_normal((size, size)).astype(np.float32))
    b = a.T.contiguous()
    return 2.0 * size**3 / median_cpu_s(lambda: a @ b, repeats) / 1e9


def gemm_gflops() -> dict[str, float]:
    """Single-core float32 GEMM throughput by library (torch only where installed), GFLOP/s."""
    found = {"numpy": numpy_gemm_gflops(), "torch": torch_gemm_gflops()}
    return {name: value for name, value in found.items() if value is not None}


def model_cost(path: Path, agents: int = 64, repeats: int = 50) -> dict:
    """The model's FLOPs, session.run CPU and GFLOP/s at `agents`, and the best single-core GEMM's, measured
    before and after the model (the better of the two runs of each library)."""
    inputs = bench_inputs(agents)
    session = ort_session(path, 1)
    before = gemm_gflops()
    run_s = median_cpu_s(lambda: session.run(None, inputs), repeats)
    after = gemm_gflops()
    gemm = {name: max(before[name], after[name]) for name in before}
    flops = graph_flops(path, inputs)
    best = max(gemm.values())
    return {"agents": agents, "flops_per_agent": flops / agents, "session_run_cpu_ms": run_s * 1e3,
            "model_gflops": flops / run_s / 1e9, "gemm_gflops": gemm, "model_share_of_gemm": flops / run_s / 1e9 / best}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("export/lane_attention.onnx"))
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--json", type=Path, help="write the figures as JSON")
    args = parser.parse_args()
    cost = model_cost(args.model, args.agents)
    print(f"{args.model} at {cost['agents']} agents: {cost['flops_per_agent'] / 1e6:.2f} MFLOP per agent (L={MAX_LANES}, "
          f"M={MAX_NEIGHBOURS}), session.run {cost['session_run_cpu_ms']:.2f} ms CPU = {cost['model_gflops']:.1f} GFLOP/s; "
          "single-core GEMM " + ", ".join(f"{k} {v:.1f}" for k, v in cost["gemm_gflops"].items())
          + f" GFLOP/s; model {cost['model_share_of_gemm']:.1%} of the best")
    if args.json:
        args.json.write_text(json.dumps(cost, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
