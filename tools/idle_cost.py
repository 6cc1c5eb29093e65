"""What idling between frames costs this machine: the model's `session.run` and a pure-Python loop, each run back
to back, after a 2 ms sleep (profile_frame's pause) and after a 90 ms sleep (serve's idle at 10 Hz), alternated.

    .venv/bin/python tools/idle_cost.py [--model export/lane_attention.onnx] [--agents 64] [--rounds 5]

A core that drops its clock or its caches while it sleeps makes the first work after a sleep dearer; serve pays
that on every frame. The ratios against back to back say how much; on a vehicle computer, compare them with the
CPU governor and idle states set for a real-time load. Thread CPU ms, medians.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge_pred.runtime.predictor import SELECT_OUTPUTS, OnnxPredictor, dummy_features  # noqa: E402

PAUSES_S = (0.0, 0.002, 0.09)
CALLS_PER_PAUSE = {0.0: 40, 0.002: 40, 0.09: 12}  # per round


def thread_ms(work: Callable[[], object]) -> float:
    start = time.thread_time_ns()
    work()
    return (time.thread_time_ns() - start) / 1e6


def python_loop() -> int:
    total = 0
    for i in range(60_000):
        total += i * i
    return total


def measure(works: dict[str, Callable[[], object]], rounds: int) -> dict[str, dict[float, float]]:
    """Median thread CPU ms of each work after each pause, the pauses and works alternated round by round."""
    samples = {name: {pause: [] for pause in PAUSES_S} for name in works}
    for _ in range(rounds):
        for pause in PAUSES_S:
            for name, work in works.items():
                for _ in range(CALLS_PER_PAUSE[pause]):
                    if pause:
                        time.sleep(pause)
                    samples[name][pause].append(thread_ms(work))
    return {name: {pause: statistics.median(v) for pause, v in by_pause.items()} for name, by_pause in samples.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "export" / "lane_attention.onnx")
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    predictor = OnnxPredictor(args.model, threads=1)
    inputs = dummy_features(args.agents, 8, 16).model_inputs()
    works = {f"session.run, {args.agents} agents": lambda: predictor.session.run(list(SELECT_OUTPUTS), inputs),
             "pure-Python loop": python_loop}
    print("| work | back to back ms | after 2 ms sleep | after 90 ms sleep |\n|---|---|---|---|")
    for name, by_pause in measure(works, args.rounds).items():
        base = by_pause[0.0]
        print(f"| {name} | {base:.3f} | {by_pause[0.002]:.3f} ({by_pause[0.002] / base:.2f}x) | "
              f"{by_pause[0.09]:.3f} ({by_pause[0.09] / base:.2f}x) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
