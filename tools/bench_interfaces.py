"""What each serve interface costs to decode its input and encode its output, side by side in one run.

    .venv/bin/python tools/bench_interfaces.py [--sizes 25,64] [--rounds 200] [--json FILE]

Per size, the demo scene's vehicles as tools/bench_serve.py crowds them (`crowded_objects`: as many as the
scene has up to the size, 204 at 256; the table gives the frame's count), tracked for
WARMUP frames through the real pipeline (shipped model, serve's default config) once per interface, so that
both encoders get the same kind of predictions: the model's batch and the fallback's. Then, alternating
the interfaces round by round (so that a machine busy with other work slows both alike), this thread's CPU
time of
- `edge_pred`: decode = `JsonCodec.decode` (orjson, the decode stage), encode = `JsonCodec.encode` (the
  paths' JSON text kernel + encode_prediction: the publish stage without the zenoh put);
- `autoware`: decode = `AutowareCodec.decode` (TrackedObjects CDR), encode = `AutowareCodec.encode`
  (PredictedObjects CDR).
Medians (and p90) in ms over --rounds rounds, and the payload sizes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from bench_serve import crowded_objects  # noqa: E402

from edge_pred.runtime.autoware.messages import encode_tracked_objects  # noqa: E402
from edge_pred.runtime.config import DEFAULT_CONFIG, load_config, with_overrides  # noqa: E402
from edge_pred.runtime.mapfile import load_map  # noqa: E402
from edge_pred.runtime.messages import PerceptionFrame, encode_perception  # noqa: E402
from edge_pred.runtime.pipeline.budget import RecordedBudget  # noqa: E402
from edge_pred.runtime.pipeline.build import make_pipeline, settle_garbage_collector  # noqa: E402
from edge_pred.runtime.pipeline.records import Received  # noqa: E402
from edge_pred.runtime.pipeline.stages import process_frame  # noqa: E402
from edge_pred.runtime.predictor import OnnxPredictor  # noqa: E402
from edge_pred.runtime.replay import CollectingSink  # noqa: E402
from edge_pred.runtime.sim import DEFAULT_DATA, load_scene  # noqa: E402
from edge_pred.runtime.tracks import STEP_NS  # noqa: E402

WARMUP = 25
START_STEP = 30
T0_NS = 1_700_000_000_000_000_000
ENCODERS = {"edge_pred": encode_perception, "autoware": encode_tracked_objects}


def cpu_ms(fn, *args) -> tuple[float, object]:
    start = time.thread_time_ns()
    result = fn(*args)
    return (time.thread_time_ns() - start) / 1e6, result


def last_outcomes(size: int, config, lane_map, predictor, scene) -> dict:
    """Per interface: (its pipeline, the Received and outcome of the last of WARMUP tracked frames)."""
    found = {}
    for kind, encode in ENCODERS.items():
        kind_config = replace(config, interface=replace(config.interface, kind=kind))
        pipe = make_pipeline(kind_config, lane_map, predictor, RecordedBudget(set()), CollectingSink())
        for i in range(WARMUP):
            frame = PerceptionFrame(T0_NS + i * STEP_NS, i, "map", crowded_objects(scene, START_STEP + i, size, f"/{size}"))
            received = Received(encode(frame), time.time_ns(), i)
            outcome = process_frame(pipe, received)
        assert outcome.prediction is not None and len(outcome.prediction.objects) == len(outcome.frame.objects)
        found[kind] = (pipe, received, outcome)
    return found


def bench(sizes: list[int], rounds: int) -> dict:
    config = with_overrides(load_config(DEFAULT_CONFIG), budget_ms=10000.0)
    lane_map = load_map(config.map.path)
    predictor = OnnxPredictor(config.model.path, threads=config.model.threads)
    scene = load_scene(DEFAULT_DATA, 0)
    results = {}
    for size in sizes:
        cases = last_outcomes(size, config, lane_map, predictor, scene)
        settle_garbage_collector()
        times = {kind: {"decode": [], "encode": []} for kind in cases}
        for _ in range(rounds):
            for kind, (pipe, received, outcome) in cases.items():
                ms, _ = cpu_ms(pipe.codec.decode, received, pipe.limits)
                times[kind]["decode"].append(ms)
                ms, payload = cpu_ms(pipe.codec.encode, outcome.prediction, outcome.frame, outcome.batches)
                times[kind]["encode"].append(ms)
        results[size] = {}
        for kind, (pipe, received, outcome) in cases.items():
            row = {part: {"p50": round(statistics.median(v), 3), "p90": round(sorted(v)[int(0.9 * len(v))], 3)}
                   for part, v in times[kind].items()}
            total = [a + b for a, b in zip(times[kind]["decode"], times[kind]["encode"])]
            row["total"] = {"p50": round(statistics.median(total), 3), "p90": round(sorted(total)[int(0.9 * len(total))], 3)}
            row["input_bytes"], row["output_bytes"] = len(received.raw), len(outcome.payload)
            row["objects"], row["model_objects"] = len(outcome.frame.objects), outcome.diagnostics.model_agents
            results[size][kind] = row
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="25,64", help="objects per frame (default: 25,64)")
    parser.add_argument("--rounds", type=int, default=200, help="alternating rounds per size (default: 200)")
    parser.add_argument("--json", type=Path, help="write the results as JSON")
    args = parser.parse_args()
    results = bench([int(s) for s in args.sizes.split(",")], args.rounds)
    print("| objects | interface | decode ms p50 (p90) | encode ms p50 (p90) | decode + encode p50 (p90) | in / out bytes |")
    print("|---|---|---|---|---|---|")
    for size, rows in results.items():
        for kind, r in rows.items():
            cell = lambda part: f"{r[part]['p50']:.3f} ({r[part]['p90']:.3f})"
            print(f"| {r['objects']} | {kind} | {cell('decode')} | {cell('encode')} | {cell('total')} | "
                  f"{r['input_bytes']:,} / {r['output_bytes']:,} |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
