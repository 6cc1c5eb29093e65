"""The scene picture: one replayed frame, every object with its predicted modes and what it then did.

On the map: light lanes, a box per vehicle (dark: the model predicted it, orange: the fallback; outlined
red where none of its six most probable modes ends within 2 m of the truth), its 2 s history, its modes
with opacity and width by probability and the most probable one drawn solid, and the observed 3 s future
(dashed green) where the log has it. No numbers on the map: the legend and the frame's figures (with the
ids of the missed objects, for `--plot-object`) sit in a panel beside it.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from edge_pred.metrics import MISS_THRESHOLD_M
from edge_pred.runtime.plots import figure
from edge_pred.runtime.plots.scores import K, mode_errors

if TYPE_CHECKING:
    from edge_pred.runtime.replay import ReplayedFrame, ReplayRun

SIZE_PX = (1400, 1000)
MAP_RECT = (0.04, 0.05, 0.66, 0.89)  # left, bottom, width, height (figure fractions)
PANEL_RECT = (0.72, 0.05, 0.27, 0.89)
VIEW_MARGIN_M = 6.0
TOP_MODE_COLOUR = "#0b3d7a"
MODEL_BOX, FALLBACK_BOX = "0.35", figure.FALLBACK_COLOUR
KEY_PROBS = (0.1, 0.3, 0.6)
PANEL_CHARS = 56  # characters of a line of text beside the map
MISSED_LISTED = 5  # ids of missed objects named beside the map (for --plot-object)


def pick_frames(run: ReplayRun, count: int) -> list[int]:
    """`count` indices into run.frames, at the middles of `count` equal parts of the frames with an object
    the model predicted and an object the log saw for the next 3 s (failing that, with an object the model
    predicted; failing that, with any object)."""
    def scored(f: ReplayedFrame) -> bool:
        return any(run.future(o.object_id, f.step) is not None for o in f.prediction.objects)

    model = [i for i, f in enumerate(run.frames) if any(not o.fallback for o in f.prediction.objects)]
    candidates = [i for i in model if scored(run.frames[i])] or model or [i for i, f in enumerate(run.frames) if f.prediction.objects]
    if not candidates or count <= 0:
        return []
    n = min(count, len(candidates))
    return sorted({candidates[int((k + 0.5) * len(candidates) / n)] for k in range(n)})


def _mode_lines(objects: list, now: np.ndarray, top: bool) -> tuple[list[np.ndarray], list, list[float]]:
    """The top modes (top=True) or the other modes of objects, each from where its object is now (now:
    (A, 2)): lines, RGBA colours, widths."""
    from matplotlib.colors import to_rgba

    lines, colours, widths = [], [], []
    for obj, start in zip(objects, now):
        modes = obj.modes[:1] if top else obj.modes[1:]
        base = figure.FALLBACK_COLOUR if obj.fallback else (TOP_MODE_COLOUR if top else figure.MODEL_COLOUR)
        for mode in modes:
            alpha, width = (1.0, 2.2) if top else figure.mode_style(mode.prob)
            lines.append(np.concatenate([start[None], mode.xy]))
            colours.append(to_rgba(base, alpha))
            widths.append(width)
    return lines, colours, widths


def frame_minfde6(replayed: ReplayedFrame, run: ReplayRun) -> dict[str, float]:
    """minFDE6 of each object of the frame that the log saw for the next 3 s, by id."""
    return {o.object_id: float(mode_errors(o, f)[:K, -1].min()) for o in replayed.prediction.objects
            if (f := run.future(o.object_id, replayed.step)) is not None}


def frame_facts(replayed: ReplayedFrame, scored: dict[str, float], t_s: float, diagnostics: dict | None,
                budget_ms: float) -> list[str]:
    """The lines of text beside the map: the frame, its objects, their accuracy (scored: frame_minfde6), its
    latency."""
    objects = replayed.prediction.objects
    fallback = sum(o.fallback for o in objects)
    lines = [f"seq {replayed.prediction.source_seq}, t = {t_s:.1f} s into the log",
             f"{len(objects)} objects: {len(objects) - fallback} model, {fallback} fallback"]
    reasons = (diagnostics or {}).get("fallback_reasons") or {}
    if reasons:
        lines.append("fallback: " + ", ".join(f"{n} {r.replace('_', ' ')}" for r, n in sorted(reasons.items(), key=lambda x: -x[1])))
    if scored:
        missed = sorted((i for i, e in scored.items() if e > MISS_THRESHOLD_M), key=lambda i: -scored[i])
        lines += [f"{len(scored)} observed for the next 3 s:",
                  f"    minFDE6 {np.mean(list(scored.values())):.2f} m, {len(missed)} missed (> {MISS_THRESHOLD_M:.0f} m)"]
        if missed:
            shown = ", ".join(missed[:MISSED_LISTED]) + (", ..." if len(missed) > MISSED_LISTED else "")
            lines.append(f"    missed, worst first: {shown}")
    else:
        lines.append("no object observed for the 3 s after this frame")
    if diagnostics:
        lines.append(f"serve latency {diagnostics.get('total_ms', 0.0):.1f} ms (budget {budget_ms:.0f} ms)")
        if diagnostics.get("over_budget"):
            lines.append("over budget: every object to the fallback")
    return lines


def _legend_handles():
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [
        Patch(facecolor=MODEL_BOX, edgecolor=figure.VEHICLE_EDGE, label="vehicle, model prediction"),
        Patch(facecolor=FALLBACK_BOX, edgecolor=figure.VEHICLE_EDGE, label="vehicle, fallback (constant velocity)"),
        Patch(facecolor="white", edgecolor=figure.MISS_COLOUR, linewidth=2.0, label=f"missed: no mode within {MISS_THRESHOLD_M:.0f} m at 3 s"),
        Line2D([], [], color=TOP_MODE_COLOUR, lw=2.2, label="most probable mode"),
    ]
    for p in KEY_PROBS:
        alpha, width = figure.mode_style(p)
        handles.append(Line2D([], [], color=figure.MODEL_COLOUR, alpha=alpha, lw=width, label=f"other mode, p = {p:.1f}"))
    handles += [
        Line2D([], [], color=figure.FALLBACK_COLOUR, lw=2.2, label="fallback path"),
        Line2D([], [], color=figure.TRUTH_COLOUR, lw=1.4, ls=(0, (3, 2)), label="observed future (3 s)"),
        Line2D([], [], color=figure.HISTORY_COLOUR, lw=1.0, label="observed history (2 s)"),
        Patch(facecolor=figure.LANE_FILL, edgecolor=figure.LANE_EDGE, label="lanes"),
    ]
    return handles


def draw_scene(path: Path, lane_map, replayed: ReplayedFrame, run: ReplayRun, t_s: float,
               diagnostics: dict | None, budget_ms: float) -> Path:
    from matplotlib.collections import LineCollection

    objects, history = replayed.prediction.objects, replayed.history
    now = history.positions[:, -1]
    fig = figure.new_figure(SIZE_PX)
    ax = fig.add_axes(MAP_RECT)
    box_px = (SIZE_PX[0] * MAP_RECT[2], SIZE_PX[1] * MAP_RECT[3])
    ends = np.array([o.modes[0].xy[-1] for o in objects if o.modes]).reshape(-1, 2)
    low, high = figure.fit_limits(np.concatenate([now, ends]), VIEW_MARGIN_M, box_px)
    figure.draw_lanes(ax, lane_map, low, high)

    futures = [f for o in objects if (f := run.future(o.object_id, replayed.step)) is not None]
    pasts = [history.positions[a][history.valid[a]] for a in range(history.num_agents)]
    ax.add_collection(LineCollection(futures, colors=figure.TRUTH_COLOUR, linewidths=1.3, linestyles=(0, (3, 2)), zorder=5.5))
    ax.add_collection(LineCollection(pasts, colors=figure.HISTORY_COLOUR, linewidths=1.0, alpha=0.8, zorder=4))
    for top, zorder in ((False, 4.5), (True, 5)):
        lines, colours, widths = _mode_lines(objects, now, top)
        ax.add_collection(LineCollection(lines, colors=colours, linewidths=widths, capstyle="round", zorder=zorder))
    frame_objects = {o.object_id: o for o in replayed.frame.objects}
    drawn = [o for o in objects if o.object_id in frame_objects]
    scored = frame_minfde6(replayed, run)
    missed = [scored.get(o.object_id, 0.0) > MISS_THRESHOLD_M for o in drawn]
    figure.draw_vehicles(ax, [frame_objects[o.object_id] for o in drawn], [FALLBACK_BOX if o.fallback else MODEL_BOX for o in drawn],
                         edgecolors=[figure.MISS_COLOUR if m else figure.VEHICLE_EDGE for m in missed],
                         linewidths=[2.0 if m else 0.5 for m in missed])
    figure.set_view(ax, low, high)
    ax.set_xlabel("x (m)", fontsize=8, color="0.45")
    ax.set_ylabel("y (m)", fontsize=8, color="0.45")
    ax.set_title(f"Replay: frame seq {replayed.prediction.source_seq}, {len(objects)} objects", fontsize=12, loc="left")

    panel = fig.add_axes(PANEL_RECT)
    panel.axis("off")
    panel.legend(handles=_legend_handles(), loc="upper left", fontsize=9, frameon=False, borderaxespad=0.0)
    facts = frame_facts(replayed, scored, t_s, diagnostics, budget_ms)
    panel.text(0.0, 0.64, "This frame", fontsize=10, fontweight="bold", va="top", ha="left", transform=panel.transAxes)
    wrapped = [part for line in facts for part in textwrap.wrap(line, PANEL_CHARS, subsequent_indent="        ")]
    panel.text(0.0, 0.61, "\n".join(wrapped), fontsize=9, va="top", ha="left", transform=panel.transAxes, linespacing=1.6)
    return figure.save(fig, path)
