"""Replay speed on a serve log: `edge-pred replay` run afresh several times, its reports' speed figures.

    .venv/bin/python tools/bench_replay.py --record runs/demo-logs     # the demo log, as bench_serve records it
    .venv/bin/python tools/bench_replay.py runs/demo-logs/*.mcap --runs 5 --json R

Each run is `python -m edge_pred.cli replay LOGS --json FILE` in a process of its own (a replay starts cold, as
the CLI does), from this tree. The JSON: each speed figure's median and the runs' values, and `report`, the
reports' content (frames, matched, max abs diff, k6, counters: every key but the timings), equal in all runs.
With ab_compare (`tools/ab_compare.py A B --runs 3 -- bench_replay LOG --runs 1`) the two commits' runs
alternate; `report` then shows that both sides replayed the log to the same result.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

SPEEDS = ("speed_x", "cpu_speed_x", "overall_speed_x", "model_bound_speed_x")
TIMINGS = SPEEDS + ("latency_ms", "stage_share", "model_cpu_share")  # the report's keys that vary run to run


def replay_once(logs: list[Path], folder: Path, index: int, batch_frames: int) -> dict:
    """One `edge-pred replay` of logs in a fresh process; its JSON report."""
    report = folder / f"replay-{index}.json"
    command = [sys.executable, "-m", "edge_pred.cli", "replay", *map(str, logs), "--json", str(report),
               "--batch-frames", str(batch_frames)]
    subprocess.run(command, check=True, capture_output=True, cwd=REPO)
    return json.loads(report.read_text())


def summary(reports: list[dict]) -> dict:
    """Each speed's median and values, and the reports' shared content (an error when runs differ in it)."""
    contents = [{k: v for k, v in r.items() if k not in TIMINGS} for r in reports]
    if any(c != contents[0] for c in contents):
        raise SystemExit("the replays' reports differ beyond their timings")
    speeds = {key: {"median": statistics.median(r[key] for r in reports), "runs": [r[key] for r in reports]}
              for key in SPEEDS}
    return {**speeds, "report": contents[0]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="*", type=Path, help="a serve log's MCAP files")
    parser.add_argument("--record", type=Path, help="record the demo log into this folder and stop")
    parser.add_argument("--model", type=Path, default=REPO / "export" / "lane_attention.onnx", help="serve's model (--record)")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--batch-frames", type=int, default=8)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if args.record:
        from bench_serve import record_demo

        print("\n".join(map(str, record_demo(args.record.resolve(), args.model))))
        return 0
    if not args.logs:
        parser.error("give a log's MCAP files, or --record DIR")
    logs = [p.resolve() for p in args.logs]
    with tempfile.TemporaryDirectory(prefix="bench_replay_") as tmp:
        reports = [replay_once(logs, Path(tmp), i, args.batch_frames) for i in range(args.runs)]
    result = summary(reports)
    print(f"{args.runs} replays of {len(logs)} file(s): speed_x median {result['speed_x']['median']} "
          f"({', '.join(map(str, result['speed_x']['runs']))}); cpu_speed_x {result['cpu_speed_x']['median']}; "
          f"overall {result['overall_speed_x']['median']}; {result['report']['matched']}/{result['report']['recorded']} matched")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
