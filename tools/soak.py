"""Soak: a real `edge-pred serve` (shipped config: 50 ms budget, 64 model agents) fed moving objects for
minutes, then bursts; memory, deadline misses and the fate of every frame.

    .venv/bin/python tools/soak.py [--steady-s 600] [--burst-s 60] [--model M] [--interface autoware] [--json FILE]
    .venv/bin/python tools/soak.py --short     # CI: 20 s steady, 4 s per burst

Phases, one serve process throughout: `steady` 10 Hz x 64 objects (tools/serve_harness.Traffic: vehicles
driving the demo map's routes, ids renewed each lap), `burst-20hz` 20 Hz x 64 objects (half of the frames
share a 10 Hz grid step with the previous one: `duplicate`, tracked but not predicted), `burst-256`
10 Hz x 256 objects (the first 64 go to the model, the others to the constant-velocity fallback).
Per phase, from serve's own diagnostics: every sent frame must come back with a status (predicted, stale,
duplicate, ...) or it is `unaccounted`; `deadline_misses` = predicted frames whose receive-to-log time
(total_ms) exceeded the budget, the slowest listed under `misses` with their stage times; `over_budget` =
frames the budget rule sent to the fallback. Memory:
serve's and its writer's RSS every second; `growth_mb` = the highest RSS after the warm-up minus the RSS
at the end of the warm-up (WARMUP_S, or a sixth of a short steady phase). `--interface autoware`: the
frames are TrackedObjects over rmw_zenoh's wire (256 objects: about 277 kB of CDR a frame, JSON 49 kB),
the answers PredictedObjects.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_harness import (  # noqa: E402
    WIRES, Client, ServeProcess, Traffic, children, default_model, finish_report, model_label, paced, percentiles, rss_mb,
)

from edge_pred.runtime.config import DEFAULT_CONFIG, load_config  # noqa: E402
from edge_pred.runtime.tracks import STEP_NS  # noqa: E402

BUDGET_MS = load_config(DEFAULT_CONFIG).budget.budget_ms
WARMUP_S = 60.0
MEMORY_BOUND_MB = 40.0
MAX_MISS_SHARE = 0.001
MAX_LISTED_MISSES = 20
BEFORE_DECISION = ("decode", "tracks")  # the stages before the budget rule (pipeline.process_frame)


class MemorySampler(threading.Thread):
    """(seconds since start, serve RSS MB, writer RSS MB) once a second."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.samples, self.stop = pid, [], threading.Event()
        self.start_s = time.monotonic()

    def run(self) -> None:
        while not self.stop.wait(1.0):
            kids = children(self.pid)
            try:
                self.samples.append((time.monotonic() - self.start_s, rss_mb(self.pid), sum(rss_mb(k) for k in kids)))
            except OSError:
                return


def run_phase(client: Client, name: str, rate_hz: float, objects: int, seconds: float, first_seq: int, stamp0: int,
              not_before_ns: int = 0) -> dict:
    """Send the phase's frames; its first stamp is at or after not_before_ns (the previous phase's last
    stamp plus one grid step, so no phase begins with a duplicate of the one before)."""
    traffic = Traffic(objects, seed=objects)
    count = int(rate_hz * seconds)
    time.sleep(max(0, not_before_ns - time.time_ns()) / 1e9)
    start_ns = time.time_ns()
    for i in paced(rate_hz, count):
        # Stamped at its scheduled instant, not the send time: a sender catching up after a stall of this
        # machine would otherwise put two 10 Hz frames on one grid step (a `duplicate` that serve did not cause).
        stamp = start_ns + round(i * 1e9 / rate_hz)
        client.send(first_seq + i, traffic.objects((stamp - stamp0) // STEP_NS, f"/{name}"), stamp)
    return {"name": name, "rate_hz": rate_hz, "objects": objects, "seconds": seconds, "first_seq": first_seq,
            "sent": count, "next_ns": start_ns + round((count - 1) * 1e9 / rate_hz) + STEP_NS}


def miss_record(diagnostics: dict) -> dict:
    """Where a late frame's time went: waiting before its first stage, the stages before the budget
    rule's decision, and each stage."""
    stages = diagnostics["stages_ms"]
    waited = diagnostics["total_ms"] - sum(stages.values())
    return {"seq": diagnostics["source_seq"], "total_ms": diagnostics["total_ms"], "cpu_ms": diagnostics["cpu_ms"],
            "outside_stages_ms": round(waited, 2),
            "before_decision_ms": round(sum(stages.get(s, 0.0) for s in BEFORE_DECISION), 2),
            "stages_ms": {k: round(v, 2) for k, v in stages.items()}}


def summarize(phase: dict, diagnostics: list[dict]) -> dict:
    seqs = range(phase["first_seq"], phase["first_seq"] + phase["sent"])
    by_seq = {d["source_seq"]: d for d in diagnostics if d.get("source_seq") in seqs}
    statuses = Counter(d["status"] for d in by_seq.values())
    predicted = [d for d in by_seq.values() if d["status"] == "predicted"]
    misses = [d for d in predicted if d["total_ms"] > BUDGET_MS]
    return {
        **{k: v for k, v in phase.items() if k != "next_ns"},
        "statuses": dict(statuses), "unaccounted": phase["sent"] - len(by_seq),
        "deadline_misses": len(misses), "miss_share": round(len(misses) / max(len(predicted), 1), 5),
        "over_budget": sum(d["over_budget"] for d in predicted),
        "fallback_objects_mean": round(sum(d["fallback_agents"] for d in predicted) / max(len(predicted), 1), 1),
        "total_ms": percentiles([d["total_ms"] for d in predicted]) | {"max": round(max((d["total_ms"] for d in predicted), default=0.0), 2)},
        "cpu_ms": percentiles([d["cpu_ms"] for d in predicted]),
        "misses": [miss_record(d) for d in sorted(misses, key=lambda d: -d["total_ms"])[:MAX_LISTED_MISSES]],
    }


def memory(samples: list, warmup_s: float, steady_end_s: float) -> dict:
    after = [s for s in samples if warmup_s <= s[0] <= steady_end_s]
    if not after:
        return {"samples": len(samples)}
    base = after[0]
    return {"samples": len(samples), "serve_mb_at_warmup": round(base[1], 1), "serve_mb_max": round(max(s[1] for s in after), 1),
            "serve_growth_mb": round(max(s[1] for s in after) - base[1], 1), "writer_mb_at_warmup": round(base[2], 1),
            "writer_growth_mb": round(max(s[2] for s in after) - base[2], 1),
            "serve_mb_end_of_run": round(samples[-1][1], 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steady-s", type=float, default=600.0, help="seconds of 10 Hz x 64 objects")
    parser.add_argument("--burst-s", type=float, default=60.0, help="seconds of each burst")
    parser.add_argument("--short", action="store_true", help="CI: 20 s steady, 4 s per burst")
    parser.add_argument("--model", type=Path, help="ONNX model (default: the export, else the fixture model)")
    parser.add_argument("--interface", choices=sorted(WIRES), default="edge_pred", help="what serve speaks (default: %(default)s)")
    parser.add_argument("--json", type=Path, help="write the figures as JSON")
    args = parser.parse_args()
    steady_s, burst_s = (20.0, 4.0) if args.short else (args.steady_s, args.burst_s)
    warmup_s = min(WARMUP_S, steady_s / 6)
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model or default_model(Path(tmp) / "model")
        with ServeProcess(Path(tmp), model, wire=WIRES[args.interface]) as serve, Client(serve.zenoh_config, serve.wire) as client:
            sampler = MemorySampler(serve.process.pid)
            sampler.start()
            stamp0 = time.time_ns()
            phases = [run_phase(client, "steady", 10.0, 64, steady_s, 0, stamp0)]
            steady_end_s = time.monotonic() - sampler.start_s
            phases.append(run_phase(client, "burst-20hz", 20.0, 64, burst_s, phases[-1]["first_seq"] + phases[-1]["sent"], stamp0,
                                    phases[-1]["next_ns"]))
            phases.append(run_phase(client, "burst-256", 10.0, 256, burst_s, phases[-1]["first_seq"] + phases[-1]["sent"], stamp0,
                                    phases[-1]["next_ns"]))
            time.sleep(2.0)
            sampler.stop.set()
            code = serve.stop()
            diagnostics = [d for _, d in client.heard.diagnostics]
    report = {"model": model_label(model), "interface": args.interface, "budget_ms": BUDGET_MS, "cpus": os.cpu_count(), "load_average": os.getloadavg(),
              "exit_code": code, "phases": [summarize(p, diagnostics) for p in phases],
              "memory": memory(sampler.samples, warmup_s, steady_end_s), "memory_bound_mb": MEMORY_BOUND_MB}
    steady = report["phases"][0]
    report["passed"] = bool(
        code == 0 and all(p["unaccounted"] == 0 for p in report["phases"]) and steady["miss_share"] < MAX_MISS_SHARE
        and report["memory"].get("serve_growth_mb", 1e9) <= MEMORY_BOUND_MB and report["memory"].get("writer_growth_mb", 1e9) <= MEMORY_BOUND_MB)
    return finish_report(report, args.json)


if __name__ == "__main__":
    sys.exit(main())
