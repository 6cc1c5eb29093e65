"""The benchmark tools: tools/ab_compare.py (its summary, its trees, and this checkout against itself), tools/bench_lanes.py
--against (an in-process A/B of the lane lookup, here this checkout against itself), tools/stall_probe.py and
tools/model_cost.py's FLOP count, tools/bench_compile.py's cold and warm imports, tools/idle_cost.py's rounds and
tools/ab_orders.py's reading of ab_compare's two orders."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

from ab_compare import flatten, summary_rows, trees  # noqa: E402
from ab_orders import add_difference, both_orders, read_medians  # noqa: E402
from bench_compile import cold_and_warm  # noqa: E402
from idle_cost import CALLS_PER_PAUSE, PAUSES_S, measure  # noqa: E402
from model_cost import graph_flops  # noqa: E402


def test_flatten_names_every_leaf_by_its_path():
    assert flatten({"a": {"b": 1, "c": [2, {"d": "x"}]}}) == {"a.b": 1, "a.c.0": 2, "a.c.1.d": "x"}


def test_summary_gives_medians_with_ranges_and_the_distinct_texts():
    runs = {
        "before": [{"ms": 3.0, "digest": "aa"}, {"ms": 1.0, "digest": "aa"}, {"ms": 2.0, "digest": "aa"}],
        "after": [{"ms": 5.0, "digest": "aa"}, {"ms": 4.0, "digest": "bb"}, {"ms": 6.0, "digest": "aa"}],
    }
    rows = summary_rows(runs, [])
    assert "| ms | 2 (1 to 3) | 5 (4 to 6) |" in rows
    assert "| digest | aa | aa, bb |" in rows
    assert summary_rows(runs, ["ms"])[2:] == ["| ms | 2 (1 to 3) | 5 (4 to 6) |"]


def test_both_orders_average_the_sides_and_take_the_geometric_mean_of_the_ratios():
    """B reads 0.8x A when A runs first (the first output's before) and 0.9x when B runs first (the second
    output's before): the change is the geometric mean of the two B / A ratios, and each side's value the mean of
    its two; the derived row is the difference of each side's medians, in both outputs."""
    ab = {"before": [{"64": {"total": {"mean": 10.0}, "model": {"mean": 6.0}}, "digest": "aa"}],
          "after": [{"64": {"total": {"mean": 8.0}, "model": {"mean": 6.0}}, "digest": "aa"}]}
    ba = {"before": [{"64": {"total": {"mean": 9.0}, "model": {"mean": 6.0}}, "digest": "aa"}],
          "after": [{"64": {"total": {"mean": 10.0}, "model": {"mean": 6.0}}, "digest": "aa"}]}
    first, second = (read_medians("\n".join(["run 1 before (x)", *summary_rows(runs, [])])) for runs in (ab, ba))
    assert first == {"64.total.mean": (10.0, 8.0), "64.model.mean": (6.0, 6.0)}
    for rows in (first, second):
        add_difference(rows, "outside", "total", "model", ".mean")
    assert first["64.outside.mean"] == (4.0, 2.0) and second["64.outside.mean"] == (3.0, 4.0)
    table = {path: (a, b, round(ratio, 4)) for path, a, b, ratio in both_orders(first, second, ".mean")}
    assert table["64.total.mean"] == (10.0, 8.5, round((0.8 * 0.9) ** 0.5, 4))
    assert table["64.model.mean"] == (6.0, 6.0, 1.0)
    assert table["64.outside.mean"] == (4.0, 2.5, round((0.5 * 0.75) ** 0.5, 4))


def test_a_cold_import_compiles_what_the_warm_one_reads_from_the_cache():
    times = cold_and_warm(REPO, ("edge_pred.kernels.tracks",))  # the smallest kernels module: about 1 s to compile
    assert times["cold_s"] > times["warm_s"] > 0 and times["compile_s"] == round(times["cold_s"] - times["warm_s"], 2)


@pytest.mark.skipif(not (REPO / ".git").exists(), reason="needs the git checkout (git archive)")
def test_a_commit_is_unpacked_once_and_a_worktree_used_as_it_is(tmp_path):
    same = trees("HEAD", "HEAD", tmp_path)
    assert same["before"] == same["after"] == tmp_path / "before"
    committed = subprocess.run(["git", "-C", str(REPO), "show", "HEAD:tools/ab_compare.py"], capture_output=True, check=True).stdout
    assert (same["before"] / "tools" / "ab_compare.py").read_bytes() == committed
    mixed = trees("HEAD", str(REPO), tmp_path / "mixed")
    assert mixed == {"before": tmp_path / "mixed" / "before", "after": REPO}


def test_this_checkout_against_itself_publishes_the_same_payloads():
    done = subprocess.run(  # the worktree on both sides: its warm numba cache, not a cold compile in an unpacked copy
        [sys.executable, str(REPO / "tools" / "ab_compare.py"), str(REPO), str(REPO), "--runs", "1", "--keys",
         "outputs,total.mean", "--", "profile_frame", "--sizes", "8", "--frames", "3", "--no-log"],
        capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.count("run 1 ") == 2
    (digest_row,) = [row for row in done.stdout.splitlines() if row.startswith("| outputs |")]
    _, before, after, _ = digest_row.split("|")[1:]
    assert before.strip() == after.strip() and len(before.strip()) == 64
    assert any(row.startswith("| sizes.8.total.mean |") for row in done.stdout.splitlines())


def test_bench_lanes_against_a_checkout_compares_the_same_candidates(ngsim_dir):
    done = subprocess.run(
        [sys.executable, str(REPO / "tools" / "bench_lanes.py"), "--data", str(ngsim_dir / "Lankershim"), "--every", "40",
         "--against", str(REPO)],
        capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    lines = [line for line in done.stdout.splitlines() if line.startswith("candidate_lanes_batch per object")]
    assert len(lines) == 2 and all("the same candidates" in line for line in lines)


def test_stall_probe_lists_runs_of_the_work_over_the_factor(tmp_path):
    report = tmp_path / "stalls.json"
    done = subprocess.run([sys.executable, str(REPO / "tools" / "stall_probe.py"), "--seconds", "0.5", "--factor", "0",
                           "--json", str(report)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    found = json.loads(report.read_text())
    assert found["runs"] > 10 and found["median_wall_ms"] > 0
    assert len(found["slow"]) == found["runs"]  # factor 0: every run is over it
    assert all(s["wall_ms"] > 0 and s["cpu_ms"] >= 0 for s in found["slow"])


def test_stall_probe_takes_a_small_share_of_one_core(tmp_path):
    """Its work runs on one thread: with numpy's BLAS on every core it took 1.2 cores beside serve."""
    import resource

    threads = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")  # model_cost's import sets one here
    env = {name: value for name, value in os.environ.items() if name not in threads}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.monotonic()
    done = subprocess.run([sys.executable, str(REPO / "tools" / "stall_probe.py"), "--seconds", "3", "--json",
                           str(tmp_path / "stalls.json")], capture_output=True, text=True, timeout=60, env=env)
    wall_s = time.monotonic() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert done.returncode == 0, done.stderr
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    assert cpu_s < 0.5 * wall_s, (cpu_s, wall_s)


def test_the_flop_count_is_twice_the_multiply_adds_of_matmul_and_lstm(tmp_path):
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    batch, features, out, hidden, steps = 3, 5, 7, 4, 6
    weights = [numpy_helper.from_array(np.ones(shape, np.float32), name) for name, shape in
               (("w", (features, out)), ("lw", (1, 4 * hidden, out)), ("lr", (1, 4 * hidden, hidden)))]
    nodes = [helper.make_node("MatMul", ["x", "w"], ["y"]),
             helper.make_node("LSTM", ["y", "lw", "lr"], ["h"], hidden_size=hidden)]  # y read as (seq=steps, batch, out)
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [steps, batch, features])],
                              [helper.make_tensor_value_info("h", TensorProto.FLOAT, None)], weights)
    path = tmp_path / "tiny.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))
    inputs = {"x": np.zeros((steps, batch, features), np.float32)}
    matmul = 2 * steps * batch * out * features
    lstm = 2 * steps * batch * 4 * hidden * (out + hidden)
    assert graph_flops(path, inputs) == matmul + lstm


def test_idle_cost_times_each_work_after_each_pause_without_the_sleep():
    """Every work runs CALLS_PER_PAUSE times a round after each pause, and its figure is its own CPU: an empty
    work reads near zero after 90 ms sleeps, a busy one its work."""
    calls = {"empty": 0, "busy": 0}

    def empty() -> None:
        calls["empty"] += 1

    def busy() -> None:
        calls["busy"] += 1
        end = time.thread_time_ns() + 2_000_000
        while time.thread_time_ns() < end:
            pass

    medians = measure({"empty": empty, "busy": busy}, rounds=1)
    assert calls == {"empty": sum(CALLS_PER_PAUSE.values()), "busy": sum(CALLS_PER_PAUSE.values())}
    assert set(medians["empty"]) == set(PAUSES_S) == set(medians["busy"])
    assert all(ms < 0.5 for ms in medians["empty"].values())
    assert all(2.0 <= ms < 10.0 for ms in medians["busy"].values())


def test_the_int8_copy_quantises_the_gemms_and_leaves_the_lstms_float(tmp_path):
    """tools/bench_latency.py --int8: the Gemm becomes an integer MatMul, the LSTM stays float, and the
    outputs stay near the float model's."""
    import numpy as np
    import onnx
    import onnxruntime as ort
    from bench_latency import quantize_int8
    from onnx import TensorProto, helper, numpy_helper

    batch, features, out, hidden, steps = 3, 16, 8, 4, 6
    rng = np.random.default_rng(0)
    weights = [numpy_helper.from_array(rng.standard_normal(shape).astype(np.float32), name) for name, shape in
               (("w", (out, features)), ("b", (out,)), ("lw", (1, 4 * hidden, out)), ("lr", (1, 4 * hidden, hidden)))]
    nodes = [helper.make_node("Gemm", ["x", "w", "b"], ["y"], transB=1), helper.make_node("Reshape", ["y", "shape"], ["s"]),
             helper.make_node("LSTM", ["s", "lw", "lr"], ["h"], hidden_size=hidden)]
    weights.append(numpy_helper.from_array(np.array([steps, batch, out], np.int64), "shape"))
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [steps * batch, features])],
                              [helper.make_tensor_value_info("h", TensorProto.FLOAT, None)], weights)
    source, quantised = tmp_path / "float.onnx", tmp_path / "int8.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(source))
    quantize_int8(source, quantised)
    ops = {node.op_type for node in onnx.load(str(quantised)).graph.node}
    assert "MatMulInteger" in ops and "LSTM" in ops and not ops & {"Gemm", "MatMul", "DynamicQuantizeLSTM"}, ops
    x = {"x": rng.standard_normal((steps * batch, features)).astype(np.float32)}
    run = lambda path: ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, x)[0]
    np.testing.assert_allclose(run(quantised), run(source), atol=0.05)
