"""Benchmark: LaneAttention inference latency, ONNX Runtime (1 and 2 intra-op threads) vs torch eager.

One run measures every backend on the same inputs (`edge_pred.export.check.case_inputs`: realistic agent-
frame histories, up to 8 candidate lanes per agent with some padded, up to 16 neighbours) for 1, 8, 32, 64
and 128 agents; calls are interleaved in small blocks so that load from other processes on this shared
machine hits every backend alike. Also: the model's FLOPs per agent counted from the ONNX graph (MatMul,
Gemm, Conv and LSTM nodes after shape inference at the benchmark's shapes; element-wise ops not counted),
this CPU's single-core GEMM throughput (numpy/OpenBLAS and torch, measured here), and with --int8 an ONNX
Runtime dynamic int8 quantisation of the model's MatMul and Gemm nodes: its latency and its minFDE6 on the
given data vs the float model's (both on the model's own velocity rule).

    .venv/bin/python tools/bench_latency.py --model export/lane_attention.onnx --checkpoint runs/shipped/model.pt \
        --int8 --data commonroad:../shared/data/commonroad-ngsim
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # numpy's GEMM on one core (set before numpy loads)

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import onnx  # noqa: E402
import torch  # noqa: E402
from model_cost import bench_inputs, gemm_gflops, graph_flops  # noqa: E402

from edge_pred.contract import MAX_LANES, MAX_NEIGHBOURS  # noqa: E402
from edge_pred.export.check import ort_session, run_torch  # noqa: E402
from edge_pred.export.exporter import reference_checkpoint, reference_model, write_model  # noqa: E402
from edge_pred.export.manifest import load_manifest  # noqa: E402

AGENT_COUNTS = (1, 8, 32, 64, 128)
BLOCK = 5  # consecutive calls of one backend before the next takes over
# --int8 quantises these only: the history LSTMs' int8 form (DynamicQuantizeLSTM) cost INTERACTION val minFDE6
# 0.612 -> 0.714 (+17%) for no speed at 744e63b's model (their inputs are raw positions and velocities)
INT8_OPS = ("MatMul", "Gemm")


@dataclass
class Latency:
    """Latency of one backend at one agent count, in milliseconds."""

    backend: str
    agents: int
    median_ms: float
    p99_ms: float
    runs: int


def torch_call(model, threads: int):
    def call(inputs):
        torch.set_num_threads(threads)
        return run_torch(model, inputs)

    return call


def ort_call(path: Path, threads: int):
    session = ort_session(path, threads)
    return lambda inputs: session.run(None, inputs)


def measure(backends: dict, inputs: dict[str, np.ndarray], runs: int) -> dict[str, list[float]]:
    """Per backend `runs` call times (ms), interleaved in blocks of BLOCK calls after 3 warm-up calls."""
    times = {name: [] for name in backends}
    for call in backends.values():
        for _ in range(3):
            call(inputs)
    for _ in range(0, runs, BLOCK):
        for name, call in backends.items():
            for _ in range(BLOCK):
                start = time.perf_counter()
                call(inputs)
                times[name].append((time.perf_counter() - start) * 1e3)
    return times


def quantize_int8(model_path: Path, out: Path) -> None:
    """ONNX Runtime's dynamic int8 quantisation of the INT8_OPS nodes: weights int8 per output channel,
    activations quantised per call over the whole batch (so an agent's outputs depend on the other agents of
    the call, unlike the float model's)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(model_path), str(out), op_types_to_quantize=list(INT8_OPS), per_channel=True,
                     weight_type=QuantType.QInt8)


def quantized_copy(model_path: Path, folder: Path) -> Path:
    """The model quantised by quantize_int8, with a manifest."""
    out = folder / "lane_attention.onnx"
    quantize_int8(model_path, folder / "raw.onnx")
    source = load_manifest(model_path)
    write_model(onnx.load(str(folder / "raw.onnx")), out, source.provenance, source.rewrites + ["int8 dynamic quantisation"],
                source.scope)
    (folder / "raw.onnx").unlink()
    return out


def min_fde6(model_path: Path, data: str, split: str) -> float:
    """minFDE6 of `edge-pred eval --predictor onnx:model_path` on data/split with the model's velocity rule,
    read from its JSON report."""
    report = Path(tempfile.mkdtemp(prefix="bench_eval_")) / "report.json"
    velocities = load_manifest(model_path).scope.velocities
    command = [sys.executable, "-m", "edge_pred.cli", "eval", "--data", data, "--split", split, "--velocities", velocities,
               "--predictor", f"onnx:{model_path}", "--json", str(report)]  # fmt: skip
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return float(json.loads(report.read_text())["all"]["k6"]["minfde"])


def latency_table(results: list[Latency]) -> str:
    """Markdown: per agent count, median/p99 of each backend and torch/ORT ratios at equal threads."""
    by = {(r.backend, r.agents): r for r in results}
    backends = list(dict.fromkeys(r.backend for r in results))
    head = "| agents | " + " | ".join(f"{b} median / p99 ms" for b in backends) + " | torch/ORT 1 thread | torch/ORT 2 threads |"
    rows = [head, "|" + "---|" * (3 + len(backends))]
    for agents in sorted({r.agents for r in results}):
        cells = [f"{by[b, agents].median_ms:.2f} / {by[b, agents].p99_ms:.2f}" for b in backends]
        ratios = [by[f"torch-{t}t", agents].median_ms / by[f"ort-{t}t", agents].median_ms for t in (1, 2)]
        rows.append(f"| {agents} | " + " | ".join(cells) + " | " + " | ".join(f"{x:.2f}x" for x in ratios) + " |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("export/lane_attention.onnx"))
    parser.add_argument("--checkpoint", type=Path, help="torch reference (default: the manifest's checkpoint)")
    parser.add_argument("--runs", type=int, default=200, help="timed calls per backend and agent count")
    parser.add_argument("--agents", default=",".join(map(str, AGENT_COUNTS)))
    parser.add_argument(
        "--compare-model", type=Path, help="also time this model (e.g. the previous export, or `edge-pred export --plain`)"
    )
    parser.add_argument("--int8", action="store_true", help="also try dynamic int8 quantisation of INT8_OPS (latency + minFDE6)")
    parser.add_argument("--data", default="commonroad:../shared/data/commonroad-ngsim", help="data for the int8 minFDE6 check")
    parser.add_argument("--split", default="val")
    parser.add_argument("--json", type=Path, help="write all figures to this file")
    args = parser.parse_args()
    checkpoint = reference_checkpoint(args.model, args.checkpoint)
    if checkpoint is None:
        raise SystemExit(f"no torch checkpoint for {args.model}: give --checkpoint")
    torch_model = reference_model(args.model, checkpoint)
    scratch = Path(tempfile.mkdtemp(prefix="bench_int8_"))
    int8_path = quantized_copy(args.model, scratch) if args.int8 else None
    backends = {"ort-1t": ort_call(args.model, 1), "ort-2t": ort_call(args.model, 2)}
    if args.compare_model is not None:
        backends |= {"ort-cmp-1t": ort_call(args.compare_model, 1), "ort-cmp-2t": ort_call(args.compare_model, 2)}
    if int8_path is not None:
        backends |= {"ort-int8-1t": ort_call(int8_path, 1), "ort-int8-2t": ort_call(int8_path, 2)}
    backends |= {"torch-1t": torch_call(torch_model, 1), "torch-2t": torch_call(torch_model, 2)}
    results = []
    for agents in map(int, args.agents.split(",")):
        times = measure(backends, bench_inputs(agents), args.runs)
        for name, samples in times.items():
            results.append(Latency(name, agents, float(np.median(samples)), float(np.percentile(samples, 99)), len(samples)))
        print(f"measured {agents} agents", flush=True)
    print(latency_table(results))
    flops_per_agent = graph_flops(args.model, bench_inputs(32)) / 32
    gemm = gemm_gflops()
    ort32 = next(r for r in results if r.backend == "ort-1t" and r.agents == 32)
    achieved = flops_per_agent * 32 / (ort32.median_ms / 1e3) / 1e9
    peak = max(gemm.values())
    print(f"\nFLOPs per agent (graph count at 32 agents, L={MAX_LANES} lanes, M={MAX_NEIGHBOURS} neighbours): {flops_per_agent / 1e6:.2f} MFLOP")
    print(f"single-core GEMM 512x512 float32: numpy {gemm['numpy']:.1f} GFLOP/s, torch {gemm['torch']:.1f} GFLOP/s")
    print(f"ORT 1 thread at 32 agents: {achieved:.2f} GFLOP/s = {achieved / peak:.1%} of the best single-core GEMM")
    summary = {"latency": [asdict(r) for r in results], "flops_per_agent": flops_per_agent, "gemm_gflops": gemm,
               "ort_1t_gflops_at_32": achieved}  # fmt: skip
    if int8_path is not None:
        fde = {"float": min_fde6(args.model, args.data, args.split), "int8": min_fde6(int8_path, args.data, args.split)}
        change = fde["int8"] / fde["float"] - 1.0
        print(f"int8 dynamic quantisation: minFDE6 {fde['float']:.4f} -> {fde['int8']:.4f} m ({change:+.2%}) on {args.data} {args.split}")
        summary["int8_minfde6"] = fde
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
