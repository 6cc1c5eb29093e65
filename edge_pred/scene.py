"""In-memory scene types: what every dataset loader and the runtime produce before anything else."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from edge_pred.maps import LaneMap


@dataclass
class Scene:
    """Agents on a common 10 Hz time grid plus the lane map they drive on.

    positions: (A, T, 2) float64 metres, map frame; NaN where invalid
    headings: (A, T) float64 rad
    velocities: (A, T, 2) float64 m/s, from positions up to that step only where a loader derives them
        (never a later step's); NaN where invalid, or unknown (AV1: a track's first step)
    valid: (A, T) bool, the agent is observed at that step
    sizes: (A, 2) float64, length and width in metres
    """

    scene_id: str
    agent_ids: list[str]
    classes: list[str]
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray
    sizes: np.ndarray
    lane_map: LaneMap
    focal: list[int] = field(default_factory=list)  # indices of focal agents, empty when none is marked
    timestamps_ns: np.ndarray | None = None  # (T,) int64, when the source has absolute time

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[1])
