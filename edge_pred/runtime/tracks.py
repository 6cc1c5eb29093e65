"""Per-object history buffers on the 10 Hz grid, producing the `AgentHistory` that training also uses.

Rules (the grid step of a frame is round(stamp_ns / 100 ms)):
- A frame newer than every frame seen so far is *new*: its objects are stored at its step, objects unseen
  for more than `drop_after_steps` steps are dropped (an id that comes back later starts a fresh
  history), and the history of the objects in the frame is returned for prediction.
- A frame at the newest step already seen is a *duplicate*, one at an older step is *late*. Neither is
  predicted (a prediction for a past instant is of no use); their observations only fill the steps an
  object has no observation for yet (an existing observation is never overwritten), so a late frame
  within the 2 s window repairs a gap. Observations older than the window are ignored.
- A step with no observation of an object is a gap: invalid in the history (NaN position, valid False),
  exactly as a missing step of a dataset track.
- A source that restarts with its clock set back (a replayed recording started again, a reset clock) would
  make every later frame late: so a frame at an older step, received after more than `drop_after_steps`
  steps of receive time without a new frame, means a restart: every track is forgotten and the frame is new.
  (A late frame within a running stream never resets anything.)
- When a frame has no `vx` / `vy` for an object, or always for a model trained on backward differences
  (`derive_velocities`: its manifest's `velocities` is `backward`), its velocity is derived from the
  object's previous observation in the window: (p_now - p_prev) / (steps between them x DT_S); NaN (zero
  in the model input) when there is none. This is training's rule (`backward_difference_velocities`).
  With `derive_velocities` the frame's own velocity is kept beside it for the constant-velocity fallback
  (`AgentHistory.fallback_velocities`): an object seen once has no derived velocity, but its tracker's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge_pred.contract import DT_S, OBS_STEPS
from edge_pred.features import AgentHistory
from edge_pred.runtime.messages import PerceptionFrame, PerceptionObject

STEP_NS = round(DT_S * 1e9)
EMPTY_STEP = -(2**62)  # the step of an empty slot: never in a window (stamps near 0 give windows of negative steps)


def grid_step(stamp_ns: int) -> int:
    """The 10 Hz grid step of a time stamp (rounded to the nearest step)."""
    return (stamp_ns + STEP_NS // 2) // STEP_NS


class Track:
    """The last OBS_STEPS grid steps of one object, in a ring indexed by step % OBS_STEPS.

    state: (OBS_STEPS, 7) float64 rows (x, y, heading, vx, vy, the fallback's vx, vy); steps: (OBS_STEPS,)
    int64 step held by each slot, EMPTY_STEP when empty.
    """

    def __init__(self) -> None:
        self.state = np.full((OBS_STEPS, 7), np.nan)
        self.steps = np.full(OBS_STEPS, EMPTY_STEP, dtype=np.int64)
        self.last_step = -1

    def previous(self, step: int) -> int:
        """Slot of the latest observation before `step` within the window, -1 when none."""
        last = (step - 1) % OBS_STEPS
        if self.steps[last] == step - 1:  # the usual case, a track observed at the step before: no search
            return last
        held = np.where((self.steps < step) & (self.steps > step - OBS_STEPS), self.steps, -1)
        slot = int(np.argmax(held))
        return slot if held[slot] >= 0 else -1

    def observe(self, step: int, obj: PerceptionObject, derive_velocity: bool = False) -> bool:
        """Store an observation at `step` unless that step is already held or out of the window; its velocity
        derived from positions when derive_velocity or the object has none."""
        slot = step % OBS_STEPS
        if self.steps[slot] == step or step <= self.last_step - OBS_STEPS:
            return False
        reported = math.isfinite(obj.vx) and math.isfinite(obj.vy)
        vx = vy = math.nan
        if derive_velocity or not reported:
            prev = self.previous(step)
            if prev >= 0:
                gap = (step - int(self.steps[prev])) * DT_S
                vx = (obj.x - self.state[prev, 0]) / gap
                vy = (obj.y - self.state[prev, 1]) / gap
        fallback_vx, fallback_vy = (obj.vx, obj.vy) if reported else (vx, vy)
        if not derive_velocity:
            vx, vy = fallback_vx, fallback_vy
        self.state[slot] = (obj.x, obj.y, obj.heading, vx, vy, fallback_vx, fallback_vy)
        self.steps[slot] = step
        self.last_step = max(self.last_step, step)
        return True


@dataclass
class TrackCounters:
    new: int = 0
    duplicate: int = 0
    late: int = 0
    dropped_tracks: int = 0
    restarts: int = 0


class TrackTable:
    """All tracked objects by id; `update` applies the rules of this module's docstring."""

    def __init__(self, drop_after_steps: int, derive_velocities: bool = False) -> None:
        """derive_velocities: the model's velocities from the positions, the frames' vx / vy kept for the fallback
        (module docstring)."""
        if drop_after_steps < 1:
            raise ValueError(f"drop_after_steps must be >= 1, got {drop_after_steps}")
        self.drop_after_steps = drop_after_steps
        self.derive_velocities = derive_velocities
        self.tracks: dict[str, Track] = {}
        self.newest_step: int | None = None
        self.newest_received_ns: int | None = None  # receive time of the newest new frame
        self.counters = TrackCounters()

    def restarted(self, frame: PerceptionFrame, received_ns: int | None) -> bool:
        """The source restarted with its clock set back (module docstring); never when received_ns is None."""
        return (received_ns is not None and self.newest_step is not None and self.newest_received_ns is not None
                and grid_step(frame.stamp_ns) < self.newest_step
                and received_ns - self.newest_received_ns > self.drop_after_steps * STEP_NS)

    def classify(self, frame: PerceptionFrame, received_ns: int | None = None) -> str:
        """'new', 'duplicate' or 'late' (see the module docstring)."""
        step = grid_step(frame.stamp_ns)
        if self.newest_step is None or step > self.newest_step or self.restarted(frame, received_ns):
            return "new"
        return "duplicate" if step == self.newest_step else "late"

    def update(self, frame: PerceptionFrame, received_ns: int | None = None) -> AgentHistory | None:
        """Store the frame; the history of its objects when it is new, else None."""
        if self.restarted(frame, received_ns):
            self.counters.dropped_tracks += len(self.tracks)
            self.counters.restarts += 1
            self.tracks.clear()
            self.newest_step = None
        status = self.classify(frame)
        step = grid_step(frame.stamp_ns)
        setattr(self.counters, status, getattr(self.counters, status) + 1)
        if status != "new":
            for obj in frame.objects:
                track = self.tracks.get(obj.object_id)
                if track is not None:
                    track.observe(step, obj, self.derive_velocities)
            return None
        self.newest_step, self.newest_received_ns = step, received_ns
        for obj in frame.objects:
            track = self.tracks.get(obj.object_id)
            if track is None:  # not setdefault: that builds a Track for every object of every frame
                track = self.tracks[obj.object_id] = Track()
            track.observe(step, obj, self.derive_velocities)
        self._drop_unseen(step)
        return self.history([o.object_id for o in frame.objects], step)

    def _drop_unseen(self, step: int) -> None:
        stale = [i for i, t in self.tracks.items() if step - t.last_step > self.drop_after_steps]
        for object_id in stale:
            del self.tracks[object_id]
        self.counters.dropped_tracks += len(stale)

    def history(self, object_ids: list[str], step: int) -> AgentHistory:
        """The OBS_STEPS window ending at `step` of the given objects (each observed at `step`)."""
        wanted = np.arange(step - OBS_STEPS + 1, step + 1)
        slots = wanted % OBS_STEPS
        tracks = [self.tracks[i] for i in object_ids]
        state = np.array([t.state for t in tracks]).reshape(len(tracks), OBS_STEPS, 7)[:, slots]
        valid = np.array([t.steps for t in tracks], dtype=np.int64).reshape(len(tracks), OBS_STEPS)[:, slots] == wanted
        state = np.where(valid[..., None], state, np.nan)
        return AgentHistory(
            agent_ids=list(object_ids),
            positions=state[..., 0:2],
            velocities=state[..., 3:5],
            headings=state[..., 2],
            valid=valid,
            fallback_velocities=state[..., 5:7] if self.derive_velocities else None,
        )
