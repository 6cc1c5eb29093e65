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

from dataclasses import dataclass

import numpy as np

from edge_pred.contract import DT_S, OBS_STEPS
from edge_pred.features import AgentHistory
from edge_pred.kernels.tracks import observe, observe_new_frame
from edge_pred.runtime.messages import PerceptionFrame

STEP_NS = round(DT_S * 1e9)
EMPTY_STEP = -(2**62)  # the step of an empty slot: never in a window (stamps near 0 give windows of negative steps)
FREE_ROW_STEP = 2**62  # the last step of a free row: never unseen for long


def grid_step(stamp_ns: int) -> int:
    """The 10 Hz grid step of a time stamp (rounded to the nearest step)."""
    return (stamp_ns + STEP_NS // 2) // STEP_NS


@dataclass
class TrackCounters:
    new: int = 0
    duplicate: int = 0
    late: int = 0
    dropped_tracks: int = 0
    restarts: int = 0


class TrackTable:
    """All tracked objects; `update` applies the rules of this module's docstring.

    Each object's last OBS_STEPS grid steps are one row of the table, a ring indexed by step % OBS_STEPS:
    tracks: object id -> row; state: (R, OBS_STEPS, 7) float64 (x, y, heading, vx, vy, the fallback's vx, vy);
    steps: (R, OBS_STEPS) int64 step held by each slot, EMPTY_STEP when empty; last_step: (R,) int64, FREE_ROW_STEP
    for a row that holds no track; row_ids: each row's object id (None when free).
    """

    def __init__(self, drop_after_steps: int, derive_velocities: bool = False) -> None:
        """derive_velocities: the model's velocities from the positions, the frames' vx / vy kept for the fallback
        (module docstring)."""
        if drop_after_steps < 1:
            raise ValueError(f"drop_after_steps must be >= 1, got {drop_after_steps}")
        self.drop_after_steps = drop_after_steps
        self.derive_velocities = derive_velocities
        self.newest_step: int | None = None
        self.newest_received_ns: int | None = None  # receive time of the newest new frame
        self.last_status: str | None = None  # `classify`'s word for the frame `update` stored last
        self.counters = TrackCounters()
        self._forget_all()

    def _forget_all(self) -> None:
        self.tracks: dict[str, int] = {}
        self.state = np.empty((0, OBS_STEPS, 7))
        self.steps = np.empty((0, OBS_STEPS), dtype=np.int64)
        self.last_step = np.empty(0, dtype=np.int64)
        self.row_ids: list[str | None] = []
        self._free: list[int] = []
        self._stale = np.empty(0, dtype=np.int64)  # the kernel's rows freed, one slot per row

    def _new_row(self, object_id: str) -> int:
        """The row of a new track, empty (twice the rows when none is free)."""
        if not self._free:
            rows, more = len(self.last_step), max(16, len(self.last_step))
            self.state = np.concatenate([self.state, np.empty((more, OBS_STEPS, 7))])
            self.steps = np.concatenate([self.steps, np.empty((more, OBS_STEPS), dtype=np.int64)])
            self.last_step = np.concatenate([self.last_step, np.full(more, FREE_ROW_STEP, dtype=np.int64)])
            self.row_ids += [None] * more
            self._free = list(range(rows + more - 1, rows - 1, -1))
            self._stale = np.empty(rows + more, dtype=np.int64)
        row = self._free.pop()
        self.state[row], self.steps[row], self.last_step[row] = np.nan, EMPTY_STEP, -1
        self.tracks[object_id], self.row_ids[row] = row, object_id
        return row

    def restarted(self, frame: PerceptionFrame, received_ns: int | None) -> bool:
        """The source restarted with its clock set back (module docstring); never when received_ns is None."""
        return self._restarted(grid_step(frame.stamp_ns), received_ns)

    def _restarted(self, step: int, received_ns: int | None) -> bool:
        return (received_ns is not None and self.newest_step is not None and self.newest_received_ns is not None
                and step < self.newest_step and received_ns - self.newest_received_ns > self.drop_after_steps * STEP_NS)

    def classify(self, frame: PerceptionFrame, received_ns: int | None = None) -> str:
        """'new', 'duplicate' or 'late' (see the module docstring)."""
        step = grid_step(frame.stamp_ns)
        return "new" if self._restarted(step, received_ns) else self._status(step)

    def _status(self, step: int) -> str:
        """`classify` of a frame at step that is no restart."""
        if self.newest_step is None or step > self.newest_step:
            return "new"
        return "duplicate" if step == self.newest_step else "late"

    def update(self, frame: PerceptionFrame, received_ns: int | None = None) -> AgentHistory | None:
        """Store the frame; the history of its objects when it is new, else None. Its status, what `classify` said
        of it before, is `last_status`."""
        step = grid_step(frame.stamp_ns)
        if self._restarted(step, received_ns):
            self.counters.dropped_tracks += len(self.tracks)
            self.counters.restarts += 1
            self._forget_all()
            self.newest_step = None
        self.last_status = status = self._status(step)
        setattr(self.counters, status, getattr(self.counters, status) + 1)
        ids = frame.object_ids()
        if status != "new":
            known = [k for k, i in enumerate(ids) if i in self.tracks]
            self._observe(step, [self.tracks[ids[k]] for k in known], frame.object_kinematics()[known])
            return None
        self.newest_step, self.newest_received_ns = step, received_ns
        tracks = self.tracks
        try:
            rows = np.array([tracks[i] for i in ids], dtype=np.int64)
        except KeyError:  # new tracks
            rows = np.array([tracks[i] if i in tracks else self._new_row(i) for i in ids], dtype=np.int64)
        planes, headings, valid, stale = observe_new_frame(
            self.state, self.steps, self.last_step, rows, frame.object_kinematics(), step, self.derive_velocities, DT_S,
            self.drop_after_steps, FREE_ROW_STEP, self._stale)
        if stale:
            self._forget_rows(self._stale[:stale].tolist())
        return AgentHistory(
            agent_ids=ids,
            positions=planes[0],
            velocities=planes[1],
            headings=headings,
            valid=valid,
            fallback_velocities=planes[2] if self.derive_velocities else None,
        )

    def _observe(self, step: int, rows: list[int], kinematics: np.ndarray) -> None:
        """Each object's observation (kinematics: (K, 5) x, y, heading, vx, vy) at `step` into its row
        (`kernels.tracks.observe`)."""
        observe(self.state, self.steps, self.last_step, np.array(rows, dtype=np.int64), kinematics, step,
                self.derive_velocities, DT_S)

    def _forget_rows(self, stale: list[int]) -> None:
        """The tracks of rows the kernel freed (unseen for more than drop_after_steps) forgotten."""
        for row in stale:
            del self.tracks[self.row_ids[row]]
            self.row_ids[row] = None
        self._free += stale
        self.counters.dropped_tracks += len(stale)
