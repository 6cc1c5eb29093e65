"""Serve end-to-end benchmark: frame latency (receive to publish) at 8, 32, 64, 128 objects, stage shares,
and replay speed on the demo log.

    .venv/bin/python tools/bench_serve.py [--model export/lane_attention.onnx] [--config runtime/serve.toml]
        [--frames 100] [--json FILE]

A real `edge-pred serve` process (one intra-op thread, budget and agent cap raised so that every object goes
through the model) is fed 10 Hz perception frames over loopback zenoh. The objects are those of the demo
scene (synthetic:0 scene 0, on the demo map), each present vehicle repeated COPIES times, copy j placed
j x COPY_SPACING_M behind it along its heading (so every copy sits on the same lanes), the first N of them
per frame. Per size: WARMUP frames (histories fill up), then --frames measured frames. Latencies come from
serve's own diagnostics: total_ms = receive time to after publish and log hand-off, cpu_ms = the serving
thread's CPU time on the frame (the cost without waiting for a busy CPU), stages_ms per stage;
round_trip_ms is what this client measures from put to the prediction's arrival (the payloads decoded
after the run). Then the demo itself (`edge-pred sim` -> serve with its default config -> MCAP) and
`edge-pred replay` of that log: replay speed = the log's time span / replay wall time.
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

SIZES = (8, 32, 64, 128)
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


def bench_latency(model: Path, config: Path, frames: int, folder: Path) -> list[dict]:
    zenoh_config, port = write_zenoh_config(folder)
    serve = subprocess.Popen(
        [sys.executable, "-m", "edge_pred.cli", "serve", "--config", str(config), "--model", str(model), "--zenoh-config", str(zenoh_config),
         "--log-dir", str(folder / "bench-logs"), "--budget-ms", "10000", "--max-agents", "128"],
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
        for size in SIZES:
            first = seq
            for t in range(START_STEP, START_STEP + WARMUP + frames):
                step_t = START_STEP + (t - START_STEP) % (scene.num_steps - START_STEP)
                frame = PerceptionFrame(stamp0 + seq * STEP_NS, seq, "map", crowded_objects(scene, step_t, size, f"/{size}"))
                time.sleep(max(0.0, start + seq * 0.1 - time.monotonic()))
                sent[seq] = (time.time_ns(), len(frame.objects))
                publisher.put(encode_perception(frame))
                seq += 1
            phases.append((size, first + WARMUP, seq))
        time.sleep(2.0)
        for sub in subs:
            sub.undeclare()
        session.close()
    finally:
        serve.send_signal(signal.SIGTERM)
        serve.communicate(timeout=60)
    by_seq = {d["source_seq"]: d for d in diagnostics if d["status"] == "predicted"}
    arrivals = first_arrivals(received)
    rows = []
    for size, lo, hi in phases:
        diag = [by_seq[s] for s in range(lo, hi) if s in by_seq]
        stage_totals = {stage: float(np.sum([d["stages_ms"][stage] for d in diag])) for stage in STAGES}
        all_stages = sum(stage_totals.values())
        rows.append({
            "objects": size,
            "objects_sent_mean": round(float(np.mean([sent[s][1] for s in range(lo, hi)])), 1),
            "frames": len(diag),
            "not_predicted": (hi - lo) - len(diag),
            "fallback_objects_mean": round(float(np.mean([d["fallback_agents"] for d in diag])), 1),
            "receive_to_publish_ms": percentiles([d["total_ms"] for d in diag]),
            "cpu_ms": percentiles([d["cpu_ms"] for d in diag]),
            "round_trip_ms": percentiles([(arrivals[s] - sent[s][0]) / 1e6 for s in range(lo, hi) if s in arrivals]),
            "stage_ms_mean": {stage: round(total / max(len(diag), 1), 3) for stage, total in stage_totals.items()},
            "stage_share": {stage: round(total / all_stages, 3) for stage, total in stage_totals.items()},
            "outside_inference_share": round(1.0 - stage_totals["inference"] / all_stages, 3),
        })
    return rows


def bench_replay(model: Path, folder: Path) -> dict:
    """The demo: sim -> serve (default config but a free port and a temporary log folder) -> replay."""
    zenoh_config, port = write_zenoh_config(folder)
    logs = folder / "demo-logs"
    cli = [sys.executable, "-m", "edge_pred.cli"]
    serve = subprocess.Popen(cli + ["serve", "--model", str(model), "--zenoh-config", str(zenoh_config), "--log-dir", str(logs)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_port(port)
        subprocess.run(cli + ["sim", "--zenoh-config", str(zenoh_config), "--wait-s", "60"], check=True, capture_output=True)
        time.sleep(1.0)
    finally:
        serve.send_signal(signal.SIGTERM)
        serve.communicate(timeout=60)
    report = folder / "replay.json"
    subprocess.run(cli + ["replay", *map(str, sorted(logs.glob("serve-*.mcap"))), "--json", str(report)], check=True,
                   capture_output=True)
    return json.loads(report.read_text())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "export" / "lane_attention.onnx")
    parser.add_argument("--config", type=Path, default=REPO / "runtime" / "serve.toml", help="serve config of the latency runs")
    parser.add_argument("--frames", type=int, default=100, help="measured frames per size (after the warm-up)")
    parser.add_argument("--json", type=Path, help="write all figures as JSON")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = bench_latency(args.model, args.config, args.frames, Path(tmp))
        replay = bench_replay(args.model, Path(tmp))
    load = os.getloadavg()
    print(f"model {args.model}, 1 intra-op thread, {os.cpu_count()} CPUs, load average {load[0]:.1f} / {load[1]:.1f}")
    print("| objects | frames | receive->publish p50 / p99 ms | CPU p50 / p99 ms | round trip p50 / p99 ms | "
          + " | ".join(STAGES) + " | outside inference |")
    print("|---" * (6 + len(STAGES)) + "|")
    for r in rows:
        share = r["stage_share"]
        print(f"| {r['objects']} | {r['frames']} | {r['receive_to_publish_ms']['p50']} / {r['receive_to_publish_ms']['p99']} | "
              f"{r['cpu_ms']['p50']} / {r['cpu_ms']['p99']} | "
              f"{r['round_trip_ms']['p50']} / {r['round_trip_ms']['p99']} | "
              + " | ".join(f"{share[s]:.0%}" for s in STAGES) + f" | {r['outside_inference_share']:.0%} |")
    print(f"replay of the demo log: {replay['frames']} frames, {replay['matched']}/{replay['recorded']} matched, "
          f"{replay['speed_x']}x real time ({replay['cpu_speed_x']}x by CPU time), replay latency p50 {replay['latency_ms']['p50']} ms p99 {replay['latency_ms']['p99']} ms")
    if args.json:
        args.json.write_text(json.dumps({"latency": rows, "replay": replay, "load_average": load}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
