"""`edge-pred replay LOG --plot DIR`: pictures of a replayed log, one module per kind, and an index.

- `scene`: `scene_<seq>.png`, `--plot-frames` chosen frames: every object, its modes, what it then did;
- `close_up`: `object_<id>.png` per `--plot-object ID`: that object over a few frames, its candidate lanes,
  modes, their probabilities and errors;
- `timing`: `timing.png`, every frame of the log: its stages stacked against the budget, its objects and
  fallbacks, latency by object count;
- `accuracy`: `accuracy.png`, minFDE6 and miss rate over the log;
- `index`: `index.md`, the pictures with the replay's summary figures.
The data behind each picture (`scores`, `timeline`) needs no matplotlib; drawing does (the `plots`
extra). Sizes are fixed per kind (each module's SIZE_PX).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from edge_pred.export.manifest import ModelScope

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'edge-pred[plots]'"


@dataclass(frozen=True)
class PlotSettings:
    budget_ms: float  # serve's budget, drawn on the timing chart
    scope: ModelScope  # what the model was trained for: the close-ups look lanes up with its max_lanes and horizon
    scene_frames: int = 4
    objects: tuple[str, ...] = field(default_factory=tuple)


def have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def write_plots(folder: Path, recorded, run, report, lane_map, settings: PlotSettings) -> list[Path]:
    """Every picture and index.md into folder; [] (and an error saying how to install matplotlib) without
    matplotlib. recorded: replay.RecordedLog, run: replay.ReplayRun, report: replay.ReplayReport."""
    if not have_matplotlib():
        log.error("--plot needs matplotlib, which is not installed: %s (the replay itself ran; no pictures)", INSTALL_HINT)
        return []
    from edge_pred.runtime.plots import accuracy, close_up, index, scene, timing
    from edge_pred.runtime.plots.scores import score_targets
    from edge_pred.runtime.plots.timeline import frame_times, log_seconds

    folder.mkdir(parents=True, exist_ok=True)
    seconds = log_seconds(recorded)
    frame_s = [seconds.get(f.rx_index, 0.0) for f in run.frames]
    scenes = []
    for i in scene.pick_frames(run, settings.scene_frames):
        replayed = run.frames[i]
        path = folder / f"scene_{replayed.prediction.source_seq:06d}.png"
        scenes.append((replayed.prediction.source_seq, scene.draw_scene(
            path, lane_map, replayed, run, frame_s[i], recorded.diagnostics.get(replayed.rx_index), settings.budget_ms)))
    objects: dict[str, Path | None] = {}
    over_budget = {rx for rx, d in recorded.diagnostics.items() if d.get("over_budget")}
    for object_id in settings.objects:
        path = folder / f"object_{close_up.file_name(object_id)}.png"
        objects[object_id] = close_up.draw_object(path, lane_map, run, object_id, frame_s, settings.scope, over_budget)
        if objects[object_id] is None:
            log.warning("--plot-object %s: no prediction of that object in the log", object_id)
    times = frame_times(recorded, run)
    timing_path = timing.draw_timing(folder / "timing.png", times, settings.budget_ms)
    accuracy_path = accuracy.draw_accuracy(folder / "accuracy.png", score_targets(run), frame_s, times, report)
    index_path = index.write_index(folder / "index.md", report, scenes, objects, timing_path, accuracy_path)
    written = [*(p for _, p in scenes), *(p for p in objects.values() if p), timing_path, accuracy_path, index_path]
    log.info("wrote %d pictures and %s", len(written) - 1, index_path)
    return written
