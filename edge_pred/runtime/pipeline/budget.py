"""Budget policies: whether a tracked frame goes to the model or, over budget, all to the fallback.

`DeadlineBudget` is serve's rule (a running estimate of the frame's remaining cost against its deadline),
`RecordedBudget` replay's (serve's recorded decisions, so that replay reproduces serve's frames).
"""

from __future__ import annotations

import time

import numpy as np

from edge_pred.runtime.pipeline.records import AgentPlan, Received

# The parts of a frame after its tracks, each priced per agent or object by DeadlineBudget.
LANES_PART = "lanes"  # per agent whose lanes are looked up
FEATURES_PART = "features"  # per object: model and fallback inputs
MODEL_PART = "model"  # per agent given to the model: the model call and its map-frame objects
FALLBACK_PART = "fallback"  # per object given to the fallback: its prediction and map-frame objects
OUTPUT_PART = "output"  # per object: publish and log


class DeadlineBudget:
    """Serve's rule, decided once a frame is tracked and before its lane lookup: the frame overruns when the
    time since receipt plus the expected rest of the frame exceeds budget_ms. The rest is the sum of its
    parts, each a running mean (exponential, weight EMA_WEIGHT) of its measured wall ms per agent or object,
    so that a machine slowed by other work raises the estimate within a few frames."""

    EMA_WEIGHT = 0.2

    def __init__(self, budget_ms: float) -> None:
        self.budget_ms = budget_ms
        self.ms_per = dict.fromkeys((LANES_PART, FEATURES_PART, MODEL_PART, FALLBACK_PART, OUTPUT_PART), 0.0)

    def expected_ms(self, plan: AgentPlan) -> float:
        """The rest of a frame whose usable model rows take the model and whose other objects the fallback."""
        per, usable = self.ms_per, int(np.count_nonzero(plan.usable))
        objects = len(plan.model_rows) + len(plan.other_rows)
        return (per[LANES_PART] * usable + per[MODEL_PART] * len(plan.model_rows)
                + per[FALLBACK_PART] * (objects - usable) + (per[FEATURES_PART] + per[OUTPUT_PART]) * objects)

    def over_budget(self, received: Received, plan: AgentPlan) -> bool:
        """Also decays the lookup and model expectations when over (an over-budget frame does not measure
        them), so that a past slow spell is not forever."""
        elapsed_ms = (time.time_ns() - received.received_ns) / 1e6
        over = elapsed_ms + self.expected_ms(plan) > self.budget_ms
        if over:
            for part in (LANES_PART, MODEL_PART):
                self.ms_per[part] *= 1 - self.EMA_WEIGHT
        return over

    def observe(self, part: str, count: int, ms: float) -> None:
        if count:
            w = self.EMA_WEIGHT
            self.ms_per[part] = (1 - w) * self.ms_per[part] + w * ms / count


class RecordedBudget:
    """Replay's rule: the frames serve found over budget (by arrival index), as its diagnostics recorded."""

    def __init__(self, over_budget_rx: set[int]) -> None:
        self.over_budget_rx = over_budget_rx

    def over_budget(self, received: Received, plan: AgentPlan) -> bool:
        return received.rx_index in self.over_budget_rx

    def observe(self, part: str, count: int, ms: float) -> None:
        return None
