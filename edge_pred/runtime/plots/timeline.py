"""Where each frame's time went, from the log (no matplotlib): every received frame's status, stage times,
latency and objects, on one clock (seconds since the log's first received frame).

The source is serve's own diagnostics record per frame (what happened on the vehicle, against its budget);
a log without them gets the replay's own stage times of its predicted frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from edge_pred.runtime.pipeline.records import (
    AGENT_CAP_REASON,
    CLASS_REASON,
    HISTORY_REASON,
    NO_LANE_REASON,
    OVER_BUDGET_REASON,
    STAGES,
)

if TYPE_CHECKING:
    from edge_pred.runtime.replay import RecordedLog, ReplayRun

OTHER = "other"  # latency not in any stage: waiting to be taken from the queue, the garbage collector, ...
REASONS = (HISTORY_REASON, CLASS_REASON, NO_LANE_REASON, AGENT_CAP_REASON, OVER_BUDGET_REASON)  # why objects got the fallback


def log_seconds(recorded: RecordedLog) -> dict[int, float]:
    """Arrival index -> receive time in seconds since the log's first received frame."""
    if not recorded.perception:
        return {}
    start = recorded.perception[0].received_ns
    return {r.rx_index: (r.received_ns - start) / 1e9 for r in recorded.perception}


@dataclass
class FrameTimes:
    """F received frames in arrival order.

    t_s (F,) receive time; status (F,) str (predicted, stale, late, duplicate, malformed); stages_ms (F, S)
    wall ms of each of `stage_names`, the last one OTHER = latency_ms - the stages (>= 0); latency_ms (F,)
    receive to the end of the log stage; objects (F,) int; over_budget (F,) bool; fallback (F, R) objects
    by each of REASONS; model (F,) objects the model predicted; source: "serve" or "replay".
    """

    t_s: np.ndarray
    status: np.ndarray
    stage_names: tuple[str, ...]
    stages_ms: np.ndarray
    latency_ms: np.ndarray
    objects: np.ndarray
    over_budget: np.ndarray
    fallback: np.ndarray
    model: np.ndarray
    source: str

    @property
    def predicted(self) -> np.ndarray:
        return self.status == "predicted"


def frame_times(recorded: RecordedLog, run: ReplayRun) -> FrameTimes:
    seconds = log_seconds(recorded)
    if recorded.diagnostics:
        rows = [recorded.diagnostics[rx] for rx in sorted(recorded.diagnostics)]
        source = "serve"
    else:
        rows = [{"rx_index": f.rx_index, "status": "predicted", "stages_ms": dict(zip(run.stage_ms, ms)),
                 "total_ms": total, "objects": len(f.prediction.objects),
                 "model_agents": sum(not o.fallback for o in f.prediction.objects), "fallback_reasons": {}}
                for f, total, *ms in zip(run.frames, run.frame_ms, *run.stage_ms.values())]
        source = "replay"
    stages = np.array([[row.get("stages_ms", {}).get(s, 0.0) for s in STAGES] for row in rows], dtype=float).reshape(-1, len(STAGES))
    latency = np.array([row.get("total_ms", 0.0) for row in rows], dtype=float)
    other = np.maximum(latency - stages.sum(axis=1), 0.0)
    return FrameTimes(
        t_s=np.array([seconds.get(row["rx_index"], np.nan) for row in rows], dtype=float),
        status=np.array([row.get("status", "") for row in rows], dtype=object),
        stage_names=(*STAGES, OTHER),
        stages_ms=np.concatenate([stages, other[:, None]], axis=1),
        latency_ms=latency,
        objects=np.array([row.get("objects", 0) for row in rows], dtype=np.int64),
        over_budget=np.array([bool(row.get("over_budget", False)) for row in rows], dtype=bool),
        fallback=np.array([[row.get("fallback_reasons", {}).get(r, 0) for r in REASONS] for row in rows], dtype=np.int64).reshape(-1, len(REASONS)),
        model=np.array([row.get("model_agents", 0) for row in rows], dtype=np.int64),
        source=source,
    )


BUCKET_WIDTHS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
MAX_BUCKETS = 6


@dataclass
class LatencyBucket:
    """Predicted frames with lo..hi objects (inclusive): how many, their latency p50 / p99 (ms), and the share
    of their objects the model predicted (the fallback costs far less)."""

    lo: int
    hi: int
    frames: int
    p50_ms: float
    p99_ms: float
    model_share: float


def latency_buckets(times: FrameTimes) -> list[LatencyBucket]:
    """Predicted frames by object count, in buckets of the smallest width of BUCKET_WIDTHS that makes at
    most MAX_BUCKETS of them between the fewest and the most objects; empty buckets are left out."""
    objects, latency, model = times.objects[times.predicted], times.latency_ms[times.predicted], times.model[times.predicted]
    if len(objects) == 0:
        return []
    lo, hi = int(objects.min()), int(objects.max())
    width = next((w for w in BUCKET_WIDTHS if hi // w - lo // w + 1 <= MAX_BUCKETS), BUCKET_WIDTHS[-1])
    buckets = []
    for first in range(lo // width * width, hi + 1, width):
        inside = (objects >= first) & (objects < first + width)
        if inside.any():
            values = latency[inside]
            buckets.append(LatencyBucket(first, first + width - 1, int(inside.sum()), float(np.percentile(values, 50)),
                                         float(np.percentile(values, 99)), float(model[inside].sum() / max(objects[inside].sum(), 1))))
    return buckets
