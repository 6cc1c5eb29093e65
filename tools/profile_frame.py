"""In-process profile of `process_frame` (serve's hot path): CPU ms per stage at 8, 32, 64, 128 objects,
with the time inside `OnnxPredictor.session.run` apart, so that what the "inference" stage spends outside
the model is visible.

    .venv/bin/python tools/profile_frame.py [--model export/lane_attention.onnx] [--frames 100]
        [--sizes 8,32,64,128] [--max-agents 128] [--no-log] [--no-gc-settle] [--pause-ms 2] [--cprofile 64]
        [--json FILE]

The objects are those of tools/bench_serve.py (the demo scene's vehicles, each repeated behind itself),
fed as serve's pipeline gets them: payloads, stamped 100 ms apart, through `process_frame` with serve's
default config (one intra-op thread), the agent cap at 128 (`--max-agents`: lower it to put the objects
beyond it on the fallback) and a budget that is never overrun, so that every object goes through the model, and the garbage collector settled as serve settles it before its
first frame (`settle_garbage_collector`: start-up objects frozen, young threshold raised; `--no-gc-settle`:
left as Python starts it). The sink publishes nowhere (the publish stage is the encoding) and
hands log records to a real MCAP writer process (`LogWriter`, in a temporary folder; `--no-log`: none).
Per size: WARMUP frames (histories fill up), then --frames measured frames, with a sleep of --pause-ms
between frames (serve at 10 Hz sleeps about 90 ms between frames, and on this machine a frame after such a
sleep costs more CPU than one run nearly back to back: docs/PERFORMANCE.md). Times are this thread's CPU
time (`time.thread_time_ns`) per frame; "report" is the diagnostics record after the log stage, "gc" the
time the cyclic garbage collector ran during the frame (gc.callbacks, within whichever stage it struck),
"between" the frame's CPU outside every stage and the report (`process_frame`'s own work between stages: the
agent plan, the fallback reasons, the counters, and these probes' overhead). The probes (session.run,
map_frame_batch: the model's mode selection with its map-frame mapping, fallback) are nested in "inference".

`outputs` is a sha256 of every published payload with its `latency_ms` left out: equal digests mean the
same predictions, bit for bit, as another commit's run of the same command and model.
`--cprofile N`: the cProfile of the measured frames at N objects, by cumulative time, top 40 functions.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import hashlib
import io
import json
import os
import pstats
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import orjson

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge_pred.runtime.config import DEFAULT_CONFIG, load_config, with_overrides  # noqa: E402
from edge_pred.runtime.mapfile import load_map  # noqa: E402
from edge_pred.runtime.messages import PerceptionFrame, encode_perception  # noqa: E402
from edge_pred.runtime.node import ServeSink, log_writer  # noqa: E402
from edge_pred.runtime.pipeline import stages as pipeline_module  # noqa: E402
from edge_pred.runtime.pipeline.budget import RecordedBudget  # noqa: E402
from edge_pred.runtime.pipeline.build import make_pipeline, settle_garbage_collector  # noqa: E402
from edge_pred.runtime.pipeline.records import STAGES, Received  # noqa: E402
from edge_pred.runtime.pipeline.stages import process_frame  # noqa: E402
from edge_pred.runtime.predictor import OnnxPredictor  # noqa: E402
from edge_pred.runtime.sim import DEFAULT_DATA, load_scene  # noqa: E402
from edge_pred.runtime.tracks import STEP_NS  # noqa: E402
from tools.bench_serve import SIZES, START_STEP, WARMUP, crowded_objects  # noqa: E402

PROBES = ("session.run", "map_frame_batch", "fallback")
COLUMNS = STAGES + ("report", "gc")
T0_NS = 1_700_000_000_000_000_000


class FrameClock:
    """This thread's CPU ns per stage and probe of the current frame (reset by `frame_done`)."""

    def __init__(self) -> None:
        self.current: dict[str, int] = defaultdict(int)
        self.frames: list[dict[str, int]] = []
        self._gc_start = 0
        gc.callbacks.append(self._gc)

    def _gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_start = time.thread_time_ns()
        else:
            self.current["gc"] += time.thread_time_ns() - self._gc_start

    def timed(self, name: str, fn):
        def wrapper(*args, **kwargs):
            start = time.thread_time_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                self.current[name] += time.thread_time_ns() - start
        return wrapper

    def frame_done(self, total_ns: int) -> None:
        self.current["total"] = total_ns
        self.frames.append(dict(self.current))
        self.current = defaultdict(int)


def install_probes(clock: FrameClock, pipe) -> None:
    """Time every stage (StageTimer.run) and the probes of PROBES in thread CPU time."""
    original_run = pipeline_module.StageTimer.run

    def run(self, stage, fn, *args):
        return clock.timed(stage, lambda: original_run(self, stage, fn, *args))()

    pipeline_module.StageTimer.run = run
    pipeline_module.map_frame_batch = clock.timed("map_frame_batch", pipeline_module.map_frame_batch)
    session = pipe.predictor.session

    class TimedSession:
        run = staticmethod(clock.timed("session.run", session.run))

    pipe.predictor.session = TimedSession()
    pipe.fallback.predict = clock.timed("fallback", pipe.fallback.predict)
    pipe.sink.report = clock.timed("report", pipe.sink.report)


class NullPublisher:
    def put(self, payload: bytes) -> None:
        return None


def add_to_digest(digest, payload: bytes | None) -> None:
    """A published payload without its latency_ms (wall-clock), into the outputs digest."""
    if payload is not None:
        top = orjson.loads(payload)
        top.pop("latency_ms", None)
        digest.update(orjson.dumps(top, option=orjson.OPT_SORT_KEYS))


def summarise(frames: list[dict[str, int]]) -> dict[str, dict[str, float]]:
    names = COLUMNS + PROBES + ("total",)
    out = {}
    for name in names:
        ms = np.array([f.get(name, 0) for f in frames], dtype=float) / 1e6
        out[name] = {"mean": float(ms.mean()), "p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99))}
    derived = {
        "inference-session.run": [f.get("inference", 0) - f.get("session.run", 0) for f in frames],
        "between": [f["total"] - sum(f.get(name, 0) for name in STAGES + ("report",)) for f in frames],
    }
    for name, ns in derived.items():
        ms = np.array(ns, dtype=float) / 1e6
        out[name] = {"mean": float(ms.mean()), "p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99))}
    return out


def profile(args) -> dict:
    config = with_overrides(load_config(DEFAULT_CONFIG), model=args.model, max_agents=args.max_agents, budget_ms=10000.0)
    lane_map = load_map(config.map.path)
    predictor = OnnxPredictor(config.model.path, threads=config.model.threads)
    scene = load_scene(DEFAULT_DATA, 0)
    digest = hashlib.sha256()
    with tempfile.TemporaryDirectory() as tmp:
        writer = None if args.no_log else log_writer(with_overrides(config, log_dir=Path(tmp)), predictor, lane_map)
        sink = ServeSink(NullPublisher(), NullPublisher(), writer)
        pipe = make_pipeline(config, lane_map, predictor, RecordedBudget(set()), sink)
        clock = FrameClock()
        install_probes(clock, pipe)
        if not args.no_gc_settle:
            settle_garbage_collector()  # as serve does before its first frame
        results, seq = {}, 0
        for size in args.sizes:
            clock.frames.clear()
            profiler = cProfile.Profile() if args.cprofile == size else None
            for i in range(WARMUP + args.frames):
                t = START_STEP + i % (scene.num_steps - START_STEP)
                frame = PerceptionFrame(T0_NS + seq * STEP_NS, seq, "map", crowded_objects(scene, t, size, f"/{size}"))
                raw = encode_perception(frame)
                if i == WARMUP:
                    clock.frames.clear()
                    if profiler:
                        profiler.enable()
                clock.current.clear()
                start = time.thread_time_ns()
                outcome = process_frame(pipe, Received(raw, time.time_ns(), seq))
                clock.frame_done(time.thread_time_ns() - start)
                add_to_digest(digest, outcome.payload)
                seq += 1
                time.sleep(args.pause_ms / 1e3)  # the writer's feeder thread moves the records on, as between frames
            if profiler:
                profiler.disable()
                text = io.StringIO()
                pstats.Stats(profiler, stream=text).sort_stats("cumulative").print_stats(40)
                print(text.getvalue())
            results[size] = summarise(clock.frames)
        if writer is not None:
            writer.close()
    return {"sizes": results, "outputs": digest.hexdigest()}


def print_table(results: dict) -> None:
    names = COLUMNS + ("between", "total", "session.run", "inference-session.run") + PROBES[1:]
    print("CPU ms per frame, mean (p99)")
    print("| objects | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for size, row in results["sizes"].items():
        print(f"| {size} | " + " | ".join(f"{row[n]['mean']:.2f} ({row[n]['p99']:.2f})" for n in names) + " |")
    print(f"outputs sha256 {results['outputs']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "export" / "lane_attention.onnx")
    parser.add_argument("--frames", type=int, default=100, help="measured frames per size (after the warm-up)")
    parser.add_argument("--sizes", type=lambda s: [int(v) for v in s.split(",")], default=list(SIZES))
    parser.add_argument("--max-agents", type=int, default=128, help="agent cap: objects beyond it take the fallback (default 128)")
    parser.add_argument("--no-log", action="store_true", help="no MCAP writer process (the log stage does nothing)")
    parser.add_argument("--pause-ms", type=float, default=2.0,
                        help="sleep between frames (default 2; serve at 10 Hz sleeps about 90 between frames)")
    parser.add_argument("--no-gc-settle", action="store_true", help="leave the collector as Python starts it")
    parser.add_argument("--cprofile", type=int, metavar="N", help="print the cProfile of the frames at N objects")
    parser.add_argument("--json", type=Path, help="write all figures as JSON")
    args = parser.parse_args()
    load_before = os.getloadavg()
    results = profile(args)
    load = os.getloadavg()
    print(f"model {args.model}, 1 intra-op thread, load average {load_before[0]:.1f} before, {load[0]:.1f} after (1 min)")
    print_table(results)
    if args.json:
        args.json.write_text(json.dumps({**results, "load_average": [load_before, load]}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
