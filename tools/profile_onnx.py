"""Where ONNX Runtime spends a model's time: its own profiler over one validation case, time per op type.

    .venv/bin/python tools/profile_onnx.py [--model export/lane_attention.onnx] [--case agents_32] [--calls 50] [--nodes 20]

The session has the runtime's options (`edge_pred.runtime.predictor.session_options`, one intra-op thread
by default); the inputs are those of `edge_pred.export.check.case_inputs`. Prints the share of the kernel
time per op type and the mean ms per call (profiling itself adds overhead; read the shares), and with
--nodes the slowest nodes by their median kernel time over the calls (less noisy than sums on a busy host).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import onnxruntime as ort

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_pred.export.check import VALIDATION_CASES, case_inputs  # noqa: E402
from edge_pred.runtime.predictor import session_options  # noqa: E402


def node_kernel_times(model: Path, case_name: str, calls: int, threads: int) -> tuple[dict[str, list[float]], dict[str, str]]:
    """(every node's kernel microseconds, one per call, over `calls` runs of one validation case; each node's op
    type)."""
    (case,) = [c for c in VALIDATION_CASES if c.name == case_name]
    options = session_options(threads)
    options.enable_profiling = True
    options.profile_file_prefix = str(Path(tempfile.mkdtemp(prefix="ort_profile_")) / "profile")
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    inputs = case_inputs(case)
    for _ in range(calls):
        session.run(None, inputs)
    events = json.loads(Path(session.end_profiling()).read_text())
    times, ops = defaultdict(list), {}
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            node = event["name"].removesuffix("_kernel_time")
            times[node].append(event["dur"])
            ops[node] = event["args"]["op_name"]
    return dict(times), ops


def kernel_time_by_op(times: dict[str, list[float]], ops: dict[str, str]) -> Counter:
    """Total kernel microseconds per op type."""
    by_op: Counter = Counter()
    for node, samples in times.items():
        by_op[ops[node]] += sum(samples)
    return by_op


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("export/lane_attention.onnx"))
    parser.add_argument("--case", default="agents_32", help=f"one of {', '.join(c.name for c in VALIDATION_CASES)}")
    parser.add_argument("--calls", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--top", type=int, default=12, help="op types to print")
    parser.add_argument("--nodes", type=int, default=0, help="also print this many slowest nodes (median us per call)")
    args = parser.parse_args()
    times, ops = node_kernel_times(args.model, args.case, args.calls, args.threads)
    by_op = kernel_time_by_op(times, ops)
    total = sum(by_op.values())
    print(f"{args.model}, case {args.case}, {args.calls} calls, {args.threads} thread(s)")
    print("| op | share | ms per call |\n|---|---|---|")
    for op, micros in by_op.most_common(args.top):
        print(f"| {op} | {100 * micros / total:.1f}% | {micros / args.calls / 1000:.2f} |")
    if args.nodes:
        medians = sorted(((float(np.median(v)), node) for node, v in times.items()), reverse=True)
        print(f"\n{len(times)} nodes, medians summed {sum(m for m, _ in medians):.0f} us\n| node | op | median us |\n|---|---|---|")
        for median, node in medians[: args.nodes]:
            print(f"| {node} | {ops[node]} | {median:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
