"""Where replay's main thread spends its CPU: per stage, beside the stages, and its page faults, cold and warm.

    .venv/bin/python tools/replay_main_thread.py runs/demo-logs/*.mcap [--runs 3] [--batch-frames 8] [--json R]

In one fresh process, the log is read and the pipeline built as `edge-pred replay` builds it, then replayed
`--runs` times (`replay_frames`, a new pipeline each time): run 1 is what the CLI's single run pays (cold: first
calls, fresh memory for what replay keeps of each frame), the last is warm. For each run: the main thread's CPU
(thread time, so that waiting for the other thread or for a core does not count), of it each stage's (the stage
functions `StageTimer.run` times) and the rest ("outside": the stages' glue such as the fallback plan and the
diagnostics, and replay's own bookkeeping), the main thread's minor page faults per stage, the model's
`session.run` CPU (on the model thread when --batch-frames > 1) and the wall time. Speed is the log's span / wall.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge_pred.runtime import replay  # noqa: E402
from edge_pred.runtime.pipeline import stages  # noqa: E402


class StageMeter:
    """Main-thread CPU ms and minor page faults of each stage, while installed around `StageTimer.run`."""

    def __init__(self) -> None:
        self.cpu_ms: dict[str, float] = defaultdict(float)
        self.faults: dict[str, int] = defaultdict(int)
        self._run = stages.StageTimer.run

    def install(self) -> None:
        meter, timed = self, self._run

        def run(timer, stage, fn, *args):
            cpu, faults = time.thread_time_ns(), thread_faults()
            try:
                return timed(timer, stage, fn, *args)
            finally:
                meter.cpu_ms[stage] += (time.thread_time_ns() - cpu) / 1e6
                meter.faults[stage] += thread_faults() - faults

        stages.StageTimer.run = run

    def clear(self) -> None:
        self.cpu_ms.clear()
        self.faults.clear()


def thread_faults() -> int:
    return resource.getrusage(resource.RUSAGE_THREAD).ru_minflt


def replay_runs(logs: list[Path], runs: int, batch_frames: int) -> list[dict]:
    """Each run's figures (see the module docstring)."""
    from edge_pred.runtime.config import config_from_json
    from edge_pred.runtime.mapfile import load_map
    from edge_pred.runtime.pipeline.budget import RecordedBudget
    from edge_pred.runtime.pipeline.build import make_pipeline, settle_garbage_collector
    from edge_pred.runtime.predictor import OnnxPredictor

    recorded = replay.read_log(logs)
    config = config_from_json(json.loads(recorded.metadata["config"]))
    lane_map = load_map(config.map.path, projection=config.map.lanelet2_projection())
    predictor = OnnxPredictor(config.model.path, threads=config.model.threads)
    over_budget = {rx for rx, d in recorded.diagnostics.items() if d.get("over_budget")}
    meter = StageMeter()
    meter.install()
    settle_garbage_collector()
    rows = []
    for _ in range(runs):
        meter.clear()
        pipe = make_pipeline(config, lane_map, predictor, RecordedBudget(over_budget), replay.CollectingSink())
        cpu, faults = time.thread_time_ns(), thread_faults()
        result = replay.replay_frames(recorded, pipe, batch_frames)
        main_ms = (time.thread_time_ns() - cpu) / 1e6
        rows.append({
            "main_cpu_ms": round(main_ms, 1),
            "stage_cpu_ms": {stage: round(ms, 1) for stage, ms in meter.cpu_ms.items()},
            "outside_stages_cpu_ms": round(main_ms - sum(meter.cpu_ms.values()), 1),
            "main_faults": thread_faults() - faults,
            "stage_faults": dict(meter.faults),
            "session_run_cpu_ms": round(result.model_cpu_s * 1e3, 1),
            "wall_ms": round(result.wall_s * 1e3, 1),
            "speed_x": round(recorded.span_s / result.wall_s, 1),
        })
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", type=Path)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--batch-frames", type=int, default=8)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = replay_runs(args.logs, args.runs, args.batch_frames)
    for i, row in enumerate(rows, 1):
        stage_text = ", ".join(f"{stage} {ms}" for stage, ms in row["stage_cpu_ms"].items())
        print(f"run {i}: main thread {row['main_cpu_ms']} ms CPU ({stage_text}; outside the stages "
              f"{row['outside_stages_cpu_ms']}), {row['main_faults']} page faults {row['stage_faults']}; "
              f"session.run {row['session_run_cpu_ms']} ms CPU; wall {row['wall_ms']} ms, {row['speed_x']}x")
    if args.json:
        args.json.write_text(json.dumps({"runs": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
