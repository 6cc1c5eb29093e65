"""Serve end-to-end benchmark: frame cost and latency at 8, 32, 64, 128 and 256 objects, against the model's
own cost, the model against this core's GEMM, and replay speed on the demo log; the goals of issue 17 as
ratios measured side by side in this one run.

    .venv/bin/python tools/bench_serve.py [--model export/lane_attention.onnx] [--config runtime/serve.toml]
        [--frames 100] [--json FILE]

A real `edge-pred serve` process (one intra-op thread, budget and agent cap raised so that every object goes
through the model) is fed 10 Hz perception frames over loopback zenoh. The objects are those of the demo
scene (synthetic:0 scene 0, on the demo map), each present vehicle repeated COPIES times, copy j placed
j x COPY_SPACING_M behind it along its heading (so every copy sits on the same lanes), the first N of them
per frame. Per size: WARMUP frames (histories fill up), then --frames measured frames. Latencies come from
serve's own diagnostics: total_ms = receive time to after publish and log hand-off, cpu_ms = the serving
thread's CPU time on the frame (the cost without waiting for a busy CPU), stages_ms per stage;
model_cpu_ms the part of cpu_ms inside the model's session.run, so that cpu_ms - model_cpu_ms is the work
outside the model; round_trip_ms is what this client measures from put to the prediction's arrival (the
payloads decoded after the run). `tools/stall_probe.py` runs beside serve throughout: a stall it sees is the
machine's, not serve's, and the tail goals count only in a run where it saw none. Then the model alone
(`tools/model_cost.py`: session.run at 64 agents against single-core GEMM, in this process after serve has
stopped), the demo itself (`edge-pred sim` -> serve with its default config -> MCAP) and `edge-pred replay`
of that log: replay speed = the log's time span / replay wall time. The last table: each goal, its measured
figure, met or not.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge_pred.runtime.messages import PerceptionFrame, PerceptionObject, decode_prediction, encode_perception  # noqa: E402
from edge_pred.runtime.pipeline.records import STAGES  # noqa: E402
from edge_pred.runtime.sim import DEFAULT_DATA, load_scene  # noqa: E402
from edge_pred.runtime.tracks import STEP_NS  # noqa: E402
from edge_pred.runtime.zenoh_session import connect_config, open_session, wait_for_port, wait_for_subscriber  # noqa: E402

GOALS = {  # issue 17: (what, limit, "max" or "min")
    "frame_over_model_at_64": ("frame CPU / model session.run CPU at 64 objects", 1.5, "max"),
    "outside_model_us_per_object": ("CPU outside the model per object, worst of 8..256 objects (us)", 40.0, "max"),
    "model_share_of_gemm": ("model throughput / single-core GEMM", 0.35, "min"),
    "p99_over_p50_at_64": ("receive->publish p99 / p50 at 64 objects", 1.5, "max"),
    "p99_ms_at_64": ("receive->publish p99 at 64 objects (ms)", 10.0, "max"),
    "replay_speed_x": ("replay of the demo log, x real time", 50.0, "min"),
}

SIZES = (8, 32, 64, 128, 256)
HEADLINE = 64  # the object count of the frame-cost and tail goals
STALL_FACTOR = 5.0  # a stall: a run of the probe's work over this multiple of its median
COPIES = 12
COPY_SPACING_M = 1.0
WARMUP = 25
START_STEP = 30  # the demo scene has most of its vehicles on the road from here on


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def write_zenoh_config(folder: Path) -> tuple[Path, int]:
    port = free_port()
    path = folder / "zenoh.json5"
    path.write_text("{ mode: 'peer', listen: { endpoints: ['tcp/127.0.0.1:%d'] }, connect: { endpoints: [] },"
                    " scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n" % port)
    return path, port


def crowded_objects(scene, t: int, count: int, tag: str) -> list[PerceptionObject]:
    """The first `count` of the scene's vehicles at step t, each repeated COPIES times behind itself."""
    objects = []
    for copy in range(COPIES):
        for a in np.flatnonzero(scene.valid[:, t]):
            h = float(scene.headings[a, t])
            back = copy * COPY_SPACING_M
            x, y = scene.positions[a, t] - back * np.array([np.cos(h), np.sin(h)])
            vx, vy = scene.velocities[a, t]
            objects.append(PerceptionObject(f"{scene.agent_ids[a]}.{copy}{tag}", "vehicle", float(x), float(y), h,
                                            float(vx), float(vy), float(scene.sizes[a, 0]), float(scene.sizes[a, 1])))
            if len(objects) == count:
                return objects
    return objects


def percentiles(values) -> dict:
    values = np.asarray(values, dtype=float)
    return {"p50": round(float(np.percentile(values, 50)), 2), "p99": round(float(np.percentile(values, 99)), 2),
            "mean": round(float(values.mean()), 2)}


def first_arrivals(received: list[tuple[int, bytes]]) -> dict[int, int]:
    """source_seq -> arrival time of its first prediction frame, from (arrival ns, payload) pairs decoded
    after the run: a decode of a 64-object frame takes milliseconds of this client's CPU, which would
    otherwise compete with serve for the two cores and delay the next arrival's time stamp."""
    arrivals: dict[int, int] = {}
    for arrival_ns, payload in received:
        arrivals.setdefault(decode_prediction(payload).source_seq, arrival_ns)
    return arrivals


class StallProbe:
    """tools/stall_probe.py in its own process for `seconds`; start_s: this process's monotonic clock at its
    start (the probe's times count from about then)."""

    def __init__(self, folder: Path, seconds: float) -> None:
        self.report = folder / "stalls.json"
        self.start_s = time.monotonic()
        self.process = subprocess.Popen([sys.executable, str(REPO / "tools" / "stall_probe.py"), "--seconds", f"{seconds:.1f}",
                                         "--factor", str(STALL_FACTOR), "--json", str(self.report)],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def stalls(self) -> list[dict]:
        """The probe's slow runs (t_s, wall_ms, cpu_ms), once it has finished."""
        self.process.wait(timeout=120)
        return json.loads(self.report.read_text())["slow"]


def bench_latency(model: Path, config: Path, frames: int, folder: Path) -> list[dict]:
    zenoh_config, port = write_zenoh_config(folder)
    serve = subprocess.Popen(
        [sys.executable, "-m", "edge_pred.cli", "serve", "--config", str(config), "--model", str(model), "--zenoh-config", str(zenoh_config),
         "--log-dir", str(folder / "bench-logs"), "--budget-ms", "10000", "--max-agents", str(max(SIZES))],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    diagnostics, received = [], []
    try:
        wait_for_port(port)
        session = open_session(connect_config(zenoh_config))
        subs = [
            session.declare_subscriber("edge_pred/diagnostics", lambda s: diagnostics.append(json.loads(s.payload.to_bytes()))),
            session.declare_subscriber("edge_pred/prediction/objects",
                                       lambda s: received.append((time.time_ns(), s.payload.to_bytes()))),
        ]
        publisher = session.declare_publisher("edge_pred/perception/objects")
        if not wait_for_subscriber(publisher, 60):
            raise RuntimeError("serve never subscribed")
        time.sleep(0.5)
        scene = load_scene(DEFAULT_DATA, 0)
        sent, phases, seq, start = {}, [], 0, time.monotonic()
        stamp0 = time.time_ns()
        probe = StallProbe(folder, len(SIZES) * (WARMUP + frames) * 0.1 + 3.0)
        for size in SIZES:
            first = seq
            phase_start_s = time.monotonic() - probe.start_s
            for t in range(START_STEP, START_STEP + WARMUP + frames):
                step_t = START_STEP + (t - START_STEP) % (scene.num_steps - START_STEP)
                frame = PerceptionFrame(stamp0 + seq * STEP_NS, seq, "map", crowded_objects(scene, step_t, size, f"/{size}"))
                time.sleep(max(0.0, start + seq * 0.1 - time.monotonic()))
                sent[seq] = (time.time_ns(), len(frame.objects))
                publisher.put(encode_perception(frame))
                seq += 1
            phases.append((size, first + WARMUP, seq, phase_start_s + WARMUP * 0.1, time.monotonic() - probe.start_s))
        time.sleep(2.0)
        for sub in subs:
            sub.undeclare()
        session.close()
    finally:
        serve.send_signal(signal.SIGTERM)
        serve.communicate(timeout=60)
    stalls = probe.stalls()
    by_seq = {d["source_seq"]: d for d in diagnostics if d["status"] == "predicted"}
    arrivals = first_arrivals(received)
    rows = []
    for size, lo, hi, t0, t1 in phases:
        diag = [by_seq[s] for s in range(lo, hi) if s in by_seq]
        stage_totals = {stage: float(np.sum([d["stages_ms"][stage] for d in diag])) for stage in STAGES}
        all_stages = sum(stage_totals.values())
        cpu, model, objects = (np.array([d[key] for d in diag]) for key in ("cpu_ms", "model_cpu_ms", "objects"))
        total = np.array([d["total_ms"] for d in diag])
        rows.append({
            "objects": size,
            "frame_over_model": round(float(np.median(cpu) / np.median(model)), 3),
            # per object of each frame: the scene has fewer than 256 vehicles at some steps (204)
            "outside_model_us_per_object": round(float(np.median((cpu - model) / objects)) * 1e3, 1),
            "stage_us_per_object": {stage: round(total_ms * 1e3 / max(int(objects.sum()), 1), 1)
                                    for stage, total_ms in stage_totals.items()},
            "p99_over_p50": round(float(np.percentile(total, 99) / np.percentile(total, 50)), 3),
            "stalls": sum(t0 <= s["t_s"] <= t1 for s in stalls),
            "objects_sent_mean": round(float(np.mean([sent[s][1] for s in range(lo, hi)])), 1),
            "frames": len(diag),
            "not_predicted": (hi - lo) - len(diag),
            "fallback_objects_mean": round(float(np.mean([d["fallback_agents"] for d in diag])), 1),
            "receive_to_publish_ms": percentiles([d["total_ms"] for d in diag]),
            "cpu_ms": percentiles(cpu),
            "model_cpu_ms": percentiles(model),
            "round_trip_ms": percentiles([(arrivals[s] - sent[s][0]) / 1e6 for s in range(lo, hi) if s in arrivals]),
            "stage_ms_mean": {stage: round(total / max(len(diag), 1), 3) for stage, total in stage_totals.items()},
            "stage_share": {stage: round(total / all_stages, 3) for stage, total in stage_totals.items()},
            "outside_inference_share": round(1.0 - stage_totals["inference"] / all_stages, 3),
        })
    return rows


def record_demo(folder: Path, model: Path) -> list[Path]:
    """The demo log: sim -> serve (default config but a free port, its log in folder); its MCAP files."""
    folder.mkdir(parents=True, exist_ok=True)
    zenoh_config, port = write_zenoh_config(folder)
    cli = [sys.executable, "-m", "edge_pred.cli"]
    serve = subprocess.Popen(cli + ["serve", "--model", str(model), "--zenoh-config", str(zenoh_config), "--log-dir", str(folder)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_port(port)
        subprocess.run(cli + ["sim", "--zenoh-config", str(zenoh_config), "--wait-s", "60"], check=True, capture_output=True)
        time.sleep(1.0)
    finally:
        serve.send_signal(signal.SIGTERM)
        serve.communicate(timeout=60)
    return sorted(folder.glob("serve-*.mcap"))


def bench_replay(model: Path, folder: Path) -> dict:
    """The demo (`record_demo`), then its replay."""
    report = folder / "replay.json"
    logs = record_demo(folder / "demo-logs", model)
    subprocess.run([sys.executable, "-m", "edge_pred.cli", "replay", *map(str, logs), "--json", str(report)], check=True,
                   capture_output=True)
    return json.loads(report.read_text())


def model_cost(model: Path, folder: Path) -> dict:
    """tools/model_cost.py at HEADLINE agents, in its own process (its GEMM on one thread)."""
    report = folder / "model_cost.json"
    subprocess.run([sys.executable, str(REPO / "tools" / "model_cost.py"), "--model", str(model), "--agents", str(HEADLINE),
                    "--json", str(report)], check=True, capture_output=True)
    return json.loads(report.read_text())


def goal_figures(rows: list[dict], cost: dict, replay: dict) -> dict[str, float]:
    """The measured figure of each of GOALS."""
    headline = next(r for r in rows if r["objects"] == HEADLINE)
    return {"frame_over_model_at_64": headline["frame_over_model"],
            "outside_model_us_per_object": max(r["outside_model_us_per_object"] for r in rows),
            "model_share_of_gemm": round(cost["model_share_of_gemm"], 3),
            "p99_over_p50_at_64": headline["p99_over_p50"],
            "p99_ms_at_64": headline["receive_to_publish_ms"]["p99"],
            "replay_speed_x": replay["speed_x"]}


def print_tables(rows: list[dict], cost: dict, replay: dict, goals: dict[str, float]) -> None:
    print("| objects | frames | stalls | receive->publish p50 / p99 ms | p99/p50 | CPU p50 ms | model CPU p50 ms | frame/model "
          "| outside the model us/object | " + " | ".join(f"{s} us/obj" for s in STAGES) + " | round trip p50 / p99 ms |")
    print("|---" * (10 + len(STAGES)) + "|")
    for r in rows:
        total, per = r["receive_to_publish_ms"], r["stage_us_per_object"]
        print(f"| {r['objects']} | {r['frames']} | {r['stalls']} | {total['p50']} / {total['p99']} | {r['p99_over_p50']} | "
              f"{r['cpu_ms']['p50']} | {r['model_cpu_ms']['p50']} | {r['frame_over_model']}x | {r['outside_model_us_per_object']} | "
              + " | ".join(f"{per[s]}" for s in STAGES) + f" | {r['round_trip_ms']['p50']} / {r['round_trip_ms']['p99']} |")
    gemm = ", ".join(f"{k} {v:.1f}" for k, v in cost["gemm_gflops"].items())
    print(f"\nmodel alone at {cost['agents']} agents: {cost['flops_per_agent'] / 1e6:.2f} MFLOP per agent, session.run "
          f"{cost['session_run_cpu_ms']:.2f} ms CPU = {cost['model_gflops']:.1f} GFLOP/s; single-core GEMM {gemm} GFLOP/s")
    print(f"replay of the demo log: {replay['frames']} frames, {replay['matched']}/{replay['recorded']} matched, "
          f"{replay['speed_x']}x real time ({replay['cpu_speed_x']}x by CPU time; the model alone "
          f"{replay['model_bound_speed_x']}x, {replay['model_cpu_share']:.0%} of replay's CPU), replay latency p50 "
          f"{replay['latency_ms']['p50']} ms p99 {replay['latency_ms']['p99']} ms")
    stalled = next(r for r in rows if r["objects"] == HEADLINE)["stalls"]
    print("\n| goal | limit | measured | met |\n|---|---|---|---|")
    for key, (what, limit, kind) in GOALS.items():
        value = goals[key]
        met = value <= limit if kind == "max" else value >= limit
        note = f" (the probe saw {stalled} stall(s) at {HEADLINE} objects)" if key.startswith("p99") and stalled else ""
        print(f"| {what} | {'<=' if kind == 'max' else '>='} {limit:g} | {value:g} | {'yes' if met else 'no'}{note} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "export" / "lane_attention.onnx")
    parser.add_argument("--config", type=Path, default=REPO / "runtime" / "serve.toml", help="serve config of the latency runs")
    parser.add_argument("--frames", type=int, default=100, help="measured frames per size (after the warm-up)")
    parser.add_argument("--json", type=Path, help="write all figures as JSON")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = bench_latency(args.model, args.config, args.frames, Path(tmp))
        cost = model_cost(args.model, Path(tmp))
        replay = bench_replay(args.model, Path(tmp))
    load = os.getloadavg()
    print(f"model {args.model}, 1 intra-op thread, {os.cpu_count()} CPUs, load average {load[0]:.1f} / {load[1]:.1f}")
    goals = goal_figures(rows, cost, replay)
    print_tables(rows, cost, replay, goals)
    if args.json:
        args.json.write_text(json.dumps({"latency": rows, "model": cost, "replay": replay, "goals": goals, "load_average": load},
                                        indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
